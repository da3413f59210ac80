"""The candidates for build-pairs' largest loop, voxel grouping of one fragment, side by side.

    python bench/voxel_candidates.py [--root DATA/7scenes --scene redkitchen --start 8] [--frames 5]

Fuses the first --frames frames of a sequence (a synthetic 640x480 one made in a temporary
folder unless --root/--scene name one) as build-pairs does, then times (best of 3, this
process) and compares with the numpy reference: the numba hash kernel, the same kernel
fused with the depth cut and transforms, the packed-key kernel that build-pairs runs
(``kernels.fuse_voxels``, issue 39), Open3D's tensor ``voxel_down_sample`` (C++ hash
map) and Open3D's legacy ``voxel_down_sample``. "bit-identical" means the same bytes as
the reference, rows in the same order.
"""

from __future__ import annotations

import argparse
import logging
import tempfile
import time
from pathlib import Path

import numpy as np

from p2data.config import BuildPairsConfig, SynthConfig
from p2data.datasets.base import read_frames
from p2data.geometry import kernels
from p2data.geometry.kernels import voxel as kernel_voxel
from p2data.geometry.transforms import invert_rigid, transform_points
from p2data.geometry.voxel import voxel_downsample_numpy
from p2data.stages.pairs.context import context
from p2data.synth import synth_scene


def best(fn, n: int = 3):
    times, out = [], None
    for _ in range(n):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return min(times) * 1000, out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", type=Path, default=None)
    ap.add_argument("--scene", default="synth")
    ap.add_argument("--sequence", default="seq-01")
    ap.add_argument("--frames", type=int, default=5)
    ap.add_argument("--start", type=int, default=0, help="first frame (redkitchen's: 8)")
    args = ap.parse_args()
    tmp = tempfile.TemporaryDirectory()
    root = args.root
    if root is None:
        root = Path(tmp.name)
        synth_scene(SynthConfig(out_dir=root, scene=args.scene, num_sequences=1,
                                frames_per_sequence=args.frames, seed=3))
    cfg = BuildPairsConfig.from_preset("p2net", root=root, scene=args.scene, out_dir=tmp.name)
    numbers = list(range(args.start, args.start + args.frames))
    frames, _ = read_frames(context(cfg).scene, args.sequence, numbers, "fail",
                            logging.getLogger())
    T0 = invert_rigid(frames[0].T_world_depth)
    clouds = [f.points_depth for f in frames]
    Ts = [T0 @ f.T_world_depth for f in frames]
    v = cfg.voxel_size_m
    t_cut, pts = best(lambda: np.concatenate(
        [transform_points(T, c[c[:, 2] <= cfg.depth_max_m]) for c, T in zip(clouds, Ts,
                                                                            strict=True)]))
    kernels.warm_up()
    rows = []
    t, ref = best(lambda: voxel_downsample_numpy(pts, v, None)[0])
    rows.append(("numpy: unique of packed keys + bincount", t, len(ref), "the reference"))

    def verdict(out):
        return "bit-identical" if out.tobytes() == ref.tobytes() else (
            f"{len(out)} voxels, not identical")

    t, out = best(lambda: kernels.voxel_downsample(pts, v, None)[0])
    rows.append(("numba: hash of voxel keys, one pass", t, len(out), verdict(out)))
    T = np.asarray(Ts).reshape(-1, 4, 4)
    args_ = (*kernel_voxel._packed(clouds), np.ascontiguousarray(T[:, :3, :3]),
             np.ascontiguousarray(T[:, :3, 3]))
    t, out = best(lambda: kernel_voxel._finish_voxels(kernel_voxel._voxel_kernel(
        *args_, True, cfg.depth_max_m, v, np.zeros((0, 0))), v, False)[0])
    rows.append(("numba: fused with depth cut + transforms", t, len(out),
                 verdict(out) + f" (numpy needs {t_cut:.0f} ms more for those)"))
    t, out = best(lambda: kernels.fuse_voxels(clouds, Ts, cfg.depth_max_m, v))
    rows.append(("numba: the same, packed keys (fuse_voxels)", t, len(out), verdict(out)))
    import open3d as o3d

    tp = o3d.t.geometry.PointCloud(o3d.core.Tensor(pts, o3d.core.float64))
    t, out = best(lambda: tp.voxel_down_sample(v).point.positions.numpy())
    again = tp.voxel_down_sample(v).point.positions.numpy()
    rows.append(("open3d tensor voxel_down_sample", t, len(out),
                 verdict(out) + ("; row order differs between two runs"
                                 if again.tobytes() != out.tobytes() else "")))
    lp = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    t, out = best(lambda: np.asarray(lp.voxel_down_sample(v).points))
    rows.append(("open3d legacy voxel_down_sample", t, len(out), verdict(out)))
    print(f"{len(pts)} points of {args.frames} frames, voxel {v} m")
    print(f"| {'candidate':<42} | {'ms':>7} | {'voxels':>7} | result |")
    print(f"|{'-' * 44}|{'-' * 9}|{'-' * 9}|---|")
    for name, t, n, res in rows:
        print(f"| {name:<42} | {t:7.1f} | {n:7d} | {res} |")


if __name__ == "__main__":
    main()
