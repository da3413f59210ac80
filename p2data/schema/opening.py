"""Opening a shard: the one place that does (:func:`open_shard`: format and version
checked, a clear error for what is not a shard), the errors a damaged or foreign file gets,
and the root attributes. Below :mod:`read` and :mod:`validate`, which both open through it."""

from __future__ import annotations

import json
import re
from pathlib import Path

import h5py
import numpy as np

from p2data import build_manifest
from p2data.errors import InputError, MissingInput
from p2data.schema.layout import _JSON_ATTRS, FORMAT, READS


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


class FormatVersionError(InputError):
    """The shard was written in a layout version this code does not read."""


class NotAShard(FormatVersionError):
    """A path given as a shard is something else (a manifest, not HDF5, truncated...)."""


class DamagedShard(InputError):
    """A shard that opens but fails the schema's checks (a dataset missing, a wrong dtype
    or shape, labels out of range, corrupt stored data): refused wherever it is met."""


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
        raise MissingInput(f"{path}: no such shard")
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
