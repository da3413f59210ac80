"""Progress over a loop: a tqdm bar on a terminal, a log line every N items elsewhere."""

from __future__ import annotations

import logging
import sys
import time
from collections.abc import Iterable, Iterator
from typing import TypeVar

from tqdm import tqdm

log = logging.getLogger(__name__)
T = TypeVar("T")


def progress(items: Iterable[T], total: int, desc: str, every: int = 10,
             unit: str = "pair") -> Iterator[T]:
    """A tqdm bar (items, rate, ETA) on a terminal; otherwise a log line every ``every``
    items with the rate and the time left."""
    if sys.stderr.isatty():
        yield from tqdm(items, total=total, desc=desc, unit=unit, leave=False)
        return
    t0 = time.perf_counter()
    for k, item in enumerate(items, 1):
        yield item
        if k % every == 0 or k == total:
            dt = max(time.perf_counter() - t0, 1e-9)
            log.info("%s: %d/%d %ss, %.1f %ss/min, %.0f s left", desc, k, total, unit,
                     60 * k / dt, unit, dt / k * (total - k))
