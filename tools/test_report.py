"""Tests of report.py and run_all.sh on fake run folders (and one tiny real study, QUICK=1)."""

import contextlib
import hashlib
import io
import itertools
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
import types

import numpy as np
import pytest
import report

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")
HERE = os.path.dirname(os.path.abspath(__file__))  # tools/
ROOT = os.path.dirname(HERE)  # the repository: ppo_ms.py, run_all.sh, results/


def run_all(tmp_path, **env):
    env = {
        **os.environ,
        "PY": sys.executable,
        "OMP_NUM_THREADS": "1",
        "MPLBACKEND": "Agg",
        "OUT": str(tmp_path / "runs"),
        "RESULTS": str(tmp_path / "results"),
        **env,
    }
    return subprocess.run(
        ["bash", os.path.join(ROOT, "run_all.sh")], capture_output=True, text=True, env=env, timeout=600
    )


def run_report(*flags):
    """report.py's command line, in this process: (returncode, stdout, stderr)."""
    out, err, code = io.StringIO(), io.StringIO(), 0
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            report.main(list(flags))
        except SystemExit as e:
            code = e.code
    return types.SimpleNamespace(returncode=code, stdout=out.getvalue(), stderr=err.getvalue())


def write_fake_run(
    root,
    env_id,
    exp_name,
    seed,
    final,
    returns,
    eval_returns,
    preset="standard",
    penalty_mean_gap=True,
    **summary,
):
    """A finished run's folder as ppo_ms.py writes it, named as run_all.sh names it."""
    run_dir = root / f"{env_id}__{exp_name}__{preset}__s{seed}"
    run_dir.mkdir(parents=True)
    summary = {
        "env_id": env_id,
        "exp_name": exp_name,
        "seed": seed,
        "std_preset": preset,
        "global_step": 3000,
        "final_avg_return": final,
        "best_return": max(returns),
        "ms_sample_fraction": 0.05 * seed,
        "ms_clip_share": 0.1 * seed,
        "ms_active_from_step": 1000 * seed,
        "interrupted": False,
        "code_sha256": "c0de",
        "git_commit": "abc1234",
        **summary,
    }
    (run_dir / "summary.json").write_text(json.dumps(summary))
    with open(run_dir / "progress.csv", "w") as f:
        f.write("global_step,episodic_return,penalty" + (",penalty_mean_gap\n" if penalty_mean_gap else "\n"))
        for k, ret in enumerate(returns):
            gap = f",{0.05 / (k + 1)}" if penalty_mean_gap else ""
            f.write(f"{1000 * (k + 1)},{ret},{0.1 / (k + 1)}{gap}\n")
    with open(run_dir / "eval.csv", "w") as f:
        f.write("episode,return,length\n" + "".join(f"{k},{r!r},10\n" for k, r in enumerate(eval_returns)))
    (run_dir / "eval.json").write_text(
        json.dumps({"noise": "mixed", "episodes": len(eval_returns), "mean": float(np.mean(eval_returns))})
    )
    return run_dir


def fake_group(root, env_id, exp_name, finals, offset=0.0, **kw):
    """One fake run per seed 1..n; the noisy-test episodes are final + offset -1, +0, +1."""
    for seed, final in enumerate(finals, start=1):
        write_fake_run(
            root,
            env_id,
            exp_name,
            seed,
            final,
            [1.0, final, 2.0],
            [final + offset + d for d in (-1.0, 0.0, 1.0)],
            **kw,
        )


def report_of(root, out, expect=(), figures=False, **kw):
    runs, unfinished = report.load_runs(str(root))
    return report.write_report(runs, str(out), unfinished, expect, figures=figures, **kw)[0]


def section(lines, title):
    """The lines of one section of results.md: from its title to the next."""
    start = lines.index(title) + 1
    return lines[
        start : next((k for k in range(start, len(lines)) if lines[k].startswith("## ")), len(lines))
    ]


def row(lines, env, method, section=None):
    start = lines.index(section) if section else 0
    line = next(candidate for candidate in lines[start:] if candidate.startswith(f"| {env} | {method} |"))
    return [c.strip() for c in line.split("|")]


TABLE2, TABLE3 = (
    "## Table 2: final average training return",
    "## Table 3: noisy test, one value per agent (its mean over episodes)",
)
AGGREGATE = "## IQM over envs of normalised scores"
PRIMARY = "## Primary tests: PPO_MS against PPO, paired by seed, pooled over envs"
ROBUSTNESS = "## Robustness of the normalisation: PPO_MS against PPO"
SECONDARY = "## Secondary test: PPO_MS dynamic against PPO, unpaired, pooled over envs"
PER_ENV = "## Per env: {} against PPO, {}: {}"
PAIRED_FINAL, PAIRED_AUC, PAIRED_TEST = (
    PER_ENV.format("PPO_MS", "paired by seed", report.SCORES[s])
    for s in ("final_avg_return", "auc", "test_mean")
)
DYNAMIC_TEST = PER_ENV.format("PPO_MS dynamic", "unpaired", "noisy-test mean")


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
    assert all(
        "best-return" in c and "&& " in c and c.count("--ppo-best-return $t") == 1 for c in with_threshold
    )
    assert commands[-1].endswith(f"--out {tmp_path / 'results'} --primary ppo_ms --expect-seeds 2")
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
        f"Hopper-v4__ppo_ms_dynamic__standard__s{s}" for s in (1, 2, 3)
    ]
    assert all("--ms-threshold-mode dynamic" in c and "best-return" not in c for c in runs if "dynamic" in c)
    assert r.stdout.splitlines()[-1].endswith("--expect-seeds 3 --expect-seeds ppo_ms_dynamic=2")
    every = run_all(tmp_path, DRY_RUN="1", SEEDS="3", ENVS="Hopper-v4", THRESHOLD_FROM="all")
    calls = [c for c in every.stdout.splitlines() if "best-return" in c]
    assert calls and all(
        "--expect-seeds 3 " in c and " --seed" not in c.split("best-return")[1].split(")")[0] for c in calls
    )
    assert run_all(tmp_path, DRY_RUN="1", THRESHOLD_FROM="some").returncode == 2


FAKE_PY = '''#!{python}
"""Stands in for python: ppo_ms.py writes a fake finished run (or fails for the names in FAIL);
report.py runs as it is, its report without figures."""
import json, os, sys
if not sys.argv[1].endswith("ppo_ms.py"):
    figures = ["--no-figures"] if sys.argv[2:3] == ["--runs"] else []
    os.execv({python!r}, [{python!r}] + sys.argv[1:] + figures)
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
    r = run_all(
        tmp_path,
        PY=fake_python(tmp_path),
        ENVS="Hopper-v4 Ant-v4",
        SEEDS="2",
        FAIL=failing,
        RECORDS=str(tmp_path / "records"),
    )
    assert r.returncode != 0
    log = tmp_path / "runs" / f"{failing}.log"
    assert failing in r.stderr and str(log) in r.stderr and "this run fails" in log.read_text()
    partner = "Hopper-v4__ppo_ms__standard__s2"  # its threshold's run failed: it must not start
    assert partner in r.stderr and not (tmp_path / "runs" / partner).exists()

    def summary(name):
        return json.loads((tmp_path / "runs" / name / "summary.json").read_text())

    assert summary("Hopper-v4__ppo_ms__standard__s1")["ppo_best_return"] == 100.0  # seed 1's, not seed 2's
    assert summary("Ant-v4__ppo_ms__standard__s2")["ppo_best_return"] == 200.0
    records = sorted(os.listdir(tmp_path / "records"))
    assert failing not in records and partner not in records and len(records) == 6
    assert sorted(os.listdir(tmp_path / "records" / records[0])) == [
        "eval.csv",
        "eval.json",
        "progress.csv",
        "summary.json",
    ]
    assert failing in (tmp_path / "results" / "results.md").read_text()  # the report lists it too


def test_run_all_threshold_from_all_needs_every_ppo_seed(tmp_path):
    r = run_all(
        tmp_path,
        PY=fake_python(tmp_path),
        ENVS="Hopper-v4 Ant-v4",
        SEEDS="2",
        THRESHOLD_FROM="all",
        FAIL="Hopper-v4__ppo__standard__s2",
    )
    assert r.returncode != 0
    assert not (tmp_path / "runs" / "Hopper-v4__ppo_ms__standard__s1").exists()
    ant = json.loads((tmp_path / "runs" / "Ant-v4__ppo_ms__standard__s1" / "summary.json").read_text())
    assert ant["ppo_best_return"] == 200.0  # the best over both seeds


def test_run_all_quick_dry_run_lines_phase_by_phase_in_a_fresh_folder(tmp_path):
    """The tiny study end to end, as a cluster runs it: in a copy of the repository's files with no runs/, the
    lines of QUICK=1 DRY_RUN=1 ./run_all.sh, phase 1's, then phase 2's (two at a time, as JOBS=2 would), then
    the report line, each by bash; then run_all.sh itself finds every run done and starts none."""
    from ppo_ms import threshold_ms

    fresh = tmp_path / "fresh"
    fresh.mkdir()
    (fresh / "tools").mkdir()
    for name in ("ppo_ms.py", "tools/report.py", "tools/declared_tests.py", "run_all.sh", "requirements.txt"):
        shutil.copy2(os.path.join(ROOT, name), fresh / name)
    env = {k: v for k, v in os.environ.items() if k not in ("OUT", "RESULTS", "RECORDS")}
    env.update(PY=sys.executable, OMP_NUM_THREADS="1", MPLBACKEND="Agg", QUICK="1")

    def bash(line):
        return subprocess.Popen(
            ["bash", "-c", line],
            cwd=fresh,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )

    grid = subprocess.run(
        ["bash", "run_all.sh"],
        cwd=fresh,
        env={**env, "DRY_RUN": "1"},
        capture_output=True,
        text=True,
        timeout=60,
    ).stdout.splitlines()
    phase1 = grid.index(next(line for line in grid if line.startswith("# phase 1")))
    phase2 = grid.index("# phase 2 (PPO_MS)")
    phases = [grid[phase1 + 1 : phase2], grid[phase2 + 1 : -1]]
    assert not (fresh / "runs").exists() and [len(p) for p in phases] == [2, 2] and "report.py" in grid[-1]
    for lines in phases:
        jobs = [bash(line) for line in lines]
        outputs = [job.communicate(timeout=600)[0] for job in jobs]
        assert [job.returncode for job in jobs] == [0, 0], outputs
        for line in lines:
            name = re.search(r"--run-name (\S+)", line).group(1)
            assert (fresh / "runs" / name / "summary.json").is_file(), (name, outputs)
    report_job = bash(grid[-1])
    assert report_job.wait(timeout=600) == 0, report_job.communicate()[0]
    for env_id in ("Hopper-v4", "BipedalWalker-v3"):

        def summary(m, env_id=env_id):  # this iteration's env, bound now
            return json.loads((fresh / "runs" / f"{env_id}__{m}__standard__s1" / "summary.json").read_text())

        assert (fresh / "runs" / f"{env_id}__ppo_ms__standard__s1" / "eval.json").is_file()
        threshold = threshold_ms(summary("ppo")["best_return"], 0.8)  # from the PPO run of its seed
        assert summary("ppo_ms")["ms_threshold"] == pytest.approx(threshold)
    for name in ("curves.png", "violins.png", "penalty.png", "profile.png", "results.md"):
        assert (fresh / "runs_report" / name).stat().st_size > 0, name  # RESULTS: ${OUT}_report
    assert "## Primary tests: PPO_MS against PPO" in (fresh / "runs_report" / "results.md").read_text()
    assert not (fresh / "results").exists()  # the studies' pages are not written over
    # resumable: run_all.sh finds every run done, trains none and reports again
    summaries = sorted((fresh / "runs").glob("*/summary.json"))
    written = [path.stat().st_mtime_ns for path in summaries]
    again = subprocess.run(
        ["bash", "run_all.sh"], cwd=fresh, env=env, capture_output=True, text=True, timeout=600
    )
    assert again.returncode == 0, again.stderr
    assert len(summaries) == 4 and [path.stat().st_mtime_ns for path in summaries] == written


# ----------------------------------------------------------------------------- report.py: tables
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
    runs, _ = report.load_runs(str(tmp_path / "runs"))
    assert report.best_return(runs, "Hopper-v4", "standard", "ppo") == 100.0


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
    random = report.RANDOM_RETURN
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
    for env in ("Hopper-v4", "Ant-v4"):  # the factor test's method: not one of report.NAMES
        fake_group(tmp_path / "runs", env, "ppo", [100.0, 300.0])
        fake_group(tmp_path / "runs", env, "ppo_ms_tuned", [200.0, 200.0])
    fake_group(tmp_path / "runs", "Hopper-v4", "ppo_ms_f0.40", [200.0, 200.0])  # on one env: no average
    lines = report_of(tmp_path / "runs", tmp_path / "out")
    tuned = row(lines, "PPO_MS picked factor", "Ant-v4, Hopper-v4", AGGREGATE)
    assert tuned[3] == "2" and tuned[4] == "mean 1.00 (n < 5)"
    assert not any(line.startswith("| PPO_MS factor 0.40 |") for line in section(lines, AGGREGATE))


# ----------------------------------------------------------------------------- report.py: refusing, listing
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


def test_readme_block_is_replaced_between_the_markers_only(tmp_path):
    fake_group(tmp_path / "runs", "Hopper-v4", "ppo", [1.0, 2.0])
    fake_group(tmp_path / "runs", "Hopper-v4", "ppo_ms", [3.0, 4.0])
    before, after = "# Title\n\nSome text.\n\n<!-- results:begin -->\n", "<!-- results:end -->\n\nMore text\n"
    readme = tmp_path / "README.md"
    readme.write_text(before + "old results\n" + after)
    flags = [
        "--runs",
        str(tmp_path / "runs"),
        "--out",
        str(tmp_path / "out"),
        "--readme",
        str(readme),
        "--no-figures",
    ]
    assert run_report(*flags).returncode == 0
    text = readme.read_text()
    assert text.startswith(before) and text.endswith(after) and "old results" not in text
    block = text[len(before) : -len(after)]
    assert f"**{PRIMARY[3:]}**" in block and f"**{PAIRED_FINAL[3:]}**" in block
    assert "| Hopper-v4 | 2 | 1.5 | +2.0 (n < 5) | 2 of 2 |" in block and "Table 2" not in block
    assert "Code: ppo_ms.py sha256 c0de" in block and "Table 4" not in block and "`out/results.md`" in block
    assert run_report(*flags).returncode == 0 and readme.read_text() == text  # the same runs, the same block
    # a second study's block: only its own markers' lines change
    second = "<!-- results-5m:begin -->\nold 5m\n<!-- results-5m:end -->\n"
    readme.write_text(text + second)
    assert run_report(*flags, "--readme-block", "results-5m").returncode == 0
    both = readme.read_text()
    assert both.startswith(text) and "old 5m" not in both and both.count("Code: ppo_ms.py sha256 c0de") == 2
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

    def cli(*flags):
        return run_report("best-return", "--runs", str(tmp_path / "runs"), "--env-id", "Hopper-v4", *flags)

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
    import report
    from PIL import Image

    frames = [np.full((48, 64, 3), 10 * k, np.uint8) for k in range(11)]  # frame k is grey level 10 k
    imageio.mimwrite(tmp_path / "v.mp4", frames, fps=10, macro_block_size=1)
    report.main(
        [
            "filmstrip",
            str(tmp_path / "v.mp4"),
            "--out",
            str(tmp_path / "strip.png"),
            "--frames",
            "3",
            "--height",
            "24",
        ]
    )
    strip = np.asarray(Image.open(tmp_path / "strip.png"))
    assert strip.shape == (24, 3 * 32 + 2 * 4, 3)  # 3 tiles of 32 x 24 with 4-pixel gaps
    levels = [strip[:, k * 36 : k * 36 + 32].mean() for k in range(3)]
    assert levels == pytest.approx([0, 50, 100], abs=4)  # the first, middle and last frames


def test_run_all_counts_committed_records_as_finished(tmp_path):
    """A new machine has the committed records but no runs/: the recorded PPO run is not run again, and its
    partner takes its threshold from the record."""
    records = tmp_path / "records"
    name = "Hopper-v4__ppo__standard__s1"
    (records / name).mkdir(parents=True)
    summary = dict(
        env_id="Hopper-v4",
        exp_name="ppo",
        seed=1,
        std_preset="standard",
        global_step=100,
        final_avg_return=5.0,
        best_return=777.0,
        ms_active_from_step=None,
        ms_sample_fraction=0.0,
        ms_clip_share=0.0,
        interrupted=False,
        recorded=True,
    )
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
    cells = row(
        lines, "Hopper-v4", "PPO_MS", "## Pairing check: PPO_MS's progress.csv against PPO's of the same seed"
    )
    assert cells[3] == "2 of 5"
    assert cells[4] == "s1: 2000 (1000), s2: 2000 (2000), s3: 2000 (3000), s4: none (never), s5: 3000 (never)"
    runs, _ = report.load_runs(str(root))
    ms4 = next(r for r in runs if r["exp_name"] == "ppo_ms" and r["seed"] == 4)
    assert report.first_difference(ms4, {"progress": ms4["progress"][:2]}) == 3000  # a shorter base run


def test_code_line_names_the_newest_of_several_commits(tmp_path):
    history = subprocess.run(["git", "-C", ROOT, "rev-list", "HEAD"], capture_output=True, text=True).stdout
    if len(history.split()) < 3:
        pytest.skip("needs this repository's git history")
    new, _, old = history.split()[:3]
    runs = [{"code_sha256": "c0de", "git_commit": c} for c in (old, new, old)]
    assert report.version_lines(runs) == [
        f"Code: ppo_ms.py sha256 c0de (3 runs; HEAD was one of 2 git commits when they finished, "
        f"the newest {new})."
    ]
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
        r
        for study in ("5m", "heldout")
        for r in report.load_runs(os.path.join(ROOT, "results", study, "runs"))[0]
    ]
    table = report.reference_returns(runs)
    assert {env: value for env, (value, _, _) in table.items()} == ppo_ms.REFERENCE_BEST_RETURNS
    assert sorted(table) == sorted(
        ["Ant-v4", "BipedalWalker-v3", "HalfCheetah-v4", "Hopper-v4", *HELDOUT_ENVS]
    )
    assert [(sorted(seeds), budgets) for _, seeds, budgets in table.values()] == [
        (list(range(1, 6)), ["5000000"])
    ] * 7


# ----------------------------------------------------------------------------- report.py: the declared tests
def sign_flip_by_enumeration(d):
    """The two-sided sign-flip p written out: every sign pattern, |mean(s d)| >= |mean(d)| up to 1e-9."""
    d = np.asarray(d, float)
    stats = np.array([abs(np.mean(np.array(s) * d)) for s in itertools.product((1, -1), repeat=len(d))])
    return float(np.mean(stats >= abs(d.mean()) - 1e-9))


def numpy_bootstrap(columns, statistic, size=0.95, reps=4000, seed=1):
    """A plain-numpy stratified bootstrap: each column resampled with replacement on its own, then the
    percentile interval of statistic(resampled columns)."""
    rng = np.random.default_rng(seed)
    stats = [statistic([c[rng.integers(0, len(c), len(c))] for c in columns]) for _ in range(reps)]
    return np.percentile(stats, [50 - 50 * size, 50 + 50 * size])


def iqm(columns):
    x = np.sort(np.concatenate(columns))
    cut = len(x) // 4
    return x[cut : len(x) - cut].mean()


def cell_interval(cell):
    """'1.08 [0.95, 1.20]' -> (1.08, 0.95, 1.20)."""
    point, low, high = re.fullmatch(r"(\S+) \[(\S+), (\S+)\]", cell).groups()
    return float(point), float(low), float(high)


def test_sign_flip_p_exact_by_hand():
    assert report.sign_flip_p([0.5, 1.0, 2.0, 0.1]) == 2 / 16  # only all + and all - reach |mean(d)|
    assert report.sign_flip_p([-0.5, -1.0, -2.0, -0.1]) == 2 / 16  # two-sided
    assert report.sign_flip_p([1.0, 2.0, 3.0, -0.5]) == 4 / 16  # +-(1, 2, 3, -0.5) and +-(1, 2, 3, 0.5)
    assert report.sign_flip_p([0.0, 1.0, 2.0]) == 4 / 8  # flipping the zero ties with the observed mean
    assert report.sign_flip_p([1.0, -1.0]) == 1.0
    d = np.random.default_rng(5).normal(0.3, 1.0, size=9)
    assert report.sign_flip_p(d) == pytest.approx(sign_flip_by_enumeration(d), abs=1e-12)
    assert report.sign_flip_p(np.arange(1.0, 17.0)) == 2 / 2**16  # 16 pairs: still exact


def test_sign_flip_p_monte_carlo_above_16_pairs_with_its_fixed_seed():
    d = np.random.default_rng(7).normal(0.4, 1.0, size=17)
    p = report.sign_flip_p(d)
    assert p == report.sign_flip_p(d)  # the fixed seed: the same p every time
    hits = p * (1 + report.PERMUTATIONS) - 1
    assert report.PERMUTATIONS == 100_000  # p = (1 + hits) / (1 + N): a whole number of hits
    assert hits == pytest.approx(round(hits), abs=1e-6)
    assert p == pytest.approx(sign_flip_by_enumeration(d), abs=0.006)  # the exact p of 2^17 patterns
    tiny = report.sign_flip_p(np.arange(1.0, 21.0))  # exact: 2 / 2^20; Monte Carlo: never below 1 / (1 + N)
    assert 1 / (1 + report.PERMUTATIONS) <= tiny < 1e-4 and tiny != 2 / 2**20


def test_holm_on_given_p_values():
    assert report.holm([0.01, 0.04, 0.03]) == pytest.approx([0.03, 0.06, 0.06])  # 0.04 x 1 < 0.03 x 2
    assert report.holm([0.01, 0.02, 0.03, 0.04]) == pytest.approx([0.04, 0.06, 0.06, 0.06])
    assert report.holm([0.04, 0.01]) == pytest.approx([0.04, 0.02])  # in the given order
    assert report.holm([0.6, 0.7]) == [1.0, 1.0]  # at most 1
    assert report.holm([None, 0.02, 0.01]) == [None, pytest.approx(0.02), pytest.approx(0.02)]  # None: none
    assert report.holm([0.3]) == [0.3] and report.holm([]) == []


def test_bootstrap_ci_covers_the_mean_on_both_sides_and_is_stratified():
    x = np.array([0.2, 0.5, 0.9, 1.4, 0.3, 0.8])
    low, high = report.bootstrap_ci([(1.0, x)])
    assert 0 < low < x.mean() < high  # all positive: the CI lies above 0 and holds the mean
    assert report.bootstrap_ci([(1.0, -x)]) == pytest.approx((-high, -low))  # mirrored
    assert report.bootstrap_ci([(1.0, x + 10)]) == pytest.approx((low + 10, high + 10))  # shifted
    rng = np.random.default_rng(2)  # coverage: 95% CIs of 300 samples of a known mean, misses on both sides
    cis = [report.bootstrap_ci([(1.0, rng.normal(0.5, 1.0, 12))], 1000) for _ in range(300)]
    misses = np.array([np.sign(np.clip(0.5, *ci) - 0.5) for ci in cis])  # +1: the CI lies above 0.5
    assert 0.86 <= np.mean(misses == 0) <= 0.99 and np.sum(misses > 0) >= 2 and np.sum(misses < 0) >= 2
    # stratified: two envs far apart, 4 and 8 pairs; each resample keeps 4 of one and 8 of the other
    a, b = np.array([0.0, 0.1, -0.1, 0.05]), np.array([5.0, 5.2, 4.9, 5.1, 5.0, 4.8, 5.3, 5.05])
    got = report.pooled_test({"A": a, "B": b})
    expected = numpy_bootstrap([a, b], lambda c: np.concatenate(c).mean())
    assert got["mean"] == pytest.approx(np.concatenate([a, b]).mean())
    assert (got["n"], got["above"]) == (12, 10)
    assert got["ci"] == pytest.approx(expected, abs=0.02)  # unstratified it is about [2.2, 4.5]
    groups = report.bootstrap_ci([(1.0, b), (-1.0, a)])  # unpaired: difference of two means, each on its own
    assert groups == pytest.approx(numpy_bootstrap([b, a], lambda c: c[0].mean() - c[1].mean()), abs=0.02)


def test_auc_is_the_mean_training_return_over_every_iteration_that_has_one(tmp_path):
    run = write_fake_run(tmp_path / "runs", "Hopper-v4", "ppo", 1, 5.0, [1.0], [5.0])
    (run / "progress.csv").write_text(
        "global_step,episodic_return,std\n1000,,0.6\n2000,10.0,0.6\n3000,,0.6\n"
        "4000,30.0,0.55\n5000,20.0,0.55\n6000,,0.55\n"
    )
    runs, _ = report.load_runs(str(tmp_path / "runs"))
    assert runs[0]["auc"] == pytest.approx(20.0)  # (10 + 30 + 20) / 3: the empty rows left out, none else
    assert report.std_steps(runs) == [3000]  # the iteration with std 0.55 starts at step 3000
    assert report.area_under_curve([{"episodic_return": ""}]) is None
    lines = report_of(tmp_path / "runs", tmp_path / "out")
    auc = row(
        lines,
        "Hopper-v4",
        "PPO",
        "## Learning curve: area under it (AUC, the mean training return over the run)",
    )
    assert auc[6] == "20.0" and auc[7] == "n/a"  # no paper value for the AUC


def constructed_study(root):
    """Two envs x 6 seeds of PPO and PPO_MS: in training Hopper's PPO_MS is above its PPO partner in every
    seed, Ant's about even; the noisy test lies far from the training return (PPO's: +1000 on Hopper, +400 on
    Ant)."""
    ppo = {
        "Hopper-v4": [1000.0, 1400.0, 800.0, 1200.0, 900.0, 1300.0],
        "Ant-v4": [200.0, 260.0, 180.0, 240.0, 300.0, 220.0],
    }
    gain = {
        "Hopper-v4": [300.0, 250.0, 450.0, 200.0, 150.0, 380.0],
        "Ant-v4": [-35.0, 10.0, -8.0, 3.0, -6.0, -2.0],
    }
    test_gain = {
        "Hopper-v4": [500.0, -120.0, 700.0, 310.0, -90.0, 260.0],
        "Ant-v4": [-60.0, 30.0, -90.0, -10.0, -80.0, 5.0],
    }
    offset = {"Hopper-v4": 1000.0, "Ant-v4": 400.0}
    for env in ppo:
        for seed, (x, g, t) in enumerate(zip(ppo[env], gain[env], test_gain[env]), start=1):
            write_fake_run(root, env, "ppo", seed, x, [1.0, x, 2.0], [x + offset[env]])
            write_fake_run(root, env, "ppo_ms", seed, x + g, [1.0, x + g, 2.0], [x + offset[env] + t])
    return ppo, gain, test_gain, offset


def test_primary_tests_and_robustness_check_on_a_constructed_study(tmp_path):
    from scipy import stats

    ppo, gain, test_gain, offset = constructed_study(tmp_path / "runs")
    lines = report_of(tmp_path / "runs", tmp_path / "out")
    random = report.RANDOM_RETURN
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
        assert cells[5] == f"{np.sum(pooled > 0)} of 12" and cells[6] == report.fmt_p(p[score])
        assert cells[7] == report.fmt_p(holm[score])
        assert cells[8] == ("passes: PPO_MS higher" if holm[score] < 0.05 else "does not pass")
        # the check: standardised differences (by the std of PPO's seeds), and Wilcoxon on d
        gains = gain if score == "final" else test_gain
        standard = np.concatenate([np.array(gains[e]) / np.std(ppo[e], ddof=1) for e in ppo])
        check = row(lines, "sign-flip, standardised differences", name, ROBUSTNESS)
        assert check[5] == report.fmt_p(sign_flip_by_enumeration(standard))
        assert check[4].startswith(f"mean {standard.mean():+.2f} [")
        wilcoxon = row(lines, "Wilcoxon signed-rank, d", name, ROBUSTNESS)
        assert wilcoxon[5] == report.fmt_p(stats.wilcoxon(pooled).pvalue) and wilcoxon[3] == "12"
    assert p["final"] < 0.05 <= holm["final"]  # p below 0.05 is not enough: the Holm-adjusted p decides
    # the AUC, mean([1, x, 2]) in these runs: a secondary test, a family of its own (its p is its adjusted p)
    auc = np.concatenate([np.array(gain[e]) / 3 / ((np.mean(ppo[e]) + 3) / 3 - random[e]) for e in ppo])
    cells = row(lines, "learning curve's AUC", "secondary", PRIMARY)
    assert cells[6] == cells[7] == report.fmt_p(sign_flip_by_enumeration(auc)) and float(cells[6]) < 0.05
    assert cells[8] == "passes: PPO_MS higher"
    hopper = row(lines, "Hopper-v4", "6", PAIRED_FINAL)  # per env: the env's units, Holm over the 2 rows
    ant = row(lines, "Ant-v4", "6", PAIRED_FINAL)
    p_env = [sign_flip_by_enumeration(gain[e]) for e in ("Ant-v4", "Hopper-v4")]
    assert hopper[3] == f"{np.mean(ppo['Hopper-v4']):.1f}"
    assert hopper[4].startswith(f"{np.mean(gain['Hopper-v4']):+.1f} [")
    assert (ant[6], hopper[6]) == tuple(report.fmt_p(v) for v in p_env) and hopper[6] == "0.0312"  # 2 / 2^6
    assert hopper[7] == report.fmt_p(2 * p_env[1]) and ant[7] == report.fmt_p(max(2 * p_env[1], p_env[0]))
    assert ant[5] == "2 of 6" and hopper[5] == "6 of 6"


def test_noisy_test_is_normalised_by_ppos_noisy_test_mean_against_a_numpy_bootstrap(tmp_path):
    """10 seeds x 2 envs: the normalised aggregate's IQM and CI against a plain-numpy stratified bootstrap of
    values normalised by PPO's own noisy-test mean (its training mean lies far from it)."""
    rng = np.random.default_rng(11)
    random = report.RANDOM_RETURN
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


def test_iqm_and_improvement_cis_against_a_numpy_stratified_bootstrap():
    """rliable's CIs as report.py calls them, 10 seeds x 2 envs, within 0.05 of a plain-numpy stratified
    bootstrap; the 50% interval of the same bootstrap is not."""
    rng = np.random.default_rng(3)
    x, y = rng.normal(1.0, 0.6, (10, 2)), rng.normal(0.8, 0.6, (10, 2))
    point, ci = report.iqm_ci(x)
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
    point, ci = report.improvement(x, y)
    assert point == pytest.approx(improvement(both))
    assert ci == pytest.approx(numpy_bootstrap(both, improvement), abs=0.05)
    assert not ci == pytest.approx(numpy_bootstrap(both, improvement, size=0.5), abs=0.05)
    from rliable import metrics  # report.py's numpy versions of rliable's two metrics

    assert report.probability_of_improvement(x, y) == pytest.approx(metrics.probability_of_improvement(x, y))
    ties = np.round(x * 2) / 2, np.round(y * 2) / 2
    assert report.probability_of_improvement(*ties) == pytest.approx(
        metrics.probability_of_improvement(*ties)
    )
    for n in (3, 8, 10, 13):
        assert report.interquartile_mean(x[:n]) == pytest.approx(metrics.aggregate_iqm(x[:n]))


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
        for line in section(lines, PER_ENV.format("PPO_MS dynamic", "unpaired", report.SCORES[score]))
    ] + section(lines, SECONDARY)
    assert len(dynamic) > 20
    assert not any("minus PPO of the same seed" in line or "pairs above" in line for line in dynamic)
    # | env | seeds | PPO mean | difference of the means [95% CI] | p | Holm p | P, unpaired [95% CI] |
    hopper, ant = (row(lines, env, "5 vs 5", DYNAMIC_TEST) for env in ("Hopper-v4", "Ant-v4"))
    assert hopper[5] == report.fmt_p(2 / 252)  # of the C(10, 5) = 252 splits, 2 as extreme: all above, below
    p_ant = stats.mannwhitneyu(
        values["Ant-v4", "ppo_ms_dynamic"], values["Ant-v4", "ppo"], method="exact"
    ).pvalue
    assert ant[5] == report.fmt_p(p_ant) and hopper[6] == report.fmt_p(2 * 2 / 252)
    gap = np.mean(values["Hopper-v4", "ppo_ms_dynamic"]) - np.mean(values["Hopper-v4", "ppo"])
    assert hopper[4].startswith(f"{gap:+.1f} [") and hopper[7] == "1.00 [1.00, 1.00]"
    # pooled: the mean over envs of the difference of normalised means; exact over all 252 x 252 relabellings
    random = report.RANDOM_RETURN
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


# ----------------------------------------------------------------------------- the factor and greedy studies
def eq_5_1(best, factor):
    return best - (1 - factor) * abs(best)


def factor_study(root, hopper_aucs, walker_aucs):
    """Tuning seeds 101 and 102 of PPO and PPO_MS at four factors (0.8 as plain ppo_ms, as run_all.sh names
    it); each PPO_MS run's threshold is Eq. 5.1 on the best return of its seed's PPO run, and its AUC (the
    mean of [a, a, a]) is given per factor. BipedalWalker's PPO has a negative best return."""
    bests = {"Hopper-v4": (200.0, 300.0), "BipedalWalker-v3": (-50.0, -80.0)}
    for env, aucs in (("Hopper-v4", hopper_aucs), ("BipedalWalker-v3", walker_aucs)):
        for seed, best in zip((101, 102), bests[env]):
            write_fake_run(
                root,
                env,
                "ppo",
                seed,
                best,
                [best, best - 60.0, best - 50.0],
                [best],
                ms_threshold=None,
                ms_active_from_step=None,
            )
            for factor, auc in aucs.items():
                name = "ppo_ms" if factor == 0.8 else f"ppo_ms_f{factor:.2f}"
                write_fake_run(
                    root,
                    env,
                    name,
                    seed,
                    100.0 - auc,
                    [auc] * 3,
                    [auc],  # final: not the AUC
                    ms_threshold=eq_5_1(best, factor),
                    ms_active_from_step=None if factor == 0.9 else 500,
                )


def test_factor_is_read_back_from_eq_5_1_and_the_pick_is_the_best_mean_auc_a_tie_to_the_larger(tmp_path):
    root = tmp_path / "runs"
    factor_study(
        root, {0.2: 10.0, 0.5: 30.0, 0.8: 30.0, 0.9: 20.0}, {0.2: 50.0, 0.5: 40.0, 0.8: -10.0, 0.9: 0.0}
    )
    runs, _ = report.load_runs(str(root))
    groups = report.groups_of(runs)
    for r in runs:  # the factor comes back from the threshold alone, with a negative best return too
        expected = {"ppo": None, "ppo_ms": 0.8}.get(r["exp_name"], None)
        if r["exp_name"].startswith("ppo_ms_f"):
            expected = float(r["exp_name"][len("ppo_ms_f") :])
        assert report.factor_of(r, groups) == expected, r["name"]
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
    tuning, parts = report.write_report(runs, str(tmp_path / "t"), primary="none")
    assert [title for title, _, shown in parts if shown] == ["", table[3:]]
    assert any(line.startswith("## Primary") for line in lines)
    assert not any(line.startswith("## Primary") for line in tuning)
    for flags, words in (
        (["--expect-seeds", "3"], "fewer than 3 finished runs: 0.20 (2 runs)"),
        (["--expect-factors", "0.2 0.6"], "0.60 (0 runs)"),
    ):
        refused = run_report("pick-factor", "--runs", str(root), "--env-id", "Hopper-v4", *flags)
        assert refused.returncode == 2 and words in refused.stderr and len(refused.stderr.splitlines()) == 1


def test_run_all_tuned_from_runs_the_picked_factor_instead_of_plain_ppo_ms(tmp_path):
    r = run_all(tmp_path, DRY_RUN="1", SEEDS="2", ENVS="Hopper-v4 BipedalWalker-v3", TUNED_FROM="tune")
    assert r.returncode == 0, r.stderr
    runs = [c for c in r.stdout.splitlines() if "ppo_ms.py" in c]
    tuned = [c for c in runs if "--exp-name ppo_ms_tuned " in c]
    assert len(runs) == 8 and len(tuned) == 4 and not any("--exp-name ppo_ms " in c for c in runs)
    for c in tuned:
        env = re.search(r"--env-id (\S+)", c).group(1)
        assert (
            f"f=$({sys.executable} tools/report.py pick-factor --runs tune --env-id {env} --preset standard "
            "--expect-seeds 3 --expect-factors 0.00,0.20,0.40,0.60,0.70,0.80,0.90,0.95 2> "
        ) in c
        assert c.count("--ms-threshold-factor $f") == 1 and c.count("--ppo-best-return $t") == 1
        assert c.index("pick-factor") < c.index("best-return") < c.index("ppo_ms.py --env-id")
    assert r.stdout.splitlines()[-1].endswith("--primary ppo_ms_tuned --expect-seeds 2")


def write_early_stopped_test(run_dir, returns, stem="eval_best", noise="mixed"):
    """A test's records beside a run (the early-stopped agent's; stem eval_clean, noise none: the clean
    test): <stem>.csv, every episode's return, and <stem>.json."""
    (run_dir / f"{stem}.csv").write_text(
        "episode,return,length\n" + "".join(f"{k},{x!r},10\n" for k, x in enumerate(returns))
    )
    (run_dir / f"{stem}.json").write_text(
        json.dumps({"noise": noise, "episodes": len(returns), "mean": float(np.mean(returns))})
    )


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
    random = report.RANDOM_RETURN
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
        assert cells[6] == report.fmt_p(p[score]) and cells[7] == report.fmt_p(holm[score])
    assert p["best"] < 0.05 and holm["best"] != p["best"]
    table = "## Early stopping and MS on the noisy test"
    hopper = row(lines, "Hopper-v4", f"{np.mean(ppo['Hopper-v4']) + 1000.0:.1f}", table)
    ms_best = 100.0 + np.mean(best_gain["Hopper-v4"])
    assert hopper[3] == "+100.0 (6 of 6)" and hopper[5] == f"{ms_best:+.1f} (6 of 6)"
    assert hopper[4] == f"{np.mean(test_gain['Hopper-v4']):+.1f} (4 of 6)"
    early_table = "## Noisy test of the early-stopped agents (agent_best.pt), one value per agent"
    assert row(lines, "Hopper-v4", "PPO", early_table)[4] == f"{np.mean(ppo['Hopper-v4']) + 1100.0:.1f}"


def test_fig_3_fig_7_and_the_early_stopped_violins_are_drawn(tmp_path):
    factor_study(
        tmp_path / "tune",
        {0.2: 10.0, 0.5: 30.0, 0.8: 30.0, 0.9: 20.0},
        {0.2: 50.0, 0.5: 40.0, 0.8: -10.0, 0.9: 0.0},
    )
    (tmp_path / "tune_out").mkdir()
    report.draw_figures(report.load_runs(str(tmp_path / "tune"))[0], str(tmp_path / "tune_out"))
    greedy, standard = tmp_path / "greedy", tmp_path / "standard"
    fake_group(greedy, "Hopper-v4", "ppo", [100.0, 200.0], preset="greedy", total_timesteps=1500000)
    fake_group(greedy, "Hopper-v4", "ppo_ms", [150.0, 250.0], preset="greedy", total_timesteps=1500000)
    for run_dir in greedy.iterdir():
        write_early_stopped_test(run_dir, [300.0, 310.0])
    fake_group(standard, "Hopper-v4", "ppo", [100.0, 150.0], total_timesteps=1000000, code_sha256="0ther")
    (tmp_path / "greedy_out").mkdir()
    report.draw_figures(
        report.load_runs(str(greedy))[0],
        str(tmp_path / "greedy_out"),
        baseline=report.load_runs(str(standard))[0],
    )
    assert (tmp_path / "tune_out" / "sweep.png").stat().st_size > 20000
    assert not (tmp_path / "tune_out" / "violins_best.png").exists()
    for name in ("greedy_vs_standard.png", "violins_best.png", "curves.png"):
        assert (tmp_path / "greedy_out" / name).stat().st_size > 10000
    assert not (tmp_path / "greedy_out" / "sweep.png").exists()
    assert report.budget_label(report.load_runs(str(standard))[0], "PPO") == "PPO, 1M steps, ppo_ms.py 0ther"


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


# ----------------------------------------------------------------------------- the clean test (5M agents)
def test_the_clean_test_is_a_family_of_its_own_normalised_by_ppos_training_return(tmp_path):
    """eval_clean.json's mean is the score; d is divided by PPO's mean final training return minus the random
    return (not by PPO's clean mean); its p is its own (no Holm with the other primary tests), and the other
    two primary tests keep their Holm over two; the robustness checks and the figure include it."""
    rng = np.random.default_rng(3)
    random, clean = report.RANDOM_RETURN, {}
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
    runs = report.load_runs(str(tmp_path / "runs"))[0]
    lines = report.write_report(runs, str(tmp_path / "out"), figures=True)[0]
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
    assert cells[6] == cells[7] == report.fmt_p(report.sign_flip_p(d))  # its own family: p = Holm p
    train, noisy = (
        row(lines, report.SCORES[s], "primary", PRIMARY) for s in ("final_avg_return", "test_mean")
    )
    ps = [float(c[6]) for c in (train, noisy)]
    assert [float(c[7]) for c in (train, noisy)] == pytest.approx(report.holm(ps), abs=1e-4)  # over two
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


def test_the_readme_summary_block_is_the_summary_of_the_committed_records():
    """The front page's numbers come from the records: its block is `tools/report.py summary`'s output."""
    with open(os.path.join(ROOT, "README.md")) as f:
        text = f.read()
    block = text.split("<!-- summary:begin -->\n")[1].split("<!-- summary:end -->")[0]
    assert block.splitlines() == report.summary_lines()
    assert block.count("| [") >= 9  # every study's primary tests


# ----------------------------------------------------------------------------- the held-out study's design
HELDOUT_ENVS = ("LunarLanderContinuous-v3", "Swimmer-v5", "Walker2d-v5")
HELDOUT_PRIMARY = "## Primary tests: PPO_MS against PPO, paired by seed, pooled over envs"
HELDOUT_ROBUST = "## Robustness rows, no claim: PPO_MS against PPO"


def heldout_study(root):
    """3 envs x 5 seeds of PPO and PPO_MS with a training-return scale (PPO's mean minus random) of 1000 on
    Walker2d, 40 on Swimmer and 300 on LunarLander: {score: {env: d by hand}}. PPO's noisy-test means lie
    far from its training returns (its own noisy-test scale would be 1300, 5 and 100), and so do its
    clean-test means."""
    ppo = {
        "Walker2d-v5": [991.77, 1011.77, 1001.77, 996.77, 1006.77],
        "Swimmer-v5": [38.8, 42.8, 40.8, 39.8, 41.8],
        "LunarLanderContinuous-v3": [77.32, 97.32, 87.32, 82.32, 92.32],
    }
    scale = {"Walker2d-v5": 1000.0, "Swimmer-v5": 40.0, "LunarLanderContinuous-v3": 300.0}
    noisy = {  # PPO's noisy-test means
        "Walker2d-v5": [x + 300.0 for x in ppo["Walker2d-v5"]],
        "Swimmer-v5": [5.8, 5.3, 6.3, 5.8, 5.8],
        "LunarLanderContinuous-v3": [x - 200.0 for x in ppo["LunarLanderContinuous-v3"]],
    }
    gain = {  # PPO_MS minus PPO of the same seed, in the env's units
        "final_avg_return": {
            "Walker2d-v5": [100.0, -50.0, 200.0, 150.0, 50.0],
            "Swimmer-v5": [20.0, 10.0, 40.0, -10.0, 30.0],
            "LunarLanderContinuous-v3": [-30.0, 15.0, -15.0, 30.0, -66.0],
        },
        "test_mean": {
            "Walker2d-v5": [-150.0, 80.0, 40.0, -60.0, 20.0],
            "Swimmer-v5": [4.0, 2.0, 6.0, -1.0, 3.0],
            "LunarLanderContinuous-v3": [30.0, -45.0, 15.0, -9.0, 60.0],
        },
        "clean_mean": {
            "Walker2d-v5": [120.0, 90.0, 300.0, 60.0, -30.0],
            "Swimmer-v5": [8.0, 12.0, 4.0, 16.0, 6.0],
            "LunarLanderContinuous-v3": [45.0, 30.0, -15.0, 60.0, 90.0],
        },
    }
    for env in ppo:
        for k, (x, t) in enumerate(zip(ppo[env], noisy[env])):
            g = {s: gain[s][env][k] for s in gain}
            c = 2 * x + 100.0  # PPO's clean-test mean
            for method, (final, test, clean) in (
                ("ppo", (x, t, c)),
                ("ppo_ms", (x + g["final_avg_return"], t + g["test_mean"], c + g["clean_mean"])),
            ):
                folder = write_fake_run(root, env, method, k + 1, final, [1.0, final, 2.0], [test])
                write_early_stopped_test(folder, [clean], "eval_clean", "none")
    return {s: {e: np.array(gain[s][e]) / scale[e] for e in ppo} for s in gain}, gain, noisy


def test_heldout_design_d_on_one_scale_and_one_holm_family_of_three(tmp_path):
    """--design heldout: d by hand, every score's (the noisy and the clean test's too) divided by PPO's mean
    final training return minus random; the exact sign-flip p of 2^15 patterns; the percentile CI over
    seeds within envs; Holm over exactly the three tests; the direction of the mean; no AUC row."""
    family = report.DESIGNS["heldout"][0]
    assert family == ("clean_mean", "final_avg_return", "test_mean")
    d, gain, noisy = heldout_study(tmp_path / "runs")
    groups = report.groups_of(report.load_runs(str(tmp_path / "runs"))[0])
    strata, tests, _ = report.pooled_tests(groups, "ppo_ms", "standard", family, "heldout")
    for s in family:
        assert sorted(strata[s]) == list(HELDOUT_ENVS)
        for env in HELDOUT_ENVS:
            assert strata[s][env] == pytest.approx(d[s][env], rel=1e-9)
    # the one-scale rule: Swimmer's noisy-test difference over 40 (training), not over 5 (its noisy test's)
    assert strata["test_mean"]["Swimmer-v5"] == pytest.approx(np.array([0.1, 0.05, 0.15, -0.025, 0.075]))
    own = report.pooled_tests(groups, "ppo_ms", "standard", family)[0]  # the default design: its own scale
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
        cells = row(table, report.SCORES[s], "primary")
        mean, low, high = cell_interval(cells[4])
        assert cells[3] == "15" and mean == pytest.approx(pooled[s].mean(), abs=0.005)
        expected = numpy_bootstrap([d[s][e] for e in HELDOUT_ENVS], lambda c: np.concatenate(c).mean())
        assert (low, high) == pytest.approx(expected, abs=0.02)
        assert cells[5] == f"{np.sum(pooled[s] > 0)} of 15"
        assert (cells[6], cells[7]) == (report.fmt_p(p[s]), report.fmt_p(holm[s]))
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


def test_sign_flip_p_exact_over_2_to_the_15_patterns():
    """15 pairs, 1, 2, 4, ..., 2^14: every sign pattern has its own sum, so the patterns at least as far from
    0 as the observed one can be counted by hand."""
    d = 2.0 ** np.arange(15)
    assert report.sign_flip_p(d) == 2 / 2**15  # all + and all -
    assert report.sign_flip_p(-d) == 2 / 2**15
    d[0] = -1.0  # sum S - 2 (S = 2^15 - 1): the patterns whose minus signs sit on sizes summing to 1 or less
    assert report.sign_flip_p(d) == 4 / 2**15
    d[0], d[1] = 1.0, -2.0  # S - 4: minus signs on sizes summing to 2 or less (none, the 1, the 2), mirrored
    assert report.sign_flip_p(d) == 6 / 2**15
    d = np.concatenate([[0.0], 2.0 ** np.arange(14)])  # a zero: its flip ties with the observed mean
    assert report.sign_flip_p(d) == 4 / 2**15
    assert report.sign_flip_p(np.ones(15)) == 2 / 2**15


def test_holm_over_the_three_heldout_tests_and_nothing_else():
    """The held-out family: the clean test, the training return and the noisy test under one Holm; a score
    outside it keeps its own p. The default design: the clean test its own family, Holm over the others."""
    tests = {s: {"p": p} for s, p in (("clean_mean", 0.01), ("final_avg_return", 0.04), ("test_mean", 0.03))}
    tests["auc"] = {"p": 0.02}
    family = report.DESIGNS["heldout"][0]
    assert report.adjusted(tests, family) == pytest.approx(
        {"clean_mean": 0.03, "final_avg_return": 0.06, "test_mean": 0.06, "auc": 0.02}
    )  # 0.01 x 3, max(0.03 x 2, 0.04 x 1), the AUC not in the family
    assert report.adjusted(tests) == pytest.approx(
        {"clean_mean": 0.01, "final_avg_return": 0.06, "test_mean": 0.06, "auc": 0.02}
    )  # default: Holm over the two primary tests it has
    assert report.primaries(tests, family) == 3 and report.primaries(tests) == 2
    assert report.outcome(0.03, -0.2, "PPO_MS") == "passes: PPO_MS lower"  # the direction of the mean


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
            cells = row(lines, report.SCORES[s], f"{env} left out")
            assert cells[3] == "10" and cells[4].startswith("mean of d ")
            assert float(cells[4].split()[-1]) == pytest.approx(rest.mean(), abs=0.0051)
            assert cells[5] == report.fmt_p(sign_flip_by_enumeration(rest))
        sums = {e: d[s][e].sum() for e in HELDOUT_ENVS}
        top = max(sums, key=lambda e: abs(sums[e]))
        share = row(lines, report.SCORES[s], "the largest env's share of the sum of d")
        assert share[3:5] == ["15", f"{top} {sums[top] / sum(sums.values()):.0%}"]
        median = row(lines, report.SCORES[s], "median of d")
        assert float(median[4]) == pytest.approx(np.median(np.concatenate(list(d[s].values()))), abs=0.0051)
    # by hand: the training return's d sum to 0.45 (Walker2d), 2.25 (Swimmer) and -0.22 (LunarLander), so
    # Swimmer gives 2.25 / 2.48 of the sum; without it, the mean of the 10 others is 0.23 / 10
    assert row(lines, "final average training return", "the largest env's share of the sum of d")[4] == (
        "Swimmer-v5 91%"
    )
    assert row(lines, "final average training return", "Swimmer-v5 left out")[4] == "mean of d +0.02"


def test_heldout_report_from_the_command_line_with_its_figures(tmp_path):
    """The command a later engineer runs: results.md with the primary tests, the robustness rows and the
    per-env rows, every group 5 of 5 seeds, and the figures (training curves, clean against noisy test)."""
    heldout_study(tmp_path / "runs")
    r = run_report(
        "--runs",
        str(tmp_path / "runs"),
        "--out",
        str(tmp_path / "out"),
        "--design",
        "heldout",
        "--expect-seeds",
        "5",
    )
    assert r.returncode == 0, r.stderr
    lines = (tmp_path / "out" / "results.md").read_text().splitlines()
    for title in (
        HELDOUT_PRIMARY,
        HELDOUT_ROBUST,
        PER_ENV.format("PPO_MS", "paired by seed", "clean-test mean"),
    ):
        assert title in lines
    assert row(lines, "Swimmer-v5", "PPO_MS", TABLE2)[3] == "5 of 5"
    for name in ("curves.png", "clean_vs_noisy.png", "violins.png"):
        assert (tmp_path / "out" / name).stat().st_size > 10000
    assert run_report("--runs", str(tmp_path / "runs"), "--design", "other").returncode == 2


def existing_fake_study(root):
    """A study of the default design with every kind of primary row: constructed_study's two envs, their
    clean and early-stopped tests, and PPO_MS dynamic's (unpaired) runs on Hopper."""
    ppo, _, _, _ = constructed_study(root)
    fake_group(root, "Hopper-v4", "ppo_ms_dynamic", [x + 100.0 for x in ppo["Hopper-v4"]], offset=900.0)
    for k, folder in enumerate(sorted(root.iterdir())):
        final = json.loads((folder / "summary.json").read_text())["final_avg_return"]
        write_early_stopped_test(folder, [2 * final + 7.0 * k], "eval_clean", "none")
        write_early_stopped_test(folder, [final + 50.0 + 3.0 * k, final + 60.0])


# sha256 of existing_fake_study's results.md (no figures) as report.py wrote it before the held-out design
DEFAULT_RESULTS_MD = "d3120b6e3576d03fa23a9d83db05b5bf48891ddcdf95182af2b841c2fa0c7170"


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


def test_every_committed_heldout_record_is_complete_and_of_the_declared_design():
    """results/heldout/runs, as far as the grid got: each record holds its 8 files, trained 5M steps (2,441
    whole rollouts) by the one pinned ppo_ms.py, both 500-episode tests from eval seed 12345 by that same
    file, and each PPO_MS run's threshold is Eq. 5.1 with factor 0.8 on the best episode of its seed's PPO
    run."""
    import ppo_ms

    names = sorted(os.listdir(HELDOUT_RUNS))
    assert names, "no held-out record committed"
    versions = set()
    for name in names:
        env, method, preset, seed = name.split("__")
        assert (env in HELDOUT_ENVS, method, preset, seed) in [
            (True, m, "standard", f"s{k}") for m in ("ppo", "ppo_ms") for k in range(1, 6)
        ], name
        assert sorted(os.listdir(os.path.join(HELDOUT_RUNS, name))) == HELDOUT_FILES, name
        s = read_json(HELDOUT_RUNS, name, "summary.json")
        assert (s["env_id"], s["exp_name"], f"s{s['seed']}", s["std_preset"]) == (env, method, seed, preset)
        assert (s["total_timesteps"], s["global_step"], s["interrupted"]) == (5_000_000, 4_999_168, False), (
            name
        )
        assert (
            s["ms_enabled"] == (method == "ppo_ms")
            and s["ms_p"] == 0.95
            and s["ms_threshold_mode"] == "fixed"
        )
        with open(os.path.join(HELDOUT_RUNS, name, "progress.csv")) as f:
            assert len(f.read().splitlines()) == 1 + 2441, name
        versions.add((s["code_sha256"], s["git_commit"]))
        for test, noise in (("eval.json", "mixed"), ("eval_clean.json", "none")):
            e = read_json(HELDOUT_RUNS, name, test)
            assert (e["env_id"], e["episodes"], e["noise"], e["eval_seed"]) == (env, 500, noise, 12345), name
            assert e["code_sha256"] == e["trained_code_sha256"] == s["code_sha256"], name
        if method == "ppo_ms":
            partner = name.replace("__ppo_ms__", "__ppo__")
            assert partner in names, f"{name} before its PPO run"
            best = read_json(HELDOUT_RUNS, partner, "summary.json")["best_return"]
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


def test_the_heldout_declaration_precedes_every_record_and_carries_none():
    """The commit that added results/heldout/README.md adds no record; every record's commit comes after
    it, and every record trained from it (the grid's pinned worktree)."""
    git = git_or_skip("the order of commits")
    declared = git_log(git, "--diff-filter=A", "--", "results/heldout/README.md")
    assert len(declared) == 1
    added = subprocess.run(
        [git, "-C", ROOT, "show", "--name-only", "--format=", declared[0]], capture_output=True, text=True
    ).stdout.split()
    assert "results/heldout/README.md" in added
    assert not [p for p in added if p.startswith("results/heldout/runs/")]
    record_commits = git_log(git, "--", "results/heldout/runs")
    assert record_commits
    for commit in record_commits:
        ancestor = [git, "-C", ROOT, "merge-base", "--is-ancestor", declared[0], commit]
        assert subprocess.run(ancestor).returncode == 0 and commit != declared[0], commit
    trained_from = {
        read_json(HELDOUT_RUNS, n, "summary.json")["git_commit"] for n in os.listdir(HELDOUT_RUNS)
    }
    assert trained_from == {declared[0]}, trained_from


def declared_sections(text):
    """The page's '## Design' and '## The declared tests' sections, as one string."""
    keep, out = False, []
    for line in text.splitlines():
        if line.startswith("## "):
            keep = line in ("## Design", "## The declared tests")
        if keep:
            out.append(line)
    return "\n".join(out)


def test_the_heldout_page_keeps_its_declared_sections_as_committed_before_the_runs():
    """Results are added to results/heldout/README.md, never into its design or its declared tests: both
    sections equal the ones of the commit that declared them."""
    git = git_or_skip("the declaring commit")
    declared = git_log(git, "--diff-filter=A", "--", "results/heldout/README.md")[-1]
    show = [git, "-C", ROOT, "show", f"{declared}:results/heldout/README.md"]
    then = declared_sections(subprocess.run(show, capture_output=True, text=True, check=True).stdout)
    with open(os.path.join(ROOT, "results", "heldout", "README.md")) as f:
        now = declared_sections(f.read())
    assert "sign-flip" in then and "Three primary tests" in then
    assert now == then


def test_the_front_page_reads_a_heldout_study_with_its_design(tmp_path, monkeypatch):
    """study_tests: a study marked heldout in STUDIES gets the held-out family (three rows, Holm over three,
    one scale); the default studies keep theirs."""
    d, _, _ = heldout_study(tmp_path / "heldout")
    existing_fake_study(tmp_path / "default")
    monkeypatch.setattr(
        report,
        "STUDIES",
        [
            ("old", "", "ppo_ms", "standard", "old.md", "default"),
            ("held-out", "", "ppo_ms", "standard", "heldout.md", "heldout"),
        ],
    )
    groups = {
        s: report.groups_of(report.load_runs(str(tmp_path / f))[0])
        for s, f in (("old", "default"), ("held-out", "heldout"))
    }
    rows = report.study_tests(groups)
    heldout = {s: (strata, t, p) for study, _, s, strata, t, p in rows if study == "held-out"}
    assert sorted(heldout) == ["clean_mean", "final_avg_return", "test_mean"]
    p = {s: t["p"] for s, (_, t, _) in heldout.items()}
    assert {s: h for s, (_, _, h) in heldout.items()} == pytest.approx(
        dict(zip(p, report.holm(list(p.values()))))
    )
    assert heldout["test_mean"][0]["Swimmer-v5"] == pytest.approx(d["test_mean"]["Swimmer-v5"])
    old = [(s, t["p"], h) for study, _, s, _, t, h in rows if study == "old"]
    assert [s for s, *_ in old] == ["final_avg_return", "test_mean", "test_best_mean", "clean_mean"]
    assert old[-1][1] == old[-1][2]  # the default design: the clean test a family of its own


def test_run_all_resumes_an_interrupted_run_instead_of_restarting_it(tmp_path):
    """A run stopped by SIGTERM keeps its resume.pt; run_all.sh's line for it then goes on from there."""
    env = dict(QUICK="1", ENVS="Hopper-v4", TOTAL_TIMESTEPS="40960", EXTRA="--save-every 1 --num-steps 512")
    line = [c for c in run_all(tmp_path, DRY_RUN="1", **env).stdout.splitlines() if "--exp-name ppo " in c][0]
    name = "Hopper-v4__ppo__standard__s1"
    progress = tmp_path / "runs" / name / "progress.csv"
    run_env = {**os.environ, "OMP_NUM_THREADS": "1"}
    # the line's shell waits for ppo_ms.py to save, as tools/slurm_task.sh has it wait
    first = subprocess.Popen(
        ["bash", "-c", f"trap : TERM; {line}"], cwd=ROOT, env=run_env, start_new_session=True
    )
    try:
        while first.poll() is None and not (progress.exists() and progress.read_text().count("\n") > 3):
            time.sleep(0.05)
        assert first.poll() is None, "the run ended before it was stopped"
        os.killpg(first.pid, signal.SIGTERM)  # as a cluster's time limit would
        first.wait(timeout=300)
    finally:
        if first.poll() is None:
            os.killpg(first.pid, signal.SIGKILL)
    stopped = json.loads((tmp_path / "runs" / name / "summary.json").read_text())
    assert stopped["interrupted"] and (tmp_path / "runs" / name / "resume.pt").exists()
    subprocess.run(["bash", "-c", line], cwd=ROOT, env=run_env, check=True, timeout=600)
    summary = json.loads((tmp_path / "runs" / name / "summary.json").read_text())
    assert summary["resumed_at_steps"] == [stopped["global_step"]] and not summary["interrupted"]
    steps = [int(row.split(",")[0]) for row in progress.read_text().splitlines()[1:]]
    assert steps == [512 * k for k in range(1, 81)] and summary["global_step"] == 40960
    assert (tmp_path / "runs" / name / "eval.json").exists()
