"""`p2data build-pairs`, one package: :func:`build_pairs` (step) composes ``context`` (what a
process's steps share), ``plan`` (units and chunks), ``chunks`` (fusion and labels of a
chunk of frames), ``run`` (in process, a local pool or Ray), ``write`` (a shard), ``keep``
(which complete shards a re-run keeps) and ``manifest_entry`` (the build manifest's entry);
``preload`` is what the workers' forkserver imports."""

from p2data.stages.pairs.step import build_pairs, default_split

__all__ = ["build_pairs", "default_split"]
