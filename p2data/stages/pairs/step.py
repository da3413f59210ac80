"""`p2data build-pairs`: fragments, (image, fragment) pairs and pixel-to-point labels.

Work is split into units, one per shard: a sequence, or a part of ``frames_per_shard``
frames of a long one. Units are independent (``cross`` pairs first fuse every fragment they
may need, in a first parallel pass), so the output does not depend on ``workers``. Each
shard is written under a temporary name and renamed when complete; a re-run keeps shards
that validate and were made with the same config, so an interrupted build resumes.

This module composes the step; the rest of :mod:`p2data.stages.pairs` does the jobs:
``context`` (what a process's steps share: the config, the scene reader, the rules),
``plan`` (units and chunks), ``chunks`` (fusion and labels of a chunk; the rules themselves
are :mod:`p2data.labels`), ``run`` (in process, a local pool or Ray), ``write`` (a shard),
``keep`` (which complete shards a re-run keeps) and ``manifest_entry`` (the build manifest's
entry).
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import replace
from pathlib import Path

from p2data import atomic, build_manifest
from p2data.config import BuildPairsConfig
from p2data.datasets.base import Scene
from p2data.datasets.registry import selected_sequences
from p2data.errors import DatasetError
from p2data.geometry import kernels
from p2data.stages.locks import output_lock
from p2data.stages.pairs.chunks import Fragment, fragments_of_sequence_part, new_dropped
from p2data.stages.pairs.context import BuildContext, open_build, open_scene_of
from p2data.stages.pairs.keep import (
    inputs_changed,
    kept_shards,
    pool_digest,
    pool_of,
    refuse_unlisted,
    remove_unlisted,
    unlisted_shards,
)
from p2data.stages.pairs.manifest_entry import write_manifest
from p2data.stages.pairs.plan import Unit, frame_counts, plan_units
from p2data.stages.pairs.run import (
    build_by_chunks,
    by_chunks,
    report_unit,
    run_jobs,
    worker_pool,
)
from p2data.stages.pairs.write import UnitResult, run_unit, run_units

log = logging.getLogger(__name__)


def build_pairs(cfg: BuildPairsConfig) -> list[Path]:
    """Build the shards and manifest described by ``cfg``.

    ``cfg.split`` None is what the source has: ``train`` where it defines a split, else
    ``all``.

    Returns:
        Paths of all shards of the build (new and kept), then the manifest.

    Raises:
        DatasetError: bad input with ``on_error="fail"``, or no data where ``root`` points.
    """
    t0 = time.time()
    # A build reads the scene afresh (split files, frames): a reader of an earlier build
    # may be stale.
    scene = open_scene_of(cfg)
    if cfg.split is None:
        cfg = replace(cfg, split=default_split(scene))
    ctx = open_build(cfg, scene)
    log.info("build-pairs config: %s", json.dumps(cfg.to_dict(), sort_keys=True))
    if cfg.across_sequences and not scene.shared_world:
        raise DatasetError(scene.describe(), "no_shared_world",
                           f"{scene.dataset}: every sequence has its own world frame, so "
                           "pairs across sequences would join unrelated coordinates",
                           "pass --within-sequence, as the cross preset pairs across sequences")
    chosen = selected_sequences(scene, cfg.split, cfg.sequences)
    counts = frame_counts(scene, chosen)  # warns about incomplete sequences before the work
    units = plan_units(ctx, chosen)
    out_scene = Path(cfg.out_dir) / cfg.scene
    out_scene.mkdir(parents=True, exist_ok=True)
    # One build per output scene at a time: a second one would delete the first's
    # temporary shards as "left by a killed run".
    with output_lock(out_scene):
        return _build_locked(ctx, counts, units, out_scene, t0)


def default_split(scene: Scene) -> str:
    """The split a build takes when none is given: ``train`` where the source has one."""
    return "train" if "train" in scene.split_names else "all"


def _build_locked(ctx: BuildContext, counts: list[dict], units: list[Unit], out_scene: Path,
                  t0: float) -> list[Path]:
    cfg = ctx.cfg
    atomic.remove_stale(out_scene)  # left by a killed run
    unlisted = unlisted_shards(cfg, units, out_scene)
    refuse_unlisted(cfg, unlisted, out_scene)
    results, lines = kept_shards(ctx, units, out_scene)
    if len(results) < len(units):
        # Compiled once per machine (on-disk cache), here before any worker starts: the
        # workers then load the cache instead of each compiling the same code.
        took = kernels.ensure_compiled()
        if took > 2.0:
            log.info("compiled the geometry kernels in %.1f s (cached for later builds)",
                     took)
    with worker_pool(cfg) as pool:
        built, cross_drops = _build_units(ctx, units, out_scene, results, lines, pool)
    ordered = [built[u] for u in units]
    # The manifest is shared by every scene of --out: builds of other scenes wait their turn.
    with output_lock(Path(cfg.out_dir), ".manifest.lock", wait_s=120):
        # a run killed while it wrote the manifest left its temporary copy beside it
        atomic.remove_stale(cfg.out_dir, build_manifest.MANIFEST)
        manifest = write_manifest(cfg, ctx.scene, ordered, cross_drops, counts,
                                  time.time() - t0)
        remove_unlisted(unlisted, manifest)
    log.info("wrote %d shards (%d pairs, %d correspondences) and %s",
             len(ordered), sum(r.n_pairs for r in ordered),
             sum(r.n_correspondences for r in ordered), manifest)
    return [Path(r.path) for r in ordered] + [manifest]


def _build_units(ctx: BuildContext, units: list[Unit], out_scene: Path,
                 results: dict[Unit, UnitResult], lines: dict[Unit, list[bytes]],
                 pool) -> tuple[dict[Unit, UnitResult], dict]:
    """Build every unit not in ``results`` (the kept shards) on one pool: the cross pairs'
    fragments first, then the shards. Returns every unit's result and the fragments the
    cross pass dropped."""
    cfg = ctx.cfg
    fused: dict[Unit, tuple[list[Fragment], dict]] = {}
    pools: dict[Unit, str] = {}
    while cfg.pairs == "cross":
        # Cross shards also depend on their pool's fragments: fuse what the shards to
        # build need, then keep only the shards whose pool is what they were made from.
        todo = [u for u in units if u not in results]
        splits = {u.split for u in todo}
        need = [u for u in units if u not in fused and (
            u.split in splits if cfg.across_sequences else
            u.sequence in {t.sequence for t in todo})]
        if need:
            out = run_jobs(cfg, fragments_of_sequence_part,
                           [(cfg, u.sequence, u.start, u.stop) for u in need], "fragments",
                           pool=pool)
            for u, (frags, drops, read) in zip(need, out, strict=True):
                fused[u], lines[u] = (frags, drops), read
        pools = {u: pool_digest([lines[v] for v in pool_of(cfg, u, units)])
                 for u in units if all(v in lines for v in pool_of(cfg, u, units))}
        changed = {u: why for u in results
                   if (why := inputs_changed(results[u], lines[u], pools[u])) is not None}
        for u, why in changed.items():
            log.info("rebuilding %s: %s", out_scene / u.filename, why)
            del results[u]
        if not changed:
            break
    todo = [u for u in units if u not in results]
    # Fragments in unit order, however many passes fused them: the output does not depend
    # on what was kept.
    foreign_by_split: dict[str, list[Fragment]] = {}
    cross_drops = new_dropped()
    for u in (u for u in units if u in fused):
        foreign_by_split.setdefault(u.split, []).extend(fused[u][0])
        cross_drops["fragments"].extend(fused[u][1]["fragments"])
    log.info("%d shards to build, %d already complete", len(todo), len(results))

    def candidates(u: Unit) -> list[Fragment] | None:
        if cfg.pairs != "cross":
            return None
        frags = foreign_by_split.get(u.split, [])
        return frags if cfg.across_sequences else [f for f in frags if f.sequence == u.sequence]

    if pool is not None and cfg.pairs == "own" and by_chunks(len(todo), cfg.workers):
        # Fewer shards than workers: chunks are the units of work, this process writes.
        built = build_by_chunks(ctx, todo, out_scene, pool)
    else:  # each worker builds and writes whole shards
        built = run_jobs(cfg, run_unit, [(cfg, u, out_scene, candidates(u), pools.get(u))
                                         for u in todo], "shards", report=report_unit,
                         pool=pool, in_process=run_units)
    return {**results, **dict(zip(todo, built, strict=True))}, cross_drops
