"""Content hashing: a shard's attributes and datasets as bytes, independent of HDF5's file
layout, and the file's own sha256."""

from __future__ import annotations

import hashlib
from collections.abc import Iterator
from pathlib import Path

import h5py
import numpy as np

from p2data.schema.read import open_shard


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
