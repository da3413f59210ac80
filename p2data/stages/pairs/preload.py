"""Imported once by the forkserver of a build's worker pool (p2data.stages.pairs.run):
single-threaded libraries, the build's modules and its compiled kernels loaded, so every
worker forked from it starts with them instead of importing and loading them itself."""

from p2data.stages.workers import pin_threads

pin_threads()

from p2data.geometry import kernels  # noqa: E402 - after the thread pools are pinned
from p2data.stages.pairs import chunks, write  # noqa: E402,F401 - what workers run

kernels.warm_up()  # from numba's on-disk cache (the main process compiled it)
