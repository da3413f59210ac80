"""Hard detection (the paper's Sec. 3.2, the official evaluation's rules): the keypoints of an
image and of a cloud from the raw feature maps, ranked by a detection score, and K as a
share of the image's pixels. Pure functions on tensors (any device); memory stays bounded by
chunking."""

from __future__ import annotations

import numpy as np
import torch

from p2net.model.config import (  # noqa: F401 (K, with the rules, is detection's API)
    BORDER_PX,
    DEFAULT_KEYPOINT_SHARE,
    RULES_3D,
    SHADOWS_3D,
    keypoint_budget,
)


def detect_2d(feat: torch.Tensor, score: torch.Tensor, valid: torch.Tensor, k: int,
              edge_ratio: float = 10.0, border: int = BORDER_PX, nms_px: float = 0.0
              ) -> torch.Tensor:
    """Hard detection in an image (the paper's Sec. 3.2; the official ``pixel_hard_selection``).

    A pixel is a candidate when it lies ``border`` px or more from the image's edge, its
    arg-max channel c* is a local maximum of channel c* in its 3x3 window and passes the edge
    test tr(H)^2 / det(H) <= (r + 1)^2 / r, det(H) > 0 on c* (H from 3x3 finite differences
    that read 0 outside the image, as the official zero-padded convolutions). ``feat`` is the
    **raw** feature map (before L2 normalisation), as the paper and the official d2f.py
    detect on: normalising divides every channel of a pixel by that pixel's norm, which
    keeps c* but moves the local maxima between pixels.

    Args:
        feat: (D, H, W) raw features; score: (H, W); valid: (H, W) bool allowed pixels.
        k: keypoints kept (top by score).
        edge_ratio: r of the edge test.
        border: frame of pixels left out (the official 5; 0: none).
        nms_px: keypoints spread by :func:`spread` over this radius in pixels (0: the
            official ranking by score alone).

    Returns:
        (K', 2) int64 (u, v), K' <= k, by descending score (with ``nms_px``: the
        keypoints that survive the suppression first).
    """
    v, u = candidates_2d(feat, valid, edge_ratio, border)
    order = torch.argsort(score[v, u], descending=True, stable=True)
    if nms_px > 0:
        order = spread(torch.stack([u, v], 1)[order].double(), nms_px, order)
    order = order[:k]
    return torch.stack([u[order], v[order]], dim=1)


def spread(xy: torch.Tensor, radius: float, order: torch.Tensor) -> torch.Tensor:
    """Greedy non-maximum suppression: ``order`` (candidates by descending score, their
    positions ``xy`` (M, 2 or 3) in that order) rearranged so that the candidates with no
    better-scored survivor within ``radius`` come first, each group in score order.

    The suppressed candidates follow, so K stays filled when fewer survive; the first
    survivors are the keypoints a detector ranked by score alone would keep, but never two
    within ``radius`` of each other: they spread over the image or the fragment instead of
    crowding where the score is high (docs/p2net.md, "What the detector's score knows").
    """
    from scipy.spatial import cKDTree

    pts = xy.detach().cpu().numpy()
    if len(pts) == 0:
        return order
    near = cKDTree(pts).query_ball_point(pts, r=radius)
    gone = np.zeros(len(pts), bool)
    kept = np.zeros(len(pts), bool)
    for i in range(len(pts)):  # in score order
        if not gone[i]:
            kept[i] = True
            gone[near[i]] = True
    rank = np.concatenate([np.nonzero(kept)[0], np.nonzero(~kept)[0]])
    return order[torch.from_numpy(rank).to(order.device)]


def candidates_2d(feat: torch.Tensor, valid: torch.Tensor, edge_ratio: float = 10.0,
                  border: int = BORDER_PX) -> tuple[torch.Tensor, torch.Tensor]:
    """(v, u) int64 of every hard-detection candidate of :func:`detect_2d` (any order)."""
    _, h, w = feat.shape
    cstar = feat.argmax(dim=0)  # (H, W)
    rows = torch.arange(h, device=feat.device)[:, None].expand(h, w)
    cols = torch.arange(w, device=feat.device)[None, :].expand(h, w)
    at = feat[cstar, rows, cols]

    # Channel c* of each pixel at its neighbours. Indexing only c* (not padding all D
    # channels) keeps this at 8 (H, W) gathers. For the maximum, clamped at the border (the
    # outside neighbours repeat pixels of the window: the official max-pool's -inf padding);
    # for the edge test, 0 outside the image (the official zero-padded convolutions).
    def shifted(dy: int, dx: int) -> tuple[torch.Tensor, torch.Tensor]:
        r, c = rows + dy, cols + dx
        inside = (r >= 0) & (r < h) & (c >= 0) & (c < w)
        x = feat[cstar, r.clamp(0, h - 1), c.clamp(0, w - 1)]
        return x, torch.where(inside, x, torch.zeros_like(x))

    n, z = {}, {}
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            if (dy, dx) != (0, 0):
                n[dy, dx], z[dy, dx] = shifted(dy, dx)
    is_max = at >= torch.stack(list(n.values())).amax(dim=0)
    dxx = z[0, 1] - 2 * at + z[0, -1]
    dyy = z[1, 0] - 2 * at + z[-1, 0]
    dxy = 0.25 * (z[1, 1] - z[1, -1] - z[-1, 1] + z[-1, -1])
    det = dxx * dyy - dxy * dxy
    tr = dxx + dyy
    not_edge = (det > 0) & (tr * tr / det <= (edge_ratio + 1) ** 2 / edge_ratio)
    keep = is_max & not_edge & valid
    if border > 0:
        inner = torch.zeros_like(keep)
        inner[border:h - border, border:w - border] = True
        keep &= inner
    return torch.nonzero(keep, as_tuple=True)


def detect_3d(feat: torch.Tensor, score: torch.Tensor, neighbors: torch.Tensor, k: int,
              min_neighbor_fraction: float = 0.0, rule: str = "any-channel",
              chunk: int = 2048, shadow: str = "zero", fill: bool = True,
              points: torch.Tensor | None = None, nms_m: float = 0.0) -> torch.Tensor:
    """Hard detection on a cloud, on the **raw** point features (before L2 normalisation).

    Rules (``rule``):
        ``any-channel``: a point is a candidate where any channel is a maximum among its
            radius neighbours (the official d3f.py ``point_hard_selection``).
        ``argmax``: only its arg-max channel counts (the 2D rule, the paper's text).

    Args:
        feat: (N, D) raw features; score: (N,); neighbors: (N, H) level-0 indices
            (shadow = N).
        min_neighbor_fraction: points with fewer radius neighbours than this fraction of
            the cloud's median count are not candidates: they lie on the fragment's cut,
            where a truncated neighbourhood gives extreme features that no other view
            repeats (the 3D counterpart of leaving out image borders). 0 keeps every point
            (the official code).
        chunk: points per step (their (chunk, H, D) neighbour values are formed).
        shadow: what the padding of a neighbour list holds (:data:`SHADOWS_3D`).
        fill: with fewer than k candidates, fill k with other points as the official code
            does (its ``argsort`` of score x detected: the candidates by score, then points
            of score 0); False: return only the candidates.
        points: (N, 3) positions, for ``nms_m``.
        nms_m: the candidates spread by :func:`spread` over this radius in metres (0: the
            official ranking by score alone).

    Returns:
        (K',) int64 point indices, the candidates by descending score first (with
        ``nms_m``: those that survive the suppression first).
    """
    idx = candidates_3d(feat, neighbors, min_neighbor_fraction, rule, chunk, shadow)
    if fill and len(idx) < min(k, len(feat)) and nms_m <= 0:
        masked = torch.zeros_like(score)
        masked[idx] = score[idx]
        return torch.argsort(masked, descending=True)[:k]
    order = idx[torch.argsort(score[idx], descending=True, stable=True)]
    if nms_m > 0:
        if points is None:
            raise ValueError("detect_3d: nms_m needs the points' positions (points)")
        order = spread(points[order].double(), nms_m, order)
    if fill and len(order) < min(k, len(feat)):  # then the other points, by score
        rest = torch.ones(len(feat), dtype=torch.bool, device=feat.device)
        rest[order] = False
        others = torch.nonzero(rest)[:, 0]
        order = torch.cat([order, others[torch.argsort(score[others], descending=True,
                                                       stable=True)]])
    return order[:k]


def candidates_3d(feat: torch.Tensor, neighbors: torch.Tensor,
                  min_neighbor_fraction: float = 0.0, rule: str = "any-channel",
                  chunk: int = 2048, shadow: str = "zero") -> torch.Tensor:
    """(M,) int64 indices of the candidates of :func:`detect_3d`, ascending."""
    if rule not in RULES_3D:
        raise ValueError(f"rule must be one of {', '.join(RULES_3D)}, got {rule!r}")
    if shadow not in SHADOWS_3D:
        raise ValueError(f"shadow must be one of {', '.join(SHADOWS_3D)}, got {shadow!r}")
    n = len(feat)
    pad = 0.0 if shadow == "zero" else -torch.inf
    padded = torch.cat([feat, feat.new_full((1, feat.shape[1]), pad)])
    keep = torch.empty(n, dtype=torch.bool, device=feat.device)
    if rule == "argmax":
        cstar = feat.argmax(dim=1)
        own = feat.gather(1, cstar[:, None])[:, 0]
        for a in range(0, n, chunk):
            nb = neighbors[a:a + chunk]
            c = cstar[a:a + chunk, None].expand_as(nb)
            keep[a:a + chunk] = own[a:a + chunk] >= padded[nb, c].amax(dim=1)
    else:
        for a in range(0, n, chunk):
            local_max = padded[neighbors[a:a + chunk]].amax(dim=1)  # (chunk, D)
            keep[a:a + chunk] = (feat[a:a + chunk] >= local_max).any(dim=1)
    if min_neighbor_fraction > 0:
        count = (neighbors < n).sum(dim=1).float()
        keep &= count >= min_neighbor_fraction * count.median()
    return torch.nonzero(keep)[:, 0]
