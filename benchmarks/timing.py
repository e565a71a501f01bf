"""Shared helpers of the benchmark scripts: repeated timed loops and tables."""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable, Sequence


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
