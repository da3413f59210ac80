"""The labelling rules: which points of a fragment a colour image sees, and where.

docs/format.md ("How correspondences are labelled") states them; each function here names
the rule it implements:

1. in front of the camera and at least ``border_px`` inside the image
   (:func:`inside_image`, :func:`visible_points`);
2. the registered depth at the nearest pixel is valid and within ``depth_tolerance_m`` of
   the point's z (:func:`visible_points`);
3. no occluder: none of the 2x2 pixels around the projection holds a valid depth more than
   ``depth_tolerance_m`` nearer (:func:`visible_points`);
4. seen through free space by the depth camera, where depth was registered from another
   camera (:func:`observed_free`, :func:`line_of_sight`);
5. fragments with normals (TSDF): facing the camera at ``min_view_cos`` or more
   (:func:`facing`, :func:`visible_in`).

Pure functions of arrays and cameras (a :class:`~p2data.datasets.base.Frame` holds a
frame's images and cameras): no files, no pool, no logging. The build stage composes them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from p2data.datasets.base import Frame
from p2data.geometry import kernels
from p2data.geometry.camera import project_points
from p2data.geometry.transforms import apply_linear, compose, invert_rigid, transform_points


@dataclass(frozen=True)
class Visible:
    """Points of a cloud visible in an image.

    Attributes:
        index: (M,) int64 rows of the visible points in the cloud, ascending (each once).
        pixel: (M, 2) float64 sub-pixel (u, v) of their projections.
        z: (M,) float64 their depth in the camera.
        depth_residual: (M,) float64 ``z - depth`` at the nearest pixel.
    """

    index: np.ndarray
    pixel: np.ndarray
    z: np.ndarray
    depth_residual: np.ndarray

    def __len__(self) -> int:
        return len(self.index)

    def take(self, keep: np.ndarray) -> Visible:
        """The visible points selected by a boolean mask or index array."""
        return Visible(self.index[keep], self.pixel[keep], self.z[keep],
                       self.depth_residual[keep])


@dataclass(frozen=True)
class LabelRules:
    """The rules' parameters (fields of :class:`p2data.config.BuildPairsConfig`, same names
    and meanings)."""

    border_px: float
    depth_tolerance_m: float
    min_view_cos: float
    free_space_near_m: float

    @classmethod
    def from_config(cls, cfg) -> LabelRules:
        """The rules of a build config."""
        return cls(cfg.border_px, cfg.depth_tolerance_m, cfg.min_view_cos,
                   cfg.free_space_near_m)


def inside_image(uv: np.ndarray, shape_hw: tuple[int, int], border_px: float) -> np.ndarray:
    """(N,) whether sub-pixel positions (N, 2) lie at least ``border_px`` inside an image of
    ``shape_hw`` (pixel centres at integers: the image spans 0 .. W - 1): rule 1's image
    test."""
    h, w = shape_hw
    return ((uv[:, 0] >= border_px) & (uv[:, 0] <= w - 1 - border_px)
            & (uv[:, 1] >= border_px) & (uv[:, 1] <= h - 1 - border_px))


def visible_points(
    points_cloud: np.ndarray,
    T_camera_cloud: np.ndarray,
    K: np.ndarray,
    depth_m: np.ndarray,
    border_px: float,
    depth_tolerance_m: float,
) -> Visible:
    """Points of a cloud that a camera with a depth map sees, with their pixels: rules 1
    (in front, inside the image by ``border_px``), 2 (the depth at the nearest pixel agrees
    within ``depth_tolerance_m``) and 3 (no occluder in the 2x2 pixels around).

    A point is visible when it is in front of the camera, projects inside the image at
    least ``border_px`` from its edge, the depth at its nearest pixel is valid and agrees
    with its z within ``depth_tolerance_m``, and no pixel around the projection (the 2x2
    pixels whose centres surround it) holds a valid depth nearer than ``z -
    depth_tolerance_m``: a point next to an occluding edge is not labelled, since a
    sub-pixel error would put it on the occluder.

    Args:
        points_cloud: (N, 3) points in the cloud's frame.
        T_camera_cloud: (4, 4) cloud-to-camera transform.
        K: (3, 3) camera intrinsics.
        depth_m: (H, W) float depth of this camera in metres, 0 = invalid.
        border_px: margin from the image edge in pixels (>= 0).
        depth_tolerance_m: largest |z - depth| accepted (> 0).

    Returns:
        The visible points (possibly none: typed empty arrays).
    """
    depth_m = np.asarray(depth_m)
    if depth_m.ndim != 2:
        raise ValueError(f"depth_m must have shape (H, W), got {depth_m.shape}")
    if border_px < 0 or not depth_tolerance_m > 0:
        raise ValueError(f"need border_px >= 0 and depth_tolerance_m > 0, got {border_px}, "
                         f"{depth_tolerance_m}")
    h, w = depth_m.shape
    points_cloud = np.asarray(points_cloud, dtype=np.float64)
    if kernels.enabled() and h >= 2 and w >= 2 and points_cloud.ndim == 2 \
            and points_cloud.shape[1] == 3 and np.shape(T_camera_cloud) == (4, 4):
        return Visible(*kernels.visible(points_cloud, T_camera_cloud, np.asarray(K, np.float64),
                                        depth_m, border_px, depth_tolerance_m))
    pts = transform_points(T_camera_cloud, points_cloud)
    uv, z = project_points(pts, K)
    with np.errstate(invalid="ignore"):
        inside = (z > 0) & inside_image(uv, (h, w), border_px)
    idx = np.nonzero(inside)[0]
    uv, z = uv[idx], z[idx]
    col = np.rint(uv[:, 0]).astype(np.int64)
    row = np.rint(uv[:, 1]).astype(np.int64)
    d = depth_m[row, col].astype(np.float64)
    residual = z - d
    ok = (d > 0) & (np.abs(residual) <= depth_tolerance_m)
    # Occluder test on the 2x2 neighbourhood around the sub-pixel projection.
    c0 = np.clip(np.floor(uv[:, 0]).astype(np.int64), 0, w - 2)
    r0 = np.clip(np.floor(uv[:, 1]).astype(np.int64), 0, h - 2)
    for dr in (0, 1):
        for dc in (0, 1):
            n = depth_m[r0 + dr, c0 + dc].astype(np.float64)
            ok &= ~((n > 0) & (n < z - depth_tolerance_m))
    keep = np.nonzero(ok)[0]
    return Visible(idx[keep], uv[keep], z[keep], residual[keep])


def observed_free(points_color: np.ndarray, T_depth_color: np.ndarray, K_depth: np.ndarray,
                  depth_m: np.ndarray, near_m: float, tolerance_m: float) -> np.ndarray:
    """Whether the depth camera saw the colour camera's line of sight to each point as free:
    rule 4.

    Registering depth into the colour camera cannot show a surface the depth camera did
    not measure: a near object whose depth is missing (grazing incidence, dark material,
    outside the depth camera's narrower view, the Kinect's invalid border band) leaves the
    depth of the background behind it in the registered map, and fragment points of that
    background pass the depth test there although the colour camera sees the object. The
    colour ray from ``near_m`` to ``tolerance_m`` before the point is therefore sampled,
    one sample per depth pixel it crosses (uniform in inverse depth, along which its
    image in the depth camera is a straight line), and each sample must project inside the
    depth image onto a valid depth no nearer than the sample's own depth minus
    ``tolerance_m``. Nearer than ``near_m`` (the sensor's minimum range) nothing can be
    checked.

    Args:
        points_color: (M, 3) points in the colour camera.
        T_depth_color: (4, 4) colour-to-depth-camera transform.
        K_depth: (3, 3) depth intrinsics. depth_m: (H, W) depth-camera depth, 0 = invalid.
        near_m: nearest distance checked (> 0). tolerance_m: depth tolerance (> 0).

    Returns:
        (M,) bool: True where every sample is seen free (points nearer than ``near_m +
        tolerance_m`` have nothing to check and are True).
    """
    X = np.asarray(points_color, np.float64)
    m = len(X)
    if m == 0:
        return np.zeros(0, bool)
    if not (near_m > 0 and tolerance_m > 0):
        raise ValueError(f"need near_m > 0 and tolerance_m > 0, got {near_m}, {tolerance_m}")
    depth = np.asarray(depth_m)
    h, w = depth.shape
    z = X[:, 2]
    # A sample at distance s along the ray r = X / z: homogeneous depth pixel s*A + B
    # (written out, as the fused kernel computes it: BLAS's matmul rounds differently on
    # CPUs with and without fused multiply-add).
    M_ = ray_matrix(T_depth_color, K_depth)
    A = apply_linear(M_[:, :3], X / z[:, None])
    B = M_[:, 3]
    q_far = 1.0 / np.maximum(z - tolerance_m, near_m)  # inverse depth, far end
    q_near = 1.0 / near_m

    def pixel(q, a):
        hom = a + q[:, None] * B
        return hom[:, :2] / hom[:, 2:3]

    length = np.linalg.norm(pixel(np.full(m, q_near), A) - pixel(q_far, A), axis=1)
    n = np.where(z - tolerance_m > near_m, np.ceil(length).astype(np.int64) + 1, 0)
    if kernels.enabled():
        return kernels.free_rays(A, B, q_far, q_near, n, depth, tolerance_m)
    ok = np.ones(m, bool)
    flat = depth.ravel()
    active = np.nonzero(n > 0)[0]
    k = 0
    # Sample k of every ray still unrefuted at once (a ray stops at its first unseen sample).
    while len(active):
        a, count = A[active], n[active]
        q = q_far[active] + k / np.maximum(count - 1, 1) * (q_near - q_far[active])
        hz = a[:, 2] + q * B[2]
        col = np.rint((a[:, 0] + q * B[0]) / hz)
        row = np.rint((a[:, 1] + q * B[1]) / hz)
        inside = (hz > 0) & (col >= 0) & (col < w) & (row >= 0) & (row < h)
        d = np.zeros(len(active))
        d[inside] = flat[(row[inside] * w + col[inside]).astype(np.int64)]
        seen = inside & (d > 0) & (d >= hz / q - tolerance_m)
        ok[active[~seen]] = False
        k += 1
        active = active[seen & (k < count)]
    return ok


def ray_matrix(T_depth_color: np.ndarray, K_depth: np.ndarray) -> np.ndarray:
    """(3, 4) ``K_depth @ T_depth_color[:3]``: a colour-camera point to homogeneous depth
    pixels (rule 4's rays)."""
    return compose(K_depth, np.asarray(T_depth_color, np.float64)[:3])


def facing(points_camera: np.ndarray, normals_camera: np.ndarray) -> np.ndarray:
    """Cosine between each point's normal and its direction to the camera centre (rule 5
    keeps points at ``min_view_cos`` or more).

    Args:
        points_camera: (N, 3) in the camera frame.
        normals_camera: (N, 3), or (N, S, 3) for S estimates of each point's normal, in the
            camera frame (of unit length, pointing into free space).

    Returns:
        (N,) cosines: 1 seen head-on, 0 at grazing incidence, < 0 a back face; with several
        estimates, the smallest (a point faces the camera only when every estimate does).
    """
    dist = np.maximum(np.linalg.norm(points_camera, axis=1), 1e-12)
    n = np.asarray(normals_camera)
    if n.ndim == 2:
        return -(n * points_camera).sum(axis=1) / dist
    return (-(n * points_camera[:, None, :]).sum(axis=2) / dist[:, None]).min(axis=1)


def visible_in(points: np.ndarray, normals: np.ndarray | None, T_camera_fragment: np.ndarray,
               frame: Frame, border_px: float, rules: LabelRules) -> Visible:
    """Rules 1-3 in the frame's colour camera (its registered depth), and rule 5 where the
    points have normals."""
    vis = visible_points(points, T_camera_fragment, frame.K_color, frame.depth_color_m,
                         border_px, rules.depth_tolerance_m)
    if normals is None or not len(vis):
        return vis
    R = T_camera_fragment[:3, :3]
    cos = facing(transform_points(T_camera_fragment, points[vis.index]),
                 apply_linear(R, np.asarray(normals[vis.index], np.float64)))
    return vis.take(cos >= rules.min_view_cos)


def label_pair(points_fragment: np.ndarray, T_world_fragment: np.ndarray, frame: Frame,
               rules: LabelRules, normals_fragment: np.ndarray | None = None) -> Visible:
    """Correspondences between a fragment and a frame's colour image.

    Fragment points are moved into the colour camera (``frame.T_world_color``) and kept
    when visible: in front, inside the image by ``border_px``, and agreeing with the
    colour-registered depth within ``depth_tolerance_m`` with no nearer surface around
    their projection (rules 1-3, :func:`visible_points`). With
    ``normals_fragment`` (TSDF fragments) a point must also face the camera at a cosine of
    at least ``min_view_cos`` (rule 5): back faces of thin objects pass the depth test within its
    tolerance, and at grazing incidence a few millimetres off the surface move the pixel far.
    Where depth was registered from another camera, the depth camera must also have seen
    the colour camera's line of sight to the point as free from ``free_space_near_m`` on
    (rule 4, :func:`observed_free`): registered depth cannot show an
    object whose depth is missing, and the background behind it would pass.
    """
    T_camera_fragment = compose(invert_rigid(frame.T_world_color), T_world_fragment)
    vis = visible_in(points_fragment, normals_fragment, T_camera_fragment, frame,
                   rules.border_px, rules)
    return line_of_sight(vis, points_fragment, T_camera_fragment, frame, rules)


def label_own(seen: Visible, points_fragment: np.ndarray, T_world_fragment: np.ndarray,
              frame: Frame, rules: LabelRules) -> Visible:
    """:func:`label_pair` for a frame fused into the fragment, from the visibility its
    colouring computed already (``seen``: :func:`visible_in` with no border): the same
    labels, without moving and projecting every fragment point again."""
    inside = np.flatnonzero(inside_image(seen.pixel, frame.depth_color_m.shape,
                                         rules.border_px))
    T_camera_fragment = compose(invert_rigid(frame.T_world_color), T_world_fragment)
    return line_of_sight(seen, points_fragment, T_camera_fragment, frame, rules, inside)


def line_of_sight(vis: Visible, points: np.ndarray, T_camera_fragment: np.ndarray,
                  frame: Frame, rules: LabelRules, rows: np.ndarray | None = None) -> Visible:
    """Rule 4 on visible points (``rows`` of ``vis`` only, ascending, when given: taken
    once with rule 4's verdict): those whose line of sight the depth camera saw free
    (where depth was registered from another camera and ``free_space_near_m`` > 0)."""
    if not (frame.registered and rules.free_space_near_m > 0 and len(vis)):
        return vis if rows is None else vis.take(rows)
    rows = np.arange(len(vis)) if rows is None else rows
    T_depth_color = invert_rigid(frame.T_color_depth)
    if kernels.enabled() and np.ndim(points) == 2 and np.shape(points)[1] == 3:
        # one pass over the labelled rows: no float64 copy, no intermediate arrays
        seen = kernels.sight(points, vis.index[rows], T_camera_fragment,
                             ray_matrix(T_depth_color, frame.K_depth), frame.depth_m,
                             rules.free_space_near_m, rules.depth_tolerance_m)
        return vis.take(rows[seen])
    # Only the labelled points, as float64 (not a float64 copy of the whole fragment).
    pts = np.asarray(points[vis.index[rows]], np.float64)
    seen = observed_free(transform_points(T_camera_fragment, pts), T_depth_color,
                         frame.K_depth, frame.depth_m, rules.free_space_near_m,
                         rules.depth_tolerance_m)
    return vis.take(rows[seen])
