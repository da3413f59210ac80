"""The shard format (docs/format.md for someone with h5py only), and the one way to read,
write and check shards: ``from p2data import schema``.

Submodules: ``layout`` (fields, attributes, versions: the ONLY place that names HDF5 keys,
dtypes, shapes, units), ``codecs``, ``write`` (ShardWriter), ``opening`` (the one gateway
that opens shards: open_shard, and the errors a foreign or damaged file gets), ``read``
(ShardReader, ReaderCache, resolve_shards), ``validate``,
``legacy`` (1.x) and ``content`` (hashing). Their public names are these; import them from
here.

Conventions: pixel (u, v) = (column, row) with the centre of pixel (col, row) at (col, row);
poses are 4x4 float64 camera-to-world; points in metres; depth float32 metres, 0 = invalid.
"""

from __future__ import annotations

from p2data.schema.codecs import (
    decode_image,
    depth_to_units,
    encode_png,
    pixel_to_units,
    residual_to_units,
    units_to_pixel,
    units_to_residual,
)
from p2data.schema.content import content_hash, file_sha256, iter_content
from p2data.schema.layout import (
    ATTRS,
    DEPTH_RESIDUAL_UNITS_PER_M,
    FIELD_BY_NAME,
    FIELDS,
    FORMAT,
    FORMAT_MINOR,
    FORMAT_VERSION,
    LOOK_ALIKE,
    MAX_DEPTH_RESIDUAL_M,
    PART_NAME,
    READS,
    WRITTEN,
    Attr,
    Field,
    dataset_attr,
    is_look_alike,
    pixel_units_per_px,
    shard_filename,
    source_of,
)
from p2data.schema.legacy import write_version_1
from p2data.schema.opening import (
    REBUILD,
    DamagedShard,
    FormatVersionError,
    NotAShard,
    check_format,
    open_shard,
    read_attrs,
)
from p2data.schema.read import PairData, ReaderCache, ShardReader, resolve_shards
from p2data.schema.validate import check_shard, manifest_problems, validate
from p2data.schema.write import UNCLOSED, ShardWriter

__all__ = [
    "ATTRS", "Attr", "DEPTH_RESIDUAL_UNITS_PER_M", "DamagedShard", "FIELDS", "FIELD_BY_NAME",
    "FORMAT", "FORMAT_MINOR", "FORMAT_VERSION", "MAX_DEPTH_RESIDUAL_M", "Field",
    "FormatVersionError", "LOOK_ALIKE", "NotAShard", "PART_NAME", "PairData", "READS", "REBUILD",
    "ReaderCache", "ShardReader", "ShardWriter", "UNCLOSED", "WRITTEN", "check_format",
    "check_shard", "content_hash", "dataset_attr", "decode_image", "depth_to_units", "encode_png",
    "file_sha256", "is_look_alike", "iter_content", "manifest_problems", "open_shard",
    "pixel_to_units", "pixel_units_per_px", "read_attrs", "residual_to_units", "resolve_shards",
    "shard_filename", "source_of", "units_to_pixel", "units_to_residual", "validate",
    "write_version_1"
]
