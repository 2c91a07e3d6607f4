"""Tests of tools/reporting/tables.py: Tables 2-4, the questions table, the IQM over envs, the pairing
check and the trained agents' table, against direct computation."""

import numpy as np
import pytest
from declared_tests import RANDOM_RETURN
from fake_studies import (
    AGGREGATE,
    PAIRED_FINAL,
    PRIMARY,
    TABLE2,
    TABLE3,
    fake_group,
    report_of,
    row,
    section,
    write_fake_run,
)
from reporting.groups import best_return
from reporting.runs import load_runs
from reporting.tables import first_difference

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")


def test_report_tables_match_direct_computation(tmp_path):
    finals = {"ppo": [10.0, 30.0, 20.0, 100.0], "ppo_ms": [15.0, 25.0, 35.0, 45.0]}
    for method, values in finals.items():
        fake_group(tmp_path / "runs", "Hopper-v4", method, values, offset=3.0)
    lines = report_of(tmp_path / "runs", tmp_path / "out", figures=True)
    text = (tmp_path / "out" / "results.md").read_text()
    ppo, ms = row(lines, "Hopper-v4", "PPO", TABLE2), row(lines, "Hopper-v4", "PPO_MS", TABLE2)
    # | env | method | seeds | mean | IQM [95% CI] | per seed | paper | minus PPO, per seed |
    assert ppo[3] == "4 of 4" and float(ppo[4]) == pytest.approx(40.0) and float(ms[4]) == pytest.approx(30.0)
    assert ppo[6] == "10.0, 30.0, 20.0, 100.0" and ppo[5] == ms[5] == "n/a (n < 5)"  # 4 seeds: no IQM
    assert float(ppo[7]) == 1450.77 and float(ms[7]) == 2270.31  # the paper's
    assert ms[8] == "+5.0, -5.0, +15.0, -55.0"  # PPO_MS minus PPO, seed by seed
    ms3 = row(lines, "Hopper-v4", "PPO_MS", TABLE3)  # one value per agent: the mean of its episodes
    assert ms3[6] == "18.0, 28.0, 38.0, 48.0" and float(ms3[4]) == pytest.approx(33.0)
    assert ms3[8] == "+5.0, -5.0, +15.0, -55.0"
    assert float(ms3[7]) == 2420.57 and "Noise: mixed; episodes per agent: 3." in lines
    table4 = next(
        line for line in lines if line.startswith("| Hopper-v4 | PPO_MS (4 of 4 seeds active) | 4 of 4 |")
    )
    assert "12.50%" in table4 and "87.50%" in table4 and "25.00%" in table4  # mean of 0.05..0.20; 0.1..0.4
    assert "1000, 2000, 3000, 4000" in table4 and "Code: ppo_ms.py sha256 c0de (8 runs, git abc1234)." in text
    for name in ("curves.png", "violins.png", "penalty.png", "profile.png"):
        assert (tmp_path / "out" / name).stat().st_size > 0
    runs, _ = load_runs(str(tmp_path / "runs"))
    assert best_return(runs, "Hopper-v4", "standard", "ppo") == 100.0


def test_report_questions_table(tmp_path):
    for method, finals in (("ppo", [1.0, 2.0]), ("ppo_ms", [3.0, 4.0]), ("ppo_ms_dynamic", [5.0, 7.0])):
        fake_group(tmp_path / "runs", "Hopper-v4", method, finals, offset=1.0)
    lines = report_of(tmp_path / "runs", tmp_path / "out", figures=True)
    start = lines.index("## The study's questions")
    rows = [line for line in lines[start:] if line.startswith("| Hopper-v4 |")]
    assert [r.split("|")[2].strip() for r in rows] == ["PPO", "PPO_MS", "PPO_MS dynamic"]
    dynamic = [c.strip() for c in rows[2].split("|")]
    assert dynamic[3] == "2 of 2" and float(dynamic[4]) == 6.0 and dynamic[5] == "n/a (n < 5)"
    assert float(dynamic[6]) == 7.0 and dynamic[7] == "7.50%"
    assert (tmp_path / "out" / "questions.png").stat().st_size > 0


def test_small_groups_get_each_seed_not_an_iqm_or_ci(tmp_path):
    fake_group(tmp_path / "runs", "Hopper-v4", "ppo", [10.0, 20.0, 60.0])
    fake_group(tmp_path / "runs", "Hopper-v4", "ppo_ms", [11.0, 25.0, 30.0])
    lines = report_of(tmp_path / "runs", tmp_path / "out")
    for table in (TABLE2, TABLE3):
        ppo = row(lines, "Hopper-v4", "PPO", table)
        assert ppo[5] == "n/a (n < 5)" and not any("[" in c for c in ppo) and float(ppo[4]) == 30.0
    assert row(lines, "Hopper-v4", "PPO", TABLE2)[6] == "10.0, 20.0, 60.0"
    assert row(lines, "Hopper-v4", "3", PAIRED_FINAL)[4] == "-8.0 (n < 5)"  # the mean difference, no CI
    assert row(lines, "Hopper-v4", "3", PAIRED_FINAL)[8] == "0.56"  # P: 5 of 9 pairs of runs, no CI


def test_aggregate_over_envs_normalises_by_ppo_and_random(tmp_path):
    random = RANDOM_RETURN
    for env, ppo, ms in (
        ("Hopper-v4", [100.0, 300.0], [400.0, 500.0]),
        ("Ant-v4", [0.0, 20.0], [-46.95, 60.0]),
    ):
        fake_group(tmp_path / "runs", env, "ppo", ppo)
        fake_group(tmp_path / "runs", env, "ppo_ms", ms)
    lines = report_of(tmp_path / "runs", tmp_path / "out")
    expected = np.mean(
        [(x - random["Hopper-v4"]) / (200.0 - random["Hopper-v4"]) for x in (400.0, 500.0)]
        + [(x - random["Ant-v4"]) / (10.0 - random["Ant-v4"]) for x in (-46.95, 60.0)]
    )
    ms = row(lines, "PPO_MS", "Ant-v4, Hopper-v4", AGGREGATE)
    assert ms[3] == "2" and ms[4] == f"mean {expected:.2f} (n < 5)"
    ppo = next(line for line in lines if line.startswith("| PPO | Ant-v4, Hopper-v4 |"))
    assert "| mean 1.00 (n < 5) |" in ppo
    assert any("(x - random) / (PPO mean - random)" in line for line in lines)
    # | score | test | pairs | mean of d [95% CI] | pairs above 0 | p | Holm p | result | P, unpaired, mean |
    both = row(lines, "final average training return", "primary", PRIMARY)
    # P = (1 + 2 of 4 pairs) / 2; by seed, PPO_MS is above PPO but for Ant's seed 1
    assert both[5] == "3 of 4" and both[9] == "0.75"
    fake_group(tmp_path / "runs", "HalfCheetah-v4", "ppo", [0.0, 0.0])  # an env still filling up, PPO_MS
    fake_group(tmp_path / "runs", "HalfCheetah-v4", "ppo_ms", [99.0])  # at 1 seed: left out of the averages
    lines = report_of(tmp_path / "runs", tmp_path / "out")
    assert row(lines, "PPO_MS", "Ant-v4, Hopper-v4", AGGREGATE)[4] == f"mean {expected:.2f} (n < 5)"
    both = row(lines, "final average training return", "primary", PRIMARY)
    assert both[9] == "0.75" and both[5] == "4 of 5"  # P's mean leaves it out; the test takes every pair
    assert row(lines, "HalfCheetah-v4", "1", PAIRED_FINAL)[5] == "1 of 1"


def test_aggregate_over_envs_has_a_row_for_every_method_of_the_study(tmp_path):
    for env in ("Hopper-v4", "Ant-v4"):  # the factor test's method: not one of NAMES
        fake_group(tmp_path / "runs", env, "ppo", [100.0, 300.0])
        fake_group(tmp_path / "runs", env, "ppo_ms_tuned", [200.0, 200.0])
    fake_group(tmp_path / "runs", "Hopper-v4", "ppo_ms_f0.40", [200.0, 200.0])  # on one env: no average
    lines = report_of(tmp_path / "runs", tmp_path / "out")
    tuned = row(lines, "PPO_MS picked factor", "Ant-v4, Hopper-v4", AGGREGATE)
    assert tuned[3] == "2" and tuned[4] == "mean 1.00 (n < 5)"
    assert not any(line.startswith("| PPO_MS factor 0.40 |") for line in section(lines, AGGREGATE))


def test_pairing_check_flags_a_pair_that_parts_before_ms_activates(tmp_path):
    # progress rows at steps 1000, 2000, 3000; PPO and PPO_MS differ from step 2000 on (returns 5 vs 6)
    root = tmp_path / "runs"
    for seed in (1, 2, 3):  # MS active from 1000 * seed: only seed 1 parts after it activated
        write_fake_run(root, "Hopper-v4", "ppo", seed, 5.0, [1.0, 5.0, 2.0], [5.0])
        write_fake_run(root, "Hopper-v4", "ppo_ms", seed, 6.0, [1.0, 6.0, 2.0], [6.0])
    write_fake_run(root, "Hopper-v4", "ppo", 4, 5.0, [1.0, 5.0, 2.0], [5.0])  # never active, identical
    write_fake_run(root, "Hopper-v4", "ppo_ms", 4, 5.0, [1.0, 5.0, 2.0], [5.0], ms_active_from_step=None)
    write_fake_run(root, "Hopper-v4", "ppo", 5, 5.0, [1.0, 5.0, 2.0], [5.0])  # never active, differs
    cpu = {"cpu": "AMD EPYC", "cores": 2, "torch": "2.13.0+cpu"}  # its record names its machine
    write_fake_run(
        root, "Hopper-v4", "ppo_ms", 5, 5.0, [1.0, 5.0, 2.5], [5.0], ms_active_from_step=None, machine=cpu
    )
    lines = report_of(root, tmp_path / "out")
    cells = row(
        lines, "Hopper-v4", "PPO_MS", "## Pairing check: PPO_MS's progress.csv against PPO's of the same seed"
    )
    assert cells[3] == "2 of 5"
    assert cells[4] == "s1: 2000 (1000), s2: 2000 (2000), s3: 2000 (3000), s4: none (never), s5: 3000 (never)"
    # the pairs that part before MS activated (s2, s3, s5), each with the machines their records name
    pairing = section(lines, "## Pairing check: PPO_MS's progress.csv against PPO's of the same seed")
    apart = [line for line in pairing if line.startswith("- ")]
    unnamed = "a machine its record does not name"
    assert apart == [
        f"- Hopper-v4 PPO_MS s2: PPO_MS on {unnamed}; PPO on {unnamed}",
        f"- Hopper-v4 PPO_MS s3: PPO_MS on {unnamed}; PPO on {unnamed}",
        f"- Hopper-v4 PPO_MS s5: PPO_MS on AMD EPYC, 2 cores, torch 2.13.0+cpu; PPO on {unnamed}",
    ]
    runs, _ = load_runs(str(root))
    ms4 = next(r for r in runs if r["exp_name"] == "ppo_ms" and r["seed"] == 4)
    assert first_difference(ms4, {"progress": ms4["progress"][:2]}) == 3000  # a shorter base run


def test_the_trained_agents_table_lists_the_seeds_whose_folder_holds_agent_pt(tmp_path):
    root = tmp_path / "runs"
    fake_group(root, "Hopper-v4", "ppo", [1.0, 2.0, 3.0, 4.0])
    fake_group(root, "Hopper-v4", "ppo_ms", [1.0, 2.0, 3.0, 4.0])
    assert not any("trained agents" in line for line in report_of(root, tmp_path / "none"))
    for seed in (1, 2, 4):
        (root / f"Hopper-v4__ppo__standard__s{seed}" / "agent.pt").write_bytes(b"x")
    table = section(report_of(root, tmp_path / "out"), "## The trained agents")
    assert row(table, "Hopper-v4", "PPO") == [
        "",
        "Hopper-v4",
        "PPO",
        "1-2, 4",
        f"`{root}/Hopper-v4__ppo__standard__s<seed>/agent.pt`",
        "",
    ]
    assert not any(line.startswith("| Hopper-v4 | PPO_MS |") for line in table)


STD_MODES = (
    "## Descriptive, no claim: PPO with a learned std beside PPO with Table 1's fixed std (the baseline "
    "study's), and CleanRL's published PPO"
)


def test_a_learned_std_ppo_is_set_beside_the_baseline_studys_fixed_std_ppo_and_cleanrls(tmp_path):
    """Per env both studies have: each PPO's mean +- std over seeds [seeds] of the final training return and
    the noisy test (the mean of its episodes), and CleanRL's published 1M figure where there is one."""
    learned = {"Hopper-v4": [100.0, 200.0, 300.0], "Ant-v4": [10.0, 20.0]}
    fixed = {"Hopper-v4": [1000.0, 1400.0], "Ant-v4": [5.0], "HalfCheetah-v4": [7.0, 9.0]}  # no learned runs
    for env, finals in learned.items():
        for seed, final in enumerate(finals, start=1):
            for method in ("ppo", "ppo_ms"):
                write_fake_run(
                    tmp_path / "runs", env, method, seed, final, [1.0, final], [final + 1.0], "learned"
                )
    for env, finals in fixed.items():
        for seed, final in enumerate(finals, start=1):
            write_fake_run(tmp_path / "base", env, "ppo", seed, final, [1.0, final], [final - 1.0])
    baseline = load_runs(str(tmp_path / "base"))[0]
    lines = report_of(tmp_path / "runs", tmp_path / "out", baseline=baseline)
    table = section(lines, STD_MODES)
    assert any("its actions sampled with the learned std and, for PPO_MS" in line for line in lines)
    rows = [line for line in table if line.startswith("| ") and "env" not in line]
    assert rows == [
        "| Ant-v4 | 15.0 +- 7.1 [2] | 5.0 +- 0.0 [1] | 16.0 +- 7.1 [2] | 4.0 +- 0.0 [1] | - |",
        "| Hopper-v4 | 200.0 +- 100.0 [3] | 1200.0 +- 282.8 [2] | 201.0 +- 100.0 [3] | 1199.0 +- 282.8 [2] "
        "| 2383 +- 272 |",
    ]
    assert STD_MODES not in report_of(tmp_path / "runs", tmp_path / "out2")  # no baseline: no table
