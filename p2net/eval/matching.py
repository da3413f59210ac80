"""Matching for evaluation: mutual nearest neighbours of two descriptor sets."""

from __future__ import annotations

import torch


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
