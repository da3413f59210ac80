"""Keypoints and matching for evaluation: hard detection in images and clouds, mutual
nearest neighbours. Pure functions on tensors (any device); memory stays bounded by
chunking."""

from __future__ import annotations

import torch


def detect_2d(desc: torch.Tensor, score: torch.Tensor, valid: torch.Tensor, k: int,
              edge_ratio: float = 10.0) -> torch.Tensor:
    """Hard detection in an image.

    A pixel is a candidate when its arg-max channel c* is a local maximum of channel c* in
    its 3x3 window and passes the edge test tr(H)^2 / det(H) < (r + 1)^2 / r on c*.

    Args:
        desc: (D, H, W) descriptors; score: (H, W); valid: (H, W) bool allowed pixels.
        k: keypoints kept (top by score).
        edge_ratio: r of the edge test.

    Returns:
        (K', 2) int64 (u, v), K' <= k, by descending score.
    """
    _, h, w = desc.shape
    cstar = desc.argmax(dim=0)  # (H, W)
    rows = torch.arange(h, device=desc.device)[:, None].expand(h, w)
    cols = torch.arange(w, device=desc.device)[None, :].expand(h, w)
    at = desc[cstar, rows, cols]

    # Channel c* of each pixel at its neighbours, clamped at the border (replicate: a
    # border pixel's outside neighbours repeat pixels of its own window, so the window
    # maximum is that of the pixels inside the image). Indexing only c* (not padding all
    # D channels) keeps this at 8 (H, W) gathers.
    def shifted(dy: int, dx: int) -> torch.Tensor:
        return desc[cstar, (rows + dy).clamp(0, h - 1), (cols + dx).clamp(0, w - 1)]

    n = {(dy, dx): shifted(dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1)
         if (dy, dx) != (0, 0)}
    is_max = at >= torch.stack(list(n.values())).amax(dim=0)
    dxx = n[0, 1] - 2 * at + n[0, -1]
    dyy = n[1, 0] - 2 * at + n[-1, 0]
    dxy = 0.25 * (n[1, 1] - n[1, -1] - n[-1, 1] + n[-1, -1])
    det = dxx * dyy - dxy * dxy
    tr = dxx + dyy
    not_edge = (det > 0) & (tr * tr / det.clamp(min=1e-12) < (edge_ratio + 1) ** 2 / edge_ratio)
    keep = is_max & not_edge & valid
    v, u = torch.nonzero(keep, as_tuple=True)
    s = score[v, u]
    order = torch.argsort(s, descending=True, stable=True)[:k]
    return torch.stack([u[order], v[order]], dim=1)


def detect_3d(desc: torch.Tensor, score: torch.Tensor, neighbors: torch.Tensor, k: int,
              min_neighbor_fraction: float = 0.0, chunk: int = 8192) -> torch.Tensor:
    """Hard detection on a cloud: arg-max channel is a maximum among the radius neighbours.

    Args:
        desc: (N, D); score: (N,); neighbors: (N, H) level-0 indices (shadow = N).
        min_neighbor_fraction: points with fewer radius neighbours than this fraction of
            the cloud's median count are not candidates: they lie on the fragment's cut,
            where a truncated neighbourhood gives extreme features that no other view
            repeats (the 3D counterpart of leaving out image borders). 0 keeps every point.
        chunk: points per step (the (chunk, H) neighbour values are formed, not (N, H, D)).

    Returns:
        (K',) int64 point indices by descending score.
    """
    n = len(desc)
    cstar = desc.argmax(dim=1)
    own = desc.gather(1, cstar[:, None])[:, 0]
    padded = torch.cat([desc, desc.new_full((1, desc.shape[1]), -torch.inf)])
    keep = torch.empty(n, dtype=torch.bool, device=desc.device)
    for a in range(0, n, chunk):
        nb = neighbors[a:a + chunk]
        c = cstar[a:a + chunk, None].expand_as(nb)
        keep[a:a + chunk] = own[a:a + chunk] >= padded[nb, c].amax(dim=1)
    if min_neighbor_fraction > 0:
        count = (neighbors < n).sum(dim=1).float()
        keep &= count >= min_neighbor_fraction * count.median()
    idx = torch.nonzero(keep)[:, 0]
    order = torch.argsort(score[idx], descending=True, stable=True)[:k]
    return idx[order]


def mutual_nn(a: torch.Tensor, b: torch.Tensor, chunk: int = 512) -> torch.Tensor:
    """(M, 2) index pairs (i, j) where a_i and b_j are each other's nearest neighbour in
    Euclidean distance (for unit descriptors: the largest cosine).

    Both directions as (chunk, N) blocks of one matrix product each: memory stays bounded.

    Args:
        a: (Na, D); b: (Nb, D) float descriptors.
    """
    if len(a) == 0 or len(b) == 0:
        return torch.zeros((0, 2), dtype=torch.long)
    a, b = a.float(), b.float()
    one_a, one_b = a.new_ones((len(a), 1)), b.new_ones((len(b), 1))
    # argmin_j |a_i - b_j|^2 = argmax_j (2 a_i.b_j - |b_j|^2) = argmax_j [2a_i, 1].[b_j, -|b_j|^2]
    qa, kb = torch.cat([2 * a, one_a], 1), torch.cat([b, -(b * b).sum(1, keepdim=True)], 1)
    qb, ka = torch.cat([2 * b, one_b], 1), torch.cat([a, -(a * a).sum(1, keepdim=True)], 1)
    nn_ab = torch.cat([(qa[i:i + chunk] @ kb.T).argmax(1) for i in range(0, len(a), chunk)])
    nn_ba = torch.cat([(qb[i:i + chunk] @ ka.T).argmax(1) for i in range(0, len(b), chunk)])
    i = torch.arange(len(a), device=a.device)
    mutual = nn_ba[nn_ab] == i
    return torch.stack([i[mutual], nn_ab[mutual]], dim=1).cpu()
