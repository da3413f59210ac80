"""Writing a shard: :class:`ShardWriter` appends fragments and pairs, chunked, compressed
and checksummed as :mod:`p2data.schema.layout` says."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import h5py
import numpy as np

from p2data.schema.codecs import depth_to_units, encode_png, pixel_to_units, residual_to_units
from p2data.schema.layout import (
    _JSON_ATTRS,
    ATTRS,
    DEPTH_RESIDUAL_UNITS_PER_M,
    FORMAT,
    FORMAT_MINOR,
    FORMAT_VERSION,
    WRITTEN,
    Field,
    _dtype,
    _tail_shape,
    pixel_units_per_px,
)

#: The filters of each Field.store (all built into h5py: a reader needs h5py alone).
#: Measured on real 7-Scenes pairs (docs/format.md, "Storage"): gzip level 1 with shuffle
#: stores the depth maps, the quantised labels and the points 10-25 % smaller than lzf and
#: writes the smaller data in about the same time; levels above 1 save little more.
_FILTERS = {
    "lzf": {"compression": "lzf", "shuffle": True, "fletcher32": True},
    "gzip": {"compression": "gzip", "compression_opts": 1, "shuffle": True,
             "fletcher32": True},
    "checksum": {"fletcher32": True},
    "text": {},
}

#: Rows of a text chunk: vlen strings are heap references, and a chunk is allocated whole
#: (the 65536-row chunks of version 2 cost 1 MB a text field in every shard).
_TEXT_CHUNK_ROWS = 256

_ATTR_NAMES = {a.name for a in ATTRS if a.in_version(FORMAT_VERSION, FORMAT_MINOR)}


def _chunks(fld: Field, tail: tuple[int, ...]) -> tuple[int, ...]:
    if fld.chunk == "item":
        return (1, *tail)
    if fld.store == "text":
        return (_TEXT_CHUNK_ROWS, *tail)
    return (max(1, 65536 // max(1, int(np.prod(tail)))), *tail)


class ShardWriter:
    """Append fragments and pairs to a new shard, then ``close()``.

    Datasets are chunked, compressed as their :attr:`Field.store` says and checksummed
    (fletcher32), so a flipped byte in stored data is reported on read. Labels are stored
    quantised (1/32 pixel, 0.1 mm: the attributes pixel_units_per_px and
    depth_residual_units_per_m). Nothing is held in memory beyond the current shard's
    buffered rows: peak memory does not grow with the shard.

    Args:
        path: file to create (the caller renames it into place when complete).
        attrs: root attributes (see :data:`ATTRS`); ``format``, ``format_version`` and the
            label units are set here.
        image_hw: (H, W) of the images.
    """

    def __init__(self, path: Path, attrs: dict, image_hw: tuple[int, int]) -> None:
        self.path = Path(path)
        self.image_hw = image_hw
        self.depth_units_per_m = float(attrs.get("depth_units_per_m", 1000.0))
        if not self.depth_units_per_m > 0:
            raise ValueError(f"depth_units_per_m must be > 0, got {self.depth_units_per_m}")
        self.pixel_units_per_px = pixel_units_per_px(image_hw)
        _quiet_h5py_finalisers()
        self.f = h5py.File(self.path, "w", track_order=True)
        self.f.attrs["format"] = FORMAT
        self.f.attrs["format_version"] = FORMAT_VERSION
        self.f.attrs["format_minor"] = FORMAT_MINOR
        unknown = sorted(set(attrs) - _ATTR_NAMES)
        if unknown:
            raise ValueError(f"not attributes of format {FORMAT_VERSION}: {', '.join(unknown)}")
        for k, v in {**attrs, "depth_units_per_m": self.depth_units_per_m,
                     "pixel_units_per_px": self.pixel_units_per_px,
                     "depth_residual_units_per_m": DEPTH_RESIDUAL_UNITS_PER_M}.items():
            self.set_attr(k, v)
        for fld in WRITTEN:
            tail = _tail_shape(fld, image_hw)
            rows = 1 if fld.shape[0].endswith("+1") else 0
            # fill_time "alloc": a chunk is zeroed when allocated, so the rows of a last,
            # partly filled chunk past the dataset's end are zeros, not whatever memory
            # HDF5's chunk buffer held (which gzip then compressed: the same shard came out
            # in up to 3 byte-different files in 6 builds, its content the same).
            self.f.create_dataset(
                fld.name, shape=(rows, *tail), maxshape=(None, *tail), dtype=_dtype(fld),
                chunks=_chunks(fld, tail), track_times=False, fill_time="alloc",
                **_FILTERS[fld.store],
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
    _DIRECT = tuple(f.name for f in WRITTEN if f.chunk == "item")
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
                 depth_units: np.ndarray | None = None,
                 pixel_units_per_px: float | None = None,
                 residual_units_per_m: float | None = None) -> int:
        """Append one pair with its correspondences; returns its row.

        Args:
            image: (H, W, 3) uint8 RGB; stored as ``image_encoded`` (the source's PNG/JPEG
                bytes, which must decode to ``image``) when given, else as lossless PNG.
            depth: (H, W) float32 metres, 0 = invalid; stored in ``depth_units_per_m`` units
                (depths beyond the uint16 range are stored as invalid).
            pixel: (M, 2) float (u, v), or uint16 quantised with ``pixel_units_per_px``
                (which must be this shard's: :meth:`pixel_units`); depth_residual: (M,)
                float metres, or int16 quantised with ``residual_units_per_m`` (the
                format's; :meth:`residual_units`).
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
        self._append("pairs/image_origin", np.array([image_encoded is None], np.uint8))
        self.n_image_bytes += len(enc)
        self._append("pairs/image_offsets", np.array([self.n_image_bytes], np.int64))
        if depth_units is None:
            depth_units = depth_to_units(depth, self.depth_units_per_m)
        self._append("pairs/depth_units", np.asarray(depth_units, np.uint16)[None])
        self._append("pairs/overlap", np.array([overlap], np.float32))
        self._append("pairs/image_name", np.array([image_name], dtype=object))
        self._append("pairs/timestamp", np.array([timestamp_s], np.float64))
        self._append("corr/pixel_units", self.pixel_units(pixel, pixel_units_per_px))
        self._append("corr/point", np.asarray(point, np.int32))
        self._append("corr/depth_residual_units",
                     self.residual_units(depth_residual, residual_units_per_m))
        self.n_corr += m
        self._append("pairs/corr_offsets", np.array([self.n_corr], np.int64))
        self.n_pairs += 1
        return self.n_pairs - 1

    def pixel_units(self, pixel: np.ndarray, units_per_px: float | None = None) -> np.ndarray:
        """(M, 2) pixels in this shard's stored units: float pixels quantised, uint16 ones
        (quantised by a caller, ``units_per_px`` said) passed on when their step is this
        shard's (the one :func:`pixel_units_per_px` gives its image size)."""
        if pixel.dtype != np.uint16:
            return pixel_to_units(pixel, self.pixel_units_per_px)
        if units_per_px != self.pixel_units_per_px:
            raise ValueError(f"pixels quantised at {units_per_px} units a pixel; this shard "
                             f"stores {self.pixel_units_per_px} (its {self.image_hw} images)")
        return pixel

    @staticmethod
    def residual_units(residual_m: np.ndarray, units_per_m: float | None = None
                       ) -> np.ndarray:
        """(M,) depth residuals in the stored units: float metres quantised, int16 ones
        (``units_per_m`` said) passed on when their step is the format's."""
        if residual_m.dtype != np.int16:
            return residual_to_units(residual_m, DEPTH_RESIDUAL_UNITS_PER_M)
        if units_per_m != DEPTH_RESIDUAL_UNITS_PER_M:
            raise ValueError(f"depth residuals quantised at {units_per_m} units a metre; the "
                             f"format stores {DEPTH_RESIDUAL_UNITS_PER_M}")
        return residual_m

    def set_attr(self, name: str, value) -> None:
        """Set a root attribute; the JSON ones (config, calibration, dropped) are encoded."""
        self.f.attrs[name] = json.dumps(value, sort_keys=True) if name in _JSON_ATTRS else value

    def close(self) -> None:
        """Write what is buffered and close the file.

        If HDF5 cannot flush it (a full disk, a size limit), the file stays open inside
        HDF5 for good and is recorded in :data:`UNCLOSED`: HDF5 crashes (SIGSEGV) when it
        finalises such a file at interpreter exit, so a process holding one must end with
        ``os._exit``, as the CLI does.
        """
        if self.f.id.valid:
            try:
                for name in self._buffers:
                    self._flush(name)
                self.f.close()
            except (OSError, RuntimeError):
                UNCLOSED.append(self.f)
                raise

    def abandon(self) -> None:
        """Close a shard that will not be kept (after a failed write: errors ignored)."""
        try:
            self.close()
        except (OSError, RuntimeError):
            pass


#: HDF5 files whose close failed (see :meth:`ShardWriter.abandon`).
UNCLOSED: list[h5py.File] = []


def _quiet_h5py_finalisers() -> None:
    """Quiet h5py's finalisers on a failing file. When a write fails (a full disk, a size
    limit), every h5py object of the file that is freed afterwards fails to write too and
    prints a traceback ("Exception ignored in: 'h5py._objects.ObjectID.__dealloc__'",
    through ``sys.excepthook`` and then ``sys.unraisablehook``; dozens on a full disk),
    though nothing is raised. The failure itself is raised by the next h5py call and
    reported once, naming the shard. Through the interpreter's public hooks, those
    finaliser reports are dropped; every other report still prints. Installed once."""
    if getattr(sys.unraisablehook, "_p2data_quiet", False):
        return
    before_unraisable, before_except = sys.unraisablehook, sys.excepthook

    def from_h5py_finaliser(exc: BaseException | None, tb) -> bool:
        if not isinstance(exc, OSError | RuntimeError):
            return False
        while tb is not None and tb.tb_next is not None:
            tb = tb.tb_next
        code = tb.tb_frame.f_code if tb is not None else None
        return code is not None and "h5py" in code.co_filename and "_dealloc" in code.co_name

    def unraisable(u) -> None:
        if "h5py._objects" in str(u.object) and isinstance(u.exc_value, OSError | RuntimeError):
            return
        before_unraisable(u)

    def excepthook(kind, exc, tb) -> None:
        if not from_h5py_finaliser(exc, tb):
            before_except(kind, exc, tb)

    unraisable._p2data_quiet = True
    sys.unraisablehook, sys.excepthook = unraisable, excepthook
