"""Synthetic rooms with variety: every choice of a scene (room shape and size, furniture and
clutter, textures, lights, exposure, the sensor) drawn from one seed and recorded.

A scene is described by :class:`SceneParams` (``draw_params(seed)``; ``to_dict`` is what
``synth.json`` records), built into a mesh with a material per object
(:func:`build_room`), and rendered by :func:`render_varied_frame`: the depth camera's
z-depth through a Kinect-v1-like sensor model (noise growing with z^2, disparity
quantisation, holes in the projector's shadow at depth edges, on dark and on shiny
surfaces, speckle dropouts) and the colour camera, offset from it with its own intrinsics,
through an exposure that drifts over the sequence, motion blur along the camera's motion
and pixel noise.

The colour of a surface point is a function of the point alone (solid textures, lights
fixed in the room), so every view of a point agrees up to the frame's exposure: labels made
from the depth stay exact. Deterministic given the seed; no files are touched.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import cv2
import numpy as np
import open3d as o3d

from p2data.geometry.camera import intrinsics_matrix
from p2data.geometry.raycast import make_scene, render
from p2data.geometry.transforms import invert_rigid, look_at
from p2data.synthetic import (
    GRAZING_COS,
    MAX_RANGE_M,
    MIN_RANGE_M,
    RenderedFrame,
    _box,
    _clutter,
    _hash01,
    _rot_z,
    join_meshes,
)

#: The procedural texture families (solid textures: functions of the 3D point).
TEXTURES = ("waves", "checker", "stripes", "fbm", "wood", "marble", "tiles", "dots", "plain")


@dataclass(frozen=True)
class SensorParams:
    """The simulated RGB-D sensor of one scene.

    Attributes:
        K_depth, K_color: (3, 3) intrinsics as nested lists; depth_hw, color_hw: sizes.
        T_color_depth: (4, 4) depth-to-colour extrinsics (the colour camera's offset).
        noise_sigma_at_1m_m: depth noise sigma at 1 m, growing with z^2 (a Kinect's).
        disparity_k: z is quantised to k / round(k / z) (a Kinect v1 measures 1/8 pixel of
            disparity: k = f * baseline * 8, about 350 m); 0: no quantisation.
        shadow_px: width of the projector's shadow: background pixels within this many
            columns right of a nearer surface (more than ``edge_jump_m`` nearer) are holes.
        edge_jump_m: depth step that makes an edge.
        dark_albedo: surfaces darker than this (mean albedo) drop out with ``dark_dropout``.
        shiny_dropout: pixels of shiny materials seen away from head-on (|cos| < 0.8) drop
            out with this probability.
        speckles: most circular speckle holes per frame.
        exposure: (lo, hi) range of the exposure gain, a random walk over the sequence.
        exposure_step: the walk's step (log gain per frame).
        gamma: the colour camera's response (radiance ** (1 / gamma)).
        color_noise: sigma of the colour pixels' noise (0-255 units).
        motion_blur: fraction of the motion between two frames the shutter integrates.
    """

    K_depth: list
    K_color: list
    T_color_depth: list
    depth_hw: tuple[int, int] = (480, 640)
    color_hw: tuple[int, int] = (480, 640)
    noise_sigma_at_1m_m: float = 0.0015
    disparity_k: float = 350.0
    shadow_px: int = 3
    edge_jump_m: float = 0.05
    dark_albedo: float = 0.12
    dark_dropout: float = 0.6
    shiny_dropout: float = 0.5
    speckles: int = 5
    exposure: tuple[float, float] = (0.7, 1.4)
    exposure_step: float = 0.03
    gamma: float = 2.2
    color_noise: float = 1.5
    motion_blur: float = 0.5


@dataclass(frozen=True)
class LightParams:
    """Lights fixed in the room (the shading of a point does not depend on the view).

    Attributes:
        sun_dir: (3,) unit direction towards a distant light; sun: its strength.
        ambient: light from everywhere.
        lamp: (3,) position of a point light (world, metres); lamp_power: its strength at
            1 m (falls off with the square of the distance).
        tint: (3,) RGB colour of the light.
    """

    sun_dir: tuple[float, float, float]
    sun: float
    ambient: float
    lamp: tuple[float, float, float]
    lamp_power: float
    tint: tuple[float, float, float]


@dataclass(frozen=True)
class RoomParams:
    """The room and what stands in it.

    Attributes:
        size_m: (3,) extent (the room spans [0, x] x [0, y] x [0, z]).
        notch_m: (2,) a floor-to-ceiling block in the corner at the origin (an L-shaped
            room); (0, 0): a plain box.
        orbit_margin_m: the camera path keeps this far from the walls.
        n_objects: objects in the middle; n_furniture: tables, chairs, shelves, sofas;
            n_cabinets: cabinets against the walls; n_pillars; n_clutter: small objects on
            the floor and reliefs on the walls.
    """

    size_m: tuple[float, float, float]
    notch_m: tuple[float, float]
    orbit_margin_m: float
    n_objects: int
    n_furniture: int
    n_cabinets: int
    n_pillars: int
    n_clutter: int


@dataclass(frozen=True)
class TextureParams:
    """One object's material: a texture family, its two colours, scale and contrast."""

    family: str
    rgb_a: tuple[float, float, float]
    rgb_b: tuple[float, float, float]
    scale_m: float
    contrast: float
    direction: tuple[float, float, float]
    salt: int
    shiny: bool


@dataclass(frozen=True)
class SceneParams:
    """Every choice of one varied synthetic scene (``synth.json`` records ``to_dict()``)."""

    seed: int
    room: RoomParams
    light: LightParams
    sensor: SensorParams
    step_m: float
    textures: tuple[TextureParams, ...] = field(default=())

    def to_dict(self) -> dict:
        return asdict(self)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _hsv_rgb(rng: np.random.Generator, dark: bool) -> tuple[float, float, float]:
    h, s = rng.uniform(0, 1), rng.uniform(0.05, 0.8)
    v = rng.uniform(0.04, 0.12) if dark else rng.uniform(0.3, 0.95)
    rgb = cv2.cvtColor(np.array([[[h * 179, s * 255, v * 255]]], np.float32).astype(np.uint8),
                       cv2.COLOR_HSV2RGB)[0, 0] / 255.0
    return tuple(float(x) for x in np.maximum(rgb, 0.02))


def draw_texture(rng: np.random.Generator, salt: int) -> TextureParams:
    """A material from the procedural family (one in eight dark, one in six shiny)."""
    dark = rng.uniform() < 0.125
    return TextureParams(
        family=str(rng.choice(TEXTURES)), rgb_a=_hsv_rgb(rng, dark), rgb_b=_hsv_rgb(rng, dark),
        scale_m=float(np.exp(rng.uniform(np.log(0.02), np.log(0.4)))),
        contrast=float(rng.uniform(0.3, 1.0)),
        direction=tuple(float(x) for x in _unit(rng.normal(size=3))), salt=int(salt),
        shiny=bool(rng.uniform() < 0.17))


def draw_sensor(rng: np.random.Generator) -> SensorParams:
    """A Kinect-v1-like sensor: depth 570-590 px focal, colour 500-560 px with its own
    centre, 2-3 cm beside the depth camera, slightly rotated."""
    fd = rng.uniform(570, 590)
    fc = rng.uniform(500, 560)
    K_depth = intrinsics_matrix(fd, fd * rng.uniform(0.995, 1.005), 319.5 + rng.uniform(-6, 6),
                                239.5 + rng.uniform(-6, 6))
    K_color = intrinsics_matrix(fc, fc * rng.uniform(0.99, 1.01), 319.5 + rng.uniform(-10, 10),
                                239.5 + rng.uniform(-10, 10))
    angles = np.deg2rad(rng.uniform(-0.8, 0.8, size=3))
    R = cv2.Rodrigues(angles)[0]
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = [rng.uniform(-0.03, -0.02), rng.uniform(-0.004, 0.004), rng.uniform(-0.004, 0.004)]
    lo = rng.uniform(0.5, 0.9)
    return SensorParams(
        K_depth=K_depth.tolist(), K_color=K_color.tolist(), T_color_depth=T.tolist(),
        noise_sigma_at_1m_m=float(rng.uniform(0.0008, 0.0025)),
        disparity_k=float(rng.choice([0.0, rng.uniform(280, 420)], p=[0.2, 0.8])),
        shadow_px=int(rng.integers(0, 6)), edge_jump_m=float(rng.uniform(0.03, 0.1)),
        dark_albedo=float(rng.uniform(0.08, 0.16)), dark_dropout=float(rng.uniform(0.3, 0.9)),
        shiny_dropout=float(rng.uniform(0.2, 0.8)), speckles=int(rng.integers(0, 10)),
        exposure=(float(lo), float(lo * rng.uniform(1.3, 2.2))),
        exposure_step=float(rng.uniform(0.005, 0.06)), gamma=float(rng.uniform(1.8, 2.4)),
        color_noise=float(rng.uniform(0.0, 4.0)), motion_blur=float(rng.uniform(0.0, 1.0)))


def draw_params(seed: int, n_objects: int | None = None, n_clutter: int | None = None
                ) -> SceneParams:
    """Every choice of the scene of ``seed`` (counts may be fixed by the caller)."""
    rng = np.random.default_rng([seed, 20261218])
    size = (float(rng.uniform(4.0, 7.0)), float(rng.uniform(3.6, 6.0)),
            float(rng.uniform(2.4, 3.2)))
    margin = float(rng.uniform(0.9, 1.3))
    notch = (0.0, 0.0)
    if rng.uniform() < 0.4:  # an L-shaped room: a block that keeps off the camera path
        notch = (float(rng.uniform(0.3, 0.5) * size[0]), float(rng.uniform(0.3, 0.5) * size[1]))
    room = RoomParams(size, notch, margin,
                      int(rng.integers(4, 16)) if n_objects is None else n_objects,
                      int(rng.integers(2, 9)), int(rng.integers(2, 7)), int(rng.integers(0, 4)),
                      int(rng.integers(60, 260)) if n_clutter is None else n_clutter)
    sun_dir = _unit(np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(0.3, 1.5)]))
    light = LightParams(
        sun_dir=tuple(float(x) for x in sun_dir), sun=float(rng.uniform(0.2, 0.8)),
        ambient=float(rng.uniform(0.15, 0.5)),
        lamp=(float(rng.uniform(0.5, size[0] - 0.5)), float(rng.uniform(0.5, size[1] - 0.5)),
              float(size[2] - rng.uniform(0.2, 0.6))),
        lamp_power=float(rng.uniform(0.0, 3.0)),
        tint=tuple(float(x) for x in rng.uniform(0.85, 1.0, size=3)))
    sensor = draw_sensor(rng)
    return SceneParams(seed, room, light, sensor, step_m=float(rng.uniform(0.008, 0.03)))


@dataclass(frozen=True)
class VariedRoom:
    """A built room: one mesh, a material per triangle (index into ``params.textures``)."""

    vertices: np.ndarray
    triangles: np.ndarray
    triangle_material: np.ndarray
    params: SceneParams
    orbit: tuple[float, float, float, float]  # centre x, y and radii rx, ry of the path

    @property
    def room_size_m(self) -> np.ndarray:
        return np.asarray(self.params.room.size_m)

    def raycasting_scene(self) -> o3d.t.geometry.RaycastingScene:
        return make_scene(self.vertices, self.triangles)

    def to_legacy_mesh(self) -> o3d.geometry.TriangleMesh:
        return o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(self.vertices),
                                         o3d.utility.Vector3iVector(
                                             self.triangles.astype(np.int32)))


def _legs(lo: np.ndarray, hi: np.ndarray, t: float) -> list[o3d.geometry.TriangleMesh]:
    """Four legs of a table or chair whose top spans [lo, hi] (x, y) at height lo[2]."""
    out = []
    for x in (lo[0], hi[0] - t):
        for y in (lo[1], hi[1] - t):
            out.append(_box(np.array([x, y, 0.0]), np.array([x + t, y + t, lo[2]])))
    return out


def _furniture(rng: np.random.Generator, x: float, y: float, a: float
               ) -> list[o3d.geometry.TriangleMesh]:
    """A table, chair, shelf or sofa standing at (x, y), turned by ``a`` about z."""
    kind = rng.choice(["table", "chair", "shelf", "sofa"])
    parts = []
    if kind == "table":
        w, d, h = rng.uniform(0.6, 1.6), rng.uniform(0.5, 1.0), rng.uniform(0.65, 0.8)
        lo, hi = np.array([-w / 2, -d / 2, h - 0.04]), np.array([w / 2, d / 2, h])
        parts = [_box(lo, hi)] + _legs(lo, hi, 0.05)
    elif kind == "chair":
        w, h = rng.uniform(0.4, 0.5), rng.uniform(0.42, 0.48)
        lo, hi = np.array([-w / 2, -w / 2, h - 0.04]), np.array([w / 2, w / 2, h])
        parts = [_box(lo, hi), _box(np.array([-w / 2, w / 2 - 0.04, h]),
                                    np.array([w / 2, w / 2, h + rng.uniform(0.35, 0.5)]))]
        parts += _legs(lo, hi, 0.04)
    elif kind == "shelf":
        w, d, h = rng.uniform(0.6, 1.2), rng.uniform(0.25, 0.4), rng.uniform(0.6, 1.0)
        parts = [_box(np.array([-w / 2, -d / 2, 0]), np.array([-w / 2 + 0.03, d / 2, h])),
                 _box(np.array([w / 2 - 0.03, -d / 2, 0]), np.array([w / 2, d / 2, h]))]
        for z in np.linspace(0.02, h - 0.02, int(rng.integers(2, 5))):
            parts.append(_box(np.array([-w / 2, -d / 2, z - 0.02]),
                              np.array([w / 2, d / 2, z + 0.01])))
    else:
        w, d = rng.uniform(1.2, 2.0), rng.uniform(0.7, 0.9)
        parts = [_box(np.array([-w / 2, -d / 2, 0]), np.array([w / 2, d / 2, 0.42])),
                 _box(np.array([-w / 2, d / 2 - 0.2, 0.42]), np.array([w / 2, d / 2, 0.85])),
                 _box(np.array([-w / 2, -d / 2, 0.42]), np.array([-w / 2 + 0.2, d / 2, 0.6])),
                 _box(np.array([w / 2 - 0.2, -d / 2, 0.42]), np.array([w / 2, d / 2, 0.6]))]
    mesh = o3d.geometry.TriangleMesh()
    for p in parts:
        mesh += p
    mesh.rotate(_rot_z(a), center=(0, 0, 0))
    mesh.translate([x, y, 0])
    return [mesh]


def _object(rng: np.random.Generator, x: float, y: float) -> o3d.geometry.TriangleMesh:
    kind = rng.choice(["box", "box", "sphere", "cylinder", "cone", "torus"])
    if kind == "box":
        ext = rng.uniform([0.2, 0.2, 0.2], [0.7, 0.7, 1.1])
        m = _box(np.array([-ext[0] / 2, -ext[1] / 2, 0]), np.array([ext[0] / 2, ext[1] / 2,
                                                                      ext[2]]))
        m.rotate(_rot_z(rng.uniform(0, np.pi)), center=(0, 0, 0))
    elif kind == "sphere":
        r = rng.uniform(0.1, 0.35)
        m = o3d.geometry.TriangleMesh.create_sphere(r, resolution=20)
        m.translate([0, 0, r + rng.uniform(0, 0.5)])
    elif kind == "cylinder":
        r, h = rng.uniform(0.06, 0.25), rng.uniform(0.3, 1.1)
        m = o3d.geometry.TriangleMesh.create_cylinder(r, h, resolution=28)
        m.translate([0, 0, h / 2])
    elif kind == "cone":
        r, h = rng.uniform(0.1, 0.3), rng.uniform(0.3, 0.9)
        m = o3d.geometry.TriangleMesh.create_cone(r, h, resolution=28)
    else:
        r, t = rng.uniform(0.15, 0.3), rng.uniform(0.04, 0.1)
        m = o3d.geometry.TriangleMesh.create_torus(r, t, radial_resolution=24,
                                                   tubular_resolution=12)
        m.translate([0, 0, t])
    m.translate([x, y, 0])
    return m


def _orbit(room: RoomParams) -> tuple[float, float, float, float]:
    lx, ly, _ = room.size_m
    return lx / 2, ly / 2, lx / 2 - room.orbit_margin_m, ly / 2 - room.orbit_margin_m


def _notch_fits(room: RoomParams) -> tuple[float, float]:
    """The L-shape's block, shrunk until the camera path keeps 0.5 m off it."""
    cx, cy, rx, ry = _orbit(room)
    a, b = room.notch_m
    t = np.linspace(0, 2 * np.pi, 361)
    px, py = cx + rx * np.cos(t), cy + ry * np.sin(t)
    while a > 0.2 and b > 0.2:
        dx = np.maximum(px - a, 0)
        dy = np.maximum(py - b, 0)
        if np.sqrt(dx * dx + dy * dy).min() >= 0.5:
            return a, b
        a, b = 0.85 * a, 0.85 * b
    return 0.0, 0.0


def build_room(params: SceneParams) -> VariedRoom:
    """The mesh of a scene: walls, floor and ceiling (each its own material), the
    L-shape's block, pillars, cabinets against the walls, furniture and objects in the
    middle, clutter on the floor and relief on the walls; a material for every part."""
    room = params.room
    rng = np.random.default_rng([params.seed, 7])
    lx, ly, lz = room.size_m
    t = 0.05
    meshes = [_box(np.array([0, 0, -t]), np.array([lx, ly, 0])),
              _box(np.array([0, 0, lz]), np.array([lx, ly, lz + t])),
              _box(np.array([-t, 0, 0]), np.array([0, ly, lz])),
              _box(np.array([lx, 0, 0]), np.array([lx + t, ly, lz])),
              _box(np.array([0, -t, 0]), np.array([lx, 0, lz])),
              _box(np.array([0, ly, 0]), np.array([lx, ly + t, lz]))]
    a, b = _notch_fits(room)
    if a > 0:
        meshes.append(_box(np.array([0, 0, 0]), np.array([a, b, lz])))
    cx, cy, rx, ry = _orbit(room)
    inner = max(0.4, min(rx, ry) - 0.7)
    for _ in range(room.n_pillars):  # between the path and the walls, or in the middle
        ang = rng.uniform(0, 2 * np.pi)
        far = rng.uniform() < 0.5
        s = 1.0 + 0.5 * room.orbit_margin_m / max(min(rx, ry), 0.5) if far else \
            rng.uniform(0, inner / max(min(rx, ry), 0.5))
        x, y = cx + s * rx * np.cos(ang), cy + s * ry * np.sin(ang)
        w = rng.uniform(0.15, 0.35)
        meshes.append(_box(np.array([x - w / 2, y - w / 2, 0]), np.array([x + w / 2, y + w / 2,
                                                                            lz])))
    for _ in range(room.n_cabinets):
        wall = rng.integers(4)
        w, d, h = rng.uniform(0.5, 1.4), rng.uniform(0.2, 0.45), rng.uniform(0.5, 2.0)
        if wall < 2:
            x = rng.uniform(w / 2 + 0.1, lx - w / 2 - 0.1)
            y0 = 0.0 if wall == 0 else ly - d
            meshes.append(_box(np.array([x - w / 2, y0, 0]), np.array([x + w / 2, y0 + d, h])))
        else:
            y = rng.uniform(w / 2 + 0.1, ly - w / 2 - 0.1)
            x0 = 0.0 if wall == 2 else lx - d
            meshes.append(_box(np.array([x0, y - w / 2, 0]), np.array([x0 + d, y + w / 2, h])))
    for _ in range(room.n_furniture):
        r, ang = inner * np.sqrt(rng.uniform()), rng.uniform(0, 2 * np.pi)
        meshes += _furniture(rng, cx + r * np.cos(ang), cy + r * np.sin(ang),
                             rng.uniform(0, 2 * np.pi))
    for _ in range(room.n_objects):
        r, ang = inner * np.sqrt(rng.uniform()), rng.uniform(0, 2 * np.pi)
        meshes.append(_object(rng, cx + r * np.cos(ang), cy + r * np.sin(ang)))
    meshes += _clutter(rng, np.asarray(room.size_m), room.n_clutter)
    vertices, triangles, triangle_material = join_meshes(meshes)
    trng = np.random.default_rng([params.seed, 11])
    textures = tuple(draw_texture(trng, i) for i in range(len(meshes)))
    full = SceneParams(params.seed, params.room, params.light, params.sensor, params.step_m,
                       textures)
    return VariedRoom(vertices, triangles, triangle_material, full, (cx, cy, rx, ry))


def _smooth_noise(q: np.ndarray, salt: int) -> np.ndarray:
    """Value noise in [0, 1), trilinear between hashed lattice values (q in cells)."""
    base = np.floor(q)
    f = q - base
    f = f * f * (3 - 2 * f)
    out = np.zeros(len(q))
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                w = (f[:, 0] if dx else 1 - f[:, 0]) * (f[:, 1] if dy else 1 - f[:, 1]) * (
                    f[:, 2] if dz else 1 - f[:, 2])
                out += w * _hash01(base + [dx, dy, dz], salt)
    return out


def _fbm(q: np.ndarray, salt: int, octaves: int = 4) -> np.ndarray:
    total, amp, norm = np.zeros(len(q)), 1.0, 0.0
    for o in range(octaves):
        total += amp * _smooth_noise(q * 2**o, salt + 31 * o)
        norm += amp
        amp *= 0.5
    return total / norm


def texture_value(tex: TextureParams, p: np.ndarray) -> np.ndarray:
    """(N,) value in [0, 1] of a solid texture at world points (N, 3)."""
    q = p / tex.scale_m
    d = np.asarray(tex.direction)
    fam = tex.family
    if fam == "waves":
        v = 0.5 + 0.25 * np.sin(q @ d * 2.1) + 0.25 * np.sin(q @ np.roll(d, 1) * 3.3 + 1.0)
    elif fam == "checker":
        v = (np.floor(q).sum(1) % 2).astype(np.float64)
    elif fam == "stripes":
        v = (np.sin(q @ d * np.pi) > 0).astype(np.float64)
    elif fam == "fbm":
        v = _fbm(q, tex.salt)
    elif fam == "wood":
        r = np.linalg.norm(q - (q @ d)[:, None] * d, axis=1)
        v = (r * 2.0 + 1.5 * _fbm(q * 0.5, tex.salt)) % 1.0
    elif fam == "marble":
        v = 0.5 + 0.5 * np.sin(q @ d * 2.0 + 6.0 * _fbm(q * 0.7, tex.salt))
    elif fam == "tiles":
        cell = np.floor(q)
        frac = q - cell
        grout = (np.abs(frac - 0.5) > 0.45).any(axis=1)
        v = np.where(grout, 0.0, 0.4 + 0.6 * _hash01(cell, tex.salt))
    elif fam == "dots":
        frac = q - np.floor(q) - 0.5
        v = (np.linalg.norm(frac, axis=1) < 0.3).astype(np.float64)
    else:
        v = 0.5 + 0.1 * _fbm(q * 4, tex.salt)
    return np.clip(0.5 + tex.contrast * (v - 0.5), 0, 1)


def radiance(room: VariedRoom, points: np.ndarray, triangle_ids: np.ndarray,
             normals: np.ndarray) -> np.ndarray:
    """(N, 3) linear radiance of surface points (0 where nothing was hit): albedo from
    the material's texture, lit by the ambient light, the distant light and the lamp
    (|n . l|: the same from every view)."""
    out = np.zeros((len(points), 3))
    hit = triangle_ids >= 0
    mats = room.triangle_material[triangle_ids[hit]]
    p = points[hit].astype(np.float64)
    n = normals[hit].astype(np.float64)
    albedo = np.empty((len(p), 3))
    # Pixels grouped by material with one sort (not a mask per material).
    order = np.argsort(mats, kind="stable")
    ms, starts = np.unique(mats[order], return_index=True)
    for m, sel in zip(ms, np.split(order, starts[1:]), strict=True):
        tex = room.params.textures[m]
        v = texture_value(tex, p[sel])[:, None]
        albedo[sel] = (1 - v) * np.asarray(tex.rgb_a) + v * np.asarray(tex.rgb_b)
    light = room.params.light
    to_lamp = np.asarray(light.lamp) - p
    d2 = np.maximum((to_lamp * to_lamp).sum(1), 0.05)
    lamp = light.lamp_power * np.abs((n * to_lamp).sum(1)) / d2 ** 1.5
    sun = light.sun * np.abs(n @ np.asarray(light.sun_dir))
    out[hit] = albedo * (light.ambient + sun + lamp)[:, None] * np.asarray(light.tint)
    return out


def varied_trajectory(room: VariedRoom, rng: np.random.Generator, frames: int,
                      start_angle: float) -> np.ndarray:
    """(frames, 4, 4) ``T_world_depth``: a hand-held path on an ellipse inside the room,
    at a drifting height, looking at the middle with a wandering gaze."""
    cx, cy, rx, ry = room.orbit
    step = room.params.step_m
    direction = rng.choice([-1.0, 1.0])
    dtheta = direction * step / max(min(rx, ry), 0.3)
    # Eyes from 1.0 m up: above everything that stands in the middle (<= 1.1 m tall, kept
    # 0.2 m off the path) but the pillars and cabinets, which stand off the path.
    h0, h_amp = rng.uniform(1.2, 1.8), rng.uniform(0.05, 0.2)
    phase = rng.uniform(0, 6.3, size=4)
    look = rng.uniform(0.2, 0.9, size=3)
    tz = rng.uniform(0.3, 0.9)
    poses = np.empty((frames, 4, 4))
    for i in range(frames):
        a = start_angle + i * dtheta
        eye = np.array([cx + rx * np.cos(a), cy + ry * np.sin(a),
                        h0 + h_amp * np.sin(0.04 * i + phase[0])])
        wobble = look * np.sin(0.03 * i + phase[1:])
        target = np.array([cx, cy, tz]) + wobble * [1.0, 1.0, 0.4]
        poses[i] = look_at(eye, target, np.array([0.0, 0.0, 1.0]))
    return poses


def sensor_depth(room: VariedRoom, z_m: np.ndarray, cos: np.ndarray, tri: np.ndarray,
                 rng: np.random.Generator, units_per_m: float = 1000.0) -> np.ndarray:
    """The depth camera's uint16 image of a perfect z-depth render: noise growing with
    z^2, disparity quantisation, holes in the projector's shadow right of depth edges, on
    dark and on shiny surfaces, grazing incidence, speckles, the valid range (0: no
    return, 65535: beyond range)."""
    s = room.params.sensor
    z = z_m.astype(np.float64)
    valid = (z_m > 0) & (z_m >= MIN_RANGE_M) & (cos >= GRAZING_COS)
    zn = z + rng.normal(0.0, 1.0, size=z.shape) * s.noise_sigma_at_1m_m * z * z
    if s.disparity_k > 0:
        zn = np.where(zn > 0, s.disparity_k / np.maximum(np.rint(s.disparity_k /
                                                                  np.maximum(zn, 1e-3)), 1), 0)
    holes = np.zeros(z.shape, bool)
    for dx in range(1, s.shadow_px + 1):  # a nearer surface up to dx columns to the left
        near = np.zeros(z.shape, bool)
        near[:, dx:] = (z[:, :-dx] > 0) & (z[:, :-dx] < z[:, dx:] - s.edge_jump_m)
        holes |= near
    hit = tri >= 0
    mats = room.triangle_material[np.where(hit, tri, 0)]
    textures = room.params.textures
    dark = np.array([np.mean(np.asarray(t.rgb_a) + np.asarray(t.rgb_b)) / 2 < s.dark_albedo
                     for t in textures])
    shiny = np.array([t.shiny for t in textures])
    u = rng.uniform(size=z.shape)
    holes |= hit & dark[mats] & (u < s.dark_dropout)
    holes |= hit & shiny[mats] & (cos < 0.8) & (u < s.shiny_dropout)
    h, w = z.shape
    yy, xx = np.mgrid[0:h, 0:w]
    for _ in range(int(rng.integers(0, s.speckles + 1))):
        r, cu, cv = rng.uniform(2, 8), rng.uniform(0, w), rng.uniform(0, h)
        holes |= (xx - cu) ** 2 + (yy - cv) ** 2 < r * r
    out = np.clip(np.rint(zn * units_per_m), 0, 65534).astype(np.uint16)
    out[~valid | holes] = 0
    out[z_m > MAX_RANGE_M] = 65535
    return out


def _motion_kernel(flow_px: np.ndarray) -> np.ndarray | None:
    """A normalised line kernel along (du, dv), centred (the frame's pose is the middle of
    the exposure), or None when shorter than a pixel."""
    length = float(np.linalg.norm(flow_px))
    if length < 1.0:
        return None
    n = int(np.ceil(length)) | 1
    k = np.zeros((n, n), np.float32)
    c = n // 2
    d = flow_px / length
    for t in np.linspace(-length / 2, length / 2, 4 * n):
        k[int(round(c + t * d[1])), int(round(c + t * d[0]))] = 1.0
    return k / k.sum()


def render_varied_frame(room: VariedRoom, rc: o3d.t.geometry.RaycastingScene,
                        T_world_depth: np.ndarray, T_world_depth_next: np.ndarray,
                        exposure: float, rng: np.random.Generator,
                        units_per_m: float = 1000.0) -> RenderedFrame:
    """Render one frame of the scene's sensor.

    Args:
        T_world_depth, T_world_depth_next: (4, 4) this frame's depth camera pose and the
            next one's (the motion the blur follows).
        exposure: this frame's gain.
    """
    s = room.params.sensor
    K_d, K_c = np.asarray(s.K_depth), np.asarray(s.K_color)
    T_cd = np.asarray(s.T_color_depth)
    T_world_color = T_world_depth @ invert_rigid(T_cd)
    d = render(rc, K_d, T_world_depth, *s.depth_hw)
    depth_raw = sensor_depth(room, d.depth_m, d.cos_incidence, d.triangle_ids, rng, units_per_m)
    c = render(rc, K_c, T_world_color, *s.color_hw)
    rad = radiance(room, c.points_world.reshape(-1, 3), c.triangle_ids.reshape(-1),
                   c.normals_world.reshape(-1, 3)).reshape(*s.color_hw, 3)
    img = np.clip(rad * exposure, 0, 1) ** (1.0 / s.gamma) * 255.0
    if s.motion_blur > 0:
        # The image centre's surface point seen from the next pose: the blur's direction
        # and length (a fraction of the inter-frame motion).
        h, w = s.color_hw
        p = c.points_world[h // 2, w // 2].astype(np.float64)
        T_next_c = invert_rigid(T_world_depth_next @ invert_rigid(T_cd))
        q = T_next_c[:3, :3] @ p + T_next_c[:3, 3]
        if c.depth_m[h // 2, w // 2] > 0 and q[2] > 0.1:
            uv = K_c[:2, :2] @ (q[:2] / q[2]) + K_c[:2, 2]
            k = _motion_kernel(s.motion_blur * (uv - [w // 2, h // 2]))
            if k is not None:
                img = cv2.filter2D(img.astype(np.float32), -1, k,
                                   borderType=cv2.BORDER_REFLECT)
    img = img + rng.normal(0.0, s.color_noise, size=img.shape)
    rgb = np.clip(np.rint(img), 0, 255).astype(np.uint8)
    return RenderedFrame(rgb, depth_raw, T_world_depth, T_world_color)


def exposure_walk(params: SceneParams, rng: np.random.Generator, frames: int) -> np.ndarray:
    """(frames,) exposure gains: a reflected random walk in log gain within the range."""
    lo, hi = np.log(params.sensor.exposure)
    g = np.empty(frames)
    x = rng.uniform(lo, hi)
    for i in range(frames):
        g[i] = np.exp(x)
        x += rng.normal(0, params.sensor.exposure_step)
        if x < lo or x > hi:
            x = 2 * (lo if x < lo else hi) - x
            x = min(max(x, lo), hi)
    return g
