"""Tests of tools/declared_tests.py against hand computations: the sign-flip p (exact and Monte Carlo),
Holm's correction, the stratified bootstrap, and each design's Holm family."""

import numpy as np
import pytest
from declared_tests import (
    PERMUTATIONS,
    adjusted,
    bootstrap_ci,
    holm,
    outcome,
    pooled_test,
    primaries,
    sign_flip_p,
)
from fake_studies import numpy_bootstrap, sign_flip_by_enumeration
from reporting.designs import DESIGNS

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")


def test_sign_flip_p_exact_by_hand():
    assert sign_flip_p([0.5, 1.0, 2.0, 0.1]) == 2 / 16  # only all + and all - reach |mean(d)|
    assert sign_flip_p([-0.5, -1.0, -2.0, -0.1]) == 2 / 16  # two-sided
    assert sign_flip_p([1.0, 2.0, 3.0, -0.5]) == 4 / 16  # +-(1, 2, 3, -0.5) and +-(1, 2, 3, 0.5)
    assert sign_flip_p([0.0, 1.0, 2.0]) == 4 / 8  # flipping the zero ties with the observed mean
    assert sign_flip_p([1.0, -1.0]) == 1.0
    d = np.random.default_rng(5).normal(0.3, 1.0, size=9)
    assert sign_flip_p(d) == pytest.approx(sign_flip_by_enumeration(d), abs=1e-12)
    assert sign_flip_p(np.arange(1.0, 17.0)) == 2 / 2**16  # 16 pairs: still exact


def test_sign_flip_p_monte_carlo_above_16_pairs_with_its_fixed_seed():
    d = np.random.default_rng(7).normal(0.4, 1.0, size=17)
    p = sign_flip_p(d)
    assert p == sign_flip_p(d)  # the fixed seed: the same p every time
    hits = p * (1 + PERMUTATIONS) - 1
    assert PERMUTATIONS == 100_000  # p = (1 + hits) / (1 + N): a whole number of hits
    assert hits == pytest.approx(round(hits), abs=1e-6)
    assert p == pytest.approx(sign_flip_by_enumeration(d), abs=0.006)  # the exact p of 2^17 patterns
    tiny = sign_flip_p(np.arange(1.0, 21.0))  # exact: 2 / 2^20; Monte Carlo: never below 1 / (1 + N)
    assert 1 / (1 + PERMUTATIONS) <= tiny < 1e-4 and tiny != 2 / 2**20


def test_sign_flip_p_exact_over_2_to_the_15_patterns():
    """15 pairs, 1, 2, 4, ..., 2^14: every sign pattern has its own sum, so the patterns at least as far from
    0 as the observed one can be counted by hand."""
    d = 2.0 ** np.arange(15)
    assert sign_flip_p(d) == 2 / 2**15  # all + and all -
    assert sign_flip_p(-d) == 2 / 2**15
    d[0] = -1.0  # sum S - 2 (S = 2^15 - 1): the patterns whose minus signs sit on sizes summing to 1 or less
    assert sign_flip_p(d) == 4 / 2**15
    d[0], d[1] = 1.0, -2.0  # S - 4: minus signs on sizes summing to 2 or less (none, the 1, the 2), mirrored
    assert sign_flip_p(d) == 6 / 2**15
    d = np.concatenate([[0.0], 2.0 ** np.arange(14)])  # a zero: its flip ties with the observed mean
    assert sign_flip_p(d) == 4 / 2**15
    assert sign_flip_p(np.ones(15)) == 2 / 2**15


def test_holm_on_given_p_values():
    assert holm([0.01, 0.04, 0.03]) == pytest.approx([0.03, 0.06, 0.06])  # 0.04 x 1 < 0.03 x 2
    assert holm([0.01, 0.02, 0.03, 0.04]) == pytest.approx([0.04, 0.06, 0.06, 0.06])
    assert holm([0.04, 0.01]) == pytest.approx([0.04, 0.02])  # in the given order
    assert holm([0.6, 0.7]) == [1.0, 1.0]  # at most 1
    assert holm([None, 0.02, 0.01]) == [None, pytest.approx(0.02), pytest.approx(0.02)]  # None: none
    assert holm([0.3]) == [0.3] and holm([]) == []


def test_holm_over_the_three_heldout_tests_and_nothing_else():
    """The held-out family: the clean test, the training return and the noisy test under one Holm; a score
    outside it keeps its own p. The default design: the clean test its own family, Holm over the others."""
    tests = {s: {"p": p} for s, p in (("clean_mean", 0.01), ("final_avg_return", 0.04), ("test_mean", 0.03))}
    tests["auc"] = {"p": 0.02}
    family = DESIGNS["heldout"].family
    assert adjusted(tests, family) == pytest.approx(
        {"clean_mean": 0.03, "final_avg_return": 0.06, "test_mean": 0.06, "auc": 0.02}
    )  # 0.01 x 3, max(0.03 x 2, 0.04 x 1), the AUC not in the family
    assert adjusted(tests) == pytest.approx(
        {"clean_mean": 0.01, "final_avg_return": 0.06, "test_mean": 0.06, "auc": 0.02}
    )  # default: Holm over the two primary tests it has
    assert primaries(tests, family) == 3 and primaries(tests) == 2
    assert outcome(0.03, -0.2, "PPO_MS") == "passes: PPO_MS lower"  # the direction of the mean


def test_bootstrap_ci_covers_the_mean_on_both_sides_and_is_stratified():
    x = np.array([0.2, 0.5, 0.9, 1.4, 0.3, 0.8])
    low, high = bootstrap_ci([(1.0, x)])
    assert 0 < low < x.mean() < high  # all positive: the CI lies above 0 and holds the mean
    assert bootstrap_ci([(1.0, -x)]) == pytest.approx((-high, -low))  # mirrored
    assert bootstrap_ci([(1.0, x + 10)]) == pytest.approx((low + 10, high + 10))  # shifted
    rng = np.random.default_rng(2)  # coverage: 95% CIs of 300 samples of a known mean, misses on both sides
    cis = [bootstrap_ci([(1.0, rng.normal(0.5, 1.0, 12))], 1000) for _ in range(300)]
    misses = np.array([np.sign(np.clip(0.5, *ci) - 0.5) for ci in cis])  # +1: the CI lies above 0.5
    assert 0.86 <= np.mean(misses == 0) <= 0.99 and np.sum(misses > 0) >= 2 and np.sum(misses < 0) >= 2
    # stratified: two envs far apart, 4 and 8 pairs; each resample keeps 4 of one and 8 of the other
    a, b = np.array([0.0, 0.1, -0.1, 0.05]), np.array([5.0, 5.2, 4.9, 5.1, 5.0, 4.8, 5.3, 5.05])
    got = pooled_test({"A": a, "B": b})
    expected = numpy_bootstrap([a, b], lambda c: np.concatenate(c).mean())
    assert got["mean"] == pytest.approx(np.concatenate([a, b]).mean())
    assert (got["n"], got["above"]) == (12, 10)
    assert got["ci"] == pytest.approx(expected, abs=0.02)  # unstratified it is about [2.2, 4.5]
    groups = bootstrap_ci([(1.0, b), (-1.0, a)])  # unpaired: difference of two means, each on its own
    assert groups == pytest.approx(numpy_bootstrap([b, a], lambda c: c[0].mean() - c[1].mean()), abs=0.02)
