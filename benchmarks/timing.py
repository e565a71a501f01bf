"""Shared helpers of the benchmark scripts: repeated timed loops and tables."""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable, Mapping, Sequence


def rate(step: Callable[[], object], seconds: float, repeats: int) -> float:
    """Median over ``repeats`` runs of calls per second of ``step``, each run ``seconds`` long."""
    step()  # warm-up
    rates = []
    for _ in range(repeats):
        calls, start = 0, time.perf_counter()
        while (elapsed := time.perf_counter() - start) < seconds:
            step()
            calls += 1
        rates.append(calls / elapsed)
    return statistics.median(rates)


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[object]]) -> str:
    """A markdown table; floats get three significant figures."""

    def cell(value: object) -> str:
        if isinstance(value, float):
            return f"{value:,.3g}" if abs(value) < 1000 else f"{value:,.0f}"
        return str(value)

    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(cell(value) for value in row) + " |" for row in rows]
    return "\n".join(lines)


class Stopwatch:
    """Accumulates the wall-clock seconds spent inside ``with stopwatch:`` blocks."""

    def __init__(self) -> None:
        self.seconds = 0.0
        self._start = 0.0

    def __enter__(self) -> Stopwatch:
        self._start = time.perf_counter()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.seconds += time.perf_counter() - self._start


def interleaved_rates(
    steps: Mapping[str, Callable[[], object]],
    seconds: float,
    repeats: int,
    clock: Callable[[], float] = time.perf_counter,
) -> dict[str, float]:
    """Median calls per second of each step, the steps timed in turn within every repeat.

    Like :func:`rate`, but a repeat times every step once before the next repeat
    starts, so that a burst of outside load on a shared machine falls on all steps
    alike rather than on the one being timed. ``clock`` measures the time: wall-clock
    by default, ``time.process_time`` for the CPU time of this process alone (the
    time other processes hold the cores does not count).
    """
    for step in steps.values():
        step()  # warm-up
    rates: dict[str, list[float]] = {name: [] for name in steps}
    for _ in range(repeats):
        for name, step in steps.items():
            calls, start = 0, clock()
            while (elapsed := clock() - start) < seconds:
                step()
                calls += 1
            rates[name].append(calls / elapsed)
    return {name: statistics.median(values) for name, values in rates.items()}
