"""The shard format (docs/format.md for someone with h5py only): ``layout`` (fields,
attributes, versions: the only module that names HDF5 keys), ``codecs``, ``write``
(ShardWriter), ``read`` (the one gateway: open_shard, ShardReader, resolve_shards),
``validate``, ``legacy`` (1.x), ``content`` (hashing). ``p2data.schema`` re-exports the
public names."""
