"""The paper's soft detection score (P2-Net Sec. 3.2), for both branches.

For raw features F (before L2 normalisation), in training first scaled as the official code
does, F <- F / max(F) (the maximum over the item's whole feature map or cloud, so the
softplus works on a fixed range whatever the feature magnitude), then per location and
channel c:
    alpha_c = softplus(F_c - mean of F_c over the location's neighbourhood)  (spatial),
    beta_c  = softplus(F_c - mean over channels of F at the location)      (channel-wise),
    score   = max_c alpha_c * beta_c.
Neighbourhood: the 3x3 pixels in 2D, reflect-padded at the image border (the official
``Ops.peakiness_score``: ``F.pad(..., mode='reflect')``), the first-level radius neighbours in
3D. The official code scales only in training (``isTrain``); its test-time score is the same
function of the unscaled map (``by_max=False``), which evaluation uses by default
(p2net.eval.config.Thresholds.eval_score).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

#: Floor of the scaling maximum (a map whose entries are all <= 0 is not blown up).
_EPS = 1e-6


def score_2d(features: torch.Tensor, by_max: bool = True) -> torch.Tensor:
    """(B, C, H, W) raw features -> (B, H, W) detection scores (``by_max``: each item's map
    divided by its maximum first, as in training)."""
    f = features
    if by_max:
        scale = features.amax(dim=(1, 2, 3)).clamp(min=_EPS)  # (any memory layout)
        f = features / scale[:, None, None, None]
    local_mean = F.avg_pool2d(F.pad(f, (1, 1, 1, 1), mode="reflect"), 3, stride=1)
    alpha = F.softplus(f - local_mean)
    beta = F.softplus(f - f.mean(dim=1, keepdim=True))
    return (alpha * beta).max(dim=1).values


def score_2d_at(features: torch.Tensor, pixel: torch.Tensor) -> torch.Tensor:
    """:func:`score_2d` bilinearly interpolated at sub-pixel positions, computed only at
    the 4 pixels around each position (training needs the score at C samples, not at every
    pixel).

    Args:
        features: (B, C, H, W) raw features; pixel: (B, S, 2) (u, v), integer centres,
            inside the image.

    Returns:
        (B, S) scores, equal to sampling the (B, H, W) map of :func:`score_2d` bilinearly.
    """
    b, c, h, w = features.shape
    scale = features.flatten(1).max(dim=1).values.clamp(min=_EPS)
    f = features.flatten(2)  # (B, C, HW); scaled after the gather, on 36 S values only
    u = pixel[..., 0].clamp(0, w - 1)
    v = pixel[..., 1].clamp(0, h - 1)
    u0 = u.floor().long().clamp(max=max(w - 2, 0))
    v0 = v.floor().long().clamp(max=max(h - 2, 0))
    # The 4 pixels around each position, and the 3x3 window around each of them: one
    # gather (one backward buffer) for all 36 locations.
    du = torch.tensor([0, 1, 0, 1], device=u.device)
    dv = torch.tensor([0, 0, 1, 1], device=u.device)
    cu = (u0[..., None] + du).clamp(max=w - 1)  # (B, S, 4)
    cv = (v0[..., None] + dv).clamp(max=h - 1)
    weight = ((1 - (u[..., None] - cu).abs()).clamp(min=0)
              * (1 - (v[..., None] - cv).abs()).clamp(min=0))  # (B, S, 4)
    wu = torch.tensor([-1, 0, 1] * 3, device=u.device)
    wv = torch.tensor([-1] * 3 + [0] * 3 + [1] * 3, device=u.device)
    # the 3x3 window reflected at the border, as score_2d's reflect padding (-1 -> 1, w -> w-2)
    nu, nv = _reflect(cu[..., None] + wu, w), _reflect(cv[..., None] + wv, h)  # (B, S, 4, 9)
    idx = nv * w + nu
    s_ = idx.shape[1]
    g = f.gather(2, idx.view(b, 1, -1).expand(-1, c, -1)).view(b, c, s_, 4, 9)
    g = g / scale[:, None, None, None, None]
    local_mean = g.mean(-1)  # (B, C, S, 4)
    centre = g[..., 4]
    alpha = F.softplus(centre - local_mean)
    beta = F.softplus(centre - centre.mean(dim=1, keepdim=True))
    score = (alpha * beta).max(dim=1).values  # (B, S, 4)
    return (score * weight).sum(-1)


def _reflect(i: torch.Tensor, n: int) -> torch.Tensor:
    """Indices reflected into [0, n) about the border pixels (numpy's / torch's 'reflect')."""
    if n == 1:
        return torch.zeros_like(i)
    return (n - 1) - ((n - 1) - i.abs()).abs()


def neighbour_mean(x: torch.Tensor, neighbors: torch.Tensor) -> torch.Tensor:
    """Mean of (N, C) features over each query's (M, H) neighbours (indices into x; the
    shadow index N is skipped), as a sparse (M, N) product: no (M, H, C) tensor is formed.
    Queries may be all the points (M = N) or any subset of their neighbour rows."""
    m, h = neighbors.shape
    valid = neighbors < len(x)
    rows = torch.arange(m, device=x.device).repeat_interleave(h).view(m, h)[valid]
    cols = neighbors[valid]
    count = valid.sum(1).clamp(min=1).to(x.dtype)
    A = torch.sparse_coo_tensor(torch.stack([rows, cols]), (1.0 / count)[rows], (m, len(x)),
                                dtype=x.dtype, device=x.device, check_invariants=False)
    return torch.sparse.mm(A, x)


def score_3d(features: torch.Tensor, neighbors: torch.Tensor,
             segments: torch.Tensor | None = None, at: torch.Tensor | None = None,
             by_max: bool = True) -> torch.Tensor:
    """(N, C) raw features, (N, H) level-0 neighbour indices (shadow = N) -> (N,) scores.

    Args:
        segments: (N,) int64 cloud index of every stacked point (None: one cloud); each
            cloud is scaled by its own maximum.
        at: (S,) int64 point indices: return only their (S,) scores (what training needs).
        by_max: scale each cloud by its maximum first (training; False: the official
            test-time score).
    """
    f = features
    if by_max:
        if segments is None:
            segments = torch.zeros(len(features), dtype=torch.long, device=features.device)
        n_seg = int(segments.max()) + 1 if len(features) else 0
        per_point = features.max(dim=1).values
        scale = torch.full((n_seg,), -torch.inf, dtype=features.dtype, device=features.device)
        scale = scale.scatter_reduce(0, segments, per_point, reduce="amax").clamp(min=_EPS)
        f = features / scale[segments, None]
    if at is not None:
        local_mean = neighbour_mean(f, neighbors[at])
        f = f[at]
    else:
        local_mean = neighbour_mean(f, neighbors)
    alpha = F.softplus(f - local_mean)
    beta = F.softplus(f - f.mean(dim=1, keepdim=True))
    return (alpha * beta).max(dim=1).values
