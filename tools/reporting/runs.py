"""Reading run folders: each finished run's summary.json, progress.csv and noisy tests as one dict, the runs
that did not finish with the reason, and the versions of ppo_ms.py the records name."""

import csv
import json
import os
import subprocess

import numpy as np


class ReportError(Exception):
    """Input that report.py refuses: one error line, exit code 2."""


def read_csv(path):
    if not os.path.exists(path):
        return []
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def name_fields(name):
    """run_all.sh's run name <env>__<method>__<preset>__s<seed> as summary fields ({} for other names)."""
    parts = name.split("__")
    if len(parts) != 4 or not parts[3].startswith("s") or not parts[3][1:].isdigit():
        return {}
    return {"env_id": parts[0], "exp_name": parts[1], "std_preset": parts[2], "seed": int(parts[3][1:])}


def noisy_test(folder, stem="eval"):
    """(eval.json's fields, every episode's return); without eval.json's mean, the mean of eval.csv's.
    stem eval_best: the early-stopped agent's test (run_all.sh's EVAL_BEST=1)."""
    try:
        returns = [float(r["return"]) for r in read_csv(os.path.join(folder, f"{stem}.csv"))]
    except (KeyError, TypeError, ValueError) as e:
        raise ReportError(
            f"{os.path.join(folder, stem + '.csv')}: not a noisy test's returns ({e})"
        ) from None
    info = {}
    if os.path.exists(os.path.join(folder, f"{stem}.json")):
        with open(os.path.join(folder, f"{stem}.json")) as f:
            info = json.load(f)
    if "mean" not in info and returns:
        info["mean"] = float(np.mean(returns))
    return info, returns


def area_under_curve(progress):
    """The AUC score: the mean of progress.csv's episodic_return over every iteration that has one."""
    returns = [float(r["episodic_return"]) for r in progress if r.get("episodic_return", "") != ""]
    return float(np.mean(returns)) if returns else None


def load_runs(runs_dir):
    """(finished, unfinished) runs. A run is a folder under runs_dir or a <name>.log there; it finished when
    its summary.json exists and does not say interrupted. Finished runs carry progress.csv, auc and
    test_mean."""
    if not os.path.isdir(runs_dir):
        raise ReportError(f"no folder {runs_dir!r}")
    entries = os.listdir(runs_dir)
    names = {e for e in entries if os.path.isdir(os.path.join(runs_dir, e))}
    finished, unfinished = [], []
    for name in sorted(names | {e[: -len(".log")] for e in entries if e.endswith(".log")}):
        folder = os.path.join(runs_dir, name)
        run = {
            **name_fields(name),
            "name": name,
            "folder": folder,
            "log": folder + ".log" if os.path.exists(folder + ".log") else None,
        }
        if not os.path.exists(os.path.join(folder, "summary.json")):
            unfinished.append({**run, "reason": "no summary.json"})
            continue
        with open(os.path.join(folder, "summary.json")) as f:
            run.update(json.load(f))
        if (
            run.get("std_mode") == "learned"
        ):  # a learned std's runs: a preset of their own, as run_all.sh names them
            run["std_preset"] = "learned"
        if run.get("interrupted"):
            unfinished.append({**run, "reason": "interrupted"})
            continue
        run["progress"] = read_csv(os.path.join(folder, "progress.csv"))
        run["auc"] = area_under_curve(run["progress"])
        run["eval"], run["eval_returns"] = noisy_test(folder)
        run["test_mean"] = run["eval"].get("mean")
        run["eval_best"], run["eval_best_returns"] = noisy_test(folder, "eval_best")
        run["test_best_mean"] = run["eval_best"].get("mean")
        run["eval_clean"], run["eval_clean_returns"] = noisy_test(folder, "eval_clean")  # the clean test
        run["clean_mean"] = run["eval_clean"].get("mean")
        finished.append(run)
    return finished, unfinished


def code_versions(runs):
    """{sha256 of ppo_ms.py ("unknown" where a run lacks it): [runs]}."""
    out = {}
    for r in runs:
        out.setdefault(r.get("code_sha256") or "unknown", []).append(r)
    return dict(sorted(out.items()))


def newest_commit(commits):
    """The newest of these git commits in this checkout's history (None without git or history)."""
    here = os.path.dirname(os.path.abspath(__file__))
    try:
        history = subprocess.run(["git", "-C", here, "rev-list", "HEAD"], capture_output=True, text=True)
    except OSError:
        return None
    return next((c for c in history.stdout.split() if c in commits), None)


def version_lines(runs):
    """One line per sha256 of ppo_ms.py (the identity), and the git commits HEAD was on as the runs ended."""
    lines = []
    for sha, rs in code_versions(runs).items():
        commits = sorted({str(r["git_commit"]) for r in rs if r.get("git_commit")})
        if len(commits) > 1:
            newest = newest_commit(commits)
            git = f"; HEAD was one of {len(commits)} git commits when they finished, " + (
                f"the newest {newest}" if newest else ", ".join(commits)
            )
        else:
            git = f", git {commits[0]}" if commits else ""
        lines.append(f"Code: ppo_ms.py sha256 {sha} ({len(rs)} runs{git}).")
    return lines or ["Code: no finished runs."]
