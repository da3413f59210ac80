"""Oracle features: an upper bound for the evaluation and a check of its plumbing.

Descriptors are true world coordinates. Every map fragment gets ``points_per_fragment`` of
its points; every query image gets the projections, with its true pose, of the keypoints of
the map fragments localisation will offer it (the same candidates, see
:func:`p2net.localize.candidates`) that it sees (depth agreeing with its registered depth),
described by the same coordinates. Matching then pairs every image keypoint with its own 3D
point: what is left of the errors is the pipeline's (frames, keys, PnP), which must be nil.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from p2data import features as ff
from p2data.geometry.transforms import invert_rigid, transform_points
from p2net.eval.localize import candidates, read_map
from p2net.eval.pairs import EvalPairs, nearest_pixel


def write_oracle_features(queries, map_shards, out: str | Path, map_fragments: int = 3,
                          points_per_fragment: int = 2000, depth_tolerance_m: float = 0.02,
                          seed: int = 0) -> Path:
    """Write the oracle features file for the images of ``queries`` and the fragments of
    ``map_shards`` (shard paths, folders, globs or manifests); returns ``out``.

    Args:
        map_fragments: candidates per query, as given to the localisation.
    """
    rng = np.random.default_rng(seed)
    frags = read_map(map_shards)
    world: dict[str, np.ndarray] = {}
    with ff.FeaturesWriter(out, "oracle") as w:
        for fr in frags:
            idx = rng.choice(len(fr.points), min(points_per_fragment, len(fr.points)),
                             replace=False)
            world[fr.key] = transform_points(fr.T_world_fragment, fr.points[idx])
            w.write_fragment(fr.key, ff.FragmentFeatures(world[fr.key], indices=idx))
        data = EvalPairs(queries)
        done: set[str] = set()
        for i in range(len(data)):
            it = data[i]
            if it["image_key"] in done:
                continue
            cand = candidates(it, frags, map_fragments)
            pts = np.concatenate([world[c.key] for c in cand]) if cand else np.zeros((0, 3))
            w.write_image(it["image_key"], _seen(pts, it, depth_tolerance_m))
            done.add(it["image_key"])
    return Path(out)


def _seen(pts: np.ndarray, it: dict, tol: float) -> ff.ImageFeatures:
    """Projections of the world points ``pts`` the query sees, described by themselves."""
    cam = transform_points(invert_rigid(it["T_world_camera"]), pts)
    z = cam[:, 2]
    K, depth = it["K"], it["depth"]
    front = z > 1e-6
    uv = np.zeros((len(z), 2))
    uv[front] = cam[front, :2] / z[front, None] * [K[0, 0], K[1, 1]] + K[:2, 2]
    px = nearest_pixel(uv)
    h, w = depth.shape
    seen = front & (px[:, 0] >= 0) & (px[:, 0] < w) & (px[:, 1] >= 0) & (px[:, 1] < h)
    d = np.zeros(len(z))
    d[seen] = depth[px[seen, 1], px[seen, 0]]
    seen &= np.abs(d - z) < tol
    return ff.ImageFeatures(uv[seen], pts[seen])
