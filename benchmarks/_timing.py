"""Timing that holds under load, shared by the benchmark scripts.

The methods of one comparison are called round-robin, one call each per round, with the order reversed every
other round, so a burst of load from other jobs hits every method alike. Results are medians with the
p10-p90 spread; each comparison prints one line a script can parse:

    RATIO <what> <fast>/<base> <x>x p10-p90 <lo>-<hi> rounds=<n> load=<1-min load average before>-<after>

where x is the median over rounds of base time / fast time (the speed-up; > 1 means fast is faster), and
p10-p90 is the spread of those per-round ratios.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Mapping, Sequence

import numpy as np


def load() -> float:
    """The 1-minute load average (runnable processes; compare with the core count)."""
    return os.getloadavg()[0]


def load_note() -> str:
    """One line on the machine's load when a benchmark starts: other jobs make every figure slower, and
    2-thread timings of small ops far slower (a thread of each OpenMP region waits for a core)."""
    cores, now = len(os.sched_getaffinity(0)), load()
    busy = " -- other jobs are running: compare only ratios, or rerun when quiet" if now > cores - 0.5 else ""
    return f"load {now:.1f} on {cores} cores{busy}"


def interleave(fns: Mapping[str, Callable[[], object]], rounds: int, warmup: int = 1) -> dict[str, list[float]]:
    """{name: [seconds per call, one per round]}: each round calls every fn once, in alternating order."""
    names = list(fns)
    for _ in range(warmup):
        for name in names:
            fns[name]()
    times: dict[str, list[float]] = {name: [] for name in names}
    for r in range(rounds):
        for name in names if r % 2 == 0 else reversed(names):
            t0 = time.perf_counter()
            fns[name]()
            times[name].append(time.perf_counter() - t0)
    return times


def spread(values: Sequence[float]) -> tuple[float, float, float]:
    """(median, p10, p90)."""
    v = np.asarray(values, dtype=float)
    return float(np.median(v)), float(np.percentile(v, 10)), float(np.percentile(v, 90))


def paired_ratios(base: Sequence[float], fast: Sequence[float]) -> np.ndarray:
    """Per-round base / fast (rounds are paired: both ran in the same round, under the same load)."""
    return np.asarray(base, dtype=float) / np.asarray(fast, dtype=float)


def ratio_line(
    what: str,
    fast_name: str,
    base_name: str,
    base: Sequence[float],
    fast: Sequence[float],
    load_before: float,
    load_after: float,
) -> str:
    """The parseable `RATIO ...` line of one comparison (see the module docstring)."""
    med, lo, hi = spread(paired_ratios(base, fast))
    return (
        f"RATIO {what} {fast_name}/{base_name} {med:.2f}x p10-p90 {lo:.2f}-{hi:.2f} rounds={len(base)} "
        f"load={load_before:.1f}-{load_after:.1f}"
    )


def ms(values: Sequence[float]) -> str:
    """'median [p10-p90]' in milliseconds."""
    med, lo, hi = spread(values)
    return f"{med * 1e3:.1f} [{lo * 1e3:.1f}-{hi * 1e3:.1f}]"
