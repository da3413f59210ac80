"""What every command shares: logging set-up and turning input errors into clean exits."""

from __future__ import annotations

import functools
import logging
import sys

import click

from p2data.errors import DatasetError
from p2data.schema import FormatVersionError

#: Exit code for bad input or usage (1 is "ran, found problems").
EXIT_BAD_INPUT = 2


def setup_logging(verbose: int, quiet: int) -> None:
    """-v: debug, default: info, -q: warnings only, -qq: errors only."""
    level = logging.INFO - 10 * verbose + 10 * quiet
    logging.basicConfig(
        level=max(logging.DEBUG, min(level, logging.CRITICAL)),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        datefmt="%H:%M:%S",
        stream=sys.stderr,
    )


def verbosity_options(f):
    """Add -v/-q to a command."""
    f = click.option("-q", "--quiet", count=True, help="Less logging (repeatable).")(f)
    f = click.option("-v", "--verbose", count=True, help="More logging (repeatable).")(f)
    return f


def fail_cleanly(f):
    """Report DatasetError / FileExistsError / ValueError as one line and exit 2."""

    @functools.wraps(f)
    def wrapper(*args, **kwargs):
        try:
            return f(*args, **kwargs)
        except (DatasetError, FileExistsError, FormatVersionError, ValueError, OSError) as e:
            click.echo(f"error: {e}", err=True)
            sys.exit(EXIT_BAD_INPUT)

    return wrapper
