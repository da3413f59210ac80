"""Judge labels against a synthetic scene's ground truth (used by the tests)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import open3d as o3d

from p2data.geometry.camera import project_points
from p2data.geometry.raycast import cast_rays, make_scene
from p2data.geometry.transforms import invert_rigid, transform_points
from p2data.schema import ShardReader


def _rays_through(uv: np.ndarray, K: np.ndarray, T_world_camera: np.ndarray):
    """Rays (origin, direction with t = z-depth) through sub-pixel positions (N, 2)."""
    d_cam = np.stack([(uv[:, 0] - K[0, 2]) / K[0, 0], (uv[:, 1] - K[1, 2]) / K[1, 1],
                      np.ones(len(uv))], 1)
    d = d_cam @ T_world_camera[:3, :3].T
    o = np.broadcast_to(T_world_camera[:3, 3], d.shape)
    return np.concatenate([o, d], 1).astype(np.float32), d


def judge_shard(shard: Path, scene_dir: Path,
                max_pairs: int | None = None) -> dict[str, np.ndarray]:
    """Per correspondence: distance to the true surface, reprojection error, occlusion.

    For each labelled (pixel, point): the ray of the pixel is cast from the TRUE colour
    camera (from synth.json); ``dist_m`` is the distance from its hit to the labelled point;
    ``reproj_px`` the distance between the stored pixel and the point's projection in the
    true colour camera; ``occluded`` whether the true camera's ray towards the point hits a
    surface more than 1 cm before it.
    """
    info = json.loads((scene_dir / "synth.json").read_text())
    mesh = o3d.io.read_triangle_mesh(str(scene_dir / "mesh.ply"))
    rc = make_scene(np.asarray(mesh.vertices), np.asarray(mesh.triangles))
    K_true = np.array(info["calibration"]["K_color"])
    r = ShardReader(shard)
    seq = r.attrs["sequence"]
    out = {"dist_m": [], "reproj_px": [], "occluded": []}
    for i in range(len(r) if max_pairs is None else min(max_pairs, len(r))):
        p = r[i]
        truth = info["sequences"][seq]
        # Frame numbers of layouts that number frames across sequences (12-Scenes).
        k = truth["frame_numbers"].index(p.frame) if "frame_numbers" in truth else p.frame
        T_true = np.array(truth["T_world_color"][k])
        # Layouts whose sequences have their own world frames (RGB-D Scenes v2) record
        # each one's place in the mesh's frame.
        T_mesh_world = np.array(truth.get("T_mesh_world", np.eye(4)))
        pts_world = transform_points(T_mesh_world @ p.T_world_fragment,
                                     p.points[p.point].astype(np.float64))
        pts_cam = transform_points(invert_rigid(T_true), pts_world)
        uv_true, z = project_points(pts_cam, K_true)
        out["reproj_px"].append(np.linalg.norm(uv_true - p.pixel, axis=1))
        rays, d = _rays_through(p.pixel.astype(np.float64), K_true, T_true)
        t = cast_rays(rc, rays)["t_hit"].astype(np.float64)
        hit = T_true[:3, 3] + d * t[:, None]
        out["dist_m"].append(np.linalg.norm(hit - pts_world, axis=1))
        rays2, _ = _rays_through(uv_true, K_true, T_true)
        t2 = cast_rays(rc, rays2)["t_hit"].astype(np.float64)
        out["occluded"].append(t2 < z - 0.01)
    return {k: np.concatenate(v) for k, v in out.items()}
