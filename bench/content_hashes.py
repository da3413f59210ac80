"""Content hashes of a fixed set of builds, to show that a change leaves shards as they were
(synthetic scenes in several layouts and presets, the real 7-Scenes and TUM samples of
tests/data), and, where a change is a format decision, exactly what it changed.

    python bench/content_hashes.py --work DIR --out hashes.json     # record
    python bench/content_hashes.py --work DIR --compare hashes.json # check: exit 1 if any differ
    python bench/content_hashes.py --work DIR --explain OLD_DIR     # what differs, value by value

--explain reads every shard of this run and the same shard of an earlier run's --work
(OLD_DIR, kept from the code before the change) through the reader, whatever their format
versions, and prints per build: the pairs, fragments and correspondences compared, which
values are identical (poses, intrinsics, images' pixels, depth, points, colours, the labels'
points) and the largest difference of those that are not (labels' pixels in px, depth
residuals in m), and the attributes whose values differ.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

import numpy as np

from p2data import schema
from p2data.config import BuildPairsConfig, SynthConfig
from p2data.stages.pairs import build_pairs
from p2data.synth import synth_scene

DATA = Path(__file__).resolve().parents[1] / "tests" / "data"


def builds(work: Path) -> dict[str, str]:
    """Name -> content hash of every shard of the builds."""
    synth = work / "synth"
    synth_scene(SynthConfig(out_dir=synth, scene="synth", num_sequences=2, frames_per_sequence=12,
                            seed=0,
                            n_clutter=40, depth_noise_sigma_m=0.001))
    synth_scene(SynthConfig(out_dir=work / "twelve", scene="room", num_sequences=2,
                            frames_per_sequence=6,
                            seed=3, layout="12scenes"))
    synth_scene(SynthConfig(out_dir=work / "varied", scene="room", variety=True,
                            layout="folder", num_sequences=2, frames_per_sequence=10, seed=11))
    runs = {
        "synth-p2net": dict(root=synth, scene="synth", split="all"),
        "synth-cross": dict(root=synth, scene="synth", split="all", preset="cross"),
        "synth-tsdf": dict(root=synth, scene="synth", split="all", preset="tsdf",
                           frames_per_fragment=6),
        "synth-cpu-2workers": dict(root=synth, scene="synth", split="all", preset="cpu",
                                   workers=2, frames_per_shard=5),
        "twelve": dict(root=work / "twelve", scene="room", dataset="12scenes", split="all"),
        "varied-folder": dict(root=work / "varied", scene="room", dataset="folder",
                              split="all"),
        "real-stairs": dict(root=DATA / "real_7scenes", scene="stairs", split="all"),
        "real-stairs-cross": dict(root=DATA / "real_7scenes", scene="stairs", split="all",
                                  preset="cross", min_overlap=0.05),
        "real-tum": dict(root=DATA / "real_tum", scene="rgbd_dataset_freiburg1_xyz",
                         dataset="tum", split="all", frames_per_fragment=1,
                         frames_per_shard=2),
    }
    out = {}
    for name, kw in runs.items():
        dst = work / "out" / name
        shutil.rmtree(dst, ignore_errors=True)
        preset = kw.pop("preset", "p2net")
        paths = build_pairs(BuildPairsConfig.from_preset(preset, out_dir=dst, **kw))
        for p in paths[:-1]:
            out[f"{name}/{p.name}"] = schema.content_hash(p)
    return out


def explain(new: Path, old: Path) -> None:
    """Value-by-value differences between the shards of two runs' --work folders."""
    exact = ("K", "T_world_camera", "image", "depth", "points", "colors", "point",
             "T_world_fragment")
    for build in sorted(p.name for p in (new / "out").iterdir()):
        for path in sorted((new / "out" / build).glob("*/*.h5")):
            before = old / "out" / build / path.relative_to(new / "out" / build)
            if not before.exists():
                print(f"{build}/{path.name}: not in {old}")
                continue
            with schema.ShardReader(before) as a, schema.ShardReader(path) as b:
                print(f"{build}/{path.name}: format {a.attrs['format_version']} -> "
                      f"{b.attrs['format_version']}; " + _differences(a, b, exact))


def _differences(a, b, exact: tuple[str, ...]) -> str:
    if len(a) != len(b) or a.sizes() != b.sizes():
        return f"DIFFERENT SIZES {a.sizes()} -> {b.sizes()}"
    same = dict.fromkeys(exact, True)
    worst = {"pixel": 0.0, "depth_residual": 0.0}
    for i in range(len(a)):
        pa, pb = a[i], b[i]
        for k in exact:
            same[k] &= np.array_equal(getattr(pa, k), getattr(pb, k))
        for k in worst:
            d = np.abs(getattr(pa, k).astype(np.float64) - getattr(pb, k).astype(np.float64))
            worst[k] = max(worst[k], float(d.max(initial=0.0)))
    attrs = sorted(k for k in set(a.attrs) | set(b.attrs) if a.attrs.get(k) != b.attrs.get(k))
    s = b.sizes()
    return (f"{s['pairs']} pairs, {s['fragments']} fragments, {s['correspondences']} labels; "
            f"identical: {', '.join(k for k in exact if same[k]) or 'none'}; "
            f"NOT identical: {', '.join(k for k in exact if not same[k]) or 'none'}; "
            f"largest |difference|: pixel {worst['pixel']:.5f} px, depth residual "
            f"{worst['depth_residual'] * 1e6:.2f} um; attributes that differ: "
            f"{', '.join(attrs) or 'none'}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--compare", type=Path, default=None)
    ap.add_argument("--explain", type=Path, default=None,
                    help="An earlier run's --work folder: print what differs, value by value.")
    args = ap.parse_args()
    got = builds(args.work)
    if args.explain:
        explain(args.work, args.explain)
    if args.out:
        args.out.write_text(json.dumps(got, indent=1, sort_keys=True))
        print(f"{len(got)} shards recorded in {args.out}")
    if args.compare:
        want = json.loads(args.compare.read_text())
        diff = sorted(k for k in set(want) | set(got) if want.get(k) != got.get(k))
        for k in diff:
            print(f"DIFFERS {k}: {want.get(k, '-')[:16]} -> {got.get(k, '-')[:16]}")
        print(f"{len(got)} shards, {len(diff)} differ from {args.compare}")
        sys.exit(1 if diff else 0)


if __name__ == "__main__":
    main()
