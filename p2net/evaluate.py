"""P2-Net evaluation: keypoints, mutual-nearest-neighbour matching and the paper's metrics,
for our network or for any method's features file (p2data.features).

Per pair (full fragment; the network sees the image at the checkpoint's scale, every
metric is computed at the shard's own resolution):
- keypoints (our network): hard detection (a location is kept when its arg-max channel is
  a local maximum in its neighbourhood: 3x3 pixels / first-level radius neighbours; for
  images also the SIFT-like edge elimination on that channel), then the top K by detection
  score. Image keypoints are restricted to pixels with valid registered depth (else they
  cannot be judged), point keypoints to points with a near-full radius neighbourhood (not
  on the fragment's cut). A random-keypoint baseline draws as many pixels / points
  uniformly on the same descriptor maps. A compared network (``--compare-untrained``)
  keeps at most as many keypoints per side as the trained one kept in that pair (its best
  by score): repeatability and recall grow with the count, so only equal budgets compare
  detectors. The pixel branch runs once per image and the
  point branch once per fragment (pairs that share them reuse the result).
- keypoints (a features file): as written, the top K by score (else the first K); image
  keypoints without valid depth are left out and counted.
- matching: mutual nearest neighbours in Euclidean descriptor distance (for unit
  descriptors: the largest cosine).
- metrics (thresholds are arguments and are written with the results):
  inlier ratio (a match is correct when the pixel, back-projected with the registered depth
  and the true pose, lies within 4.5 cm of the matched point); feature matching recall
  (pairs with inlier ratio > 0.5); keypoint repeatability (2 cm: image keypoints in the
  overlap that have a point keypoint within 2 cm, and point keypoints labelled visible that
  have an image keypoint within 2 cm, averaged); recall (correct matches over the image
  keypoints that have a point keypoint within 4.5 cm); registration recall (pose from
  OpenCV's solvePnPRansac on the matches, refined by Levenberg-Marquardt on its inliers;
  success when the RMSE of the pair's ground-truth points between estimated and true
  camera frames is < 5 cm) and localisation accuracy (camera centre within 5 cm and
  rotation within 5 degrees).
"""
from __future__ import annotations

import dataclasses
import json
import logging
from collections import defaultdict
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from scipy.spatial import cKDTree
from torch.utils.data import DataLoader

from p2data import features as ff
from p2data.geometry.transforms import invert_rigid, transform_points
from p2data.progress import progress
from p2net.data import POINT_FEATURES
from p2net.eval_data import EvalPairs, cloud_batch, nearest_pixel, to_shard_pixels
from p2net.matching import detect_2d, detect_3d, mutual_nn
from p2net.model.detection import score_2d
from p2net.model.p2net import ModelConfig, P2Net
from p2net.train import build_model, load_checkpoint, pick_device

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
# Metrics of one pair (pure functions on arrays)
# ---------------------------------------------------------------------------------------


def backproject_pixels(pixels: np.ndarray, depth: np.ndarray, K: np.ndarray,
                       T_fragment_camera: np.ndarray) -> np.ndarray:
    """(N, 2) pixels (u, v), integer or sub-pixel, whose nearest pixel has valid depth ->
    (N, 3) points in the fragment frame (the ray through (u, v) at that pixel's depth)."""
    px = nearest_pixel(np.asarray(pixels, np.float64))
    z = depth[px[:, 1], px[:, 0]].astype(np.float64)
    u, v = pixels[:, 0], pixels[:, 1]
    cam = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], 1)
    return transform_points(T_fragment_camera, cam)


def pair_metrics(kp2: np.ndarray, kp3: np.ndarray, matches: np.ndarray, depth: np.ndarray,
                 K: np.ndarray, T_camera_fragment: np.ndarray, points: np.ndarray,
                 gt_points: np.ndarray, th: Thresholds) -> dict:
    """Metrics of one pair from its keypoints and matches (see the module docstring).

    Args:
        kp2: (K2, 2) pixels (u, v) whose nearest pixel has valid depth.
        kp3: (K3,) point indices, or (K3, 3) positions in the fragment frame (then a keypoint
            counts as visible in the pair when a labelled point lies within half the
            repeatability distance).
        matches: (M, 2) rows into kp2 and kp3.
        depth: (H, W) registered depth; K: (3, 3); T_camera_fragment: (4, 4) true pose.
        points: (N, 3) fragment points; gt_points: (G,) indices of the pair's labelled points.
    """
    T_fc = invert_rigid(T_camera_fragment)
    X2 = backproject_pixels(kp2, depth, K, T_fc) if len(kp2) else np.zeros((0, 3))
    as_xyz = kp3.ndim == 2
    if as_xyz:
        P3 = kp3.astype(np.float64).reshape(-1, 3)
        visible = np.zeros(len(P3), bool)
        if len(P3) and len(gt_points):
            visible = cKDTree(points[gt_points]).query(
                P3, distance_upper_bound=th.repeatability_m / 2)[0] < np.inf
    else:
        P3 = points[kp3] if len(kp3) else np.zeros((0, 3))
        visible = np.isin(kp3, gt_points)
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


def pnp_pose(obj: np.ndarray, img: np.ndarray, K: np.ndarray, th: Thresholds
             ) -> np.ndarray | None:
    """T_camera_obj (4, 4) from (M, 3) points and their (M, 2) pixels by OpenCV's
    PnP-RANSAC (EPnP minimal solver, the thresholds' reprojection error and iterations),
    then Levenberg-Marquardt on the inliers; None with fewer than 6 matches or when RANSAC
    fails."""
    if len(obj) < 6:
        return None
    obj, img = obj.astype(np.float64), img.astype(np.float64)
    ok, rvec, tvec, inliers = cv2.solvePnPRansac(
        obj, img, K, None, iterationsCount=th.pnp_iterations,
        reprojectionError=th.pnp_reprojection_px, confidence=0.999, flags=cv2.SOLVEPNP_EPNP)
    if not ok:
        return None
    if inliers is not None and len(inliers) >= 6:  # least squares on the inliers
        inl = inliers[:, 0]
        rvec, tvec = cv2.solvePnPRefineLM(obj[inl], img[inl], K, None, rvec, tvec)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = cv2.Rodrigues(rvec)[0], tvec.reshape(3)
    return T


def pose_errors(T_est: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    """(camera-centre distance in m, rotation angle in degrees) between two T_camera_x."""
    c_est = -T_est[:3, :3].T @ T_est[:3, 3]
    c_true = -T_true[:3, :3].T @ T_true[:3, 3]
    cos = (np.trace(T_est[:3, :3] @ T_true[:3, :3].T) - 1) / 2
    return float(np.linalg.norm(c_est - c_true)), float(np.degrees(np.arccos(np.clip(cos, -1,
                                                                                    1))))


def _registration(X2, P3, kp2, matches, K, T_cf_true, gt_pts, th) -> dict:
    fail = {"registration_recall": 0.0, "localization_accuracy": 0.0, "rmse_m": None,
            "translation_error_m": None, "rotation_error_deg": None}
    T_est = pnp_pose(P3[matches[:, 1]], kp2[matches[:, 0]], K, th) if len(matches) else None
    if T_est is None:
        return fail
    if len(gt_pts):
        diff = transform_points(T_est, gt_pts) - transform_points(T_cf_true, gt_pts)
        rmse = float(np.sqrt((diff ** 2).sum(1).mean()))
    else:
        rmse = float("inf")
    t_err, r_err = pose_errors(T_est, T_cf_true)
    return {"registration_recall": float(rmse < th.registration_rmse_m),
            "localization_accuracy": float(t_err < th.localization_m
                                           and r_err < th.localization_deg),
            "rmse_m": rmse, "translation_error_m": t_err, "rotation_error_deg": r_err}


# ---------------------------------------------------------------------------------------
# Features of one pair: from our network, or from a features file
# ---------------------------------------------------------------------------------------


def top_keypoints(n: int, scores: np.ndarray | None, k: int) -> np.ndarray:
    """Rows kept: the k best by score (stable), else the first k."""
    if scores is None:
        return np.arange(min(n, k))
    return np.argsort(-np.asarray(scores, np.float64), kind="stable")[:k]


def score_features(im: ff.ImageFeatures, fr: ff.FragmentFeatures, item: dict,
                   th: Thresholds, k: int) -> dict:
    """Metrics of one pair from any method's keypoints and descriptors.

    At most ``k`` keypoints per side (by score, else the first). Image keypoints whose
    nearest pixel has no valid registered depth cannot be judged and are left out before
    matching (counted in ``keypoints_2d_without_depth``), as our detector never proposes
    them. Matching: mutual nearest neighbours (Euclidean).
    """
    depth = item["depth"]
    keep2 = top_keypoints(len(im.keypoints), im.scores, k)
    uv, d2 = im.keypoints[keep2], im.descriptors[keep2]
    px = nearest_pixel(uv)
    has_depth = depth[px[:, 1], px[:, 0]] > 0
    uv, d2 = uv[has_depth], d2[has_depth]
    kp3 = fr.indices if fr.indices is not None else fr.xyz
    keep3 = top_keypoints(len(kp3), fr.scores, k)
    kp3, d3 = kp3[keep3], fr.descriptors[keep3]
    m = mutual_nn(torch.from_numpy(np.ascontiguousarray(d2)),
                  torch.from_numpy(np.ascontiguousarray(d3))).numpy()
    row = pair_metrics(uv, kp3, m, depth, item["K"], item["T_camera_fragment"],
                       item["points"], item["gt_points"], th)
    row["keypoints_2d_without_depth"] = int((~has_depth).sum())
    row.update(scene=item["scene"], shard=item["shard"], pair=item["pair"])
    return row


def _first(feats, n: int):
    """The first n keypoints of Image- or FragmentFeatures (ordered by score)."""
    return dataclasses.replace(feats, **{
        k: v[:n] for k, v in vars(feats).items() if isinstance(v, np.ndarray)})


class ModelFeatures:
    """Our network as a feature extractor for evaluation.

    The pixel branch runs once per image and the point branch once per fragment (pairs
    that share them reuse the result: evaluation items come in shard order, so the last
    one is cached); hard detection gives the keypoints. ``image``/``fragment`` also return
    the dense descriptors, from which the random-keypoint baseline draws.

    Args:
        precision: ``fp32``, or ``bf16`` (autocast; on CPUs with AMX about 3x faster
            convolutions, descriptors within cosine 0.99999 of fp32's).
    """

    def __init__(self, model: P2Net, device: torch.device, th: Thresholds, keypoints: int,
                 precision: str = "fp32") -> None:
        if precision not in ("fp32", "bf16"):
            raise ValueError(f"precision must be fp32 or bf16, got {precision!r}")
        self.model = model.eval().to(device)
        # NHWC convolutions are ~1.35x faster with oneDNN on CPU (bench/eval_bench.py).
        self.model.pixel.to(memory_format=torch.channels_last)
        self.device, self.th, self.k, self.precision = device, th, keypoints, precision
        self._image: tuple[str | None, tuple] = (None, ())
        self._fragment: tuple[str | None, tuple] = (None, ())

    def _autocast(self):
        return torch.autocast(self.device.type, dtype=torch.bfloat16,
                              enabled=self.precision == "bf16")

    @torch.inference_mode()
    def image(self, item: dict, need_depth: bool = True
              ) -> tuple[ff.ImageFeatures, torch.Tensor, torch.Tensor]:
        """(features with (u, v) in the shard's pixels, (D, h, w) descriptor map, (h, w)
        bool candidate pixels: those whose shard pixel has valid depth, or every pixel
        without ``need_depth`` (localisation: a query is an RGB image)."""
        if self._image[0] == (item["image_key"], need_depth):
            return self._image[1]
        x = torch.from_numpy(item["image"])[None].to(self.device)
        x = x.contiguous(memory_format=torch.channels_last)
        if self.precision == "bf16":
            # All but the last convolution in bfloat16; the last one, the normalisation and
            # the scores in float32: bfloat16 outputs (8-bit mantissa) would tie
            # neighbouring values and change which pixels are local maxima.
            layers = self.model.pixel.net
            with self._autocast():
                x = layers[:-1](x)
            f2 = layers[-1](x.float())
            out = {"desc_2d": F.normalize(f2, dim=1), "score_2d": score_2d(f2)}
        else:
            out = self.model.image_outputs(x)
        desc, score = out["desc_2d"][0].float(), out["score_2d"][0].float()
        h, w = score.shape
        if need_depth:
            v, u = np.mgrid[0:h, 0:w]
            full = nearest_pixel(to_shard_pixels(np.stack([u.ravel(), v.ravel()], 1),
                                                 item["scale"]))
            depth = item["depth"]
            full = np.minimum(full, [depth.shape[1] - 1, depth.shape[0] - 1])
            valid = torch.from_numpy((depth[full[:, 1], full[:, 0]] > 0).reshape(h, w))
        else:
            valid = torch.ones((h, w), dtype=torch.bool)
        kp = detect_2d(desc, score, valid.to(self.device), self.k,
                       self.th.edge_ratio).cpu()
        feats = ff.ImageFeatures(
            to_shard_pixels(kp.numpy().astype(np.float64), item["scale"]),
            desc[:, kp[:, 1], kp[:, 0]].T.cpu().numpy(), score[kp[:, 1], kp[:, 0]].cpu().numpy())
        self._image = ((item["image_key"], need_depth), (feats, desc, valid))
        return self._image[1]

    @torch.inference_mode()
    def fragment(self, item: dict) -> tuple[ff.FragmentFeatures, torch.Tensor]:
        """(features with point indices, (N, D) descriptors of every point)."""
        if self._fragment[0] == item["fragment_key"]:
            return self._fragment[1]
        if item.get("cloud") is None:
            raise RuntimeError(f"{item['shard']} pair {item['pair']}: no cloud for a new "
                               f"fragment (items must come in order)")
        batch = cloud_batch(item["cloud"], self.device)
        with self._autocast():
            out = self.model.point_outputs(batch)
        desc, score = out["desc_3d"].float(), out["score_3d"].float()
        kp = detect_3d(desc, score, batch["neighbors"][0], self.k,
                       self.th.min_neighbor_fraction)
        feats = ff.FragmentFeatures(desc[kp].cpu().numpy(), indices=kp.cpu().numpy(),
                                    scores=score[kp].cpu().numpy())
        self._fragment = (item["fragment_key"], (feats, desc.cpu()))
        return self._fragment[1]

    def random(self, item: dict, n2: int, n3: int, rng: np.random.Generator
               ) -> tuple[ff.ImageFeatures, ff.FragmentFeatures]:
        """The random-keypoint baseline on the same descriptors: as many keypoints per side
        as the detector kept (repeatability and recall depend on the count), uniformly
        among the same candidates (valid-depth pixels, all points)."""
        _, dmap, valid = self.image(item)
        _, d3 = self.fragment(item)
        vv, uu = np.nonzero(valid.numpy())
        r2 = rng.choice(len(uu), size=min(n2, len(uu)), replace=False)
        r3 = rng.choice(len(d3), size=min(n3, len(d3)), replace=False)
        pix = np.stack([uu[r2], vv[r2]], 1)
        im = ff.ImageFeatures(to_shard_pixels(pix.astype(np.float64), item["scale"]),
                              dmap[:, pix[:, 1], pix[:, 0]].T.cpu().numpy())
        return im, ff.FragmentFeatures(d3[r3].numpy(), indices=r3.astype(np.int64))


# ---------------------------------------------------------------------------------------
# The evaluation step
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class EvalConfig:
    """`p2net-eval`.

    Attributes:
        shards: evaluation shards.
        checkpoint: a ``*.pt`` written by p2net-train (None: score only ``features``).
        features: a features file (p2data.features) to score beside / instead of the model.
        export_features: write the trained model's keypoints and descriptors there.
        keypoints: K per image and per fragment. out: JSON file for the results.
        compare_untrained: also evaluate the same architecture with its initial weights.
        max_pairs: evaluate at most this many pairs (None: all). seed: random baseline.
        resize: network input scale (None: the one the checkpoint was trained with).
        workers: DataLoader processes reading pairs (0: in the main process).
        precision: ``fp32`` or ``bf16`` network inference.
    """

    shards: tuple[str, ...]
    checkpoint: Path | None = None
    features: Path | None = None
    export_features: Path | None = None
    keypoints: int = 10000
    out: Path | None = None
    device: str = "auto"
    compare_untrained: bool = False
    max_pairs: int | None = None
    seed: int = 0
    resize: float | None = None
    workers: int = 0
    precision: str = "fp32"
    thresholds: Thresholds = field(default_factory=Thresholds)

    def __post_init__(self) -> None:
        if self.checkpoint is None and self.features is None:
            raise ValueError("give a --checkpoint, a --features file, or both")
        if self.checkpoint is None and (self.export_features or self.compare_untrained):
            raise ValueError("--export-features and --compare-untrained need a --checkpoint")
        if self.keypoints < 1 or self.workers < 0:
            raise ValueError(f"keypoints must be >= 1 and workers >= 0, got "
                             f"{self.keypoints} and {self.workers}")


def load_models(cfg: EvalConfig, device: torch.device
                ) -> tuple[list[tuple[str, ModelFeatures]], dict, float, str]:
    """([(name, extractor)], checkpoint, input scale, point features) of cfg.checkpoint."""
    ck = load_checkpoint(Path(cfg.checkpoint))
    mcfg = ModelConfig.from_dict(ck["model_config"])
    model = P2Net(mcfg)
    model.load_state_dict(ck["model"])
    models = [("trained", ModelFeatures(model, device, cfg.thresholds, cfg.keypoints,
                                        cfg.precision))]
    if cfg.compare_untrained:
        init = build_model(mcfg, int(ck["config"].get("seed", 0)))
        models.append(("untrained", ModelFeatures(init, device, cfg.thresholds,
                                                  cfg.keypoints, cfg.precision)))
    trained_resize = float(ck["config"].get("data", {}).get("resize", 1.0))
    features = {v: k for k, v in POINT_FEATURES.items()}[mcfg.point_in_channels]
    return models, ck, trained_resize if cfg.resize is None else cfg.resize, features


def _as_is(x):
    return x


def evaluate(cfg: EvalConfig) -> dict:
    """Score a checkpoint (and, if asked, its untrained twin) and / or a features file on
    the shards' pairs; writes cfg.out as JSON and cfg.export_features."""
    device = pick_device(cfg.device)
    models, ck, resize, point_features = ([], {}, 1.0, "ones")
    if cfg.checkpoint is not None:
        models, ck, resize, point_features = load_models(cfg, device)
    pyramid = ModelConfig.from_dict(ck["model_config"]).pyramid() if models else None
    data = EvalPairs(list(cfg.shards), resize, pyramid, point_features)
    n = len(data) if cfg.max_pairs is None else min(cfg.max_pairs, len(data))
    loader = DataLoader(torch.utils.data.Subset(data, range(n)), batch_size=None,
                        num_workers=cfg.workers, collate_fn=_as_is)
    reader = ff.FeaturesReader(cfg.features) if cfg.features is not None else None
    fname = f"{reader.method or Path(cfg.features).stem} (features file)" if reader else ""
    writer = (ff.FeaturesWriter(cfg.export_features, f"p2net {cfg.checkpoint}")
              if cfg.export_features else None)
    rows: dict[str, list[dict]] = defaultdict(list)
    missing: list[str] = []
    rng = np.random.default_rng(cfg.seed)
    written: set[str] = set()
    try:
        for item in progress(loader, n, "eval"):
            budget = None
            for name, mf in models:
                im, fr = mf.image(item)[0], mf.fragment(item)[0]
                if budget is None:
                    budget = len(im.keypoints), len(fr.indices)
                else:
                    # Compared networks keep at most the trained one's counts per side
                    # (its best by score): repeatability and recall grow with the count.
                    im, fr = _first(im, budget[0]), _first(fr, budget[1])
                rows[name].append(score_features(im, fr, item, cfg.thresholds, cfg.keypoints))
                rim, rfr = mf.random(item, len(im.keypoints), len(fr.indices), rng)
                rows[f"{name} (random keypoints)"].append(
                    score_features(rim, rfr, item, cfg.thresholds, cfg.keypoints))
                if writer is not None and name == "trained":
                    for key, write, f in ((item["image_key"], writer.write_image, im),
                                          (item["fragment_key"], writer.write_fragment, fr)):
                        if key not in written:
                            write(key, f)
                            written.add(key)
            if reader is not None:
                got = reader.pair(item["image_key"], item["fragment_key"],
                                  item["depth"].shape, len(item["points"]))
                if got is None:
                    missing.append(item["pair_key"])
                else:
                    rows[fname].append(score_features(*got, item, cfg.thresholds,
                                                      cfg.keypoints))
        if writer is not None:
            writer.close()
    except BaseException:
        if writer is not None:
            writer.__exit__(RuntimeError, None, None)
        raise
    finally:
        if reader is not None:
            _check_missing(reader, missing, n)
            reader.close()
    results = {
        "checkpoint": None if cfg.checkpoint is None else str(cfg.checkpoint),
        "features": None if cfg.features is None else str(cfg.features),
        "step": ck.get("state", {}).get("step"), "resize": resize, "precision": cfg.precision,
        "shards": [str(p) for p in data.paths], "keypoints": cfg.keypoints,
        "thresholds": asdict(cfg.thresholds),
        "missing_pairs": missing,
        "summary": {k: summarize(v) for k, v in rows.items()},
        "pairs": dict(rows),
    }
    if cfg.out is not None:
        write_json(cfg.out, results)
    return results


def write_json(path: str | Path, doc: dict) -> None:
    """Write results atomically (a temporary name, then rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(doc, indent=1))
    tmp.replace(path)


def _check_missing(reader: ff.FeaturesReader, missing: list[str], n: int) -> None:
    """Refuse a file that holds none of the pairs; report the pairs it lacks."""
    if n and len(missing) == n:
        held = reader.sample_keys()
        raise ff.FeaturesError(
            f"{reader.path}: holds features for none of the {n} pairs of these shards (e.g. "
            f"pair {missing[0]}); it holds {', '.join(held) if held else 'nothing'}: written "
            f"for other shards? write features for these (keys: docs/format.md)")
    if missing:
        log.warning("%s: no features for %d of %d pairs (left out of its rows; listed in "
                    "the results' missing_pairs), e.g. %s", reader.path, len(missing), n,
                    missing[0])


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
    width = max([34] + [len(m) for m in results["summary"]])
    head = f"{'model':<{width}} {'scene':<12} {'pairs':>5} " + " ".join(
        f"{short[m]:>7}" for m in METRICS)
    lines = [head, "-" * len(head)]
    for model, scenes in results["summary"].items():
        for sc, vals in scenes.items():
            lines.append(f"{model:<{width}} {sc:<12} {vals['pairs']:>5} "
                         + " ".join(f"{vals[m]:>7.3f}" for m in METRICS))
    th = results["thresholds"]
    lines.append(
        f"thresholds: inlier {th['inlier_m'] * 100:.1f} cm, FMR inlier ratio > "
        f"{th['fmr_inlier_ratio']}, repeatability {th['repeatability_m'] * 100:.0f} cm, "
        f"RR RMSE < {th['registration_rmse_m'] * 100:.0f} cm (PnP-RANSAC "
        f"{th['pnp_reprojection_px']} px), localisation {th['localization_m'] * 100:.0f} cm / "
        f"{th['localization_deg']:.0f} deg; keypoints per side: {results['keypoints']}")
    if results.get("missing_pairs"):
        lines.append(f"features file: no features for {len(results['missing_pairs'])} pairs "
                     f"(e.g. {results['missing_pairs'][0]})")
    return "\n".join(lines)
