"""Running a build's units: in this process, on a local process pool (chunks as the units
of work, shards written here in order), or as Ray tasks (:mod:`p2data.stages.ray_executor`).
The output does not depend on which, nor on the number of workers."""

from __future__ import annotations

import logging
from collections import deque
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor
from itertools import islice
from multiprocessing import get_context
from pathlib import Path

from tqdm import tqdm

from p2data.config import BuildPairsConfig
from p2data.stages.build.chunks import label_chunk
from p2data.stages.build.plan import Unit, unit_chunks
from p2data.stages.build.write import UnitResult, write_shard
from p2data.stages.ray_executor import ray_results
from p2data.stages.workers import pin_threads

log = logging.getLogger(__name__)

def process_pool(workers: int):
    # spawn, not fork: open3d and OpenMP do not survive fork reliably. Each worker runs
    # single-threaded (pin_threads): N workers on N cores, not N x (BLAS + OpenMP) threads.
    return ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn"),
                               initializer=pin_threads)


def run_jobs(cfg: BuildPairsConfig, fn, jobs: list[tuple], desc: str, report=None) -> list:
    """Run ``fn(*job)`` for every job, in order of jobs, with a pool when workers > 1.

    ``report(result)``, if given, is a line logged as each job finishes (the progress of a
    build that is not on a terminal, where tqdm draws no bar).
    """
    if not jobs:
        return []
    out = []
    if cfg.executor == "ray":
        results, pool = ray_results(cfg, fn, jobs), None
    elif cfg.workers == 1 or len(jobs) == 1:
        results = (fn(*j) for j in jobs)
        pool = None
    else:
        pool = process_pool(min(cfg.workers, len(jobs)))
        results = (f.result() for f in [pool.submit(fn, *j) for j in jobs])
    try:
        for r in tqdm(results, total=len(jobs), desc=desc, disable=None, leave=False):
            out.append(r)
            if report is not None:
                log.info("%s (%d/%d)", report(r), len(out), len(jobs))
    finally:
        if pool is not None:
            pool.shutdown(cancel_futures=True)
    return out


def build_by_chunks(cfg: BuildPairsConfig, todo: list[Unit], out_scene: Path
                     ) -> list[UnitResult]:
    """``own`` units on a local pool, with chunks (``frames_per_fragment`` frames) as the
    units of work: the workers label chunks, this process writes each shard as its chunks
    arrive, in order. A shard is a file layout, not the unit of work, so 2 workers stay
    busy on a single 100-frame shard. Same shards as :func:`run_unit`."""
    chunks_of = [unit_chunks(cfg, u) for u in todo]
    jobs = [(todo[k].sequence, a, idx) for k, cs in enumerate(chunks_of) for a, idx in cs]
    pool = process_pool(min(cfg.workers, max(1, len(jobs))))
    bar = tqdm(total=len(jobs), desc="chunks", disable=None, leave=False)
    try:
        stream = ordered_chunks(pool, cfg, jobs, window=4 * cfg.workers, bar=bar)
        out = []
        for k, u in enumerate(todo):
            out.append(write_shard(cfg, u, out_scene,
                                   (next(stream) for _ in range(len(chunks_of[k])))))
            log.info("%s (%d/%d)", report_unit(out[-1]), k + 1, len(todo))
        return out
    finally:
        bar.close()
        pool.shutdown(cancel_futures=True)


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
