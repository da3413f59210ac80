"""Camera kernels: back-projection, the registration splat, and the labels' visibility
(rules 1-3) and line-of-sight (rule 4) loops."""

from __future__ import annotations

import math

import numpy as np

from p2data.geometry.kernels.jit import jit


@jit
def _backproject_kernel(depth, fx, fy, cx, cy):
    h, w = depth.shape
    n = 0
    for v in range(h):
        for u in range(w):
            if depth[v, u] > 0:
                n += 1
    points = np.empty((n, 3))
    pixels = np.empty((n, 2), np.int64)
    k = 0
    for v in range(h):
        for u in range(w):
            d = depth[v, u]
            if d > 0:
                z = np.float64(d)
                points[k, 0] = (u - cx) / fx * z
                points[k, 1] = (v - cy) / fy * z
                points[k, 2] = z
                pixels[k, 0] = u
                pixels[k, 1] = v
                k += 1
    return points, pixels


def backproject(depth_m: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`p2data.geometry.camera.backproject_depth` on checked input."""
    return _backproject_kernel(np.ascontiguousarray(depth_m), K[0, 0], K[1, 1], K[0, 2],
                               K[1, 2])


@jit
def _depth_metres_kernel(raw, invalid, units_per_m):
    h, w = raw.shape
    out = np.empty((h, w), np.float32)
    n = 0
    for v in range(h):
        for u in range(w):
            d = raw[v, u]
            if d != 0 and d != invalid:
                out[v, u] = np.float32(d) / units_per_m
                n += 1
            else:
                out[v, u] = 0.0
    return out, n


def depth_metres(raw: np.ndarray, invalid: int, units_per_m: float) -> tuple[np.ndarray, int]:
    """A uint16 depth image in float32 metres, 0 where the raw value is 0 or ``invalid``:
    ``np.where(valid, raw.astype(np.float32) / np.float32(units_per_m), 0)`` in one pass,
    with the number of valid pixels."""
    return _depth_metres_kernel(np.ascontiguousarray(raw), np.uint16(invalid),
                                np.float32(units_per_m))


@jit
def _depth_units_kernel(depth, units_per_m):
    h, w = depth.shape
    out = np.empty((h, w), np.uint16)
    for v in range(h):
        for u in range(w):
            x = np.rint(np.float64(depth[v, u]) * units_per_m)
            out[v, u] = np.uint16(x) if x > 0 and x <= 65535 else 0
    return out


def depth_units(depth_m: np.ndarray, units_per_m: float) -> np.ndarray:
    """:func:`p2data.schema.depth_to_units` (float metres to the shard's uint16 units,
    rounded; 0 and out of range invalid) in one pass."""
    return _depth_units_kernel(np.ascontiguousarray(depth_m), float(units_per_m))


@jit
def _rigid(points, i, R, t):
    """Row i of points moved by R, t in apply_linear's order: ((x*m0 + y*m1) + z*m2) + t."""
    x, y, z = points[i, 0], points[i, 1], points[i, 2]
    px = x * R[0, 0] + y * R[0, 1] + z * R[0, 2]
    px += t[0]
    py = x * R[1, 0] + y * R[1, 1] + z * R[1, 2]
    py += t[1]
    pz = x * R[2, 0] + y * R[2, 1] + z * R[2, 2]
    pz += t[2]
    return px, py, pz


@jit
def _splat_kernel(points, R, t, fx, fy, cx, cy, h, w, n, half, out):
    for i in range(points.shape[0]):
        px, py, pz = _rigid(points, i, R, t)
        if not pz > 0:
            continue
        u = fx * px / pz + cx
        v = fy * py / pz + cy
        ru, rv = np.rint(u), np.rint(v)
        for dy in range(-n, n + 1):
            row = rv + dy
            if not (row >= 0 and row < h) or (half > 0 and not abs(row - v) <= half):
                continue
            for dx in range(-n, n + 1):
                col = ru + dx
                if not (col >= 0 and col < w) or (half > 0 and not abs(col - u) <= half):
                    continue
                idx = int(row) * w + int(col)
                if pz < out[idx]:
                    out[idx] = pz


def splat_min(points: np.ndarray, T: np.ndarray, K: np.ndarray, shape: tuple[int, int],
              n: int, half: float | None, out: np.ndarray) -> None:
    """The z-buffer of :func:`p2data.geometry.registration.register_depth`: each point,
    moved by ``T`` and projected with ``K``, lowers the (flat, inf-initialised) ``out`` at
    its nearest pixel offset by up to ``n`` pixels, where within ``half`` of it (None: the
    nearest pixel only)."""
    T = np.asarray(T, np.float64)
    _splat_kernel(np.ascontiguousarray(points, np.float64), np.ascontiguousarray(T[:3, :3]),
                  np.ascontiguousarray(T[:3, 3]), K[0, 0], K[1, 1], K[0, 2], K[1, 2],
                  int(shape[0]), int(shape[1]), int(n), -1.0 if half is None else float(half),
                  out)


# --- labels --------------------------------------------------------------------------

@jit
def _visible_kernel(points, R, t, fx, fy, cx, cy, depth, border, tol):
    h, w = depth.shape
    m = points.shape[0]
    index = np.empty(m, np.int64)
    uv = np.empty((m, 2))
    zs = np.empty(m)
    res = np.empty(m)
    u_hi = w - 1 - border
    v_hi = h - 1 - border
    k = 0
    for i in range(m):
        px, py, z = _rigid(points, i, R, t)
        if not z > 0:
            continue
        u = fx * px / z + cx
        v = fy * py / z + cy
        if not (u >= border and u <= u_hi and v >= border and v <= v_hi):
            continue
        d = np.float64(depth[int(np.rint(v)), int(np.rint(u))])
        r = z - d
        if not (d > 0 and abs(r) <= tol):
            continue
        c0 = min(max(int(math.floor(u)), 0), w - 2)
        r0 = min(max(int(math.floor(v)), 0), h - 2)
        near = z - tol
        ok = True
        for dr in range(2):
            for dc in range(2):
                nb = np.float64(depth[r0 + dr, c0 + dc])
                if nb > 0 and nb < near:
                    ok = False
        if ok:
            index[k] = i
            uv[k, 0] = u
            uv[k, 1] = v
            zs[k] = z
            res[k] = r
            k += 1
    return index[:k].copy(), uv[:k].copy(), zs[:k].copy(), res[:k].copy()


def visible(points: np.ndarray, T: np.ndarray, K: np.ndarray, depth_m: np.ndarray,
            border_px: float, depth_tolerance_m: float):
    """Rules 1-3 of :func:`p2data.labels.visible_points` on checked input: (index, uv, z,
    residual) of the visible points, in input order."""
    T = np.asarray(T, np.float64)
    return _visible_kernel(np.ascontiguousarray(points, np.float64),
                           np.ascontiguousarray(T[:3, :3]), np.ascontiguousarray(T[:3, 3]),
                           K[0, 0], K[1, 1], K[0, 2], K[1, 2], np.ascontiguousarray(depth_m),
                           float(border_px), float(depth_tolerance_m))


@jit
def _ray_seen(a0, a1, a2, b0, b1, b2, q_far, q_near, count, flat, h, w, tol):
    """Rule 4's samples of one ray (homogeneous depth pixel a + q b at inverse depth q,
    ``count`` of them from q_far to q_near): each must land inside the depth image on a
    valid depth no nearer than its own minus ``tol``; stops at the first that does not."""
    for k in range(count):
        q = q_far + k / max(count - 1, 1) * (q_near - q_far)
        hz = a2 + q * b2
        col = np.rint((a0 + q * b0) / hz)
        row = np.rint((a1 + q * b1) / hz)
        if not (hz > 0 and col >= 0 and col < w and row >= 0 and row < h):
            return False
        d = np.float64(flat[int(row * w + col)])
        if not (d > 0 and d >= hz / q - tol):
            return False
    return True


@jit
def _free_kernel(A, B, q_far, q_near, n, flat, h, w, tol):
    m = A.shape[0]
    ok = np.ones(m, np.bool_)
    for i in range(m):
        ok[i] = _ray_seen(A[i, 0], A[i, 1], A[i, 2], B[0], B[1], B[2], q_far[i], q_near,
                          n[i], flat, h, w, tol)
    return ok


def free_rays(A: np.ndarray, B: np.ndarray, q_far: np.ndarray, q_near: float, n: np.ndarray,
              depth: np.ndarray, tolerance_m: float) -> np.ndarray:
    """The sampling loop of :func:`p2data.labels.observed_free` (its set-up computed there)."""
    h, w = depth.shape
    return _free_kernel(np.ascontiguousarray(A), np.ascontiguousarray(B, np.float64),
                        np.ascontiguousarray(q_far), float(q_near),
                        np.ascontiguousarray(n, np.int64),
                        np.ascontiguousarray(depth).ravel(), h, w, float(tolerance_m))


@jit
def _sight_kernel(points, index, R, t, M, flat, h, w, near, tol):
    """Rule 4 on the visible rows ``index`` of a fragment's points in one pass: each point
    moved into the colour camera (``R, t``), its ray's set-up (``M``: depth intrinsics @
    colour-to-depth) and its samples, with :func:`p2data.labels.observed_free`'s operations
    in its order."""
    m = index.shape[0]
    ok = np.ones(m, np.bool_)
    q_near = 1.0 / near
    b0, b1, b2 = M[0, 3], M[1, 3], M[2, 3]
    for j in range(m):
        px, py, z = _rigid(points, index[j], R, t)
        rx, ry, rz = px / z, py / z, z / z
        a0 = rx * M[0, 0] + ry * M[0, 1] + rz * M[0, 2]
        a1 = rx * M[1, 0] + ry * M[1, 1] + rz * M[1, 2]
        a2 = rx * M[2, 0] + ry * M[2, 1] + rz * M[2, 2]
        far = z - tol
        if far < near:  # np.maximum: NaN stays NaN
            far = near
        q_far = 1.0 / far
        if not z - tol > near:
            continue  # nothing nearer than near_m to check
        hz = a2 + q_near * b2
        u_n, v_n = (a0 + q_near * b0) / hz, (a1 + q_near * b1) / hz
        hz = a2 + q_far * b2
        du = u_n - (a0 + q_far * b0) / hz
        dv = v_n - (a1 + q_far * b1) / hz
        length = np.sqrt(du * du + dv * dv)
        if not math.isfinite(length):
            continue  # the reference's count is negative there: no sample
        count = np.int64(np.ceil(length)) + 1
        ok[j] = _ray_seen(a0, a1, a2, b0, b1, b2, q_far, q_near, count, flat, h, w, tol)
    return ok


def sight(points: np.ndarray, index: np.ndarray, T_camera_points: np.ndarray, M: np.ndarray,
          depth: np.ndarray, near_m: float, tolerance_m: float) -> np.ndarray:
    """:func:`p2data.labels.line_of_sight`'s test on checked input, fused: rows ``index`` of
    ``points`` (float32 or float64, not copied), moved by ``T_camera_points`` into the
    colour camera, seen free by the depth camera (``M`` = K_depth @ T_depth_color[:3],
    ``depth`` its depth map)? (M,) bool in ``index`` order."""
    T = np.asarray(T_camera_points, np.float64)
    h, w = depth.shape
    return _sight_kernel(np.ascontiguousarray(points), np.ascontiguousarray(index, np.int64),
                         np.ascontiguousarray(T[:3, :3]), np.ascontiguousarray(T[:3, 3]),
                         np.ascontiguousarray(M, np.float64),
                         np.ascontiguousarray(depth).ravel(), h, w, float(near_m),
                         float(tolerance_m))


@jit
def _color_sums_kernel(index, pixel, color, sums, counts):
    for j in range(index.shape[0]):
        i = index[j]
        col = int(np.rint(pixel[j, 0]))
        row = int(np.rint(pixel[j, 1]))
        for c in range(3):
            sums[i, c] += np.float64(color[row, col, c])
        counts[i] += 1.0


def color_sums(index: np.ndarray, pixel: np.ndarray, color: np.ndarray, sums: np.ndarray,
               counts: np.ndarray) -> None:
    """Add each visible point's colour at its nearest pixel to ``sums`` (N, 3) and 1 to
    ``counts`` (N,): one frame of :func:`p2data.stages.pairs.chunks.point_colors`."""
    _color_sums_kernel(np.ascontiguousarray(index, np.int64),
                       np.ascontiguousarray(pixel, np.float64), np.ascontiguousarray(color),
                       sums, counts)
