"""The shard layout: every dataset and root attribute with its dtype, shape, unit and the
versions that hold it. The writer, the reader, the validator and a test of docs/format.md
are driven by these tables; nothing else names an HDF5 key."""

from __future__ import annotations

import re
from dataclasses import dataclass

import h5py
import numpy as np

FORMAT = "p2data.shard"


def shard_filename(sequence: str, part: int, n_parts: int) -> str:
    """A shard's file name: ``SEQ.h5`` for a sequence in one shard, ``SEQ-partNNN.h5`` for
    the parts of a longer one (a 1000-frame 7-Scenes sequence at 100 frames per shard:
    ``seq-01-part000.h5`` ... ``seq-01-part009.h5``)."""
    return f"{sequence}.h5" if n_parts == 1 else f"{sequence}-part{part:03d}.h5"


#: What the ``dataset`` attribute of a shard made from a look-alike scene ends with (a
#: scene of ``p2data synth`` or any folder in a source's layout that is not one of the
#: source's own scenes): ``7scenes-layout``.
LOOK_ALIKE = "-layout"


def dataset_attr(dataset: str, known_scene: bool) -> str:
    """The ``dataset`` attribute of a shard: the source's name for one of its own scenes,
    ``<source>-layout`` for a look-alike."""
    return dataset if known_scene else f"{dataset}{LOOK_ALIKE}"


def source_of(dataset_attribute: str) -> str:
    """The source of a shard's ``dataset`` attribute (``7scenes-layout`` -> ``7scenes``)."""
    return str(dataset_attribute).removesuffix(LOOK_ALIKE)


def is_look_alike(dataset_attribute: str) -> bool:
    """Whether a shard's pairs come from a look-alike scene (synthetic, in a source's
    layout) rather than the source's own."""
    return str(dataset_attribute).endswith(LOOK_ALIKE)


#: The file name of a sequence's part: group 1 is the sequence.
PART_NAME = re.compile(r"^(.*)-part\d{3,}\.h5$")


#: The version written. Readers read every version in READS: a major version changes how
#: data is stored; minor versions only add fields (fields newer than a file read as their
#: default).
FORMAT_VERSION = 3


FORMAT_MINOR = 0


READS = (1, 2, 3)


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
        store: how the writer stores it: ``lzf`` or ``gzip`` (either with shuffle),
            ``checksum`` (encoded already: fletcher32 only) or ``text`` (variable-length
            strings, which HDF5 cannot filter). Every field is checksummed but text.
        chunk: ``rows`` (as many rows as fit 64 Ki values) or ``item`` (one row a chunk:
            one depth map).
    """

    name: str
    dtype: str
    shape: tuple[str, ...]
    unit: str
    doc: str
    since: tuple[int, int] = (1, 0)
    until: int | None = None
    store: str = "lzf"
    chunk: str = "rows"

    def in_version(self, major: int, minor: int) -> bool:
        return self.since <= (major, minor) and (self.until is None or major <= self.until)


@dataclass(frozen=True)
class Attr:
    """One root attribute of the shard (``since``: the version that added it; ``until``:
    the last major version that holds it)."""

    name: str
    kind: str
    doc: str
    since: tuple[int, int] = (1, 0)
    until: int | None = None

    def in_version(self, major: int, minor: int) -> bool:
        return self.since <= (major, minor) and (self.until is None or major <= self.until)


# Row-count symbols: P points, F fragments, N pairs, M correspondences.
FIELDS: tuple[Field, ...] = (
    Field("fragments/points", "float32", ("P", "3"), "m",
          "fragment points in the fragment frame (first fused depth camera), fragments "
          "concatenated", store="gzip"),
    Field("fragments/colors", "uint8", ("P", "3"), "RGB",
          "mean colour of each point over the chunk frames that see it (0 if none)",
          store="gzip"),
    Field("fragments/offsets", "int64", ("F+1",), "row",
          "fragment f owns points[offsets[f]:offsets[f+1]]"),
    Field("fragments/T_world_fragment", "float64", ("F", "4", "4"), "m",
          "fragment-to-world pose (= T_world_depth of the first fused frame)"),
    Field("fragments/source_frames", "int32", ("F", "2"), "frame index",
          "first and last frame fused, inclusive"),
    Field("fragments/sequence", "str", ("F",), "name",
          "sequence the fragment was fused from (differs from the shard's in cross-sequence "
          "pairs)", store="text"),
    Field("pairs/frame", "int32", ("N",), "frame index",
          "frame of the shard's sequence the image comes from"),
    Field("pairs/fragment", "int32", ("N",), "row", "row in fragments/ of the paired fragment"),
    Field("pairs/K", "float64", ("N", "3", "3"), "px", "colour camera intrinsics"),
    Field("pairs/T_world_camera", "float64", ("N", "4", "4"), "m",
          "colour camera-to-world pose"),
    Field("pairs/image", "uint8", ("N", "H", "W", "3"), "RGB", "colour image, lossless "
          "(version 1 only)", until=1, chunk="item"),
    Field("pairs/depth", "float32", ("N", "H", "W"), "m",
          "depth registered into the colour camera (z-depth), 0 = invalid (version 1 only)",
          until=1, chunk="item"),
    Field("pairs/image_bytes", "uint8", ("B",), "bytes",
          "the colour images' encoded files, concatenated: the source's own PNG/JPEG bytes "
          "when it stores the image as it is, else lossless PNG (since 2.0)", since=(2, 0),
          store="checksum"),
    Field("pairs/image_offsets", "int64", ("N+1",), "byte",
          "pair n's image is image_bytes[image_offsets[n]:image_offsets[n+1]] (since 2.0)",
          since=(2, 0)),
    Field("pairs/depth_units", "uint16", ("N", "H", "W"), "1/depth_units_per_m m",
          "depth registered into the colour camera (z-depth) in the source's depth units "
          "(attribute depth_units_per_m), 0 = invalid (since 2.0; gzip since 3.0)",
          since=(2, 0), store="gzip", chunk="item"),
    Field("pairs/image_origin", "uint8", ("N",), "code",
          "0: pair n's image_bytes are the source's own file; 1: p2data encoded them as PNG "
          "(the reader resampled or undistorted the image, or the source stores raw pixels) "
          "(since 3.0)", since=(3, 0)),
    Field("pairs/overlap", "float32", ("N",), "fraction",
          "labelled points / fragment points"),
    Field("pairs/image_name", "str", ("N",), "path",
          "the colour image's file inside the scene, e.g. seq-01/frame-000123.color.png or "
          "rgb/1305031102.175304.png", since=(1, 1), store="text"),
    Field("pairs/timestamp", "float64", ("N",), "s",
          "capture time of the colour image (NaN: the source has no timestamps)",
          since=(1, 1)),
    Field("pairs/corr_offsets", "int64", ("N+1",), "row",
          "pair n owns corr rows corr_offsets[n]:corr_offsets[n+1]"),
    Field("corr/pixel", "float32", ("M", "2"), "px",
          "sub-pixel (u, v) of the point in the image (versions 1-2)", until=2),
    Field("corr/pixel_units", "uint16", ("M", "2"), "1/pixel_units_per_px px",
          "sub-pixel (u, v) of the point in the image in steps of 1/pixel_units_per_px "
          "pixel, rounded (since 3.0)", since=(3, 0), store="gzip"),
    Field("corr/point", "int32", ("M",), "row",
          "index of the point within its pair's fragment (local, 0-based)", store="gzip"),
    Field("corr/depth_residual", "float32", ("M",), "m",
          "point z in the colour camera minus registered depth at its pixel (versions 1-2)",
          until=2),
    Field("corr/depth_residual_units", "int16", ("M",), "1/depth_residual_units_per_m m",
          "point z in the colour camera minus registered depth at its pixel, in steps of "
          "1/depth_residual_units_per_m metre, rounded (since 3.0)", since=(3, 0),
          store="gzip"),
)


ATTRS: tuple[Attr, ...] = (
    Attr("format", "str", f'always "{FORMAT}"'),
    Attr("format_version", "int", f"layout version, {FORMAT_VERSION} here"),
    Attr("format_minor", "int", f"minor version, {FORMAT_MINOR} here (absent: 0); minor "
         "versions only add fields", since=(1, 1)),
    Attr("depth_units_per_m", "float", "pairs/depth_units / this = metres: 1000 (millimetres) "
         "for 7-Scenes, 12-Scenes and ScanNet, 5000 for TUM RGB-D (since 2.0)", since=(2, 0)),
    Attr("pixel_units_per_px", "float", "corr/pixel_units / this = pixels: 32 (1/32 px steps) "
         "for images up to 2048 pixels wide and high (since 3.0)", since=(3, 0)),
    Attr("depth_residual_units_per_m", "float", "corr/depth_residual_units / this = metres: "
         "10000 (0.1 mm steps) (since 3.0)", since=(3, 0)),
    Attr("dataset", "str", 'source dataset, e.g. "7scenes"'),
    Attr("scene", "str", "scene name"),
    Attr("sequence", "str", "sequence of the images, e.g. seq-01"),
    Attr("split", "str", "train, val or test (or all: a source without splits)"),
    Attr("part", "int", "index of this shard within its sequence (0-based)"),
    Attr("frame_range", "int[2]", "first and last+1 frame index covered by this shard"),
    Attr("config", "json", "the resolved build config that made the shard"),
    Attr("seed", "int", "seed of the build (always 0; versions 1-2)", until=2),
    Attr("created_with", "str", 'package and version, e.g. "p2data 0.1.0"'),
    Attr("safe_radius_px", "float", "R_I of the P2-Net loss, pixels"),
    Attr("safe_radius_m", "float", "R_P of the P2-Net loss, metres"),
    Attr("calibration", "json", "intrinsics and depth-to-colour extrinsics used"),
    Attr("dropped", "json", "items left out while building this shard, with reasons"),
    Attr("input_digest", "str", "sha256 over the input files read for this shard"),
)


FIELD_BY_NAME = {f.name: f for f in FIELDS}


#: corr/depth_residual_units per metre (version 3): 0.1 mm steps (at most 0.05 mm off, a tenth
#: of the depth maps' own rounding to the millimetre); int16 holds residuals up to
#: MAX_DEPTH_RESIDUAL_M (a build's depth_tolerance_m is at most that).
DEPTH_RESIDUAL_UNITS_PER_M = 1e4
MAX_DEPTH_RESIDUAL_M = 32767 / DEPTH_RESIDUAL_UNITS_PER_M


def pixel_units_per_px(image_hw: tuple[int, int]) -> float:
    """corr/pixel_units per pixel for an image size (version 3): 32 (1/32 px steps, at most
    1/64 px from the computed position) where every pixel position of the image fits
    uint16 (up to 2048 pixels a side), else the largest power of two that fits.

    1/32 px, not 1/16: at 1/16 px the synthetic tsdf build's labels fell below the bar of
    tests/test_build_pairs.py (rays through the stored pixels of silhouette points that miss
    the labelled point by > 1 cm: 153 of 146,164 labels, against 89 with float32 pixels
    and 107 at 1/32 px)."""
    s = 32
    while s > 1 and (max(image_hw) - 1) * s > 65535:
        s //= 2
    return float(s)


#: The fields a shard of the current version holds.
WRITTEN = tuple(f for f in FIELDS if f.in_version(FORMAT_VERSION, FORMAT_MINOR))


_JSON_ATTRS = {a.name for a in ATTRS if a.kind == "json"}


_STR = h5py.string_dtype("utf-8")


def _dtype(f: Field):
    return _STR if f.dtype == "str" else np.dtype(f.dtype)


def _tail_shape(f: Field, image_hw: tuple[int, int]) -> tuple[int, ...]:
    sizes = {"H": image_hw[0], "W": image_hw[1]}
    return tuple(int(sizes.get(s, s)) for s in f.shape[1:])
