"""Compiled kernels (numba) for build-pairs' hot loops, bit-exact with the numpy code.

Each kernel does what a numpy function in ``p2data.geometry`` / ``p2data.labels`` does, in
one pass over the points and with the same floating-point operations in the same order
(no fast-math, no fused multiply-add), so the shards are byte-identical whichever runs:

- :func:`voxel_downsample` / :func:`fuse_voxels`: voxel grouping with a hash of voxel keys
  instead of a sort (sums in input order, as ``np.bincount``; only the occupied voxels are
  sorted), fused with the depth cut and the rigid transform of every frame;
- :func:`backproject`: valid depth pixels to camera points;
- :func:`splat_min`: the z-buffered splat that registers depth into the colour camera;
- :func:`visible`: rules 1-3 of the labels (inside the image, depth agrees, no occluder);
- :func:`free_rays`: rule 4's line-of-sight samples (each ray stops at its first unseen
  sample).

The numpy versions stay the reference: ``P2DATA_KERNELS=numpy`` runs them (tests compare
both on random and edge-case input). Compiled code is cached on disk (numba's
``cache=True``: beside this file, or in numba's user cache where that is read-only), so a
machine compiles once; :func:`warm_up` compiles in the main process before workers start.
"""

from __future__ import annotations

import math
import os
import time

import numpy as np

try:
    import numba
except ImportError:  # numba is a dependency; this keeps a broken install usable
    numba = None

#: "numba" (default) or "numpy" (the reference code), from the environment.
MODE = os.environ.get("P2DATA_KERNELS", "numba").strip().lower()
if MODE not in ("numba", "numpy"):
    raise ValueError(f"P2DATA_KERNELS must be numba or numpy, got {MODE!r}")


def enabled() -> bool:
    """Whether the compiled kernels run (numba importable and not switched off)."""
    return numba is not None and MODE == "numba"


def numba_version() -> str | None:
    return None if numba is None else numba.__version__


def _jit(fn):
    if numba is None:
        return fn
    # error_model="numpy": 0/0 gives NaN as in numpy (no ZeroDivisionError).
    return numba.njit(cache=True, nogil=True, error_model="numpy")(fn)


# --- voxel grouping -------------------------------------------------------------------

#: Bits per axis of the sort key (numpy's voxel_downsample: 21).
_KEY_BITS = 21


@_jit
def _hash3(a, b, c, mask):
    h = (a * 73856093) ^ (b * 19349663) ^ (c * 83492791)
    return h & mask


@_jit
def _add_values(values, i, vsums, vcounts, k, nc):
    """Row i's values into voxel k's sums, unless one of them is NaN or infinite."""
    for j in range(nc):
        if not math.isfinite(values[i, j]):
            return
    for j in range(nc):
        vsums[k, j] += values[i, j]
    vcounts[k] += 1


@_jit
def _grown(cells, sums, counts, vsums, vcounts, nv, cap):
    """The voxel arrays with room for cap // 2 voxels, and a table of cap slots holding the
    first nv voxels."""
    room = cap // 2
    out = (np.empty((room, 3), np.int64), np.zeros((room, 3)), np.zeros(room, np.int64),
           np.zeros((room, vsums.shape[1])), np.zeros(room, np.int64))
    out[0][:nv] = cells[:nv]
    out[1][:nv] = sums[:nv]
    out[2][:nv] = counts[:nv]
    out[3][:nv] = vsums[:nv]
    out[4][:nv] = vcounts[:nv]
    mask = cap - 1
    table = np.full(cap, -1, np.int64)
    for j in range(nv):
        s = _hash3(out[0][j, 0], out[0][j, 1], out[0][j, 2], mask)
        while table[s] >= 0:
            s = (s + 1) & mask
        table[s] = j
    return out[0], out[1], out[2], out[3], out[4], table


@_jit
def _voxel_kernel(clouds, R, t, transform, depth_max, voxel, values):
    """Group points by voxel (``floor(p / voxel)``), summing in input order.

    Cloud f (a list of (N_f, 3) arrays, no copy into one) is first cut at ``z <= depth_max``
    and moved by ``R[f], t[f]`` when ``transform``; ``values`` rows follow the clouds' rows.
    Returns the occupied voxels' cells (V, 3), point sums (V, 3), counts (V,), value sums
    (V, C) over finite rows and their counts.
    """
    n = 0
    for f in range(len(clouds)):
        n += clouds[f].shape[0]
    nc = values.shape[1]
    cap = 1024
    while cap < 2 * min(n, 1 << 17):
        cap *= 2
    mask = cap - 1
    table = np.full(cap, -1, np.int64)
    room = cap // 2
    cells = np.empty((room, 3), np.int64)
    sums = np.zeros((room, 3))
    counts = np.zeros(room, np.int64)
    vsums = np.zeros((room, nc))
    vcounts = np.zeros(room, np.int64)
    nv = 0
    last, la, lb, lc = -1, np.int64(0), np.int64(0), np.int64(0)
    i = -1
    for f in range(len(clouds)):
        points = clouds[f]
        r00, r01, r02 = R[f, 0, 0], R[f, 0, 1], R[f, 0, 2]
        r10, r11, r12 = R[f, 1, 0], R[f, 1, 1], R[f, 1, 2]
        r20, r21, r22 = R[f, 2, 0], R[f, 2, 1], R[f, 2, 2]
        t0, t1, t2 = t[f, 0], t[f, 1], t[f, 2]
        for row in range(points.shape[0]):
            i += 1
            x, y, z = points[row, 0], points[row, 1], points[row, 2]
            if not z <= depth_max:
                continue
            if transform:
                # apply_linear's order: ((x*m0 + y*m1) + z*m2) + offset
                px = x * r00 + y * r01 + z * r02
                px += t0
                py = x * r10 + y * r11 + z * r12
                py += t1
                pz = x * r20 + y * r21 + z * r22
                pz += t2
            else:
                px, py, pz = x, y, z
            a = np.int64(math.floor(px / voxel))
            b = np.int64(math.floor(py / voxel))
            c = np.int64(math.floor(pz / voxel))
            # Neighbouring pixels mostly share a voxel: reuse the last one found.
            if last >= 0 and a == la and b == lb and c == lc:
                k = last
            else:
                s = _hash3(a, b, c, mask)
                while True:
                    k = table[s]
                    if k < 0 or (cells[k, 0] == a and cells[k, 1] == b and cells[k, 2] == c):
                        break
                    s = (s + 1) & mask
                if k < 0:
                    if nv == room:  # full: twice the slots, rehashed
                        cap *= 2
                        mask = cap - 1
                        room = cap // 2
                        cells, sums, counts, vsums, vcounts, table = _grown(
                            cells, sums, counts, vsums, vcounts, nv, cap)
                        s = _hash3(a, b, c, mask)
                        while table[s] >= 0:
                            s = (s + 1) & mask
                    k = nv
                    table[s] = k
                    cells[k, 0], cells[k, 1], cells[k, 2] = a, b, c
                    nv += 1
            sums[k, 0] += px
            sums[k, 1] += py
            sums[k, 2] += pz
            counts[k] += 1
            if nc:
                _add_values(values, i, vsums, vcounts, k, nc)
            last, la, lb, lc = k, a, b, c
    return cells[:nv], sums[:nv], counts[:nv], vsums[:nv], vcounts[:nv]


def _finish_voxels(out, voxel_size_m: float, with_values: bool):
    """Sort the occupied voxels as numpy's unique() does and divide the sums."""
    cells, sums, counts, vsums, vcounts = out
    if len(cells) == 0:
        return np.zeros((0, 3)), (np.zeros((0, vsums.shape[1])) if with_values else None)
    cells = cells - cells.min(axis=0)
    if int(cells.max()) >= 1 << _KEY_BITS:
        raise ValueError(f"points span more than {2 ** 21} voxels of {voxel_size_m} m on an axis")
    keys = (cells[:, 0] << 42) | (cells[:, 1] << 21) | cells[:, 2]
    order = np.argsort(keys)
    centroids = sums[order] / counts[order][:, None]
    if not with_values:
        return centroids, None
    with np.errstate(invalid="ignore", divide="ignore"):
        means = vsums[order] / vcounts[order].astype(np.float64)[:, None]
    return centroids, means


def _cloud_list(clouds):
    """A numba typed list of C-contiguous float64 (N, 3) arrays (views where possible)."""
    out = numba.typed.List()
    for c in clouds:
        out.append(np.ascontiguousarray(c, np.float64))
    return out


_EYE = np.eye(3)[None]
_ZERO = np.zeros((1, 3))


def voxel_downsample(points: np.ndarray, voxel_size_m: float,
                     values: np.ndarray | None) -> tuple[np.ndarray, np.ndarray | None]:
    """:func:`p2data.geometry.voxel.voxel_downsample` on checked float64 input."""
    vals = np.zeros((len(points), 0)) if values is None else values
    out = _voxel_kernel(_cloud_list([points]), _EYE, _ZERO, False, np.inf, float(voxel_size_m),
                        np.ascontiguousarray(vals))
    return _finish_voxels(out, voxel_size_m, values is not None)


def fuse_voxels(clouds: list[np.ndarray], transforms: list[np.ndarray], depth_max_m: float,
                voxel_size_m: float) -> np.ndarray:
    """Cut each cloud at ``z <= depth_max_m``, move it by its 4x4 transform and
    voxel-downsample the union: :func:`p2data.geometry.fusion.backproject_fuse`'s work in
    one pass."""
    T = np.asarray(transforms, np.float64).reshape(-1, 4, 4)
    out = _voxel_kernel(_cloud_list(clouds), np.ascontiguousarray(T[:, :3, :3]),
                        np.ascontiguousarray(T[:, :3, 3]), True, float(depth_max_m),
                        float(voxel_size_m), np.zeros((0, 0)))
    return _finish_voxels(out, voxel_size_m, False)[0]


# --- cameras -----------------------------------------------------------------------------

@_jit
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


@_jit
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


@_jit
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


# --- labels ------------------------------------------------------------------------------

@_jit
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


@_jit
def _free_kernel(A, B, q_far, q_near, n, flat, h, w, tol):
    m = A.shape[0]
    ok = np.ones(m, np.bool_)
    for i in range(m):
        count = n[i]
        a0, a1, a2 = A[i, 0], A[i, 1], A[i, 2]
        for k in range(count):
            q = q_far[i] + k / max(count - 1, 1) * (q_near - q_far[i])
            hz = a2 + q * B[2]
            col = np.rint((a0 + q * B[0]) / hz)
            row = np.rint((a1 + q * B[1]) / hz)
            seen = False
            if hz > 0 and col >= 0 and col < w and row >= 0 and row < h:
                d = np.float64(flat[int(row * w + col)])
                seen = d > 0 and d >= hz / q - tol
            if not seen:
                ok[i] = False
                break
    return ok


def free_rays(A: np.ndarray, B: np.ndarray, q_far: np.ndarray, q_near: float, n: np.ndarray,
              depth: np.ndarray, tolerance_m: float) -> np.ndarray:
    """The sampling loop of :func:`p2data.labels.observed_free` (its set-up computed there)."""
    h, w = depth.shape
    return _free_kernel(np.ascontiguousarray(A), np.ascontiguousarray(B, np.float64),
                        np.ascontiguousarray(q_far), float(q_near),
                        np.ascontiguousarray(n, np.int64),
                        np.ascontiguousarray(depth).ravel(), h, w, float(tolerance_m))


# --- compile once --------------------------------------------------------------------------

def _kernels():
    """The kernels called from Python (their helpers compile into them)."""
    return (_voxel_kernel, _backproject_kernel, _splat_kernel, _visible_kernel, _free_kernel)


def cached() -> bool:
    """Whether numba's on-disk cache holds every kernel for this source (a quick look at
    its index files, without loading the compiled code)."""
    if not enabled():
        return False
    try:
        # numba's cache index; an index of another source stamp reads as empty.
        return all(len(fn._cache._cache_file._load_index()) for fn in _kernels())
    except Exception:  # another numba version's layout: say no, warm_up() will tell
        return False


def ensure_compiled() -> float:
    """:func:`warm_up` unless the cache is complete already (then nothing is loaded here:
    a process that only writes shards never needs the kernels); returns seconds spent."""
    if not enabled() or cached():
        return 0.0
    return warm_up()


def warm_up() -> float:
    """Compile (or load from the on-disk cache) every kernel for the dtypes builds use;
    returns the seconds it took. Called in the main process before workers start, so a
    machine's first build compiles once and the workers load the cache."""
    if not enabled():
        return 0.0
    t0 = time.perf_counter()
    K = np.array([[500.0, 0, 2.0], [0, 500.0, 2.0], [0, 0, 1]])
    T = np.eye(4)
    for dtype in (np.float32, np.float64):
        depth = np.ones((4, 4), dtype)
        pts, _ = backproject(depth, K)
        visible(pts, T, K, depth, 0.0, 0.01)
        free_rays(np.ones((1, 3)), np.ones(3), np.ones(1), 1.0, np.ones(1, np.int64), depth,
                  0.01)
    splat_min(pts, T, K, (4, 4), 1, 0.6, np.full(16, np.inf))
    voxel_downsample(pts, 0.1, None)
    voxel_downsample(pts, 0.1, np.ones((len(pts), 3)))
    fuse_voxels([pts], [T], 10.0, 0.1)
    return time.perf_counter() - t0
