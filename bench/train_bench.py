"""Speed of the P2-Net trainer: loader throughput and step time per recipe.

    python bench/train_bench.py [--work DIR] [--device auto]

1. Loader: samples/s of the shard Dataset (items of the ``cpu`` preset: half-resolution
   images, whole fragments, the KPConv pyramid built in the workers), in process and with
   2 workers, over the same items.
2. Step time (forward + backward + Adam, batch 1) for the ``cpu`` preset, the ``paper``
   preset (480x640, full widths) and the earlier regime (128 px crops with the fragment cut
   to the crop), on the device given (CUDA uses mixed precision, as the trainer does).

What training buys is measured by bench/learn_bench.py (real frames, held-out evaluation).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch
from torch.utils.data import DataLoader

from p2data.config import BuildPairsConfig, SynthConfig
from p2data.stages.pairs import build_pairs
from p2data.synth import synth_scene
from p2net.data.collate import collate
from p2net.data.dataset import ShardPairDataset
from p2net.data.sampling import EpochSampler
from p2net.train.checkpoints import build_model, pick_device, to_device
from p2net.train.config import TrainConfig
from p2net.train.losses import p2_loss

RECIPES = {
    "cpu preset (half-res image, whole fragment)": ("cpu", {}),
    "paper preset (480x640, full widths)": ("paper", {}),
    "earlier regime (128 px crop, cut fragment)": (
        "cpu", {"data.resize": 1.0, "data.crop_px": 128, "data.crop_points": True,
                "data.spacing": 0.0}),
}


def make_data(work: Path) -> list[Path]:
    root = work / "7scenes"
    if not (root / "benchtrain").exists():
        synth_scene(SynthConfig(out_dir=root, scene="benchtrain", num_sequences=1,
                                frames_per_sequence=30,
                                seed=11, num_test_sequences=0))
    out = work / "pairs"
    build_pairs(BuildPairsConfig.from_preset("p2net", root=root, scene="benchtrain",
                                             out_dir=out, split="all", workers=2))
    return sorted((out / "benchtrain").glob("*.h5"))


def config(shards: list[Path], preset: str, over: dict) -> TrainConfig:
    return TrainConfig.from_preset(preset, shards=tuple(map(str, shards)), out_dir="unused",
                                   **over)


def loader_rate(cfg: TrainConfig, workers: int, n: int = 12) -> float:
    ds = ShardPairDataset(list(cfg.shards), cfg.data_config(True), cfg.model.pyramid())
    dl = DataLoader(ds, batch_size=1, sampler=EpochSampler(len(ds), 0), num_workers=workers,
                    collate_fn=collate)
    it = iter(dl)
    next(it)  # worker start-up is not throughput
    t = time.perf_counter()
    for _ in range(n):
        next(it)
    return n / (time.perf_counter() - t)


def step_time(cfg: TrainConfig, device: torch.device, steps: int) -> float:
    ds = ShardPairDataset(list(cfg.shards), cfg.data_config(True), cfg.model.pyramid())
    model = build_model(cfg.model, 0).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    amp = device.type == "cuda"
    scaler = torch.amp.GradScaler("cuda", enabled=amp)
    times = []
    for i in range(steps + 1):
        b = to_device(collate([ds[i % len(ds)]]), device)
        t = time.perf_counter()
        opt.zero_grad()
        with torch.autocast(device.type, enabled=amp):
            loss = p2_loss(model(b, scores="sampled"), b, cfg.loss)["loss"]
        scaler.scale(loss).backward()
        scaler.step(opt)
        scaler.update()
        if amp:
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t)
    return sum(times[1:]) / steps  # the first step warms up allocators


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "p2net-bench")
    ap.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"])
    ap.add_argument("--steps", type=int, default=3, help="Timed steps per recipe.")
    args = ap.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    shards = make_data(args.work)
    device = pick_device(args.device)
    cpu_cfg = config(shards, "cpu", {})
    print("| loader (cpu preset items) | samples/s |\n|---|---|")
    for w in (0, 2):
        print(f"| {'in process' if w == 0 else f'{w} workers'} | {loader_rate(cpu_cfg, w):.2f} |")
    print("\n| recipe | device | s/step |\n|---|---|---|")
    for name, (preset, over) in RECIPES.items():
        t = step_time(config(shards, preset, over), device, args.steps)
        print(f"| {name} | {device} | {t:.2f} |", flush=True)
    print(f"\nthreads: {torch.get_num_threads()}; GPU: "
          f"{torch.cuda.get_device_name() if torch.cuda.is_available() else 'none'}")


if __name__ == "__main__":
    main()
