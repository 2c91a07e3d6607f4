"""Tests of tools/reporting/designs.py and robustness.py: each design's primary tests and robustness rows on
constructed studies, and the held-out study's records and page as its declaration has them."""

import hashlib
import json
import os
import shutil
import subprocess

import declared_tests
import numpy as np
import pytest
from declared_tests import RANDOM_RETURN, sign_flip_p
from fake_studies import (
    HELDOUT_ENVS,
    HELDOUT_PRIMARY,
    HELDOUT_ROBUST,
    PAIRED_FINAL,
    PER_ENV,
    PRIMARY,
    ROBUSTNESS,
    ROOT,
    cell_interval,
    constructed_study,
    existing_fake_study,
    fake_group,
    heldout_study,
    numpy_bootstrap,
    report_of,
    row,
    section,
    sign_flip_by_enumeration,
    write_early_stopped_test,
    write_fake_run,
)
from reporting.cells import fmt_p
from reporting.designs import DESIGNS
from reporting.groups import SCORES, groups_of
from reporting.pages import write_report
from reporting.runs import load_runs

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")


def test_primary_tests_and_robustness_check_on_a_constructed_study(tmp_path):
    from scipy import stats

    ppo, gain, test_gain, offset = constructed_study(tmp_path / "runs")
    lines = report_of(tmp_path / "runs", tmp_path / "out")
    random = RANDOM_RETURN
    # d: the difference over PPO's mean minus random, for the score's own PPO mean (the noisy test's for it)
    d = {
        "final": [np.array(gain[e]) / (np.mean(ppo[e]) - random[e]) for e in ppo],
        "test": [np.array(test_gain[e]) / (np.mean(ppo[e]) + offset[e] - random[e]) for e in ppo],
    }
    p = {s: sign_flip_by_enumeration(np.concatenate(x)) for s, x in d.items()}
    low, high = sorted(p.values())  # Holm over the two primary tests, by hand
    holm = {s: min(1.0, 2 * low) if v == low else max(min(1.0, 2 * low), high) for s, v in p.items()}
    for score, name in (("final", "final average training return"), ("test", "noisy-test mean")):
        cells = row(lines, name, "primary", PRIMARY)
        pooled = np.concatenate(d[score])
        mean, low, high = cell_interval(cells[4])
        assert cells[3] == "12" and mean == pytest.approx(pooled.mean(), abs=0.005)
        expected = numpy_bootstrap(d[score], lambda c: np.concatenate(c).mean())  # within each env
        assert (low, high) == pytest.approx(expected, abs=0.02)
        assert cells[5] == f"{np.sum(pooled > 0)} of 12" and cells[6] == fmt_p(p[score])
        assert cells[7] == fmt_p(holm[score])
        assert cells[8] == ("passes: PPO_MS higher" if holm[score] < 0.05 else "does not pass")
        # the check: standardised differences (by the std of PPO's seeds), and Wilcoxon on d
        gains = gain if score == "final" else test_gain
        standard = np.concatenate([np.array(gains[e]) / np.std(ppo[e], ddof=1) for e in ppo])
        check = row(lines, "sign-flip, standardised differences", name, ROBUSTNESS)
        assert check[5] == fmt_p(sign_flip_by_enumeration(standard))
        assert check[4].startswith(f"mean {standard.mean():+.2f} [")
        wilcoxon = row(lines, "Wilcoxon signed-rank, d", name, ROBUSTNESS)
        assert wilcoxon[5] == fmt_p(stats.wilcoxon(pooled).pvalue) and wilcoxon[3] == "12"
    assert p["final"] < 0.05 <= holm["final"]  # p below 0.05 is not enough: the Holm-adjusted p decides
    # the AUC, mean([1, x, 2]) in these runs: a secondary test, a family of its own (its p is its adjusted p)
    auc = np.concatenate([np.array(gain[e]) / 3 / ((np.mean(ppo[e]) + 3) / 3 - random[e]) for e in ppo])
    cells = row(lines, "learning curve's AUC", "secondary", PRIMARY)
    assert cells[6] == cells[7] == fmt_p(sign_flip_by_enumeration(auc)) and float(cells[6]) < 0.05
    assert cells[8] == "passes: PPO_MS higher"
    hopper = row(lines, "Hopper-v4", "6", PAIRED_FINAL)  # per env: the env's units, Holm over the 2 rows
    ant = row(lines, "Ant-v4", "6", PAIRED_FINAL)
    p_env = [sign_flip_by_enumeration(gain[e]) for e in ("Ant-v4", "Hopper-v4")]
    assert hopper[3] == f"{np.mean(ppo['Hopper-v4']):.1f}"
    assert hopper[4].startswith(f"{np.mean(gain['Hopper-v4']):+.1f} [")
    assert (ant[6], hopper[6]) == tuple(fmt_p(v) for v in p_env) and hopper[6] == "0.0312"  # 2 / 2^6
    assert hopper[7] == fmt_p(2 * p_env[1]) and ant[7] == fmt_p(max(2 * p_env[1], p_env[0]))
    assert ant[5] == "2 of 6" and hopper[5] == "6 of 6"


def test_the_early_stopped_test_is_a_third_primary_holm_over_three(tmp_path):
    root = tmp_path / "runs"
    ppo, gain, test_gain, offset = constructed_study(root)
    lines = report_of(root, tmp_path / "plain")
    assert "Holm over the 2 primary tests" in " ".join(section(lines, PRIMARY))
    assert not any("early-stopped" in line for line in lines)
    best_gain = {
        "Hopper-v4": [40.0, 90.0, 60.0, 10.0, 70.0, 30.0],
        "Ant-v4": [5.0, 20.0, 15.0, 10.0, 25.0, 30.0],
    }
    early = {}  # the early-stopped agent's test: PPO's + 100; PPO_MS's above PPO's by best_gain
    for env in ppo:
        for seed, x in enumerate(ppo[env], start=1):
            early[env, "ppo", seed] = x + offset[env] + 100.0
            early[env, "ppo_ms", seed] = early[env, "ppo", seed] + best_gain[env][seed - 1]
    for (env, method, seed), x in early.items():
        write_early_stopped_test(root / f"{env}__{method}__standard__s{seed}", [x - 1.0, x + 1.0])
    lines = report_of(root, tmp_path / "out")
    random = RANDOM_RETURN
    d = {
        "final": [np.array(gain[e]) / (np.mean(ppo[e]) - random[e]) for e in ppo],
        "test": [np.array(test_gain[e]) / (np.mean(ppo[e]) + offset[e] - random[e]) for e in ppo],
        "best": [np.array(best_gain[e]) / (np.mean(ppo[e]) + offset[e] + 100.0 - random[e]) for e in ppo],
    }
    p = {s: sign_flip_by_enumeration(np.concatenate(x)) for s, x in d.items()}
    order = sorted(p, key=p.get)  # Holm over three, by hand
    holm, running = {}, 0.0
    for rank, s in enumerate(order):
        running = holm[s] = max(running, min(1.0, (3 - rank) * p[s]))
    assert "Holm over the 3 primary tests" in " ".join(section(lines, PRIMARY))
    for score, name in (
        ("final", "final average training return"),
        ("test", "noisy-test mean"),
        ("best", "early-stopped agent's noisy-test mean"),
    ):
        cells = row(lines, name, "primary", PRIMARY)
        assert cells[6] == fmt_p(p[score]) and cells[7] == fmt_p(holm[score])
    assert p["best"] < 0.05 and holm["best"] != p["best"]
    table = "## Early stopping and MS on the noisy test"
    hopper = row(lines, "Hopper-v4", f"{np.mean(ppo['Hopper-v4']) + 1000.0:.1f}", table)
    ms_best = 100.0 + np.mean(best_gain["Hopper-v4"])
    assert hopper[3] == "+100.0 (6 of 6)" and hopper[5] == f"{ms_best:+.1f} (6 of 6)"
    assert hopper[4] == f"{np.mean(test_gain['Hopper-v4']):+.1f} (4 of 6)"
    early_table = "## Noisy test of the early-stopped agents (agent_best.pt), one value per agent"
    assert row(lines, "Hopper-v4", "PPO", early_table)[4] == f"{np.mean(ppo['Hopper-v4']) + 1100.0:.1f}"


def test_the_clean_test_is_a_family_of_its_own_normalised_by_ppos_training_return(tmp_path):
    """eval_clean.json's mean is the score; d is divided by PPO's mean final training return minus the random
    return (not by PPO's clean mean); its p is its own (no Holm with the other primary tests), and the other
    two primary tests keep their Holm over two; the robustness checks and the figure include it."""
    rng = np.random.default_rng(3)
    random, clean = RANDOM_RETURN, {}
    for env, level in (("Hopper-v4", 1000.0), ("HalfCheetah-v4", 3000.0)):
        for method, shift in (("ppo", 0.0), ("ppo_ms", 0.2)):
            finals = (level * (1 + shift + rng.normal(0, 0.3, 5))).tolist()
            fake_group(tmp_path / "runs", env, method, finals)
            clean[env, method] = 3 * np.array(finals) + rng.normal(0, 50, 5)  # far from the training return
            for seed, value in enumerate(clean[env, method], start=1):
                folder = tmp_path / "runs" / f"{env}__{method}__standard__s{seed}"
                (folder / "eval_clean.csv").write_text(f"episode,return,length\n0,{float(value)!r},10\n")
                (folder / "eval_clean.json").write_text(
                    json.dumps({"noise": "none", "episodes": 1, "mean": float(value)})
                )
    runs = load_runs(str(tmp_path / "runs"))[0]
    lines = write_report(runs, str(tmp_path / "out"), figures=True)[0]
    finals = {
        k: np.array([r["final_avg_return"] for r in runs if (r["env_id"], r["exp_name"]) == k]) for k in clean
    }
    d = np.concatenate(
        [
            (clean[e, "ppo_ms"] - clean[e, "ppo"]) / (finals[e, "ppo"].mean() - random[e])
            for e in ("HalfCheetah-v4", "Hopper-v4")
        ]
    )
    cells = row(lines, "clean-test mean", "primary, own family", PRIMARY)
    assert cell_interval(cells[4])[0] == pytest.approx(d.mean(), abs=0.005)
    assert cells[6] == cells[7] == fmt_p(sign_flip_p(d))  # its own family: p = Holm p
    train, noisy = (row(lines, SCORES[s], "primary", PRIMARY) for s in ("final_avg_return", "test_mean"))
    ps = [float(c[6]) for c in (train, noisy)]
    assert [float(c[7]) for c in (train, noisy)] == pytest.approx(
        declared_tests.holm(ps), abs=1e-4
    )  # over two
    assert any(
        line.startswith("| Wilcoxon signed-rank, d | clean-test mean |")
        for line in section(lines, ROBUSTNESS)
    )
    assert (tmp_path / "out" / "clean_vs_noisy.png").stat().st_size > 10000
    del_clean = tmp_path / "no_clean"
    shutil.copytree(tmp_path / "runs", del_clean)
    for path in del_clean.glob("*/eval_clean.*"):
        path.unlink()
    without = report_of(del_clean, tmp_path / "out2")
    assert (
        not any("clean" in line for line in without)
        and not (tmp_path / "out2" / "clean_vs_noisy.png").exists()
    )


def test_heldout_design_d_on_one_scale_and_one_holm_family_of_three(tmp_path):
    """--design heldout: d by hand, every score's (the noisy and the clean test's too) divided by PPO's mean
    final training return minus random; the exact sign-flip p of 2^15 patterns; the percentile CI over
    seeds within envs; Holm over exactly the three tests; the direction of the mean; no AUC row."""
    family = DESIGNS["heldout"].family
    assert family == ("clean_mean", "final_avg_return", "test_mean")
    d, gain, noisy = heldout_study(tmp_path / "runs")
    groups = groups_of(load_runs(str(tmp_path / "runs"))[0])
    strata, tests, _ = DESIGNS["heldout"].pooled_tests(groups, "ppo_ms", "standard", family)
    for s in family:
        assert sorted(strata[s]) == list(HELDOUT_ENVS)
        for env in HELDOUT_ENVS:
            assert strata[s][env] == pytest.approx(d[s][env], rel=1e-9)
    # the one-scale rule: Swimmer's noisy-test difference over 40 (training), not over 5 (its noisy test's)
    assert strata["test_mean"]["Swimmer-v5"] == pytest.approx(np.array([0.1, 0.05, 0.15, -0.025, 0.075]))
    own = DESIGNS["default"].pooled_tests(groups, "ppo_ms", "standard", family)[0]  # its own scale
    assert own["test_mean"]["Swimmer-v5"] == pytest.approx(np.array(gain["test_mean"]["Swimmer-v5"]) / 5.0)
    assert own["test_mean"]["Walker2d-v5"] == pytest.approx(np.array(gain["test_mean"]["Walker2d-v5"]) / 1300)
    assert own["clean_mean"]["Swimmer-v5"] == pytest.approx(d["clean_mean"]["Swimmer-v5"])  # as in 5M
    lines = report_of(tmp_path / "runs", tmp_path / "out", design="heldout")
    table = section(lines, HELDOUT_PRIMARY)
    pooled = {s: np.concatenate([d[s][e] for e in HELDOUT_ENVS]) for s in family}
    p = {s: sign_flip_by_enumeration(x) for s, x in pooled.items()}  # all 2^15 patterns, written out
    order = sorted(p, key=p.get)  # Holm over the three, by hand
    holm, running = {}, 0.0
    for rank, s in enumerate(order):
        running = holm[s] = max(running, min(1.0, (3 - rank) * p[s]))
    assert (
        holm["clean_mean"] == 3 * p["clean_mean"] and p["final_avg_return"] < 0.1 < holm["final_avg_return"]
    )
    for s in family:
        cells = row(table, SCORES[s], "primary")
        mean, low, high = cell_interval(cells[4])
        assert cells[3] == "15" and mean == pytest.approx(pooled[s].mean(), abs=0.005)
        expected = numpy_bootstrap([d[s][e] for e in HELDOUT_ENVS], lambda c: np.concatenate(c).mean())
        assert (low, high) == pytest.approx(expected, abs=0.02)
        assert cells[5] == f"{np.sum(pooled[s] > 0)} of 15"
        assert (cells[6], cells[7]) == (fmt_p(p[s]), fmt_p(holm[s]))
        assert cells[8] == ("passes: PPO_MS higher" if holm[s] < 0.05 else "does not pass")
    assert row(table, "clean-test mean", "primary")[8] == "passes: PPO_MS higher"
    assert [line.split(" | ")[0] for line in table if line.startswith("| ")][1:] == [
        "| final average training return",
        "| noisy-test mean",
        "| clean-test mean",
    ]  # the three tests, no AUC row, no family of its own
    text = " ".join(table)
    assert "Holm over the 3 primary tests" in text and "the same scale for every score" in text
    assert any('rule for every row: results/heldout/README.md, "The declared tests"' in x for x in lines)
    assert "## Robustness of the normalisation: PPO_MS against PPO" not in lines
    walker = row(lines, "Walker2d-v5", "5", PER_ENV.format("PPO_MS", "paired by seed", "noisy-test mean"))
    assert walker[3] == f"{np.mean(noisy['Walker2d-v5']):.1f}" and walker[5] == "3 of 5"  # the env's units
    assert walker[4].startswith(f"{np.mean(gain['test_mean']['Walker2d-v5']):+.1f} [")
    clean = PER_ENV.format("PPO_MS", "paired by seed", "clean-test mean")
    assert row(lines, "Swimmer-v5", "5", clean)[5] == "5 of 5"


def test_the_learned_std_design_leaves_an_env_where_ppo_is_no_better_than_random_out_and_names_it(tmp_path):
    """--design learned_std: the held-out design (one scale, one Holm family of three), but Hopper-v4, where
    PPO's mean final training return (10) lies below the random return (17.67), leaves the pool and the
    table names it; the held-out design keeps it, divided by its negative scale."""
    d, _, _ = heldout_study(tmp_path / "runs")
    for seed, final in enumerate([8.0, 9.0, 10.0, 11.0, 12.0], start=1):  # scale 10 - 17.67 < 0
        for method, gain in (("ppo", 0.0), ("ppo_ms", 5.0)):
            run = write_fake_run(
                tmp_path / "runs", "Hopper-v4", method, seed, final + gain, [1.0, final], [final]
            )
            write_early_stopped_test(run, [final + gain], "eval_clean", "none")
    groups = groups_of(load_runs(str(tmp_path / "runs"))[0])
    family = DESIGNS["learned_std"].family
    assert (
        family == DESIGNS["heldout"].family and DESIGNS["learned_std"].unit_of == DESIGNS["heldout"].unit_of
    )
    strata = DESIGNS["learned_std"].pooled_tests(groups, "ppo_ms", "standard", family)[0]
    kept = DESIGNS["heldout"].pooled_tests(groups, "ppo_ms", "standard", family)[0]
    for s in family:
        assert sorted(strata[s]) == list(HELDOUT_ENVS) and sorted(kept[s]) == sorted(
            [*HELDOUT_ENVS, "Hopper-v4"]
        )
        for env in HELDOUT_ENVS:
            assert strata[s][env] == pytest.approx(d[s][env], rel=1e-9)
    assert kept["final_avg_return"]["Hopper-v4"] == pytest.approx(np.full(5, 5.0 / (10.0 - 17.67)))
    text = " ".join(
        section(report_of(tmp_path / "runs", tmp_path / "out", design="learned_std"), HELDOUT_PRIMARY)
    )
    assert "Left out of the pool, PPO's scale at or below 0 there: Hopper-v4." in text
    assert "pooled over LunarLanderContinuous-v3, Swimmer-v5, Walker2d-v5." in text
    heldout = " ".join(
        section(report_of(tmp_path / "runs", tmp_path / "out2", design="heldout"), HELDOUT_PRIMARY)
    )
    assert "Left out" not in heldout and "Hopper-v4, LunarLanderContinuous-v3" in heldout


def test_heldout_robustness_rows_leave_each_env_out(tmp_path):
    """Each env left out in turn: the mean of d and the exact sign-flip p over the other 10 pairs; the largest
    env's share of the sum of d; the median of d."""
    d, _, _ = heldout_study(tmp_path / "runs")
    lines = section(report_of(tmp_path / "runs", tmp_path / "out", design="heldout"), HELDOUT_ROBUST)
    rows = [line for line in lines if line.startswith("| ")][1:]
    assert len(rows) == 3 * (3 + 2)  # per score: 3 envs left out, the share, the median
    for s in ("clean_mean", "final_avg_return", "test_mean"):
        for env in HELDOUT_ENVS:
            rest = np.concatenate([d[s][e] for e in HELDOUT_ENVS if e != env])
            cells = row(lines, SCORES[s], f"{env} left out")
            assert cells[3] == "10" and cells[4].startswith("mean of d ")
            assert float(cells[4].split()[-1]) == pytest.approx(rest.mean(), abs=0.0051)
            assert cells[5] == fmt_p(sign_flip_by_enumeration(rest))
        sums = {e: d[s][e].sum() for e in HELDOUT_ENVS}
        top = max(sums, key=lambda e: abs(sums[e]))
        share = row(lines, SCORES[s], "the largest env's share of the sum of d")
        assert share[3:5] == ["15", f"{top} {sums[top] / sum(sums.values()):.0%}"]
        median = row(lines, SCORES[s], "median of d")
        assert float(median[4]) == pytest.approx(np.median(np.concatenate(list(d[s].values()))), abs=0.0051)
    # by hand: the training return's d sum to 0.45 (Walker2d), 2.25 (Swimmer) and -0.22 (LunarLander), so
    # Swimmer gives 2.25 / 2.48 of the sum; without it, the mean of the 10 others is 0.23 / 10
    assert row(lines, "final average training return", "the largest env's share of the sum of d")[4] == (
        "Swimmer-v5 91%"
    )
    assert row(lines, "final average training return", "Swimmer-v5 left out")[4] == "mean of d +0.02"


# sha256 of existing_fake_study's results.md (no figures) as report.py wrote it before the held-out design,
# but for two changes since, checked line by line against it: the header's scores (the clean test) and
# "bit for bit on one machine", and the pairing check's list of the pairs apart with their machines
DEFAULT_RESULTS_MD = "7a1f6e2528672cfb5585d8e0a0e5f421d92207003278df4ebf6a9653c8f8b13c"


def test_the_default_design_writes_the_results_md_it_wrote_before_the_heldout_design(tmp_path):
    existing_fake_study(tmp_path / "runs")
    lines = report_of(tmp_path / "runs", tmp_path / "out")
    text = (tmp_path / "out" / "results.md").read_bytes()
    assert hashlib.sha256(text).hexdigest() == DEFAULT_RESULTS_MD
    assert report_of(tmp_path / "runs", tmp_path / "explicit", design="default") == lines
    assert (tmp_path / "explicit" / "results.md").read_bytes() == text
    assert "## Robustness of the normalisation: PPO_MS against PPO" in lines


HELDOUT_RUNS = os.path.join(ROOT, "results", "heldout", "runs")


HELDOUT_FILES = sorted(
    ["summary.json", "progress.csv", "eval.json", "eval.csv", "eval_clean.json", "eval_clean.csv"]
    + ["agent.pt", "act_check.json"]
)


def read_json(*parts):
    with open(os.path.join(*parts)) as f:
        return json.load(f)


# Each declared grid's records: (envs, seeds, the folders' preset, total_timesteps, the steps that fit in
# whole rollouts, progress.csv's rows, each test's episodes, the flags every run shares)
GRIDS = {
    "heldout": (HELDOUT_ENVS, 5, "standard", 5_000_000, 4_999_168, 2441, 500, {"std_preset": "standard"}),
    "learned_std": (
        ("Ant-v4", "HalfCheetah-v4", "Hopper-v4", "BipedalWalker-v3", *HELDOUT_ENVS),
        10,
        "learned",
        1_000_000,
        999_424,
        488,
        100,
        {"std_mode": "learned", "ent_coef": 0.0, "compiled_by_process": [True]},
    ),
}


@pytest.mark.parametrize("study", GRIDS)
def test_every_committed_record_of_a_declared_grid_is_complete_and_of_its_design(study):
    """results/<study>/runs, as far as the grid got: each record holds its 8 files, trained its budget in
    whole rollouts by the one pinned ppo_ms.py with the study's flags, both tests from eval seed 12345 by
    that same file, and each PPO_MS run's threshold is Eq. 5.1 with factor 0.8 on the best episode of its
    seed's PPO run."""
    import ppo_ms

    envs, seeds, grid_preset, budget, steps, rows, episodes, flags = GRIDS[study]
    runs = os.path.join(ROOT, "results", study, "runs")
    names = sorted(os.listdir(runs))
    assert names, f"no {study} record committed"
    versions = set()
    for name in names:
        env, method, preset, seed = name.split("__")
        assert (env in envs, method, preset, seed) in [
            (True, m, grid_preset, f"s{k}") for m in ("ppo", "ppo_ms") for k in range(1, seeds + 1)
        ], name
        assert sorted(os.listdir(os.path.join(runs, name))) == HELDOUT_FILES, name
        s = read_json(runs, name, "summary.json")
        assert (s["env_id"], s["exp_name"], f"s{s['seed']}") == (env, method, seed)
        assert {k: s[k] for k in flags} == flags, name
        assert (s["total_timesteps"], s["global_step"], s["interrupted"]) == (budget, steps, False), name
        assert (
            s["ms_enabled"] == (method == "ppo_ms")
            and s["ms_p"] == 0.95
            and s["ms_threshold_mode"] == "fixed"
        )
        with open(os.path.join(runs, name, "progress.csv")) as f:
            assert len(f.read().splitlines()) == 1 + rows, name
        versions.add((s["code_sha256"], s["git_commit"]))
        for test, noise in (("eval.json", "mixed"), ("eval_clean.json", "none")):
            e = read_json(runs, name, test)
            assert (e["env_id"], e["episodes"], e["noise"], e["eval_seed"]) == (env, episodes, noise, 12345)
            assert e["code_sha256"] == e["trained_code_sha256"] == s["code_sha256"], name
        if method == "ppo_ms":
            partner = name.replace("__ppo_ms__", "__ppo__")
            assert partner in names, f"{name} before its PPO run"
            best = read_json(runs, partner, "summary.json")["best_return"]
            assert s["ms_threshold"] == pytest.approx(ppo_ms.threshold_ms(best, 0.8), rel=1e-9, abs=1e-9), (
                name
            )
    assert len(versions) == 1, f"the records come from {len(versions)} code versions: {versions}"


def git_or_skip(what):
    """git's path, or skip: outside a git checkout `what` cannot be read."""
    git = shutil.which("git")
    if not git or subprocess.run([git, "-C", ROOT, "rev-parse"], capture_output=True).returncode:
        pytest.skip(f"not a git checkout: {what} cannot be read")
    return git


def git_log(git, *args):
    """The commits (hashes) `git log` lists for args, newest first."""
    out = subprocess.run([git, "-C", ROOT, "log", "--format=%H", *args], capture_output=True, text=True)
    return out.stdout.split()


def declaring_commit(git, study):
    """The one commit that added results/<study>/README.md, which adds no record of the study; every commit
    that touched its records comes after it."""
    declared = git_log(git, "--diff-filter=A", "--", f"results/{study}/README.md")
    assert len(declared) == 1
    added = subprocess.run(
        [git, "-C", ROOT, "show", "--name-only", "--format=", declared[0]], capture_output=True, text=True
    ).stdout.split()
    assert f"results/{study}/README.md" in added
    assert not [p for p in added if p.startswith(f"results/{study}/runs/")]
    for commit in git_log(git, "--", f"results/{study}/runs"):
        ancestor = [git, "-C", ROOT, "merge-base", "--is-ancestor", declared[0], commit]
        assert subprocess.run(ancestor).returncode == 0 and commit != declared[0], commit
    return declared[0]


def test_the_heldout_declaration_precedes_every_record_and_carries_none():
    """The commit that added results/heldout/README.md adds no record; every record's commit comes after
    it, and every record trained from it (the grid's pinned worktree)."""
    declared = declaring_commit(git_or_skip("the order of commits"), "heldout")
    assert git_log(git_or_skip("the records' commits"), "--", "results/heldout/runs")
    trained_from = {
        read_json(HELDOUT_RUNS, n, "summary.json")["git_commit"] for n in os.listdir(HELDOUT_RUNS)
    }
    assert trained_from == {declared}, trained_from


def declared_sections(text):
    """The page's '## Design' and '## The declared tests' sections, as one string (a page's last section
    has no blank line before a next one: trailing blank lines do not count)."""
    keep, out = False, []
    for line in text.splitlines():
        if line.startswith("## "):
            keep = line in ("## Design", "## The declared tests")
        if keep:
            out.append(line)
    return "\n".join(out).rstrip()


@pytest.mark.parametrize("study", ["heldout", "learned_std"])
def test_a_declared_page_keeps_its_declared_sections_as_committed_before_the_runs(study):
    """Results are added to results/<study>/README.md, never into its design or its declared tests: both
    sections equal the ones of the commit that declared them."""
    git = git_or_skip("the declaring commit")
    declared = git_log(git, "--diff-filter=A", "--", f"results/{study}/README.md")[-1]
    show = [git, "-C", ROOT, "show", f"{declared}:results/{study}/README.md"]
    then = declared_sections(subprocess.run(show, capture_output=True, text=True, check=True).stdout)
    with open(os.path.join(ROOT, "results", study, "README.md")) as f:
        now = declared_sections(f.read())
    assert "sign-flip" in then and "Three primary tests" in then
    assert now == then


def test_the_learned_std_declaration_precedes_every_record_and_carries_none():
    """As the held-out study's: the commit that added results/learned_std/README.md adds no record, and each
    record (none, before the grid started) comes in a later commit and trained from that one."""
    declared = declaring_commit(git_or_skip("the order of commits"), "learned_std")
    runs = os.path.join(ROOT, "results", "learned_std", "runs")
    names = sorted(os.listdir(runs)) if os.path.isdir(runs) else []
    trained_from = {read_json(runs, n, "summary.json")["git_commit"] for n in names}
    assert trained_from <= {declared}, trained_from
    assert all(read_json(runs, n, "summary.json")["std_mode"] == "learned" for n in names)
