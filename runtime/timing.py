"""The one timer every speed figure uses: best wall time of repeated calls after a warm-up
(the first call pays for allocations, arena growth, kernel packing or a TensorRT engine build;
the best of the rest is the figure least disturbed by other work on a shared machine).

``best_of`` times one callable; ``interleaved_best_of`` times several that are to be compared."""

from __future__ import annotations

import math
import time
from typing import Any, Callable


def best_of(fn: Callable[[], Any], repeats: int, warmup: int = 1) -> float:
    """Best wall time in seconds of ``repeats`` calls of fn after ``warmup`` untimed calls."""
    for _ in range(warmup):
        fn()
    best = math.inf
    for _ in range(max(1, int(repeats))):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def interleaved_best_of(fns: dict[str, Callable[[], Any]], repeats: int, warmup: int = 1
                        ) -> dict[str, float]:
    """Best wall time in seconds of each named callable, timed in rounds A, B, A, B, ...

    Why interleave: the load of a shared machine drifts over seconds (another job starts, the
    CPU clocks down), so timing all of A and then all of B would fold that drift into the
    comparison; in rounds, each candidate sees the same load as the others. ``warmup`` untimed
    calls of each (in the same order) come first, then ``repeats`` rounds that time every
    callable once; each name maps to its best round.
    """
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    best = {name: math.inf for name in fns}
    for _ in range(max(1, int(repeats))):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            best[name] = min(best[name], time.perf_counter() - t0)
    return best
