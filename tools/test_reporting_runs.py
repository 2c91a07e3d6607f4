"""Tests of tools/reporting/runs.py: reading run folders (the AUC, the runs that did not finish) and the code
versions the records name."""

import subprocess

import pytest
from fake_studies import ROOT, TABLE2, TABLE3, fake_group, report_of, row, run_report, write_fake_run
from reporting.figures import std_steps
from reporting.runs import area_under_curve, code_versions, load_runs, version_lines

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")


def test_auc_is_the_mean_training_return_over_every_iteration_that_has_one(tmp_path):
    run = write_fake_run(tmp_path / "runs", "Hopper-v4", "ppo", 1, 5.0, [1.0], [5.0])
    (run / "progress.csv").write_text(
        "global_step,episodic_return,std\n1000,,0.6\n2000,10.0,0.6\n3000,,0.6\n"
        "4000,30.0,0.55\n5000,20.0,0.55\n6000,,0.55\n"
    )
    runs, _ = load_runs(str(tmp_path / "runs"))
    assert runs[0]["auc"] == pytest.approx(20.0)  # (10 + 30 + 20) / 3: the empty rows left out, none else
    assert std_steps(runs) == [3000]  # the iteration with std 0.55 starts at step 3000
    assert area_under_curve([{"episodic_return": ""}]) is None
    lines = report_of(tmp_path / "runs", tmp_path / "out")
    auc = row(
        lines,
        "Hopper-v4",
        "PPO",
        "## Learning curve: area under it (AUC, the mean training return over the run)",
    )
    assert auc[6] == "20.0" and auc[7] == "n/a"  # no paper value for the AUC


def test_a_learned_std_run_is_grouped_under_learned_whatever_its_std_preset_flag(tmp_path):
    """--std-mode learned ignores --std-preset (summary.json still copies the flag's default): report.py puts
    such a run in a preset group of its own, "learned", as run_all.sh names its folder."""
    write_fake_run(
        tmp_path / "runs", "Hopper-v4", "ppo", 1, 5.0, [1.0], [5.0], preset="learned", std_mode="learned"
    )
    (tmp_path / "runs" / "Hopper-v4__ppo__learned__s1" / "summary.json").write_text(
        (tmp_path / "runs" / "Hopper-v4__ppo__learned__s1" / "summary.json")
        .read_text()
        .replace('"std_preset": "learned"', '"std_preset": "standard"')
    )
    write_fake_run(tmp_path / "runs", "Hopper-v4", "ppo", 2, 5.0, [1.0], [5.0], std_mode="fixed")
    runs, _ = load_runs(str(tmp_path / "runs"))
    assert sorted((r["seed"], r["std_preset"]) for r in runs) == [(1, "learned"), (2, "standard")]


def test_unfinished_runs_are_listed_not_dropped(tmp_path):
    runs = tmp_path / "runs"
    fake_group(runs, "Hopper-v4", "ppo", [1.0, 2.0, 3.0])
    fake_group(runs, "Hopper-v4", "ppo_ms", [1.0])
    (runs / "Hopper-v4__ppo_ms__standard__s2").mkdir()  # started, no summary.json yet
    (runs / "Hopper-v4__ppo_ms__standard__s2.log").write_text("Traceback\n")
    (runs / "Hopper-v4__ppo_ms__standard__s3.log").write_text("error\n")  # failed before making its folder
    write_fake_run(runs, "Ant-v4", "ppo", 1, 5.0, [5.0], [5.0], interrupted=True)
    (runs / "Hopper-v4__ppo__standard__s3" / "eval.json").unlink()
    (runs / "Hopper-v4__ppo__standard__s3" / "eval.csv").unlink()  # trained, never noise-tested
    r = run_report("--runs", str(runs), "--out", str(tmp_path / "out"), "--no-figures")
    assert r.returncode == 0, r.stderr
    text = (tmp_path / "out" / "results.md").read_text()
    for name, why in (
        ("Hopper-v4__ppo_ms__standard__s2", "no summary.json"),
        ("Hopper-v4__ppo_ms__standard__s3", "no summary.json"),
        ("Ant-v4__ppo__standard__s1", "interrupted"),
        ("Hopper-v4__ppo__standard__s3", "trained, no noisy test"),
    ):
        assert f"| {name} | {why} |" in text and name in r.stderr
    assert str(runs / "Hopper-v4__ppo_ms__standard__s2.log") in text
    lines = text.splitlines()
    assert row(lines, "Hopper-v4", "PPO_MS", TABLE2)[3] == "1 of 3 (not s2, s3)"
    assert row(lines, "Hopper-v4", "PPO", TABLE3)[3] == "2 of 3 (not s3)"
    assert row(lines, "Ant-v4", "PPO", TABLE2)[3:5] == ["0 of 1 (not s1)", "n/a"]  # all its runs unfinished
    ten = report_of(runs, tmp_path / "out10", expect=["10"])
    assert row(ten, "Hopper-v4", "PPO", TABLE2)[3] == "3 of 10"
    by_method = report_of(runs, tmp_path / "o", expect=["10", "ppo=3"])
    assert row(by_method, "Hopper-v4", "PPO", TABLE2)[3] == "3 of 3"
    assert row(by_method, "Hopper-v4", "PPO_MS", TABLE2)[3] == "1 of 10 (not s2, s3)"


def test_mixed_code_versions_are_refused_unless_allowed(tmp_path):
    write_fake_run(tmp_path / "runs", "Hopper-v4", "ppo", 1, 5.0, [5.0], [5.0], code_sha256="aaaa")
    write_fake_run(tmp_path / "runs", "Hopper-v4", "ppo", 2, 6.0, [6.0], [6.0], code_sha256="bbbb")
    refused = run_report("--runs", str(tmp_path / "runs"), "--out", str(tmp_path / "out"), "--no-figures")
    assert refused.returncode == 2 and refused.stderr.count("\n") == 1 and refused.stderr.startswith("error:")
    assert "aaaa" in refused.stderr and "bbbb" in refused.stderr and not (tmp_path / "out").exists()
    allowed = run_report(
        "--runs",
        str(tmp_path / "runs"),
        "--out",
        str(tmp_path / "out"),
        "--allow-mixed-versions",
        "--no-figures",
    )
    assert allowed.returncode == 0, allowed.stderr
    text = (tmp_path / "out" / "results.md").read_text()
    assert "sha256 aaaa (1 runs, git abc1234)" in text and "sha256 bbbb" in text
    assert "sha256 aaaa" in allowed.stdout
    write_fake_run(tmp_path / "runs", "Hopper-v4", "ppo", 3, 6.0, [6.0], [6.0], code_sha256=None)
    runs, _ = load_runs(str(tmp_path / "runs"))
    assert list(code_versions(runs)) == ["aaaa", "bbbb", "unknown"]


def test_code_line_names_the_newest_of_several_commits(tmp_path):
    history = subprocess.run(["git", "-C", ROOT, "rev-list", "HEAD"], capture_output=True, text=True).stdout
    if len(history.split()) < 3:
        pytest.skip("needs this repository's git history")
    new, _, old = history.split()[:3]
    runs = [{"code_sha256": "c0de", "git_commit": c} for c in (old, new, old)]
    assert version_lines(runs) == [
        f"Code: ppo_ms.py sha256 c0de (3 runs; HEAD was one of 2 git commits when they finished, "
        f"the newest {new})."
    ]
    runs.append({"code_sha256": "c0de", "git_commit": "not-a-commit"})  # a commit this history lacks
    assert version_lines(runs)[0].endswith(f"of 3 git commits when they finished, the newest {new}).")
    unknown = [{"code_sha256": "c0de", "git_commit": c} for c in ("x2", "x1")]  # none known: all listed
    assert version_lines(unknown)[0].endswith("of 2 git commits when they finished, x1, x2).")
