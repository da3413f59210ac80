"""Does the learned detector earn its place? Checkpoints scored on one kind of test view
with the hard-detection rules side by side, at K per image area, each beside random
keypoints at the same counts (repeatability and recall grow with the count):

- ``normalised, argmax + cut``: the detector shipped before issue 36: detection on the
  L2-normalised descriptors, only the arg-max channel's local maximum, in 3D only points
  with >= 0.9 of the median neighbour count (off the fragment's cut);
- ``raw, argmax + cut``: the same on the raw feature maps;
- ``raw, argmax``: without the cut;
- ``raw, any-channel``: the official d3f.py rule (a point where any channel is a local
  maximum), every point a candidate (what p2net-eval ships);
- ``raw, any-channel + cut``.

2D is the same rule in all raw rows (arg-max channel, 3x3, edge test on the raw map). K
is a share of the network input's pixels (``--shares``), the same K for the fragment (as
the official evaluation keeps 10000 per image and per cloud). Each row says how many
candidates the rule had per image and per fragment: where they are fewer than K the
score ranks nothing.

    python bench/detector_bench.py --checkpoint RUN/last.pt [RUN2/last.pt ...] \\
        --shards S.h5 ... [--shares 0.01,0.02,0.03] [--label NAME] [--json OUT.json]

Prints a markdown table per checkpoint.
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch

from p2data import features as ff
from p2net.eval.config import Thresholds
from p2net.eval.extract import load_models
from p2net.eval.metrics import score_features
from p2net.eval.pairs import EvalPairs, cloud_batch, nearest_pixel, to_shard_pixels
from p2net.model.config import keypoint_budget
from p2net.model.keypoints import candidates_2d, candidates_3d
from p2net.model.p2net import ModelConfig

METRICS = ("inlier_ratio", "keypoint_repeatability", "recall", "registration_recall")
SHORT = {"inlier_ratio": "IR", "keypoint_repeatability": "KRep", "recall": "Recall",
         "registration_recall": "RR"}
#: rule -> (detect on normalised maps, 3D rule, min_neighbor_fraction)
RULES = {
    "normalised, argmax + cut": (True, "argmax", 0.9),
    "raw, argmax + cut": (False, "argmax", 0.9),
    "raw, argmax": (False, "argmax", 0.0),
    "raw, any-channel": (False, "any-channel", 0.0),
    "raw, any-channel + cut": (False, "any-channel", 0.9),
}


def dense(model, item: dict) -> dict:
    """The pair's raw and normalised maps, scores and valid pixels (network resolution)."""
    x = torch.from_numpy(item["image"])[None]
    with torch.inference_mode():
        o2 = model.image_outputs(x)
        batch = cloud_batch(item["cloud"], torch.device("cpu"))
        o3 = model.point_outputs(batch)
    h, w = o2.score_2d.shape[1:]
    v, u = np.mgrid[0:h, 0:w]
    full = nearest_pixel(to_shard_pixels(np.stack([u.ravel(), v.ravel()], 1), item["scale"]))
    depth = item["depth"]
    full = np.minimum(full, [depth.shape[1] - 1, depth.shape[0] - 1])
    valid = torch.from_numpy((depth[full[:, 1], full[:, 0]] > 0).reshape(h, w))
    return {"f2": o2.feat_2d[0], "d2": o2.desc_2d[0], "s2": o2.score_2d[0],
            "f3": o3.feat_3d, "d3": o3.desc_3d, "s3": o3.score_3d,
            "nb": batch["neighbors"][0], "valid": valid, "hw": (h, w)}


def features(m: dict, item: dict, i2: np.ndarray, i3: np.ndarray, scored: bool
             ) -> tuple[ff.ImageFeatures, ff.FragmentFeatures]:
    """Features of flat pixel indices i2 and point indices i3 (ordered by score)."""
    w = m["hw"][1]
    uv = np.stack([i2 % w, i2 // w], 1).astype(np.float64)
    d2 = m["d2"].flatten(1)[:, torch.from_numpy(i2)].T.numpy()
    s2 = m["s2"].flatten()[torch.from_numpy(i2)].numpy() if scored else None
    s3 = m["s3"][torch.from_numpy(i3)].numpy() if scored else None
    return (ff.ImageFeatures(to_shard_pixels(uv, item["scale"]), d2, s2),
            ff.FragmentFeatures(m["d3"][torch.from_numpy(i3)].numpy(), indices=i3, scores=s3))


def rule_keypoints(m: dict, rule: str, k: int, th: Thresholds
                   ) -> tuple[np.ndarray, np.ndarray, int, int]:
    """(flat pixel indices, point indices, 2D candidates, 3D candidates) of a rule at K."""
    normalised, rule_3d, cut = RULES[rule]
    f2, f3 = (m["d2"], m["d3"]) if normalised else (m["f2"], m["f3"])
    v, u = candidates_2d(f2, m["valid"], th.edge_ratio)
    c3 = candidates_3d(f3, m["nb"], cut, rule_3d)
    flat = (v * m["hw"][1] + u).numpy()
    s2 = m["s2"].flatten().numpy()
    s3 = m["s3"].numpy()
    i2 = flat[np.argsort(-s2[flat], kind="stable")[:k]]
    i3 = c3.numpy()[np.argsort(-s3[c3.numpy()], kind="stable")[:k]]
    return i2, i3.astype(np.int64), len(flat), len(c3)


def score_checkpoint(ckpt: str, shards: list[str], shares: list[float], max_pairs: int | None
                     ) -> dict:
    th = Thresholds()
    models, ck, inputs = load_models(ckpt, torch.device("cpu"), th, None)
    model = models[0][1].model
    model.pixel.to(memory_format=torch.contiguous_format)
    pyr = ModelConfig.from_dict(ck["model_config"]).pyramid()
    data = EvalPairs(shards, pyr, inputs)
    data.new_fragment = lambda i: True  # every item with its cloud (no reuse here)
    n = len(data) if max_pairs is None else min(max_pairs, len(data))
    rows: dict[tuple[str, float, str], list[dict]] = defaultdict(list)
    rng = np.random.default_rng(0)
    for i in range(n):
        item = data[i]
        m = dense(model, item)
        k_of = {s: keypoint_budget(None, s, *m["hw"]) for s in shares}
        flat_valid = np.flatnonzero(m["valid"].numpy().ravel())
        for share, k in k_of.items():
            for rule in RULES:
                i2, i3, c2, c3 = rule_keypoints(m, rule, k, th)
                r = score_features(*features(m, item, i2, i3, True), item, th, k)
                r.update(candidates_2d=c2, candidates_3d=c3, k=k)
                rows[(rule, share, "detector")].append(r)
                r2 = rng.choice(flat_valid, size=min(len(i2), len(flat_valid)), replace=False)
                r3 = rng.choice(len(m["s3"]), size=min(len(i3), len(m["s3"])), replace=False)
                rows[(rule, share, "random")].append(score_features(
                    *features(m, item, r2, r3.astype(np.int64), False), item, th, k))
    out = {}
    for (rule, share, kind), rs in rows.items():
        agg = {k: float(np.mean([r[k] for r in rs])) for k in METRICS}
        for k in ("keypoints_2d", "keypoints_3d", "candidates_2d", "candidates_3d", "k"):
            if k in rs[0]:
                agg[k] = float(np.mean([r[k] for r in rs]))
        out.setdefault(f"{rule} @ {share:g}", {})[kind] = agg
    return {"checkpoint": ckpt, "step": ck.get("state", {}).get("step"), "pairs": n,
            "rows": out}


def table(res: dict, label: str) -> str:
    head = ("| rule @ K share | K | candidates 2D / 3D | kept 2D / 3D | "
            + " | ".join(SHORT[m] for m in METRICS) + " | random " + " | random ".join(
                SHORT[m] for m in METRICS) + " |")
    lines = [f"{label} {res['pairs']} pairs, {res['checkpoint']} (step {res['step']})", "",
             head, "|---" * (4 + 2 * len(METRICS)) + "|"]
    for name, r in res["rows"].items():
        d, rnd = r["detector"], r["random"]
        lines.append(
            f"| {name} | {d['k']:.0f} | {d['candidates_2d']:.0f} / {d['candidates_3d']:.0f} | "
            f"{d['keypoints_2d']:.0f} / {d['keypoints_3d']:.0f} | "
            + " | ".join(f"{d[m]:.3f}" for m in METRICS) + " | "
            + " | ".join(f"{rnd[m]:.3f}" for m in METRICS) + " |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", nargs="+", required=True)
    ap.add_argument("--shards", nargs="+", required=True)
    ap.add_argument("--shares", default="0.01,0.02,0.03")
    ap.add_argument("--max-pairs", type=int, default=None)
    ap.add_argument("--label", default="")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    torch.set_num_threads(2)
    shares = [float(s) for s in args.shares.split(",")]
    results = []
    for ck in args.checkpoint:
        res = score_checkpoint(ck, args.shards, shares, args.max_pairs)
        results.append(res)
        print(table(res, args.label) + "\n", flush=True)
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
