"""benchmarks/bench_scale.py's growth exponent on hand-made numbers with a known k (no world is generated)."""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import pytest

_DIR = Path(__file__).resolve().parents[2] / "benchmarks"


@pytest.fixture(scope="module")
def bench():
    with pytest.MonkeyPatch.context() as mp:
        mp.syspath_prepend(str(_DIR))  # it imports _timing and bench_training as the scripts do
        spec = importlib.util.spec_from_file_location("bench_scale", _DIR / "bench_scale.py")
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        yield module


def test_exponent_known_answers(bench):
    sizes = [60, 200, 600]
    assert bench.exponent(sizes, [0.01 * n for n in sizes]) == pytest.approx(1.0)  # linear
    assert bench.exponent(sizes, [3e-4 * n**2 for n in sizes]) == pytest.approx(2.0)
    assert bench.exponent(sizes, [7.0, 7.0, 7.0]) == pytest.approx(0.0, abs=1e-12)  # constant
    assert bench.exponent([10, 1000], [1.0, 10.0]) == pytest.approx(0.5)  # 100x the scenes, 10x the time


def test_exponent_least_squares_and_too_few_sizes(bench):
    # log-log points (ln 1, 0), (ln e, 1), (ln e^2, 3): slope of the least-squares line through (0,0), (1,1), (2,3)
    assert bench.exponent([1, math.e, math.e**2], [1.0, math.e, math.e**3]) == pytest.approx(1.5)
    assert math.isnan(bench.exponent([60], [1.0]))
