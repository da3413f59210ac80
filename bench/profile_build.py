"""Where one build-pairs worker's time goes, by part, with a sampling profiler (py-spy) or
cProfile, on the cycled real redkitchen sequence of bench/build_pairs.py.

    python bench/profile_build.py --redkitchen DATA/7scenes [--frames 300]
                                  [--profiler py-spy|cprofile] [--work DIR] [--tree DIR]

Builds --frames frames with 1 worker (preset p2net) once to warm numba's cache, then again
under the profiler, and prints a table of parts (inclusive: a sample counts for every part
on its stack) and the top leaf functions. --tree runs another checkout's code (a git
worktree of an earlier commit), for a before/after table in the same session. py-spy
installs from PyPI (``pip install py-spy``); cProfile perturbs small functions more.
"""

from __future__ import annotations

import argparse
import collections
import importlib.util
import os
import pstats
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

#: (part, substrings of a stack frame that put a sample in it)
PARTS = (
    ("colour + depth PNG decode (decode_png; in the floor)", ("decode_png",)),
    ("voxel grid of each fragment (fuse_voxels)", ("fuse_voxels",)),
    ("shard writing (ShardWriter: h5py, compression, checksums)", ("ShardWriter",
                                                                  "schema/write.py")),
    ("labels' rule 4 (line_of_sight) and Visible.take", ("line_of_sight", "Visible.take")),
    ("rule 4's sampling kernel (free_rays; since issue 46 sight, rule 4 whole)",
     ("free_rays", "sight (p2data/geometry")),
    ("registration splat (splat_min)", ("splat_min",)),
    ("point colours", ("point_colors",)),
    ("back-projection", ("backproject ",)),
    ("visibility kernel (visible)", ("visible ",)),
    # (before issue 46's kernels: numpy lines 318 and 324 of the 7-Scenes reader)
    ("depth to metres (7-Scenes reader) and to the shard's units",
     ("depth_metres", "depth_units", "depth_to_units", "sevenscenes.py:318)",
      "sevenscenes.py:324)")),
    ("the manifest's sha256 of each shard", ("file_sha256",)),
)


def _cycled(data: Path, work: Path, frames: int) -> Path:
    spec = importlib.util.spec_from_file_location("bp", ROOT / "bench/build_pairs.py")
    bp = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bp)
    return bp.cycled_redkitchen(data, work, frames)[0]


def _code(root: Path, out: Path) -> str:
    return ("from p2data.config import BuildPairsConfig\n"
            "try:\n"
            "    from p2data.stages.pairs import build_pairs\n"
            "except ImportError:  # a checkout before build-pairs was one package\n"
            "    from p2data.stages.build_pairs import build_pairs\n"
            f"build_pairs(BuildPairsConfig.from_preset('p2net', root={str(root)!r}, "
            f"scene='redkitchen', out_dir={str(out)!r}, workers=1, overwrite=True, "
            "split='all'))\n")


def _py_spy(script: Path, tree: Path, work: Path, env: dict) -> tuple[collections.Counter, int]:
    spy = shutil.which("py-spy") or str(Path(sys.executable).parent / "py-spy")
    if not Path(spy).exists():
        raise SystemExit("py-spy is not installed: pip install py-spy (or --profiler cprofile)")
    raw = work / "py-spy.txt"
    subprocess.run([spy, "record", "-r", "200", "-s", "-f", "raw", "-o", str(raw), "--",
                    sys.executable, str(script)], check=True, capture_output=True, cwd=tree,
                   env=env)
    stacks: collections.Counter = collections.Counter()
    for line in raw.read_text().splitlines():
        stack, _, n = line.rpartition(" ")
        if n.isdigit():
            stacks[stack] += int(n)
    return stacks, 200


def _cprofile(script: Path, tree: Path, work: Path, env: dict) -> tuple[collections.Counter, int]:
    stats = work / "build.prof"
    subprocess.run([sys.executable, "-m", "cProfile", "-o", str(stats), str(script)],
                   check=True, capture_output=True, cwd=tree, env=env)
    # cumulative time per function as one-frame "stacks" (inclusive by construction)
    st = pstats.Stats(str(stats)).stats
    stacks: collections.Counter = collections.Counter()
    for (file, line, name), (_, _, _, cum, _) in st.items():
        stacks[f"{name} ({file}:{line})"] += int(cum * 1000)
    return stacks, 1000


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--redkitchen", type=Path, required=True,
                    help="A 7-Scenes root holding redkitchen/seq-01 (get_real_data.sh).")
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--profiler", choices=("py-spy", "cprofile"), default="py-spy")
    ap.add_argument("--work", type=Path, default=None)
    ap.add_argument("--tree", type=Path, default=ROOT,
                    help="The checkout whose code builds (default: this one).")
    args = ap.parse_args()
    work = args.work or Path(tempfile.mkdtemp(prefix="profile-build-"))
    work.mkdir(parents=True, exist_ok=True)
    tree = args.tree.resolve()
    env = {**os.environ, "PYTHONPATH": str(tree)}
    script = work / "build.py"
    script.write_text(_code(_cycled(args.redkitchen, work, args.frames), work / "out"))
    subprocess.run([sys.executable, str(script)], check=True, capture_output=True, cwd=tree,
                   env=env)  # warm numba's cache
    run = _py_spy if args.profiler == "py-spy" else _cprofile
    stacks, per_s = run(script, tree, work, env)
    if args.profiler == "py-spy":
        total = sum(stacks.values())
        hit = collections.Counter()
        leaf = collections.Counter()
        for stack, n in stacks.items():
            frames = stack.split(";")
            leaf[frames[-1]] += n
            for part, keys in PARTS:
                if any(k in f for f in frames for k in keys):
                    hit[part] += n
    else:  # cumulative time of the outermost function of each part
        total = max(n for s, n in stacks.items() if s.startswith("build_pairs "))
        hit = collections.Counter({part: max((n for s, n in stacks.items()
                                              if any(k in s for k in keys)), default=0)
                                   for part, keys in PARTS})
        leaf = stacks
    print(f"{args.profiler}, {args.frames} frames, code of {tree}: {total / per_s:.1f} s")
    print("| part | s | share |\n|---|---|---|")
    for part, _ in PARTS:
        print(f"| {part} | {hit[part] / per_s:.1f} | {100 * hit[part] / total:.0f} % |")
    print("\ntop functions:" if args.profiler == "cprofile" else "\ntop leaf frames:")
    for name, n in leaf.most_common(12):
        print(f"  {100 * n / total:5.1f} %  {name}")


if __name__ == "__main__":
    main()
