"""Any RGB-D capture described by a small file: ``<root>/<scene>/scene.toml`` (or ``.json``).

docs/sources.md has a complete example. The file names:

- ``files``: ``color``, ``depth`` and ``pose`` patterns relative to a sequence folder, with
  ``{index}`` (or ``{index:06d}``) where the frame number goes, e.g.
  ``color = "rgb/{index:06d}.png"``; a pose file holds a 4x4 matrix (16 numbers).
- ``sequences``: sequence folders under the scene (default: the scene folder itself is
  the one sequence, named after the scene); ``splits`` (optional): ``train = [...]`` and
  ``test = [...]``; without it the source has no split (``--split all``).
- ``depth``: ``scale`` (stored value / scale = metres, e.g. 1000 for millimetres) and
  ``invalid`` (stored values meaning "no measurement", default ``[0]``).
- ``color_camera`` and ``depth_camera``: ``width``, ``height``, ``fx``, ``fy``, ``cx``,
  ``cy`` (pixel centres at integers); ``depth_camera`` may be left out when depth is
  registered to colour already. ``T_color_depth``: 4x4 depth-to-colour extrinsics (default
  identity).
- ``pose``: ``convention`` = ``camera_to_world`` or ``world_to_camera``, and ``camera`` =
  ``color`` or ``depth`` (which camera the poses are of).

Every key is checked when the scene is opened; an error names the file and the key. The
depth scale is also checked against the data: a frame whose median valid depth is not
between 0.1 and 20 m is refused, naming ``depth.scale``.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import string
import tomllib
from functools import cached_property
from pathlib import Path

import cv2
import numpy as np

from p2data.datasets import one_calibration
from p2data.datasets.base import NO_SPLIT, SYNTH_INFO, Frame, Scene, missing_files
from p2data.datasets.images import decode_jpeg, decode_png
from p2data.datasets.sevenscenes import parse_pose
from p2data.errors import DatasetError
from p2data.geometry.camera import intrinsics_matrix
from p2data.geometry.transforms import compose, invert_rigid, rotation_deviation
from p2data.names import relative_name_problem

FILES = ("scene.toml", "scene.json")
PLAUSIBLE_MEDIAN_DEPTH_M = (0.1, 20.0)
MAX_ROTATION_DEVIATION = 0.01
_CAMERA_KEYS = ("width", "height", "fx", "fy", "cx", "cy")


def format_toml(doc: dict, comment: str = "") -> str:
    """A scene description as TOML, what :func:`open_scene` reads with tomllib: first the
    top-level values, then one ``[table]`` per dict value. Values are str, int, float or
    lists of them (nested: matrices); floats keep every digit (``repr``)."""
    def value(v) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, float):
            return repr(v)
        if isinstance(v, int):
            return str(v)
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(value(x) for x in v) + "]"
        raise TypeError(f"TOML value of type {type(v).__name__}: {v!r}")

    def items(d: dict) -> str:
        return "".join(f"{k} = {value(v)}\n" for k, v in d.items() if not isinstance(v, dict))

    text = (f"# {comment}\n" if comment else "") + items(doc)
    for k, v in doc.items():
        if isinstance(v, dict):
            text += f"\n[{k}]\n" + items(v)
    return text


def find_scenes(root: Path) -> list[str]:
    return sorted(p.name for p in Path(root).iterdir()
                  if p.is_dir() and any((p / n).is_file() for n in FILES))


def open_scene(root: str | Path, scene: str, calibration: str = "registered") -> FolderScene:
    one_calibration("folder", calibration)  # the scene file relates the cameras
    folder = Path(root) / scene
    for name in FILES:
        if (folder / name).is_file():
            return FolderScene(folder, scene, folder / name)
    raise DatasetError(folder, "unknown_layout", f"no {' or '.join(FILES)} here",
                       "describe the capture in scene.toml (see docs/sources.md)")


class _Spec:
    """Checked access to the description, naming the file and the key on errors."""

    def __init__(self, data: dict, path: Path) -> None:
        self.data, self.path = data, path

    def fail(self, key: str, message: str) -> None:
        raise DatasetError(self.path, "bad_scene_file", f"{key}: {message}",
                           "fix the key (docs/sources.md describes every key)")

    def get(self, key: str, default=None, required: bool = True):
        node = self.data
        for part in key.split("."):
            if not isinstance(node, dict) or part not in node:
                if required and default is None:
                    self.fail(key, "missing")
                return default
            node = node[part]
        return node

    def number(self, key: str, positive: bool = True, default=None) -> float:
        v = self.get(key, default)
        if isinstance(v, bool) or not isinstance(v, int | float) or not np.isfinite(v) or (
                positive and v <= 0):
            self.fail(key, f"must be a {'positive ' if positive else ''}number, got {v!r}")
        return float(v)

    def pattern(self, key: str) -> str:
        v = self.get(key)
        fields = [f for _, f, _, _ in string.Formatter().parse(v) if f is not None] \
            if isinstance(v, str) else []
        if fields != ["index"]:
            self.fail(key, f"must be a path pattern with one {{index}} field, got {v!r}")
        try:
            v.format(index=0)
        except (ValueError, KeyError):
            self.fail(key, f"{v!r} is not a valid pattern (e.g. rgb/{{index:06d}}.png)")
        return v

    def camera(self, key: str) -> tuple[np.ndarray, tuple[int, int]]:
        vals = {k: self.number(f"{key}.{k}", positive=k not in ("cx", "cy")) for k in _CAMERA_KEYS}
        K = intrinsics_matrix(vals["fx"], vals["fy"], vals["cx"], vals["cy"])
        return K, (int(vals["height"]), int(vals["width"]))

    def matrix(self, key: str) -> np.ndarray:
        v = self.get(key, required=False)
        if v is None:
            return np.eye(4)
        T = np.asarray(v, dtype=np.float64) if isinstance(v, list) else np.zeros(0)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)) or \
                rotation_deviation(T[:3, :3]) > 1e-3 or np.abs(T[3] - [0, 0, 0, 1]).max() > 1e-9:
            self.fail(key, "must be a rigid 4x4 matrix (a list of 4 rows)")
        return T


def _regex_of(pattern: str) -> re.Pattern:
    head, _, tail = pattern.partition("{")
    tail = tail.partition("}")[2]
    return re.compile("^" + re.escape(head) + r"(\d+)" + re.escape(tail) + "$")


class FolderScene(Scene):
    """A capture described by scene.toml / scene.json, as a Scene."""

    dataset = "folder"

    def __init__(self, folder: Path, scene: str, spec_path: Path) -> None:
        self.folder, self.scene, self.spec_path = folder, scene, spec_path
        raw = spec_path.read_bytes()
        try:
            data = tomllib.loads(raw.decode()) if spec_path.suffix == ".toml" else \
                json.loads(raw)
        except (tomllib.TOMLDecodeError, ValueError, UnicodeDecodeError) as e:
            raise DatasetError(spec_path, "bad_scene_file", f"cannot be parsed ({e})",
                               "fix its syntax (docs/sources.md has an example)") from None
        spec = _Spec(data, spec_path)
        self._spec_bytes = raw
        self.patterns = {k: spec.pattern(f"files.{k}") for k in ("color", "depth", "pose")}
        self.depth_scale = spec.number("depth.scale")
        self.depth_units_per_m = self.depth_scale
        invalid = spec.get("depth.invalid", [0], required=False)
        if not isinstance(invalid, list) or not all(isinstance(x, int) for x in invalid):
            spec.fail("depth.invalid", f"must be a list of integers, got {invalid!r}")
        self.invalid = tuple(invalid)
        self.K_color, color_hw = spec.camera("color_camera")
        self.height, self.width = color_hw
        if spec.get("depth_camera", required=False) is None:
            self.K_depth, self.depth_hw, self.registered = self.K_color, color_hw, False
        else:
            (self.K_depth, self.depth_hw), self.registered = spec.camera("depth_camera"), True
        self.T_color_depth = spec.matrix("T_color_depth")
        conv = spec.get("pose.convention")
        if conv not in ("camera_to_world", "world_to_camera"):
            spec.fail("pose.convention", f"must be camera_to_world or world_to_camera, got "
                      f"{conv!r}")
        cam = spec.get("pose.camera")
        if cam not in ("color", "depth"):
            spec.fail("pose.camera", f"must be color or depth, got {cam!r}")
        self.pose_convention, self.pose_camera = conv, cam
        seqs = spec.get("sequences", [], required=False)
        if not isinstance(seqs, list) or not all(isinstance(s, str) and s for s in seqs):
            spec.fail("sequences", f"must be a list of folder names, got {seqs!r}")
        for name in seqs:
            # A sequence names its shard (<out>/<scene>/<sequence>.h5): never a path.
            problem = relative_name_problem(name)
            if problem:
                spec.fail("sequences", f"{name!r} {problem}: give folder names inside the "
                          "scene folder")
        self.sequences = seqs or [scene]
        splits = spec.get("splits", None, required=False)
        if splits is None:
            self.split_names, self._splits = (NO_SPLIT,), None
        else:
            self._splits = {}
            for which in ("train", "test"):
                v = splits.get(which, []) if isinstance(splits, dict) else None
                if not isinstance(v, list) or any(s not in self.sequences for s in v):
                    spec.fail(f"splits.{which}", f"must list sequences of 'sequences', got {v!r}")
                self._splits[which] = list(v)
            self.split_names = ("train", "test")
        self.spec = spec

    def _seq_dir(self, sequence: str) -> Path:
        return self.folder if sequence == self.scene and self.sequences == [self.scene] \
            else self.folder / sequence

    def describe(self) -> str:
        return str(self.spec_path)

    def known_scene(self) -> bool:
        # A scene p2data synth wrote (its truth beside it) is a look-alike of a capture:
        # its shards say "folder-layout".
        return not (self.folder / SYNTH_INFO).is_file()

    def split(self, which: str) -> list[str]:
        if self._splits is None:
            if which == "all":
                return list(self.sequences)
            self.check_split(which)
            raise DatasetError(self.spec_path, "no_split", f"no splits.{which} in the scene "
                               "file", "pass --split all, or add [splits] to the scene file")
        if which == "all":
            return self._splits["train"] + self._splits["test"]
        self.check_split(which)
        return list(self._splits[which])

    def split_of(self, sequence: str) -> str:
        if self._splits is None:
            return NO_SPLIT
        return "test" if sequence in self._splits["test"] else "train"

    def sequence_path(self, sequence: str) -> str:
        return str(self._seq_dir(sequence))

    def has_sequence(self, sequence: str) -> bool:
        return sequence in self.sequences and self._seq_dir(sequence).is_dir()

    @cached_property
    def _index_cache(self) -> dict[str, list[int]]:
        return {}

    def frame_indices(self, sequence: str) -> list[int]:
        """Every index that any of the frame's files has (a frame with its colour, depth or
        pose missing is an incomplete frame, reported, never silently absent)."""
        if sequence not in self._index_cache:
            found: set[int] = set()
            for kind in ("color", "depth", "pose"):
                pattern = self.patterns[kind]
                d = self._seq_dir(sequence) / os.path.dirname(pattern)
                rx = _regex_of(os.path.basename(pattern))
                names = os.listdir(d) if d.is_dir() else []
                found |= {int(m.group(1)) for n in names if (m := rx.match(n))}
            self._index_cache[sequence] = sorted(found)
        return list(self._index_cache[sequence])

    def _path(self, sequence: str, kind: str, index: int) -> Path:
        return self._seq_dir(sequence) / self.patterns[kind].format(index=index)

    def incomplete_frames(self, sequence: str) -> dict[int, list[str]]:
        return missing_files(self.frame_indices(sequence),
                             lambda i: [self._path(sequence, k, i)
                                        for k in ("color", "depth", "pose")])

    def expected_frames(self, sequence: str) -> int | None:
        return None

    def split_digest(self) -> bytes:
        return self._spec_bytes

    def calibration_dict(self) -> dict:
        return {"name": "scene-file", "K_depth": self.K_depth.tolist(),
                "K_color": self.K_color.tolist(), "T_color_depth": self.T_color_depth.tolist(),
                "registered": self.registered, "depth_size_hw": list(self.depth_hw)}

    def _bytes(self, path: Path) -> bytes:
        try:
            return path.read_bytes()
        except FileNotFoundError:
            raise DatasetError(path, "missing_file", "file is missing",
                               "check the files patterns in the scene file") from None

    def source_digest(self, sequence: str, index: int) -> str:
        """The frame's ``source_sha256`` from its files' bytes, without decoding them."""
        return hashlib.sha256(b"".join(self._bytes(self._path(sequence, k, index))
                                       for k in ("pose", "depth", "color"))).hexdigest()

    def read_frame(self, sequence: str, index: int) -> Frame:
        """Read one frame as the scene file describes it.

        Raises:
            DatasetError: a missing or corrupt file, a wrong size, a bad pose, depth without
                a valid pixel, or a depth scale the data contradicts (naming depth.scale).
        """
        paths = {k: self._path(sequence, k, index) for k in ("color", "depth", "pose")}
        data = {k: self._bytes(p) for k, p in paths.items()}
        # The 7-Scenes pose parser: 16 finite numbers, a near-rigid 4x4 (re-orthonormalised).
        T = parse_pose(data["pose"], str(paths["pose"]), MAX_ROTATION_DEVIATION)
        if self.pose_convention == "world_to_camera":
            T = invert_rigid(T)
        if self.pose_camera == "color":
            T_world_color, T_world_depth = T, compose(T, self.T_color_depth)
        else:
            T_world_depth, T_world_color = T, compose(T, invert_rigid(self.T_color_depth))
        raw = decode_png(data["depth"], str(paths["depth"]), cv2.IMREAD_UNCHANGED)
        if raw.ndim != 2 or raw.shape != tuple(self.depth_hw):
            raise DatasetError(paths["depth"], "wrong_image_size", f"depth is {raw.shape}, the "
                               f"scene file says {tuple(self.depth_hw)}", "fix depth_camera")
        valid = ~np.isin(raw, self.invalid) & (raw > 0)
        if not valid.any():
            raise DatasetError(paths["depth"], "all_invalid_depth", "depth has no valid pixel",
                               "drop this frame")
        depth_m = np.where(valid, raw.astype(np.float32) / np.float32(self.depth_scale),
                           np.float32(0))
        med = float(np.median(depth_m[valid]))
        lo, hi = PLAUSIBLE_MEDIAN_DEPTH_M
        if not lo <= med <= hi:
            self.spec.fail("depth.scale", f"{self.depth_scale:g} makes the median depth of "
                           f"{paths['depth']} {med:.3g} m, outside {lo}-{hi} m: the scale is "
                           "probably wrong (1000 for millimetres, 5000 for TUM-style)")
        cpath = str(paths["color"])
        bgr = decode_png(data["color"], cpath, cv2.IMREAD_COLOR) if data["color"][:4] == \
            b"\x89PNG" else decode_jpeg(data["color"], cpath)
        if bgr.shape[:2] != (self.height, self.width):
            raise DatasetError(cpath, "wrong_image_size", f"colour is {bgr.shape[1]}x"
                               f"{bgr.shape[0]}, the scene file says {self.width}x{self.height}",
                               "fix color_camera")
        return Frame(
            scene=self.scene, sequence=sequence, frame_index=index,
            color=cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), depth_m=depth_m,
            K_depth=self.K_depth.copy(), K_color=self.K_color.copy(),
            T_world_depth=T_world_depth, T_world_color=T_world_color,
            T_color_depth=self.T_color_depth.copy(), calibration="scene-file",
            registered=self.registered,
            source_sha256=hashlib.sha256(data["pose"] + data["depth"] + data["color"]).hexdigest(),
            image_name=os.path.relpath(paths["color"], self.folder),
            color_encoded=data["color"])
