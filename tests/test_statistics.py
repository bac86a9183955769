"""The report's statistics: power of the paired test and the smallest effect it can see."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from sweep.report.significance import minimum_detectable_effect, paired_t_power, seeds_for_power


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


def test_holm_adjustment_steps_down_and_stays_monotone():
    from sweep.report.significance import adjust_p_values

    p = [0.01, 0.04, 0.03, None, 0.005]
    # m = 4 tests: sorted 0.005, 0.01, 0.03, 0.04 -> x4, x3, x2, x1 = 0.02, 0.03, 0.06, 0.04 -> monotone 0.06 for the last.
    adjusted = adjust_p_values(p, "holm")
    assert adjusted[3] is None
    assert [adjusted[i] for i in (0, 1, 2, 4)] == pytest.approx([0.03, 0.06, 0.06, 0.02])
    assert adjust_p_values([0.6, 0.7], "holm") == pytest.approx([1.0, 1.0])


def test_bh_adjustment_and_none():
    from sweep.report.significance import adjust_p_values

    p = [0.01, 0.04, 0.03, 0.005]
    # BH: sorted 0.005, 0.01, 0.03, 0.04 x m / rank = 0.02, 0.02, 0.04, 0.04 (monotone from the top).
    assert adjust_p_values(p, "bh") == pytest.approx([0.02, 0.04, 0.04, 0.02])
    assert adjust_p_values(p, "none") == pytest.approx(p)
    assert adjust_p_values([None, None], "holm") == [None, None]
    from model.errors import InputError

    with pytest.raises(InputError, match="adjustment"):
        adjust_p_values(p, "bonferonni")


def test_wilcoxon_note_counts_nonzero_differences_not_matched_seeds():
    from sweep.report.significance import paired_test

    base = {s: 1.0 for s in range(6)}
    row = {0: 1.0, 1: 1.0, 2: 1.0, 3: 1.5, 4: 1.7, 5: 1.9}  # 6 matched, 3 nonzero
    res = paired_test(row, base, test="wilcoxon")
    assert res.n == 6 and res.n_nonzero == 3
    assert res.reason is not None and "3 nonzero differences" in res.reason
    # Six nonzero differences can reach p < 0.05 (smallest p = 2 / 64): no such note.
    row6 = {s: 1.0 + 0.1 * (s + 1) for s in range(6)}
    assert paired_test(row6, base, test="wilcoxon").reason is None
