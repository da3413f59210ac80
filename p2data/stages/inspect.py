"""`p2data inspect`: summarise, verify and draw a shard."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from p2data import atomic, schema
from p2data.errors import InputError, WriteError
from p2data.geometry.camera import in_image, project_points
from p2data.geometry.transforms import compose, invert_rigid, transform_points


def _stats(x: np.ndarray) -> dict:
    if len(x) == 0:
        return {"min": None, "median": None, "max": None}
    return {"min": float(np.min(x)), "median": float(np.median(x)), "max": float(np.max(x))}


def summarize(path: Path) -> dict:
    """Counts, attributes and per-pair statistics of a shard."""
    with schema.ShardReader(path) as r:
        a, n = r.attrs, r.sizes()
        t = r.pair_table()
        counts, overlap, residual = t["correspondences"], t["overlap"], r.depth_residuals()
    cfg = a.get("config", {})
    keys = ("preset", "fragments", "frames_per_fragment", "voxel_size_m", "pairs",
            "across_sequences", "calibration", "depth_tolerance_m", "border_px",
            "min_correspondences", "free_space_near_m")
    return {
        "path": str(path),
        "scene": a.get("scene"), "sequence": a.get("sequence"), "split": a.get("split"),
        "part": a.get("part"), "frame_range": a.get("frame_range"),
        "dataset": a.get("dataset"),
        "format": a.get("format"), "format_version": a.get("format_version"),
        "format_minor": a.get("format_minor", 0),
        "created_with": a.get("created_with"),
        "config": {k: cfg.get(k) for k in keys},
        "fragments": n["fragments"], "points": n["points"], "pairs": n["pairs"],
        "correspondences": n["correspondences"],
        "correspondences_per_pair": _stats(counts),
        "overlap": _stats(overlap),
        "abs_depth_residual_m": _stats(np.abs(residual)),
        "safe_radius_px": a.get("safe_radius_px"), "safe_radius_m": a.get("safe_radius_m"),
        "dropped": a.get("dropped"),
    }


def format_summary(s: dict) -> str:
    """Human-readable summary."""
    def st(d, fmt):
        return "-" if d["min"] is None else \
            f"min {d['min']:{fmt}} / median {d['median']:{fmt}} / max {d['max']:{fmt}}"
    cfg = ", ".join(f"{k}={v}" for k, v in s["config"].items())
    drops = s.get("dropped") or {}
    n_drop = len(drops.get("frames", [])) + len(drops.get("fragments", []))
    pair_drops = ", ".join(f"{p['reason']} {p['count']}" for p in drops.get("pairs", []))
    return "\n".join([
        f"shard       {s['path']}",
        f"scene       {s['scene']} / {s['sequence']} ({s['split']}), part {s['part']}, "
        f"frames {s['frame_range']}, source {s['dataset']}",
        f"format      {s['format']} v{s['format_version']}.{s['format_minor']} "
        f"({s['created_with']})",
        f"config      {cfg}",
        f"fragments   {s['fragments']} ({s['points']} points)",
        f"pairs       {s['pairs']}",
        f"corr        {s['correspondences']}",
        f"corr/pair   {st(s['correspondences_per_pair'], '.0f')}",
        f"overlap     {st(s['overlap'], '.3f')}",
        f"|residual|  {st(s['abs_depth_residual_m'], '.4f')} m",
        f"safe radii  R_I = {s['safe_radius_px']} px, R_P = {s['safe_radius_m']} m",
        f"dropped     {n_drop} frames/fragments; pairs: {pair_drops or 'none'}",
    ])


def verify(path: Path) -> list[str]:
    """Every problem found: schema, dtypes, bounds, offsets, rigid poses, checksums."""
    return schema.validate(path, full=True) + schema.manifest_problems(path)


def _colorize(values: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """(N,) values -> (N, 3) uint8 RGB through OpenCV's turbo map."""
    t = np.clip((values - lo) / max(hi - lo, 1e-9), 0, 1)
    bgr = cv2.applyColorMap((t * 255).astype(np.uint8).reshape(-1, 1), cv2.COLORMAP_TURBO)
    return bgr.reshape(-1, 3)[:, ::-1]


def render_pair(path: Path, pair: int, out: Path, color_by: str = "depth") -> Path:
    """Draw a pair: left, the image with labelled pixels coloured by depth (or residual);
    right, all fragment points projected into the camera (z-buffered, own colours), with
    the image's outline, so the fragment's reach and alignment can be judged at a glance."""
    if color_by not in ("depth", "residual"):
        raise InputError(f"color_by must be depth or residual, got {color_by!r}")
    with schema.ShardReader(path) as r:
        if not 0 <= pair < len(r):
            raise InputError(f"{path}: pair {pair} out of range (shard has {len(r)} pairs)")
        p = r[pair]
    h, w = p.image.shape[:2]
    left = (p.image.astype(np.float32) * 0.5).astype(np.uint8)
    pts_cam = transform_points(compose(invert_rigid(p.T_world_camera), p.T_world_fragment),
                               p.points.astype(np.float64))
    z_lab = pts_cam[p.point, 2]
    if color_by == "depth":
        col = _colorize(z_lab, *np.percentile(z_lab, [2, 98])) if len(z_lab) else np.zeros((0, 3))
    else:
        col = _colorize(np.abs(p.depth_residual), 0.0, 0.03)
    px = np.rint(p.pixel).astype(np.int64)
    left[px[:, 1], px[:, 0]] = col
    # Right: the whole fragment projected, nearest point per pixel, drawn in its colour.
    right = np.full((h, w, 3), 40, np.uint8)
    uv, z = project_points(pts_cam, p.K)
    ok = in_image(uv, z, h, w)
    c, rr = np.rint(uv[ok, 0]).astype(np.int64), np.rint(uv[ok, 1]).astype(np.int64)
    order = np.argsort(-z[ok], kind="stable")  # far first, near overwrite
    for dr, dc in ((1, 1), (1, 0), (0, 1), (0, 0)):  # 2x2 dots, so sparse clouds read well
        right[np.clip(rr[order] + dr, 0, h - 1), np.clip(c[order] + dc, 0, w - 1)] = \
            p.colors[ok][order]
    canvas = np.concatenate([left, np.full((h, 8, 3), 255, np.uint8), right], axis=1)
    bgr = np.ascontiguousarray(canvas[..., ::-1])
    # Two short lines, so long shard or image names stay inside the left panel.
    lines = (f"pair {pair}: {p.image_name or f'frame {p.frame}'}",
             f"fragment {p.fragment}, {len(p.point)} labels, overlap {p.overlap:.2f}, "
             f"colour = {color_by}")
    for k, text in enumerate(lines):
        cv2.putText(bgr, text, (8, 20 + 18 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                    (255, 255, 255), 1, cv2.LINE_AA)
    cv2.putText(bgr, "fragment points (own colours)", (w + 16, 20), cv2.FONT_HERSHEY_SIMPLEX,
                0.5, (255, 255, 255), 1, cv2.LINE_AA)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    ok, png = cv2.imencode(".png", bgr)
    if not ok:
        raise WriteError(f"{out}: OpenCV could not encode the PNG")
    atomic.write_bytes(out, png.tobytes())
    return out
