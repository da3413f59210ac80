"""Progress of every long loop, one way for every command: a tqdm bar on a terminal, a log
line with the rate and the time left every N items elsewhere (a log file, CI, a pipe), and
nothing with ``-q`` (when this module's logger does not log INFO).

    for item in progress(items, len(items), "eval"):
        ...

    with Progress(total, "train", unit="step", initial=step) as bar:
        ...
        bar.update(loss=f"{loss:.3f}")  # shown on the bar and in the log lines
"""

from __future__ import annotations

import logging
import sys
import time
from collections.abc import Iterable, Iterator
from typing import TypeVar

from tqdm import tqdm

log = logging.getLogger(__name__)
T = TypeVar("T")


class Progress:
    """Progress over ``total`` items of ``unit``.

    Args:
        total: items expected; desc: what is counted (the bar's and log lines' label).
        every: without a terminal, a log line every this many items (and at the last).
        initial: items already done (a resumed run).
        quiet: report nothing (e.g. the other processes of a distributed run).
    """

    def __init__(self, total: int, desc: str, unit: str = "pair", every: int = 10,
                 initial: int = 0, quiet: bool = False) -> None:
        self.total, self.desc, self.unit, self.every = total, desc, unit, every
        self.done, self.start = initial, initial
        self.quiet = quiet or not log.isEnabledFor(logging.INFO)
        self.bar = None if self.quiet or not sys.stderr.isatty() else tqdm(
            total=total, initial=initial, desc=desc, unit=unit, leave=False)
        self.t0 = time.perf_counter()

    def update(self, n: int = 1, **postfix: str) -> None:
        """``n`` more items done; ``postfix``: values shown beside the count."""
        self.done += n
        if self.quiet:
            return
        if self.bar is not None:
            self.bar.update(n)
            if postfix:
                self.bar.set_postfix(postfix, refresh=False)
            return
        if (self.done - self.start) % self.every and self.done != self.total:
            return
        dt = max(time.perf_counter() - self.t0, 1e-9)
        rate = (self.done - self.start) / dt
        left = (self.total - self.done) / rate if rate > 0 else float("nan")
        extra = "".join(f", {k} {v}" for k, v in postfix.items())
        log.info("%s: %d/%d %ss, %.1f %ss/min, %.0f s left%s", self.desc, self.done,
                 self.total, self.unit, 60 * rate, self.unit, left, extra)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def progress(items: Iterable[T], total: int, desc: str, every: int = 10,
             unit: str = "pair") -> Iterator[T]:
    """``items``, reporting as a :class:`Progress` does."""
    with Progress(total, desc, unit, every) as bar:
        for item in items:
            yield item
            bar.update()


class ByteProgress:
    """Bytes of one transfer (a download): a tqdm bar with the rate and the time left on a
    terminal; elsewhere a log line every 10 s or 10 % of ``total``; nothing with ``-q``.

    Args:
        desc: what is transferred; total: its bytes (None: unknown); initial: bytes
        already there (a resumed download).
    """

    def __init__(self, desc: str, total: int | None, initial: int = 0) -> None:
        self.desc, self.total, self.done, self.start = desc, total, initial, initial
        self.quiet = not log.isEnabledFor(logging.INFO)
        self.bar = None if self.quiet or not sys.stderr.isatty() else tqdm(
            total=total, initial=initial, desc=desc, unit="B", unit_scale=True,
            unit_divisor=1024, leave=False)
        self.t0 = self.t_last = time.perf_counter()
        self.share_last = 0.0

    def update(self, n: int) -> None:
        self.done += n
        if self.quiet:
            return
        if self.bar is not None:
            self.bar.update(n)
            return
        now = time.perf_counter()
        share = self.done / self.total if self.total else 0.0
        if now - self.t_last < 10 and share - self.share_last < 0.1:
            return
        self.t_last, self.share_last = now, share
        rate = (self.done - self.start) / max(now - self.t0, 1e-9)
        left = (self.total - self.done) / rate if self.total and rate > 0 else float("nan")
        of = f" of {self.total / 1e6:.1f}" if self.total else ""
        log.info("%s: %.1f%s MB, %.1f MB/s, %.0f s left", self.desc, self.done / 1e6, of,
                 rate / 1e6, left)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()

    def __enter__(self) -> ByteProgress:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
