"""Settings read from the environment (benchmarks' switches, the kernels' reference mode):
read when used, not at import, and checked there, so a bad value is one clear line (an
:class:`~p2data.errors.InputError` naming the variable and its allowed values) from the
command that uses it, not an import failure of every command. A leaf."""

from __future__ import annotations

import os

from p2data.errors import InputError


def env_choice(name: str, default: str, allowed: tuple[str, ...]) -> str:
    """The value of the environment variable ``name`` (``default`` when unset), one of
    ``allowed`` (compared lower-case, without surrounding spaces)."""
    value = os.environ.get(name, default).strip().lower()
    if value not in allowed:
        raise InputError(f"environment variable {name}={os.environ.get(name)!r}: must be one "
                         f"of {', '.join(allowed)} (unset: {default})")
    return value
