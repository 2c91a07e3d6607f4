"""Tests of tools/reporting/groups.py: the best returns ppo_ms.py's thresholds read, and the factor sweep's
factors and pick."""

import glob
import os
import re
import shutil

import pytest
from fake_studies import (
    HELDOUT_ENVS,
    ROOT,
    eq_5_1,
    factor_study,
    fake_group,
    report_of,
    row,
    run_report,
    section,
    write_fake_run,
)
from reporting.groups import best_return, factor_of, groups_of, reference_returns
from reporting.pages import write_report
from reporting.runs import load_runs

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")


def test_best_return_of_one_seed(tmp_path):
    for seed, best in ((1, 50.0), (2, 80.0), (3, 20.0)):
        write_fake_run(tmp_path / "runs", "Hopper-v4", "ppo", seed, 1.0, [1.0, best], [1.0])
    write_fake_run(tmp_path / "runs", "Hopper-v4", "ppo_ms", 3, 1.0, [1.0, 999.0], [1.0])
    runs, _ = load_runs(str(tmp_path / "runs"))
    assert best_return(runs, "Hopper-v4", "standard", "ppo") == 80.0
    assert best_return(runs, "Hopper-v4", "standard", "ppo", seed=3) == 20.0

    def cli(*flags):
        return run_report("best-return", "--runs", str(tmp_path / "runs"), "--env-id", "Hopper-v4", *flags)

    assert cli("--seed", "1").stdout.strip() == "50.0"
    missing = cli("--seed", "4")
    assert missing.returncode == 2 and missing.stderr.startswith("error:") and not missing.stdout
    assert cli("--expect-seeds", "3").stdout.strip() == "80.0" and cli("--expect-seeds", "4").returncode == 2


def test_best_return_reads_the_runs_with_ms_off_whatever_their_name(tmp_path):
    """ppo_ms.py's default names: a --no-ms run is ppo, and one named otherwise still counts; --exp-name,
    given, narrows to its runs; a PPO_MS run, whatever its name, never counts."""
    root = tmp_path / "runs"
    write_fake_run(root, "Hopper-v4", "ppo", 1, 1.0, [1.0, 50.0], [1.0])
    write_fake_run(root, "Hopper-v4", "mine", 2, 1.0, [1.0, 70.0], [1.0], ms_enabled=False)
    write_fake_run(root, "Hopper-v4", "ppo_ms", 1, 1.0, [1.0, 999.0], [1.0])
    write_fake_run(root, "Hopper-v4", "ppo_like", 1, 1.0, [1.0, 888.0], [1.0], ms_enabled=True)
    runs, _ = load_runs(str(root))
    assert best_return(runs, "Hopper-v4", "standard") == 70.0
    assert best_return(runs, "Hopper-v4", "standard", "ppo") == 50.0

    def cli(*flags):
        return run_report("best-return", "--runs", str(root), "--env-id", "Hopper-v4", *flags)

    assert cli().stdout.strip() == "70.0" and cli("--exp-name", "ppo").stdout.strip() == "50.0"
    assert cli("--expect-seeds", "2").stdout.strip() == "70.0"
    refused = cli("--exp-name", "ppo_ms")
    assert refused.returncode == 2 and "no finished ppo_ms (MS off) run of Hopper-v4" in refused.stderr


def test_report_help_lists_every_command_the_pages_document():
    """Each `tools/report.py <command>` on the README and the results pages is in report.py --help."""
    pages = [
        os.path.join(ROOT, "README.md"),
        *glob.glob(os.path.join(ROOT, "results", "**", "*.md"), recursive=True),
    ]
    text = " ".join(" ".join(open(page).read().split()) for page in pages)
    documented = set(re.findall(r"tools/report\.py ([a-z][a-z-]*)", text))
    shown = run_report("--help").stdout
    assert {"summary", "act-check", "filmstrip", "reference-returns"} <= documented
    assert not [command for command in documented if f"report.py {command}" not in shown]


def test_reference_returns_are_the_median_of_each_ppo_runs_best(tmp_path):
    root = tmp_path / "runs"
    fake_group(root, "Hopper-v4", "ppo", [10.0, 30.0, 20.0], total_timesteps=1000)  # bests 10, 30, 20
    fake_group(root, "HalfCheetah-v4", "ppo", [5.0, 7.0], total_timesteps=1000)  # bests 5, 7
    fake_group(root, "Hopper-v4", "ppo_ms", [99.0, 99.0, 99.0])  # not PPO: not counted
    out = run_report("reference-returns", "--runs", str(root))
    assert out.returncode == 0
    assert out.stdout.splitlines() == [
        "# HalfCheetah-v4: median over 2 ppo runs (seeds 1-2, 1000 steps) of each run's best training "
        "episode: 6.0",
        "# Hopper-v4: median over 3 ppo runs (seeds 1-3, 1000 steps) of each run's best training "
        "episode: 20.0",
        'REFERENCE_BEST_RETURNS = {"HalfCheetah-v4": 6.0, "Hopper-v4": 20.0}',
    ]
    gappy = tmp_path / "gappy"  # seeds with gaps are listed as they are, not as min-max
    for seed in (2, 4, 5, 10):
        write_fake_run(gappy, "Ant-v4", "ppo", seed, 50.0, [1.0, 50.0], [50.0])
    assert run_report("reference-returns", "--runs", str(gappy)).stdout.startswith(
        "# Ant-v4: median over 4 ppo runs (seeds 2, 4-5, 10, "
    )
    empty = run_report("reference-returns", "--runs", str(root), "--exp-name", "ppo_weak")
    assert empty.returncode == 2 and empty.stderr.startswith("error: no finished ppo_weak runs")


def test_ppo_ms_threshold_table_is_reference_returns_of_the_committed_studies():
    """ppo_ms.py's REFERENCE_BEST_RETURNS is `report.py reference-returns` on the PPO runs of results/5m/runs
    (the paper's four envs) and results/heldout/runs (the three held-out envs): 5 seeds of each env at the
    paper's budget. Code and records cannot drift apart (the table holds the records' medians rounded to 0.1,
    the same on every machine)."""
    import ppo_ms

    runs = [
        r for study in ("5m", "heldout") for r in load_runs(os.path.join(ROOT, "results", study, "runs"))[0]
    ]
    table = reference_returns(runs)
    assert {env: value for env, (value, _, _) in table.items()} == ppo_ms.REFERENCE_BEST_RETURNS
    assert sorted(table) == sorted(
        ["Ant-v4", "BipedalWalker-v3", "HalfCheetah-v4", "Hopper-v4", *HELDOUT_ENVS]
    )
    assert [(sorted(seeds), budgets) for _, seeds, budgets in table.values()] == [
        (list(range(1, 6)), ["5000000"])
    ] * 7


def test_factor_is_read_back_from_eq_5_1_and_the_pick_is_the_best_mean_auc_a_tie_to_the_larger(tmp_path):
    root = tmp_path / "runs"
    factor_study(
        root, {0.2: 10.0, 0.5: 30.0, 0.8: 30.0, 0.9: 20.0}, {0.2: 50.0, 0.5: 40.0, 0.8: -10.0, 0.9: 0.0}
    )
    runs, _ = load_runs(str(root))
    groups = groups_of(runs)
    for r in runs:  # the factor comes back from the threshold alone, with a negative best return too
        expected = {"ppo": None, "ppo_ms": 0.8}.get(r["exp_name"], None)
        if r["exp_name"].startswith("ppo_ms_f"):
            expected = float(r["exp_name"][len("ppo_ms_f") :])
        assert factor_of(r, groups) == expected, r["name"]
    pick = [
        run_report(
            "pick-factor",
            "--runs",
            str(root),
            "--env-id",
            env,
            "--expect-seeds",
            "2",
            "--expect-factors",
            "0.2,0.5,0.8,0.9",
        )
        for env in ("Hopper-v4", "BipedalWalker-v3")
    ]
    assert [p.stdout for p in pick] == ["0.80\n", "0.20\n"] and {p.returncode for p in pick} == {0}
    lines = report_of(root, tmp_path / "out")
    table = "## Threshold factor (Fig. 3): each factor's runs and the pick"
    assert row(lines, "Hopper-v4", "0.80 (picked)", table)[4:7] == ["70.0", "30.0", "30.0"]
    assert row(lines, "Hopper-v4", "0.50", table)[7] == "s101: 500, s102: 500"
    assert row(lines, "Hopper-v4", "0.90", table)[7] == "s101: never, s102: never"
    assert row(lines, "BipedalWalker-v3", "0.20 (picked)", table)[3] == "2"
    assert sum("(picked)" in line for line in section(lines, table)) == 2
    shutil.copytree(root, tmp_path / "short_runs")  # a factor short of PPO's seeds
    shutil.rmtree(tmp_path / "short_runs" / "Hopper-v4__ppo_ms_f0.20__standard__s102")
    short = report_of(tmp_path / "short_runs", tmp_path / "short")
    assert row(short, "Hopper-v4", "0.80 (best so far)", table)
    assert row(short, "BipedalWalker-v3", "0.20 (picked)", table)
    unequal = run_report("pick-factor", "--runs", str(tmp_path / "short_runs"), "--env-id", "Hopper-v4")
    assert unequal.returncode == 2 and "fewer than 2 finished runs: 0.20 (1 runs)" in unequal.stderr
    assert run_report("pick-factor", "--runs", str(root), "--env-id", "Hopper-v4").stdout == "0.80\n"
    two_presets = tmp_path / "two_presets"  # another preset's factor runs stay out of the pick
    shutil.copytree(root, two_presets)
    for seed, best in ((101, 200.0), (102, 300.0)):
        write_fake_run(
            two_presets,
            "Hopper-v4",
            "ppo",
            seed,
            best,
            [best],
            [best],
            preset="greedy",
            ms_threshold=None,
            ms_active_from_step=None,
        )
        write_fake_run(
            two_presets,
            "Hopper-v4",
            "ppo_ms_f0.30",
            seed,
            0.0,
            [99.0] * 3,
            [99.0],
            preset="greedy",
            ms_threshold=eq_5_1(best, 0.3),
        )
    assert run_report("pick-factor", "--runs", str(two_presets), "--env-id", "Hopper-v4").stdout == "0.80\n"
    # tuning seeds carry no test; their README block: the factor table
    tuning, parts = write_report(runs, str(tmp_path / "t"), primary="none")
    assert [title for title, _, shown in parts if shown] == ["", table[3:]]
    assert any(line.startswith("## Primary") for line in lines)
    assert not any(line.startswith("## Primary") for line in tuning)
    for flags, words in (
        (["--expect-seeds", "3"], "fewer than 3 finished runs: 0.20 (2 runs)"),
        (["--expect-factors", "0.2 0.6"], "0.60 (0 runs)"),
    ):
        refused = run_report("pick-factor", "--runs", str(root), "--env-id", "Hopper-v4", *flags)
        assert refused.returncode == 2 and words in refused.stderr and len(refused.stderr.splitlines()) == 1
