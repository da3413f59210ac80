"""Benchmark `p2data build-pairs` against the I/O floor measured in the same run.

    python bench/build_pairs.py [--frames 300] [--work DIR] [--repeat 3]
        [--real DATA/7scenes]

Makes (once, cached in --work) a synthetic sequence of --frames frames, then builds it with
the p2net preset in fresh processes: with the numpy reference code (P2DATA_KERNELS=numpy,
the code before the compiled kernels) and with the kernels, with 1 and 2 local workers
(--repeat times each, so the 2-worker speed-up is seen in every run, not once), on local
Ray with 2 CPUs, and on a prefix of a third of the frames (to see whether memory grows
with sequence length). Prints, side by side: pairs/s, ms per pair per worker, peak RSS of
the main process and of the workers, and the I/O floor: reading + decoding the same input
files and writing the same shard bytes. Also the kernels' first-run compile cost (an empty
numba cache) beside loading them from the cache, and with --real, the real redkitchen
frames' pairs per second per core, numpy and kernels in the same run.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]

CHILD = r"""
import json, resource, sys, time
# A forked child starts with its parent's peak RSS; reset it (Linux) so we measure the build.
try:
    open("/proc/self/clear_refs", "w").write("5")
except OSError:
    pass
from p2data.config import BuildPairsConfig
from p2data.stages.build_pairs import build_pairs
root, scene, out, workers = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
executor = sys.argv[5]
t = time.perf_counter()
paths = build_pairs(BuildPairsConfig.from_preset("p2net", root=root, scene=scene, out_dir=out,
                                                 workers=workers, overwrite=True,
                                                 executor=executor))
dt = time.perf_counter() - t
m = json.load(open(paths[-1]))["scenes"][scene]["train"]["totals"]
hwm = [l for l in open("/proc/self/status") if l.startswith("VmHWM")][0].split()[1]
print(json.dumps({"seconds": dt, "pairs": m["pairs"], "rss_main_mb": int(hwm) / 1024,
                  "rss_workers_mb": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024}))
"""


def make_scene(work: Path, frames: int) -> tuple[Path, str]:
    from p2data.config import SynthConfig
    from p2data.stages.synth import synth_scene

    root = work / "7scenes"
    scene = f"bench{frames}"
    synth_scene(SynthConfig(out_dir=root, scene=scene, sequences=1, frames=frames, seed=3))
    return root, scene


def prefix_scene(root: Path, scene: str, frames: int) -> str:
    """A scene holding the first ``frames`` frames of ``scene`` (symlinks, no copies)."""
    name = f"{scene}-first{frames}"
    dst = root / name
    if dst.exists():
        shutil.rmtree(dst)
    (dst / "seq-01").mkdir(parents=True)
    for f in sorted((root / scene / "seq-01").iterdir()):
        if int(f.name[6:12]) < frames:
            (dst / "seq-01" / f.name).symlink_to(f)
    for n in ("TrainSplit.txt", "TestSplit.txt", "mesh.ply"):
        (dst / n).symlink_to(root / scene / n)
    info = json.loads((root / scene / "synth.json").read_text())
    info["frames_per_sequence"] = frames
    (dst / "synth.json").write_text(json.dumps(info))
    return name


COMPILE = r"""
import json, time
t = time.perf_counter()
from p2data.geometry import kernels
imported = time.perf_counter() - t
print(json.dumps({"import_s": imported, "warm_up_s": kernels.warm_up()}))
"""


def compile_cost(work: Path) -> dict:
    """Seconds to compile every kernel with an empty numba cache, then to load the cache."""
    cache = work / "numba-cache"
    shutil.rmtree(cache, ignore_errors=True)
    env = {**os.environ, "PYTHONPATH": str(ROOT), "NUMBA_CACHE_DIR": str(cache)}
    out = {}
    for name in ("first", "cached"):
        r = subprocess.run([sys.executable, "-c", COMPILE], capture_output=True, text=True,
                           env=env, check=True)
        out[name] = json.loads(r.stdout.strip().splitlines()[-1])
    return out


def build(root: Path, scene: str, out: Path, workers: int, executor: str = "local",
          kernels: str = "numba") -> dict:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "P2DATA_KERNELS": kernels}
    r = subprocess.run([sys.executable, "-c", CHILD, str(root), scene, str(out), str(workers),
                        executor], capture_output=True, text=True, env=env, check=True)
    return json.loads(r.stdout.strip().splitlines()[-1])


def io_floor(root: Path, scene: str, out: Path) -> dict:
    """Read + decode every input file of the build; write the shards' bytes again."""
    seq = root / scene / "seq-01"
    t = time.perf_counter()
    n = 0
    for pose in sorted(seq.glob("*.pose.txt")):
        stem = pose.name[: -len(".pose.txt")]
        pose.read_bytes()
        for kind, flag in (("depth", cv2.IMREAD_UNCHANGED), ("color", cv2.IMREAD_COLOR)):
            data = np.frombuffer((seq / f"{stem}.{kind}.png").read_bytes(), np.uint8)
            cv2.imdecode(data, flag)
        n += 1
    read_s = time.perf_counter() - t
    shards = sorted((out / scene).glob("*.h5"))
    write_s, size = 0.0, 0
    with tempfile.TemporaryDirectory(dir=out) as d:
        for i, s in enumerate(shards):  # one shard in memory at a time
            blob = s.read_bytes()
            t = time.perf_counter()
            with open(Path(d) / f"{i}.h5", "wb") as fh:
                fh.write(blob)
            write_s += time.perf_counter() - t
            size += len(blob)
    return {"frames": n, "read_decode_s": read_s, "write_s": write_s, "shard_mb": size / 1e6}


def read_rate(shard: Path, n: int = 40) -> float:
    """Training items per second from one shard through the p2net Dataset (one process)."""
    from p2net.data import DataConfig, ShardPairDataset
    from p2net.model.p2net import ModelConfig

    ds = ShardPairDataset([shard], DataConfig(), ModelConfig().pyramid())
    ds[0]  # open the file
    t = time.perf_counter()
    for i in range(n):
        ds[i % len(ds)]
    return n / (time.perf_counter() - t)


def bytes_and_reads(shard: Path, work: Path) -> None:
    """Shard bytes per pair and Dataset reads/s, format 2 against the same shard in 1.x."""
    from p2data import schema

    old = schema.write_version_1(shard, work / "as-version-1.h5")

    n = len(schema.ShardReader(shard))
    print(f"\n{'layout':<28} {'MB/pair':>8} {'pairs read/s':>13} {'Dataset items/s':>16}")
    for name, path in (("1.x (raw image, float depth)", old), ("2.0 (source PNG, uint16)", shard)):
        r = schema.ShardReader(path)
        r[0]
        t = time.perf_counter()
        for i in range(40):
            r[i % n]
        pairs_s = 40 / (time.perf_counter() - t)
        r.close()
        print(f"{name:<28} {path.stat().st_size / 1e6 / n:>8.3f} {pairs_s:>13.1f} "
              f"{read_rate(path):>16.1f}")
    print("pairs read/s: ShardReader[i] (image decoded, depth in metres, labels, fragment); "
          "Dataset items/s: a whole training item (full image, whole fragment, KPConv "
          "pyramid), one process")
    old.unlink()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "p2data-bench")
    ap.add_argument("--repeat", type=int, default=3,
                    help="Runs of the 1- and 2-worker kernel builds (the speed-up of each).")
    ap.add_argument("--real", type=Path, default=None,
                    help="A 7-Scenes root holding redkitchen (bench/get_real_data.sh).")
    args = ap.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    t = time.perf_counter()
    root, scene = make_scene(args.work, args.frames)
    print(f"scene {scene}: {args.frames} frames ({time.perf_counter() - t:.0f} s to make or "
          f"find)")
    cost = compile_cost(args.work)
    print(f"kernels: first run (empty numba cache) {cost['first']['warm_up_s']:.1f} s to "
          f"compile; later runs {cost['cached']['warm_up_s']:.2f} s to load the cache "
          f"(+ {cost['cached']['import_s']:.2f} s to import numba)")
    short = prefix_scene(root, scene, args.frames // 3)
    runs = [(root, short, 1, "local", "numba", 0), (root, scene, 1, "local", "numpy", 0),
            (root, scene, 2, "local", "numpy", 0)]
    for k in range(args.repeat):  # interleaved, so a busy moment hits both alike
        runs += [(root, scene, 1, "local", "numba", k), (root, scene, 2, "local", "numba", k)]
    try:
        import ray  # noqa: F401
        runs.append((root, scene, 2, "ray", "numba", 0))
    except ImportError:
        print("(ray not installed: no Ray row; pip install 'p2data[ray]')")
    if args.real is not None:
        runs += [(args.real, "redkitchen", 1, "local", "numpy", 0),
                 (args.real, "redkitchen", 1, "local", "numba", 0)]
    rows = []
    for rt, name, workers, ex, code, k in runs:  # all builds first, this process still small
        out = args.work / f"out-{name}-w{workers}-{ex}-{code}-{k}"
        r = build(rt, name, out, workers, ex, code)
        rows.append({**r, "scene": name, "workers": workers, "executor": ex, "code": code,
                     "run": k, "out": out, "root": rt})
    for r in rows:
        r.update(io_floor(r["root"], r["scene"], r["out"]))

    def base(r, workers=1, code=None):
        return next(o for o in rows if o["scene"] == r["scene"] and o["workers"] == workers
                    and o["executor"] == "local" and o["code"] == (code or r["code"])
                    and o["run"] == (r["run"] if (code or r["code"]) == r["code"] else 0))

    head = (f"{'scene':<17} {'code':>7} {'frames':>6} {'executor':>8} {'workers':>7} "
            f"{'pairs':>5} {'s':>7} {'pairs/s':>8} {'pairs/s/core':>12} {'speed-up':>8} "
            f"{'ms/pair/worker':>15} {'floor ms/pair':>14} {'ratio':>6} {'RSS main MB':>12} "
            f"{'RSS worker MB':>14} {'shard MB':>9}")
    print(head)
    print("-" * len(head))
    for r in rows:
        ms = 1000 * r["seconds"] * r["workers"] / r["pairs"]
        floor_ms = 1000 * (r["read_decode_s"] + r["write_s"]) / r["pairs"]
        workers_rss = "-" if r["workers"] == 1 or r["executor"] == "ray" else \
            f"{r['rss_workers_mb']:.0f}"
        speed = (f"{base(r)['seconds'] / r['seconds']:.2f}x" if r["workers"] > 1 else "-")
        per_core = r["pairs"] / r["seconds"] / r["workers"]
        print(f"{r['scene']:<17} {r['code']:>7} {r['frames']:>6} {r['executor']:>8} "
              f"{r['workers']:>7} {r['pairs']:>5} {r['seconds']:>7.1f} "
              f"{r['pairs'] / r['seconds']:>8.2f} {per_core:>12.2f} "
              f"{speed:>8} {ms:>15.1f} "
              f"{floor_ms:>14.1f} {ms / floor_ms:>6.1f} {r['rss_main_mb']:>12.0f} "
              f"{workers_rss:>14} {r['shard_mb']:>9.0f}")
    print("\nfloor = read + decode the same PNG/pose files + write the same shard bytes, "
          "measured in this run; ratio = ms/pair/worker / floor ms/pair; speed-up = against "
          "1 local worker of the same code (and run)")
    two = [r for r in rows if r["scene"] == scene and r["code"] == "numba"
           and r["workers"] == 2 and r["executor"] == "local"]
    ups = [base(r)["seconds"] / r["seconds"] for r in two]
    print(f"2 workers / 1 worker, kernels, {len(ups)} runs: "
          + ", ".join(f"{u:.2f}x" for u in ups)
          + f" ({sum(u >= 1.8 for u in ups)} of {len(ups)} >= 1.8x)")
    ray_rows = [r for r in rows if r["executor"] == "ray"]
    if ray_rows:
        best = min(r["seconds"] for r in two)
        print(f"local Ray / fastest 2 local workers: {ray_rows[0]['seconds'] / best:.2f}x the "
              "time")
    for name in {r["scene"] for r in rows}:
        n = [r for r in rows if r["scene"] == name and r["workers"] == 1]
        old = [r for r in n if r["code"] == "numpy"]
        new = [r for r in n if r["code"] == "numba"]
        if old and new:
            rate = [x["pairs"] / x["seconds"] for x in (old[0], new[0])]
            print(f"{name}: 1 worker {rate[0]:.2f} -> {rate[1]:.2f} pairs/s per core "
                  f"({rate[1] / rate[0]:.2f}x)")
    bytes_and_reads(sorted((rows[3]["out"] / scene).glob("*.h5"))[0], args.work)
    print(f"peak RSS of this process: "
          f"{resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB")


if __name__ == "__main__":
    main()
