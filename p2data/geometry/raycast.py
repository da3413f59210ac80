"""Ray casting against triangle meshes with open3d's RaycastingScene (CPU).

Rays are built by :func:`p2data.geometry.camera.pixel_rays` (our pixel-centre convention,
direction scaled so the hit parameter is the z-depth), not by open3d's
``create_rays_pinhole``, which shoots through u + 0.5.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from p2data.geometry.camera import pixel_rays


@dataclass(frozen=True)
class RayHits:
    """Result of casting one ray per pixel.

    Attributes:
        depth_m: (H, W) float32 z-depth of the first hit, 0 where nothing was hit.
        points_world: (H, W, 3) float32 world coordinates of the hits (garbage where missed).
        normals_world: (H, W, 3) float32 unit normals of the hit triangles.
        triangle_ids: (H, W) int64 index of the hit triangle, -1 where missed.
        cos_incidence: (H, W) float32 |cos| of the angle between ray and surface normal.
    """

    depth_m: np.ndarray
    points_world: np.ndarray
    normals_world: np.ndarray
    triangle_ids: np.ndarray
    cos_incidence: np.ndarray


def make_scene(vertices: np.ndarray, triangles: np.ndarray) -> o3d.t.geometry.RaycastingScene:
    """A RaycastingScene holding one mesh.

    Args:
        vertices: (V, 3) float vertices.
        triangles: (T, 3) int vertex indices.
    """
    vertices = np.asarray(vertices)
    triangles = np.asarray(triangles)
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise ValueError(f"vertices must have shape (V, 3), got {vertices.shape}")
    if triangles.ndim != 2 or triangles.shape[1] != 3:
        raise ValueError(f"triangles must have shape (T, 3), got {triangles.shape}")
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(vertices.astype(np.float32)),
        o3d.core.Tensor(triangles.astype(np.uint32)),
    )
    return scene


def cast_rays(scene: o3d.t.geometry.RaycastingScene, rays: np.ndarray) -> dict[str, np.ndarray]:
    """Cast (..., 6) float32 rays; returns open3d's result as numpy arrays."""
    result = scene.cast_rays(o3d.core.Tensor(np.ascontiguousarray(rays, dtype=np.float32)))
    return {k: v.numpy() for k, v in result.items()}


def render(
    scene: o3d.t.geometry.RaycastingScene,
    K: np.ndarray,
    T_world_camera: np.ndarray,
    height: int,
    width: int,
) -> RayHits:
    """Render z-depth, hit points and normals of a pinhole camera.

    Args:
        scene: mesh to render.
        K: (3, 3) intrinsics.
        T_world_camera: (4, 4) camera-to-world pose.
        height, width: image size.
    """
    rays = pixel_rays(K, T_world_camera, height, width)
    hit = cast_rays(scene, rays)
    t = hit["t_hit"]
    missed = ~np.isfinite(t)
    depth = np.where(missed, 0.0, t).astype(np.float32)
    points = rays[..., :3] + rays[..., 3:] * np.where(missed, 0.0, t)[..., None]
    normals = hit["primitive_normals"].astype(np.float32)
    dirs = rays[..., 3:] / np.linalg.norm(rays[..., 3:], axis=-1, keepdims=True)
    cos = np.abs((normals * dirs).sum(-1)).astype(np.float32)
    ids = hit["primitive_ids"].astype(np.int64)
    ids[missed] = -1
    return RayHits(depth, points.astype(np.float32), normals, ids, cos)
