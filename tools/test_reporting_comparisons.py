"""Tests of tools/reporting/comparisons.py: the pooled tests' rows and the per-env rows, paired and
unpaired, against numpy and scipy."""

import itertools

import numpy as np
import pytest
from declared_tests import RANDOM_RETURN
from fake_studies import (
    AGGREGATE,
    DYNAMIC_TEST,
    PER_ENV,
    PRIMARY,
    SECONDARY,
    TABLE2,
    cell_interval,
    fake_group,
    iqm,
    numpy_bootstrap,
    report_of,
    row,
    section,
)
from reporting.cells import fmt_p
from reporting.groups import SCORES

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")


def test_noisy_test_is_normalised_by_ppos_noisy_test_mean_against_a_numpy_bootstrap(tmp_path):
    """10 seeds x 2 envs: the normalised aggregate's IQM and CI against a plain-numpy stratified bootstrap of
    values normalised by PPO's own noisy-test mean (its training mean lies far from it)."""
    rng = np.random.default_rng(11)
    random = RANDOM_RETURN
    scores = {}
    for env, level in (("Hopper-v4", 1000.0), ("HalfCheetah-v4", 3000.0)):
        for method, shift in (("ppo", 0.0), ("ppo_ms", 0.3)):
            x = level * (1 + shift + rng.normal(0, 0.5, 10))
            fake_group(tmp_path / "runs", env, method, x.tolist(), offset=-level / 2)  # noisy: x - level / 2
            scores[env, method] = x - level / 2
    lines = report_of(tmp_path / "runs", tmp_path / "out")
    normalised = [
        (scores[e, "ppo_ms"] - random[e]) / (np.mean(scores[e, "ppo"]) - random[e])
        for e in ("HalfCheetah-v4", "Hopper-v4")
    ]
    point, low, high = cell_interval(row(lines, "PPO_MS", "HalfCheetah-v4, Hopper-v4", AGGREGATE)[6])
    assert point == pytest.approx(iqm(normalised), abs=0.005)
    assert (low, high) == pytest.approx(numpy_bootstrap(normalised, iqm), abs=0.05)
    assert not (low, high) == pytest.approx(numpy_bootstrap(normalised, iqm, size=0.5), abs=0.05)
    d = [
        (scores[e, "ppo_ms"] - scores[e, "ppo"]) / (np.mean(scores[e, "ppo"]) - random[e])
        for e in ("HalfCheetah-v4", "Hopper-v4")
    ]
    mean = cell_interval(row(lines, "noisy-test mean", "primary", PRIMARY)[4])[0]
    assert mean == pytest.approx(np.concatenate(d).mean(), abs=0.005)


def test_dynamic_threshold_rows_are_unpaired(tmp_path):
    """PPO_MS dynamic against PPO: exact Mann-Whitney per env, and pooled, a permutation of the method labels
    within each env, against the exact permutation distribution written out."""
    from scipy import stats

    root = tmp_path / "runs"
    values = {
        ("Hopper-v4", "ppo"): [1000.0, 1004.0, 992.0, 998.0, 995.0],  # a small gap on a large scale
        ("Hopper-v4", "ppo_ms_dynamic"): [1010.0, 1015.0, 1008.0, 1012.0, 1020.0],  # all above PPO's
        ("Ant-v4", "ppo"): [50.0, 70.0, 40.0, 60.0, 55.0],
        ("Ant-v4", "ppo_ms_dynamic"): [65.0, 45.0, 75.0, 52.0, 58.0],
    }
    for (env, method), finals in values.items():
        fake_group(root, env, method, finals, offset=10.0)
    lines = report_of(root, tmp_path / "out")
    assert row(lines, "Hopper-v4", "PPO_MS dynamic", TABLE2)[8] == "not pairs"
    dynamic = [
        line
        for score in ("final_avg_return", "auc", "test_mean")
        for line in section(lines, PER_ENV.format("PPO_MS dynamic", "unpaired", SCORES[score]))
    ] + section(lines, SECONDARY)
    assert len(dynamic) > 20
    assert not any("minus PPO of the same seed" in line or "pairs above" in line for line in dynamic)
    # | env | seeds | PPO mean | difference of the means [95% CI] | p | Holm p | P, unpaired [95% CI] |
    hopper, ant = (row(lines, env, "5 vs 5", DYNAMIC_TEST) for env in ("Hopper-v4", "Ant-v4"))
    assert hopper[5] == fmt_p(2 / 252)  # of the C(10, 5) = 252 splits, 2 as extreme: all above, below
    p_ant = stats.mannwhitneyu(
        values["Ant-v4", "ppo_ms_dynamic"], values["Ant-v4", "ppo"], method="exact"
    ).pvalue
    assert ant[5] == fmt_p(p_ant) and hopper[6] == fmt_p(2 * 2 / 252)
    gap = np.mean(values["Hopper-v4", "ppo_ms_dynamic"]) - np.mean(values["Hopper-v4", "ppo"])
    assert hopper[4].startswith(f"{gap:+.1f} [") and hopper[7] == "1.00 [1.00, 1.00]"
    # pooled: the mean over envs of the difference of normalised means; exact over all 252 x 252 relabellings
    random = RANDOM_RETURN
    tests = {
        e: np.array(values[e, "ppo_ms_dynamic"] + values[e, "ppo"]) + 10 for e in ("Ant-v4", "Hopper-v4")
    }
    units = {e: np.mean(values[e, "ppo"]) + 10 - random[e] for e in tests}
    splits = [np.isin(np.arange(10), c) for c in itertools.combinations(range(10), 5)]
    diffs = {e: np.array([(x[s].mean() - x[~s].mean()) / units[e] for s in splits]) for e, x in tests.items()}
    observed = np.mean([diffs[e][0] for e in tests])  # the first split is the true one
    every = (diffs["Ant-v4"][:, None] + diffs["Hopper-v4"][None, :]) / 2
    cells = row(lines, "noisy-test mean", "10 vs 10", SECONDARY)
    assert cell_interval(cells[3])[0] == pytest.approx(observed, abs=0.005)
    exact = np.mean(np.abs(every) >= abs(observed) - 1e-9)
    assert 0.2 < exact < 0.8 and float(cells[4]) == pytest.approx(exact, abs=0.004)  # Ant's spread dominates
