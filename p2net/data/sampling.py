"""Which correspondences an item samples and which items a step takes: spaced sampling
(every other sample a true negative), per-source weights, the seeded epoch order (exact
resume, distributed slices)."""

from __future__ import annotations

import numpy as np
from torch.utils.data import Sampler

from p2data.errors import InputError


def sample_spaced(pixel: np.ndarray, xyz: np.ndarray, c: int, min_px: float, min_m: float,
                  rng: np.random.Generator) -> np.ndarray:
    """C correspondence indices, farther apart than min_px in the image and min_m in 3D.

    Candidates are visited in a random order and accepted when no accepted one lies within
    either radius (a grid of cell = radius finds the few to compare). When fewer than C
    can be spaced, the accepted ones are repeated (a repeat is never a negative of its
    twin: it lies inside the safe radii). ``min_px = min_m = 0``: C draws without
    replacement (with replacement beyond the candidates).

    Args:
        pixel: (M, 2) (u, v) of the candidates; xyz: (M, 3) their points (any frame).
        c: samples wanted; min_px, min_m: spacing radii (px, m).

    Returns:
        (c,) int64 indices into the candidates.
    """
    n = len(pixel)
    if n == 0:
        raise ValueError("no candidates to sample correspondences from")
    if min_px <= 0 and min_m <= 0:
        if n >= c:
            return rng.choice(n, size=c, replace=False)
        return np.concatenate([rng.permutation(n), rng.choice(n, size=c - n)])
    order = rng.permutation(n)
    cell2, cell3 = max(min_px, 1e-9), max(min_m, 1e-12)
    g2 = np.floor(pixel[order] / cell2).astype(np.int64)
    g3 = np.floor(xyz[order] / cell3).astype(np.int64)
    p2, p3 = pixel[order].astype(np.float64), xyz[order].astype(np.float64)
    grid2: dict[tuple, list[int]] = {}
    grid3: dict[tuple, list[int]] = {}
    offs2 = [(a, b) for a in (-1, 0, 1) for b in (-1, 0, 1)]
    offs3 = [(a, b, d) for a in (-1, 0, 1) for b in (-1, 0, 1) for d in (-1, 0, 1)]
    r2, r3 = min_px * min_px, min_m * min_m
    accepted: list[int] = []
    for i in range(n):
        k2, k3 = tuple(g2[i]), tuple(g3[i])
        if min_px > 0 and any(((p2[a] - p2[i]) ** 2).sum() <= r2
                              for o in offs2 for a in grid2.get((k2[0] + o[0], k2[1] + o[1]), ())):
            continue
        if min_m > 0 and any(((p3[a] - p3[i]) ** 2).sum() <= r3 for o in offs3
                             for a in grid3.get((k3[0] + o[0], k3[1] + o[1], k3[2] + o[2]), ())):
            continue
        accepted.append(i)
        grid2.setdefault(k2, []).append(i)
        grid3.setdefault(k3, []).append(i)
        if len(accepted) == c:
            break
    pick = order[np.asarray(accepted, np.int64)]
    if len(pick) < c:
        pick = np.concatenate([pick, rng.choice(pick, size=c - len(pick))])
    return pick


def weighted_order(sources: np.ndarray, weights: dict[str, float], rng: np.random.Generator
                   ) -> np.ndarray:
    """A permutation-like order of ``len(sources)`` item indices where each position holds
    an item of source s with probability weights[s] / sum (over the sources present; a
    source missing from ``weights`` has weight 1). Each source's items come in a random
    order and repeat only once all of them came, so a small source is cycled, a large one
    subsampled.

    Args:
        sources: (N,) source of every item.
    """
    names = sorted(set(sources.tolist()))
    w = np.array([float(weights.get(n, 1.0)) for n in names])
    if (w < 0).any() or not w.sum() > 0:
        raise InputError(f"source weights must be >= 0 with a positive sum, got "
                         f"{dict(zip(names, w.tolist(), strict=True))}")
    pick = rng.choice(len(names), size=len(sources), p=w / w.sum())
    out = np.empty(len(sources), np.int64)
    for k, n in enumerate(names):
        slots = np.flatnonzero(pick == k)
        items = np.flatnonzero(sources == n)
        reps = -(-len(slots) // len(items)) if len(slots) else 0
        cycle = np.concatenate([rng.permutation(items) for _ in range(reps)]) if reps else \
            np.zeros(0, np.int64)
        out[slots] = cycle[:len(slots)]
    return out


class EpochSampler(Sampler[int]):
    """A seeded permutation per epoch, optionally starting part-way (for exact resume);
    with ``sources`` and ``weights``, an epoch of as many items drawn by source weight
    (:func:`weighted_order`).

    With ``world`` > 1 (distributed training) the permutation is cut into global batches of
    ``batch_size * world`` items and process ``rank`` takes its ``batch_size`` slice of
    each, so N processes with batch B see, step for step, the items one process with batch
    N x B sees (the last incomplete global batch is left out, so every process makes the
    same number of steps).
    """

    def __init__(self, n: int, seed: int, epoch: int = 0, start: int = 0,
                 shuffle: bool = True, rank: int = 0, world: int = 1,
                 batch_size: int = 1, sources: np.ndarray | None = None,
                 weights: dict[str, float] | None = None) -> None:
        if not 0 <= rank < world:
            raise ValueError(f"rank must be in [0, {world}), got {rank}")
        self.n, self.seed, self.epoch, self.start, self.shuffle = n, seed, epoch, start, shuffle
        self.rank, self.world, self.batch_size = rank, world, batch_size
        self.sources, self.weights = sources, weights

    def order(self) -> np.ndarray:
        if not self.shuffle:
            return np.arange(self.n)
        rng = np.random.default_rng([self.seed, self.epoch, 7])
        if self.weights:  # per-source sampling weights (:func:`weighted_order`)
            return weighted_order(self.sources, self.weights, rng)
        return rng.permutation(self.n)

    def _indices(self) -> np.ndarray:
        rest = self.order()[self.start:]
        if self.world == 1:
            return rest
        g = self.batch_size * self.world
        full = rest[: len(rest) // g * g].reshape(-1, self.world, self.batch_size)
        return full[:, self.rank].reshape(-1)

    def __iter__(self):
        return iter(self._indices().tolist())

    def __len__(self) -> int:
        return len(self._indices())
