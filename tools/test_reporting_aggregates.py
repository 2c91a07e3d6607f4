"""Tests of tools/reporting/aggregates.py: rliable's IQM and probability of improvement, and their CIs
against a plain-numpy stratified bootstrap."""

import numpy as np
import pytest
from fake_studies import PAIRED_FINAL, PAIRED_TEST, TABLE2, fake_group, iqm, numpy_bootstrap, report_of, row
from reporting import aggregates
from reporting.aggregates import improvement, interquartile_mean, iqm_ci, probability_of_improvement

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")


def test_iqm_of_8_values_is_the_mean_of_the_middle_4(tmp_path):
    values = [7.0, 1.0, 100.0, 3.0, 5.0, -50.0, 4.0, 2.0]  # sorted: -50 1 2 3 4 5 7 100
    iqm, (low, high) = iqm_ci(values)
    assert iqm == pytest.approx((2 + 3 + 4 + 5) / 4)
    assert -50.0 <= low <= iqm <= high <= 100.0 and low < high
    x = np.random.default_rng(3).normal(size=10)
    np.random.seed(1)
    first = iqm_ci(x)
    np.random.seed(2)
    assert iqm_ci(x) == first  # a fixed bootstrap seed, whatever numpy's global state
    assert np.random.rand() == np.random.RandomState(2).rand()  # and that state is left as it was
    fake_group(tmp_path / "runs", "Hopper-v4", "ppo", values)
    ppo = row(report_of(tmp_path / "runs", tmp_path / "out"), "Hopper-v4", "PPO", TABLE2)
    assert ppo[3] == "8 of 8" and ppo[5] == f"3.5 [{low:.1f}, {high:.1f}]"


def test_probability_of_improvement_of_shifted_samples(tmp_path):
    a = np.array([1.0, 2.0, 3.0, 4.0, 5.0])
    assert improvement(a + 10, a) == (1.0, (1.0, 1.0))  # all of X above all of Y
    assert improvement(a, a + 10, with_ci=False) == (0.0, None)
    assert improvement(a, a, with_ci=False) == (0.5, None)  # identical samples
    assert improvement(a + 2.5, a, with_ci=False) == (pytest.approx(0.88), None)  # 22 of 25 pairs
    fake_group(tmp_path / "runs", "Hopper-v4", "ppo", a.tolist())
    fake_group(tmp_path / "runs", "Hopper-v4", "ppo_ms", (a + 10).tolist(), offset=-20.0)  # tested below PPO
    lines = report_of(tmp_path / "runs", tmp_path / "out")
    # | env | pairs | PPO mean | mean difference [95% CI] | pairs above 0 | p | Holm p | P, unpaired |
    assert row(lines, "Hopper-v4", "5", PAIRED_FINAL)[3:] == [
        "3.0",
        "+10.0 [+10.0, +10.0]",
        "5 of 5",
        "0.0625",
        "0.0625",
        "1.00 [1.00, 1.00]",
        "",
    ]
    assert row(lines, "Hopper-v4", "5", PAIRED_TEST)[4:] == [
        "-10.0 [-10.0, -10.0]",
        "0 of 5",
        "0.0625",
        "0.0625",
        "0.00 [0.00, 0.00]",
        "",
    ]


def test_iqm_and_improvement_cis_against_a_numpy_stratified_bootstrap():
    """rliable's CIs as report.py calls them, 10 seeds x 2 envs, within 0.05 of a plain-numpy stratified
    bootstrap; the 50% interval of the same bootstrap is not."""
    rng = np.random.default_rng(3)
    x, y = rng.normal(1.0, 0.6, (10, 2)), rng.normal(0.8, 0.6, (10, 2))
    point, ci = iqm_ci(x)
    columns = [x[:, 0], x[:, 1]]
    assert point == pytest.approx(iqm(columns))
    assert ci == pytest.approx(numpy_bootstrap(columns, iqm), abs=0.05)
    assert not ci == pytest.approx(numpy_bootstrap(columns, iqm, size=0.5), abs=0.05)

    def improvement(c):  # per env, P(X > Y) + P(X = Y) / 2 over all pairs of runs, averaged over the envs
        return np.mean(
            [
                np.mean((a[:, None] > b[None]) + 0.5 * (a[:, None] == b[None]))
                for a, b in ((c[0], c[2]), (c[1], c[3]))
            ]
        )

    both = [x[:, 0], x[:, 1], y[:, 0], y[:, 1]]  # x and y resampled independently, env by env
    point, ci = aggregates.improvement(x, y)  # the room's, not the helper above
    assert point == pytest.approx(improvement(both))
    assert ci == pytest.approx(numpy_bootstrap(both, improvement), abs=0.05)
    assert not ci == pytest.approx(numpy_bootstrap(both, improvement, size=0.5), abs=0.05)
    from rliable import metrics  # report.py's numpy versions of rliable's two metrics

    assert probability_of_improvement(x, y) == pytest.approx(metrics.probability_of_improvement(x, y))
    ties = np.round(x * 2) / 2, np.round(y * 2) / 2
    assert probability_of_improvement(*ties) == pytest.approx(metrics.probability_of_improvement(*ties))
    for n in (3, 8, 10, 13):
        assert interquartile_mean(x[:n]) == pytest.approx(metrics.aggregate_iqm(x[:n]))
