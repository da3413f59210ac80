"""Writing a build's shards: one unit's shard from its chunks' results, atomically (a
temporary name, renamed when complete), and the summary of a complete shard a re-run
keeps."""

from __future__ import annotations

import hashlib
import logging
import os
import queue
import resource
import threading
import time
from collections import Counter, deque
from collections.abc import Iterable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

import p2data
from p2data import atomic, schema
from p2data.config import BuildPairsConfig
from p2data.errors import WriteError
from p2data.settings import env_choice
from p2data.stages.pairs.chunks import (
    ChunkResult,
    Fragment,
    labelled_chunks,
    labelled_items,
    new_dropped,
)
from p2data.stages.pairs.context import BuildContext, context
from p2data.stages.pairs.plan import Unit, unit_chunks

log = logging.getLogger(__name__)

#: Separates a cross shard's own lines from its pool's digest.
POOL = b"candidate fragments:"


def shard_digest(own_lines: list[bytes], pool: str | None) -> str:
    """A shard's ``input_digest``: sha256 over its frames' lines, then (``cross`` pairs) the
    digest of the candidate fragments' frames (:func:`pool_digest`)."""
    h = hashlib.sha256()
    for line in own_lines:
        h.update(line)
    if pool is not None:
        h.update(POOL + pool.encode())
    return h.hexdigest()


@dataclass
class UnitResult:
    """What a unit wrote (or found already written)."""

    path: str
    sequence: str
    split: str
    part: int
    frame_range: tuple[int, int]
    n_fragments: int
    n_pairs: int
    n_correspondences: int
    input_digest: str
    dropped: dict = field(default_factory=dict)
    skipped_existing: bool = False
    #: wall and CPU seconds of the unit, peak RSS (MB) of the process that built it so far
    build: dict | None = None


def run_unit(cfg: BuildPairsConfig, unit: Unit, out_scene: Path,
             foreign: list[Fragment] | None = None, pool: str | None = None) -> UnitResult:
    """Build one shard in this process (a job). ``foreign``: candidate fragments for
    ``cross``; ``pool``: the digest of their frames (p2data.stages.pairs.keep.pool_digest)."""
    ctx = context(cfg)
    chunks = labelled_chunks(ctx, unit.sequence, unit_chunks(ctx, unit), foreign,
                             threaded=build_threads(cfg))
    return write_shard(ctx, unit, out_scene, chunks, pool)


def run_units(jobs: list[tuple]) -> Iterator[UnitResult]:
    """:func:`run_unit` of each job in this process, in order. With build threads
    (:func:`build_threads`) the units are one pipeline: a thread reads frames ahead (across
    units), this thread labels, and one writing thread writes each shard, closes and
    renames it while the next unit is labelled (closing a shard and starting the next
    were 1.2 s of a 10-shard 1000-frame build: docs/benchmarks.md). The shards are those
    of :func:`run_unit`."""
    if not jobs:
        return
    cfg = jobs[0][0]
    if not build_threads(cfg):
        for job in jobs:
            yield run_unit(*job)
        return
    ctx = context(cfg)
    plans = [unit_chunks(ctx, unit) for _, unit, _, _, _ in jobs]
    items = [(unit.sequence, a, idx, foreign)
             for (_, unit, _, foreign, _), plan in zip(jobs, plans, strict=True)
             for a, idx in plan]
    chunks = labelled_items(ctx, items, threaded=True)
    done: deque = deque()
    stop = threading.Event()  # a shard failed: write no later one
    with ThreadPoolExecutor(1, thread_name_prefix="shard-writer") as shards:
        try:
            for (_, unit, out_scene, _, pool), plan in zip(jobs, plans, strict=True):
                feed = _Feed(WRITES_QUEUED)
                done.append(shards.submit(_write_in_turn, stop, ctx, unit, out_scene, feed,
                                          pool))
                for _ in plan:
                    feed.put(next(chunks), done)
                feed.put(_Feed.END, done)
                while done and done[0].done():
                    yield done.popleft().result()
        except BaseException as e:
            stop.set()
            if done:
                feed.fail(e)  # the shard being written is discarded, then this is raised
            chunks.close()
            raise
        while done:
            yield done.popleft().result()


def _write_in_turn(stop: threading.Event, ctx: BuildContext, unit: Unit, out_scene: Path,
                   feed, pool: str | None) -> UnitResult:
    """:func:`write_shard` of :func:`run_units`' writing thread, unless a shard before it
    failed (then its chunks are not waited for: the build is ending with that error)."""
    if stop.is_set():
        raise _Skipped(f"{out_scene / unit.filename}: not written, a shard before it failed")
    try:
        return write_shard(ctx, unit, out_scene, feed, pool, threaded=False)
    except BaseException:
        stop.set()
        raise


class _Skipped(Exception):
    """A shard :func:`run_units` did not write because one before it failed (the build
    raises that one's error)."""


class _Feed:
    """Chunk results handed to :func:`write_shard` in another thread: a bounded queue that
    ends with END, or raises the error the labelling raised (the shard is discarded)."""

    END = object()

    def __init__(self, size: int) -> None:
        self.q: queue.Queue = queue.Queue(size)

    def put(self, item, writers: Iterable[Future]) -> None:
        """Queue ``item``; if a shard's writing failed meanwhile (this one's or the one
        before, still closing), raise its error here."""
        while True:
            for w in writers:
                if w.done() and w.exception() is not None:
                    w.result()  # raises the writer's error
            try:
                self.q.put(item, timeout=0.5)
                return
            except queue.Full:
                continue

    def fail(self, error: BaseException) -> None:
        # never blocks: the writer either takes the queue's items or has stopped
        while True:
            try:
                self.q.put_nowait(_Failed(error))
                return
            except queue.Full:
                try:
                    self.q.get_nowait()
                except queue.Empty:
                    pass

    def __iter__(self):
        while True:
            item = self.q.get()
            if item is self.END:
                return
            if isinstance(item, _Failed):
                raise item.error
            yield item


@dataclass
class _Failed:
    error: BaseException


def build_threads(cfg: BuildPairsConfig) -> bool:
    """Whether a worker reads the next chunk's frames and writes the last chunk's pairs in
    threads beside the labelling (the bytes are the same either way). P2DATA_BUILD_THREADS:
    auto (default) when the machine has more cores than the build has workers (measured on
    2 cores: one worker 1.55x faster with them, two workers 8 % slower; docs/benchmarks.md),
    1 always, 0 never."""
    how = env_choice("P2DATA_BUILD_THREADS", "auto", ("auto", "1", "0"))
    return how == "1" or (how == "auto" and (os.cpu_count() or 1) > cfg.workers)


#: Chunks labelled and waiting for the writer thread at most: a queue evens out chunks
#: that take the writer longer than the labelling (measured: 1000 real frames, 1 worker,
#: 21.3 -> 20.4 s against one; docs/benchmarks.md).
WRITES_QUEUED = 3


def write_shard(ctx: BuildContext, unit: Unit, out_scene: Path,
                chunks: Iterable[ChunkResult], pool: str | None = None,
                threaded: bool | None = None) -> UnitResult:
    """Write a unit's shard from its chunks' results (in chunk order), atomically.
    ``threaded``: write each chunk in a thread while the next ones are labelled (default:
    :func:`build_threads`); False where this already runs beside the labelling."""
    scene, cfg = ctx.scene, ctx.cfg
    final = out_scene / unit.filename
    tmp = atomic.temporary_path(final)
    dropped = new_dropped()
    lines: list[bytes] = []
    pair_drops: Counter = Counter()
    work = {"seconds": 0.0, "cpu_seconds": 0.0, "peak_rss_mb": 0.0}
    attrs = {
        "dataset": schema.dataset_attr(scene.dataset, scene.known_scene()),
        "scene": cfg.scene, "sequence": unit.sequence, "split": unit.split, "part": unit.part,
        "frame_range": np.array([unit.start, unit.stop], np.int64),
        "config": cfg.data_dict(),
        "created_with": f"p2data {p2data.__version__}",
        "safe_radius_px": float(cfg.safe_radius_px), "safe_radius_m": float(cfg.safe_radius_m),
        "calibration": scene.calibration_dict(),
        "depth_units_per_m": float(scene.depth_units_per_m),
    }
    writer = None
    # Chunks are written in a thread while the next ones are labelled (h5py's filters run
    # without the GIL), up to WRITES_QUEUED waiting; the bytes are those of one thread:
    # chunks are written in order, one at a time (build_threads: when there are spare cores).
    threaded = build_threads(cfg) if threaded is None else threaded
    thread = ThreadPoolExecutor(1, thread_name_prefix="shard-writer") if threaded else None
    try:
        writer = schema.ShardWriter(tmp, attrs, (scene.height, scene.width))
        rows: dict[tuple[str, int], int] = {}

        def write(c: ChunkResult) -> None:
            # Only the writing is timed here: the chunk's own work is in its result.
            t0, c0 = time.perf_counter(), time.thread_time()
            for p in c.pairs:
                if p.fragment not in rows:
                    f = c.fragments[p.fragment]
                    rows[p.fragment] = writer.add_fragment(f.points, f.colors, f.T_world_fragment,
                                                           f.source_frames, f.sequence)
                writer.add_pair(p.frame_index, rows[p.fragment], p.K, p.T_world_camera, p.image,
                                None, p.overlap, p.pixel, p.point, p.depth_residual,
                                p.image_name, p.timestamp_s, p.image_encoded,
                                depth_units=p.depth, pixel_units_per_px=p.pixel_units_per_px,
                                residual_units_per_m=p.residual_units_per_m)
            work["seconds"] += time.perf_counter() - t0
            work["cpu_seconds"] += time.thread_time() - c0

        pending: list = []
        for c in chunks:  # the next chunks are labelled while these are written
            lines += c.digest_lines
            for k in ("frames", "fragments"):
                dropped[k].extend(c.dropped[k])
            pair_drops.update(c.pair_drops)
            work["seconds"] += c.seconds
            work["cpu_seconds"] += c.cpu_seconds
            work["peak_rss_mb"] = max(work["peak_rss_mb"], c.peak_rss_mb)
            if thread is None:
                write(c)
                continue
            while len(pending) >= WRITES_QUEUED:
                pending.pop(0).result()
            pending.append(thread.submit(write, c))  # one thread: written in chunk order
        for p in pending:
            p.result()
        dropped["pairs"] = [{"reason": r, "count": c} for r, c in sorted(pair_drops.items())
                            if c]
        writer.set_attr("dropped", dropped)
        input_digest = shard_digest(lines, pool)
        writer.set_attr("input_digest", input_digest)
        n = (writer.n_fragments, writer.n_pairs, writer.n_corr)
        writer.close()
        atomic.commit(tmp, final)
    except OSError as e:
        # h5py's errors (disk full, quota, read-only) do not say which file: name it.
        _stop(thread)  # the write in flight ends before the file is closed
        _discard(writer, tmp)
        why = " ".join(str(e).split())  # HDF5's messages hold newlines: one line
        raise WriteError(e.errno, f"{final}: the shard could not be written ({why}); the "
                         "complete shards are kept and a re-run resumes from them") from e
    except BaseException:
        _stop(thread)
        _discard(writer, tmp)
        raise
    finally:
        _stop(thread)
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    build = {"seconds": round(work["seconds"], 3), "cpu_seconds": round(work["cpu_seconds"], 3),
             "peak_rss_mb": round(max(work["peak_rss_mb"], rss), 1)}
    return UnitResult(str(final), unit.sequence, unit.split, unit.part, (unit.start, unit.stop),
                      *n, input_digest, dropped, build=build)


def _stop(thread: ThreadPoolExecutor | None) -> None:
    """Wait for the writer thread's chunk in flight (its error, if any, was raised by
    ``result()`` or is moot beside the one being raised)."""
    if thread is not None:
        thread.shutdown(wait=True)


def _discard(writer, tmp: Path) -> None:
    """Close and remove a shard that is not complete (best effort: the disk may be full)."""
    try:
        if writer is not None:
            writer.abandon()
    except Exception:  # noqa: BLE001 - the original error is what the user must see
        log.debug("closing %s failed", tmp, exc_info=True)
    tmp.unlink(missing_ok=True)
