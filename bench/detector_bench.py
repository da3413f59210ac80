"""Does the learned detector earn its place? One checkpoint, one kind of test view, keypoint
rules side by side on the same descriptors (every rule keeps as many keypoints per side as
the shipped detector, since repeatability and recall grow with the count):

- ``detector``: the shipped rule (p2net.matching: the arg-max channel's 3x3 / radius local
  maximum, the edge test, points off the fragment's cut; then the top K by score);
- ``score top-K``: the top K by score alone (no local-maximum rule);
- ``NMS 5x5 / 2x radius``: local maxima of the score over a wider window, top K by score;
- ``local maxima, random order``: the shipped candidates, K of them drawn at random (what
  the score's ranking adds);
- ``best score per cell``: the pixel (point) of best score in every 3x3-pixel cell (cube of
  two voxels), the top K of them: spread over the view like random keypoints, chosen by the
  score within each cell;
- ``random``: K pixels with valid depth and K points drawn uniformly.

It also asks whether the score predicts which matches are right: the mutual nearest
neighbours of the random keypoints, cut into five bins by the product of their two scores,
and the inlier ratio of each bin.

    python bench/detector_bench.py --checkpoint RUN/last.pt --shards S.h5 ... [--keypoints 2000]

Prints a markdown table.
"""

from __future__ import annotations

import argparse
from collections import defaultdict

import numpy as np
import torch
import torch.nn.functional as F

from p2data import features as ff
from p2net.eval_data import EvalPairs, cloud_batch, nearest_pixel, to_shard_pixels
from p2net.extract import load_models
from p2net.matching import detect_2d, detect_3d, mutual_nn
from p2net.metrics import Thresholds, backproject_pixels, score_features
from p2net.model.p2net import ModelConfig

METRICS = ("inlier_ratio", "keypoint_repeatability", "recall", "registration_recall")


def _top(idx: np.ndarray, score: np.ndarray, k: int) -> np.ndarray:
    return idx[np.argsort(-score[idx], kind="stable")[:k]]


def rules(model, item, th: Thresholds, k: int, rng: np.random.Generator, voxel_m: float
          ) -> tuple[dict, dict]:
    """{rule: (ImageFeatures, FragmentFeatures)} and the dense maps of one pair."""
    x = torch.from_numpy(item["image"])[None]
    with torch.inference_mode():
        out = model.image_outputs(x)
        desc, score = out["desc_2d"][0], out["score_2d"][0]
        batch = cloud_batch(item["cloud"], torch.device("cpu"))
        o3 = model.point_outputs(batch)
    d3, s3 = o3["desc_3d"], o3["score_3d"]
    h, w = score.shape
    v, u = np.mgrid[0:h, 0:w]
    full = nearest_pixel(to_shard_pixels(np.stack([u.ravel(), v.ravel()], 1), item["scale"]))
    depth = item["depth"]
    full = np.minimum(full, [depth.shape[1] - 1, depth.shape[0] - 1])
    valid = (depth[full[:, 1], full[:, 0]] > 0).reshape(h, w)
    kp = detect_2d(desc, score, torch.from_numpy(valid), k, th.edge_ratio).numpy()
    kp3 = detect_3d(d3, s3, batch["neighbors"][0], k, th.min_neighbor_fraction).numpy()
    n2, n3 = len(kp), len(kp3)
    s2 = score.numpy().ravel()
    sc3 = s3.numpy()
    flat_valid = np.flatnonzero(valid.ravel())
    # NMS of the score over 5x5 pixels and over the neighbours of the second level's radius
    mx = F.max_pool2d(score[None, None], 5, stride=1, padding=2)[0, 0].numpy().ravel()
    nms5 = flat_valid[s2[flat_valid] >= mx[flat_valid]]
    nb = batch["neighbors"][0].numpy()
    padded = np.concatenate([sc3, [-np.inf]])
    nms3 = np.flatnonzero(sc3 >= padded[nb].max(1))
    cand2 = kp[:, 1] * w + kp[:, 0]
    every = detect_2d(desc, score, torch.from_numpy(valid), h * w, th.edge_ratio).numpy()
    every2 = every[:, 1] * w + every[:, 0]
    every3 = detect_3d(d3, s3, batch["neighbors"][0], len(sc3), th.min_neighbor_fraction
                       ).numpy()
    grid2 = _cell_best(np.stack([flat_valid % w, flat_valid // w], 1), s2[flat_valid], 3)
    grid3 = _cell_best(batch["points"][0].numpy(), sc3, 2 * voxel_m)
    choices = {
        "detector": (cand2, kp3),
        "best score per cell (3x3 px / 2 voxels), top-K": (
            _top(flat_valid[grid2], s2, n2), _top(grid3, sc3, n3)),
        "local maxima, random order": (
            rng.choice(every2, size=min(n2, len(every2)), replace=False),
            rng.choice(every3, size=min(n3, len(every3)), replace=False)),
        "score top-K": (_top(flat_valid, s2, n2), _top(np.arange(len(sc3)), sc3, n3)),
        "NMS 5x5 / radius, top-K": (_top(nms5, s2, n2), _top(nms3, sc3, n3)),
        "random": (rng.choice(flat_valid, size=min(n2, len(flat_valid)), replace=False),
                   rng.choice(len(sc3), size=min(n3, len(sc3)), replace=False)),
    }
    out_f = {}
    dmap = desc.numpy().reshape(desc.shape[0], -1)
    d3n = d3.numpy()
    for name, (i2, i3) in choices.items():
        uv = np.stack([i2 % w, i2 // w], 1).astype(np.float64)
        out_f[name] = (ff.ImageFeatures(to_shard_pixels(uv, item["scale"]), dmap[:, i2].T,
                                        s2[i2]),
                       ff.FragmentFeatures(d3n[i3], indices=i3.astype(np.int64),
                                           scores=sc3[i3]))
    return out_f, {"s2": s2, "s3": sc3, "w": w, "rand": choices["random"]}


def _cell_best(xyz: np.ndarray, score: np.ndarray, cell: float) -> np.ndarray:
    """Rows of ``xyz`` (N, 2 or 3) that hold the best score of their cell (a grid of side
    ``cell``): keypoints spread like random ones, chosen by the score within a cell."""
    keys = np.floor(np.asarray(xyz, np.float64) / cell).astype(np.int64)
    order = np.lexsort((-score, *keys.T[::-1]))
    k = keys[order]
    first = np.ones(len(k), bool)
    first[1:] = (k[1:] != k[:-1]).any(axis=1)
    return order[first]


def calibration(f: tuple, dense: dict, item: dict, th: Thresholds) -> list[tuple[float, bool]]:
    """(score product, correct) of the random keypoints' mutual nearest neighbours."""
    im, fr = f
    m = mutual_nn(torch.from_numpy(np.ascontiguousarray(im.descriptors)),
                  torch.from_numpy(np.ascontiguousarray(fr.descriptors))).numpy()
    if not len(m):
        return []
    from p2data.geometry.transforms import invert_rigid

    X2 = backproject_pixels(im.keypoints[m[:, 0]], item["depth"], item["K"],
                            invert_rigid(item["T_camera_fragment"]))
    P3 = item["points"][fr.indices[m[:, 1]]]
    ok = np.linalg.norm(X2 - P3, axis=1) < th.inlier_m
    prod = im.scores[m[:, 0]] * fr.scores[m[:, 1]]
    return list(zip(prod.tolist(), ok.tolist(), strict=True))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--shards", nargs="+", required=True)
    ap.add_argument("--keypoints", type=int, default=2000)
    ap.add_argument("--max-pairs", type=int, default=None)
    ap.add_argument("--label", default="")
    args = ap.parse_args()
    torch.set_num_threads(2)
    th = Thresholds()
    models, ck, resize, pf = load_models(args.checkpoint, torch.device("cpu"), th,
                                         args.keypoints)
    model = models[0][1].model
    model.pixel.to(memory_format=torch.contiguous_format)
    pyr = ModelConfig.from_dict(ck["model_config"]).pyramid()
    data = EvalPairs(args.shards, resize, pyr, pf)
    n = len(data) if args.max_pairs is None else min(args.max_pairs, len(data))
    rows: dict[str, list[dict]] = defaultdict(list)
    cal: list[tuple[float, bool]] = []
    rng = np.random.default_rng(0)
    data.new_fragment = lambda i: True  # every item with its cloud (no reuse here)
    for i in range(n):
        item = data[i]
        feats, dense = rules(model, item, th, args.keypoints, rng, pyr.first_voxel_m)
        for name, f in feats.items():
            rows[name].append(score_features(*f, item, th, args.keypoints))
        cal += calibration(feats["random"], dense, item, th)
    print(f"{args.label} {n} pairs, {args.checkpoint}")
    print("| rule | " + " | ".join(METRICS) + " |\n|---|" + "---|" * len(METRICS))
    for name, rs in rows.items():
        print(f"| {name} | " + " | ".join(f"{np.mean([r[m] for r in rs]):.3f}"
                                          for m in METRICS) + " |")
    if cal:
        prod = np.array([c[0] for c in cal])
        ok = np.array([c[1] for c in cal])
        edges = np.quantile(prod, [0, 0.2, 0.4, 0.6, 0.8, 1.0])
        print("\nrandom keypoints' matches by score product quintile (low -> high): inlier "
              "ratio " + ", ".join(
                  f"{ok[(prod >= a) & (prod <= b)].mean():.3f}"
                  for a, b in zip(edges[:-1], edges[1:], strict=True))
              + f" ({len(ok)} matches)")


if __name__ == "__main__":
    main()
