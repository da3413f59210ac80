"""Seconds per training step of the ``cpu-half`` preset (the ``cpu`` preset this was
measured on, before the quarter-resolution recipe replaced it), before and after the
step's speed-ups, in the same run, and how far the losses of the first steps move.

    python bench/step_bench.py --shards PAIRS/redkitchen/seq-01.h5 [--steps 50]

"before" runs today's code with the three speed-ups switched back to what they replaced:
the KPConv influences as one out-of-place expression (a (M, H, K) temporary per operation),
the pixel branch's linear tail with the dense convolution backward, and the pyramid's
KD-trees built per query set and queried on one thread. "after" is the code as it is.
Both train ``--steps`` steps of the same seed (in this process, 2 threads), then print
s/step, the share of each part (item, pixel forward, point forward, backward), and the
largest relative difference of the per-step losses. For scale, "before" again with one
thread: the same computation, its floats summed in another order.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

import p2net.model.pixel as pixel
import p2net.model.pyramid as pyramid
from p2net.model import kpconv
from p2net.train import train
from p2net.train.config import TrainConfig
from p2net.train.run_dir import read_metrics


def _influence_before(self, q_points, s_points, neighbors):
    s = kpconv.gather_with_shadow(s_points, neighbors, 1e6)
    rel = s - q_points[:, None, :]
    kp = self.kernel_points
    d2 = (rel * rel).sum(-1, keepdim=True) - 2 * rel @ kp.T + (kp * kp).sum(-1)
    return torch.clamp(1.0 - torch.sqrt(d2.clamp(min=0)) / self.sigma, min=0.0)


def _radius_neighbors_before(queries, supports, radius, limit, tree=None):
    return _RADIUS(queries, supports, radius, limit, None)


_RADIUS = pyramid.radius_neighbors
#: The recipe whose step was profiled and sped up (half-resolution images, 1.5 cm shards).
PRESET = "cpu-half"


@contextlib.contextmanager
def before():
    """The step as it was: dense tail backward, out-of-place influences, a KD-tree per
    query set on one thread."""
    saved = (kpconv.KPConv.influence, pixel.SPARSE_GRAD_MAX_DENSITY, pyramid.QUERY_WORKERS,
             pyramid.radius_neighbors)
    kpconv.KPConv.influence = _influence_before
    pixel.SPARSE_GRAD_MAX_DENSITY = -1.0
    pyramid.QUERY_WORKERS = 1
    pyramid.radius_neighbors = _radius_neighbors_before
    try:
        yield
    finally:
        (kpconv.KPConv.influence, pixel.SPARSE_GRAD_MAX_DENSITY, pyramid.QUERY_WORKERS,
         pyramid.radius_neighbors) = saved


def run(shards: list[str], steps: int, threads: int, work: Path, name: str) -> dict:
    torch.set_num_threads(threads)
    cfg = TrainConfig.from_preset(PRESET, shards=tuple(shards), out_dir=work / name,
                                  steps=steps, overwrite=True, checkpoint_minutes=None)
    t = time.perf_counter()
    train(cfg)
    dt = time.perf_counter() - t
    rows = [r for r in read_metrics(work / name) if "loss" in r]
    return {"name": name, "threads": threads, "s_per_step": dt / steps,
            "loss": [r["loss"] for r in rows]}


def parts(shards: list[str], n: int = 6) -> dict[str, float]:
    """Mean seconds per part over n items of the preset (after one warm-up)."""
    from p2net.data.collate import collate
    from p2net.data.dataset import ShardPairDataset
    from p2net.train.checkpoints import build_model
    from p2net.train.losses import p2_loss

    torch.set_num_threads(2)
    cfg = TrainConfig.from_preset(PRESET, shards=tuple(shards), out_dir="unused")
    ds = ShardPairDataset(list(cfg.shards), cfg.data_config(True), cfg.model.pyramid())
    model = build_model(cfg.model, 0)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    marks: dict[str, float] = {}
    got: dict[str, list[float]] = {"item": [], "pixel forward": [], "point forward": [],
                                   "backward + Adam": []}
    for key, mod in (("pixel forward", model.pixel), ("point forward", model.point)):
        mod.register_forward_pre_hook(lambda m, i, k=key: marks.__setitem__(k, time.perf_counter()))
        mod.register_forward_hook(
            lambda m, i, o, k=key: got[k].append(time.perf_counter() - marks[k]))
    for i in range(n + 1):
        t = time.perf_counter()
        b = collate([ds[i % len(ds)]])
        got["item"].append(time.perf_counter() - t)
        opt.zero_grad()
        loss = p2_loss(model(b, scores="sampled"), b, cfg.loss)["loss"]
        t = time.perf_counter()
        loss.backward()
        opt.step()
        got["backward + Adam"].append(time.perf_counter() - t)
    return {k: float(np.mean(v[1:])) for k, v in got.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--shards", nargs="+", required=True)
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--work", type=Path, default=None)
    args = ap.parse_args()
    work = args.work or Path(tempfile.mkdtemp(prefix="step_bench-"))
    torch.use_deterministic_algorithms(True, warn_only=True)
    with before():
        p_before = parts(args.shards)
        ref = run(args.shards, args.steps, 2, work, "before")
        one = run(args.shards, args.steps, 1, work, "before-1-thread")
    p_after = parts(args.shards)
    new = run(args.shards, args.steps, 2, work, "after")
    base = np.array(ref["loss"])
    print(f"| run | threads | s/step | speed-up | max relative loss difference, steps 1-"
          f"{args.steps} (step 1) |\n|---|---|---|---|---|")
    for r in (ref, one, new):
        d = np.abs(np.array(r["loss"]) - base) / np.abs(base)
        print(f"| {r['name']} | {r['threads']} | {r['s_per_step']:.3f} | "
              f"{ref['s_per_step'] / r['s_per_step']:.2f}x | {d.max():.2e} ({d[0]:.1e}) |")
    print("\n| part (s per step) | before | after |\n|---|---|---|")
    for k in p_before:
        print(f"| {k} | {p_before[k]:.3f} | {p_after[k]:.3f} |")
    print(f"\nbfloat16 kernels on this CPU (oneDNN): "
          f"{torch.ops.mkldnn._is_mkldnn_bf16_supported()}")
    (work / "step_bench.json").write_text(json.dumps(
        {"runs": [ref, one, new], "parts_before": p_before, "parts_after": p_after}, indent=1))
    print(f"results: {work / 'step_bench.json'}")


if __name__ == "__main__":
    main()
