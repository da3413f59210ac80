"""Reader of the RGB-D Dataset 12-Scenes (Valentin et al., 3DV 2016).

Layout of one room (the scene is ``<apt>/<room>``, e.g. ``apt1/kitchen``)::

    <root>/<apt>/<room>/info.txt      camera sizes, intrinsics, extrinsics, depth shift
    <root>/<apt>/<room>/split.txt     "sequenceN [frames=F]  [start=S ; end=E]" lines
    <root>/<apt>/<room>/data/frame-XXXXXX.{color.jpg,depth.png,pose.txt}

Facts (data_manifests/12scenes.json has them with their sources): frames are numbered
across the room's sequences and split.txt gives each sequence's frame range; the first
sequence is the test split, the others train; colour (1296x968 JPEG) and depth (640x480,
uint16 / m_depthShift metres, 0 = invalid) have their own sizes and intrinsics, so depth is
registered into colour as for 7-Scenes; a pose file holding INF / NaN marks a frame without
a pose (a recorded skip).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import re
from functools import cached_property
from importlib import resources
from pathlib import Path

import cv2
import numpy as np

from p2data.datasets.base import SYNTH_INFO, Frame, Scene
from p2data.datasets.facts import sequence_name
from p2data.datasets.images import decode_jpeg, decode_png
from p2data.datasets.sevenscenes import parse_pose
from p2data.errors import DatasetError, InputError, UnusableFrame
from p2data.geometry.transforms import compose, invert_rigid

log = logging.getLogger(__name__)

FRAME_KINDS = ("color.jpg", "depth.png", "pose.txt")
_FRAME_RE = re.compile(r"^frame-(\d{6})\.(color\.jpg|depth\.png|pose\.txt)$")
_SPLIT_RE = re.compile(r"^sequence(\d+)\s*\[frames=(\d+)\]\s*\[start=(\d+)\s*;\s*end=(\d+)\]$")


def load_12scenes_manifest() -> dict:
    return json.loads(resources.files("p2data_manifests").joinpath("12scenes.json")
                      .read_text("utf-8"))


def parse_info(data: bytes, path: str, required: list[str]) -> dict[str, str]:
    """``key = value`` lines of info.txt.

    Raises:
        DatasetError: a required key is missing (named), or a line is not ``key = value``.
    """
    out = {}
    for n, line in enumerate(data.decode("utf-8", errors="replace").splitlines(), 1):
        if not line.strip():
            continue
        key, sep, value = line.partition("=")
        if not sep:
            raise DatasetError(path, "bad_info_file", f"line {n} is not 'key = value'",
                               "restore info.txt from the download")
        out[key.strip()] = value.strip()
    missing = [k for k in required if k not in out]
    if missing:
        raise DatasetError(path, "bad_info_file", f"info.txt has no {', '.join(missing)}",
                           "restore info.txt from the download (every key of the "
                           "12-Scenes info.txt is needed)")
    return out


def format_info(info: dict[str, object]) -> str:
    """info.txt from its values (4x4 matrices as 16 numbers, row-major): what
    :func:`parse_info`, :func:`info_matrix` and :func:`info_number` read."""
    def value(v) -> str:
        if isinstance(v, np.ndarray):
            return " ".join(f"{x:g}" for x in v.reshape(-1))
        return str(v)

    return "".join(f"{k} = {value(v)}\n" for k, v in info.items())


def format_split_12(ranges: list[tuple[int, int, int]]) -> str:
    """split.txt from (sequence number, first frame, frames) in file order: what
    :func:`parse_split_12` reads."""
    return "".join(f"sequence{n} [frames={frames}]  [start={start} ; end={start + frames - 1}]\n"
                   for n, start, frames in ranges)


def info_matrix(info: dict[str, str], key: str, path: str) -> np.ndarray:
    """A 4x4 row-major matrix value of info.txt."""
    try:
        vals = [float(v) for v in info[key].split()]
    except ValueError:
        vals = []
    if len(vals) != 16 or not np.all(np.isfinite(vals)):
        raise DatasetError(path, "bad_info_file", f"{key} is not 16 finite numbers",
                           "restore info.txt from the download")
    return np.array(vals, np.float64).reshape(4, 4)


def info_number(info: dict[str, str], key: str, path: str) -> float:
    try:
        v = float(info[key])
    except ValueError:
        v = float("nan")
    if not np.isfinite(v) or v <= 0:
        raise DatasetError(path, "bad_info_file", f"{key} = {info[key]!r} is not a positive "
                           "number", "restore info.txt from the download")
    return v


def parse_split_12(data: bytes, path: str) -> list[tuple[str, int, int, int]]:
    """split.txt -> [(seq-NN, frames, start, end inclusive)], in file order."""
    out = []
    for line in data.decode("utf-8", errors="replace").splitlines():
        line = line.strip()
        if not line:
            continue
        m = _SPLIT_RE.match(line)
        if not m:
            raise DatasetError(path, "bad_split_file", f"line {line!r} is not 'sequenceN "
                               "[frames=F]  [start=S ; end=E]'", "restore split.txt")
        n, frames, start, end = (int(g) for g in m.groups())
        if end < start or frames != end - start + 1:
            raise DatasetError(path, "bad_split_file", f"line {line!r}: frames={frames} "
                               f"does not equal end - start + 1", "restore split.txt")
        out.append((sequence_name(n), frames, start, end))
    if not out:
        raise DatasetError(path, "bad_split_file", "no sequence listed", "restore split.txt")
    return out


def find_scenes(root: Path) -> list[str]:
    """Rooms under root (folders holding info.txt and data/): ``apt/room`` as 12-Scenes
    nests them, or a single name (a synthetic room)."""
    root = Path(root)
    found = [p.parent for pattern in ("*/info.txt", "*/*/info.txt")
             for p in root.glob(pattern) if (p.parent / "data").is_dir()]
    return sorted(p.relative_to(root).as_posix() for p in found)


def open_scene(root: str | Path, scene: str, calibration: str = "registered"
               ) -> TwelveScenesScene:
    folder = Path(root) / scene
    if not (folder / "info.txt").is_file() or not (folder / "data").is_dir():
        found = find_scenes(Path(root)) if Path(root).is_dir() else []
        raise DatasetError(folder, "unknown_layout",
                           "not a 12-Scenes room: expected info.txt, split.txt and "
                           "data/frame-XXXXXX.{color.jpg,depth.png,pose.txt} here "
                           f"(rooms found under the root: {', '.join(found) or 'none'})",
                           "pass --root (the folder holding apt1/, office1/, ...) and "
                           "--scene apt/room, e.g. apt1/kitchen")
    return TwelveScenesScene(folder, scene, calibration)


class TwelveScenesScene(Scene):
    """One 12-Scenes room as a :class:`~p2data.datasets.base.Scene`.

    ``calibration`` ``registered`` registers depth into the colour camera (its own size
    and K); ``raw`` is refused: colour and depth differ in size, so depth cannot stand in
    for the colour camera.
    """

    dataset = "12scenes"

    def __init__(self, folder: Path, scene: str, calibration: str = "registered") -> None:
        if calibration != "registered":
            raise InputError("12-Scenes colour and depth differ in size and intrinsics: only "
                             "calibration 'registered' applies (pass --calibration registered)")
        self.folder = folder
        self.scene = scene
        self.manifest = load_12scenes_manifest()
        info_path = str(folder / "info.txt")
        info = parse_info((folder / "info.txt").read_bytes(), info_path,
                          self.manifest["required_info_keys"])
        self.width = int(info_number(info, "m_colorWidth", info_path))
        self.height = int(info_number(info, "m_colorHeight", info_path))
        self.depth_size = (int(info_number(info, "m_depthHeight", info_path)),
                           int(info_number(info, "m_depthWidth", info_path)))
        self.depth_shift = info_number(info, "m_depthShift", info_path)
        self.depth_units_per_m = self.depth_shift
        self.K_color = info_matrix(info, "m_calibrationColorIntrinsic", info_path)[:3, :3]
        self.K_depth = info_matrix(info, "m_calibrationDepthIntrinsic", info_path)[:3, :3]
        # Extrinsics map a common frame into each camera (SensorData's world-to-camera).
        E_color = info_matrix(info, "m_calibrationColorExtrinsic", info_path)
        E_depth = info_matrix(info, "m_calibrationDepthExtrinsic", info_path)
        self.T_color_depth = compose(E_color, invert_rigid(E_depth))
        split_path = folder / "split.txt"
        if not split_path.is_file():
            raise DatasetError(split_path, "missing_split_file", "split file is missing",
                               "restore it from the download; splits are never guessed")
        self.sequences = parse_split_12(split_path.read_bytes(), str(split_path))
        self._split_bytes = split_path.read_bytes()

    @cached_property
    def _files(self) -> dict[int, set[str]]:
        out: dict[int, set[str]] = {}
        for n in os.listdir(self.folder / "data"):
            m = _FRAME_RE.match(n)
            if m:
                out.setdefault(int(m.group(1)), set()).add(m.group(2))
        return out

    def describe(self) -> str:
        return str(self.folder)

    def known_scene(self) -> bool:
        return self.scene in self.manifest["scenes"] and not (self.folder / SYNTH_INFO).exists()

    def split(self, which: str) -> list[str]:
        names = [s[0] for s in self.sequences]
        if which == "all":
            return names[1:] + names[:1]
        if which == "test":
            return names[:1]
        self.check_split(which)
        return names[1:]

    def split_of(self, sequence: str) -> str:
        return "test" if sequence == self.sequences[0][0] else "train"

    def _range(self, sequence: str) -> tuple[int, int, int]:
        for name, frames, start, end in self.sequences:
            if name == sequence:
                return frames, start, end
        raise DatasetError(self.folder / "split.txt", "missing_sequence",
                           f"{sequence} is not listed in split.txt")

    def sequence_path(self, sequence: str) -> str:
        _, start, end = self._range(sequence)
        return f"{self.folder / 'data'} (frames {start}..{end})"

    def has_sequence(self, sequence: str) -> bool:
        return bool(self.frame_indices(sequence))

    def frame_indices(self, sequence: str) -> list[int]:
        _, start, end = self._range(sequence)
        return sorted(i for i in self._files if start <= i <= end)

    def incomplete_frames(self, sequence: str) -> dict[int, list[str]]:
        return {i: [self._path(i, k) for k in FRAME_KINDS if k not in self._files[i]]
                for i in self.frame_indices(sequence)
                if any(k not in self._files[i] for k in FRAME_KINDS)}

    def first_frame(self, sequence: str) -> int:
        return self._range(sequence)[1]

    def expected_frames(self, sequence: str) -> int | None:
        return self._range(sequence)[0]

    def split_digest(self) -> bytes:
        return self._split_bytes

    def calibration_dict(self) -> dict:
        return {"name": "12scenes-info", "K_depth": self.K_depth.tolist(),
                "K_color": self.K_color.tolist(), "T_color_depth": self.T_color_depth.tolist(),
                "registered": True, "depth_size_hw": list(self.depth_size),
                "depth_shift": self.depth_shift}

    def _path(self, index: int, kind: str) -> str:
        return str(self.folder / "data" / f"frame-{index:06d}.{kind}")

    def _read(self, index: int, kind: str) -> bytes:
        path = self._path(index, kind)
        try:
            return Path(path).read_bytes()
        except FileNotFoundError:
            raise DatasetError(path, "missing_file", "file is missing",
                               "restore it from the download") from None

    def source_digest(self, sequence: str, index: int) -> str:
        """The frame's ``source_sha256`` from its files' bytes, without decoding them."""
        return hashlib.sha256(b"".join(self._read(index, kind) for kind in (
            "pose.txt", "depth.png", "color.jpg"))).hexdigest()

    def read_frame(self, sequence: str, index: int) -> Frame:
        """Read, check and calibrate one frame.

        Raises:
            UnusableFrame: the pose holds INF / NaN (a recorded skip in any mode).
            DatasetError: a missing or corrupt file, a wrong size, depth without a valid
                pixel, or a pose that is not a near-rigid 4x4.
        """
        pose_bytes = self._read(index, "pose.txt")
        pose_path = self._path(index, "pose.txt")
        try:
            values = [float(x) for x in pose_bytes.decode("ascii").split()]
        except (UnicodeDecodeError, ValueError):
            values = []
        if len(values) == 16 and not np.all(np.isfinite(values)):
            raise UnusableFrame(pose_path, "invalid_pose", "pose is INF/NaN: the dataset has "
                                "no pose for this frame", "it is left out")
        T_world_depth = parse_pose(pose_bytes, pose_path,
                                   float(self.manifest["pose"]["max_rotation_deviation"]))
        depth_bytes = self._read(index, "depth.png")
        depth_path = self._path(index, "depth.png")
        raw = decode_png(depth_bytes, depth_path, cv2.IMREAD_UNCHANGED)
        if raw.dtype != np.uint16 or raw.ndim != 2:
            raise DatasetError(depth_path, "bad_depth_format",
                               f"depth must be a 16-bit single-channel PNG, got {raw.dtype} "
                               f"with shape {raw.shape}", "re-download the frame")
        self._check_size(raw.shape, self.depth_size, depth_path)
        if not (raw > 0).any():
            raise DatasetError(depth_path, "all_invalid_depth", "depth has no valid pixel",
                               "drop this frame")
        depth_m = (raw.astype(np.float32) / np.float32(self.depth_shift)).astype(np.float32)
        color_bytes = self._read(index, "color.jpg")
        color_path = self._path(index, "color.jpg")
        bgr = decode_jpeg(color_bytes, color_path)
        self._check_size(bgr.shape, (self.height, self.width), color_path)
        return Frame(
            scene=self.scene, sequence=sequence, frame_index=index,
            color=cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), depth_m=depth_m,
            K_depth=self.K_depth.copy(), K_color=self.K_color.copy(),
            T_world_depth=T_world_depth,
            T_world_color=compose(T_world_depth, invert_rigid(self.T_color_depth)),
            T_color_depth=self.T_color_depth.copy(), calibration="12scenes-info",
            registered=True,
            source_sha256=hashlib.sha256(pose_bytes + depth_bytes + color_bytes).hexdigest(),
            image_name=f"data/frame-{index:06d}.color.jpg", color_encoded=color_bytes)

    @staticmethod
    def _check_size(shape: tuple[int, ...], want_hw: tuple[int, int], path: str) -> None:
        if tuple(shape[:2]) != tuple(want_hw):
            raise DatasetError(path, "wrong_image_size",
                               f"image is {shape[1]}x{shape[0]}, info.txt says "
                               f"{want_hw[1]}x{want_hw[0]}", "re-download or drop this frame")
