"""Benchmark `p2data build-pairs` at the scale users run it, against the I/O floor measured
in the same run.

    python bench/build_pairs.py [--tum DATA/tum] [--redkitchen DATA/7scenes] [--frames 1000]
                                [--work DIR] [--repeat 3] [--only-real]

Builds, in fresh processes with the p2net preset: a whole synthetic sequence of --frames
frames (7-Scenes layout, made once and cached in --work) and its first fifth; with --tum
the whole real TUM RGB-D freiburg1_xyz sequence (798 frames; bench/get_real_data.sh); with
--redkitchen a real 7-Scenes sequence of --frames frames: the 50 public frames of
redkitchen seq-01 (get_real_data.sh) cycled (frame i is public frame 8 + i mod 50, linked,
not copied), since no whole 7-Scenes sequence is public outside the original download.
--only-real leaves out the synthetic sequence and its variant rows.
Each with 1 worker and with 2 (--repeat times each, interleaved, so every run has its own
speed-up), plus, on the synthetic sequence, 2 workers the way builds ran before (chunks as
the units of work, the main process writing every shard: P2DATA_BUILD_UNITS=chunks; and
spawned workers: P2DATA_WORKER_START=spawn) and local Ray. Prints, side by side: seconds,
pairs/s, ms per pair per worker, the I/O floor (read + decode the same input files, write
the same shard bytes) and the ratio to it, CPU seconds of the main process and of the
workers, peak RSS of the main process and of a worker, and the fixed and per-frame cost
(fitted on the sequence and its first fifth).
"""

from __future__ import annotations

import argparse
import json
import os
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
t0 = time.perf_counter()
from p2data.config import BuildPairsConfig
from p2data.stages.pairs import build_pairs
dataset, root, scene, out, workers, executor = sys.argv[1:7]
t = time.perf_counter()
paths = build_pairs(BuildPairsConfig.from_preset(
    "p2net", dataset=dataset, root=root, scene=scene, out_dir=out, workers=int(workers),
    overwrite=True, executor=executor, split="all"))
dt = time.perf_counter() - t
m = json.load(open(paths[-1]))["scenes"][scene]["all"]
shards = [s["build"] for s in m["shards"] if isinstance(s["build"], dict)]
hwm = [l for l in open("/proc/self/status") if l.startswith("VmHWM")][0].split()[1]
print(json.dumps({"seconds": dt, "import_s": t - t0, "pairs": m["totals"]["pairs"],
                  "shards": len(m["shards"]), "rss_main_mb": int(hwm) / 1024,
                  "cpu_main_s": time.process_time(),
                  "cpu_units_s": sum(s["cpu_seconds"] for s in shards),
                  "rss_unit_mb": max(s["peak_rss_mb"] for s in shards)}))
"""


def make_scene(work: Path, frames: int) -> tuple[Path, str]:
    from p2data.config import SynthConfig
    from p2data.synth import synth_scene

    root = work / "7scenes"
    scene = f"bench{frames}"
    synth_scene(SynthConfig(out_dir=root, scene=scene, num_sequences=1, frames_per_sequence=frames,
                            seed=3))
    return root, scene


def cycled_redkitchen(data: Path, work: Path, frames: int) -> tuple[Path, str]:
    """A 7-Scenes root in ``work`` whose redkitchen seq-01 holds ``frames`` frames: the 50
    real ones of ``data/redkitchen/seq-01`` (frames 8-57) again and again (symlinks)."""
    src = data / "redkitchen" / "seq-01"
    real = sorted(int(p.name[6:12]) for p in src.glob("frame-*.pose.txt"))
    if not real:
        raise SystemExit(f"{src}: no frames (run bench/get_real_data.sh DATA first)")
    root = work / f"redkitchen-cycled-{frames}"
    seq = root / "redkitchen" / "seq-01"
    if not seq.exists() or len(list(seq.glob("*.pose.txt"))) != frames:
        shutil.rmtree(root, ignore_errors=True)
        seq.mkdir(parents=True)
        for i in range(frames):
            j = real[i % len(real)]
            for kind in ("color.png", "depth.png", "pose.txt"):
                (seq / f"frame-{i:06d}.{kind}").symlink_to(src / f"frame-{j:06d}.{kind}")
        (root / "redkitchen" / "TrainSplit.txt").write_bytes(b"sequence1\r\n")
        (root / "redkitchen" / "TestSplit.txt").write_bytes(b"")
    return root, "redkitchen"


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


def build(dataset: str, root: Path, scene: str, out: Path, workers: int,
          executor: str = "local", env: dict | None = None) -> dict:
    env = {**os.environ, "PYTHONPATH": str(ROOT), **(env or {})}
    r = subprocess.run([sys.executable, "-c", CHILD, dataset, str(root), scene, str(out),
                        str(workers), executor], capture_output=True, text=True, env=env)
    if r.returncode:
        raise SystemExit(r.stderr[-3000:])
    return json.loads(r.stdout.strip().splitlines()[-1])


def input_files(dataset: str, root: Path, scene: str) -> list[tuple[Path, int]]:
    """(file, imread flag) of every input the build reads (pose files: flag -1)."""
    if dataset == "tum":
        d = root / scene
        out = [(d / n, -1) for n in ("rgb.txt", "depth.txt", "groundtruth.txt")]
        out += [(p, cv2.IMREAD_COLOR) for p in sorted((d / "rgb").glob("*.png"))]
        return out + [(p, cv2.IMREAD_UNCHANGED) for p in sorted((d / "depth").glob("*.png"))]
    seq = root / scene / "seq-01"
    out = []
    for pose in sorted(seq.glob("*.pose.txt")):
        stem = pose.name[: -len(".pose.txt")]
        out += [(pose, -1), (seq / f"{stem}.depth.png", cv2.IMREAD_UNCHANGED),
                (seq / f"{stem}.color.png", cv2.IMREAD_COLOR)]
    return out


def io_floor(dataset: str, root: Path, scene: str, out: Path) -> dict:
    """Read + decode every input file of the build; write the shards' bytes again."""
    t = time.perf_counter()
    for path, flag in input_files(dataset, root, scene):
        data = path.read_bytes()
        if flag != -1:
            cv2.imdecode(np.frombuffer(data, np.uint8), flag)
    read_s = time.perf_counter() - t
    shards = sorted((out / scene).glob("*.h5"))
    write_s, size = 0.0, 0
    with tempfile.TemporaryDirectory(dir=out) as d:
        for i, s in enumerate(shards):  # one shard in memory at a time
            blob = s.read_bytes()
            t = time.perf_counter()
            with open(Path(d) / f"{i}.h5", "wb") as fh:
                fh.write(blob)
                fh.flush()
                os.fsync(fh.fileno())
            write_s += time.perf_counter() - t
            size += len(blob)
    return {"read_decode_s": read_s, "write_s": write_s, "shard_mb": size / 1e6}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=1000)
    ap.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "p2data-bench")
    ap.add_argument("--repeat", type=int, default=3,
                    help="Runs of the 1- and 2-worker builds of each sequence.")
    ap.add_argument("--tum", type=Path, default=None,
                    help="A TUM root holding rgbd_dataset_freiburg1_xyz (get_real_data.sh).")
    ap.add_argument("--redkitchen", type=Path, default=None,
                    help="A 7-Scenes root holding redkitchen/seq-01 (get_real_data.sh): "
                         "its 50 frames cycled to --frames.")
    ap.add_argument("--only-real", action="store_true",
                    help="Only the real sequences (--tum, --redkitchen).")
    args = ap.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    seqs, runs = [], []
    if not args.only_real:
        t = time.perf_counter()
        root, scene = make_scene(args.work, args.frames)
        print(f"scene {scene}: {args.frames} frames ({time.perf_counter() - t:.0f} s to make "
              f"or find)")
        short = prefix_scene(root, scene, args.frames // 5)
        seqs.append(("7scenes", root, scene))
        runs += [("7scenes", root, short, 1, "local", {}, 0),
                 ("7scenes", root, short, 2, "local", {}, 0)]
    if args.redkitchen is not None:
        seqs.append(("7scenes", *cycled_redkitchen(args.redkitchen, args.work, args.frames)))
    if args.tum is not None:
        seqs.append(("tum", args.tum, "rgbd_dataset_freiburg1_xyz"))
    if not seqs:
        raise SystemExit("--only-real needs --tum or --redkitchen")
    for k in range(args.repeat):  # interleaved, so a busy moment hits both alike
        for ds, rt, name in seqs:
            runs += [(ds, rt, name, 1, "local", {}, k), (ds, rt, name, 2, "local", {}, k)]
    if not args.only_real:
        runs += [("7scenes", root, scene, 2, "local", {"P2DATA_BUILD_UNITS": "chunks"}, 0),
                 ("7scenes", root, scene, 2, "local", {"P2DATA_WORKER_START": "spawn"}, 0)]
        try:
            import ray  # noqa: F401
            runs.append(("7scenes", root, scene, 2, "ray", {}, 0))
        except ImportError:
            print("(ray not installed: no Ray row; pip install 'p2data[ray]')")
    rows = []
    for ds, rt, name, workers, ex, env, k in runs:
        out = args.work / f"out-{name}-w{workers}-{ex}-{'-'.join(env.values()) or 'auto'}-{k}"
        r = build(ds, rt, name, out, workers, ex, env)
        mode = "ray" if ex == "ray" else (env.get("P2DATA_BUILD_UNITS") or
                                          env.get("P2DATA_WORKER_START") or "auto")
        rows.append({**r, "dataset": ds, "scene": name, "workers": workers, "mode": mode,
                     "run": k, "out": out, "root": rt})
        print(f"  {name} {workers} workers {mode} run {k}: {r['seconds']:.1f} s", flush=True)
    floors = {}
    for r in rows:
        key = (str(r["root"]), r["scene"])
        if key not in floors:
            floors[key] = io_floor(r["dataset"], r["root"], r["scene"], r["out"])
        r.update(floors[key])
    table(rows)
    if not args.only_real:
        fixed_and_per_frame(rows, scene, short, args.frames)


def table(rows: list[dict]) -> None:
    def one_worker(r):
        return next(o for o in rows if o["scene"] == r["scene"] and o["workers"] == 1
                    and o["run"] == r["run"])

    print("\n| sequence | workers | units | run | pairs | shards | MB/pair | s | pairs/s | "
          "speed-up | ms/pair/worker | floor ms/pair | ratio | CPU main s | CPU units s | "
          "RSS main MB | RSS unit process MB |\n" + "|---" * 17 + "|")
    for r in rows:
        ms = 1000 * r["seconds"] * r["workers"] / r["pairs"]
        floor_ms = 1000 * (r["read_decode_s"] + r["write_s"]) / r["pairs"]
        speed = f"{one_worker(r)['seconds'] / r['seconds']:.2f}x" if r["workers"] > 1 else "-"
        print(f"| {r['scene']} | {r['workers']} | {r['mode']} | {r['run']} | "
              f"{r['pairs']} | {r['shards']} | {r['shard_mb'] / r['pairs']:.3f} | "
              f"{r['seconds']:.1f} | "
              f"{r['pairs'] / r['seconds']:.2f} | {speed} | {ms:.1f} | {floor_ms:.1f} | "
              f"{ms / floor_ms:.1f} | {r['cpu_main_s']:.1f} | {r['cpu_units_s']:.1f} | "
              f"{r['rss_main_mb']:.0f} | {r['rss_unit_mb']:.0f} |")
    print("\nfloor = read + decode the same input files + write the same shard bytes (fsync), "
          "measured in this run; ratio = ms/pair/worker / floor ms/pair; CPU units = CPU "
          "seconds of the units' work as the shards record it (the workers', or this "
          "process's with 1 worker); RSS unit process = the peak of a process that built a "
          "shard")
    for scene in sorted({r["scene"] for r in rows}):
        ups = [one_worker(r)["seconds"] / r["seconds"] for r in rows
               if r["scene"] == scene and r["workers"] == 2 and r["mode"] == "auto"]
        if ups:
            print(f"{scene}: 2 workers / 1 worker: " + ", ".join(f"{u:.2f}x" for u in ups)
                  + f" ({sum(u >= 1.8 for u in ups)} of {len(ups)} >= 1.8x)")


def fixed_and_per_frame(rows: list[dict], scene: str, short: str, frames: int) -> None:
    """time = fixed + frames x per-frame, from the sequence and its first fifth."""
    for workers in (1, 2):
        t_long = np.median([r["seconds"] for r in rows if r["scene"] == scene
                            and r["workers"] == workers and r["mode"] == "auto"])
        t_short = next(r["seconds"] for r in rows if r["scene"] == short
                       and r["workers"] == workers)
        per = (t_long - t_short) / (frames - frames // 5)
        print(f"{workers} worker(s): fixed {t_short - per * (frames // 5):.1f} s + "
              f"{1000 * per:.1f} ms per frame (fitted on {frames // 5} and {frames} frames)")


if __name__ == "__main__":
    main()
