"""Paired significance tests of a table row against the baseline over matched seeds.

A row and the baseline are compared only on the seeds both have a value for (the same seed
means the same data order and initialisation in both runs), so the test is paired: the
paired t-test (scipy.stats.ttest_rel) by default, the Wilcoxon signed-rank test
(scipy.stats.wilcoxon) as the distribution-free option. Both are two-sided. With fewer than
two matched seeds no test is made, and the result says why instead of giving a p-value.
"""

from __future__ import annotations

import functools
import math
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy import stats

from model.errors import InputError

TestName = Literal["ttest", "wilcoxon"]
TESTS: tuple[str, ...] = ("ttest", "wilcoxon")
TEST_DESCRIPTIONS: dict[str, str] = {
    "ttest": "two-sided paired t-test",
    "wilcoxon": "two-sided Wilcoxon signed-rank test",
}
MIN_MATCHED = 2
# Relative size below which the spread of the paired differences is floating-point noise:
# a row that equals the baseline up to rounding has no real variance, and scipy would turn the
# noise into an arbitrary t statistic.
_ZERO_SPREAD_RTOL = 1e-9


@dataclass(frozen=True)
class PairedTest:
    """The outcome of one row-vs-baseline comparison on one metric."""

    test: str  # "ttest" | "wilcoxon"
    n: int  # matched seeds
    seeds: tuple[int, ...]  # which seeds were matched
    statistic: float | None
    p_value: float | None  # None: no test was made (see `reason`)
    alpha: float
    reason: str | None = None  # why there is no p-value, or a remark on a degenerate case
    n_nonzero: int | None = None  # matched seeds whose difference is not zero (None: not computed)

    @property
    def tested(self) -> bool:
        return self.p_value is not None

    @property
    def significant(self) -> bool:
        return self.p_value is not None and self.p_value < self.alpha


def check_test(test: str, alpha: float) -> None:
    """InputError for an unknown test name or an alpha outside (0, 1)."""
    if test not in TESTS:
        raise InputError(f"significance test {test!r} is not known (tests: {', '.join(TESTS)})")
    if not (isinstance(alpha, (int, float)) and math.isfinite(alpha) and 0.0 < alpha < 1.0):
        raise InputError(f"significance level alpha = {alpha!r} must lie strictly between 0 and 1")


def matched(row: Mapping[int, float], baseline: Mapping[int, float]) -> tuple[int, ...]:
    """Seeds with a finite value in both, in ascending order."""
    return tuple(sorted(s for s in row.keys() & baseline.keys()
                        if _finite(row[s]) and _finite(baseline[s])))


def paired_test(row: Mapping[int, float], baseline: Mapping[int, float], *,
                test: str = "ttest", alpha: float = 0.05) -> PairedTest:
    """Compare a row's per-seed values with the baseline's on the seeds both have.

    `row` and `baseline` map seed -> value. Fewer than MIN_MATCHED matched seeds: no test
    (p_value None, `reason` says so). Differences that are all zero: p = 1 (nothing differs).
    Differences that are all equal and nonzero: the t statistic is infinite (p = 0); the
    Wilcoxon test ranks them as usual.
    """
    check_test(test, alpha)
    seeds = matched(row, baseline)
    n = len(seeds)
    if n < MIN_MATCHED:
        return PairedTest(test, n, seeds, None, None, alpha,
                          reason=f"no test: {n} matched seed{'s' if n != 1 else ''} (needs {MIN_MATCHED})")
    a = np.array([row[s] for s in seeds], dtype=float)
    b = np.array([baseline[s] for s in seeds], dtype=float)
    d = a - b
    scale = max(float(np.max(np.abs(a))), float(np.max(np.abs(b))), 1e-300)
    spread = float(np.max(d) - np.min(d))
    if spread <= _ZERO_SPREAD_RTOL * scale:
        if abs(float(np.mean(d))) <= _ZERO_SPREAD_RTOL * scale:
            return PairedTest(test, n, seeds, 0.0, 1.0, alpha, reason="identical on every matched seed")
        if test == "ttest":
            sign = math.copysign(math.inf, float(np.mean(d)))
            return PairedTest(test, n, seeds, sign, 0.0, alpha,
                              reason="the same nonzero difference on every matched seed")
    with warnings.catch_warnings():
        # Near-constant differences trigger scipy's precision warnings; the cases that matter
        # are handled above, and the returned numbers are what the test gives.
        warnings.simplefilter("ignore", RuntimeWarning)
        if test == "ttest":
            res = stats.ttest_rel(a, b)
        else:
            res = stats.wilcoxon(a, b, zero_method="wilcox", alternative="two-sided")
    stat, p = float(res.statistic), float(res.pvalue)
    if not math.isfinite(p):
        return PairedTest(test, n, seeds, None, None, alpha, reason="the test is undefined for these values")
    reason = None
    # The signed-rank test drops zero differences (zero_method="wilcox"): what bounds its p is
    # the number of nonzero ones, not of matched seeds.
    nonzero = int(np.count_nonzero(d))
    if test == "wilcoxon" and min_wilcoxon_p(nonzero) >= alpha:
        reason = (f"with {nonzero} nonzero difference{'s' if nonzero != 1 else ''} the Wilcoxon test cannot reach "
                  f"p < {alpha:g} (smallest possible p = {min_wilcoxon_p(nonzero):.3g})")
    return PairedTest(test, n, seeds, stat if math.isfinite(stat) else None, p, alpha, reason=reason,
                      n_nonzero=nonzero)


Adjustment = Literal["holm", "bh", "none"]
ADJUSTMENTS: tuple[str, ...] = ("holm", "bh", "none")
ADJUSTMENT_DESCRIPTIONS: dict[str, str] = {
    "holm": "Holm's step-down adjustment (family-wise error)",
    "bh": "Benjamini-Hochberg adjustment (false discovery rate)",
    "none": "no adjustment for multiple comparisons",
}


def check_adjustment(method: str) -> None:
    if method not in ADJUSTMENTS:
        raise InputError(f"p-value adjustment {method!r} is not known (adjustments: {', '.join(ADJUSTMENTS)})")


def adjust_p_values(p_values: Sequence[float | None], method: str = "holm") -> list[float | None]:
    """The family's p-values adjusted for multiple comparisons, in input order (None stays None).

    "holm": p_(i) x (m - i + 1) for the i-th smallest, made monotone and capped at 1 (no
    library in the environment has it, and it is four lines); "bh": scipy's
    false_discovery_control; "none": as given. m counts the tests that were made.
    """
    check_adjustment(method)
    index = [i for i, p in enumerate(p_values) if p is not None and math.isfinite(p)]
    out: list[float | None] = [None] * len(p_values)
    if not index:
        return out
    p = np.array([p_values[i] for i in index], dtype=float)
    if method == "none":
        adjusted = p
    elif method == "bh":
        adjusted = stats.false_discovery_control(p, method="bh")
    else:
        m = len(p)
        order = np.argsort(p, kind="stable")
        stepped = np.maximum.accumulate(p[order] * (m - np.arange(m)))
        adjusted = np.empty(m)
        adjusted[order] = np.minimum(stepped, 1.0)
    for i, a in zip(index, adjusted):
        out[i] = float(a)
    return out


def min_wilcoxon_p(n: int) -> float:
    """Smallest two-sided p-value of the exact signed-rank test with n nonzero differences."""
    return min(1.0, 2.0 / 2.0 ** n) if n > 0 else 1.0


def _finite(v: object) -> bool:
    try:
        return v is not None and math.isfinite(float(v))  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return False


# -- power -----------------------------------------------------------------------------------


def paired_t_power(effect: float, sd_difference: float, n: int, alpha: float = 0.05) -> float:
    """Power of the two-sided paired t-test over n matched seeds to find a true mean
    difference `effect` when one seed's difference has standard deviation `sd_difference`
    (the noncentral t distribution, df = n - 1)."""
    if n < MIN_MATCHED or not sd_difference > 0:
        return float("nan") if n >= MIN_MATCHED else 0.0
    df = n - 1
    ncp = abs(effect) / (sd_difference / math.sqrt(n))
    critical = stats.t.ppf(1.0 - alpha / 2.0, df)
    # The lower tail P(T < -c) as P(-T > c), the noncentrality negated: scipy's nct.cdf gives
    # NaN for some large ncp at df = 1, its sf does not.
    return float(stats.nct.sf(critical, df, ncp) + stats.nct.sf(critical, df, -ncp))


def seeds_for_power(effect: float, sd_difference: float, alpha: float = 0.05, power: float = 0.8,
                    max_seeds: int = 1000) -> int | None:
    """The fewest matched seeds at which paired_t_power reaches `power` (None: more than max_seeds)."""
    for n in range(MIN_MATCHED, max_seeds + 1):
        if paired_t_power(effect, sd_difference, n, alpha) >= power:
            return n
    return None


def minimum_detectable_effect(sd_difference: float, n: int, alpha: float = 0.05, power: float = 0.8) -> float | None:
    """The smallest true mean difference the paired t-test over n seeds finds with `power`,
    for differences of standard deviation `sd_difference`; None below MIN_MATCHED seeds or
    without a finite positive spread. It is sd_difference times a factor of (n, alpha, power)."""
    if n < MIN_MATCHED or not (math.isfinite(sd_difference) and sd_difference > 0):
        return None
    return sd_difference * _detectable_in_sds(n, alpha, power)


@functools.lru_cache(maxsize=256)
def _detectable_in_sds(n: int, alpha: float, power: float) -> float:
    from scipy.optimize import brentq

    hi = 1.0
    while paired_t_power(hi, 1.0, n, alpha) < power:
        hi *= 2.0
    return float(brentq(lambda e: paired_t_power(e, 1.0, n, alpha) - power, 0.0, hi, xtol=1e-12))
