"""Does P2-Net learn to match? Train on the earlier frames of a real sequence, evaluate on
the later frames it never saw, beside the untrained network and random keypoints.

    python bench/learn_bench.py --root DATA/7scenes --scene redkitchen --sequence seq-01 \
        --test-from 40 [--work DIR] [--variants cpu,halving,group,uniform,crop] [--steps N]

The scene is read with the 7-Scenes reader (layout ``ROOT/SCENE/seq-XX/frame-*``, split
files listing the sequence). Frames with index < --test-from are the training pairs, the
rest the held-out test pairs (shards of 10 frames, so the cut falls between shards).

Each variant trains the ``cpu`` preset of p2net-train with a few overrides and is scored by
p2net-eval on the test pairs; the untrained network (same architecture, same seed) and
random keypoints on the same descriptors are evaluated in the same run. Variants:

- ``cpu``: the preset as shipped (KPFCNN decoder, instance norm, spaced samples over
  half-resolution full images, whole fragments);
- ``batch``: BatchNorm with running statistics for evaluation;
- ``halving``: the earlier decoder (unaries to widths/2, head on width/2 channels);
- ``group``: GroupNorm over channels instead of per-channel normalisation over points;
- ``uniform``: correspondences drawn uniformly (no spacing);
- ``crop``: the earlier regime: 128 px crops of the full-resolution image with the
  fragment cut to the crop's view, uniform sampling;
- ``quarter``: quarter-resolution images and a 2.5 cm pyramid on shards built at 2.5 cm
  (the demo's recipe: a third of the step time, more context per pixel and point);
- ``quarter-photo``: ``quarter`` with ``--photometric 0.3`` (colour jitter and blur of the
  training images);
- ``quarter-fullneg``: ``quarter`` with ``--det-negatives full`` (the detector loss's
  hardest negatives over the whole image and fragment).

Prints one table (markdown) and writes WORK/learn_bench.json.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import torch

from p2data import schema
from p2data.config import BuildPairsConfig
from p2data.stages.build_pairs import build_pairs
from p2net.data import resolve_shards
from p2net.evaluate import EvalConfig, evaluate
from p2net.train import TrainConfig, read_metrics, train

VARIANTS: dict[str, dict] = {
    "cpu": {},
    "batch": {"model.norm": "batch"},
    "halving": {"model.decoder": "halving"},
    "group": {"model.norm": "group"},
    "uniform": {"data.spacing": 0.0},
    "crop": {"data.resize": 1.0, "data.crop_px": 128, "data.crop_points": True,
             "data.spacing": 0.0},
    "quarter": {"data.resize": 0.25, "model.first_voxel_m": 0.025},
    "quarter-photo": {"data.resize": 0.25, "model.first_voxel_m": 0.025,
                      "data.photometric": 0.3},
    "quarter-fullneg": {"data.resize": 0.25, "model.first_voxel_m": 0.025,
                        "loss.det_negatives": "full"},
}
METRICS = ("inlier_ratio", "feature_matching_recall", "keypoint_repeatability", "recall",
           "registration_recall")


def split_shards(root: Path, scene: str, sequence: str, test_from: int, work: Path,
                 voxel_m: float | None = None) -> tuple[list[Path], list[Path]]:
    """Build (or reuse) 10-frame shards of the sequence; split them at frame test_from.

    ``voxel_m``: fragment voxel size (None: the p2net preset's); each size has its folder.
    """
    extra = {} if voxel_m is None else {"voxel_size_m": voxel_m}
    out = work / ("pairs" if voxel_m is None else f"pairs-{voxel_m * 100:g}cm")
    build_pairs(BuildPairsConfig.from_preset("p2net", root=root, scene=scene, out_dir=out,
                                             split="all", frames_per_shard=10, workers=2,
                                             **extra))
    train_s, test_s = [], []
    for p in resolve_shards([out / scene]):
        r = schema.ShardReader(p)
        attrs = r.attrs
        r.close()
        if attrs["sequence"] != sequence:
            continue
        (test_s if attrs["frame_range"][0] >= test_from else train_s).append(p)
    if not train_s or not test_s:
        raise SystemExit(f"--test-from {test_from} leaves no train or no test shards")
    return train_s, test_s


def run_variant(name: str, train_s: list[Path], test_s: list[Path], work: Path,
                steps: int | None, keypoints: int, untrained: bool) -> dict:
    run = work / f"run-{name}"
    over = dict(VARIANTS[name])
    if steps is not None:
        # --steps means that many steps: the preset's 20 epochs would stop a long run
        # early (20 passes over 32 training pairs are 640 steps).
        over.update(steps=steps, epochs=10_000)
    cfg = TrainConfig.from_preset("cpu", shards=tuple(map(str, train_s)), out_dir=run,
                                  overwrite=True, **over)
    t = time.process_time()
    wall = time.perf_counter()
    train(cfg)
    train_s_cpu, train_wall = time.process_time() - t, time.perf_counter() - wall
    res = evaluate(EvalConfig(shards=tuple(map(str, test_s)), checkpoint=run / "last.pt",
                              keypoints=keypoints, compare_untrained=untrained,
                              out=run / "eval.json"))
    done = read_metrics(run)[-1]["step"]  # steps taken (the epochs may end a run first)
    return {"variant": name, "overrides": over, "steps": done,
            "train_wall_s": train_wall, "train_cpu_s": train_s_cpu,
            "summary": {k: v["all"] for k, v in res["summary"].items()}}


def table(results: list[dict]) -> str:
    head = ("| variant | model | pairs | IR | FMR | KRep | Recall | RR |\n"
            "|---|---|---|---|---|---|---|---|")
    rows = [head]
    for r in results:
        for model, m in r["summary"].items():
            rows.append(f"| {r['variant']} ({r['steps']} steps, {r['train_wall_s'] / 60:.1f} "
                        f"min) | {model} | {m['pairs']} | "
                        + " | ".join(f"{m[k]:.3f}" for k in METRICS) + " |")
    return "\n".join(rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--root", type=Path, required=True)
    ap.add_argument("--scene", default="redkitchen")
    ap.add_argument("--sequence", default="seq-01")
    ap.add_argument("--test-from", type=int, default=40)
    ap.add_argument("--work", type=Path, default=None)
    ap.add_argument("--variants", default="cpu")
    ap.add_argument("--steps", type=int, default=None, help="Override the preset's steps.")
    ap.add_argument("--keypoints", type=int, default=2000)
    args = ap.parse_args()
    torch.set_num_threads(2)
    work = args.work or Path(tempfile.mkdtemp(prefix="learn_bench-"))
    # The pyramid's first voxel must equal the shards' voxel size (the Dataset refuses
    # anything else): a variant that changes it trains and is scored on its own shards,
    # built once per voxel size.
    splits: dict[float | None, tuple[list[Path], list[Path]]] = {}
    results = []
    architectures: set[tuple] = set()
    for name in args.variants.split(","):
        if name not in VARIANTS:
            raise SystemExit(f"unknown variant {name!r}; choose from {', '.join(VARIANTS)}")
        voxel = VARIANTS[name].get("model.first_voxel_m")
        if voxel not in splits:
            splits[voxel] = split_shards(args.root, args.scene, args.sequence, args.test_from,
                                         work, voxel)
            print(f"train shards: {[p.name for p in splits[voxel][0]]}\n"
                  f"test shards: {[p.name for p in splits[voxel][1]]}")
        # The untrained network is the same for every variant of one architecture: it is
        # evaluated with the first variant of each.
        arch = tuple(sorted((k, v) for k, v in VARIANTS[name].items() if k.startswith("model.")))
        untrained = arch not in architectures
        architectures.add(arch)
        results.append(run_variant(name, *splits[voxel], work, args.steps, args.keypoints,
                                   untrained))
        print(table(results[-1:]), flush=True)
        (work / "learn_bench.json").write_text(json.dumps(results, indent=1))
    print("\n" + table(results))
    print(f"\nresults: {work / 'learn_bench.json'}")


if __name__ == "__main__":
    main()
