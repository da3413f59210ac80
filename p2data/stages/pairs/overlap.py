"""How much an image and a fragment overlap (``build-pairs --overlap``), each definition
computable from what a shard stores (the pair's registered depth, K and poses, and its
fragment's points), so that a test or a user can recompute any pair's overlap from the
shard alone (tests/test_matr_preset.py, tests/test_overlap.py).

Both sides are point sets compared within ``--overlap-radius``:

- the image's depth points: every pixel with registered depth back-projected into the
  colour camera (with the depth as the shard stores it), one point per voxel of
  ``--overlap-voxel`` (the centroid of its pixels' points);
- the fragment's points, re-voxelised the same way when ``--overlap-voxel`` is coarser
  than the build's ``--voxel-size`` (as they are otherwise).

``image``: the share of the image's points with a fragment point within the radius (how much
of the view the fragment covers). ``fragment``: the share of the fragment's points with an
image point within the radius (how much of the fragment the image sees: a point outside the
frustum, or hidden behind what the image sees, has no image point near it). ``min``: the
smaller of the two (both must overlap). ``labels`` is the labelled points' share, from
:mod:`p2data.labels` (computed where the pair is labelled, not here).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from p2data import schema
from p2data.geometry.transforms import apply_linear, compose, invert_rigid

#: The definitions computed here (``labels`` is the fourth: p2data.presets.OVERLAPS).
GEOMETRIC = ("image", "fragment", "min")


def voxel_centroids(points: np.ndarray, voxel_m: float) -> np.ndarray:
    """One point per voxel of ``voxel_m``: the centroid of the voxel's points, in voxel
    order ((P, 3) float64)."""
    if not len(points):
        return np.zeros((0, 3))
    keys = np.floor(points / voxel_m).astype(np.int64)
    _, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    sums = np.zeros((len(counts), 3))
    np.add.at(sums, inverse.reshape(-1), points)
    return sums / counts[:, None]


def depth_points(depth_units: np.ndarray, units_per_m: float, K: np.ndarray,
                 voxel_m: float) -> np.ndarray:
    """The image's depth points from a depth map in a shard's units (read back as
    ShardReader.depth does), camera frame, voxelised (:func:`voxel_centroids`)."""
    d = depth_units.astype(np.float32) / np.float32(units_per_m)
    v, u = np.nonzero(d > 0)
    z = d[v, u].astype(np.float64)
    K = np.asarray(K, np.float64)
    pts = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], 1)
    return voxel_centroids(pts, voxel_m)


def image_points(depth_m: np.ndarray, K: np.ndarray, voxel_m: float,
                 units_per_m: float) -> np.ndarray:
    """:func:`depth_points` of a registered depth map in metres, quantised to the shard's
    ``units_per_m`` first (so what is computed at build time is what the shard gives)."""
    return depth_points(schema.depth_to_units(depth_m, units_per_m), units_per_m, K, voxel_m)


@dataclass(frozen=True)
class Shares:
    """The two sides of a pair's overlap (module docstring): ``image`` the share of the
    image's points covered by the fragment, ``fragment`` the share of the fragment's points
    near a point the image sees."""

    image: float
    fragment: float

    def overlap(self, definition: str) -> float:
        """The pair's overlap under ``definition`` (one of :data:`GEOMETRIC`)."""
        if definition == "image":
            return self.image
        if definition == "fragment":
            return self.fragment
        if definition == "min":
            return min(self.image, self.fragment)
        raise ValueError(f"overlap {definition!r} is not geometric: one of {GEOMETRIC}")


def fragment_cloud(points: np.ndarray, build_voxel_m: float, overlap_voxel_m: float
                   ) -> np.ndarray:
    """The fragment's points as the overlap counts them: re-voxelised at
    ``overlap_voxel_m`` when it is coarser than the build's voxel, as they are otherwise."""
    pts = np.asarray(points, np.float64)
    if overlap_voxel_m > build_voxel_m * (1 + 1e-9):
        return voxel_centroids(pts, overlap_voxel_m)
    return pts


def shares(frag_points: np.ndarray, frag_tree: cKDTree, T_world_fragment: np.ndarray,
           img_points: np.ndarray, img_tree: cKDTree | None, T_world_camera: np.ndarray,
           radius_m: float, fragment_side: bool = True) -> Shares:
    """Both sides of the overlap of a fragment (``frag_points`` in its own frame, as
    :func:`fragment_cloud` gives them, with their KD-tree) and an image (``img_points``,
    camera frame, with their KD-tree; None when ``fragment_side`` is False). An image
    without depth overlaps nothing; ``fragment_side`` False leaves ``fragment`` at 0 (not
    computed)."""
    if not len(img_points) or not len(frag_points):
        return Shares(0.0, 0.0)
    T_frag_cam = compose(invert_rigid(T_world_fragment), T_world_camera)
    p = apply_linear(T_frag_cam[:3, :3], img_points, T_frag_cam[:3, 3])
    image = float(np.mean(frag_tree.query(p, distance_upper_bound=radius_m)[0] <= radius_m))
    if not fragment_side:
        return Shares(image, 0.0)
    T_cam_frag = invert_rigid(T_frag_cam)
    q = apply_linear(T_cam_frag[:3, :3], frag_points, T_cam_frag[:3, 3])
    fragment = float(np.mean(img_tree.query(q, distance_upper_bound=radius_m)[0] <= radius_m))
    return Shares(image, fragment)


def frame_gap(frame_index: int, fragment_frames: tuple[int, ...]) -> int:
    """Frames from an image to the nearest frame fused into a fragment (0: its own)."""
    f = np.asarray(fragment_frames)
    return int(np.min(np.abs(f - frame_index))) if len(f) else 1 << 30
