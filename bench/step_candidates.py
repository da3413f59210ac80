"""The step speed-ups measured and not kept, side by side with the step as it is.

    python bench/step_candidates.py --shards PAIRS/redkitchen/seq-01.h5 [--preset cpu-half]

Times forward + backward (2 threads, mean of 4 after a warm-up) of: the pixel branch in
the default memory format and channels-last; the point branch eager and under
``torch.compile(dynamic=True)`` (items of different point counts, as training sees them);
and reports whether this CPU has bf16 instructions (oneDNN), without which bf16 autocast
is emulated.
"""

from __future__ import annotations

import argparse
import time

import torch

from p2net.data import ShardPairDataset, collate
from p2net.train import TrainConfig, build_model


def timed(fn, n: int = 4) -> list[float]:
    out = []
    for _ in range(n + 1):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shards", nargs="+", required=True)
    ap.add_argument("--preset", default="cpu-half")
    args = ap.parse_args()
    torch.set_num_threads(2)
    cfg = TrainConfig.from_preset(args.preset, shards=tuple(args.shards), out_dir="unused")
    ds = ShardPairDataset(list(cfg.shards), cfg.data_config(True), cfg.model.pyramid())
    items = [collate([ds[i % len(ds)]]) for i in (3, 20, 33)]
    torch.manual_seed(0)
    model = build_model(cfg, 0)
    image = items[0]["image"]
    rows = []

    def pixel(m, x):
        return lambda: m(x).square().mean().backward()

    t = timed(pixel(model.pixel, image))
    rows.append(("pixel branch, default layout", sum(t[1:]) / 4, t[0]))
    cl = build_model(cfg, 0).pixel.to(memory_format=torch.channels_last)
    t = timed(pixel(cl, image.contiguous(memory_format=torch.channels_last)))
    rows.append(("pixel branch, channels-last", sum(t[1:]) / 4, t[0]))
    k = iter(range(10 ** 6))

    def point(m):
        return lambda: m(items[next(k) % 3]).square().mean().backward()

    t = timed(point(model.point))
    rows.append(("point branch, eager", sum(t[1:]) / 4, t[0]))
    try:
        compiled = torch.compile(build_model(cfg, 0).point, dynamic=True)
        t = timed(point(compiled))
        rows.append(("point branch, torch.compile(dynamic=True)", sum(t[1:]) / 4, t[0]))
    except Exception as e:  # no C compiler for inductor, etc.: say so
        rows.append((f"point branch, torch.compile: failed ({type(e).__name__})", float("nan"),
                     float("nan")))
    print(f"| candidate ({args.preset}, 2 threads) | s forward + backward | first call s |")
    print("|---|---|---|")
    for name, mean, first in rows:
        print(f"| {name} | {mean:.3f} | {first:.2f} |")
    bf16 = torch.ops.mkldnn._is_mkldnn_bf16_supported()
    print(f"bf16 instructions on this CPU (oneDNN): {bf16}")


if __name__ == "__main__":
    main()
