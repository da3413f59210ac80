"""Reader of Microsoft 7-Scenes (and anything in its layout, e.g. `p2data synth` output).

Layout: ``<root>/<scene>/seq-XX/frame-XXXXXX.{color.png,depth.png,pose.txt}`` plus
``TrainSplit.txt`` / ``TestSplit.txt``, or the original ``<root>/<scene>.zip``.

Facts this reader relies on (data_manifests/7scenes.json has the numbers and sources):
- depth is uint16 millimetres, and both 0 and 65535 mean "no measurement";
- the pose file is the DEPTH camera's camera-to-world 4x4, with a rotation that is only
  approximately orthonormal;
- colour and depth are NOT registered: the colour camera has its own intrinsics and sits
  about 2.5 cm beside the depth camera.
"""

from __future__ import annotations

import hashlib
import json
import logging
from pathlib import Path

import cv2
import numpy as np

from p2data.datasets.base import SYNTH_INFO, Frame, Scene, Split
from p2data.datasets.facts import (
    Calibration,
    DatasetManifest,
    SceneInfo,
    load_manifest,
    sequence_name,
    sequence_number,
)
from p2data.datasets.files import FolderFiles, SceneFiles, ZipFiles, parse_frame_name
from p2data.datasets.images import decode_png
from p2data.errors import DatasetError
from p2data.geometry import kernels
from p2data.geometry.transforms import (
    compose,
    determinant,
    invert_rigid,
    orthonormalize_rotation,
    rotation_deviation,
)

log = logging.getLogger(__name__)

__all__ = ["Frame", "SevenScenesScene", "open_scene"]

SPLIT_FILES = {"train": "TrainSplit.txt", "test": "TestSplit.txt"}
FRAME_KINDS = ("color.png", "depth.png", "pose.txt")
_UNREAD = object()


def parse_pose(data: bytes, path: str, max_rotation_deviation: float) -> np.ndarray:
    """Parse a 7-Scenes pose file into a rigid camera-to-world 4x4.

    Tabs, spaces, trailing separators and CRLF are accepted. The rotation is projected onto
    the nearest rotation (its polar factor) when it deviates by at most ``max_rotation_deviation``
    (max |R^T R - I|); larger deviations, non-finite values or a bad bottom row are errors.
    """
    try:
        values = [float(x) for x in data.decode("ascii").split()]
    except (UnicodeDecodeError, ValueError):
        raise DatasetError(
            path, "invalid_pose", "pose file is not 16 numbers", "restore it from the download"
        ) from None
    if len(values) != 16:
        raise DatasetError(
            path, "invalid_pose", f"pose file holds {len(values)} numbers, expected 16 (4x4)"
        )
    T = np.array(values, dtype=np.float64).reshape(4, 4)
    if not np.all(np.isfinite(T)):
        raise DatasetError(
            path, "invalid_pose", "pose has non-finite values (NaN/inf)", "drop this frame"
        )
    if np.abs(T[3] - [0, 0, 0, 1]).max() > 1e-6:
        raise DatasetError(path, "invalid_pose", f"pose bottom row is {T[3].tolist()}, not 0 0 0 1")
    dev = rotation_deviation(T[:3, :3])
    if dev > max_rotation_deviation or not determinant(T[:3, :3]) > 0:
        raise DatasetError(
            path,
            "invalid_pose",
            f"rotation is not orthonormal: max|R^T R - I| = {dev:.3g} "
            f"(limit {max_rotation_deviation:g}), det = {determinant(T[:3, :3]):.4g}",
            "drop this frame",
        )
    T[:3, :3] = orthonormalize_rotation(T[:3, :3])
    T[3] = [0.0, 0.0, 0.0, 1.0]
    return T


def format_pose(T_world_camera: np.ndarray) -> bytes:
    """A 4x4 camera-to-world matrix as a pose file of the download writes it (tabs, a
    trailing tab, CRLF): what :func:`parse_pose` reads."""
    return "".join("".join(f"{x:.9e}\t" for x in row) + "\r\n"
                   for row in np.asarray(T_world_camera)).encode()


def format_split(sequences: list[str]) -> bytes:
    """``seq-NN`` names as a split file lists them (``sequenceN`` lines, CRLF): what
    :func:`parse_split` reads."""
    return "".join(f"sequence{sequence_number(n)}\r\n" for n in sequences).encode()


def parse_split(data: bytes, path: str) -> list[str]:
    """``sequenceN`` lines (CRLF tolerated, blank lines ignored) -> ``seq-NN`` names."""
    out = []
    for line in data.decode("ascii", errors="replace").splitlines():
        line = line.strip()
        if not line:
            continue
        if not line.lower().startswith("sequence") or not line[8:].isdigit():
            raise DatasetError(path, "bad_split_file", f"line {line!r} is not 'sequenceN'")
        out.append(sequence_name(int(line[8:])))
    return out


def find_scenes(root: Path) -> list[str]:
    """Scene names under ``root``: folders holding a split file, and ``*.zip`` archives."""
    if not root.is_dir():
        raise DatasetError(
            root, "missing_root", "dataset root does not exist",
            "pass --root, set P2DATA_7SCENES_ROOT, or make one with `p2data synth`",
        )
    names = set()
    for p in root.iterdir():
        if p.is_dir() and any((p / n).exists() for n in ("TrainSplit.txt", "TestSplit.txt")):
            names.add(p.name)
        elif p.is_file() and p.suffix == ".zip":
            names.add(p.stem)
    return sorted(names)


def open_scene(
    root: str | Path,
    scene: str,
    calibration: str = "registered",
    manifest: DatasetManifest | None = None,
) -> SevenScenesScene:
    """Open ``scene`` under ``root`` from ``<root>/<scene>/`` or else ``<root>/<scene>.zip``.

    Raises:
        DatasetError: the scene is in neither form (the message says where it looked).
        ValueError: unknown calibration name.
    """
    manifest = manifest or load_manifest()
    root = Path(root)
    folder, archive = root / scene, root / f"{scene}.zip"
    if folder.is_dir():
        source: SceneFiles = FolderFiles(folder)
    elif archive.exists():
        source = ZipFiles(archive, scene)
        source.outer  # noqa: B018 - open now, so "not a zip" is reported here, naming the file
    else:
        if not root.is_dir():
            raise DatasetError(
                root, "missing_root", "dataset root does not exist",
                "pass --root, set P2DATA_7SCENES_ROOT, or make one with `p2data synth`",
            )
        present = sorted(
            p.name.removesuffix(".zip") for p in root.iterdir()
            if p.is_dir() or p.suffix == ".zip"
        )
        known = "" if scene in manifest.scenes else (
            f"unknown scene name {scene!r}; 7-Scenes scenes are {', '.join(manifest.scenes)}; "
        )
        raise DatasetError(
            root, "missing_scene",
            f"{known}no {scene}/ folder or {scene}.zip here "
            f"(found: {', '.join(present) or 'nothing'})",
            "check --scene and --root, or make a scene with `p2data synth`",
        )
    return SevenScenesScene(source, scene, manifest.calibration(calibration), manifest)


class SevenScenesScene(Scene):
    """One scene of 7-Scenes layout, read from a folder or a zip.

    Args:
        source: where the bytes come from (see :func:`open_scene`).
        scene: scene name.
        calibration: how depth and colour cameras relate.
        manifest: dataset facts (frame counts, size, limits).
    """

    def __init__(
        self,
        source: SceneFiles,
        scene: str,
        calibration: Calibration,
        manifest: DatasetManifest,
    ) -> None:
        self.source = source
        self.dataset = "7scenes"
        self.scene = scene
        self.calibration = calibration
        self.manifest = manifest
        self.width, self.height = manifest.width, manifest.height
        self._splits: dict[str, list[str]] = {}
        self._synth_info: dict | None | object = _UNREAD

    @property
    def info(self) -> SceneInfo | None:
        """Manifest entry when this is a known 7-Scenes scene."""
        return self.manifest.scenes.get(self.scene)


    def known_scene(self) -> bool:
        return self.info is not None and self.synth_info() is None

    def expected_split(self, which: str) -> list[str] | None:
        return list(getattr(self.info, which)) if self.known_scene() else None

    def describe(self) -> str:
        return self.source.describe()

    def sequence_path(self, sequence: str) -> str:
        return self.source.path_of(sequence, "")

    def has_sequence(self, sequence: str) -> bool:
        return self.source.has_sequence(sequence)

    def calibration_dict(self) -> dict:
        return self.calibration.to_dict()

    def split_digest(self) -> bytes:
        out = b""
        for name in SPLIT_FILES.values():
            try:
                out += self.source.read("", name)
            except DatasetError:
                pass
        return out

    def synth_info(self) -> dict | None:
        """The generator's record when this scene was made by `p2data synth` (read once)."""
        if self._synth_info is _UNREAD:
            try:
                self._synth_info = json.loads(self.source.read("", SYNTH_INFO))
            except DatasetError:
                self._synth_info = None
        return self._synth_info

    def split(self, which: Split) -> list[str]:
        """Sequence names of a split, in split-file order (``all``: train then test)."""
        if which == "all":
            return self.split("train") + self.split("test")
        self.check_split(which)
        if which not in self._splits:
            name = SPLIT_FILES[which]
            path = self.source.path_of("", name)
            try:
                data = self.source.read("", name)
            except DatasetError as e:
                raise DatasetError(
                    path, "missing_split_file", "split file is missing",
                    "restore it from the original download; splits are never guessed "
                    "from folder names",
                ) from e
            self._splits[which] = parse_split(data, path)
        return list(self._splits[which])

    def split_of(self, sequence: str) -> str:
        """``train`` or ``test`` for a sequence listed in the split files."""
        for which in ("train", "test"):
            if sequence in self.split(which):
                return which
        raise ValueError(f"{sequence} is in neither split file of {self.source.describe()}")

    def expected_frames(self, sequence: str) -> int | None:
        """Frames a sequence should have: generator record, else manifest, else unknown."""
        synth = self.synth_info()
        if synth is not None:
            return int(synth["frames_per_sequence"])
        return self.info.frames_per_sequence if self.info else None

    def frame_indices(self, sequence: str) -> list[int]:
        """Indices of frames with at least one file present, ascending."""
        found = {parse_frame_name(n)[0] for n in self.source.sequence_files(sequence)}
        return sorted(found)

    def frame_files(self, sequence: str) -> dict[int, set[str]]:
        """For each frame index present, the kinds of files found."""
        out: dict[int, set[str]] = {}
        for n in self.source.sequence_files(sequence):
            idx, kind = parse_frame_name(n)
            out.setdefault(idx, set()).add(kind)
        return out

    def incomplete_frames(self, sequence: str) -> dict[int, list[str]]:
        return {i: [self.frame_path(sequence, i, k) for k in FRAME_KINDS if k not in kinds]
                for i, kinds in self.frame_files(sequence).items()
                if any(k not in kinds for k in FRAME_KINDS)}

    def frame_path(self, sequence: str, index: int, kind: str) -> str:
        return self.source.path_of(sequence, f"frame-{index:06d}.{kind}")

    def source_digest(self, sequence: str, index: int) -> str:
        """The frame's ``source_sha256`` from its files' bytes, without decoding them."""
        name = f"frame-{index:06d}"
        return hashlib.sha256(b"".join(self.source.read(sequence, f"{name}.{kind}") for kind
                                       in ("pose.txt", "depth.png", "color.png"))).hexdigest()

    def read_frame(self, sequence: str, index: int) -> Frame:
        """Read, check and calibrate one frame.

        Raises:
            DatasetError: a file is missing, corrupt, the wrong size, the depth has no valid
                pixel, or the pose is not a finite near-rigid matrix.
        """
        name = f"frame-{index:06d}"
        pose_path = self.source.path_of(sequence, f"{name}.pose.txt")
        pose_bytes = self.source.read(sequence, f"{name}.pose.txt")
        T_world_depth = parse_pose(pose_bytes, pose_path, self.manifest.max_rotation_deviation)
        depth_path = self.source.path_of(sequence, f"{name}.depth.png")
        depth_bytes = self.source.read(sequence, f"{name}.depth.png")
        raw = decode_png(depth_bytes, depth_path, cv2.IMREAD_UNCHANGED)
        if raw.dtype != np.uint16 or raw.ndim != 2:
            raise DatasetError(
                depth_path, "bad_depth_format",
                f"depth must be a 16-bit single-channel PNG, got {raw.dtype} with shape "
                f"{raw.shape}", "re-download the frame",
            )
        self._check_size(raw.shape, depth_path)
        if kernels.enabled():  # one pass instead of five (1 ms a frame)
            depth_m, n_valid = kernels.depth_metres(raw, 65535, 1000.0)
        else:
            valid = (raw != 0) & (raw != 65535)
            n_valid = int(valid.any())
            depth_m = np.where(valid, raw.astype(np.float32) / 1000.0, np.float32(0.0))
        if not n_valid:
            raise DatasetError(
                depth_path, "all_invalid_depth", "depth has no valid pixel (all 0 or 65535)",
                "drop this frame",
            )

        color_path = self.source.path_of(sequence, f"{name}.color.png")
        color_bytes = self.source.read(sequence, f"{name}.color.png")
        bgr = decode_png(color_bytes, color_path, cv2.IMREAD_COLOR)
        self._check_size(bgr.shape, color_path)
        color = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)

        cal = self.calibration
        return Frame(
            scene=self.scene,
            sequence=sequence,
            frame_index=index,
            color=color,
            depth_m=depth_m,
            K_depth=cal.K_depth.copy(),
            K_color=cal.K_color.copy(),
            T_world_depth=T_world_depth,
            T_world_color=compose(T_world_depth, invert_rigid(cal.T_color_depth)),
            T_color_depth=cal.T_color_depth.copy(),
            calibration=cal.name,
            registered=cal.registered,
            source_sha256=hashlib.sha256(pose_bytes + depth_bytes + color_bytes).hexdigest(),
            image_name=f"{sequence}/{name}.color.png", color_encoded=color_bytes,
        )

    def _check_size(self, shape: tuple[int, ...], path: str) -> None:
        if shape[:2] != (self.height, self.width):
            raise DatasetError(
                path, "wrong_image_size",
                f"image is {shape[1]}x{shape[0]}, expected {self.width}x{self.height}",
                "7-Scenes frames are 640x480; re-download or drop this frame",
            )

