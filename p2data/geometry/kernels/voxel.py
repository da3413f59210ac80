"""Voxel grouping: a hash of voxel keys instead of a sort, in one pass over the points."""

from __future__ import annotations

import math

import numpy as np

from p2data.geometry.kernels.jit import jit

#: Bits per axis of the sort key (numpy's voxel_downsample: 21).
_KEY_BITS = 21


@jit
def _frame_transform(R, t, f):
    """Frame f's rotation and translation as 12 scalars, hoisted out of its points' loop."""
    return (R[f, 0, 0], R[f, 0, 1], R[f, 0, 2], R[f, 1, 0], R[f, 1, 1], R[f, 1, 2],
            R[f, 2, 0], R[f, 2, 1], R[f, 2, 2], t[f, 0], t[f, 1], t[f, 2])


@jit
def _transform_point(m, x, y, z):
    """A point by a :func:`_frame_transform`, in apply_linear's order:
    ((x*m0 + y*m1) + z*m2) + offset (the numpy reference's floats)."""
    px = x * m[0] + y * m[1] + z * m[2]
    px += m[9]
    py = x * m[3] + y * m[4] + z * m[5]
    py += m[10]
    pz = x * m[6] + y * m[7] + z * m[8]
    pz += m[11]
    return px, py, pz


@jit
def _hash3(a, b, c, mask):
    h = (a * 73856093) ^ (b * 19349663) ^ (c * 83492791)
    return h & mask


@jit
def _add_values(values, i, vsums, vcounts, k, nc):
    """Row i's values into voxel k's sums, unless one of them is NaN or infinite."""
    for j in range(nc):
        if not math.isfinite(values[i, j]):
            return
    for j in range(nc):
        vsums[k, j] += values[i, j]
    vcounts[k] += 1


@jit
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


@jit
def _voxel_kernel(pts, starts, R, t, transform, depth_max, voxel, values):
    """Group points by voxel (``floor(p / voxel)``), summing in input order.

    Cloud f (rows ``starts[f]:starts[f + 1]`` of ``pts``) is first cut at ``z <= depth_max``
    and moved by ``R[f], t[f]`` when ``transform``; ``values`` rows follow the clouds' rows.
    Returns the occupied voxels' cells (V, 3), point sums (V, 3), counts (V,), value sums
    (V, C) over finite rows and their counts.
    """
    n = pts.shape[0]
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
    for f in range(starts.shape[0] - 1):
        points = pts[starts[f]:starts[f + 1]]
        m = _frame_transform(R, t, f)
        for row in range(points.shape[0]):
            i += 1
            x, y, z = points[row, 0], points[row, 1], points[row, 2]
            if not z <= depth_max:
                continue
            if transform:
                px, py, pz = _transform_point(m, x, y, z)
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

#: Packed keys of fuse_voxels' kernel: cell + _OFFSET on each axis in _KEY_BITS bits.
_OFFSET = 1 << (_KEY_BITS - 1)
#: Fibonacci hashing's multiplier (2^64 / golden ratio).
_FIB = np.uint64(0x9E3779B97F4A7C15)


#: Bricks of _fuse_kernel: 4 x 4 x 4 voxels, a brick key of _KEY_BITS - 2 bits per axis.
_BRICK_BITS = _KEY_BITS - 2
_BRICK_OFFSET = 1 << (_BRICK_BITS - 1)


@jit
def _brick_slot(key, bits):
    """Fibonacci hashing of a brick key into a table of 2^bits slots."""
    return np.int64((np.uint64(key) * _FIB) >> np.uint64(64 - bits))


@jit
def _brick_table(bkeys, nb, bits):
    """A table of 2^bits (brick key, brick number) slots holding bricks 0 .. nb - 1."""
    cap = 1 << bits
    table = np.full((cap, 2), -1, np.int64)
    for j in range(nb):
        s = _brick_slot(bkeys[j], bits)
        while table[s, 0] >= 0:
            s = (s + 1) & (cap - 1)
        table[s, 0] = bkeys[j]
        table[s, 1] = j
    return table


@jit
def _fuse_rows(points, row, m, depth_max, voxel, keys, acc, table, bits, bricks, bkeys, st):
    """The points of one cloud from ``row`` on into the voxels (``st``: voxels, bricks, the
    last brick's key and number, updated). Returns the row to resume at once the arrays
    have grown (all full ones: the table at half), the cloud's length when done, or -1 when
    a cell is outside the key's range. The arrays are never reassigned here: the loop
    keeps them in registers (growing inside it made it 4x slower)."""
    nv, nb, last_bkey, bn = st[0], st[1], st[2], st[3]
    room, brick_room, cap = keys.shape[0], bricks.shape[0], table.shape[0]
    lo, hi = -_OFFSET, _OFFSET
    n = points.shape[0]
    while row < n:
        x, y, z = points[row, 0], points[row, 1], points[row, 2]
        if not z <= depth_max:
            row += 1
            continue
        px, py, pz = _transform_point(m, x, y, z)
        fa, fb, fc = math.floor(px / voxel), math.floor(py / voxel), math.floor(pz / voxel)
        if not (fa >= lo and fa < hi and fb >= lo and fb < hi and fc >= lo and fc < hi):
            return -1
        a, b, c = np.int64(fa), np.int64(fb), np.int64(fc)
        bkey = ((((a >> 2) + _BRICK_OFFSET) << (2 * _BRICK_BITS))
                | (((b >> 2) + _BRICK_OFFSET) << _BRICK_BITS) | ((c >> 2) + _BRICK_OFFSET))
        if bkey != last_bkey:  # neighbouring points mostly share a brick: no probe
            s = _brick_slot(bkey, bits)
            while True:
                if table[s, 0] == bkey:
                    bn = table[s, 1]
                    break
                if table[s, 0] < 0:  # a new brick
                    if nb == brick_room or 2 * (nb + 1) > cap:
                        st[0], st[1], st[2], st[3] = nv, nb, last_bkey, bn
                        return row
                    table[s, 0] = bkey
                    table[s, 1] = nb
                    bkeys[nb] = bkey
                    bn = nb
                    nb += 1
                    break
                s = (s + 1) & (cap - 1)
            last_bkey = bkey
        local = ((a & 3) << 4) | ((b & 3) << 2) | (c & 3)
        k = bricks[bn, local]
        if k < 0:  # a new voxel
            if nv == room:
                st[0], st[1], st[2], st[3] = nv, nb, last_bkey, bn
                return row
            k = nv
            bricks[bn, local] = k
            keys[k] = (((a + _OFFSET) << (2 * _KEY_BITS)) | ((b + _OFFSET) << _KEY_BITS)
                       | (c + _OFFSET))
            nv += 1
        acc[k, 0] += px
        acc[k, 1] += py
        acc[k, 2] += pz
        acc[k, 3] += 1.0
        row += 1
    st[0], st[1], st[2], st[3] = nv, nb, last_bkey, bn
    return n


@jit
def _fuse_kernel(pts, starts, R, t, depth_max, voxel):
    """``_voxel_kernel``'s grouping with a transform and no values, faster: voxels are
    found through bricks of 4 x 4 x 4 (a hash of bricks, each a dense block of 64 voxel
    numbers), so neighbouring points, which mostly fall in one brick, touch the same few
    cache lines; a voxel's point sums and count sit in one row. Voxels are numbered in the
    order first seen and summed in input order, as in ``_voxel_kernel``: the same sums.
    Returns the occupied voxels' packed keys (V,) (cell + 2^20 on each axis, 21 bits each)
    and [sum x, sum y, sum z, count] (V, 4), or ``ok`` False when a cell is outside the
    key's range (the caller falls back)."""
    n = pts.shape[0]
    room = 1024
    while room < min(n, 1 << 17):
        room *= 2
    keys = np.empty(room, np.int64)
    acc = np.zeros((room, 4))
    bits = 12
    table = np.full((1 << bits, 2), -1, np.int64)
    bricks = np.full((1024, 64), -1, np.int32)
    bkeys = np.empty(1024, np.int64)
    st = np.array([0, 0, -1, 0], np.int64)  # voxels, bricks, last brick key, its number
    for f in range(starts.shape[0] - 1):
        cloud = pts[starts[f]:starts[f + 1]]
        m = _frame_transform(R, t, f)
        row = 0
        while True:
            row = _fuse_rows(cloud, row, m, depth_max, voxel, keys, acc, table, bits,
                             bricks, bkeys, st)
            if row < 0:
                return keys[:0], acc[:0], False
            if row == cloud.shape[0]:
                break
            nv, nb = st[0], st[1]  # full: twice the room
            if nv == keys.shape[0]:
                grown_keys = np.empty(2 * nv, np.int64)
                grown_keys[:nv] = keys[:nv]
                keys = grown_keys
                grown_acc = np.zeros((2 * nv, 4))
                grown_acc[:nv] = acc[:nv]
                acc = grown_acc
            if nb == bricks.shape[0]:
                grown_bricks = np.full((2 * nb, 64), -1, np.int32)
                grown_bricks[:nb] = bricks[:nb]
                bricks = grown_bricks
                grown_bkeys = np.empty(2 * nb, np.int64)
                grown_bkeys[:nb] = bkeys[:nb]
                bkeys = grown_bkeys
            if 2 * (nb + 1) > table.shape[0]:
                bits += 1
                table = _brick_table(bkeys, nb, bits)
    nv = st[0]
    return keys[:nv], acc[:nv], True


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


def _packed(clouds) -> tuple[np.ndarray, np.ndarray]:
    """The clouds as one C-contiguous float64 (N, 3) array (one cloud: itself, where it is
    one already) and the first row of each, then N. Not a numba typed list: its methods
    compile in every process (0.9 s of every build's start), the kernels are cached."""
    if len(clouds) == 1:
        pts = np.ascontiguousarray(clouds[0], np.float64).reshape(-1, 3)
    else:
        pts = np.ascontiguousarray(np.concatenate(
            [np.asarray(c, np.float64).reshape(-1, 3) for c in clouds]))
    starts = np.zeros(len(clouds) + 1, np.int64)
    np.cumsum([len(c) for c in clouds], out=starts[1:])
    return pts, starts


_EYE = np.eye(3)[None]
_ZERO = np.zeros((1, 3))


def voxel_downsample(points: np.ndarray, voxel_size_m: float,
                     values: np.ndarray | None) -> tuple[np.ndarray, np.ndarray | None]:
    """:func:`p2data.geometry.voxel.voxel_downsample` on checked float64 input."""
    vals = np.zeros((len(points), 0)) if values is None else values
    out = _voxel_kernel(*_packed([points]), _EYE, _ZERO, False, np.inf, float(voxel_size_m),
                        np.ascontiguousarray(vals))
    return _finish_voxels(out, voxel_size_m, values is not None)


def fuse_voxels(clouds: list[np.ndarray], transforms: list[np.ndarray], depth_max_m: float,
                voxel_size_m: float) -> np.ndarray:
    """Cut each cloud at ``z <= depth_max_m``, move it by its 4x4 transform and
    voxel-downsample the union: :func:`p2data.geometry.fusion.backproject_fuse`'s work in
    one pass (points beyond +-2^20 voxels of the origin: the general kernel)."""
    T = np.asarray(transforms, np.float64).reshape(-1, 4, 4)
    args = (*_packed(clouds), np.ascontiguousarray(T[:, :3, :3]),
            np.ascontiguousarray(T[:, :3, 3]))
    keys, acc, ok = _fuse_kernel(*args, float(depth_max_m), float(voxel_size_m))
    if not ok:
        out = _voxel_kernel(*args, True, float(depth_max_m), float(voxel_size_m),
                            np.zeros((0, 0)))
        return _finish_voxels(out, voxel_size_m, False)[0]
    # The offset keys sort as numpy's keys (cells minus their minimum) do.
    order = np.argsort(keys)
    return acc[order, :3] / acc[order, 3:]
