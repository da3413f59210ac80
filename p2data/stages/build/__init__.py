"""The jobs of `p2data build-pairs` (composed by :mod:`p2data.stages.build_pairs`):
``plan`` (units and chunks), ``chunks`` (fusion and labels of a chunk of frames), ``run``
(in process, a local pool or Ray), ``write`` (shards and resume), ``report`` (the
manifest's entry)."""
