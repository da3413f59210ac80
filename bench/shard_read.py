"""Reading speed of two sets of shards of the same pairs (say format 2 before a change and
format 3 after it), side by side in one process.

    python bench/shard_read.py --before OLD/redkitchen/*.h5 --after NEW/redkitchen/*.h5
                               [--pairs 200] [--repeat 3]

Times, interleaved (before, after, before, ...; best of --repeat), over the same --pairs
pairs spread evenly over the shards:

1. the reader: ``ShardReader[i]`` (image decoded, depth, labels, fragment points), and the
   labels alone (``labels(i)``);
2. the trainer's Dataset: items of ``p2net-train``'s ``cpu`` and ``paper`` presets
   (``ShardPairDataset[i]``: normalised image, sampled labels, the KPConv pyramid; the
   network's first voxel set to the shards' voxel), as batches per second through a
   DataLoader in this process (batch 1, as the presets train).

Also prints the shards' size per pair. One torch thread, so the numbers compare on any
machine; run nothing else meanwhile.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402
from torch.utils.data import DataLoader  # noqa: E402

from p2data import schema  # noqa: E402
from p2net.data.collate import collate  # noqa: E402
from p2net.data.dataset import ShardPairDataset  # noqa: E402
from p2net.train.config import TrainConfig  # noqa: E402


def spread(paths: list[Path], n: int) -> list[tuple[int, int]]:
    """(shard, pair) of n pairs spread evenly over the shards' pairs."""
    sizes = []
    for p in paths:
        with schema.ShardReader(p) as r:
            sizes.append(len(r))
    flat = [(s, i) for s, k in enumerate(sizes) for i in range(k)]
    pick = np.linspace(0, len(flat) - 1, min(n, len(flat))).round().astype(int)
    return [flat[k] for k in pick]


def reader_rate(paths: list[Path], items, what: str) -> float:
    """Pairs per second through ShardReader (``what``: everything or labels)."""
    with schema.ReaderCache(paths) as cache:
        t = time.perf_counter()
        for s, i in items:
            cache[s][i] if what == "pair" else cache[s].labels(i)
        return len(items) / (time.perf_counter() - t)


def dataset(paths: list[Path], preset: str) -> ShardPairDataset:
    """The preset's Dataset, its first voxel the shards' (a p2net-preset build at 1.5 cm
    reads with the cpu preset's other settings)."""
    with schema.ShardReader(paths[0]) as r:
        voxel = float(r.attrs["config"]["voxel_size_m"])
    cfg = TrainConfig.from_preset(preset, shards=tuple(map(str, paths)), out_dir="unused",
                                  **{"model.first_voxel_m": voxel})
    return ShardPairDataset(list(paths), cfg.data_config(True), cfg.model.pyramid())


def dataset_rate(ds: ShardPairDataset, idx: list[int]) -> float:
    """Batches (of one item) per second through a DataLoader in this process."""
    dl = DataLoader(torch.utils.data.Subset(ds, idx), batch_size=1, collate_fn=collate)
    t = time.perf_counter()
    for _ in dl:
        pass
    return len(idx) / (time.perf_counter() - t)


def size_per_pair(paths: list[Path]) -> float:
    pairs = 0
    for p in paths:
        with schema.ShardReader(p) as r:
            pairs += len(r)
    return sum(p.stat().st_size for p in paths) / pairs / 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--before", type=Path, nargs="+", required=True)
    ap.add_argument("--after", type=Path, nargs="+", required=True)
    ap.add_argument("--pairs", type=int, default=200)
    ap.add_argument("--items", type=int, default=40, help="Dataset items per preset.")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    torch.set_num_threads(1)
    sets = {"before": args.before, "after": args.after}
    versions = {}
    for k, paths in sets.items():
        with schema.ShardReader(paths[0]) as r:
            versions[k] = r.attrs["format_version"]
    items = spread(args.before, args.pairs)
    if items != spread(args.after, args.pairs):
        raise SystemExit("--before and --after hold different pairs")
    rows: dict[str, dict[str, float]] = {}
    for name in ("reader: whole pair", "reader: labels only"):
        what = "pair" if "whole" in name else "labels"
        rows[name] = {k: max(reader_rate(sets[k], items, what) for _ in range(args.repeat))
                      for k in sets}
    for preset in ("cpu", "paper"):
        ds = {k: dataset(v, preset) for k, v in sets.items()}
        n = len(ds["before"])
        idx = np.linspace(0, n - 1, min(args.items, n)).round().astype(int).tolist()
        best = dict.fromkeys(sets, 0.0)
        for _ in range(args.repeat):
            for k in sets:
                best[k] = max(best[k], dataset_rate(ds[k], idx))
        rows[f"Dataset, {preset} preset (batches/s)"] = best
    print(f"| read ({len(items)} pairs; Dataset {args.items} items) | before (format "
          f"{versions['before']}) /s | after (format {versions['after']}) /s | after / before |"
          "\n|---|---|---|---|")
    for name, r in rows.items():
        print(f"| {name} | {r['before']:.1f} | {r['after']:.1f} | "
              f"{r['after'] / r['before']:.2f}x |")
    print(f"| MB per pair | {size_per_pair(args.before):.3f} | {size_per_pair(args.after):.3f} "
          f"| {size_per_pair(args.after) / size_per_pair(args.before):.2f}x |")
    print(f"\nbest of {args.repeat}, interleaved; torch threads: {torch.get_num_threads()}")


if __name__ == "__main__":
    main()
