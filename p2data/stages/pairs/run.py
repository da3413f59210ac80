"""Running a build's units: in this process, on a local pool of worker processes, or as
Ray tasks (:mod:`p2data.stages.ray_executor`). The output does not depend on which, nor on
the number of workers.

The local pool starts once per build (:func:`worker_pool`): its workers are forked from a
forkserver that imported the build's modules and loaded the compiled kernels once
(:mod:`p2data.stages.pairs.preload`), so a worker starts in milliseconds, not seconds. With
at least as many shards to build as workers, every worker builds and writes whole shards
itself (temporary name, renamed when complete) and this process only collects their
summaries; with fewer, chunks are the units of work and this process writes the shards
(:func:`build_by_chunks`), so two workers stay busy on one shard.
"""

from __future__ import annotations

import logging
from collections import deque
from collections.abc import Iterator
from concurrent.futures import Executor, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from itertools import islice
from multiprocessing import get_context
from pathlib import Path

from p2data.config import BuildPairsConfig
from p2data.errors import WorkerLost
from p2data.progress import Progress, progress
from p2data.settings import env_choice
from p2data.stages.pairs.chunks import label_chunk
from p2data.stages.pairs.context import BuildContext, init_worker
from p2data.stages.pairs.plan import Unit, unit_chunks
from p2data.stages.pairs.write import UnitResult, write_shard
from p2data.stages.ray_executor import ray_results
from p2data.stages.workers import pin_threads

log = logging.getLogger(__name__)

#: What the forkserver imports before it forks the workers.
PRELOAD = "p2data.stages.pairs.preload"



def worker_start() -> str:
    """How the workers start, ``P2DATA_WORKER_START`` (bench/build_pairs.py measures both):
    ``forkserver`` (default) or ``spawn`` (each worker imports the modules and loads the
    kernels itself). Neither changes the output."""
    return env_choice("P2DATA_WORKER_START", "forkserver", ("forkserver", "spawn"))


def build_units() -> str:
    """What the workers of an ``own`` build get, ``P2DATA_BUILD_UNITS``: ``auto`` (whole
    shards when there are at least as many as workers, else chunks), ``shards`` or
    ``chunks``. Does not change the output."""
    return env_choice("P2DATA_BUILD_UNITS", "auto", ("auto", "shards", "chunks"))


def process_pool(workers: int, cfg: BuildPairsConfig | None = None) -> ProcessPoolExecutor:
    """A pool of single-threaded workers (N workers on N cores, not N x (BLAS + OpenMP)
    threads) forked from a forkserver with the build's modules and kernels loaded. Not
    plain fork: this process may hold open3d's and OpenMP's threads, which do not survive
    fork; the forkserver is a fresh process that never imports open3d."""
    start = worker_start()
    mp = get_context(start)
    if start == "forkserver":
        mp.set_forkserver_preload([PRELOAD])
    if cfg is None:
        return ProcessPoolExecutor(max_workers=workers, mp_context=mp, initializer=pin_threads)
    # Each worker makes the build's context (its scene reader) once, as it starts.
    return ProcessPoolExecutor(max_workers=workers, mp_context=mp, initializer=init_worker,
                               initargs=(cfg,))


def by_chunks(n_shards: int, workers: int) -> bool:
    """Whether a local ``own`` build's workers label chunks (and this process writes the
    shards) rather than build whole shards: when there are fewer shards than workers."""
    units = build_units()
    return units == "chunks" or (units == "auto" and n_shards < workers)


@contextmanager
def worker_pool(cfg: BuildPairsConfig) -> Iterator[Executor | None]:
    """The local pool of a build (None: one worker, or the Ray executor), shut down at the
    end; a worker that dies (killed, out of memory) ends the build with :class:`WorkerLost`
    (complete shards are kept)."""
    if cfg.executor != "local" or cfg.workers == 1:
        yield None
        return
    pool = process_pool(cfg.workers, cfg)
    try:
        yield pool
    except BrokenProcessPool as e:
        raise WorkerLost(
            f"{cfg.out_dir}/{cfg.scene}: a build worker died ({e}: killed, or out of "
            "memory?); the complete shards are kept and a re-run resumes from them") from e
    finally:
        pool.shutdown(cancel_futures=True)


def run_jobs(cfg: BuildPairsConfig, fn, jobs: list[tuple], desc: str, report=None,
             pool: Executor | None = None, in_process=None) -> list:
    """Run ``fn(*job)`` for every job, in order of jobs: on ``pool`` when given, as Ray
    tasks with the Ray executor, else in this process (``in_process(jobs)``, when given:
    an iterator of the same results, in order, e.g. the jobs as one pipeline).

    ``report(result)``, if given, is a line logged as each job finishes (a shard's counts);
    the jobs' progress goes through p2data.progress.
    """
    if not jobs:
        return []
    out = []
    if cfg.executor == "ray":
        results = ray_results(cfg, fn, jobs)
    elif pool is None or len(jobs) == 1:
        results = in_process(jobs) if in_process is not None else (fn(*j) for j in jobs)
    else:
        results = (f.result() for f in [pool.submit(fn, *j) for j in jobs])
    # with a report line per job, the log's rate line comes once, at the end
    every = len(jobs) if report is not None else 1
    for r in progress(results, len(jobs), desc, every=every, unit=desc.rstrip("s")):
        out.append(r)
        if report is not None:
            log.info("%s (%d/%d)", report(r), len(out), len(jobs))
    return out


def build_by_chunks(ctx: BuildContext, todo: list[Unit], out_scene: Path,
                    pool: Executor) -> list[UnitResult]:
    """``own`` units on a local pool, with chunks (``frames_per_fragment`` frames) as the
    units of work: the workers label chunks, this process writes each shard as its chunks
    arrive, in order. For builds with fewer shards than workers: 2 workers stay busy on a
    single 100-frame shard. Same shards as :func:`run_unit`."""
    cfg = ctx.cfg
    chunks_of = [unit_chunks(ctx, u) for u in todo]
    jobs = [(todo[k].sequence, a, idx) for k, cs in enumerate(chunks_of) for a, idx in cs]
    bar = Progress(len(jobs), "chunks", unit="chunk", every=max(1, len(jobs) // 10))
    try:
        stream = ordered_chunks(pool, cfg, jobs, window=4 * cfg.workers, bar=bar)
        out = []
        for k, u in enumerate(todo):
            out.append(write_shard(ctx, u, out_scene,
                                   (next(stream) for _ in range(len(chunks_of[k])))))
            log.info("%s (%d/%d)", report_unit(out[-1]), k + 1, len(todo))
        return out
    finally:
        bar.close()


def ordered_chunks(pool, cfg: BuildPairsConfig, jobs: list[tuple], window: int, bar) -> Iterator:
    """label_chunk results in the order of jobs, at most ``window`` submitted ahead (so
    memory is bounded however long the build)."""
    pending: deque = deque()
    it = iter(jobs)
    for job in islice(it, window):
        pending.append(pool.submit(label_chunk, cfg, *job))
    while pending:
        fut = pending.popleft()
        job = next(it, None)
        if job is not None:
            pending.append(pool.submit(label_chunk, cfg, *job))
        result = fut.result()
        bar.update()
        yield result


def report_unit(r: UnitResult) -> str:
    b = r.build or {}
    return (f"{r.path}: {r.n_pairs} pairs, {r.n_correspondences} correspondences in "
            f"{b.get('seconds', 0):.1f} s")
