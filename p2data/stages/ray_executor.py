"""Build units as Ray tasks (`build-pairs --executor ray`).

Ray is the engine: this module only maps the units that the local executor runs in a
process pool onto Ray tasks, one task per shard, and hands their results back in the
order of the units. Each task writes its shard to the shared output path itself (under a
temporary name, renamed when complete), so shards are byte-for-byte the ones a local build
writes; a task whose worker dies is retried by Ray (``MAX_RETRIES``), which is safe because
a unit rewrites only its own shard.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterator

from p2data.errors import InputError
from p2data.stages.workers import THREAD_VARIABLES

log = logging.getLogger(__name__)

RAY_MISSING = ("the ray executor needs Ray, an optional extra: pip install 'p2data[ray]' "
               "(or pip install ray), or use --executor local")
MAX_RETRIES = 2


def ray_results(cfg, fn: Callable, jobs: list[tuple]) -> Iterator:
    """``fn(*job)`` for every job as a Ray task; yields the results in the order of jobs.

    Joins ``cfg.ray_address`` when given, else starts a local Ray instance with
    ``cfg.workers`` CPUs (and shuts it down when done).

    Raises:
        ValueError: Ray is not installed (the message says how to install it).
    """
    try:
        import ray
    except ImportError:
        raise InputError(RAY_MISSING) from None
    started = not ray.is_initialized()
    if started:
        # One thread per task, as in the local pool's workers.
        env = {"env_vars": {v: "1" for v in THREAD_VARIABLES}}
        if cfg.ray_address:
            ray.init(address=cfg.ray_address, runtime_env=env, log_to_driver=False)
        else:
            ray.init(num_cpus=cfg.workers, include_dashboard=False, runtime_env=env,
                     log_to_driver=False)
        log.info("ray: %s", ray.cluster_resources())
    try:
        task = ray.remote(num_cpus=1, max_retries=MAX_RETRIES)(fn)
        refs = [task.remote(*job) for job in jobs]
        for ref in refs:
            yield ray.get(ref)
    finally:
        if started:
            ray.shutdown()
