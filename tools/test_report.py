"""Tests of tools/report.py's command line, of the rooms' order in tools/reporting/ and of run_all.sh, on
fake run folders (and one tiny real study, QUICK=1); a room's own tests: tools/test_reporting_<room>.py."""

import ast
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import report
from fake_studies import (
    HELDOUT_PRIMARY,
    HELDOUT_ROBUST,
    PER_ENV,
    ROOT,
    TABLE2,
    heldout_study,
    row,
    run_report,
)

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")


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


def test_run_all_std_mode_learned_names_its_runs_and_passes_no_preset(tmp_path):
    """STD_MODE=learned: each run gets --std-mode learned and no --std-preset, its folder
    <env>__<method>__learned__s<seed>, and PPO_MS's threshold reads the learned PPO runs."""
    r = run_all(tmp_path, DRY_RUN="1", SEEDS="2", ENVS="Hopper-v4", STD_MODE="learned")
    assert r.returncode == 0, r.stderr
    runs = [c for c in r.stdout.splitlines() if "--exp-name" in c]
    names = sorted(re.search(r"--run-name (\S+)", c).group(1) for c in runs)
    assert names == [f"Hopper-v4__{m}__learned__s{s}" for m in ("ppo", "ppo_ms") for s in (1, 2)]
    assert all("--std-mode learned" in c and "--std-preset" not in c for c in runs)
    assert all("--preset learned --exp-name ppo" in c for c in runs if "best-return" in c)
    assert run_all(tmp_path, DRY_RUN="1", STD_MODE="wide").returncode == 2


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
               ms_sample_fraction=0.0, ms_clip_share=0.0, interrupted=False, ms_enabled="--no-ms" not in args,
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
    no_cache = shutil.ignore_patterns("__pycache__")
    shutil.copytree(os.path.join(ROOT, "tools", "reporting"), fresh / "tools" / "reporting", ignore=no_cache)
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
        ms_enabled=False,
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


def test_filmstrip_of_a_video(tmp_path):
    import imageio.v2 as imageio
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


def test_the_rooms_import_only_the_rooms_below_them():
    """tools/reporting/'s rooms in its __init__.py's order, from the bottom up: each room imports only rooms
    listed before it, and none is over 500 lines."""
    import reporting

    order = [line.split()[0] for line in reporting.__doc__.split("\n\n", 1)[1].strip().splitlines()]
    folder = os.path.dirname(reporting.__file__)
    assert sorted(order) == sorted(
        n[:-3] for n in os.listdir(folder) if n.endswith(".py") and n != "__init__.py"
    )
    for k, room in enumerate(order):
        with open(os.path.join(folder, f"{room}.py")) as f:
            text = f.read()
        rooms = {
            node.module.split(".")[0]
            for node in ast.walk(ast.parse(text))
            if isinstance(node, ast.ImportFrom) and node.level == 1 and node.module
        }
        assert rooms <= set(order[:k]), (room, rooms - set(order[:k]))
        assert text.count("\n") <= 500, room
