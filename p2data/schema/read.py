"""Reading shards through the one gateway: :func:`open_shard` (format and version checked,
clear errors for what is not a shard), :class:`ShardReader`, and :func:`resolve_shards`,
what every ``--shards`` option takes."""

from __future__ import annotations

import functools
import glob
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from p2data import build_manifest
from p2data.errors import MissingInput, P2DataError
from p2data.schema.codecs import (
    decode_image,
    depth_to_units,
    encode_png,
    units_to_pixel,
    units_to_residual,
)
from p2data.schema.layout import PART_NAME
from p2data.schema.opening import (
    REBUILD,
    DamagedShard,
    open_shard,
    read_attrs,
)
from p2data.schema.validate import check_shard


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


def _named_on_damage(method):
    """A read of stored data that fails its checksum (h5py's OSError names no file) is a
    DamagedShard naming the shard: met mid-training, not only by ``inspect --verify``."""

    @functools.wraps(method)
    def read(self, *args, **kwargs):
        try:
            return method(self, *args, **kwargs)
        except OSError as e:
            if isinstance(e, P2DataError) or getattr(e, "filename", None):
                raise
            raise DamagedShard(f"{self.path}: stored data is corrupt ({' '.join(str(e).split())})"
                               f"; {REBUILD}") from None

    return read


class ShardReader:
    """Read a shard: ``len(reader)`` pairs, ``reader[i]`` -> :class:`PairData`; a context
    manager (``with ShardReader(path) as r:``), closed at the end.

    The file is opened on first access (so a reader made before a DataLoader forks opens
    its own handle in each worker) and refused when its format or version differ. What a
    reader gives:

    - ``attrs``: the root attributes (JSON decoded); ``sizes()``: row counts;
    - ``pair_table()`` / ``fragment_table()``: every pair's / fragment's small fields at
      once (read once per open file);
    - per pair: ``reader[i]`` (everything), ``labels(i)``, ``image(i)``, ``image_bytes(i)``,
      ``depth(i)``, ``depth_units(i)``; per fragment: ``fragment_points(f)``; for the whole
      shard: ``depth_residuals()``.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._f: h5py.File | None = None
        self._attrs: dict | None = None
        self._tables: dict[str, dict] = {}

    def __enter__(self) -> ShardReader:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __getstate__(self) -> dict:
        return {"path": self.path}

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["path"])

    @property
    def file(self) -> h5py.File:
        if self._f is None:
            check_shard(self.path)
            self._f = open_shard(self.path)
        return self._f

    @property
    def attrs(self) -> dict:
        """Root attributes, JSON decoded (read once per open file)."""
        if self._attrs is None:
            self._attrs = read_attrs(self.file)
        return self._attrs

    @property
    def _version(self) -> int:
        return int(self.attrs["format_version"])

    def __len__(self) -> int:
        return int(self.file["pairs/frame"].shape[0])

    def sizes(self) -> dict[str, int]:
        """Row counts without reading data: fragments, points, pairs, correspondences."""
        f = self.file
        return {"fragments": int(f["fragments/T_world_fragment"].shape[0]),
                "points": int(f["fragments/points"].shape[0]),
                "pairs": int(f["pairs/frame"].shape[0]),
                "correspondences": int(f["corr/point"].shape[0])}

    @_named_on_damage
    def pair_table(self) -> dict:
        """Every pair's small fields, without images, depth or labels: ``frame``,
        ``fragment`` (N,) int64 (row in the fragment table); ``K`` (N, 3, 3);
        ``T_world_camera`` (N, 4, 4); ``overlap`` (N,); ``correspondences`` (N,) int
        (labels per pair); ``timestamp`` (N,) s (NaN: none); ``image_name`` list of str
        ("" in shards older than minor 1); ``image_hw`` (H, W) of every image; ``scene``,
        ``sequence``: the shard's. Read once per open file: do not modify."""
        if "pairs" not in self._tables:
            f = self.file
            n = len(self)
            if "pairs/image_name" in f:
                names = [v.decode() if isinstance(v, bytes) else str(v)
                         for v in f["pairs/image_name"][()]]
            else:
                names = [""] * n
            hw = f["pairs/image"].shape[1:3] if self._version == 1 else \
                f["pairs/depth_units"].shape[1:3]
            self._tables["pairs"] = {
                "frame": f["pairs/frame"][()].astype(np.int64),
                "fragment": f["pairs/fragment"][()].astype(np.int64),
                "K": f["pairs/K"][()], "T_world_camera": f["pairs/T_world_camera"][()],
                "overlap": f["pairs/overlap"][()],
                "correspondences": np.diff(f["pairs/corr_offsets"][()]),
                "timestamp": f["pairs/timestamp"][()] if "pairs/timestamp" in f else
                np.full(n, np.nan),
                "image_name": names, "image_hw": (int(hw[0]), int(hw[1])),
                "scene": str(self.attrs["scene"]), "sequence": str(self.attrs["sequence"])}
        return self._tables["pairs"]

    @_named_on_damage
    def fragment_table(self) -> dict:
        """Every fragment's small fields: ``sequence`` list of str, ``source_frames``
        (F, 2) int64 (first, last frame fused), ``points`` (F,) int (point counts),
        ``offsets`` (F + 1,) rows of its points, ``T_world_fragment`` (F, 4, 4). Read once
        per open file: do not modify."""
        if "fragments" not in self._tables:
            f = self.file
            off = f["fragments/offsets"][()]
            self._tables["fragments"] = {
                "sequence": [s.decode() if isinstance(s, bytes) else str(s)
                             for s in f["fragments/sequence"][()]],
                "source_frames": f["fragments/source_frames"][()].astype(np.int64),
                "points": np.diff(off), "offsets": off,
                "T_world_fragment": f["fragments/T_world_fragment"][()]}
        return self._tables["fragments"]

    @_named_on_damage
    def fragment_points(self, fragment: int) -> tuple[np.ndarray, np.ndarray]:
        """(points (P, 3) float32 in the fragment frame, colours (P, 3) uint8)."""
        off = self.fragment_table()["offsets"]
        a, b = int(off[fragment]), int(off[fragment + 1])
        return self.file["fragments/points"][a:b], self.file["fragments/colors"][a:b]

    @_named_on_damage
    def labels(self, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(pixel (M, 2) float32 (u, v), point (M,) int32, depth_residual (M,) float32) of
        pair i, without reading its image (version 3's stored steps decoded)."""
        f = self.file
        co = f["pairs/corr_offsets"]
        a, b = int(co[i]), int(co[i + 1])
        if self._version < 3:
            return f["corr/pixel"][a:b], f["corr/point"][a:b], f["corr/depth_residual"][a:b]
        return (units_to_pixel(f["corr/pixel_units"][a:b], self.attrs["pixel_units_per_px"]),
                f["corr/point"][a:b], self._residual(f["corr/depth_residual_units"][a:b]))

    @_named_on_damage
    def depth_residuals(self) -> np.ndarray:
        """(M,) float32 depth residual (m) of every correspondence of the shard: what a
        summary of its labels needs, without the pixels and points."""
        if self._version < 3:
            return self.file["corr/depth_residual"][()]
        return self._residual(self.file["corr/depth_residual_units"][()])

    def _residual(self, units: np.ndarray) -> np.ndarray:
        return units_to_residual(units, self.attrs["depth_residual_units_per_m"])

    def image_origin(self, i: int) -> int:
        """0 when pair i's stored image is the source's own file, 1 when p2data encoded it
        (version 3; older shards do not say: -1)."""
        if self._version < 3:
            return -1
        return int(self.file["pairs/image_origin"][i])

    @_named_on_damage
    def __getitem__(self, i: int) -> PairData:
        n = len(self)
        if not -n <= i < n:
            raise IndexError(f"pair {i} out of range for {self.path} ({n} pairs)")
        i %= n
        t, ft = self.pair_table(), self.fragment_table()
        frag = int(t["fragment"][i])
        points, colors = self.fragment_points(frag)
        pixel, point, residual = self.labels(i)
        return PairData(
            frame=int(t["frame"][i]), fragment=frag, K=t["K"][i],
            T_world_camera=t["T_world_camera"][i], image=self.image(i), depth=self.depth(i),
            overlap=float(t["overlap"][i]), pixel=pixel, point=point, depth_residual=residual,
            points=points, colors=colors, T_world_fragment=ft["T_world_fragment"][frag],
            image_name=t["image_name"][i], timestamp_s=float(t["timestamp"][i]))

    @_named_on_damage
    def image(self, i: int) -> np.ndarray:
        """(H, W, 3) uint8 RGB of pair i (decoded from its stored file in version 2)."""
        f = self.file
        if self._version == 1:
            return f["pairs/image"][i]
        off = f["pairs/image_offsets"]
        return decode_image(f["pairs/image_bytes"][int(off[i]):int(off[i + 1])],
                            f"{self.path} pair {i}")

    @_named_on_damage
    def image_bytes(self, i: int) -> bytes:
        """The stored encoded file of pair i's image (version 2; PNG of it in version 1)."""
        f = self.file
        if self._version == 1:
            return encode_png(f["pairs/image"][i])
        off = f["pairs/image_offsets"]
        return f["pairs/image_bytes"][int(off[i]):int(off[i + 1])].tobytes()

    @_named_on_damage
    def depth_units(self, i: int) -> tuple[np.ndarray, float]:
        """(depth (H, W) uint16, units per metre) of pair i as stored: the source's units
        in version 2 (0 = invalid); version 1's float metres rounded to millimetres."""
        if self._version == 1:
            return depth_to_units(self.file["pairs/depth"][i], 1000.0), 1000.0
        return self.file["pairs/depth_units"][i], float(self.attrs["depth_units_per_m"])

    @_named_on_damage
    def depth(self, i: int) -> np.ndarray:
        """(H, W) float32 metres of pair i's registered depth, 0 = invalid."""
        f = self.file
        if self._version == 1:
            return f["pairs/depth"][i]
        units = np.float32(self.attrs["depth_units_per_m"])
        return f["pairs/depth_units"][i].astype(np.float32) / units

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f, self._attrs, self._tables = None, None, {}


class ReaderCache:
    """One lazily opened :class:`ShardReader` per shard of a list, for datasets that read
    many pairs: ``cache[s]`` is shard ``s``'s reader, opened on first use. Pickles without
    its open files, so every DataLoader worker opens its own; a context manager."""

    def __init__(self, paths: list[Path]) -> None:
        self.paths = list(paths)
        self._open: dict[int, ShardReader] = {}

    def __getitem__(self, s: int) -> ShardReader:
        if s not in self._open:
            self._open[s] = ShardReader(self.paths[s])
        return self._open[s]

    def __getstate__(self) -> dict:
        return {"paths": self.paths}

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["paths"])

    def __enter__(self) -> ReaderCache:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        for r in self._open.values():
            r.close()
        self._open = {}


def resolve_shards(paths: list[str | Path]) -> list[Path]:
    """Shard files from files, folders (searched recursively), globs or a manifest.json:
    what every ``--shards`` option takes (training, evaluation, export).

    A file name or glob ending in ``.h5`` names sequences: it also selects the parts of a
    sequence written in several shards (``chess/seq-01.h5`` selects ``seq-01.h5`` or
    ``seq-01-part000.h5`` ... ``seq-01-part009.h5``; ``'chess/seq-0[1-4].h5'`` the parts
    of four sequences), so a command names sequences without knowing their part files.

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
            found = _glob_with_parts(p)
        if not found:
            raise MissingInput(f"{p}: no shards there (give .h5 files, folders, globs or "
                                    "a build manifest.json; make shards with p2data build-pairs)")
        out += found
    seen, unique = set(), []
    for p in out:
        if p.resolve() not in seen:
            seen.add(p.resolve())
            unique.append(p)
    return unique


def _glob_with_parts(pattern: str) -> list[Path]:
    """Files matching ``pattern``, and, for a pattern ending in ``.h5``, the parts
    (``-partNNN.h5``) of the sequences it names."""
    found = set(glob.glob(pattern, recursive=True))
    if pattern.endswith(".h5"):
        found |= {x for x in glob.glob(pattern[:-3] + "-part*.h5", recursive=True)
                  if PART_NAME.match(Path(x).name)}
    return sorted(map(Path, found))
