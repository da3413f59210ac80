"""Visual localisation table: a checkpoint, its untrained twin, the trivial retrieval-pose
baseline and the oracle upper bound, in one run, on a map / query split.

    python bench/localize_bench.py --map-shards PAIRS/scene/train*.h5 \
        --queries PAIRS/scene/test*.h5 [--checkpoint CKPT] [--keypoints 2000] [--work DIR]

The map is the fragments of --map-shards (training frames), the queries the images of
--queries (frames the network never saw). The oracle's descriptors are true world
coordinates (p2net.oracle): its row must read 0 cm, 0 deg, recall 1, or the pipeline is
wrong. Prints the table of ``p2net-eval --localize`` (markdown) and writes WORK/localize.json.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch

from p2net.eval.localize import LocalizeConfig, localize
from p2net.eval.oracle import write_oracle_features


def markdown(res: dict) -> str:
    rows = ["| method | scene | queries | median translation (cm) | median rotation (deg) | "
            "5 cm / 5 deg recall |", "|---|---|---|---|---|---|"]
    for name, scenes in res["summary"].items():
        for sc, v in scenes.items():
            rows.append(f"| {name} | {sc} | {v['queries']} | {v['median_translation_cm']:.2f} "
                        f"| {v['median_rotation_deg']:.2f} | {v['recall']:.3f} |")
    return "\n".join(rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--map-shards", nargs="+", required=True)
    ap.add_argument("--queries", nargs="+", required=True)
    ap.add_argument("--checkpoint", type=Path, default=None)
    ap.add_argument("--keypoints", type=int, default=2000)
    ap.add_argument("--map-fragments", type=int, default=3)
    ap.add_argument("--work", type=Path, default=None)
    args = ap.parse_args()
    torch.set_num_threads(2)
    work = args.work or Path(tempfile.mkdtemp(prefix="localize_bench-"))
    work.mkdir(parents=True, exist_ok=True)
    oracle = write_oracle_features(args.queries, args.map_shards, work / "oracle.h5")
    t = time.perf_counter()
    res = localize(LocalizeConfig(
        queries=tuple(args.queries), map_shards=tuple(args.map_shards),
        checkpoint=args.checkpoint, features=oracle, keypoints=args.keypoints,
        map_fragments=args.map_fragments, compare_untrained=args.checkpoint is not None,
        retrieval="oracle",
        device="cpu", out=work / "localize.json"))
    print(f"map: {res['map_size']} fragments, {args.map_fragments} candidates per query by "
          f"{res['candidates']}; {args.keypoints} keypoints; {time.perf_counter() - t:.0f} s\n")
    print(markdown(res))
    print(f"\nresults: {work / 'localize.json'}")
    (work / "localize_table.md").write_text(markdown(res) + "\n")


if __name__ == "__main__":
    main()
