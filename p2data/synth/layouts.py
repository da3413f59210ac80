"""One writer per layout ``p2data synth --layout`` writes, each in its source's own formats,
using what the source's reader knows of them (p2data.datasets.<source>): the writer
writes what the reader reads, from one description of the format.

``7scenes`` (``<out>/<scene>/``)::

    seq-01/frame-000000.color.png   RGB from the 525 colour camera
    seq-01/frame-000000.depth.png   uint16 mm from the 585 depth camera (0 / 65535 invalid)
    seq-01/frame-000000.pose.txt    depth camera-to-world, tab separated, CRLF
    TrainSplit.txt, TestSplit.txt   "sequenceN" lines, CRLF

``12scenes`` (one room ``<out>/<scene>/``): ``info.txt``, ``split.txt`` (the test sequence
first) and ``data/frame-XXXXXX.{color.jpg,depth.png,pose.txt}`` numbered across sequences,
1296x968 colour with its own K beside 640x480 depth. ``scannet`` / ``scannet-sens``: one
scan per sequence, ``<out>/<scene>_NN/``, with the exported ``color/ depth/ pose/
intrinsic/`` folders or one ``<scene>_NN.sens``. ``rgbdscenes`` (``<out>/<scene>/``):
``imgs/scene_NN/NNNNN-{color,depth}.png`` (one 570.3 camera, depth in 1/10 mm) and
``pc/NN.pose`` ("qw qx qy qz tx ty tz", camera-to-world) with ``pc/NN.ply`` (points of the
room), every video in its own frame: its first camera's, as the release's poses are said
to be; train videos are numbered from scene_01 (9 and 10 being val), test videos from
scene_11. ``folder``: the 7-Scenes file names in sequence folders, described by a
scene.toml that holds the scene's own cameras. As in the real files, 12-Scenes and ScanNet
extrinsics are identity (one centre, two sizes and intrinsics).
"""

from __future__ import annotations

import shutil
import struct
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d

from p2data.config import SynthConfig
from p2data.datasets import sevenscenes
from p2data.datasets.facts import load_manifest, sequence_number
from p2data.datasets.folder import format_toml
from p2data.datasets.rgbdscenes import format_pose_line, load_rgbdscenes_manifest
from p2data.datasets.scannet import FRAME_HEADER, SENS_VERSION, SensHeader, load_scannet_manifest
from p2data.datasets.twelvescenes import format_info, format_split_12, load_12scenes_manifest
from p2data.errors import WriteError
from p2data.geometry.camera import backproject_depth, intrinsics_matrix
from p2data.geometry.transforms import invert_rigid, transform_points
from p2data.geometry.voxel import voxel_downsample


@dataclass(frozen=True)
class CameraPair:
    """The simulated sensor: depth and colour cameras and the extrinsic between them."""

    K_depth: np.ndarray
    depth_hw: tuple[int, int]
    K_color: np.ndarray
    color_hw: tuple[int, int]
    T_color_depth: np.ndarray

    def to_dict(self) -> dict:
        return {"K_depth": self.K_depth.tolist(), "K_color": self.K_color.tolist(),
                "T_color_depth": self.T_color_depth.tolist(),
                "depth_size_hw": list(self.depth_hw), "color_size_hw": list(self.color_hw)}


def _camera(c: dict) -> tuple[np.ndarray, tuple[int, int]]:
    return intrinsics_matrix(c["fx"], c["fy"], c["cx"], c["cy"]), (c["height"], c["width"])


def camera_pair(layout: str) -> CameraPair:
    """The camera pair of a layout, from its source's data_manifests file: 7-Scenes' one
    calibration, RGB-D Scenes' one camera, 12-Scenes' and ScanNet's typical sizes and
    intrinsics (``synthetic_cameras``)."""
    if layout == "7scenes":
        m = load_manifest()
        cal = m.calibration("registered")
        hw = (m.height, m.width)
        return CameraPair(cal.K_depth, hw, cal.K_color, hw, cal.T_color_depth)
    if layout == "rgbdscenes":
        m = load_rgbdscenes_manifest()
        c, size = m["camera"], m["image_size"]
        K = intrinsics_matrix(c["fx"], c["fy"], c["cx"], c["cy"])
        hw = (size["height"], size["width"])
        return CameraPair(K, hw, K.copy(), hw, np.eye(4))
    cams = (load_12scenes_manifest() if layout == "12scenes" else
            load_scannet_manifest())["synthetic_cameras"]
    return CameraPair(*_camera(cams["depth"]), *_camera(cams["color"]), np.eye(4))


def _write_png(path: Path, img: np.ndarray) -> None:
    if not cv2.imwrite(str(path), img):
        raise WriteError(f"{path}: OpenCV could not write the image (disk full or read-only?)")


def _matrix_text(T: np.ndarray) -> str:
    return "\n".join(" ".join(f"{x:.9g}" for x in row) for row in np.asarray(T)) + "\n"


def _jpeg(rgb: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
                           [cv2.IMWRITE_JPEG_QUALITY, 95])
    if not ok:
        raise RuntimeError("OpenCV could not encode a JPEG")
    return buf.tobytes()


def write_sens(path: Path, header: SensHeader, frames: list[tuple[np.ndarray, int, int,
                                                                   bytes, bytes]]) -> None:
    """Write a ScanNet ``.sens`` file in the layout p2data.datasets.scannet reads.

    Args:
        frames: per frame (camera_to_world (4, 4), timestamp_color_us, timestamp_depth_us,
            colour payload, depth payload) already compressed as the header says.
    """
    name = header.sensor_name.encode()
    with open(path, "wb") as f:
        f.write(struct.pack("<IQ", SENS_VERSION, len(name)) + name)
        for m in (header.K_color, header.E_color, header.K_depth, header.E_depth):
            m4 = np.eye(4)
            m4[:len(m), :len(m)] = m  # intrinsics are stored as 4x4
            f.write(m4.astype("<f4").reshape(16).tobytes())
        f.write(struct.pack("<iiIIIIfQ", header.color_compression, header.depth_compression,
                            header.color_hw[1], header.color_hw[0], header.depth_hw[1],
                            header.depth_hw[0], header.depth_shift, len(frames)))
        for T, tc, td, cb, db in frames:
            f.write(FRAME_HEADER.pack(*np.asarray(T, np.float32).reshape(16), tc, td, len(cb),
                                      len(db)))
            f.write(cb)
            f.write(db)


class Writer:
    """Writes the frames of one layout into a temporary folder; ``finish`` returns the
    finished scene folders (relative names) to move into place."""

    def __init__(self, tmp: Path, cfg: SynthConfig, cams: CameraPair) -> None:
        self.tmp, self.cfg, self.cams = tmp, cfg, cams

    def frame(self, seq: str, i: int, f, number: int) -> None:
        raise NotImplementedError

    def end_sequence(self, seq: str) -> None:
        pass

    def truth(self, seq: str) -> tuple[str, dict]:
        """The sequence's name in the layout and any extra ground truth for synth.json."""
        return seq, {}

    def finish(self, order: list[str], n_train: int) -> list[str]:
        raise NotImplementedError


class SevenScenes(Writer):
    def frame(self, seq, i, f, number):
        d = self.tmp / self.cfg.scene / seq
        d.mkdir(parents=True, exist_ok=True)
        name = d / f"frame-{number:06d}"
        _write_png(name.with_suffix(".color.png"), cv2.cvtColor(f.color_rgb, cv2.COLOR_RGB2BGR))
        _write_png(name.with_suffix(".depth.png"), f.depth_raw)
        name.with_suffix(".pose.txt").write_bytes(sevenscenes.format_pose(f.T_world_depth))

    def finish(self, order, n_train):
        d = self.tmp / self.cfg.scene
        for which, sel in (("train", order[:n_train]), ("test", order[n_train:])):
            (d / sevenscenes.SPLIT_FILES[which]).write_bytes(sevenscenes.format_split(sel))
        return [self.cfg.scene]


class TwelveScenes(Writer):
    """One room; the test sequence is written first (12-Scenes' split.txt convention)."""

    def frame(self, seq, i, f, number):
        d = self.tmp / self.cfg.scene / "data"
        d.mkdir(parents=True, exist_ok=True)
        name = d / f"frame-{number:06d}"
        name.with_suffix(".color.jpg").write_bytes(_jpeg(f.color_rgb))
        _write_png(name.with_suffix(".depth.png"), f.depth_raw)
        name.with_suffix(".pose.txt").write_text(_matrix_text(f.T_world_depth))

    def finish(self, order, n_train):
        d = self.tmp / self.cfg.scene
        c, frames = self.cams, self.cfg.frames_per_sequence
        (d / "split.txt").write_text(format_split_12(
            [(k, k * frames, frames) for k in range(len(order))]))
        K4 = {n: np.eye(4) for n in ("c", "d")}
        K4["c"][:3, :3], K4["d"][:3, :3] = c.K_color, c.K_depth
        (d / "info.txt").write_text(format_info({
            "m_versionNumber": 4, "m_sensorName": "p2data.synth",
            "m_colorWidth": c.color_hw[1], "m_colorHeight": c.color_hw[0],
            "m_depthWidth": c.depth_hw[1], "m_depthHeight": c.depth_hw[0],
            "m_depthShift": 1000, "m_calibrationColorIntrinsic": K4["c"],
            "m_calibrationColorExtrinsic": c.T_color_depth,
            "m_calibrationDepthIntrinsic": K4["d"], "m_calibrationDepthExtrinsic": np.eye(4),
            "m_frames.size": frames * len(order)}))
        return [self.cfg.scene]


class ScanNet(Writer):
    """One scan per sequence: ``<scene>_NN`` (exported folders, or a .sens file)."""

    def __init__(self, tmp, cfg, cams, sens: bool) -> None:
        super().__init__(tmp, cfg, cams)
        self.sens, self.frames = sens, {}

    def scan(self, seq: str) -> str:
        return f"{self.cfg.scene}_{sequence_number(seq) - 1:02d}"

    def frame(self, seq, i, f, number):
        d = self.tmp / self.scan(seq)
        if self.sens:
            t_us = int(1_000_000 * (1000 + number / 30))
            self.frames.setdefault(seq, []).append(
                (f.T_world_depth, t_us, t_us, _jpeg(f.color_rgb),
                 zlib.compress(f.depth_raw.astype("<u2").tobytes())))
            return
        for sub in ("color", "depth", "pose"):
            (d / sub).mkdir(parents=True, exist_ok=True)
        (d / "color" / f"{number}.jpg").write_bytes(_jpeg(f.color_rgb))
        _write_png(d / "depth" / f"{number}.png", f.depth_raw)
        (d / "pose" / f"{number}.txt").write_text(_matrix_text(f.T_world_depth))

    def end_sequence(self, seq):
        c, d = self.cams, self.tmp / self.scan(seq)
        d.mkdir(parents=True, exist_ok=True)
        K4 = {n: np.eye(4) for n in ("c", "d")}
        K4["c"][:3, :3], K4["d"][:3, :3] = c.K_color, c.K_depth
        if self.sens:
            header = SensHeader("p2data.synth", c.K_color, c.T_color_depth, c.K_depth, np.eye(4),
                                2, 1, c.color_hw, c.depth_hw, 1000.0, len(self.frames[seq]))
            write_sens(d / f"{self.scan(seq)}.sens", header, self.frames.pop(seq))
            return
        (d / "intrinsic").mkdir(exist_ok=True)
        for name, m in (("intrinsic_color", K4["c"]), ("intrinsic_depth", K4["d"]),
                        ("extrinsic_color", c.T_color_depth), ("extrinsic_depth", np.eye(4))):
            (d / "intrinsic" / f"{name}.txt").write_text(_matrix_text(m))

    def finish(self, order, n_train):
        return [self.scan(s) for s in order]


def rgbdscenes_numbers(cfg: SynthConfig) -> list[int]:
    """Video numbers of the sequences: train (and val) from 1, test from 11."""
    n_train = cfg.num_sequences - cfg.num_test_sequences
    return list(range(1, n_train + 1)) + list(range(11, 11 + cfg.num_test_sequences))


class RgbdScenes(Writer):
    """imgs/scene_NN/ and pc/NN.{pose,ply}; poses in each video's own frame (its first
    camera's). pc/NN.ply is, as in the release, the video's own depth fused into that frame
    (every frame's valid depth back-projected, one point per 1 cm voxel)."""

    PLY_VOXEL_M = 0.01

    def __init__(self, tmp, cfg, cams) -> None:
        super().__init__(tmp, cfg, cams)
        self.numbers = rgbdscenes_numbers(cfg)
        self.units = float(load_rgbdscenes_manifest()["depth"]["scale"])
        self.T_room_world: dict[str, np.ndarray] = {}
        self.lines: dict[str, list[str]] = {}
        self.points: dict[str, list[np.ndarray]] = {}

    def number(self, seq: str) -> int:
        return self.numbers[sequence_number(seq) - 1]

    def frame(self, seq, i, f, number):
        n = self.number(seq)
        d = self.tmp / self.cfg.scene / "imgs" / f"scene_{n:02d}"
        d.mkdir(parents=True, exist_ok=True)
        _write_png(d / f"{number:05d}-color.png", cv2.cvtColor(f.color_rgb, cv2.COLOR_RGB2BGR))
        _write_png(d / f"{number:05d}-depth.png", f.depth_raw)
        T_room_world = self.T_room_world.setdefault(seq, f.T_world_depth.copy())
        T = invert_rigid(T_room_world) @ f.T_world_depth
        self.lines.setdefault(seq, []).append(format_pose_line(T))
        raw = f.depth_raw
        depth = np.where((raw > 0) & (raw < 65535), raw / self.units, 0.0)
        pts, _ = backproject_depth(depth, self.cams.K_depth)
        self.points.setdefault(seq, []).append(transform_points(T, pts))

    def end_sequence(self, seq):
        n = self.number(seq)
        pc = self.tmp / self.cfg.scene / "pc"
        pc.mkdir(parents=True, exist_ok=True)
        (pc / f"{n:02d}.pose").write_text("".join(self.lines.pop(seq)))
        fused, _ = voxel_downsample(np.concatenate(self.points.pop(seq)), self.PLY_VOXEL_M)
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(fused))
        if not o3d.io.write_point_cloud(str(pc / f"{n:02d}.ply"), cloud, write_ascii=False):
            raise WriteError(f"{pc / f'{n:02d}.ply'}: open3d could not write the points")

    def truth(self, seq):
        return f"scene_{self.number(seq):02d}", {
            "T_mesh_world": self.T_room_world[seq].tolist(),
            "split": {n: w for w, ns in load_rgbdscenes_manifest()["splits"].items()
                      for n in ns}[self.number(seq)]}

    def finish(self, order, n_train):
        return [self.cfg.scene]


class Folder(SevenScenes):
    """The 7-Scenes file names in sequence folders, described by a scene.toml that holds
    the scene's own cameras (the folder source, p2data.datasets.folder)."""

    def finish(self, order, n_train):
        c = self.cams

        def cam(K, hw):
            return {"width": int(hw[1]), "height": int(hw[0]), "fx": float(K[0, 0]),
                    "fy": float(K[1, 1]), "cx": float(K[0, 2]), "cy": float(K[1, 2])}

        doc = {
            "sequences": list(order),
            "T_color_depth": [[float(x) for x in r] for r in c.T_color_depth],
            "splits": {"train": list(order[:n_train]), "test": list(order[n_train:])},
            "files": {"color": "frame-{index:06d}.color.png",
                      "depth": "frame-{index:06d}.depth.png",
                      "pose": "frame-{index:06d}.pose.txt"},
            "depth": {"scale": 1000.0, "invalid": [0, 65535]},
            "color_camera": cam(c.K_color, c.color_hw),
            "depth_camera": cam(c.K_depth, c.depth_hw),
            "pose": {"convention": "camera_to_world", "camera": "depth"},
        }
        (self.tmp / self.cfg.scene / "scene.toml").write_text(format_toml(
            doc, "p2data synth: a synthetic capture (synth.json holds its truth)"))
        return [self.cfg.scene]


def writer(tmp: Path, cfg: SynthConfig, cams: CameraPair) -> Writer:
    """The writer of ``cfg.layout``."""
    if cfg.layout == "folder":
        return Folder(tmp, cfg, cams)
    if cfg.layout == "rgbdscenes":
        return RgbdScenes(tmp, cfg, cams)
    if cfg.layout == "7scenes":
        return SevenScenes(tmp, cfg, cams)
    if cfg.layout == "12scenes":
        return TwelveScenes(tmp, cfg, cams)
    return ScanNet(tmp, cfg, cams, sens=cfg.layout == "scannet-sens")


def pack_7scenes_zip(scene_dir: Path, out_zip: Path,
                     outer_compression: int = zipfile.ZIP_STORED) -> Path:
    """Pack a scene folder the way Microsoft ships it: scene.zip holding scene/seq-XX.zip.

    Inner archives are deflated; the outer archive stores them with ``outer_compression``.
    """
    scene = scene_dir.name
    tmp = out_zip.parent / f".{scene}-inner"
    tmp.mkdir(parents=True, exist_ok=True)
    with zipfile.ZipFile(out_zip, "w", compression=outer_compression) as outer:
        for seq in sorted(p for p in scene_dir.iterdir() if p.is_dir()):
            inner_path = tmp / f"{seq.name}.zip"
            with zipfile.ZipFile(inner_path, "w", compression=zipfile.ZIP_DEFLATED) as inner:
                for f in sorted(seq.iterdir()):
                    inner.write(f, f"{seq.name}/{f.name}")
            outer.write(inner_path, f"{scene}/{seq.name}.zip")
        for f in sorted(p for p in scene_dir.iterdir() if p.is_file()):
            outer.write(f, f"{scene}/{f.name}")
    shutil.rmtree(tmp)
    return out_zip
