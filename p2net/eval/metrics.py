"""The metrics of one (image, fragment) pair and of one localised image, pure functions
of arrays: what evaluation and localisation both use.
- matching: mutual nearest neighbours in Euclidean descriptor distance (for unit
  descriptors: the largest cosine).
- metrics (thresholds are arguments and are written with the results):
  inlier ratio (a match is correct when the pixel, back-projected with the registered
  depth and the true pose, lies within 4.5 cm of the matched point); feature matching
  recall (pairs with inlier ratio > 0.5; ``fmr_at_least``: >=); keypoint repeatability
  (2 cm: image keypoints in the overlap that have a point keypoint within 2 cm, and point
  keypoints labelled visible that have an image keypoint within 2 cm, averaged); recall
  (correct matches over the image keypoints that have a point keypoint within 4.5 cm);
  registration recall (pose from OpenCV's solvePnPRansac on the matches, refined by
  Levenberg-Marquardt on its inliers; success when the RMSE of the pair's ground-truth
  points, or with ``rmse_points fragment`` of all the fragment's points, between estimated
  and true camera frames is < 5 cm) and localisation accuracy (camera centre within 5 cm
  and rotation within 5 degrees).
The thresholds above are the ``p2net`` protocol's; ``Thresholds.of("matr")`` gives
2D3D-MATR's (p2net.eval.config.PROTOCOLS).
"""

from __future__ import annotations

import cv2
import numpy as np
import torch
from scipy.spatial import cKDTree

from p2data import features as ff
from p2data.geometry.transforms import invert_rigid, transform_points
from p2net.eval.config import Thresholds
from p2net.eval.matching import mutual_nn
from p2net.eval.pairs import nearest_pixel

METRICS = ("feature_matching_recall", "inlier_ratio", "keypoint_repeatability", "recall",
           "registration_recall", "localization_accuracy")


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
    ir = out["inlier_ratio"]
    out["feature_matching_recall"] = float(ir >= th.fmr_inlier_ratio if th.fmr_at_least
                                           else ir > th.fmr_inlier_ratio)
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
    rmse_pts = points if th.rmse_points == "fragment" else points[gt_points]
    out.update(_registration(X2, P3, kp2, matches, K, T_camera_fragment, rmse_pts, th))
    return out


#: OpenCV's flag of each Thresholds.pnp_solver.
_SOLVERS = {"epnp": cv2.SOLVEPNP_EPNP, "p3p": cv2.SOLVEPNP_P3P}


def pnp_pose(obj: np.ndarray, img: np.ndarray, K: np.ndarray, th: Thresholds
             ) -> np.ndarray | None:
    """T_camera_obj (4, 4) from (M, 3) points and their (M, 2) pixels (u, v) by OpenCV's
    PnP-RANSAC (the thresholds' minimal solver, reprojection error, iterations and
    confidence), then, with ``pnp_refine``, Levenberg-Marquardt on the inliers; None with
    fewer than ``pnp_min_matches`` matches or when RANSAC fails.

    OpenCV's RANSAC seeds its own generator with a constant on every call, so a pose is a
    function of its inputs: the same matches give the same pose here and in vision3d's
    registration_with_pnp_ransac, which the matr protocol calls as this does (P3P, zero
    distortion, confidence 0.99, no refinement)."""
    if len(obj) < th.pnp_min_matches:
        return None
    obj, img = obj.astype(np.float64), img.astype(np.float64)
    dist = np.zeros((4, 1)) if th.pnp_solver == "p3p" else None
    ok, rvec, tvec, inliers = cv2.solvePnPRansac(
        obj, img, K.astype(np.float64), dist, iterationsCount=th.pnp_iterations,
        reprojectionError=th.pnp_reprojection_px, confidence=th.pnp_confidence,
        flags=_SOLVERS[th.pnp_solver])
    if not ok:
        return None
    if th.pnp_refine and inliers is not None and len(inliers) >= 6:
        # least squares on the inliers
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


def top_keypoints(n: int, scores: np.ndarray | None, k: int) -> np.ndarray:
    """Rows kept: the k best by score (stable), else the first k."""
    if scores is None:
        return np.arange(min(n, k))
    return np.argsort(-np.asarray(scores, np.float64), kind="stable")[:k]


def score_features(im: ff.ImageFeatures, fr: ff.FragmentFeatures, item: dict,
                   th: Thresholds, k: int, sink: dict | None = None) -> dict:
    """Metrics of one pair from any method's keypoints and descriptors.

    At most ``k`` keypoints per side (by score, else the first). Image keypoints whose
    nearest pixel has no valid registered depth cannot be judged and are left out before
    matching (counted in ``keypoints_2d_without_depth``), as our detector never proposes
    them. Matching: mutual nearest neighbours (Euclidean). ``sink``, when given, receives
    the matches as scored: ``img_corr_pixels`` (M, 2) (u, v), ``img_corr_points`` (M, 3)
    the pixels back-projected with the registered depth in the camera frame,
    ``pcd_corr_points`` (M, 3) the matched points in the fragment frame.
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
    row["keypoint_budget"] = int(k)
    row.update(scene=item["scene"], sequence=item.get("sequence"),
               dataset=item.get("dataset"), shard=item["shard"], pair=item["pair"])
    if sink is not None:
        pix = uv[m[:, 0]] if len(m) else np.zeros((0, 2))
        p3 = (item["points"][kp3[m[:, 1]]] if kp3.ndim == 1 else kp3[m[:, 1]]) if len(m) \
            else np.zeros((0, 3))
        sink.update(img_corr_pixels=np.asarray(pix, np.float64),
                    img_corr_points=backproject_pixels(pix, depth, item["K"], np.eye(4))
                    if len(m) else np.zeros((0, 3)),
                    pcd_corr_points=np.asarray(p3, np.float64))
    return row
