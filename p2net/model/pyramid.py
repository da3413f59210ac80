"""The KPConv input pyramid, built with numpy/scipy in the data workers.

Level 0 is the fragment itself (p2data fragments are already 1.5 cm voxel centroids, the
network's first voxel size); level l > 0 is a grid subsampling (voxel barycentres) at
``first_voxel_m * 2**l``. Per level: radius neighbours within ``conv_radius_voxels`` voxels
(capped to the nearest ``limit``), pooling indices (for each point of level l + 1, its
neighbours in level l) and upsampling indices (for each point of level l, its nearest point
in level l + 1).

Shadow-index convention (as KPConv): neighbour lists are rectangular; missing entries hold
the index ``len(support)``, which the network maps to a shadow point far away with zero
features.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from p2data.fields import content_field
from p2data.geometry.voxel import voxel_downsample

#: Neighbour caps per level of the official P2-Net (data/common.py, PointCloudDataset's
#: neighborhood_limits at 2.5 voxels): the network's default.
OFFICIAL_NEIGHBOR_LIMITS = (51, 42, 35, 31, 30)
#: The caps of this project's networks before they followed the official one (the ``cpu``
#: preset's, and the value of checkpoints written before).
SLIM_NEIGHBOR_LIMITS = (40, 40, 40, 40, 40)


@dataclass(frozen=True)
class PyramidConfig:
    """Geometry of the KPConv U-Net input.

    Made from the network's config (:meth:`p2net.model.p2net.ModelConfig.pyramid`), which
    holds the defaults; no value is repeated here.

    Attributes:
        num_levels: number of levels.
        first_voxel_m: voxel size of level 0 (= the shards' fragment voxel size).
        conv_radius_voxels: neighbourhood radius in voxels of the level.
        neighbor_limits: cap on neighbours per level (nearest kept).
    """

    num_levels: int = content_field()
    first_voxel_m: float = content_field()
    conv_radius_voxels: float = content_field()
    neighbor_limits: tuple[int, ...] = content_field()

    def __post_init__(self) -> None:
        if len(self.neighbor_limits) != self.num_levels:
            raise ValueError(f"neighbor_limits needs {self.num_levels} entries, got "
                             f"{len(self.neighbor_limits)}")

    def voxel(self, level: int) -> float:
        return self.first_voxel_m * 2**level

    def radius(self, level: int) -> float:
        return self.conv_radius_voxels * self.voxel(level)


#: Threads of the KD-tree queries (scipy's ``workers``): the pyramid is built while the
#: network waits for its item, so both cores serve it; same result for any count.
QUERY_WORKERS = 2


def radius_neighbors(queries: np.ndarray, supports: np.ndarray, radius: float,
                     limit: int, tree: cKDTree | None = None) -> np.ndarray:
    """Indices of the (at most ``limit``) nearest supports within ``radius`` of each query.

    Args:
        queries: (M, 3) points; supports: (N, 3) points.
        tree: ``cKDTree(supports)`` when the caller has it (a level's tree serves its
            neighbours, its pooling and the upsampling from the level below).

    Returns:
        (M, limit) int64, nearest first, padded with the shadow index N.
    """
    n = len(supports)
    if len(queries) == 0:
        return np.zeros((0, limit), np.int64)
    if n == 0:
        return np.full((len(queries), limit), 0, np.int64)
    tree = cKDTree(supports) if tree is None else tree
    k = min(limit, n)
    dist, idx = tree.query(queries, k=k, distance_upper_bound=radius, workers=QUERY_WORKERS)
    idx = np.asarray(idx, np.int64).reshape(len(queries), k)  # misses come back as n
    if k < limit:
        idx = np.concatenate([idx, np.full((len(queries), limit - k), n, np.int64)], axis=1)
    return idx


def build_pyramid(points: np.ndarray, cfg: PyramidConfig) -> dict[str, list[np.ndarray]]:
    """All levels of the KPConv input for one cloud.

    Args:
        points: (N, 3) float points (level 0).

    Returns:
        ``points``: per level (N_l, 3) float32; ``neighbors``: per level (N_l, limit_l)
        int64 into the same level; ``pools``: per level l < L-1, (N_{l+1}, limit_l) into
        level l; ``upsamples``: per level l < L-1, (N_l, 1) into level l + 1.
    """
    points = np.asarray(points, np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {points.shape}")
    levels = [points]
    for lvl in range(1, cfg.num_levels):
        sub, _ = voxel_downsample(levels[-1], cfg.voxel(lvl))
        levels.append(sub)
    out = {"points": [p.astype(np.float32) for p in levels], "neighbors": [], "pools": [],
           "upsamples": []}
    trees = [cKDTree(p) if len(p) else None for p in levels]
    for lvl, p in enumerate(levels):
        lim = cfg.neighbor_limits[lvl]
        out["neighbors"].append(radius_neighbors(p, p, cfg.radius(lvl), lim, trees[lvl]))
        if lvl + 1 < cfg.num_levels:
            out["pools"].append(radius_neighbors(levels[lvl + 1], p, cfg.radius(lvl), lim,
                                                 trees[lvl]))
            out["upsamples"].append(radius_neighbors(p, levels[lvl + 1], np.inf, 1,
                                                     trees[lvl + 1]))
    return out


def calibrate_neighbor_limits(clouds: list[np.ndarray], cfg: PyramidConfig,
                              quantile: float = 0.9) -> tuple[int, ...]:
    """Neighbour caps that keep whole neighbourhoods for ``quantile`` of the points.

    Args:
        clouds: a sample of level-0 clouds (N_i, 3).
        quantile: fraction of neighbourhoods that must fit uncapped.
    """
    counts: list[list[int]] = [[] for _ in range(cfg.num_levels)]
    for pts in clouds:
        lvl_pts = np.asarray(pts, np.float64)
        for lvl in range(cfg.num_levels):
            if lvl:
                lvl_pts, _ = voxel_downsample(lvl_pts, cfg.voxel(lvl))
            tree = cKDTree(lvl_pts)
            counts[lvl].extend(len(n) for n in tree.query_ball_point(lvl_pts, cfg.radius(lvl)))
    return tuple(int(np.ceil(np.quantile(c, quantile))) if c else 1 for c in counts)
