"""The paper's detection score, for both branches.

For raw features F (before L2 normalisation), per location and channel c:
    alpha_c = softplus(F_c - mean of F_c over the location's neighbourhood),
    beta_c  = softplus(F_c - mean over channels of F at the location),
    score   = max_c alpha_c * beta_c.
Neighbourhood: the 3x3 pixels in 2D, the first-level radius neighbours in 3D.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from p2net.model.kpconv import gather_with_shadow


def score_2d(features: torch.Tensor) -> torch.Tensor:
    """(B, C, H, W) raw features -> (B, H, W) detection scores."""
    local_mean = F.avg_pool2d(features, 3, stride=1, padding=1, count_include_pad=False)
    alpha = F.softplus(features - local_mean)
    beta = F.softplus(features - features.mean(dim=1, keepdim=True))
    return (alpha * beta).max(dim=1).values


def score_3d(features: torch.Tensor, neighbors: torch.Tensor) -> torch.Tensor:
    """(N, C) raw features, (N, H) level-0 neighbour indices (shadow = N) -> (N,) scores."""
    nb = gather_with_shadow(features, neighbors, 0.0)  # (N, H, C)
    valid = (neighbors < len(features)).to(features.dtype)  # (N, H)
    local_mean = (nb * valid[..., None]).sum(1) / valid.sum(1, keepdim=True).clamp(min=1)
    alpha = F.softplus(features - local_mean)
    beta = F.softplus(features - features.mean(dim=1, keepdim=True))
    return (alpha * beta).max(dim=1).values
