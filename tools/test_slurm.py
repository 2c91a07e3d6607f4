"""Tests of SLURM=1 ./run_all.sh on a live SLURM cluster (tools/slurm.sh start makes one on this machine);
every test skips where no SLURM answers."""

import csv
import json
import re
import shutil
import subprocess
import sys
import time

import pytest
from test_report import ROOT, run_all


def no_slurm():
    """Why these tests cannot run here (one line), or None when sinfo answers with a node that is up."""
    if shutil.which("sinfo") is None:
        return "no SLURM here: sinfo is not installed (tools/slurm.sh start installs and starts one)"
    try:
        r = subprocess.run(["sinfo", "-h", "-o", "%T"], capture_output=True, text=True, timeout=5)
    except subprocess.TimeoutExpired:
        return "no SLURM here: sinfo gave no answer in 5 s (tools/slurm.sh start starts one)"
    if r.returncode != 0:
        said = r.stderr.strip().splitlines() or [f"exit {r.returncode}"]
        return f"no SLURM here: sinfo failed ({said[-1].strip()[:200]}; tools/slurm.sh start starts one)"
    if not any(s.rstrip("*~#").startswith(("idle", "mix", "alloc")) for s in r.stdout.split()):
        return f"no SLURM node is up (sinfo: {' '.join(r.stdout.split())[:200]})"
    return None


REASON = no_slurm()
pytestmark = pytest.mark.skipif(REASON is not None, reason=str(REASON))
QUICK = {"QUICK": "1", "ENVS": "Hopper-v4"}
TIMINGS = {"sps", "time_rollout_s", "time_update_s", "wall_s"}
CODE = {"code_sha256", "git_commit", "trained_code_sha256"}
RUNS = ("Hopper-v4__ppo__standard__s1", "Hopper-v4__ppo_ms__standard__s1")


def squeue(*flags):
    return subprocess.run(["squeue", "-h", *flags], capture_output=True, text=True, timeout=30).stdout


def submitted(r):
    """The job ids SLURM=1 ./run_all.sh printed: phase 1's, phase 2's, the report's."""
    assert r.returncode == 0, r.stderr
    return [re.search(rf"{what}: job (\d+)", r.stderr).group(1) for what in ("phase 1", "phase 2", "report")]


def wait_for(jobs, timeout, until=None):
    """Wait until none of jobs is in the queue (or until() is true)."""
    start = time.monotonic()
    while squeue("-j", ",".join(jobs), "-o", "%i") and not (until and until()):
        assert time.monotonic() - start < timeout, squeue("-j", ",".join(jobs), "-o", "%i %T %r")
        time.sleep(1)


def states(job):
    """{task: (JobState, ExitCode)} of every task of a job, as scontrol shows it (MinJobAge after the end)."""
    out = subprocess.run(["scontrol", "-o", "show", "job", job], capture_output=True, text=True).stdout
    fields = [dict(re.findall(r"(\w+)=(\S*)", line)) for line in out.splitlines()]
    return {f.get("ArrayTaskId", "-"): (f["JobState"], f["ExitCode"]) for f in fields}


@pytest.fixture
def jobs():
    """The jobs a test submits; those still queued when it ends are cancelled."""
    ids = []
    yield ids
    if ids:
        subprocess.run(["scancel", *ids], capture_output=True, timeout=30)


def read(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def test_slurm_quick_study_gives_the_local_study_numbers(tmp_path, jobs):
    """QUICK=1 SLURM=1 ./run_all.sh (Hopper-v4): phase 1, phase 2 and the report as SLURM jobs, to the same
    records and results.md as the local run of the same settings."""
    r = run_all(tmp_path / "slurm", SLURM="1", **QUICK)
    jobs += submitted(r)
    assert not (tmp_path / "slurm" / "results").exists()  # submitted, not run
    again = run_all(tmp_path / "slurm", SLURM="1", **QUICK)  # while its jobs are queued: refused
    assert again.returncode == 2 and "still queued" in again.stderr
    lines = tmp_path / "slurm" / "runs_slurm"
    assert [len((lines / f"{p}.lines").read_text().splitlines()) for p in ("phase1", "phase2")] == [1, 1]
    local = run_all(tmp_path / "local", **QUICK)  # meanwhile, the same study here
    assert local.returncode == 0, local.stderr
    wait_for(jobs, 480)
    assert [states(job) for job in jobs] == [{"1": ("COMPLETED", "0:0")}] * 2 + [{"-": ("COMPLETED", "0:0")}]
    for p, job in zip(("phase1", "phase2"), jobs):
        assert "slurm_task.sh: exit 0" in (lines / f"{p}_{job}_1.log").read_text()
    for name in RUNS:
        here, there = tmp_path / "local" / "runs" / name, tmp_path / "slurm" / "runs" / name
        progress, progress_slurm = read(here / "progress.csv"), read(there / "progress.csv")
        assert len(progress) == 4
        assert [{k: v for k, v in row.items() if k != "sps"} for row in progress] == [
            {k: v for k, v in row.items() if k != "sps"} for row in progress_slurm
        ]
        for record, left_out in (("summary.json", TIMINGS | CODE), ("eval.json", TIMINGS | CODE)):
            a, b = (json.loads((d / record).read_text()) for d in (here, there))
            assert a.keys() == b.keys() and {k: v for k, v in a.items() if k not in left_out} == {
                k: v for k, v in b.items() if k not in left_out
            }, record
        assert (here / "eval.csv").read_bytes() == (there / "eval.csv").read_bytes()
    assert json.loads((tmp_path / "slurm" / "runs" / RUNS[1] / "summary.json").read_text())["ms_threshold"]
    report, report_slurm = ((tmp_path / d / "results" / "results.md").read_text() for d in ("local", "slurm"))
    assert "## Unfinished runs" not in report_slurm  # runs_slurm/ is beside the runs, not among them
    assert report_slurm.replace(str(tmp_path / "slurm"), str(tmp_path / "local")) == report


def test_slurm_requeued_task_resumes_and_runs_every_iteration_once(tmp_path, jobs):
    """The PPO task stopped twice while it trains: by scontrol requeue (SLURM's SIGTERM to every process of
    the job), then by SIGTERM to the task's shell alone (what --signal=B:TERM@120 sends before the time
    limit; slurm_task.sh passes it on and requeues the task). Each time ppo_ms.py saves, the task goes back
    to the queue and its line resumes the run; PPO_MS waits for the end of the resumed run."""
    steps = 65536  # 128 iterations of 512 steps, some 20 s on an idle machine
    out = tmp_path / "runs"
    r = run_all(tmp_path, SLURM="1", TOTAL_TIMESTEPS=str(steps), EXTRA="--save-every 1", **QUICK)
    jobs += submitted(r)
    phase1, phase2, _ = jobs
    task = f"{phase1}_1"
    progress = out / RUNS[0] / "progress.csv"

    def rows():
        return len(progress.read_text().splitlines()) - 1 if progress.is_file() else 0

    def stop(command, after_rows):
        """Stop the task with command once progress.csv has after_rows rows; the summary it saved."""
        wait_for([task], 120, until=lambda: rows() >= after_rows)
        assert squeue("-j", task, "-o", "%T").split() == ["RUNNING"]
        subprocess.run(command, check=True, timeout=30)
        start = time.monotonic()
        while squeue("-j", task, "-o", "%T").split() != ["PENDING"]:  # after SIGTERM, KillWait at most
            assert time.monotonic() - start < 90, squeue("-j", task, "-o", "%T %r")
            time.sleep(0.5)
        stopped = json.loads((out / RUNS[0] / "summary.json").read_text())
        assert stopped["interrupted"] and (out / RUNS[0] / "resume.pt").is_file()
        assert squeue("-j", phase2, "-o", "%T").split() == ["PENDING"]  # its PPO run is not done
        # a requeued job waits 120 s (SLURM's BeginTime); this one may start again in a later second than its
        # last try's revocation (2 s makes sure the clock's second has changed): slurmd refuses a try whose
        # credential dates from that second ("Job credential revoked" in slurmctld.log; it ends FAILED 1:0)
        time.sleep(2)
        subprocess.run(["scontrol", "update", f"JobId={task}", "StartTime=now"], check=True, timeout=30)
        return stopped

    first = stop(["scontrol", "requeue", task], 10)
    second = stop(["scancel", "--batch", "--signal=TERM", task], first["global_step"] // 512 + 10)
    wait_for(jobs, 480)
    assert [states(job) for job in jobs] == [{"1": ("COMPLETED", "0:0")}] * 2 + [{"-": ("COMPLETED", "0:0")}]
    log = (tmp_path / "runs_slurm" / f"phase1_{phase1}_1.log").read_text()
    assert [f"try {k}," in log for k in (1, 2, 3, 4)] == [True, True, True, False]  # --open-mode=append
    assert log.count("requeued, the run goes on") == 1  # the second stop's: slurm_task.sh requeued it
    summary = json.loads((out / RUNS[0] / "summary.json").read_text())
    assert summary["resumed_at_steps"] == [first["global_step"], second["global_step"]]
    assert 0 < first["global_step"] < second["global_step"] < steps == summary["global_step"]
    assert not summary["interrupted"]
    assert [int(row["global_step"]) for row in read(progress)] == list(range(512, steps + 1, 512))
    assert not (out / RUNS[0] / "resume.pt").exists() and (out / RUNS[0] / "eval.json").is_file()
    # PPO_MS read its threshold from the finished run (Eq. 5.1, factor 0.8), not an interrupted one
    sys.path[:0] = [] if ROOT in sys.path else [ROOT]  # ppo_ms.py, also under `pytest tools/test_slurm.py`
    from ppo_ms import threshold_ms

    ms = json.loads((out / RUNS[1] / "summary.json").read_text())
    assert ms["ms_threshold"] == pytest.approx(threshold_ms(summary["best_return"], 0.8))
    assert (tmp_path / "results" / "results.md").is_file()
