"""The paper's soft detection score (P2-Net Sec. 3.2), for both branches.

For raw features F (before L2 normalisation), first scaled as the official code does,
F <- F / max(F) (the maximum over the item's whole feature map or cloud, so the softplus
works on a fixed range whatever the feature magnitude), then per location and channel c:
    alpha_c = softplus(F_c - mean of F_c over the location's neighbourhood)  (spatial),
    beta_c  = softplus(F_c - mean over channels of F at the location)      (channel-wise),
    score   = max_c alpha_c * beta_c.
Neighbourhood: the 3x3 pixels in 2D, the first-level radius neighbours in 3D. The official
code scales only in training; here the score is the same function in training and testing.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

#: Floor of the scaling maximum (a map whose entries are all <= 0 is not blown up).
_EPS = 1e-6


def score_2d(features: torch.Tensor) -> torch.Tensor:
    """(B, C, H, W) raw features -> (B, H, W) detection scores."""
    scale = features.amax(dim=(1, 2, 3)).clamp(min=_EPS)  # (any memory layout)
    f = features / scale[:, None, None, None]
    local_mean = F.avg_pool2d(f, 3, stride=1, padding=1, count_include_pad=False)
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
    nu, nv = cu[..., None] + wu, cv[..., None] + wv  # (B, S, 4, 9); window 4 = the centre
    inside = ((nu >= 0) & (nu < w) & (nv >= 0) & (nv < h)).to(f.dtype)
    idx = nv.clamp(0, h - 1) * w + nu.clamp(0, w - 1)
    s_ = idx.shape[1]
    g = f.gather(2, idx.view(b, 1, -1).expand(-1, c, -1)).view(b, c, s_, 4, 9)
    g = g / scale[:, None, None, None, None]
    local_mean = (g * inside[:, None]).sum(-1) / inside.sum(-1)[:, None]  # (B, C, S, 4)
    centre = g[..., 4]
    alpha = F.softplus(centre - local_mean)
    beta = F.softplus(centre - centre.mean(dim=1, keepdim=True))
    score = (alpha * beta).max(dim=1).values  # (B, S, 4)
    return (score * weight).sum(-1)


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
             segments: torch.Tensor | None = None, at: torch.Tensor | None = None
             ) -> torch.Tensor:
    """(N, C) raw features, (N, H) level-0 neighbour indices (shadow = N) -> (N,) scores.

    Args:
        segments: (N,) int64 cloud index of every stacked point (None: one cloud); each
            cloud is scaled by its own maximum.
        at: (S,) int64 point indices: return only their (S,) scores (what training needs).
    """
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
