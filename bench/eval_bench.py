"""p2net-eval speed: the evaluation as it was (a git revision) beside today's, on the same
pairs, in the same run, each in its own process.

    python bench/eval_bench.py --shards PAIRS/redkitchen/*.h5 [--checkpoint CKPT]
        [--pairs 6] [--keypoints 10000] [--baseline-rev 0ca74af] [--threads 2]

Without --checkpoint the paper's network (full widths) with seeded initial weights is
saved to a temporary checkpoint (speed does not depend on the weights; the numbers of the
metrics do, so they are printed for comparison only). Every configuration evaluates the
same first --pairs pairs with ``--compare-untrained`` (trained and untrained network, each
with its random-keypoint baseline), as the issue measured. The baseline runs from a
``git worktree`` of --baseline-rev (this must be a git checkout).

Prints pairs per minute, the ratio to the baseline, and the inlier ratio and repeatability
of the trained row, so a speed-up that changed the results would show.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

RUN = """
import json, sys, time, torch
torch.set_num_threads({threads})
from p2net.eval.evaluate import EvalConfig, evaluate
kw = json.loads(sys.argv[1])
t = time.perf_counter()
res = evaluate(EvalConfig(shards=tuple(kw.pop("shards")), **kw))
wall = time.perf_counter() - t
m = res["summary"]["trained"]["all"]
print("RESULT " + json.dumps({{"wall_s": wall, "pairs": m["pairs"], "ir": m["inlier_ratio"],
                              "krep": m["keypoint_repeatability"]}}))
"""


def paper_checkpoint(path: Path) -> Path:
    from p2net.model.p2net import ModelConfig
    from p2net.train.checkpoints import build_model, save_checkpoint

    mcfg = ModelConfig()
    save_checkpoint(path, {"model": build_model(mcfg, 0).state_dict(),
                           "config": {"seed": 0, "data": {"resize": 1.0}},
                           "model_config": mcfg.to_dict(), "state": {"step": 0}})
    return path


def run(pythonpath: Path, kw: dict, threads: int) -> dict:
    env = dict(os.environ, PYTHONPATH=str(pythonpath), OMP_NUM_THREADS=str(threads))
    out = subprocess.run([sys.executable, "-c", RUN.format(threads=threads), json.dumps(kw)],
                         env=env, capture_output=True, text=True, cwd=pythonpath)
    if out.returncode != 0:
        raise SystemExit(f"evaluation under {pythonpath} failed:\n{out.stderr[-3000:]}")
    line = [x for x in out.stdout.splitlines() if x.startswith("RESULT ")][-1]
    return json.loads(line[len("RESULT "):])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--shards", nargs="+", required=True)
    ap.add_argument("--checkpoint", type=Path, default=None)
    ap.add_argument("--pairs", type=int, default=6)
    ap.add_argument("--keypoints", type=int, default=10000)
    ap.add_argument("--baseline-rev", default="0ca74af")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--configs", default="baseline,fp32,fp32+1worker,bf16+1worker")
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="eval_bench-"))
    ck = args.checkpoint or paper_checkpoint(work / "paper_init.pt")
    base = work / "baseline"
    subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", str(base),
                    args.baseline_rev], check=True, capture_output=True)
    common = {"shards": [str(Path(s).resolve()) for s in args.shards],
              "checkpoint": str(ck.resolve()), "keypoints": args.keypoints,
              "max_pairs": args.pairs, "compare_untrained": True, "device": "cpu"}
    configs = {"baseline": (base, {}), "fp32": (REPO, {}),
               "fp32+1worker": (REPO, {"workers": 1}),
               "bf16": (REPO, {"precision": "bf16"}),
               "bf16+1worker": (REPO, {"workers": 1, "precision": "bf16"})}
    rows = []
    try:
        for name in args.configs.split(","):
            path, extra = configs[name]
            t = time.perf_counter()
            r = run(path, common | extra, args.threads)
            r["name"], r["process_s"] = name, time.perf_counter() - t
            rows.append(r)
            print(f"{name}: {r['wall_s']:.1f} s for {r['pairs']} pairs", flush=True)
    finally:
        subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force", str(base)],
                       capture_output=True)
    ref = rows[0]["wall_s"] / rows[0]["pairs"]
    print(f"\n{args.pairs} pairs x (trained + untrained, each with random keypoints), "
          f"{args.keypoints} keypoints, {args.threads} threads, checkpoint {ck.name}; "
          f"baseline = git {args.baseline_rev}\n")
    print("| configuration | s per pair | pairs per minute | speed-up | IR (trained) | "
          "KRep (trained) |\n|---|---|---|---|---|---|")
    for r in rows:
        per = r["wall_s"] / r["pairs"]
        print(f"| {r['name']} | {per:.2f} | {60 / per:.2f} | {ref / per:.2f}x | "
              f"{r['ir']:.4f} | {r['krep']:.4f} |")


if __name__ == "__main__":
    main()
