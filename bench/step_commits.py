"""Seconds per training step of a preset at several commits, one after the other on one
machine, on the same small synthetic scene (run it with nothing else running: two processes
on 2 cores slow each other).

    python bench/step_commits.py --commits 26ed02a,. [--preset cpu] [--steps 30]
        [--repeat 1] [--threads 2] [--profile 10] [--set JSON] [--work DIR]

The scene (``p2data synth``: 2 sequences of 40 frames, 150 clutter objects, seed 0) is made
once with this checkout's code. Each commit then builds its own shards from it
(``build-pairs --preset cpu``, split all: each commit reads its own shard format) and trains
``--steps`` steps of ``--preset`` on seq-01, from a git worktree of that commit (``.``: this
working tree as it is) in a fresh process with its code first on PYTHONPATH and ``--threads``
torch threads. Printed per commit: the median and min of the steps' ``step_s`` (forward,
backward and optimiser on the device) and of ``data_s`` (waiting for the loader), over the
steps after the first 5, the ratio of each median to the first commit's, and a digest of the
trained weights (a refactor that keeps them bit-identical shows one digest for all). ``--profile N``
also runs N steps under torch.profiler per commit and prints its operators by self CPU time
(what got slower, side by side).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent.parent

#: Run in each commit's code: build its shards, train, print the step times as JSON.
CHILD = r"""
import json, sys, time
from pathlib import Path
import torch
torch.set_num_threads(int(sys.argv[5]))
from p2data.config import BuildPairsConfig
try:
    from p2data.stages.pairs import build_pairs
except ImportError:  # a commit before build-pairs was one package
    from p2data.stages.build_pairs import build_pairs
from p2net.train import train
try:
    from p2net.train.config import TrainConfig
except ImportError:  # a commit before p2net's rooms (1c60896)
    from p2net.train_config import TrainConfig
scene, out, preset, steps, _, profile = (Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3],
                                         int(sys.argv[4]), sys.argv[5], int(sys.argv[6]))
over = {k: tuple(v) if isinstance(v, list) else v for k, v in json.loads(sys.argv[7]).items()}
build_pairs(BuildPairsConfig.from_preset("cpu", root=scene, scene="synth", split="all",
                                         out_dir=out / "pairs", workers=2))
shard = str(out / "pairs" / "synth" / "seq-01.h5")
cfg = TrainConfig.from_preset(preset, shards=(shard,), out_dir=out / "run", steps=steps,
                              overwrite=True, checkpoint_minutes=None, val_every=None, **over)
train(cfg)
rows = [json.loads(l) for l in (out / "run" / "metrics.jsonl").read_text().splitlines()]
rows = [r for r in rows if "step_s" in r]
res = {"step_s": [r["step_s"] for r in rows], "data_s": [r["data_s"] for r in rows],
       "losses": [r["loss"] for r in rows]}
# the trained weights, tensor by tensor in name order: equal digests = bit-identical weights
import hashlib
state = torch.load(out / "run" / "last.pt", weights_only=True)["model"]
h = hashlib.sha256()
for k in sorted(state):
    h.update(k.encode())
    h.update(state[k].detach().contiguous().cpu().numpy().tobytes())
res["weights_sha256"] = h.hexdigest()
if profile:
    from torch.profiler import ProfilerActivity, profile as prof
    cfg = TrainConfig.from_preset(preset, shards=(shard,), out_dir=out / "run-prof",
                                  steps=profile, overwrite=True, checkpoint_minutes=None,
                                  val_every=None, **over)
    with prof(activities=[ProfilerActivity.CPU]) as p:
        train(cfg)
    res["ops"] = [(e.key, e.self_cpu_time_total / 1e6 / profile, e.count / profile)
                  for e in p.key_averages()]
print("RESULT " + json.dumps(res))
"""


def worktree(work: Path, commit: str) -> tuple[Path, str]:
    if commit == ".":
        return HERE, "working tree"
    full = subprocess.check_output(["git", "-C", str(HERE), "rev-parse", f"{commit}^{{commit}}"],
                                   text=True).strip()
    tree = work / "trees" / full[:12]
    if not (tree / ".git").exists():
        subprocess.run(["git", "-C", str(HERE), "worktree", "add", "-q", "--detach", str(tree),
                        full], check=True)
    return tree, full[:10]


def median(x: list[float]) -> float:
    s = sorted(x)
    return s[len(s) // 2] if len(s) % 2 else 0.5 * (s[len(s) // 2 - 1] + s[len(s) // 2])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--commits", default="26ed02a,.", help="comma-separated; . = this tree")
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--repeat", type=int, default=1, help="runs per commit, interleaved")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--profile", type=int, default=0, metavar="N")
    ap.add_argument("--work", type=Path, default=None)
    ap.add_argument("--set", default="{}", metavar="JSON",
                    help='config overrides as JSON, e.g. \'{"model.norm": "none"}\'')
    a = ap.parse_args()
    work = (a.work or Path(tempfile.mkdtemp(prefix="step-commits-"))).resolve()
    scene = work / "7scenes"
    if not (scene / "synth").exists():
        subprocess.run([sys.executable, "-m", "p2data_cli.main", "synth", "--out", str(scene),
                        "--scene", "synth", "--num-sequences", "2", "--frames-per-sequence",
                        "40", "--num-clutter", "150", "--seed", "0"], check=True)
    commits = a.commits.split(",")
    results: dict[str, dict] = {}
    for rep in range(a.repeat):
        for c in commits:
            tree, label = worktree(work, c)
            out = work / f"run-{label.replace(' ', '-')}-{rep}"
            env = {**os.environ, "PYTHONPATH": str(tree), "OMP_NUM_THREADS": str(a.threads),
                   "MKL_NUM_THREADS": str(a.threads)}
            p = subprocess.run([sys.executable, "-c", CHILD, str(scene), str(out), a.preset,
                                str(a.steps), str(a.threads), str(a.profile if rep == 0 else 0),
                                a.set],
                               cwd=tree, env=env, capture_output=True, text=True)
            line = [x for x in p.stdout.splitlines() if x.startswith("RESULT ")]
            if p.returncode or not line:
                raise SystemExit(f"{c}: the run failed\n{p.stderr[-3000:]}")
            r = json.loads(line[0][7:])
            acc = results.setdefault(c, {"label": label, "step_s": [], "data_s": [], "ops": [],
                                         "weights_sha256": set()})
            acc["weights_sha256"].add(r["weights_sha256"])
            acc["step_s"] += r["step_s"][5:]
            acc["data_s"] += r["data_s"][5:]
            acc["ops"] = acc["ops"] or r.get("ops", [])
            print(f"# {c} ({label}) run {rep + 1}: median step {median(r['step_s'][5:]):.3f} s",
                  flush=True)
    base = median(results[commits[0]]["step_s"])
    print(f"\n{a.preset} preset, {a.steps} steps on seq-01 of a 2 x 40-frame synthetic scene "
          f"(150 clutter), {a.threads} threads, {a.repeat} run(s) per commit, steps 6 on\n")
    print("| commit | step median (s) | step min (s) | data median (s) | step vs first | "
          "weights (sha256 of last.pt's tensors) |")
    print("|---|---|---|---|---|---|")
    for c in commits:
        r = results[c]
        digests = ", ".join(sorted(d[:16] for d in r["weights_sha256"]))
        print(f"| {c} ({r['label']}) | {median(r['step_s']):.3f} | {min(r['step_s']):.3f} | "
              f"{median(r['data_s']):.3f} | {median(r['step_s']) / base:.2f}x | {digests} |")
    same = len({d for r in results.values() for d in r["weights_sha256"]}) == 1
    print(f"\nweights bit-identical across every run and commit: {'yes' if same else 'no'}")
    if a.profile:
        names = {}
        for c in commits:
            for key, t, _ in results[c]["ops"]:
                names.setdefault(key, {})[c] = t
        top = sorted(names, key=lambda k: -max(names[k].values()))[:30]
        print(f"\nself CPU seconds per step by operator (torch.profiler, {a.profile} steps)\n")
        print("| operator | " + " | ".join(commits) + " |")
        print("|---|" + "---|" * len(commits))
        for k in top:
            print(f"| {k} | " + " | ".join(f"{names[k].get(c, 0.0):.4f}" for c in commits)
                  + " |")
    for r in results.values():
        r["weights_sha256"] = sorted(r["weights_sha256"])
    (work / "step_commits.json").write_text(json.dumps(results, indent=1))
    print(f"\nresults: {work / 'step_commits.json'}")


if __name__ == "__main__":
    main()
