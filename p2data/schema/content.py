"""Content hashing: a shard's attributes and datasets as bytes, independent of HDF5's file
layout and (from format 3 on) of the encoder that wrote image bytes; and the file's own
sha256."""

from __future__ import annotations

import hashlib
from collections.abc import Iterator
from pathlib import Path

import h5py
import numpy as np

from p2data.schema.codecs import decode_image
from p2data.schema.layout import is_look_alike
from p2data.schema.opening import open_shard

#: Format 3 leaves these out of the content: the source files' digest (a synthetic scene's
#: files are PNGs our encoder wrote) and the image bytes, whose pixels stand for them.
_NOT_CONTENT = {"@input_digest", "pairs/image_bytes", "pairs/image_offsets"}


def iter_content(path: str | Path) -> Iterator[tuple[str, bytes]]:
    """(name, bytes) of every attribute and dataset, in sorted name order.

    From format 3 on, images that p2data encoded (``pairs/image_origin`` 1, and every
    image of a look-alike scene, whose files ``p2data synth`` wrote) count as their decoded
    pixels, the sources' own files as their bytes (item ``pairs/images``), and the
    attribute ``input_digest`` is left out: the same pixels encoded by another PNG encoder
    (another OpenCV or zlib) give the same content hash.
    """
    with open_shard(path) as f:
        v3 = int(f.attrs["format_version"]) >= 3
        items: dict[str, object] = {f"@{k}": None for k in f.attrs}
        f.visititems(lambda n, o: items.setdefault(n, None) if isinstance(o, h5py.Dataset)
                     else None)
        if v3:
            items = {k: None for k in items if k not in _NOT_CONTENT} | {"pairs/images": None}
        for name in sorted(items):
            if name == "pairs/images":
                yield name, _images(f)
            elif name.startswith("@"):
                v = f.attrs[name[1:]]
                yield name, (v.encode() if isinstance(v, str) else np.asarray(v).tobytes())
            else:
                yield name, _dataset(f[name])


def _dataset(ds: h5py.Dataset) -> bytes:
    if h5py.check_string_dtype(ds.dtype) is not None:
        data = "\x00".join(x.decode() if isinstance(x, bytes) else x for x in ds[()]).encode()
    else:
        data = np.ascontiguousarray(ds[()]).tobytes()
    return f"{ds.dtype}{ds.shape}".encode() + data


def _images(f: h5py.File) -> bytes:
    """Per pair: the sha256 of its decoded pixels (encoded by p2data) or of its file bytes
    (the source's own), with which of the two it is."""
    off = f["pairs/image_offsets"][()]
    origin = f["pairs/image_origin"][()]
    ours = is_look_alike(f.attrs["dataset"])
    out = []
    for n in range(len(off) - 1):
        blob = f["pairs/image_bytes"][int(off[n]):int(off[n + 1])]
        if ours or origin[n] == 1:
            rgb = decode_image(blob, f"{f.filename} pair {n}")
            out.append(b"pixels" + str(rgb.shape).encode() + hashlib.sha256(rgb).digest())
        else:
            out.append(b"file" + hashlib.sha256(blob).digest())
    return b"".join(out)


def content_hash(path: str | Path) -> str:
    """sha256 over all attributes and datasets (names, dtypes, shapes, values).

    Independent of HDF5's byte layout; shards store no timestamps, so two builds of the
    same inputs and config have the same content hash; from format 3 on also with another
    PNG encoder (:func:`iter_content`).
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
