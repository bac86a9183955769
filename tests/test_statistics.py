"""The report's statistics: power of the paired test and the smallest effect it can see."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from sweep.significance import minimum_detectable_effect, paired_t_power, seeds_for_power


def _simulated_power(effect, sd, n, alpha, trials=40_000, seed=0):
    d = np.random.default_rng(seed).normal(effect, sd, size=(trials, n))
    t = d.mean(axis=1) / (d.std(axis=1, ddof=1) / np.sqrt(n))
    return float(np.mean(2 * stats.t.sf(np.abs(t), n - 1) < alpha))


@pytest.mark.parametrize("effect,sd,n", [(1.0, 1.0, 10), (0.26, 0.66, 6), (0.5, 1.0, 3), (2.0, 0.5, 4)])
def test_power_matches_simulated_paired_t_tests(effect, sd, n):
    assert paired_t_power(effect, sd, n, 0.05) == pytest.approx(_simulated_power(effect, sd, n, 0.05), abs=0.012)


def test_no_power_without_two_seeds_and_seeds_for_power_is_the_first_to_reach_it():
    assert paired_t_power(1.0, 1.0, 1) == 0.0
    n = seeds_for_power(1.0, 1.0, 0.05, 0.8)
    assert paired_t_power(1.0, 1.0, n) >= 0.8 > paired_t_power(1.0, 1.0, n - 1)
    assert seeds_for_power(0.001, 1.0, 0.05, 0.8, max_seeds=50) is None


def test_minimum_detectable_effect_is_where_power_reaches_the_target():
    mde = minimum_detectable_effect(0.4, 3, 0.05, 0.8)
    assert paired_t_power(mde, 0.4, 3) == pytest.approx(0.8, abs=1e-6)
    assert minimum_detectable_effect(0.4, 6) < mde  # more seeds see smaller effects
    assert minimum_detectable_effect(0.4, 1) is None
    assert minimum_detectable_effect(0.0, 5) is None
