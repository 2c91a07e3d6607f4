"""Tests of report.py and run_all.sh on fake run folders (and one tiny real study, QUICK=1)."""
import contextlib
import io
import json
import os
import re
import subprocess
import sys
import time
import types

import numpy as np
import pytest

import report

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")
HERE = os.path.dirname(os.path.abspath(__file__))


def run_all(tmp_path, **env):
    env = {**os.environ, "PY": sys.executable, "OMP_NUM_THREADS": "1", "MPLBACKEND": "Agg",
           "OUT": str(tmp_path / "runs"), "RESULTS": str(tmp_path / "results"), **env}
    return subprocess.run(["bash", os.path.join(HERE, "run_all.sh")], capture_output=True, text=True,
                          env=env, timeout=600)


def run_report(*flags):
    """report.py's command line, in this process: (returncode, stdout, stderr)."""
    out, err, code = io.StringIO(), io.StringIO(), 0
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            report.main(list(flags))
        except SystemExit as e:
            code = e.code
    return types.SimpleNamespace(returncode=code, stdout=out.getvalue(), stderr=err.getvalue())


def write_fake_run(root, env_id, exp_name, seed, final, returns, eval_returns, preset="standard",
                   penalty_mean_gap=True, **summary):
    """A finished run's folder as ppo_ms.py writes it, named as run_all.sh names it."""
    run_dir = root / f"{env_id}__{exp_name}__{preset}__s{seed}"
    run_dir.mkdir(parents=True)
    summary = {"env_id": env_id, "exp_name": exp_name, "seed": seed, "std_preset": preset,
               "global_step": 3000, "final_avg_return": final, "best_return": max(returns),
               "ms_sample_fraction": 0.05 * seed, "ms_clip_share": 0.1 * seed,
               "ms_active_from_step": 1000 * seed, "interrupted": False,
               "code_sha256": "c0de", "git_commit": "abc1234", **summary}
    (run_dir / "summary.json").write_text(json.dumps(summary))
    with open(run_dir / "progress.csv", "w") as f:
        f.write("global_step,episodic_return,penalty" + (",penalty_mean_gap\n" if penalty_mean_gap else "\n"))
        for k, ret in enumerate(returns):
            gap = f",{0.05 / (k + 1)}" if penalty_mean_gap else ""
            f.write(f"{1000 * (k + 1)},{ret},{0.1 / (k + 1)}{gap}\n")
    with open(run_dir / "eval.csv", "w") as f:
        f.write("episode,return,length\n" + "".join(f"{k},{r!r},10\n" for k, r in enumerate(eval_returns)))
    (run_dir / "eval.json").write_text(json.dumps({"noise": "mixed", "episodes": len(eval_returns),
                                                   "mean": float(np.mean(eval_returns))}))
    return run_dir


def fake_group(root, env_id, exp_name, finals, offset=0.0, **kw):
    """One fake run per seed 1..n; the noisy-test episodes are final + offset -1, +0, +1."""
    for seed, final in enumerate(finals, start=1):
        write_fake_run(root, env_id, exp_name, seed, final, [1.0, final, 2.0],
                       [final + offset + d for d in (-1.0, 0.0, 1.0)], **kw)


def report_of(root, out, expect=()):
    runs, unfinished = report.load_runs(str(root))
    return report.write_report(runs, str(out), unfinished, expect)[0]


def row(lines, env, method, section=None):
    start = lines.index(section) if section else 0
    line = next(l for l in lines[start:] if l.startswith(f"| {env} | {method} |"))
    return [c.strip() for c in line.split("|")]


TABLE2, TABLE3 = "## Table 2: final average training return", "## Table 3: noisy test, one value per agent " \
                                                                 "(its mean over episodes)"
IMPROVEMENT = "## Probability of improvement (rliable: Mann-Whitney over runs, averaged over envs)"
AGGREGATE = "## IQM over envs of normalised scores"


# ----------------------------------------------------------------------------- run_all.sh
def test_run_all_dry_run_prints_the_grid_and_starts_nothing(tmp_path):
    r = run_all(tmp_path, DRY_RUN="1", SEEDS="2", QUESTIONS="1", SWEEP="1")
    assert r.returncode == 0, r.stderr
    commands = [line for line in r.stdout.splitlines() if line and not line.startswith("#")]
    runs = [c for c in commands if "ppo_ms.py" in c]
    # 4 envs x 2 seeds x (PPO, PPO_MS) + Hopper's 2 x (weak PPO, selected, dynamic, weak MS)
    # + 20 sweep factors x 2
    assert len(runs) == 4 * 2 * 2 + 2 * 4 + 20 * 2
    assert sum("--no-ms" in c for c in runs) == 4 * 2 + 2
    with_threshold = [c for c in runs if "--exp-name ppo_ms" in c and "dynamic" not in c]
    assert all("best-return" in c and "&& " in c and c.count("--ppo-best-return $t") == 1
               for c in with_threshold)
    assert commands[-1].endswith(f"--out {tmp_path / 'results'} --expect-seeds 2")
    assert not (tmp_path / "runs").exists()


def test_run_all_threshold_from_seed_or_all_and_dynamic_seeds(tmp_path):
    r = run_all(tmp_path, DRY_RUN="1", SEEDS="3", ENVS="Hopper-v4 Ant-v4", DYNAMIC_SEEDS="2", QUESTIONS="1")
    assert r.returncode == 0, r.stderr
    runs = [c for c in r.stdout.splitlines() if "ppo_ms.py" in c]
    for c in runs:
        if "best-return" in c:  # the threshold from the PPO run of the run's own seed
            seed = re.search(r"--run-name \S+__s(\d+) ", c).group(1)
            assert re.search(r"best-return [^)]*--seed (\d+) ", c).group(1) == seed
    names = [re.search(r"--run-name (\S+)", c).group(1) for c in runs]
    assert len(names) == len(set(names))
    dynamic = sorted(n for n in names if "__ppo_ms_dynamic__" in n)
    # Ant: seeds 1-2 from DYNAMIC_SEEDS; Hopper: its question runs, seeds 1-3
    assert dynamic == [f"Ant-v4__ppo_ms_dynamic__standard__s{s}" for s in (1, 2)] + [
        f"Hopper-v4__ppo_ms_dynamic__standard__s{s}" for s in (1, 2, 3)]
    assert all("--ms-threshold-mode dynamic" in c and "best-return" not in c for c in runs if "dynamic" in c)
    assert r.stdout.splitlines()[-1].endswith("--expect-seeds 3 --expect-seeds ppo_ms_dynamic=2")
    every = run_all(tmp_path, DRY_RUN="1", SEEDS="3", ENVS="Hopper-v4", THRESHOLD_FROM="all")
    calls = [c for c in every.stdout.splitlines() if "best-return" in c]
    assert calls and all("--expect-seeds 3 " in c and " --seed" not in c.split("best-return")[1].split(")")[0]
                         for c in calls)
    assert run_all(tmp_path, DRY_RUN="1", THRESHOLD_FROM="some").returncode == 2


FAKE_PY = '''#!{python}
"""Stands in for python: ppo_ms.py writes a fake finished run (or fails for the names in FAIL);
report.py runs as it is."""
import json, os, sys
if not sys.argv[1].endswith("ppo_ms.py"):
    os.execv({python!r}, [{python!r}] + sys.argv[1:])
args = dict(zip(sys.argv[2::1], sys.argv[3::1]))
name, out = args["--run-name"], args["--output-dir"]
if name in os.environ.get("FAIL", "").split():
    sys.exit("error: this run fails")
seed = int(args["--seed"])
run = os.path.join(out, name)
os.makedirs(run)
summary = dict(env_id=args["--env-id"], exp_name=args["--exp-name"], seed=seed,
               std_preset=args["--std-preset"], global_step=100, final_avg_return=10.0 * seed,
               best_return=100.0 * seed, ms_active_from_step=None,
               ms_sample_fraction=0.0, ms_clip_share=0.0, interrupted=False,
               ppo_best_return=float(args["--ppo-best-return"]) if "--ppo-best-return" in args else None)
json.dump(summary, open(os.path.join(run, "summary.json"), "w"))
open(os.path.join(run, "progress.csv"), "w").write("global_step,episodic_return\\n100,1.0\\n")
open(os.path.join(run, "eval.csv"), "w").write("episode,return,length\\n0,1.0,5\\n")
json.dump(dict(noise="mixed", episodes=1, mean=1.0), open(os.path.join(run, "eval.json"), "w"))
'''


def fake_python(tmp_path):
    path = tmp_path / "fake_python"
    path.write_text(FAKE_PY.format(python=sys.executable))
    path.chmod(0o755)
    return str(path)


def test_run_all_names_failed_runs_and_holds_back_their_partners(tmp_path):
    failing = "Hopper-v4__ppo__standard__s2"
    r = run_all(tmp_path, PY=fake_python(tmp_path), ENVS="Hopper-v4 Ant-v4", SEEDS="2", FAIL=failing,
                RECORDS=str(tmp_path / "records"))
    assert r.returncode != 0
    log = tmp_path / "runs" / f"{failing}.log"
    assert failing in r.stderr and str(log) in r.stderr and "this run fails" in log.read_text()
    partner = "Hopper-v4__ppo_ms__standard__s2"  # its threshold's run failed: it must not start
    assert partner in r.stderr and not (tmp_path / "runs" / partner).exists()
    summary = lambda name: json.loads((tmp_path / "runs" / name / "summary.json").read_text())
    assert summary("Hopper-v4__ppo_ms__standard__s1")["ppo_best_return"] == 100.0  # seed 1's, not seed 2's
    assert summary("Ant-v4__ppo_ms__standard__s2")["ppo_best_return"] == 200.0
    records = sorted(os.listdir(tmp_path / "records"))
    assert failing not in records and partner not in records and len(records) == 6
    assert sorted(os.listdir(tmp_path / "records" / records[0])) == ["eval.csv", "eval.json", "progress.csv",
                                                                    "summary.json"]
    assert failing in (tmp_path / "results" / "results.md").read_text()  # the report lists it too


def test_run_all_threshold_from_all_needs_every_ppo_seed(tmp_path):
    r = run_all(tmp_path, PY=fake_python(tmp_path), ENVS="Hopper-v4 Ant-v4", SEEDS="2", THRESHOLD_FROM="all",
                FAIL="Hopper-v4__ppo__standard__s2")
    assert r.returncode != 0
    assert not (tmp_path / "runs" / "Hopper-v4__ppo_ms__standard__s1").exists()
    ant = json.loads((tmp_path / "runs" / "Ant-v4__ppo_ms__standard__s1" / "summary.json").read_text())
    assert ant["ppo_best_return"] == 200.0  # the best over both seeds


def test_run_all_quick_end_to_end(tmp_path):
    from ppo_ms import threshold_ms
    start = time.time()
    r = run_all(tmp_path, QUICK="1", JOBS="2")  # the two envs' runs side by side
    assert r.returncode == 0, r.stderr
    assert time.time() - start < 180
    for env_id in ("Hopper-v4", "BipedalWalker-v3"):
        for method in ("ppo", "ppo_ms"):
            run_dir = tmp_path / "runs" / f"{env_id}__{method}__standard__s1"
            assert (run_dir / "summary.json").is_file() and (run_dir / "eval.json").is_file(), run_dir
        summary = lambda m: json.loads((tmp_path / "runs" / f"{env_id}__{m}__standard__s1" / "summary.json")
                                       .read_text())
        ms_summary, ppo_summary = summary("ppo_ms"), summary("ppo")
        assert ms_summary["ms_threshold"] == pytest.approx(threshold_ms(ppo_summary["best_return"], 0.8))
    for name in ("curves.png", "violins.png", "penalty.png", "profile.png", "results.md"):
        assert (tmp_path / "results" / name).stat().st_size > 0, name
    # resumable: a second call finds every run done and starts none
    again = run_all(tmp_path, QUICK="1")
    assert again.returncode == 0 and " steps, final avg return" not in again.stdout


# ----------------------------------------------------------------------------- report.py: tables
def test_report_tables_match_direct_computation(tmp_path):
    finals = {"ppo": [10.0, 30.0, 20.0, 100.0], "ppo_ms": [15.0, 25.0, 35.0, 45.0]}
    for method, values in finals.items():
        fake_group(tmp_path / "runs", "Hopper-v4", method, values, offset=3.0)
    lines = report_of(tmp_path / "runs", tmp_path / "out")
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
    table4 = next(l for l in lines if l.startswith("| Hopper-v4 | PPO_MS (4 of 4 seeds active) | 4 of 4 |"))
    assert "12.50%" in table4 and "87.50%" in table4 and "25.00%" in table4  # mean of 0.05..0.20; 0.1..0.4
    assert "1000, 2000, 3000, 4000" in table4 and "Code: ppo_ms.py sha256 c0de (8 runs, git abc1234)." in text
    for name in ("curves.png", "violins.png", "penalty.png", "profile.png"):
        assert (tmp_path / "out" / name).stat().st_size > 0
    runs, _ = report.load_runs(str(tmp_path / "runs"))
    assert report.best_return(runs, "Hopper-v4", "standard", "ppo") == 100.0


def test_report_questions_table(tmp_path):
    for method, finals in (("ppo", [1.0, 2.0]), ("ppo_ms", [3.0, 4.0]), ("ppo_ms_dynamic", [5.0, 7.0])):
        fake_group(tmp_path / "runs", "Hopper-v4", method, finals, offset=1.0)
    lines = report_of(tmp_path / "runs", tmp_path / "out")
    start = lines.index("## The study's questions")
    rows = [l for l in lines[start:] if l.startswith("| Hopper-v4 |")]
    assert [r.split("|")[2].strip() for r in rows] == ["PPO", "PPO_MS", "PPO_MS dynamic"]
    dynamic = [c.strip() for c in rows[2].split("|")]
    assert dynamic[3] == "2 of 2" and float(dynamic[4]) == 6.0 and dynamic[5] == "n/a (n < 5)"
    assert float(dynamic[6]) == 7.0 and dynamic[7] == "7.50%"
    assert (tmp_path / "out" / "questions.png").stat().st_size > 0


def test_iqm_of_8_values_is_the_mean_of_the_middle_4(tmp_path):
    values = [7.0, 1.0, 100.0, 3.0, 5.0, -50.0, 4.0, 2.0]  # sorted: -50 1 2 3 4 5 7 100
    iqm, (low, high) = report.iqm_ci(values)
    assert iqm == pytest.approx((2 + 3 + 4 + 5) / 4)
    assert -50.0 <= low <= iqm <= high <= 100.0 and low < high
    x = np.random.default_rng(3).normal(size=10)
    np.random.seed(1)
    first = report.iqm_ci(x)
    np.random.seed(2)
    assert report.iqm_ci(x) == first  # a fixed bootstrap seed, whatever numpy's global state
    assert np.random.rand() == np.random.RandomState(2).rand()  # and that state is left as it was
    fake_group(tmp_path / "runs", "Hopper-v4", "ppo", values)
    ppo = row(report_of(tmp_path / "runs", tmp_path / "out"), "Hopper-v4", "PPO", TABLE2)
    assert ppo[3] == "8 of 8" and ppo[5] == f"3.5 [{low:.1f}, {high:.1f}]"


def test_probability_of_improvement_of_shifted_samples(tmp_path):
    a = np.array([1.0, 2.0, 3.0, 4.0, 5.0])
    assert report.improvement(a + 10, a) == (1.0, (1.0, 1.0))  # all of X above all of Y
    assert report.improvement(a, a + 10, with_ci=False) == (0.0, None)
    assert report.improvement(a, a, with_ci=False) == (0.5, None)  # identical samples
    assert report.improvement(a + 2.5, a, with_ci=False) == (pytest.approx(0.88), None)  # 22 of 25 pairs
    fake_group(tmp_path / "runs", "Hopper-v4", "ppo", a.tolist())
    fake_group(tmp_path / "runs", "Hopper-v4", "ppo_ms", (a + 10).tolist(), offset=-20.0)  # tested below PPO
    cells = row(report_of(tmp_path / "runs", tmp_path / "out"), "Hopper-v4", "PPO_MS > PPO", IMPROVEMENT)
    assert cells[3:7] == ["5 vs 5", "1.00 [1.00, 1.00]", "0.00 [0.00, 0.00]", "5 of 5 / 0 of 5"]


def test_small_groups_get_each_seed_not_an_iqm_or_ci(tmp_path):
    fake_group(tmp_path / "runs", "Hopper-v4", "ppo", [10.0, 20.0, 60.0])
    fake_group(tmp_path / "runs", "Hopper-v4", "ppo_ms", [11.0, 25.0, 30.0])
    lines = report_of(tmp_path / "runs", tmp_path / "out")
    for table in (TABLE2, TABLE3):
        ppo = row(lines, "Hopper-v4", "PPO", table)
        assert ppo[5] == "n/a (n < 5)" and not any("[" in c for c in ppo) and float(ppo[4]) == 30.0
    assert row(lines, "Hopper-v4", "PPO", TABLE2)[6] == "10.0, 20.0, 60.0"
    assert row(lines, "Hopper-v4", "PPO_MS > PPO", IMPROVEMENT)[4] == "0.56"  # 5 of 9 pairs, no CI


def test_aggregate_over_envs_normalises_by_ppo_and_random(tmp_path):
    random = report.RANDOM_RETURN
    for env, ppo, ms in (("Hopper-v4", [100.0, 300.0], [400.0, 500.0]),
                         ("Ant-v4", [0.0, 20.0], [-46.95, 60.0])):
        fake_group(tmp_path / "runs", env, "ppo", ppo)
        fake_group(tmp_path / "runs", env, "ppo_ms", ms)
    lines = report_of(tmp_path / "runs", tmp_path / "out")
    expected = np.mean([(x - random["Hopper-v4"]) / (200.0 - random["Hopper-v4"]) for x in (400.0, 500.0)]
                       + [(x - random["Ant-v4"]) / (10.0 - random["Ant-v4"]) for x in (-46.95, 60.0)])
    ms = row(lines, "PPO_MS", "Ant-v4, Hopper-v4", AGGREGATE)
    assert ms[3] == "2" and ms[4] == f"mean {expected:.2f} (n < 5)"
    ppo = next(l for l in lines if l.startswith("| PPO | Ant-v4, Hopper-v4 |"))
    assert "| mean 1.00 (n < 5) |" in ppo
    assert any("(x - random) / (PPO mean - random)" in l for l in lines)
    both = row(lines, "mean of 2 envs", "PPO_MS > PPO", IMPROVEMENT)
    # P = (1 + 2 of 4 pairs) / 2; by seed, PPO_MS is above PPO but for Ant's seed 1
    assert both[4] == "0.75" and both[6] == "3 of 4 / 3 of 4"
    fake_group(tmp_path / "runs", "HalfCheetah-v4", "ppo", [0.0, 0.0])  # an env still filling up, PPO_MS
    fake_group(tmp_path / "runs", "HalfCheetah-v4", "ppo_ms", [99.0])  # at 1 seed: left out of the averages
    lines = report_of(tmp_path / "runs", tmp_path / "out")
    assert row(lines, "PPO_MS", "Ant-v4, Hopper-v4", AGGREGATE)[4] == f"mean {expected:.2f} (n < 5)"
    assert row(lines, "mean of 2 envs", "PPO_MS > PPO", IMPROVEMENT)[4] == "0.75"
    assert row(lines, "HalfCheetah-v4", "PPO_MS > PPO", IMPROVEMENT)[6] == "1 of 1 / 1 of 1"


# ----------------------------------------------------------------------------- report.py: refusing, listing
def test_mixed_code_versions_are_refused_unless_allowed(tmp_path):
    write_fake_run(tmp_path / "runs", "Hopper-v4", "ppo", 1, 5.0, [5.0], [5.0], code_sha256="aaaa")
    write_fake_run(tmp_path / "runs", "Hopper-v4", "ppo", 2, 6.0, [6.0], [6.0], code_sha256="bbbb")
    refused = run_report("--runs", str(tmp_path / "runs"), "--out", str(tmp_path / "out"))
    assert refused.returncode == 2 and refused.stderr.count("\n") == 1 and refused.stderr.startswith("error:")
    assert "aaaa" in refused.stderr and "bbbb" in refused.stderr and not (tmp_path / "out").exists()
    allowed = run_report("--runs", str(tmp_path / "runs"), "--out", str(tmp_path / "out"),
                         "--allow-mixed-versions")
    assert allowed.returncode == 0, allowed.stderr
    text = (tmp_path / "out" / "results.md").read_text()
    assert "sha256 aaaa (1 runs, git abc1234)" in text and "sha256 bbbb" in text
    assert "sha256 aaaa" in allowed.stdout
    write_fake_run(tmp_path / "runs", "Hopper-v4", "ppo", 3, 6.0, [6.0], [6.0], code_sha256=None)
    runs, _ = report.load_runs(str(tmp_path / "runs"))
    assert list(report.code_versions(runs)) == ["aaaa", "bbbb", "unknown"]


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
    r = run_report("--runs", str(runs), "--out", str(tmp_path / "out"))
    assert r.returncode == 0, r.stderr
    text = (tmp_path / "out" / "results.md").read_text()
    for name, why in (("Hopper-v4__ppo_ms__standard__s2", "no summary.json"),
                      ("Hopper-v4__ppo_ms__standard__s3", "no summary.json"),
                      ("Ant-v4__ppo__standard__s1", "interrupted"),
                      ("Hopper-v4__ppo__standard__s3", "trained, no noisy test")):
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


def test_readme_block_is_replaced_between_the_markers_only(tmp_path):
    fake_group(tmp_path / "runs", "Hopper-v4", "ppo", [1.0, 2.0])
    fake_group(tmp_path / "runs", "Hopper-v4", "ppo_ms", [3.0, 4.0])
    before, after = "# Title\n\nSome text.\n\n<!-- results:begin -->\n", "<!-- results:end -->\n\nMore text\n"
    readme = tmp_path / "README.md"
    readme.write_text(before + "old results\n" + after)
    flags = ["--runs", str(tmp_path / "runs"), "--out", str(tmp_path / "out"), "--readme", str(readme)]
    assert run_report(*flags).returncode == 0
    text = readme.read_text()
    assert text.startswith(before) and text.endswith(after) and "old results" not in text
    block = text[len(before):-len(after)]
    assert "**Table 2: final average training return**" in block
    assert "| Hopper-v4 | PPO_MS | 2 of 2 |" in block
    assert "Code: ppo_ms.py sha256 c0de" in block and "Table 4" not in block and "`out/results.md`" in block
    assert run_report(*flags).returncode == 0 and readme.read_text() == text  # the same runs, the same block
    readme.write_text("# Title\nno markers\n")
    refused = run_report(*flags)
    assert refused.returncode == 2 and "results:begin" in refused.stderr
    assert readme.read_text() == "# Title\nno markers\n"


def test_best_return_of_one_seed(tmp_path):
    for seed, best in ((1, 50.0), (2, 80.0), (3, 20.0)):
        write_fake_run(tmp_path / "runs", "Hopper-v4", "ppo", seed, 1.0, [1.0, best], [1.0])
    write_fake_run(tmp_path / "runs", "Hopper-v4", "ppo_ms", 3, 1.0, [1.0, 999.0], [1.0])
    runs, _ = report.load_runs(str(tmp_path / "runs"))
    assert report.best_return(runs, "Hopper-v4", "standard", "ppo") == 80.0
    assert report.best_return(runs, "Hopper-v4", "standard", "ppo", seed=3) == 20.0
    cli = lambda *flags: run_report("best-return", "--runs", str(tmp_path / "runs"), "--env-id", "Hopper-v4",
                                    *flags)
    assert cli("--seed", "1").stdout.strip() == "50.0"
    missing = cli("--seed", "4")
    assert missing.returncode == 2 and missing.stderr.startswith("error:") and not missing.stdout
    assert cli("--expect-seeds", "3").stdout.strip() == "80.0" and cli("--expect-seeds", "4").returncode == 2


def test_penalty_figure_with_and_without_the_mean_gap_column(tmp_path):
    fake_group(tmp_path / "runs", "Hopper-v4", "ppo_ms", [1.0, 2.0])
    fake_group(tmp_path / "runs", "Ant-v4", "ppo_ms", [1.0, 2.0], penalty_mean_gap=False)
    runs, _ = report.load_runs(str(tmp_path / "runs"))
    hopper = [r for r in runs if r["env_id"] == "Hopper-v4"]
    assert report.mean_band(hopper, "penalty_mean_gap")[1][0] == pytest.approx(0.05)
    assert report.mean_band([r for r in runs if r["env_id"] == "Ant-v4"], "penalty_mean_gap") is None
    (tmp_path / "out").mkdir()
    report.draw_figures(runs, str(tmp_path / "out"))
    assert (tmp_path / "out" / "penalty.png").stat().st_size > 0


def test_filmstrip_of_a_video(tmp_path):
    import imageio.v2 as imageio
    from PIL import Image
    import report
    frames = [np.full((48, 64, 3), 10 * k, np.uint8) for k in range(11)]  # frame k is grey level 10 k
    imageio.mimwrite(tmp_path / "v.mp4", frames, fps=10, macro_block_size=1)
    report.main(["filmstrip", str(tmp_path / "v.mp4"), "--out", str(tmp_path / "strip.png"), "--frames", "3",
                 "--height", "24"])
    strip = np.asarray(Image.open(tmp_path / "strip.png"))
    assert strip.shape == (24, 3 * 32 + 2 * 4, 3)  # 3 tiles of 32 x 24 with 4-pixel gaps
    levels = [strip[:, k * 36:k * 36 + 32].mean() for k in range(3)]
    assert levels == pytest.approx([0, 50, 100], abs=4)  # the first, middle and last frames


def test_run_all_counts_committed_records_as_finished(tmp_path):
    """A new machine has results/runs but no runs/: the recorded PPO run is not run again, and its
    partner takes its threshold from the record."""
    records = tmp_path / "records"
    name = "Hopper-v4__ppo__standard__s1"
    (records / name).mkdir(parents=True)
    summary = dict(env_id="Hopper-v4", exp_name="ppo", seed=1, std_preset="standard", global_step=100,
                   final_avg_return=5.0, best_return=777.0, ms_active_from_step=None, ms_sample_fraction=0.0,
                   ms_clip_share=0.0, interrupted=False, recorded=True)
    (records / name / "summary.json").write_text(json.dumps(summary))
    (records / name / "eval.json").write_text(json.dumps(dict(noise="mixed", episodes=1, mean=1.0)))
    (records / name / "progress.csv").write_text("global_step,episodic_return\n100,1.0\n")
    (records / name / "eval.csv").write_text("episode,return,length\n0,1.0,5\n")
    r = run_all(tmp_path, PY=fake_python(tmp_path), ENVS="Hopper-v4", SEEDS="1", RECORDS=str(records))
    assert r.returncode == 0, r.stderr
    assert json.loads((tmp_path / "runs" / name / "summary.json").read_text())["recorded"]  # not run again
    partner = json.loads((tmp_path / "runs" / "Hopper-v4__ppo_ms__standard__s1" / "summary.json").read_text())
    assert partner["ppo_best_return"] == 777.0


def test_pairing_check_flags_a_pair_that_parts_before_ms_activates(tmp_path):
    # progress rows at steps 1000, 2000, 3000; PPO and PPO_MS differ from step 2000 on (returns 5 vs 6)
    root = tmp_path / "runs"
    for seed in (1, 2, 3):  # MS active from 1000 * seed: only seed 1 parts after it activated
        write_fake_run(root, "Hopper-v4", "ppo", seed, 5.0, [1.0, 5.0, 2.0], [5.0])
        write_fake_run(root, "Hopper-v4", "ppo_ms", seed, 6.0, [1.0, 6.0, 2.0], [6.0])
    write_fake_run(root, "Hopper-v4", "ppo", 4, 5.0, [1.0, 5.0, 2.0], [5.0])  # never active, identical
    write_fake_run(root, "Hopper-v4", "ppo_ms", 4, 5.0, [1.0, 5.0, 2.0], [5.0], ms_active_from_step=None)
    write_fake_run(root, "Hopper-v4", "ppo", 5, 5.0, [1.0, 5.0, 2.0], [5.0])  # never active, differs
    write_fake_run(root, "Hopper-v4", "ppo_ms", 5, 5.0, [1.0, 5.0, 2.5], [5.0], ms_active_from_step=None)
    lines = report_of(root, tmp_path / "out")
    cells = row(lines, "Hopper-v4", "PPO_MS", "## Pairing check: PPO_MS's progress.csv against PPO's of the "
                                              "same seed")
    assert cells[3] == "2 of 5"
    assert cells[4] == "s1: 2000 (1000), s2: 2000 (2000), s3: 2000 (3000), s4: none (never), s5: 3000 (never)"
    runs, _ = report.load_runs(str(root))
    ms4 = next(r for r in runs if r["exp_name"] == "ppo_ms" and r["seed"] == 4)
    assert report.first_difference(ms4, {"progress": ms4["progress"][:2]}) == 3000  # a shorter base run


def test_code_line_names_the_newest_of_several_commits(tmp_path):
    history = subprocess.run(["git", "-C", HERE, "rev-list", "HEAD"], capture_output=True, text=True).stdout
    if len(history.split()) < 3:
        pytest.skip("needs this repository's git history")
    new, _, old = history.split()[:3]
    runs = [{"code_sha256": "c0de", "git_commit": c} for c in (old, new, old)]
    assert report.version_lines(runs) == [
        f"Code: ppo_ms.py sha256 c0de (3 runs; HEAD was one of 2 git commits when they finished, "
        f"the newest {new})."]
    runs.append({"code_sha256": "c0de", "git_commit": "not-a-commit"})  # a commit this history lacks
    assert report.version_lines(runs)[0].endswith(f"of 3 git commits when they finished, the newest {new}).")
    unknown = [{"code_sha256": "c0de", "git_commit": c} for c in ("x2", "x1")]  # none known: all listed
    assert report.version_lines(unknown)[0].endswith("of 2 git commits when they finished, x1, x2).")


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
        'REFERENCE_BEST_RETURNS = {"HalfCheetah-v4": 6.0, "Hopper-v4": 20.0}']
    gappy = tmp_path / "gappy"  # seeds with gaps are listed as they are, not as min-max
    for seed in (2, 4, 5, 10):
        write_fake_run(gappy, "Ant-v4", "ppo", seed, 50.0, [1.0, 50.0], [50.0])
    assert run_report("reference-returns", "--runs", str(gappy)).stdout.startswith(
        "# Ant-v4: median over 4 ppo runs (seeds 2, 4-5, 10, ")
    empty = run_report("reference-returns", "--runs", str(root), "--exp-name", "ppo_weak")
    assert empty.returncode == 2 and empty.stderr.startswith("error: no finished ppo_weak runs")


def test_ppo_ms_threshold_table_is_reference_returns_of_the_committed_study():
    """ppo_ms.py's REFERENCE_BEST_RETURNS is `report.py reference-returns` on results/runs: the verdict
    study's PPO runs, 10 seeds of each paper env at 1M steps. Code and records cannot drift apart."""
    import ppo_ms
    table = report.reference_returns(report.load_runs(os.path.join(HERE, "results", "runs"))[0])
    assert {env: value for env, (value, _, _) in table.items()} == ppo_ms.REFERENCE_BEST_RETURNS
    assert [(sorted(seeds), budgets) for _, seeds, budgets in table.values()] == [
        (list(range(1, 11)), ["1000000"])] * 4
