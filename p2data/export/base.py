"""What every exporter shares: the pairs of the input shards, the output folder (refusal,
resume, atomic files, links, export.json) and the count of what a format cannot hold.

An exporter (one module per target format) reads :class:`ExportInputs` (the pairs'
metadata, read once, without images) and writes through :class:`ExportDir`, counting what
it leaves out in a :class:`LeftOut`. Nothing here knows a target format.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import time
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath

import numpy as np

import p2data
from p2data import atomic, schema
from p2data.errors import InputError
from p2data.features import fragment_key, image_key
from p2data.geometry.transforms import compose, invert_rigid

log = logging.getLogger(__name__)

#: Written last: its presence means the export is complete.
EXPORT_JSON = "export.json"
#: Written first: an export that has not finished (what a re-run resumes).
IN_PROGRESS = ".p2data-export.json"
#: The lock the export stage holds while it writes (not part of the export).
LOCK = ".export.lock"


class ExportError(InputError):
    """Input an exporter cannot write (the message names the shard or pair and says what
    to do)."""


@dataclass(frozen=True)
class FragmentRow:
    """One fragment of the input shards (the first shard that holds it)."""

    shard: int
    row: int
    scene: str
    sequence: str
    first: int
    last: int
    points: int
    T_world_fragment: np.ndarray = field(repr=False)

    @property
    def key(self) -> str:
        return fragment_key(self.scene, self.sequence, self.first, self.last)

    def holds(self, sequence: str, frame: int) -> bool:
        """Whether this fragment was fused from (sequence, frame)."""
        return sequence == self.sequence and self.first <= frame <= self.last


@dataclass(frozen=True)
class PairRow:
    """One pair's metadata (no pixels): where it is and what it links."""

    shard: int
    index: int
    dataset: str
    scene: str
    sequence: str
    split: str
    frame: int
    image_name: str
    image_hw: tuple[int, int]
    K: np.ndarray = field(repr=False)
    T_world_camera: np.ndarray = field(repr=False)
    overlap: float = 0.0
    correspondences: int = 0
    fragment: FragmentRow | None = field(default=None, repr=False)

    @property
    def image_key(self) -> str:
        return image_key(self.scene, self.sequence, self.frame)

    @property
    def source(self) -> str:
        """The source reader's name (shards of a look-alike, e.g. a synthetic scene, say
        ``<source>-layout``)."""
        return schema.source_of(self.dataset)

    @property
    def own(self) -> bool:
        """An own pair: the image with the fragment fused from its own frame."""
        return self.fragment.holds(self.sequence, self.frame)

    def T_camera_fragment(self) -> np.ndarray:
        """(4, 4) fragment frame -> colour camera."""
        return compose(invert_rigid(self.T_world_camera), self.fragment.T_world_fragment)


def _scene_of(path: Path) -> str:
    with schema.ShardReader(path) as r:
        return str(r.attrs["scene"])


@dataclass
class ExportInputs:
    """The input shards, their sha256 and every pair's metadata, in a fixed order
    (shards as given, pairs as stored)."""

    paths: list[Path]
    sha256: list[str]
    pairs: list[PairRow]
    fragments: dict[str, FragmentRow]
    readers: schema.ReaderCache | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        if self.readers is None:
            self.readers = schema.ReaderCache(self.paths)

    @classmethod
    def read(cls, shards: list[str | Path], scenes: tuple[str, ...] = ()) -> ExportInputs:
        """Resolve ``shards`` (files, folders, globs, a manifest) and read their metadata;
        with ``scenes``, only the shards of those scenes.

        Raises:
            ExportError: the same pair in two shards, or one fragment that differs
                between two shards (two builds mixed); no shard of the scenes asked.
        """
        paths = schema.resolve_shards(list(shards))
        if scenes:
            paths = [p for p in paths if _scene_of(p) in scenes]
            if not paths:
                raise ExportError(f"{', '.join(map(str, shards))}: no shard of the scenes "
                                  f"{', '.join(scenes)}")
        pairs: list[PairRow] = []
        fragments: dict[str, FragmentRow] = {}
        seen: dict[tuple[str, str], Path] = {}
        for s, path in enumerate(paths):
            with schema.ShardReader(path) as r:
                a = r.attrs
                pt, ft = r.pair_table(), r.fragment_table()
            scene = str(a["scene"])
            rows = []
            for f in range(len(ft["sequence"])):
                fr = FragmentRow(s, f, scene, ft["sequence"][f], int(ft["source_frames"][f, 0]),
                                 int(ft["source_frames"][f, 1]), int(ft["points"][f]),
                                 ft["T_world_fragment"][f])
                known = fragments.setdefault(fr.key, fr)
                if known is not fr and (known.points != fr.points or not np.array_equal(
                        known.T_world_fragment, fr.T_world_fragment)):
                    raise ExportError(
                        f"fragment {fr.key} differs between {paths[known.shard]} and {path} "
                        "(another build of the same frames): export the shards of one build")
                rows.append(fr)
            for i in range(len(pt["frame"])):
                p = PairRow(s, i, str(a["dataset"]), scene, str(a["sequence"]),
                            str(a["split"]), int(pt["frame"][i]), pt["image_name"][i],
                            pt["image_hw"], pt["K"][i], pt["T_world_camera"][i],
                            float(pt["overlap"][i]), int(pt["correspondences"][i]),
                            rows[int(pt["fragment"][i])])
                key = (p.image_key, p.fragment.key)
                if key in seen:
                    raise ExportError(f"pair {key[0]} x {key[1]} is in {seen[key]} and in "
                                      f"{path}: pass each build's shards once")
                seen[key] = path
                pairs.append(p)
        return cls(paths, [schema.file_sha256(p) for p in paths], pairs, fragments)

    def fragment_points(self, fr: FragmentRow) -> np.ndarray:
        """(P, 3) float32 points of a fragment in its own frame."""
        return self.readers[fr.shard].fragment_points(fr.row)[0]

    def close(self) -> None:
        self.readers.close()

    def describe(self) -> list[dict]:
        """The source shards as export.json lists them."""
        return [{"path": str(p), "sha256": h} for p, h in zip(self.paths, self.sha256,
                                                              strict=True)]


class LeftOut:
    """What a format cannot hold: pairs or items left out, per reason (with examples), and
    lossy conversions of what is kept (``note``)."""

    def __init__(self) -> None:
        self.counts: Counter = Counter()
        self.examples: dict[str, list[str]] = {}
        self.notes: dict[str, object] = {}

    def add(self, reason: str, example: str, n: int = 1) -> None:
        self.counts[reason] += n
        ex = self.examples.setdefault(reason, [])
        if len(ex) < 3:
            ex.append(example)

    def note(self, what: str, value) -> None:
        self.notes[what] = value

    def to_dict(self) -> dict:
        return {"left_out": {r: {"count": int(c), "examples": self.examples[r]}
                             for r, c in sorted(self.counts.items())},
                "conversions": self.notes}


def image_type(data: bytes, label: str = "stored image") -> str:
    """``png`` or ``jpg`` from an encoded image's first bytes (``label`` names it in the
    error)."""
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        return "png"
    if data[:2] == b"\xff\xd8":
        return "jpg"
    raise ExportError(f"{label}: neither PNG nor JPEG (starts {data[:8]!r}); verify the shard "
                      "with p2data inspect --verify")


def depth_mm(units: np.ndarray, units_per_m: float) -> tuple[np.ndarray, bool]:
    """Registered depth in the source's units -> (uint16 millimetres, 0 = invalid; whether
    the values were converted, i.e. rounded, rather than copied)."""
    if units_per_m == 1000.0:
        return np.asarray(units, np.uint16), False
    mm = np.rint(np.asarray(units, np.float64) * (1000.0 / units_per_m))
    return np.where((mm > 0) & (mm <= 65535), mm, 0).astype(np.uint16), True


class ExportDir:
    """The output folder of one export.

    - refused when it holds anything but an export of the same format (``overwrite``
      replaces an earlier export, never a folder that is not one);
    - a finished export of the same inputs and options is left as it is (``complete``);
    - an interrupted one (``IN_PROGRESS`` without ``EXPORT_JSON``) of the same inputs and
      options is resumed: files already there were written whole (every file goes to a
      temporary name first and is renamed into place), so they are kept, and only the
      missing ones are written;
    - ``EXPORT_JSON`` is written last.

    Args:
        root: the folder.
        signature: what the output depends on (format, options, shards with sha256).
        overwrite: replace an earlier export (or one of other inputs).
    """

    def __init__(self, root: Path, signature: dict, overwrite: bool) -> None:
        self.root = Path(root)
        self.signature = signature
        self.overwrite = overwrite
        self.mode = "new"
        self.written = 0
        self.kept = 0
        self.linked = 0

    def _previous(self) -> dict | None:
        for name in (EXPORT_JSON, IN_PROGRESS):
            p = self.root / name
            if p.exists():
                try:
                    return json.loads(p.read_text())
                except ValueError:
                    return {}
        return None

    def open(self) -> str:
        """Decide new / resume / complete (see the class doc); returns the mode."""
        root = self.root
        entries = [p for p in root.iterdir() if p.name != LOCK] \
            if root.exists() else []
        prev = self._previous() if entries else None
        if entries and prev is None:
            raise ExportError(f"{root}: is not empty and holds no export ({EXPORT_JSON}): "
                              "choose an empty or new folder for --out")
        if prev is not None:
            same = prev.get("signature") == self.signature
            if not same and not self.overwrite:
                raise ExportError(
                    f"{root}: holds an export of other inputs or options "
                    f"({prev.get('signature', {}).get('format', '?')}): pass --overwrite to "
                    "replace it, or choose another --out")
            if not same or self.overwrite:
                log.info("%s: replacing the earlier export", root)
                for p in entries:
                    shutil.rmtree(p) if p.is_dir() and not p.is_symlink() else p.unlink()
            elif (root / EXPORT_JSON).exists():
                self.mode = "complete"
                return self.mode
            else:
                self.mode = "resume"
                for p in root.rglob(f".*{atomic.SUFFIX}"):
                    p.unlink()
                log.info("%s: resuming an interrupted export (files already written are "
                         "kept)", root)
        root.mkdir(parents=True, exist_ok=True)
        self._atomic(root / IN_PROGRESS,
                     lambda t: t.write_text(json.dumps({"signature": self.signature},
                                                       indent=1)))
        return self.mode

    def path(self, rel: str) -> Path:
        """``root/rel`` for a relative POSIX path built from checked components.

        Raises:
            ExportError: ``rel`` is absolute, holds '..' or leaves the folder.
        """
        pp = PurePosixPath(rel)
        if pp.is_absolute() or ".." in pp.parts or not pp.parts:
            raise ExportError(f"refusing to write {rel!r}: not a path inside {self.root}")
        out = self.root.joinpath(*pp.parts)
        if not out.resolve().is_relative_to(self.root.resolve()):
            raise ExportError(f"refusing to write {rel!r}: it would land outside {self.root}")
        return out

    @staticmethod
    def _atomic(path: Path, write: Callable[[Path], None]) -> None:
        with atomic.atomic_path(path) as tmp:
            write(tmp)

    def has(self, rel: str) -> bool:
        return self.path(rel).exists()

    def write(self, rel: str, write: Callable[[Path], None], replace: bool = False) -> bool:
        """Write ``rel`` with ``write(tmp_path)`` and rename it into place. A file already
        there (a resumed export) is kept, unless ``replace`` (files that depend on every
        pair, such as an index, are written again). Returns whether it was written."""
        path = self.path(rel)
        if path.exists() and not replace:
            self.kept += 1
            return False
        self._atomic(path, write)
        self.written += 1
        return True

    def write_bytes(self, rel: str, data: bytes, replace: bool = False) -> bool:
        return self.write(rel, lambda t: t.write_bytes(data), replace)

    def link(self, src_rel: str, dst_rel: str) -> None:
        """``dst_rel`` as a hard link of ``src_rel`` (a copy where links are refused):
        the same bytes under a second name, written once."""
        dst = self.path(dst_rel)
        if dst.exists():
            self.kept += 1
            return
        src = self.path(src_rel)

        def make(tmp: Path) -> None:
            try:
                os.link(src, tmp)
            except OSError:
                shutil.copyfile(src, tmp)

        self._atomic(dst, make)
        self.linked += 1

    def finish(self, doc: dict) -> Path:
        """Write ``EXPORT_JSON`` (what was written, from what, what was left out) last."""
        path = self.root / EXPORT_JSON
        full = {"format": "p2data.export", "format_version": 1,
                "created_with": f"p2data {p2data.__version__}",
                "created_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                "signature": self.signature, **doc,
                "files": {"written": self.written, "kept_from_interrupted_run": self.kept,
                          "hard_links": self.linked}}
        self._atomic(path, lambda t: t.write_text(json.dumps(full, indent=1)))
        (self.root / IN_PROGRESS).unlink(missing_ok=True)
        return path


def one_camera_per_scene(pairs: list[PairRow], policy: str, left: LeftOut
                         ) -> tuple[list[PairRow], dict[str, tuple[np.ndarray, tuple]]]:
    """For formats with one camera per scene: each scene's (K, (H, W)) from its first
    pair, and the pairs that share it.

    Args:
        policy: ``error`` (refuse, naming two pairs that differ) or ``skip`` (leave out
            the pairs whose camera differs from the scene's first, counted).

    Raises:
        ExportError: with ``error``, a scene whose pairs differ in K or image size.
    """
    cams: dict[str, tuple[np.ndarray, tuple, PairRow]] = {}
    kept = []
    for p in pairs:
        K, hw, first = cams.setdefault(p.scene, (p.K, p.image_hw, p))
        if hw == p.image_hw and np.allclose(K, p.K, rtol=0, atol=1e-9):
            kept.append(p)
            continue
        if policy == "error":
            raise ExportError(
                f"scene {p.scene}: this format holds one camera per scene, but "
                f"{first.image_key} has K {np.round(K, 4).tolist()} ({hw[1]}x{hw[0]}) and "
                f"{p.image_key} has K {np.round(p.K, 4).tolist()} ({p.image_hw[1]}x"
                f"{p.image_hw[0]}); pass --intrinsics-mismatch skip to leave out the pairs "
                "whose camera differs from the scene's first")
        left.add("camera differs from the scene's first (--intrinsics-mismatch skip)",
                 p.image_key)
    return kept, {sc: (K, hw) for sc, (K, hw, _) in cams.items()}


def unique_images(pairs: list[PairRow]) -> Iterator[PairRow]:
    """The first pair of every image, in order."""
    seen: set[str] = set()
    for p in pairs:
        if p.image_key not in seen:
            seen.add(p.image_key)
            yield p


def pickle_bytes(obj) -> bytes:
    """Pickle ``obj`` so that numpy 1.x and 2.x both load it.

    Only for target formats that are pickles (2D3D-MATR's metadata, the official P2-Net's
    labels). numpy 2 pickles arrays by ``numpy._core.multiarray._reconstruct``, which
    numpy 1.x cannot import (``No module named 'numpy._core'``), and the peers' code runs
    on numpy < 1.24 (it calls ``np.float``). Arrays are pickled here as
    ``numpy.ndarray(shape, dtype, buffer)`` over a (writable) bytearray, which both load;
    numpy scalars become Python numbers.
    """
    import io
    import pickle

    class _Pickler(pickle.Pickler):
        def reducer_override(self, o):
            if type(o) is np.ndarray:
                a = np.ascontiguousarray(o)
                if a.dtype.hasobject:
                    raise TypeError("object arrays cannot be exported")
                return np.ndarray, (a.shape, a.dtype.str, bytearray(a.tobytes()))
            if isinstance(o, np.generic):
                v = o.item()
                return type(v), (v,)
            return NotImplemented

    buf = io.BytesIO()
    _Pickler(buf, protocol=4).dump(obj)
    return buf.getvalue()
