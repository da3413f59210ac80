"""The shard format: the ONLY place that names HDF5 keys, dtypes, shapes, units and version.

A shard holds the fragments of part of a sequence, the (image, fragment) pairs built on
them and the pixel-to-point correspondences of each pair. docs/format.md describes the same
layout for someone who only has h5py; a test checks that it lists every field here.

Conventions: pixel (u, v) = (column, row) with the centre of pixel (col, row) at (col, row);
poses are 4x4 float64 camera-to-world; points in metres; depth float32 metres, 0 = invalid.
"""

from __future__ import annotations

import glob
import hashlib
import json
import re
import shutil
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import h5py
import numpy as np

from p2data import build_manifest

FORMAT = "p2data.shard"
#: The version written. Readers read every version in READS: a major version changes how
#: data is stored; minor versions only add fields (fields newer than a file read as their
#: default).
FORMAT_VERSION = 2
FORMAT_MINOR = 0
READS = (1, 2)


@dataclass(frozen=True)
class Field:
    """One dataset of the shard.

    Attributes:
        name: HDF5 path.
        dtype: numpy dtype (``str`` for variable-length UTF-8 strings).
        shape: symbolic shape; first entry is the row count symbol.
        unit: physical unit or meaning of the values.
        doc: one line of description.
        since: the (major, minor) version that added the field (older shards lack it).
        until: the last major version that holds it (None: still written).
    """

    name: str
    dtype: str
    shape: tuple[str, ...]
    unit: str
    doc: str
    since: tuple[int, int] = (1, 0)
    until: int | None = None

    def in_version(self, major: int, minor: int) -> bool:
        return self.since <= (major, minor) and (self.until is None or major <= self.until)


@dataclass(frozen=True)
class Attr:
    """One root attribute of the shard (``since``: the version that added it)."""

    name: str
    kind: str
    doc: str
    since: tuple[int, int] = (1, 0)


# Row-count symbols: P points, F fragments, N pairs, M correspondences.
FIELDS: tuple[Field, ...] = (
    Field("fragments/points", "float32", ("P", "3"), "m",
          "fragment points in the fragment frame (first fused depth camera), fragments "
          "concatenated"),
    Field("fragments/colors", "uint8", ("P", "3"), "RGB",
          "mean colour of each point over the chunk frames that see it (0 if none)"),
    Field("fragments/offsets", "int64", ("F+1",), "row",
          "fragment f owns points[offsets[f]:offsets[f+1]]"),
    Field("fragments/T_world_fragment", "float64", ("F", "4", "4"), "m",
          "fragment-to-world pose (= T_world_depth of the first fused frame)"),
    Field("fragments/source_frames", "int32", ("F", "2"), "frame index",
          "first and last frame fused, inclusive"),
    Field("fragments/sequence", "str", ("F",), "name",
          "sequence the fragment was fused from (differs from the shard's in cross-sequence "
          "pairs)"),
    Field("pairs/frame", "int32", ("N",), "frame index",
          "frame of the shard's sequence the image comes from"),
    Field("pairs/fragment", "int32", ("N",), "row", "row in fragments/ of the paired fragment"),
    Field("pairs/K", "float64", ("N", "3", "3"), "px", "colour camera intrinsics"),
    Field("pairs/T_world_camera", "float64", ("N", "4", "4"), "m",
          "colour camera-to-world pose"),
    Field("pairs/image", "uint8", ("N", "H", "W", "3"), "RGB", "colour image, lossless "
          "(version 1 only)", until=1),
    Field("pairs/depth", "float32", ("N", "H", "W"), "m",
          "depth registered into the colour camera (z-depth), 0 = invalid (version 1 only)",
          until=1),
    Field("pairs/image_bytes", "uint8", ("B",), "bytes",
          "the colour images' encoded files, concatenated: the source's own PNG/JPEG bytes "
          "when it stores the image as it is, else lossless PNG (since 2.0)", since=(2, 0)),
    Field("pairs/image_offsets", "int64", ("N+1",), "byte",
          "pair n's image is image_bytes[image_offsets[n]:image_offsets[n+1]] (since 2.0)",
          since=(2, 0)),
    Field("pairs/depth_units", "uint16", ("N", "H", "W"), "1/depth_units_per_m m",
          "depth registered into the colour camera (z-depth) in the source's depth units "
          "(attribute depth_units_per_m), 0 = invalid (since 2.0)", since=(2, 0)),
    Field("pairs/overlap", "float32", ("N",), "fraction",
          "labelled points / fragment points"),
    Field("pairs/image_name", "str", ("N",), "path",
          "the colour image's file inside the scene, e.g. seq-01/frame-000123.color.png or "
          "rgb/1305031102.175304.png", since=(1, 1)),
    Field("pairs/timestamp", "float64", ("N",), "s",
          "capture time of the colour image (NaN: the source has no timestamps)",
          since=(1, 1)),
    Field("pairs/corr_offsets", "int64", ("N+1",), "row",
          "pair n owns corr rows corr_offsets[n]:corr_offsets[n+1]"),
    Field("corr/pixel", "float32", ("M", "2"), "px", "sub-pixel (u, v) of the point in the image"),
    Field("corr/point", "int32", ("M",), "row",
          "index of the point within its pair's fragment (local, 0-based)"),
    Field("corr/depth_residual", "float32", ("M",), "m",
          "point z in the colour camera minus registered depth at its pixel"),
)

ATTRS: tuple[Attr, ...] = (
    Attr("format", "str", f'always "{FORMAT}"'),
    Attr("format_version", "int", f"layout version, {FORMAT_VERSION} here"),
    Attr("format_minor", "int", f"minor version, {FORMAT_MINOR} here (absent: 0); minor "
         "versions only add fields", since=(1, 1)),
    Attr("depth_units_per_m", "float", "pairs/depth_units / this = metres: 1000 (millimetres) "
         "for 7-Scenes, 12-Scenes and ScanNet, 5000 for TUM RGB-D (since 2.0)", since=(2, 0)),
    Attr("dataset", "str", 'source dataset, e.g. "7scenes"'),
    Attr("scene", "str", "scene name"),
    Attr("sequence", "str", "sequence of the images, e.g. seq-01"),
    Attr("split", "str", "train or test"),
    Attr("part", "int", "index of this shard within its sequence (0-based)"),
    Attr("frame_range", "int[2]", "first and last+1 frame index covered by this shard"),
    Attr("config", "json", "the resolved build config that made the shard"),
    Attr("seed", "int", "seed of the build"),
    Attr("created_with", "str", 'package and version, e.g. "p2data 0.1.0"'),
    Attr("safe_radius_px", "float", "R_I of the P2-Net loss, pixels"),
    Attr("safe_radius_m", "float", "R_P of the P2-Net loss, metres"),
    Attr("calibration", "json", "intrinsics and depth-to-colour extrinsics used"),
    Attr("dropped", "json", "items left out while building this shard, with reasons"),
    Attr("input_digest", "str", "sha256 over the input files read for this shard"),
)

FIELD_BY_NAME = {f.name: f for f in FIELDS}
#: The fields a shard of the current version holds.
WRITTEN = tuple(f for f in FIELDS if f.in_version(FORMAT_VERSION, FORMAT_MINOR))


def encode_png(image: np.ndarray) -> bytes:
    """(H, W, 3) uint8 RGB -> lossless PNG bytes (fast compression level)."""
    image = np.asarray(image, np.uint8)
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"image must have shape (H, W, 3), got {image.shape}")
    ok, buf = cv2.imencode(".png", image[..., ::-1], [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok:
        raise ValueError("OpenCV could not encode the image as PNG")
    return buf.tobytes()


def decode_image(data: np.ndarray, label: str) -> np.ndarray:
    """Encoded PNG/JPEG bytes of a shard -> (H, W, 3) uint8 RGB."""
    bgr = cv2.imdecode(np.asarray(data, np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError(f"{label}: the stored image cannot be decoded")
    return np.ascontiguousarray(bgr[..., ::-1])


def depth_to_units(depth_m: np.ndarray, units_per_m: float) -> np.ndarray:
    """(H, W) float metres -> uint16 units (rounded; 0 and out-of-range stay invalid)."""
    u = np.rint(np.asarray(depth_m, np.float64) * units_per_m)
    return np.where((u > 0) & (u <= 65535), u, 0).astype(np.uint16)
_JSON_ATTRS = {a.name for a in ATTRS if a.kind == "json"}
_STR = h5py.string_dtype("utf-8")


def _dtype(f: Field):
    return _STR if f.dtype == "str" else np.dtype(f.dtype)


def _tail_shape(f: Field, image_hw: tuple[int, int]) -> tuple[int, ...]:
    sizes = {"H": image_hw[0], "W": image_hw[1]}
    return tuple(int(sizes.get(s, s)) for s in f.shape[1:])


class ShardWriter:
    """Append fragments and pairs to a new shard, then ``close()``.

    Datasets are chunked, compressed (lzf + shuffle) and checksummed (fletcher32), so a
    flipped byte in stored data is reported on read. Nothing is held in memory beyond the
    current item: peak memory does not grow with the shard.

    Args:
        path: file to create (the caller renames it into place when complete).
        attrs: root attributes (see :data:`ATTRS`); ``format`` and ``format_version`` are set
            here.
        image_hw: (H, W) of the images.
    """

    def __init__(self, path: Path, attrs: dict, image_hw: tuple[int, int]) -> None:
        self.path = Path(path)
        self.image_hw = image_hw
        self.depth_units_per_m = float(attrs.get("depth_units_per_m", 1000.0))
        if not self.depth_units_per_m > 0:
            raise ValueError(f"depth_units_per_m must be > 0, got {self.depth_units_per_m}")
        self.f = h5py.File(self.path, "w", track_order=True)
        self.f.attrs["format"] = FORMAT
        self.f.attrs["format_version"] = FORMAT_VERSION
        self.f.attrs["format_minor"] = FORMAT_MINOR
        for k, v in {**attrs, "depth_units_per_m": self.depth_units_per_m}.items():
            self.set_attr(k, v)
        for fld in WRITTEN:
            tail = _tail_shape(fld, image_hw)
            rows = 1 if fld.shape[0].endswith("+1") else 0
            if fld.name == "pairs/depth_units":
                chunks = (1, *tail)
            else:
                chunks = (max(1, 65536 // max(1, int(np.prod(tail)))), *tail)
            # Variable-length strings cannot be filtered; encoded images are compressed
            # already (checksummed only); everything else is compressed and checksummed.
            # lzf (built into h5py) compresses depth twice as fast as gzip -1 at 25 % more
            # bytes: writing is a large part of a build's cost.
            filters = {} if fld.dtype == "str" else {"fletcher32": True} \
                if fld.name == "pairs/image_bytes" else {
                    "compression": "lzf", "shuffle": True, "fletcher32": True}
            self.f.create_dataset(
                fld.name, shape=(rows, *tail), maxshape=(None, *tail), dtype=_dtype(fld),
                chunks=chunks, track_times=False, **filters,
            )
        self.n_fragments = 0
        self.n_points = 0
        self.n_pairs = 0
        self.n_corr = 0
        self.n_image_bytes = 0
        self._buffers: dict[str, list[np.ndarray]] = {f.name: [] for f in WRITTEN}
        self._buffered: dict[str, int] = {f.name: 0 for f in WRITTEN}

    #: Written at once (one depth map per chunk); everything else is buffered, so that
    #: chunks are compressed once instead of being rewritten on every small append
    #: (measured: 15 ms per pair for the one-row datasets alone).
    _DIRECT = ("pairs/depth_units",)
    _FLUSH_ROWS = 1 << 18

    def _append(self, name: str, values: np.ndarray) -> None:
        if name in self._DIRECT:
            self._write(name, values)
            return
        self._buffers[name].append(values)
        self._buffered[name] += len(values)
        if self._buffered[name] >= self._FLUSH_ROWS:
            self._flush(name)

    def _flush(self, name: str) -> None:
        if self._buffers[name]:
            self._write(name, np.concatenate(self._buffers[name]))
            self._buffers[name], self._buffered[name] = [], 0

    def _write(self, name: str, values: np.ndarray) -> None:
        ds = self.f[name]
        n = ds.shape[0]
        ds.resize(n + len(values), axis=0)
        ds[n:] = values

    def add_fragment(self, points: np.ndarray, colors: np.ndarray, T_world_fragment: np.ndarray,
                     source_frames: tuple[int, int], sequence: str) -> int:
        """Append one fragment; returns its row."""
        points = np.asarray(points, np.float32).reshape(-1, 3)
        colors = np.asarray(colors, np.uint8).reshape(-1, 3)
        if len(points) != len(colors):
            raise ValueError(f"points ({len(points)}) and colors ({len(colors)}) differ in length")
        self._append("fragments/points", points)
        self._append("fragments/colors", colors)
        self.n_points += len(points)
        self._append("fragments/offsets", np.array([self.n_points], np.int64))
        self._append("fragments/T_world_fragment", np.asarray(T_world_fragment, np.float64)[None])
        self._append("fragments/source_frames", np.array([source_frames], np.int32))
        self._append("fragments/sequence", np.array([sequence], dtype=object))
        self.n_fragments += 1
        return self.n_fragments - 1

    def add_pair(self, frame: int, fragment: int, K: np.ndarray, T_world_camera: np.ndarray,
                 image: np.ndarray, depth: np.ndarray, overlap: float, pixel: np.ndarray,
                 point: np.ndarray, depth_residual: np.ndarray, image_name: str = "",
                 timestamp_s: float = float("nan"), image_encoded: bytes | None = None,
                 depth_units: np.ndarray | None = None) -> int:
        """Append one pair with its correspondences; returns its row.

        Args:
            image: (H, W, 3) uint8 RGB; stored as ``image_encoded`` (the source's PNG/JPEG
                bytes, which must decode to ``image``) when given, else as lossless PNG.
            depth: (H, W) float32 metres, 0 = invalid; stored in ``depth_units_per_m`` units
                (depths beyond the uint16 range are stored as invalid).
            depth_units: ``depth_to_units(depth, depth_units_per_m)`` when the caller has it
                (then ``depth`` is not used).
        """
        if not 0 <= fragment < self.n_fragments:
            raise ValueError(f"fragment {fragment} not written yet (have {self.n_fragments})")
        m = len(point)
        if pixel.shape != (m, 2) or depth_residual.shape != (m,):
            raise ValueError(f"pixel {pixel.shape} / depth_residual {depth_residual.shape} do "
                             f"not match point ({m},)")
        self._append("pairs/frame", np.array([frame], np.int32))
        self._append("pairs/fragment", np.array([fragment], np.int32))
        self._append("pairs/K", np.asarray(K, np.float64)[None])
        self._append("pairs/T_world_camera", np.asarray(T_world_camera, np.float64)[None])
        enc = image_encoded if image_encoded is not None else encode_png(image)
        self._append("pairs/image_bytes", np.frombuffer(enc, np.uint8))
        self.n_image_bytes += len(enc)
        self._append("pairs/image_offsets", np.array([self.n_image_bytes], np.int64))
        if depth_units is None:
            depth_units = depth_to_units(depth, self.depth_units_per_m)
        self._append("pairs/depth_units", np.asarray(depth_units, np.uint16)[None])
        self._append("pairs/overlap", np.array([overlap], np.float32))
        self._append("pairs/image_name", np.array([image_name], dtype=object))
        self._append("pairs/timestamp", np.array([timestamp_s], np.float64))
        self._append("corr/pixel", np.asarray(pixel, np.float32))
        self._append("corr/point", np.asarray(point, np.int32))
        self._append("corr/depth_residual", np.asarray(depth_residual, np.float32))
        self.n_corr += m
        self._append("pairs/corr_offsets", np.array([self.n_corr], np.int64))
        self.n_pairs += 1
        return self.n_pairs - 1

    def set_attr(self, name: str, value) -> None:
        """Set a root attribute; the JSON ones (config, calibration, dropped) are encoded."""
        self.f.attrs[name] = json.dumps(value, sort_keys=True) if name in _JSON_ATTRS else value

    def close(self) -> None:
        """Write what is buffered and close the file."""
        if self.f.id.valid:
            for name in self._buffers:
                self._flush(name)
            self.f.close()


def read_attrs(f: h5py.File) -> dict:
    """Root attributes with JSON ones decoded."""
    out = {}
    for k, v in f.attrs.items():
        if isinstance(v, bytes):
            v = v.decode()
        if k in _JSON_ATTRS and isinstance(v, str):
            v = json.loads(v)
        elif isinstance(v, np.generic):
            v = v.item()
        elif isinstance(v, np.ndarray):
            v = v.tolist()
        out[k] = v
    return out


class FormatVersionError(ValueError):
    """The shard was written in a layout version this code does not read."""


@dataclass(frozen=True)
class PairData:
    """One pair read from a shard (see :data:`FIELDS` for meanings and units)."""

    frame: int
    fragment: int
    K: np.ndarray
    T_world_camera: np.ndarray
    image: np.ndarray
    depth: np.ndarray
    overlap: float
    pixel: np.ndarray
    point: np.ndarray
    depth_residual: np.ndarray
    points: np.ndarray
    colors: np.ndarray
    T_world_fragment: np.ndarray
    image_name: str = ""
    timestamp_s: float = float("nan")


class ShardReader:
    """Read a shard lazily: ``len(reader)`` pairs, ``reader[i]`` -> :class:`PairData`.

    The file is opened on first access (so a reader made before a DataLoader forks opens
    its own handle in each worker) and refused when its format or version differ.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._f: h5py.File | None = None
        self._attrs: dict | None = None

    def __getstate__(self) -> dict:
        return {"path": self.path}

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["path"])

    @property
    def file(self) -> h5py.File:
        if self._f is None:
            self._f = open_shard(self.path)
        return self._f

    @property
    def attrs(self) -> dict:
        """Root attributes, JSON decoded (read once per open file)."""
        if self._attrs is None:
            self._attrs = read_attrs(self.file)
        return self._attrs

    def __len__(self) -> int:
        return int(self.file["pairs/frame"].shape[0])

    def fragment_points(self, fragment: int) -> tuple[np.ndarray, np.ndarray]:
        """(points (P, 3) float32 in the fragment frame, colours (P, 3) uint8)."""
        off = self.file["fragments/offsets"]
        a, b = int(off[fragment]), int(off[fragment + 1])
        return self.file["fragments/points"][a:b], self.file["fragments/colors"][a:b]

    def correspondences(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """(pixel (M, 2) float32, point (M,) int32) of pair i, without reading its image."""
        co = self.file["pairs/corr_offsets"]
        a, b = int(co[i]), int(co[i + 1])
        return self.file["corr/pixel"][a:b], self.file["corr/point"][a:b]

    def __getitem__(self, i: int) -> PairData:
        f = self.file
        n = len(self)
        if not -n <= i < n:
            raise IndexError(f"pair {i} out of range for {self.path} ({n} pairs)")
        i %= n
        co = f["pairs/corr_offsets"]
        a, b = int(co[i]), int(co[i + 1])
        frag = int(f["pairs/fragment"][i])
        points, colors = self.fragment_points(frag)
        return PairData(
            frame=int(f["pairs/frame"][i]),
            fragment=frag,
            K=f["pairs/K"][i],
            T_world_camera=f["pairs/T_world_camera"][i],
            image=self.image(i),
            depth=self.depth(i),
            overlap=float(f["pairs/overlap"][i]),
            pixel=f["corr/pixel"][a:b],
            point=f["corr/point"][a:b],
            depth_residual=f["corr/depth_residual"][a:b],
            points=points,
            colors=colors,
            T_world_fragment=f["fragments/T_world_fragment"][frag],
            image_name=self.image_name(i),
            timestamp_s=float(f["pairs/timestamp"][i]) if "pairs/timestamp" in f else
            float("nan"),
        )

    @property
    def version(self) -> int:
        return int(self.attrs["format_version"])

    def image(self, i: int) -> np.ndarray:
        """(H, W, 3) uint8 RGB of pair i (decoded from its stored file in version 2)."""
        f = self.file
        if self.version == 1:
            return f["pairs/image"][i]
        off = f["pairs/image_offsets"]
        return decode_image(f["pairs/image_bytes"][int(off[i]):int(off[i + 1])],
                            f"{self.path} pair {i}")

    def image_bytes(self, i: int) -> bytes:
        """The stored encoded file of pair i's image (version 2; PNG of it in version 1)."""
        f = self.file
        if self.version == 1:
            return encode_png(f["pairs/image"][i])
        off = f["pairs/image_offsets"]
        return f["pairs/image_bytes"][int(off[i]):int(off[i + 1])].tobytes()

    def depth_units(self, i: int) -> tuple[np.ndarray, float]:
        """(depth (H, W) uint16, units per metre) of pair i as stored: the source's units
        in version 2 (0 = invalid); version 1's float metres rounded to millimetres."""
        if self.version == 1:
            return depth_to_units(self.file["pairs/depth"][i], 1000.0), 1000.0
        return self.file["pairs/depth_units"][i], float(self.attrs["depth_units_per_m"])

    def depth(self, i: int) -> np.ndarray:
        """(H, W) float32 metres of pair i's registered depth, 0 = invalid."""
        f = self.file
        if self.version == 1:
            return f["pairs/depth"][i]
        units = np.float32(self.attrs["depth_units_per_m"])
        return f["pairs/depth_units"][i].astype(np.float32) / units

    def image_name(self, i: int) -> str:
        """The colour image's name inside the scene ("" in shards older than minor 1)."""
        if "pairs/image_name" not in self.file:
            return ""
        v = self.file["pairs/image_name"][i]
        return v.decode() if isinstance(v, bytes) else str(v)

    def pair_table(self) -> dict[str, np.ndarray]:
        """Every pair's small fields at once, without images, depth or labels: ``frame``,
        ``fragment`` (N,) int; ``K`` (N, 3, 3); ``T_world_camera`` (N, 4, 4); ``overlap``
        (N,); ``correspondences`` (N,) int (labels per pair); ``image_name`` list of str;
        ``image_hw`` (H, W) of every image of the shard."""
        f = self.file
        n = len(self)
        names = [self.image_name(i) for i in range(n)] if "pairs/image_name" in f else \
            [""] * n
        hw = f["pairs/image"].shape[1:3] if self.version == 1 else \
            f["pairs/depth_units"].shape[1:3]
        return {"frame": f["pairs/frame"][()].astype(np.int64),
                "fragment": f["pairs/fragment"][()].astype(np.int64),
                "K": f["pairs/K"][()], "T_world_camera": f["pairs/T_world_camera"][()],
                "overlap": f["pairs/overlap"][()],
                "correspondences": np.diff(f["pairs/corr_offsets"][()]),
                "image_name": names, "image_hw": (int(hw[0]), int(hw[1]))}

    def fragment_table(self) -> dict[str, np.ndarray]:
        """Every fragment's small fields: ``sequence`` list of str, ``source_frames``
        (F, 2) int (first, last), ``points`` (F,) int (point counts), ``T_world_fragment``
        (F, 4, 4)."""
        f = self.file
        seqs = [s.decode() if isinstance(s, bytes) else str(s)
                for s in f["fragments/sequence"][()]]
        return {"sequence": seqs,
                "source_frames": f["fragments/source_frames"][()].astype(np.int64),
                "points": np.diff(f["fragments/offsets"][()]),
                "T_world_fragment": f["fragments/T_world_fragment"][()]}

    def labels(self, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(pixel (M, 2) float32 (u, v), point (M,) int32, depth_residual (M,) float32) of
        pair i, without reading its image."""
        co = self.file["pairs/corr_offsets"]
        a, b = int(co[i]), int(co[i + 1])
        f = self.file
        return f["corr/pixel"][a:b], f["corr/point"][a:b], f["corr/depth_residual"][a:b]

    def pair_camera(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """(K (3, 3), T_world_camera (4, 4)) of pair i, without reading its image."""
        return self.file["pairs/K"][i], self.file["pairs/T_world_camera"][i]

    def pair_fragment(self, i: int) -> int:
        """Index of pair i's fragment in this shard."""
        return int(self.file["pairs/fragment"][i])

    def image_ref(self, i: int) -> tuple[str, str, int]:
        """(scene, sequence, frame index) of pair i's colour image."""
        a = self.attrs
        return str(a["scene"]), str(a["sequence"]), int(self.file["pairs/frame"][i])

    def fragment_ref(self, fragment: int) -> tuple[str, str, int, int]:
        """(scene, sequence, first frame, last frame) of a fragment of this shard."""
        f = self.file
        seq = f["fragments/sequence"][fragment]
        first, last = (int(x) for x in f["fragments/source_frames"][fragment])
        return (str(self.attrs["scene"]), seq.decode() if isinstance(seq, bytes) else str(seq),
                first, last)

    def fragment_pose(self, fragment: int) -> np.ndarray:
        """T_world_fragment (4, 4) of a fragment."""
        return self.file["fragments/T_world_fragment"][fragment]

    def num_fragments(self) -> int:
        return int(self.file["fragments/offsets"].shape[0]) - 1

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f, self._attrs = None, None


class NotAShard(FormatVersionError):
    """A path given as a shard is something else (a manifest, not HDF5, truncated...)."""


_HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"
REBUILD = ("rebuild it with `p2data build-pairs ... --overwrite` (or re-run the same build: "
           "it rebuilds shards that do not validate and keeps the others)")


def open_shard(path: str | Path) -> h5py.File:
    """Open a shard for reading: the one place that does (reader, validator, inspect,
    the p2net Dataset).

    Raises:
        FileNotFoundError: nothing at ``path``.
        NotAShard: a folder, a build manifest, a file that is not HDF5, or a truncated one
            (the message names the file, says what it is and what to do).
        FormatVersionError: a shard of a version this p2data does not read.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such shard")
    if path.is_dir():
        raise NotAShard(f"{path}: is a folder, not a shard: pass its shards ({path}/*.h5)")
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise NotAShard(_diagnose(path, e)) from None
    try:
        check_format(f, path)
    except BaseException:
        f.close()
        raise
    return f


def resolve_shards(paths: list[str | Path]) -> list[Path]:
    """Shard files from files, folders (searched recursively), globs or a manifest.json:
    what every ``--shards`` option takes (training, evaluation, export).

    Raises:
        FileNotFoundError: a path matches nothing (the message names it).
    """
    out: list[Path] = []
    for p in map(str, paths):
        path = Path(p)
        if path.is_dir():
            found = sorted(path.rglob("*.h5"))
        elif path.name.endswith(".json") and path.is_file():
            found = build_manifest.shard_paths(path)
        elif path.is_file():
            found = [path]
        else:
            found = sorted(Path(x) for x in glob.glob(p, recursive=True))
        if not found:
            raise FileNotFoundError(f"{p}: no shards there (give .h5 files, folders, globs or "
                                    "a build manifest.json; make shards with p2data build-pairs)")
        out += found
    seen, unique = set(), []
    for p in out:
        if p.resolve() not in seen:
            seen.add(p.resolve())
            unique.append(p)
    return unique


def _diagnose(path: Path, err: OSError) -> str:
    with open(path, "rb") as fh:
        head = fh.read(4096)
    text = head.lstrip()
    if text[:1] in (b"{", b"["):
        try:
            doc = json.loads(path.read_text("utf-8"))
        except (ValueError, UnicodeDecodeError):
            doc = None
        if isinstance(doc, dict) and doc.get("format") == build_manifest.FORMAT:
            return (f"{path}: is a build manifest, not a shard: pass the shards it lists "
                    f"(<out>/<scene>/*.h5); p2net-train and p2net-eval --shards also take "
                    f"the manifest itself")
        return f"{path}: is a JSON file, not a shard: pass a .h5 shard of p2data build-pairs"
    if not head.startswith(_HDF5_SIGNATURE):
        kind = "a text file" if head and all(32 <= c < 127 or c in (9, 10, 13) for c in head) \
            else "empty" if not head else "not an HDF5 file"
        return (f"{path}: is {kind}, not a shard (HDF5 files start with {_HDF5_SIGNATURE!r}, "
                f"this one with {head[:8]!r}): pass a .h5 shard written by p2data build-pairs")
    m = re.search(r"eof = (\d+).*stored_eof = (\d+)", str(err))
    if m:
        return (f"{path}: is truncated ({int(m.group(1)):,} of {int(m.group(2)):,} bytes): the "
                f"build or the copy was interrupted; {REBUILD}")
    return f"{path}: cannot be read as HDF5 ({err}); {REBUILD}"


def check_format(f: h5py.File, path: str | Path) -> None:
    """Raise FormatVersionError unless ``f`` is a shard of this layout version."""
    fmt = f.attrs.get("format")
    fmt = fmt.decode() if isinstance(fmt, bytes) else fmt
    if fmt != FORMAT:
        raise FormatVersionError(f"{path}: not a p2data shard (format attribute is {fmt!r})")
    version = int(f.attrs.get("format_version", -1))
    if version not in READS:
        raise FormatVersionError(
            f"{path}: shard format_version {version}, this p2data reads versions "
            f"{', '.join(map(str, READS))}; rebuild the shard with `p2data build-pairs "
            "--overwrite` or use the p2data release that wrote it"
        )


def _rigid_ok(T: np.ndarray, tol: float = 1e-5) -> np.ndarray:
    R = T[:, :3, :3]
    dev = np.abs(np.swapaxes(R, 1, 2) @ R - np.eye(3)).reshape(len(T), -1).max(axis=1)
    bottom = np.abs(T[:, 3] - [0, 0, 0, 1]).max(axis=1)
    return np.isfinite(T).reshape(len(T), -1).all(1) & (dev < tol) & (bottom < tol) & (
        np.linalg.det(R) > 0)


def validate(path: str | Path, full: bool = True) -> list[str]:
    """Check a shard against this schema; returns the problems found (empty = valid).

    Checks attributes, presence, dtypes and shapes of every field, consistent row counts,
    monotone offsets, index bounds and rigid poses. With ``full`` every dataset is read
    completely, so HDF5's fletcher32 checksums catch flipped bytes in stored data.
    """
    problems: list[str] = []
    try:
        f = open_shard(path)
    except (FormatVersionError, FileNotFoundError) as e:
        return [str(e)]
    with f:
        version = (int(f.attrs["format_version"]), int(f.attrs.get("format_minor", 0)))
        for a in ATTRS:
            if a.since <= version and a.name not in f.attrs:
                problems.append(f"missing root attribute {a.name!r}")
        try:
            attrs = read_attrs(f)
        except (ValueError, UnicodeDecodeError) as e:
            problems.append(f"attributes cannot be decoded: {e}")
            attrs = {}
        sizes: dict[str, int] = {}
        arrays: dict[str, np.ndarray] = {}
        for fld in FIELDS:
            if not fld.in_version(*version):
                continue  # not a field of this shard's version
            if fld.name not in f:
                problems.append(f"missing dataset {fld.name}")
                continue
            ds = f[fld.name]
            want = _dtype(fld)
            if fld.dtype == "str":
                if h5py.check_string_dtype(ds.dtype) is None:
                    problems.append(f"{fld.name}: dtype {ds.dtype}, expected utf-8 string")
            elif ds.dtype != want:
                problems.append(f"{fld.name}: dtype {ds.dtype}, expected {want}")
            sym = fld.shape[0]
            n = ds.shape[0] - (1 if sym.endswith("+1") else 0)
            base = sym.removesuffix("+1")
            if base in sizes and sizes[base] != n:
                problems.append(f"{fld.name}: {ds.shape[0]} rows, inconsistent with {base} = "
                                f"{sizes[base]}")
            sizes.setdefault(base, n)
            tail = ds.shape[1:]
            if len(tail) != len(fld.shape) - 1 or any(
                    s.isdigit() and int(s) != t for s, t in zip(fld.shape[1:], tail, strict=False)):
                problems.append(f"{fld.name}: shape {ds.shape}, expected "
                                f"({', '.join(fld.shape)})")
                continue
            if full or fld.name not in ("pairs/image", "pairs/depth", "pairs/depth_units",
                                        "pairs/image_bytes"):
                try:
                    arrays[fld.name] = ds[()]
                except OSError as e:
                    problems.append(f"{fld.name}: stored data is corrupt ({e})")
            elif len(ds):
                try:
                    ds[0]
                except OSError as e:
                    problems.append(f"{fld.name}: stored data is corrupt ({e})")
        if problems:
            return problems
        if version[0] == 1:
            hw = f["pairs/image"].shape[1:3]
            if hw != f["pairs/depth"].shape[1:3]:
                problems.append("pairs/image and pairs/depth differ in image size")
        else:
            hw = f["pairs/depth_units"].shape[1:3]
            problems += _check_images(f, arrays, sizes, hw, full)
            u = attrs.get("depth_units_per_m")
            if not isinstance(u, float | int) or u <= 0:
                problems.append(f"depth_units_per_m must be a positive number, got {u!r}")
        problems += _check_indices(arrays, sizes, hw)
        sr = attrs.get("safe_radius_px")
        if not isinstance(sr, float | int) or sr <= 0:
            problems.append(f"safe_radius_px must be a positive number, got {sr!r}")
        sm = attrs.get("safe_radius_m")
        if not isinstance(sm, float | int) or sm <= 0:
            problems.append(f"safe_radius_m must be a positive number, got {sm!r}")
    return problems


def _check_images(f: h5py.File, a: dict[str, np.ndarray], sizes: dict[str, int],
                  hw: tuple[int, int], full: bool) -> list[str]:
    """Version 2: image offsets cover the bytes; with ``full`` every image decodes to the
    depth's size (the first one otherwise)."""
    off = a["pairs/image_offsets"]
    if len(off) == 0 or off[0] != 0 or off[-1] != sizes["B"] or np.any(np.diff(off) <= 0):
        return [f"pairs/image_offsets must rise strictly from 0 to {sizes['B']}"]
    data = a.get("pairs/image_bytes")
    for n in range(len(off) - 1 if full else min(1, len(off) - 1)):
        blob = data[off[n]:off[n + 1]] if data is not None else \
            f["pairs/image_bytes"][int(off[n]):int(off[n + 1])]
        try:
            shape = decode_image(blob, f"pair {n}").shape
        except ValueError as e:
            return [f"pairs/image_bytes: {e}"]
        if shape[:2] != tuple(hw):
            return [f"pairs/image_bytes: pair {n}'s image is {shape[1]}x{shape[0]}, its depth "
                    f"{hw[1]}x{hw[0]}"]
    return []


def _check_indices(a: dict[str, np.ndarray], sizes: dict[str, int],
                   image_hw: tuple[int, int]) -> list[str]:
    problems = []
    for name, total in (("fragments/offsets", sizes["P"]), ("pairs/corr_offsets", sizes["M"])):
        off = a[name]
        if len(off) == 0 or off[0] != 0 or off[-1] != total or np.any(np.diff(off) < 0):
            problems.append(f"{name} must rise monotonically from 0 to {total}")
    if problems:
        return problems
    frag = a["pairs/fragment"]
    if len(frag) and (frag.min() < 0 or frag.max() >= sizes["F"]):
        problems.append(f"pairs/fragment outside [0, {sizes['F']})")
        return problems
    sf = a["fragments/source_frames"]
    if len(sf) and np.any(sf[:, 1] < sf[:, 0]):
        problems.append("fragments/source_frames: last frame before first")
    for name in ("fragments/T_world_fragment", "pairs/T_world_camera"):
        bad = np.nonzero(~_rigid_ok(a[name]))[0]
        if len(bad):
            problems.append(f"{name}: rows {bad[:10].tolist()} are not rigid transforms")
    K = a["pairs/K"]
    if len(K) and not (np.all(K[:, 0, 0] > 0) and np.all(K[:, 1, 1] > 0)):
        problems.append("pairs/K: non-positive focal length")
    # Correspondences: local point index within the pair's fragment, pixel inside the image.
    co = a["pairs/corr_offsets"]
    counts = np.diff(co)
    n_pts = np.diff(a["fragments/offsets"])[frag] if len(frag) else np.zeros(0, np.int64)
    limit = np.repeat(n_pts, counts)
    pt = a["corr/point"]
    if len(pt) and (pt.min() < 0 or np.any(pt >= limit)):
        problems.append("corr/point: index outside its pair's fragment")
    pair_of = np.repeat(np.arange(len(counts)), counts)
    if len(pt):
        key = pair_of.astype(np.int64) * (int(limit.max()) + 1) + pt
        if len(np.unique(key)) != len(key):
            problems.append("corr/point: a point appears twice in one pair")
    px = a["corr/pixel"]
    if len(px):
        h, w = image_hw
        if not np.all(np.isfinite(px)) or px.min() < -0.5 or np.any(px[:, 0] >= w - 0.5) or \
                np.any(px[:, 1] >= h - 0.5):
            problems.append("corr/pixel: outside the image")
    ov = a["pairs/overlap"]
    if len(ov) and (np.any(ov < 0) or np.any(ov > 1)):
        problems.append("pairs/overlap outside [0, 1]")
    return problems


def write_version_1(src: str | Path, dst: str | Path) -> Path:
    """Copy a shard into the 1.1 layout (raw uint8 images, float32 metre depth), for tools
    that read only 1.x shards (and as the 1.x baseline of bench/build_pairs.py)."""
    r = ShardReader(src)
    if r.version == 1:
        r.close()
        shutil.copy(src, dst)
        return Path(dst)
    images = np.stack([r.image(i) for i in range(len(r))])
    depths = np.stack([r.depth(i) for i in range(len(r))])
    r.close()
    shutil.copy(src, dst)
    with h5py.File(dst, "a") as f:
        for k in ("pairs/image_bytes", "pairs/image_offsets", "pairs/depth_units"):
            del f[k]
        del f.attrs["depth_units_per_m"]
        for k, v in (("pairs/image", images), ("pairs/depth", depths)):
            f.create_dataset(k, data=v, chunks=(1, *v.shape[1:]), compression="lzf",
                             shuffle=True, fletcher32=True, track_times=False)
        f.attrs["format_version"] = 1
        f.attrs["format_minor"] = 1
    return Path(dst)


def iter_content(path: str | Path) -> Iterator[tuple[str, bytes]]:
    """(name, bytes) of every attribute and dataset, in sorted name order."""
    with open_shard(path) as f:
        for k in sorted(f.attrs):
            v = f.attrs[k]
            yield f"@{k}", (v.encode() if isinstance(v, str) else np.asarray(v).tobytes())
        names: list[str] = []
        f.visititems(lambda n, o: names.append(n) if isinstance(o, h5py.Dataset) else None)
        for n in sorted(names):
            ds = f[n]
            if h5py.check_string_dtype(ds.dtype) is not None:
                data = "\x00".join(x.decode() if isinstance(x, bytes) else x
                                   for x in ds[()]).encode()
            else:
                data = np.ascontiguousarray(ds[()]).tobytes()
            yield n, f"{ds.dtype}{ds.shape}".encode() + data


def content_hash(path: str | Path) -> str:
    """sha256 over all attributes and datasets (names, dtypes, shapes, values).

    Independent of HDF5's byte layout; shards store no timestamps, so two builds of the
    same inputs and config have the same content hash.
    """
    h = hashlib.sha256()
    for name, data in iter_content(path):
        h.update(name.encode() + b"\x00")
        h.update(hashlib.sha256(data).digest())
    return h.hexdigest()


def file_sha256(path: str | Path) -> str:
    """sha256 of the file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()
