"""Tables and figures of the paper's study from run folders (run_all.sh writes them).

    python report.py --runs runs --out results        # results/*.png, results/results.md
    python report.py best-return --runs runs --env-id Hopper-v4 --preset standard --exp-name ppo
"""
import argparse
import csv
import glob
import json
import os
import sys

import numpy as np


def load_runs(runs_dir):
    """Every finished run: its summary.json, with progress.csv rows and eval.csv returns when present."""
    runs = []
    for path in sorted(glob.glob(os.path.join(runs_dir, "*", "summary.json"))):
        folder = os.path.dirname(path)
        with open(path) as f:
            run = json.load(f)
        if run.get("interrupted"):
            continue
        run["folder"] = folder
        progress = os.path.join(folder, "progress.csv")
        run["progress"] = list(csv.DictReader(open(progress))) if os.path.exists(progress) else []
        eval_csv = os.path.join(folder, "eval.csv")
        run["eval_returns"] = [float(r["return"]) for r in csv.DictReader(open(eval_csv))] if os.path.exists(eval_csv) else []
        runs.append(run)
    return runs


def best_return(runs, env_id, preset, exp_name):
    """Eq. 5.1's PPO_BestReturn: the best training episode over the group's runs."""
    values = [r["best_return"] for r in runs if r["env_id"] == env_id and r.get("std_preset") == preset
              and r.get("exp_name") == exp_name and r["best_return"] is not None]
    return max(values) if values else None


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] == "best-return":
        parser = argparse.ArgumentParser(prog="report.py best-return")
        parser.add_argument("--runs", default="runs")
        parser.add_argument("--env-id", required=True)
        parser.add_argument("--preset", default="standard")
        parser.add_argument("--exp-name", default="ppo")
        a = parser.parse_args(argv[1:])
        value = best_return(load_runs(a.runs), a.env_id, a.preset, a.exp_name)
        if value is None:
            print(f"error: no finished {a.exp_name} run of {a.env_id} ({a.preset}) in {a.runs}", file=sys.stderr)
            sys.exit(2)
        print(repr(value))
        return
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", default="runs")
    parser.add_argument("--out", default="results")
    a = parser.parse_args(argv)
    write_report(load_runs(a.runs), a.out)


if __name__ == "__main__":
    main()
