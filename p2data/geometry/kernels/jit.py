"""How the compiled kernels are built: numba's njit with an on-disk cache, or nothing
(``P2DATA_KERNELS=numpy``, or numba missing: the numpy reference code runs)."""

from __future__ import annotations

from p2data.settings import env_choice

try:
    import numba
except ImportError:  # numba is a dependency; this keeps a broken install usable
    numba = None

#: The modes of ``P2DATA_KERNELS``: the compiled kernels (default) or the numpy reference.
MODES = ("numba", "numpy")


def mode() -> str:
    """``P2DATA_KERNELS``: ``numba`` (default) or ``numpy`` (the reference code)."""
    return env_choice("P2DATA_KERNELS", "numba", MODES)


def enabled() -> bool:
    """Whether the compiled kernels run (numba importable and not switched off)."""
    return numba is not None and mode() == "numba"


def numba_version() -> str | None:
    return None if numba is None else numba.__version__


def jit(fn):
    if numba is None:
        return fn
    # error_model="numpy": 0/0 gives NaN as in numpy (no ZeroDivisionError).
    return numba.njit(cache=True, nogil=True, error_model="numpy")(fn)
