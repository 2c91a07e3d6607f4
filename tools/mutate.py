"""Mutation check of the test suite: plant one plausible bug at a time in ppo_ms.py, tools/reporting/,
declared_tests.py or run_all.sh and count the bugs the suite catches (a test fails) and the ones it misses.
173 mutants (tools/mutants.py; the run's groups in tools/mutants_run.py): 80 in ppo_ms.py (Eq. 4.1-4.5,
Dataset_MS, GAE and bootstrapping, the scalers, the update's arithmetic, the learned std, the flags' checks,
the saved agent, the noisy test, and --resume, the run folder and the test's records), 28 more in its stops,
--resume and records run against those tests (the CLI and signal ones too), 17 in --compile's one-call step
and its resumes run against --compile's tests, 28 in summary.json after each stop and resume, the windows
of a stop, the machine record and the console's lines run against theirs, 14 in tools/reporting/, 5 in
declared_tests.py, 1 in run_all.sh.

    OMP_NUM_THREADS=1 MUJOCO_GL=egl python tools/mutate.py      # every mutant
    python tools/mutate.py --only 3 7                           # some of them
    python tools/mutate.py --check                              # each mutant's line is in its file once

Each mutant is a copy of the repository in a temporary folder with one line changed (two, where `ruff
format` split one statement over lines); the tests of that file run there with `pytest -x` (stop at the
first failure): test_ppo_ms.py minus its slowest CLI tests for ppo_ms.py, the tooling's (TOOLING_TESTS)
for the tooling's, test_report.py for run_all.sh's.
Each verdict names the first test that failed; `ERROR test_x.py` there means the mutant broke the import,
not the behaviour. A mutant whose line is not in its file exactly once is refused before anything runs.
The suite must pass unmutated first: one that fails catches every mutant.

Left out, as they cannot change behaviour: the clip in act() (the mean action is a Tanh output,
already inside [-1, 1]); `kl >= target_kl` for `kl > target_kl` (differs only when a float KL equals the
target exactly). The entropy term's sign is in: with a learned std it has a gradient.
"""

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time

from mutants import MUTANTS  # tools/mutants.py: the table of bugs (tools/ is this script's folder)

HERE = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))  # the repository, one level up
# The tooling's tests: the declared tests' and the rooms' first (each file takes seconds), then the command
# line's and run_all.sh's
TOOLING_TESTS = [
    "tools/test_declared_tests.py",
    *(
        f"tools/test_reporting_{room}.py"
        for room in (
            "runs",
            "aggregates",
            "groups",
            "designs",
            "comparisons",
            "tables",
            "figures",
            "pages",
            "front",
        )
    ),
    "tools/test_report.py",
]
SLOW = "not sigint and not through_the_cli and not end_to_end and not readme"
# The tests of the stop, resume and record code, its CLI and signal tests included; --compile's left out
STOPS = (
    "(resume or stop or sigint or sigterm or killed or eval_only or bad_input or capture_video_without or "
    "progress_bar or exception) and not compile"
)
# The tests of --compile: its one-call step, its resumes across modes, its fallback and its error line
COMPILE = "compile or resumes_in_the_mode or warm_up"
# The tests of summary.json, the windows of a stop, the machine record and the console's lines
RECORDS = (
    "every_stop or middle_of_a_write or kill_9 or resumed_run or machine_record or never_activated or "
    "sigint_keeps or no_ms_runs_default or compiled_runs_of_one_seed or end_to_end"
)
TESTS = {
    "ppo_ms.py": ["-k", SLOW, "test_ppo_ms.py"],
    "ppo_ms.py (stops, resume, records)": ["-k", STOPS, "test_ppo_ms.py"],
    "ppo_ms.py (--compile)": ["-k", COMPILE, "test_ppo_ms.py"],
    "ppo_ms.py (summary, windows, machine, console)": ["-k", RECORDS, "test_ppo_ms.py"],
    **dict.fromkeys([path for path in MUTANTS if path.startswith("tools/")], TOOLING_TESTS),
    "run_all.sh": ["tools/test_report.py"],
}
FILES = ["ppo_ms.py", "test_ppo_ms.py", "tools", "run_all.sh", "README.md", "results"]


def repository_files():
    """The files of this checkout (tracked and new, not ignored), or the few the tests read outside git."""
    git = ["git", "-C", HERE, "ls-files", "-z", "--cached", "--others", "--exclude-standard"]
    try:
        listed = subprocess.run(git, capture_output=True, text=True, check=True).stdout.split("\0")
    except (OSError, subprocess.CalledProcessError):
        return FILES
    return [name for name in listed if name and os.path.isfile(os.path.join(HERE, name))]


def refused(chosen):
    """Why each chosen mutant cannot run: its line is not in its file exactly once, or it changes nothing."""
    why = []
    for k, (group, description, old, new) in chosen:
        path = group.split(" ")[0]  # a group of a file's mutants: "file (what they are about)"
        count = open(os.path.join(HERE, path)).read().count(old)
        if count != 1 or old == new:
            why.append(
                f"mutant {k} ({description!r}): its line is in {path} {count} times, not once"
                if count != 1
                else f"mutant {k} ({description!r}) changes nothing"
            )
    return why


def run_mutant(group, old, new):
    """(caught, by): True if the group's tests catch the mutant, and the first test that failed on it."""
    path = group.split(" ")[0]
    with tempfile.TemporaryDirectory() as tmp:
        for name in repository_files():
            source = os.path.join(HERE, name)
            os.makedirs(os.path.dirname(os.path.join(tmp, name)), exist_ok=True)
            if os.path.isdir(source):
                shutil.copytree(source, os.path.join(tmp, name))
            else:
                shutil.copy2(source, os.path.join(tmp, name))
        target = os.path.join(tmp, path)
        with open(target) as f:
            source = f.read()
        with open(target, "w") as f:
            f.write(source.replace(old, new))
        env = {"OMP_NUM_THREADS": "1", "MPLBACKEND": "Agg", **os.environ}
        command = [sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", *TESTS[group]]
        try:
            r = subprocess.run(command, cwd=tmp, capture_output=True, text=True, timeout=900, env=env)
        except subprocess.TimeoutExpired:  # the suite, which takes a minute or two, hung on the bug: caught
            return True, "a timeout"
        # pytest's summary: `FAILED test_x.py::test_y - ...`, or `ERROR test_x.py` where the mutant breaks
        # the import (a mutant that plants a syntax error, not a bug)
        failed = [line.split()[1] for line in r.stdout.splitlines() if line.startswith(("FAILED ", "ERROR "))]
        if r.returncode == 0:
            return False, ""
        return True, failed[0] if failed else f"pytest's exit code {r.returncode}"


def main():
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--only", type=int, nargs="*", help="mutant numbers (1-based)")
    parser.add_argument(
        "--check", action="store_true", help="only check that every mutant's line is found once"
    )
    a = parser.parse_args()
    every = [(path, *m) for path, mutants in MUTANTS.items() for m in mutants]
    chosen = [(k, m) for k, m in enumerate(every, 1) if not a.only or k in a.only]
    why = refused(chosen)
    if why:
        sys.exit("error: " + "\nerror: ".join(why))
    if a.check:
        print(f"{len(chosen)} mutants, each line found once in its file")
        return
    caught = 0
    for k, (path, description, old, new) in chosen:
        start = time.time()
        hit, by = run_mutant(path, old, new)
        caught += hit
        seconds = time.time() - start
        verdict = "caught" if hit else "MISSED"
        print(f"{k:3d} {verdict:7s} {seconds:5.0f} s  {path}: {description}", flush=True)
        if by:
            print(f"{'':17s}by {by}", flush=True)
    print(f"mutation score: {caught} of {len(chosen)} mutants caught")
    sys.exit(0 if caught == len(chosen) else 1)


if __name__ == "__main__":
    main()
