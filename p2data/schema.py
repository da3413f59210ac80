"""The shard format, by its historical name: every public name of :mod:`p2data.shards`.

The format is the package ``p2data/shards/``: ``layout`` (the ONLY place that names HDF5
keys, dtypes, shapes, units and versions), ``codecs``, ``write``, ``read`` (the one
gateway that opens shards, and ``resolve_shards``), ``validate``, ``legacy`` (earlier
versions) and ``content`` (hashing). ``from p2data import schema`` keeps working for
scripts and docs: ``schema.ShardReader``, ``schema.validate``, ...

Conventions: pixel (u, v) = (column, row) with the centre of pixel (col, row) at (col, row);
poses are 4x4 float64 camera-to-world; points in metres; depth float32 metres, 0 = invalid.
"""

from __future__ import annotations

from p2data.shards.codecs import decode_image, depth_to_units, encode_png
from p2data.shards.content import content_hash, file_sha256, iter_content
from p2data.shards.layout import (
    ATTRS,
    FIELD_BY_NAME,
    FIELDS,
    FORMAT,
    FORMAT_MINOR,
    FORMAT_VERSION,
    READS,
    WRITTEN,
    Attr,
    Field,
)
from p2data.shards.legacy import write_version_1
from p2data.shards.read import (
    REBUILD,
    FormatVersionError,
    NotAShard,
    PairData,
    ShardReader,
    check_format,
    open_shard,
    read_attrs,
    resolve_shards,
)
from p2data.shards.validate import validate
from p2data.shards.write import UNCLOSED, ShardWriter

__all__ = [
    "ATTRS", "FIELD_BY_NAME", "FIELDS", "FORMAT", "FORMAT_MINOR", "FORMAT_VERSION", "READS",
    "REBUILD", "WRITTEN", "Attr", "Field", "FormatVersionError", "NotAShard", "PairData",
    "ShardReader", "ShardWriter", "UNCLOSED", "check_format", "content_hash", "decode_image",
    "depth_to_units", "encode_png", "file_sha256", "iter_content", "open_shard", "read_attrs",
    "resolve_shards", "validate", "write_version_1",
]
