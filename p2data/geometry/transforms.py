"""Rigid transforms as 4x4 float64 matrices (``T_a_b`` maps frame-b coordinates to frame a)."""

from __future__ import annotations

import numpy as np


def _check_T(T: np.ndarray, name: str) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.shape[-2:] != (4, 4):
        raise ValueError(f"{name} must have shape (..., 4, 4), got {T.shape}")
    return T


def rotation_deviation(R: np.ndarray) -> float:
    """Largest absolute entry of ``R^T R - I``: 0 for an exact rotation.

    Args:
        R: (3, 3) matrix.
    """
    R = np.asarray(R, dtype=np.float64)
    if R.shape != (3, 3):
        raise ValueError(f"R must have shape (3, 3), got {R.shape}")
    # Damaged poses hold huge numbers (bench/faults.py: 1e308): their products overflow to
    # inf, which is the answer, without numpy's warning on stderr
    with np.errstate(over="ignore", invalid="ignore"):
        dev = float(np.abs(compose(R.T, R) - np.eye(3)).max())
    return dev if np.isfinite(dev) else float("inf")


def determinant(R: np.ndarray) -> float:
    """det of a (3, 3) matrix, written out (no LAPACK; inf or nan for huge entries, without
    a warning)."""
    R = np.asarray(R, dtype=np.float64)
    if R.shape != (3, 3):
        raise ValueError(f"R must have shape (3, 3), got {R.shape}")
    with np.errstate(over="ignore", invalid="ignore"):
        return _det3(R)


def orthonormalize_rotation(R: np.ndarray) -> np.ndarray:
    """Nearest rotation matrix (Frobenius norm) to ``R``: its polar factor, by Newton's
    iteration ``R <- (R + R^-T) / 2`` with the inverse written out (cofactors over the
    determinant).

    Not through LAPACK's SVD: its result depends on the BLAS kernels of the CPU
    (bench/faults.py measured other bits under OpenBLAS's Haswell and Prescott kernels),
    and every 7-Scenes and ScanNet pose passes through here. Separate IEEE multiplies and
    adds in a fixed order give the same bits on every CPU.

    Args:
        R: (3, 3) matrix close to a rotation (positive determinant).

    Returns:
        (3, 3) float64 with ``R^T R = I`` and ``det = +1``.
    """
    R = np.asarray(R, dtype=np.float64)
    if R.shape != (3, 3):
        raise ValueError(f"R must have shape (3, 3), got {R.shape}")
    if not np.all(np.isfinite(R)) or not _det3(R) > 0:
        raise ValueError(f"R must be finite with a positive determinant, got {R.tolist()}")
    for _ in range(POLAR_ITERATIONS):
        nxt = 0.5 * (R + _cofactor3(R) / _det3(R))
        if np.array_equal(nxt, R):
            break
        R = nxt
    return R


#: Newton steps of :func:`orthonormalize_rotation` at most (quadratic convergence: a matrix
#: 1e-2 from a rotation reaches double precision in about five; the loop stops when a step
#: changes nothing, or alternates in the last bit).
POLAR_ITERATIONS = 12


def _cofactor3(R: np.ndarray) -> np.ndarray:
    """The cofactor matrix of a 3x3 matrix (= det(R) R^-T), written out."""
    c = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            r0, r1 = (i + 1) % 3, (i + 2) % 3
            c0, c1 = (j + 1) % 3, (j + 2) % 3
            c[i, j] = R[r0, c0] * R[r1, c1] - R[r0, c1] * R[r1, c0]
    return c


def _det3(R: np.ndarray) -> float:
    return float(R[0, 0] * (R[1, 1] * R[2, 2] - R[1, 2] * R[2, 1])
                 - R[0, 1] * (R[1, 0] * R[2, 2] - R[1, 2] * R[2, 0])
                 + R[0, 2] * (R[1, 0] * R[2, 1] - R[1, 1] * R[2, 0]))


def compose(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """``A @ B`` for (stacks of) small matrices, (..., n, k) @ (..., k, m) -> (..., n, m)
    float64, summed term by term in a fixed order without BLAS.

    Every pose and label of a shard is set up by products of 4x4 matrices. BLAS kernels
    round those differently on CPUs with and without fused multiply-add (bench/faults.py
    builds under OpenBLAS's Haswell and Prescott kernels: the content hashes differed);
    separate IEEE multiplies and adds give the same bits on every CPU.
    """
    A = np.asarray(A, dtype=np.float64)
    B = np.asarray(B, dtype=np.float64)
    if A.ndim < 2 or B.ndim < 2 or A.shape[-1] != B.shape[-2]:
        raise ValueError(f"compose needs (..., n, k) and (..., k, m), got {A.shape} and "
                         f"{B.shape}")
    out = A[..., :, 0:1] * B[..., 0:1, :]
    for k in range(1, A.shape[-1]):
        out = out + A[..., :, k:k + 1] * B[..., k:k + 1, :]
    return out


def invert_rigid(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transform(s) using the transpose of the rotation.

    Args:
        T: (..., 4, 4) rigid transforms.

    Returns:
        (..., 4, 4) float64 inverse.
    """
    T = _check_T(T, "T")
    R = T[..., :3, :3]
    t = T[..., :3, 3:]
    out = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3:] = -compose(Rt, t)
    out[..., 3, 3] = 1.0
    return out


def apply_linear(M: np.ndarray, v: np.ndarray, offset: np.ndarray | None = None) -> np.ndarray:
    """``v @ M.T + offset`` for (N, 3) rows and a (3, 3) matrix, as float64.

    Written out per column: with OpenCV imported, numpy's BLAS matmul on tall (N, 3) arrays
    was measured 10x slower here (thread contention), and this form needs no BLAS at all.
    """
    v = np.asarray(v)
    out = np.empty(v.shape[:-1] + (3,), dtype=np.float64)
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    for i in range(3):
        out[..., i] = x * M[i, 0] + y * M[i, 1] + z * M[i, 2]
        if offset is not None:
            out[..., i] += offset[i]
    return out


def transform_points(T_a_b: np.ndarray, points_b: np.ndarray) -> np.ndarray:
    """Map (N, 3) points from frame b to frame a.

    Args:
        T_a_b: (4, 4) transform.
        points_b: (N, 3) points in frame b.

    Returns:
        (N, 3) points in frame a, dtype of ``points_b`` if floating, else float64.
    """
    T_a_b = _check_T(T_a_b, "T_a_b")
    points_b = np.asarray(points_b)
    if points_b.ndim != 2 or points_b.shape[1] != 3:
        raise ValueError(f"points_b must have shape (N, 3), got {points_b.shape}")
    dtype = points_b.dtype if np.issubdtype(points_b.dtype, np.floating) else np.float64
    return apply_linear(T_a_b[:3, :3], points_b, T_a_b[:3, 3]).astype(dtype, copy=False)


def rigid_error(T: np.ndarray) -> float:
    """How far a 4x4 matrix is from rigid: max of rotation deviation, |det - 1|, bottom row.

    Args:
        T: (4, 4) matrix.
    """
    T = _check_T(T, "T")
    if not np.all(np.isfinite(T)):
        return float("inf")
    R = T[:3, :3]
    bottom = np.abs(T[3] - np.array([0.0, 0.0, 0.0, 1.0])).max()
    return float(max(rotation_deviation(R), abs(determinant(R) - 1.0), bottom))


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """Camera-to-world pose of an OpenCV camera (x right, y down, z forward) at ``eye``.

    Args:
        eye: (3,) camera centre in world.
        target: (3,) point the optical axis passes through.
        up: (3,) world direction that appears upwards in the image.

    Returns:
        (4, 4) float64 ``T_world_camera``.
    """
    eye, target, up = (np.asarray(a, dtype=np.float64).reshape(3) for a in (eye, target, up))
    z = target - eye
    norm = np.linalg.norm(z)
    if norm == 0:
        raise ValueError("look_at: eye and target coincide")
    z /= norm
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("look_at: up is parallel to the viewing direction")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T


def quaternion_to_rotation(q_xyzw: np.ndarray) -> np.ndarray:
    """(..., 4) quaternions (x, y, z, w), any norm > 0 -> (..., 3, 3) rotation matrices."""
    q = np.asarray(q_xyzw, dtype=np.float64)
    if q.shape[-1] != 4:
        raise ValueError(f"q_xyzw must have shape (..., 4), got {q.shape}")
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if not np.all(n > 0):
        raise ValueError("q_xyzw holds a zero quaternion")
    x, y, z, w = np.moveaxis(q / n, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def rotation_to_quaternion(R: np.ndarray) -> np.ndarray:
    """(3, 3) rotation -> unit (4,) quaternion (x, y, z, w) with w >= 0 (Shepperd's method:
    the largest of the four diagonal combinations, so no division by a small number)."""
    R = np.asarray(R, np.float64)
    if R.shape != (3, 3):
        raise ValueError(f"R must have shape (3, 3), got {R.shape}")
    tr = np.trace(R)
    k = int(np.argmax([R[0, 0], R[1, 1], R[2, 2], tr]))
    if k == 3:
        s = 2.0 * np.sqrt(1.0 + tr)
        q = [(R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s, s / 4]
    else:
        i, j, m = k, (k + 1) % 3, (k + 2) % 3
        s = 2.0 * np.sqrt(1.0 + R[i, i] - R[j, j] - R[m, m])
        q = [0.0] * 4
        q[i] = s / 4
        q[j] = (R[j, i] + R[i, j]) / s
        q[m] = (R[m, i] + R[i, m]) / s
        q[3] = (R[m, j] - R[j, m]) / s
    q = np.array(q) / _norm(q)
    return -q if q[3] < 0 else q


def _dot(a: np.ndarray, b: np.ndarray) -> float:
    """The dot product of two short vectors, summed left to right (no BLAS)."""
    a, b = np.asarray(a, np.float64).ravel(), np.asarray(b, np.float64).ravel()
    total = 0.0
    for x, y in zip(a.tolist(), b.tolist(), strict=True):
        total += x * y
    return total


def _norm(v: np.ndarray) -> float:
    return float(np.sqrt(_dot(v, v)))


def slerp(q0_xyzw: np.ndarray, q1_xyzw: np.ndarray, t: float) -> np.ndarray:
    """Spherical linear interpolation between two (4,) quaternions, t in [0, 1], along the
    shorter arc; returns a unit (4,) quaternion (x, y, z, w)."""
    # Dot products and norms written out, not numpy's (BLAS ddot rounds differently with
    # and without FMA: TUM's interpolated poses differed under OpenBLAS's Prescott kernel).
    q0 = np.asarray(q0_xyzw, np.float64) / _norm(q0_xyzw)
    q1 = np.asarray(q1_xyzw, np.float64) / _norm(q1_xyzw)
    d = _dot(q0, q1)
    if d < 0:  # q and -q are the same rotation: take the shorter way
        q1, d = -q1, -d
    if d > 0.9995:  # nearly parallel: linear, renormalised
        q = q0 + t * (q1 - q0)
        return q / _norm(q)
    theta = np.arccos(d)
    return (np.sin((1 - t) * theta) * q0 + np.sin(t * theta) * q1) / np.sin(theta)
