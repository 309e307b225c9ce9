"""runtime.timing: the one timer, and its interleaved form for comparing candidates."""

from __future__ import annotations

import itertools

from nerdf.runtime import timing
from nerdf.runtime.timing import best_of, interleaved_best_of


def fake_clock(monkeypatch, durations):
    """perf_counter that advances by the next of ``durations`` on every second reading (so each
    timed call takes that long)."""
    now = [0.0]
    steps = iter(durations)
    reads = itertools.count()

    def perf_counter():
        if next(reads) % 2 == 1:
            now[0] += next(steps)
        return now[0]

    monkeypatch.setattr(timing.time, "perf_counter", perf_counter)


def test_best_of_returns_the_minimum_after_warmup(monkeypatch):
    calls = []
    fake_clock(monkeypatch, [3.0, 1.0, 2.0])
    assert best_of(lambda: calls.append(1), repeats=3, warmup=2) == 1.0
    assert len(calls) == 5


def test_interleaved_best_of_calls_in_rounds_and_keeps_each_minimum(monkeypatch):
    order = []
    fns = {name: (lambda n=name: order.append(n)) for name in ("a", "b", "c")}
    # timed rounds: a=5 b=1 c=4 | a=2 b=3 c=4 | a=9 b=2 c=0.5
    fake_clock(monkeypatch, [5, 1, 4, 2, 3, 4, 9, 2, 0.5])
    best = interleaved_best_of(fns, repeats=3, warmup=1)
    assert best == {"a": 2, "b": 1, "c": 0.5}
    assert order == ["a", "b", "c"] * 4  # one warm-up round, then three timed rounds


def test_interleaved_best_of_without_warmup_times_at_least_once(monkeypatch):
    order = []
    fake_clock(monkeypatch, [1.0, 2.0])
    best = interleaved_best_of({"x": lambda: order.append("x"), "y": lambda: order.append("y")},
                               repeats=0, warmup=0)
    assert best == {"x": 1.0, "y": 2.0}
    assert order == ["x", "y"]
