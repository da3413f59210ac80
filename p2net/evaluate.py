"""P2-Net evaluation: keypoints, mutual-nearest-neighbour matching and the paper's metrics.

Per pair (full image, full fragment):
- keypoints: hard detection (a location is kept when its arg-max channel is a local maximum
  in its neighbourhood: 3x3 pixels / first-level radius neighbours; for images also the
  SIFT-like edge elimination on that channel), then the top K by detection score. Image
  keypoints are restricted to pixels with valid registered depth (else they cannot be
  judged), point keypoints to points with a near-full radius neighbourhood (not on the
  fragment's cut). A random-keypoint baseline draws K pixels / points uniformly instead.
- matching: mutual nearest neighbours in descriptor space.
- metrics (thresholds are arguments and are written with the results):
  inlier ratio (a match is correct when the pixel, back-projected with the registered depth
  and the true pose, lies within 4.5 cm of the matched point); feature matching recall
  (pairs with inlier ratio > 0.5); keypoint repeatability (2 cm: image keypoints in the
  overlap that have a point keypoint within 2 cm, and point keypoints labelled visible that
  have an image keypoint within 2 cm, averaged); recall (correct matches over the image
  keypoints that have a point keypoint within 4.5 cm); registration recall (pose from
  OpenCV's solvePnPRansac on the matches; success when the RMSE of the pair's ground-truth
  points between estimated and true camera frames is < 5 cm) and localisation accuracy
  (camera centre within 5 cm and rotation within 5 degrees).
"""

from __future__ import annotations

import json
import logging
import sys
import time
from collections import defaultdict
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from scipy.spatial import cKDTree
from tqdm import tqdm

from p2data.geometry.transforms import invert_rigid, transform_points
from p2net.data import POINT_FEATURES, DataConfig, ShardPairDataset, collate
from p2net.model.kpconv import gather_with_shadow
from p2net.model.p2net import ModelConfig, P2Net
from p2net.train import build_model, load_checkpoint, pick_device, to_device

log = logging.getLogger(__name__)

METRICS = ("feature_matching_recall", "inlier_ratio", "keypoint_repeatability", "recall",
           "registration_recall", "localization_accuracy")


@dataclass(frozen=True)
class Thresholds:
    """All thresholds of the evaluation (stored with every result)."""

    inlier_m: float = 0.045
    fmr_inlier_ratio: float = 0.5
    repeatability_m: float = 0.02
    registration_rmse_m: float = 0.05
    localization_m: float = 0.05
    localization_deg: float = 5.0
    pnp_reprojection_px: float = 8.0
    pnp_iterations: int = 2000
    edge_ratio: float = 10.0
    #: 3D candidates need >= this fraction of the cloud's median radius-neighbour count
    #: (points on the fragment's cut are left out). 0.9 was chosen on TRAINING pairs
    #: (demo seq-01, redkitchen frames 10-19): repeatability 0.107 / 0.208 against 0.086 /
    #: 0.130 with every point a candidate (docs/benchmarks.md).
    min_neighbor_fraction: float = 0.9


# ---------------------------------------------------------------------------------------
# Keypoints and matching (pure functions on arrays / tensors)
# ---------------------------------------------------------------------------------------


def detect_2d(desc: torch.Tensor, score: torch.Tensor, valid: torch.Tensor, k: int,
              edge_ratio: float = 10.0) -> torch.Tensor:
    """Hard detection in an image.

    Args:
        desc: (D, H, W) descriptors; score: (H, W); valid: (H, W) bool allowed pixels.
        k: keypoints kept (top by score).
        edge_ratio: r of the edge test tr(H)^2 / det(H) < (r + 1)^2 / r on the arg-max channel.

    Returns:
        (K', 2) int64 (u, v), K' <= k, by descending score.
    """
    D, h, w = desc.shape
    cstar = desc.argmax(dim=0)  # (H, W)
    local_max = F.max_pool2d(desc[None], 3, stride=1, padding=1)[0]
    at = desc.gather(0, cstar[None])[0]
    is_max = at >= local_max.gather(0, cstar[None])[0]
    pad = F.pad(desc[None], (1, 1, 1, 1), mode="replicate")[0]

    def shifted(dy: int, dx: int) -> torch.Tensor:
        return pad[:, 1 + dy:1 + dy + h, 1 + dx:1 + dx + w].gather(0, cstar[None])[0]

    dxx = shifted(0, 1) - 2 * at + shifted(0, -1)
    dyy = shifted(1, 0) - 2 * at + shifted(-1, 0)
    dxy = 0.25 * (shifted(1, 1) - shifted(1, -1) - shifted(-1, 1) + shifted(-1, -1))
    det = dxx * dyy - dxy * dxy
    tr = dxx + dyy
    not_edge = (det > 0) & (tr * tr / det.clamp(min=1e-12) < (edge_ratio + 1) ** 2 / edge_ratio)
    keep = is_max & not_edge & valid
    v, u = torch.nonzero(keep, as_tuple=True)
    s = score[v, u]
    order = torch.argsort(s, descending=True, stable=True)[:k]
    return torch.stack([u[order], v[order]], dim=1)


def detect_3d(desc: torch.Tensor, score: torch.Tensor, neighbors: torch.Tensor, k: int,
              min_neighbor_fraction: float = 0.0) -> torch.Tensor:
    """Hard detection on a cloud: arg-max channel is a maximum among the radius neighbours.

    Args:
        desc: (N, D); score: (N,); neighbors: (N, H) level-0 indices (shadow = N).
        min_neighbor_fraction: points with fewer radius neighbours than this fraction of
            the cloud's median count are not candidates: they lie on the fragment's cut,
            where a truncated neighbourhood gives extreme features that no other view
            repeats (the 3D counterpart of leaving out image borders). 0 keeps every point.

    Returns:
        (K',) int64 point indices by descending score.
    """
    cstar = desc.argmax(dim=1)
    own = desc.gather(1, cstar[:, None])[:, 0]
    nb = gather_with_shadow(desc, neighbors, -torch.inf)  # (N, H, D)
    nb_c = nb.gather(2, cstar[:, None, None].expand(-1, nb.shape[1], 1))[..., 0]
    keep = own >= nb_c.max(dim=1).values
    if min_neighbor_fraction > 0:
        count = (neighbors < len(desc)).sum(dim=1).float()
        keep &= count >= min_neighbor_fraction * count.median()
    idx = torch.nonzero(keep)[:, 0]
    order = torch.argsort(score[idx], descending=True, stable=True)[:k]
    return idx[order]


def mutual_nn(a: torch.Tensor, b: torch.Tensor, chunk: int = 4096) -> torch.Tensor:
    """(M, 2) index pairs (i, j) where a_i and b_j are each other's nearest (max cosine)."""
    if len(a) == 0 or len(b) == 0:
        return torch.zeros((0, 2), dtype=torch.long)
    nn_ab = torch.cat([(a[i:i + chunk] @ b.T).argmax(1) for i in range(0, len(a), chunk)])
    nn_ba = torch.cat([(b[i:i + chunk] @ a.T).argmax(1) for i in range(0, len(b), chunk)])
    i = torch.arange(len(a))
    mutual = nn_ba[nn_ab] == i
    return torch.stack([i[mutual], nn_ab[mutual]], dim=1)


def backproject_pixels(pixels: np.ndarray, depth: np.ndarray, K: np.ndarray,
                       T_fragment_camera: np.ndarray) -> np.ndarray:
    """(N, 2) integer pixels with valid depth -> (N, 3) points in the fragment frame."""
    u, v = pixels[:, 0], pixels[:, 1]
    z = depth[v, u].astype(np.float64)
    cam = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], 1)
    return transform_points(T_fragment_camera, cam)


def pair_metrics(kp2: np.ndarray, kp3: np.ndarray, matches: np.ndarray, depth: np.ndarray,
                 K: np.ndarray, T_camera_fragment: np.ndarray, points: np.ndarray,
                 gt_points: np.ndarray, th: Thresholds) -> dict:
    """Metrics of one pair from its keypoints and matches (see the module docstring).

    Args:
        kp2: (K2, 2) int pixels (valid depth); kp3: (K3,) point indices.
        matches: (M, 2) rows into kp2 and kp3.
        depth: (H, W) registered depth; K: (3, 3); T_camera_fragment: (4, 4) true pose.
        points: (N, 3) fragment points; gt_points: (G,) indices of the pair's labelled points.
    """
    T_fc = invert_rigid(T_camera_fragment)
    X2 = backproject_pixels(kp2, depth, K, T_fc) if len(kp2) else np.zeros((0, 3))
    P3 = points[kp3] if len(kp3) else np.zeros((0, 3))
    out: dict = {"matches": int(len(matches)), "keypoints_2d": int(len(kp2)),
                 "keypoints_3d": int(len(kp3))}
    if len(matches):
        err = np.linalg.norm(X2[matches[:, 0]] - P3[matches[:, 1]], axis=1)
        correct = err < th.inlier_m
    else:
        correct = np.zeros(0, bool)
    out["inlier_ratio"] = float(correct.mean()) if len(correct) else 0.0
    out["feature_matching_recall"] = float(out["inlier_ratio"] > th.fmr_inlier_ratio)
    # Repeatability, both ways, restricted to the overlap.
    reps = []
    if len(kp2) and len(kp3):
        in_overlap = cKDTree(points).query(X2, distance_upper_bound=th.repeatability_m)[0] < np.inf
        if in_overlap.any():
            d = cKDTree(P3).query(X2[in_overlap])[0]
            reps.append(float((d < th.repeatability_m).mean()))
        visible = np.isin(kp3, gt_points)
        if visible.any():
            d = cKDTree(X2).query(P3[visible])[0]
            reps.append(float((d < th.repeatability_m).mean()))
    out["keypoint_repeatability"] = float(np.mean(reps)) if reps else 0.0
    if len(kp2) and len(kp3):
        possible = int((cKDTree(P3).query(X2)[0] < th.inlier_m).sum())
    else:
        possible = 0
    out["recall"] = float(correct.sum() / possible) if possible else 0.0
    out.update(_registration(X2, P3, kp2, matches, K, T_camera_fragment, points[gt_points], th))
    return out


def _registration(X2, P3, kp2, matches, K, T_cf_true, gt_pts, th) -> dict:
    fail = {"registration_recall": 0.0, "localization_accuracy": 0.0, "rmse_m": None,
            "translation_error_m": None, "rotation_error_deg": None}
    if len(matches) < 6:
        return fail
    obj = P3[matches[:, 1]].astype(np.float64)
    img = kp2[matches[:, 0]].astype(np.float64)
    ok, rvec, tvec, _ = cv2.solvePnPRansac(
        obj, img, K, None, iterationsCount=th.pnp_iterations,
        reprojectionError=th.pnp_reprojection_px, confidence=0.999, flags=cv2.SOLVEPNP_EPNP)
    if not ok:
        return fail
    R, _ = cv2.Rodrigues(rvec)
    T_est = np.eye(4)
    T_est[:3, :3], T_est[:3, 3] = R, tvec.reshape(3)
    if len(gt_pts):
        diff = transform_points(T_est, gt_pts) - transform_points(T_cf_true, gt_pts)
        rmse = float(np.sqrt((diff ** 2).sum(1).mean()))
    else:
        rmse = float("inf")
    c_est = -T_est[:3, :3].T @ T_est[:3, 3]
    c_true = -T_cf_true[:3, :3].T @ T_cf_true[:3, 3]
    t_err = float(np.linalg.norm(c_est - c_true))
    cos = (np.trace(T_est[:3, :3] @ T_cf_true[:3, :3].T) - 1) / 2
    r_err = float(np.degrees(np.arccos(np.clip(cos, -1, 1))))
    return {"registration_recall": float(rmse < th.registration_rmse_m),
            "localization_accuracy": float(t_err < th.localization_m
                                           and r_err < th.localization_deg),
            "rmse_m": rmse, "translation_error_m": t_err, "rotation_error_deg": r_err}


# ---------------------------------------------------------------------------------------
# The evaluation step
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class EvalConfig:
    """`p2net-eval`.

    Attributes:
        shards: evaluation shards; checkpoint: a ``*.pt`` written by p2net-train.
        keypoints: K per image and per fragment. out: JSON file for the results.
        compare_untrained: also evaluate the same architecture with its initial weights.
        max_pairs: evaluate at most this many pairs (None: all). seed: random baseline.
        resize: image scale (None: the one the checkpoint was trained with).
    """

    shards: tuple[str, ...]
    checkpoint: Path
    keypoints: int = 10000
    out: Path | None = None
    device: str = "auto"
    compare_untrained: bool = False
    max_pairs: int | None = None
    seed: int = 0
    resize: float | None = None
    thresholds: Thresholds = field(default_factory=Thresholds)


@torch.no_grad()
def evaluate_model(model: P2Net, ds: ShardPairDataset, cfg: EvalConfig, device, name: str
                   ) -> dict[str, list[dict]]:
    """Per-pair metrics for detected and random keypoints."""
    model.eval()
    rng = np.random.default_rng(cfg.seed)
    rows: dict[str, list[dict]] = {f"{name}": [], f"{name} (random keypoints)": []}
    n = len(ds) if cfg.max_pairs is None else min(cfg.max_pairs, len(ds))
    for i in progress(range(n), n, f"eval {name}"):
        item = ds[i]
        batch = to_device(collate([item]), device)
        out = model(batch)
        depth = item["depth"]
        s, j = ds.locate(i)
        _, gt_points = ds.reader(s).correspondences(j)
        scene = ds.reader(s).attrs["scene"]
        T_cf = invert_rigid(item["T_world_camera"]) @ item["T_world_fragment"]
        valid = torch.from_numpy(depth > 0).to(device)
        d2, d3 = out["desc_2d"][0], out["desc_3d"]
        kp2 = detect_2d(d2, out["score_2d"][0], valid, cfg.keypoints,
                        cfg.thresholds.edge_ratio).cpu().numpy()
        kp3 = detect_3d(d3, out["score_3d"], batch["neighbors"][0], cfg.keypoints,
                        cfg.thresholds.min_neighbor_fraction).cpu().numpy()
        # The random baseline draws as many keypoints per side as the detector kept
        # (repeatability and recall depend on the count, so only equal counts compare
        # detectors), uniformly among the same candidates (valid-depth pixels, all points).
        vv, uu = np.nonzero(depth > 0)
        r2 = rng.choice(len(uu), size=min(len(kp2), len(uu)), replace=False)
        rkp2 = np.stack([uu[r2], vv[r2]], 1)
        rkp3 = rng.choice(len(d3), size=min(len(kp3), len(d3)), replace=False)
        for key, (k2, k3) in ((name, (kp2, kp3)),
                              (f"{name} (random keypoints)", (rkp2, rkp3))):
            a = d2[:, k2[:, 1], k2[:, 0]].T if len(k2) else d2.new_zeros((0, d2.shape[0]))
            b = d3[torch.as_tensor(k3, device=device)]
            m = mutual_nn(a.cpu(), b.cpu()).numpy()
            row = pair_metrics(k2, k3, m, depth, item["K"], T_cf, item["points"].astype(
                np.float64), gt_points.astype(np.int64), cfg.thresholds)
            row.update(scene=scene, shard=str(ds.paths[s]), pair=j)
            rows[key].append(row)
    return rows


def progress(items, total: int, desc: str, every: int = 10):
    """A tqdm bar (pairs, rate, ETA) on a terminal; otherwise a log line every ``every``
    items with the rate and the time left."""
    if sys.stderr.isatty():
        yield from tqdm(items, total=total, desc=desc, unit="pair", leave=False)
        return
    t0 = time.perf_counter()
    for k, item in enumerate(items, 1):
        yield item
        if k % every == 0 or k == total:
            dt = time.perf_counter() - t0
            log.info("%s: %d/%d pairs, %.1f pairs/min, %.0f s left", desc, k, total,
                     60 * k / dt, dt / k * (total - k))


def summarize(rows: list[dict]) -> dict[str, dict]:
    """Metric means per scene and over all pairs."""
    by_scene: dict[str, list[dict]] = defaultdict(list)
    for r in rows:
        by_scene[r["scene"]].append(r)
    out = {sc: {m: float(np.mean([r[m] for r in rs])) for m in METRICS} | {"pairs": len(rs)}
           for sc, rs in sorted(by_scene.items())}
    out["all"] = {m: float(np.mean([r[m] for r in rows])) if rows else 0.0 for m in METRICS} | {
        "pairs": len(rows)}
    return out


def format_table(results: dict) -> str:
    """Printable table: one row per model and scene."""
    short = {"feature_matching_recall": "FMR", "inlier_ratio": "IR",
             "keypoint_repeatability": "KRep", "recall": "Recall",
             "registration_recall": "RR", "localization_accuracy": "Loc"}
    head = f"{'model':<34} {'scene':<12} {'pairs':>5} " + " ".join(f"{short[m]:>7}"
                                                                  for m in METRICS)
    lines = [head, "-" * len(head)]
    for model, scenes in results["summary"].items():
        for sc, vals in scenes.items():
            lines.append(f"{model:<34} {sc:<12} {vals['pairs']:>5} "
                         + " ".join(f"{vals[m]:>7.3f}" for m in METRICS))
    th = results["thresholds"]
    lines.append(
        f"thresholds: inlier {th['inlier_m'] * 100:.1f} cm, FMR inlier ratio > "
        f"{th['fmr_inlier_ratio']}, repeatability {th['repeatability_m'] * 100:.0f} cm, "
        f"RR RMSE < {th['registration_rmse_m'] * 100:.0f} cm (PnP-RANSAC "
        f"{th['pnp_reprojection_px']} px), localisation {th['localization_m'] * 100:.0f} cm / "
        f"{th['localization_deg']:.0f} deg; keypoints per side: {results['keypoints']}")
    return "\n".join(lines)


def evaluate(cfg: EvalConfig) -> dict:
    """Evaluate a checkpoint (and, if asked, its untrained twin); writes cfg.out as JSON."""
    device = pick_device(cfg.device)
    ck = load_checkpoint(Path(cfg.checkpoint))
    mcfg = ModelConfig.from_dict(ck["model_config"])
    model = P2Net(mcfg)
    model.load_state_dict(ck["model"])
    model.to(device)
    features = {v: k for k, v in POINT_FEATURES.items()}[mcfg.point_in_channels]
    # Images at the scale the network was trained at; whole fragments, no jitter.
    trained_resize = float(ck["config"].get("data", {}).get("resize", 1.0))
    resize = trained_resize if cfg.resize is None else cfg.resize
    ds = ShardPairDataset(list(cfg.shards), DataConfig(point_features=features, resize=resize,
                                                       jitter_sigma_m=0.0, crop_points=False),
                          mcfg.pyramid())
    rows = evaluate_model(model, ds, cfg, device, "trained")
    if cfg.compare_untrained:
        init = build_model(mcfg, int(ck["config"].get("seed", 0))).to(device)
        rows.update(evaluate_model(init, ds, cfg, device, "untrained"))
    results = {
        "checkpoint": str(cfg.checkpoint), "step": ck.get("state", {}).get("step"),
        "resize": resize,
        "shards": [str(p) for p in ds.paths], "keypoints": cfg.keypoints,
        "thresholds": asdict(cfg.thresholds),
        "summary": {k: summarize(v) for k, v in rows.items()},
        "pairs": rows,
    }
    if cfg.out is not None:
        Path(cfg.out).parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(cfg.out).with_name(f".{Path(cfg.out).name}.tmp")
        tmp.write_text(json.dumps(results, indent=1))
        tmp.replace(cfg.out)
    return results
