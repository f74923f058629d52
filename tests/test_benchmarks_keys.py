"""The statistics of ``benchmarks.keys``: the rounds' ratios and the bootstrap interval of
their median (the figure the access-keys goal is judged by)."""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks.keys import bootstrap_median, summary


def _leg(rate: float, cpu_us: float) -> dict:
    return {"samples_per_s": rate, "server_cpu_us_per_sample": cpu_us}


def test_summary_ratios_are_b_over_a_per_round():
    rounds = [{"a": _leg(1000, 400), "b": _leg(900, 450)},
              {"a": _leg(2000, 300), "b": _leg(2200, 250)},
              {"a": _leg(1500, 200), "b": _leg(1500, 200)}]
    s = summary(rounds)
    assert s["per_round"] == pytest.approx([0.9, 1.1, 1.0])
    assert s["median"] == pytest.approx(1.0)
    assert s["geometric_mean"] == pytest.approx((0.9 * 1.1 * 1.0) ** (1 / 3))
    # by CPU: samples per CPU second, b over a = cpu_a / cpu_b
    assert s["by_server_cpu_per_round"] == pytest.approx([400 / 450, 300 / 250, 1.0])
    assert (s["min"], s["max"]) == pytest.approx((0.9, 1.1))


def test_bootstrap_interval_of_constant_values_is_that_value():
    assert bootstrap_median([0.97] * 7) == pytest.approx([0.97, 0.97])


def test_bootstrap_interval_brackets_the_median_and_narrows_with_more_rounds():
    rng = np.random.default_rng(11)
    few, many = rng.normal(1.0, 0.1, 10), rng.normal(1.0, 0.1, 400)
    lo, hi = bootstrap_median(list(few))
    assert min(few) <= lo <= np.median(few) <= hi <= max(few)
    lo2, hi2 = bootstrap_median(list(many))
    assert lo2 <= np.median(many) <= hi2
    # the median's standard error is about 1.25 sigma / sqrt(n): 0.006 for n = 400
    assert hi2 - lo2 < (hi - lo) / 3
    assert hi2 - lo2 == pytest.approx(2 * 1.96 * 1.2533 * 0.1 / np.sqrt(400), rel=0.3)
