"""The one timer every speed figure uses: best wall time of repeated calls after a warm-up
(the first call pays for allocations, arena growth, kernel packing or a TensorRT engine build;
the best of the rest is the figure least disturbed by other work on a shared machine)."""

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
