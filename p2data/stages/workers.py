"""Set-up of build worker processes (imported before numpy / OpenCV / open3d in them)."""

from __future__ import annotations

import os

#: Thread-pool variables of the BLAS / OpenMP runtimes numpy, OpenCV and open3d load.
THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
                    "NUMEXPR_NUM_THREADS", "VECLIB_MAXIMUM_THREADS")


def pin_threads() -> None:
    """Make this process single-threaded: N workers use N cores, and their results do not
    depend on how many threads a library would pick.

    Runs as the pool's initializer, before the first task is unpickled and so before its
    modules import numpy; OpenCV's own pool is set explicitly as well.
    """
    for name in THREAD_VARIABLES:
        os.environ[name] = "1"
    import cv2

    cv2.setNumThreads(1)
