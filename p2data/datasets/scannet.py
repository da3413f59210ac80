"""Reader of ScanNet scans: the ``.sens`` file read in place (streamed), or the exported layout.

A scan (``scene0000_00``) is one scene holding one sequence of the same name. Two layouts:

- ``<root>/<scan>/<scan>.sens``: ScanNet's SensorData stream (format of ScanNet's
  SensReader, sensorData.h / SensorData.py; all little-endian)::

      uint32 version (4); uint64 n; char[n] sensor name;
      float32[16] intrinsic_color, extrinsic_color, intrinsic_depth, extrinsic_depth;
      int32 color compression (0 raw, 1 png, 2 jpeg); int32 depth compression
      (0 raw_ushort, 1 zlib_ushort, 2 occi_ushort);
      uint32 color width, height, depth width, height; float32 depth shift; uint64 frames;
      then per frame: float32[16] camera_to_world; uint64 timestamp_color, timestamp_depth
      (microseconds); uint64 color bytes, depth bytes; the colour then the depth payload.

  Opening indexes every frame's offset by reading only the 96-byte frame headers; a frame's
  bytes are read when the frame is. Nothing is exported to disk.
- ``<root>/<scan>/{color/N.jpg, depth/N.png, pose/N.txt, intrinsic/*.txt}``: what
  SensReader's export writes (``intrinsic_color.txt``, ``intrinsic_depth.txt``,
  ``extrinsic_color.txt``, ``extrinsic_depth.txt``: 4x4 text matrices).

Depth is uint16 / depth shift (1000: millimetres), 0 = invalid, in the depth camera
(640x480); colour is 1296x968 with its own intrinsics, so depth is registered into colour.
Poses are camera-to-world; a pose of -inf marks a frame the reconstruction lost (a
recorded skip). ScanNet's terms forbid redistribution: tests use `p2data synth --layout
scannet|scannet-sens`.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import re
import struct
import zlib
from dataclasses import dataclass
from functools import cache, cached_property
from importlib import resources
from pathlib import Path

import cv2
import numpy as np

from p2data.datasets import one_calibration
from p2data.datasets.base import SYNTH_INFO, Frame, Scene, missing_files
from p2data.datasets.images import decode_jpeg, decode_png
from p2data.errors import DatasetError, UnusableFrame
from p2data.geometry.transforms import (
    compose,
    determinant,
    invert_rigid,
    orthonormalize_rotation,
    rotation_deviation,
)

log = logging.getLogger(__name__)

SENS_VERSION = 4
COLOR_COMPRESSION = {0: "raw", 1: "png", 2: "jpeg"}
DEPTH_COMPRESSION = {0: "raw_ushort", 1: "zlib_ushort"}  # 2 (occi_ushort): not readable
FRAME_HEADER = struct.Struct("<16f4Q")
MAX_ROTATION_DEVIATION = 0.01


@cache
def load_scannet_manifest() -> dict:
    """data_manifests/scannet.json (cached)."""
    return json.loads(resources.files("p2data_manifests").joinpath("scannet.json")
                      .read_text("utf-8"))


@dataclass(frozen=True)
class SensHeader:
    """The calibration and stream description at the start of a ``.sens`` file."""

    sensor_name: str
    K_color: np.ndarray
    E_color: np.ndarray
    K_depth: np.ndarray
    E_depth: np.ndarray
    color_compression: int
    depth_compression: int
    color_hw: tuple[int, int]
    depth_hw: tuple[int, int]
    depth_shift: float
    frames: int


class SensFile:
    """A ``.sens`` file read in place: header at open, frame offsets indexed, frames on
    demand.

    Raises (at open):
        DatasetError: not a version-4 SensorData file, a compression type this reader
            cannot decode, or a file that ends inside a frame (truncated download).
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        with open(self.path, "rb") as f:
            self.header = self._read_header(f)
            self.offsets = self._index(f)

    def _fail(self, problem: str, message: str, hint: str = "re-download the scan") -> None:
        raise DatasetError(self.path, problem, message, hint)

    def _read_header(self, f) -> SensHeader:
        head = f.read(12)
        if len(head) < 12:
            self._fail("truncated_sens", "file ends inside the header")
        version, n = struct.unpack("<IQ", head)
        if version != SENS_VERSION:
            self._fail("bad_sens", f"SensorData version {version}, this reader reads "
                       f"{SENS_VERSION} (ScanNet's)", "is this a ScanNet .sens file?")
        if n > 4096:
            self._fail("bad_sens", f"sensor name of {n} bytes: not a .sens header")
        name = f.read(n)
        mats = f.read(4 * 64)
        rest = f.read(struct.calcsize("<iiIIIIfQ"))
        if len(name) < n or len(mats) < 256 or len(rest) < 36:
            self._fail("truncated_sens", "file ends inside the header")
        m = np.frombuffer(mats, "<f4").astype(np.float64).reshape(4, 4, 4)
        cc, dc, cw, ch, dw, dh, shift, frames = struct.unpack("<iiIIIIfQ", rest)
        if cc not in COLOR_COMPRESSION:
            self._fail("unknown_compression", f"colour compression type {cc} is not one of "
                       f"{COLOR_COMPRESSION}", "export the frames with ScanNet's SensReader "
                       "and use the exported layout")
        if dc not in DEPTH_COMPRESSION:
            what = "occi_ushort (2), which needs the proprietary uplink codec" if dc == 2 \
                else str(dc)
            self._fail("unknown_compression", f"depth compression type {what} is not one of "
                       f"{DEPTH_COMPRESSION}", "export the frames with ScanNet's SensReader "
                       "and use the exported layout")
        if not shift > 0:
            self._fail("bad_sens", f"depth shift {shift} is not positive")
        return SensHeader(name.decode("utf-8", "replace"), m[0][:3, :3], m[1], m[2][:3, :3],
                          m[3], cc, dc, (ch, cw), (dh, dw), float(shift), int(frames))

    def _index(self, f) -> list[tuple[int, tuple]]:
        size = os.fstat(f.fileno()).st_size
        out = []
        pos = f.tell()
        for k in range(self.header.frames):
            f.seek(pos)
            raw = f.read(FRAME_HEADER.size)
            if len(raw) < FRAME_HEADER.size:
                self._fail("truncated_sens", f"file ends in the header of frame {k} of "
                           f"{self.header.frames} ({size} bytes)")
            vals = FRAME_HEADER.unpack(raw)
            cbytes, dbytes = vals[18], vals[19]
            end = pos + FRAME_HEADER.size + cbytes + dbytes
            if end > size:
                self._fail("truncated_sens", f"file ends inside frame {k} of "
                           f"{self.header.frames} (frame needs bytes up to {end}, file has "
                           f"{size})")
            out.append((pos, vals))
            pos = end
        return out

    def __len__(self) -> int:
        return len(self.offsets)

    def frame_bytes(self, k: int) -> tuple[np.ndarray, int, bytes, bytes]:
        """(camera_to_world (4, 4) float64, timestamp_color_us, colour payload, depth
        payload) of frame k."""
        pos, vals = self.offsets[k]
        with open(self.path, "rb") as f:
            f.seek(pos + FRAME_HEADER.size)
            cb = f.read(vals[18])
            db = f.read(vals[19])
        return np.array(vals[:16], np.float64).reshape(4, 4), int(vals[16]), cb, db

    def decode(self, k: int, color: bytes, depth: bytes) -> tuple[np.ndarray, np.ndarray]:
        """(colour BGR uint8, depth uint16) of frame k's payloads."""
        h = self.header
        label = f"{self.path}!frame {k}"
        if h.color_compression == 0:
            if len(color) != h.color_hw[0] * h.color_hw[1] * 3:
                raise DatasetError(label, "corrupt_sens", "raw colour of the wrong size")
            bgr = np.frombuffer(color, np.uint8).reshape(*h.color_hw, 3)[..., ::-1].copy()
        elif h.color_compression == 2:
            bgr = decode_jpeg(color, label)
        else:
            bgr = decode_png(color, label, cv2.IMREAD_COLOR)
        try:
            d = zlib.decompress(depth) if h.depth_compression == 1 else depth
        except zlib.error as e:
            raise DatasetError(label, "corrupt_sens", f"depth is not zlib data ({e})",
                               "re-download the scan") from None
        if len(d) != h.depth_hw[0] * h.depth_hw[1] * 2:
            raise DatasetError(label, "corrupt_sens", f"depth holds {len(d)} bytes, expected "
                               f"{h.depth_hw[0] * h.depth_hw[1] * 2}", "re-download the scan")
        return bgr, np.frombuffer(d, "<u2").reshape(h.depth_hw).copy()


def read_matrix(path: Path) -> np.ndarray:
    """A 4x4 text matrix (the exported ``intrinsic/*.txt`` and ``pose/N.txt``)."""
    try:
        vals = [float(x) for x in path.read_text().split()]
    except FileNotFoundError:
        raise DatasetError(path, "missing_file", "file is missing",
                           "re-export the scan with ScanNet's SensReader") from None
    except (UnicodeDecodeError, ValueError):
        vals = []
    if len(vals) != 16:
        raise DatasetError(path, "bad_matrix", "is not 16 numbers (a 4x4 matrix)",
                           "re-export the scan")
    return np.array(vals, np.float64).reshape(4, 4)


def _pose(T: np.ndarray, path: str) -> np.ndarray:
    """Camera-to-world from a stored matrix: -inf/NaN = lost frame (UnusableFrame)."""
    if not np.all(np.isfinite(T)):
        raise UnusableFrame(path, "invalid_pose", "pose is -inf/NaN: the reconstruction has "
                            "no pose for this frame", "it is left out")
    if rotation_deviation(T[:3, :3]) > MAX_ROTATION_DEVIATION or not determinant(T[:3, :3]) > 0:
        raise DatasetError(path, "invalid_pose", "rotation is not orthonormal", "drop this frame")
    T = T.copy()
    T[:3, :3] = orthonormalize_rotation(T[:3, :3])
    T[3] = [0, 0, 0, 1]
    return T


def find_scenes(root: Path) -> list[str]:
    """Scan folders under root (holding ``<scan>.sens`` or an exported ``color/``)."""
    root = Path(root)
    return sorted(p.name for p in root.iterdir() if p.is_dir() and (
        (p / f"{p.name}.sens").is_file() or (p / "color").is_dir()))


def open_scene(root: str | Path, scene: str, calibration: str = "registered"
               ) -> ScanNetScene:
    one_calibration("scannet", calibration)
    folder = Path(root) / scene
    sens = folder / f"{scene}.sens"
    if sens.is_file():
        return ScanNetScene(folder, scene, sens=SensFile(sens))
    if (folder / "color").is_dir():
        return ScanNetScene(folder, scene)
    raise DatasetError(folder, "unknown_layout",
                       f"not a ScanNet scan: expected {scene}.sens, or the exported color/, "
                       "depth/, pose/ and intrinsic/ folders", "pass --root (the scans "
                       "folder) and --scene (e.g. scene0000_00)")


_EXPORTED = re.compile(r"^(\d+)\.jpg$")


class ScanNetScene(Scene):
    """One ScanNet scan as a :class:`~p2data.datasets.base.Scene` (either layout)."""

    dataset = "scannet"
    split_names = ("all",)

    def __init__(self, folder: Path, scene: str, sens: SensFile | None = None) -> None:
        self.folder, self.scene, self.sens = folder, scene, sens
        if sens is not None:
            h = sens.header
            self.K_color, self.K_depth = h.K_color, h.K_depth
            E_color, E_depth = h.E_color, h.E_depth
            self.height, self.width = h.color_hw
            self.depth_hw, self.depth_shift = h.depth_hw, h.depth_shift
        else:
            intr = folder / "intrinsic"
            self.K_color = read_matrix(intr / "intrinsic_color.txt")[:3, :3]
            self.K_depth = read_matrix(intr / "intrinsic_depth.txt")[:3, :3]
            E_color = read_matrix(intr / "extrinsic_color.txt")
            E_depth = read_matrix(intr / "extrinsic_depth.txt")
            first = self._exported_indices
            if not first:
                raise DatasetError(folder / "color", "missing_sequence", "no colour frames",
                                   "re-export the scan")
            # The first frame's sizes, read as every frame is (cv2.imread of a missing file
            # prints OpenCV's own warning on stderr and returns None)
            cpath = folder / "color" / f"{first[0]}.jpg"
            dpath = folder / "depth" / f"{first[0]}.png"
            probe = decode_jpeg(self._read(cpath), str(cpath))
            dprobe = decode_png(self._read(dpath), str(dpath), cv2.IMREAD_UNCHANGED)
            self.height, self.width = probe.shape[:2]
            self.depth_hw, self.depth_shift = dprobe.shape[:2], 1000.0
        self.depth_units_per_m = float(self.depth_shift)
        # Extrinsics map a common frame into each camera (SensorData's world-to-camera);
        # identity in ScanNet.
        self.T_color_depth = compose(E_color, invert_rigid(E_depth))

    @cached_property
    def _exported_indices(self) -> list[int]:
        """Frame numbers of the exported colour images (listed once)."""
        d = self.folder / "color"
        names = os.listdir(d) if d.is_dir() else []
        return sorted(int(m.group(1)) for n in names if (m := _EXPORTED.match(n)))

    def describe(self) -> str:
        return str(self.sens.path if self.sens else self.folder)

    def known_scene(self) -> bool:
        return not (self.folder / SYNTH_INFO).exists()

    @cached_property
    def official_split(self) -> str | None:
        """``train``, ``val`` or ``test`` when the scan is in ScanNet v2's official lists
        (data_manifests/scannet.json), else None."""
        lists = load_scannet_manifest()["splits"]
        return next((k for k, names in lists.items() if self.scene in names), None)

    def split(self, which: str) -> list[str]:
        if which == "all":
            return [self.scene]
        self.check_split(which, ("train", "val", "test"))
        if self.official_split == which:
            return [self.scene]
        where = f"is in ScanNet v2's official {self.official_split} split" \
            if self.official_split else "is in none of ScanNet v2's official split lists"
        raise DatasetError(self.folder, "no_split", f"{self.scene} {where}, not {which}",
                           "pass --split all (ScanNet splits whole scans: choose them with "
                           "--scene)")

    def split_of(self, sequence: str) -> str:
        return self.official_split or "all"

    def sequence_path(self, sequence: str) -> str:
        return self.describe()

    def has_sequence(self, sequence: str) -> bool:
        return sequence == self.scene

    def frame_indices(self, sequence: str) -> list[int]:
        if sequence != self.scene:
            return []
        return list(range(len(self.sens))) if self.sens else self._exported_indices

    def incomplete_frames(self, sequence: str) -> dict[int, list[str]]:
        if self.sens:
            return {}
        return missing_files(self.frame_indices(sequence), lambda i: [
            self.folder / "depth" / f"{i}.png", self.folder / "pose" / f"{i}.txt"])

    def expected_frames(self, sequence: str) -> int | None:
        return self.sens.header.frames if self.sens else None

    def split_digest(self) -> bytes:
        return b""

    def calibration_dict(self) -> dict:
        return {"name": "scannet", "K_depth": self.K_depth.tolist(),
                "K_color": self.K_color.tolist(), "T_color_depth": self.T_color_depth.tolist(),
                "registered": True, "depth_size_hw": list(self.depth_hw),
                "depth_shift": self.depth_shift}

    def read_frame(self, sequence: str, index: int) -> Frame:
        """Read, check and calibrate one frame.

        Raises:
            UnusableFrame: a -inf / NaN pose (a recorded skip in any mode).
            DatasetError: corrupt payloads or files, wrong sizes, depth without a valid pixel.
        """
        if sequence != self.scene:
            raise DatasetError(self.folder, "missing_sequence", f"no sequence {sequence}")
        if self.sens:
            T, t_us, cb, db = self.sens.frame_bytes(index)
            label = f"{self.sens.path}!frame {index}"
            T_world_depth = _pose(T, label)
            bgr, raw = self.sens.decode(index, cb, db)
            digest = hashlib.sha256(T.tobytes() + cb + db).hexdigest()
            encoded = cb if self.sens.header.color_compression in (1, 2) else None
            timestamp, name = t_us * 1e-6, f"{self.scene}.sens#{index}"
            depth_label = label
        else:
            pose_path = self.folder / "pose" / f"{index}.txt"
            T_world_depth = _pose(read_matrix(pose_path), str(pose_path))
            cpath = self.folder / "color" / f"{index}.jpg"
            dpath = self.folder / "depth" / f"{index}.png"
            cb, db = self._read(cpath), self._read(dpath)
            bgr = decode_jpeg(cb, str(cpath))
            raw = decode_png(db, str(dpath), cv2.IMREAD_UNCHANGED)
            digest = hashlib.sha256(pose_path.read_bytes() + cb + db).hexdigest()
            encoded = cb
            timestamp, name, depth_label = float("nan"), f"color/{index}.jpg", str(dpath)
        if raw.dtype != np.uint16 or raw.shape != tuple(self.depth_hw):
            raise DatasetError(depth_label, "bad_depth_format", f"depth is {raw.dtype} "
                               f"{raw.shape}, expected uint16 {tuple(self.depth_hw)}")
        if bgr.shape[:2] != (self.height, self.width):
            raise DatasetError(name, "wrong_image_size", f"colour is {bgr.shape[1]}x"
                               f"{bgr.shape[0]}, expected {self.width}x{self.height}")
        if not (raw > 0).any():
            raise DatasetError(depth_label, "all_invalid_depth", "depth has no valid pixel",
                               "drop this frame")
        return Frame(
            scene=self.scene, sequence=sequence, frame_index=index,
            color=cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB),
            depth_m=raw.astype(np.float32) / np.float32(self.depth_shift),
            K_depth=self.K_depth.copy(), K_color=self.K_color.copy(),
            T_world_depth=T_world_depth,
            T_world_color=compose(T_world_depth, invert_rigid(self.T_color_depth)),
            T_color_depth=self.T_color_depth.copy(), calibration="scannet", registered=True,
            source_sha256=digest, image_name=name, timestamp_s=timestamp,
            color_encoded=encoded)

    @staticmethod
    def _read(path: Path) -> bytes:
        try:
            return path.read_bytes()
        except FileNotFoundError:
            raise DatasetError(path, "missing_file", "file is missing",
                               "re-export the scan") from None


__all__ = ["FRAME_HEADER", "SENS_VERSION", "SensFile", "SensHeader", "ScanNetScene", "find_scenes",
           "load_scannet_manifest", "open_scene"]
