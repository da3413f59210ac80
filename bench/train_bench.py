"""Benchmark the P2-Net trainer on the CPU and measure what training buys.

    python bench/train_bench.py [--work DIR] [--train-minutes 15] [--skip-learning]

1. Loader: samples/s of the shard Dataset with the KPConv pyramid, 1 and 2 workers
   (the same items, measured in this run).
2. Step time (forward + backward + Adam) at a 128 px crop and at 480x640, for the narrow
   CPU widths and, at 128 px, for the paper's widths.
3. Learning effect: a synthetic scene with a held-out test sequence; train on the train
   sequences for --train-minutes of CPU time, then p2net-eval's inlier ratio and FMR for the
   trained model beside the same network untrained (and random keypoints).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import torch
from torch.utils.data import DataLoader

from p2data.config import BuildPairsConfig, SynthConfig
from p2data.stages.build_pairs import build_pairs
from p2data.stages.synth import synth_scene
from p2net.data import DataConfig, EpochSampler, ShardPairDataset, collate
from p2net.evaluate import EvalConfig, evaluate, format_table
from p2net.losses import p2_loss
from p2net.model.p2net import ModelConfig, P2Net
from p2net.train import TrainConfig, train

NARROW = {"width": 16, "pixel_channels": (16, 16, 32, 32, 64, 64, 64, 64, 128)}


def make_data(work: Path) -> tuple[Path, Path]:
    root = work / "7scenes"
    synth_scene(SynthConfig(out_dir=root, scene="benchtrain", sequences=3, frames=60, seed=11,
                            test_sequences=1))
    out = work / "pairs"
    build_pairs(BuildPairsConfig.from_preset("p2net", root=root, scene="benchtrain",
                                             out_dir=out, split="all", workers=2))
    return out / "benchtrain", out / "manifest.json"


def loader_rate(shards: list[Path], workers: int, n: int = 24) -> float:
    ds = ShardPairDataset(shards, DataConfig(crop_px=128))
    dl = DataLoader(ds, batch_size=1, sampler=EpochSampler(len(ds), 0), num_workers=workers,
                    collate_fn=collate)
    it = iter(dl)
    next(it)  # worker start-up is not throughput
    t = time.perf_counter()
    for _ in range(n):
        next(it)
    return n / (time.perf_counter() - t)


def step_time(shards: list[Path], crop: int | None, mcfg: ModelConfig, steps: int = 3) -> float:
    ds = ShardPairDataset(shards, DataConfig(crop_px=crop))
    torch.manual_seed(0)
    model = P2Net(mcfg)
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    batches = [collate([ds[i]]) for i in range(steps + 1)]
    times = []
    for b in batches:
        t = time.perf_counter()
        opt.zero_grad()
        p2_loss(model(b), b)["loss"].backward()
        opt.step()
        times.append(time.perf_counter() - t)
    return sum(times[1:]) / steps  # first step warms up allocators


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "p2net-bench")
    ap.add_argument("--train-minutes", type=float, default=15.0)
    ap.add_argument("--eval-pairs", type=int, default=20)
    ap.add_argument("--skip-learning", action="store_true")
    ap.add_argument("--skip-speed", action="store_true")
    ap.add_argument("--steps", type=int, default=None,
                    help="Train exactly this many steps instead of sizing to --train-minutes.")
    ap.add_argument("--point-features", default="ones", choices=["ones", "ones+rgb"])
    args = ap.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    shard_dir, _ = make_data(args.work)
    train_shards = sorted(p for p in shard_dir.glob("seq-0[12].h5"))
    test_shards = [shard_dir / "seq-03.h5"]

    narrow = ModelConfig(point_width=NARROW["width"], pixel_channels=NARROW["pixel_channels"])
    if not args.skip_speed:
        print("loader (128 px crops, KPConv pyramid built in the workers)")
        for w in (0, 2):
            label = "1 (in process)" if w == 0 else f"{w} workers"
            print(f"  {label:<16} {loader_rate(train_shards, w):6.2f} samples/s")
        print("\nstep time on this CPU (batch 1, forward + backward + Adam)")
        paper = ModelConfig()
        for name, crop, mcfg in (("narrow, 128 px crop", 128, narrow),
                                 ("narrow, 480x640", None, narrow),
                                 ("paper widths, 128 px crop", 128, paper),
                                 ("paper widths, 480x640", None, paper)):
            print(f"  {name:<28} {step_time(train_shards, crop, mcfg, steps=2):7.2f} s/step")
        print(f"  threads: {torch.get_num_threads()}; GPU: "
              f"{'yes' if torch.cuda.is_available() else 'none on this machine'}")

    if args.skip_learning:
        return
    run = args.work / f"run-{args.point_features}"
    # Measure steps per second first, then size the run to the time budget.
    probe = step_time(train_shards, 128, narrow, steps=3)
    steps = args.steps or max(20, int(args.train_minutes * 60 / (probe * 1.15)))
    print(f"\nlearning effect, point features {args.point_features}: {steps} steps "
          f"(~{args.train_minutes:.0f} CPU min) on "
          f"{', '.join(p.name for p in train_shards)}; evaluation on held-out "
          f"{test_shards[0].name}")
    t = time.perf_counter()
    train(TrainConfig(shards=tuple(map(str, train_shards)), out_dir=run, epochs=10_000,
                      steps=steps, crop_px=128, lr=1e-3, lr_decay=1.0, overwrite=True,
                      point_features=args.point_features, **NARROW))
    print(f"  trained in {(time.perf_counter() - t) / 60:.1f} min")
    res = evaluate(EvalConfig(shards=tuple(map(str, test_shards)), checkpoint=run / "last.pt",
                              keypoints=2000, compare_untrained=True,
                              max_pairs=args.eval_pairs, out=run / "eval.json"))
    print(format_table(res))
    s = res["summary"]
    print(json.dumps({k: {m: round(v["all"][m], 3) for m in ("inlier_ratio",
                                                             "feature_matching_recall")}
                      for k, v in s.items()}))


if __name__ == "__main__":
    main()
