"""Does a change to ppo_ms.py keep what it computes? Six short runs of two trainers, compared bit for bit.

    OMP_NUM_THREADS=1 python tools/same_bits.py --before ../old_checkout [--steps 51200] [--jobs 2]

`--before` is a folder holding the ppo_ms.py to compare against (a git worktree of the commit before the
change: `git worktree add ../old_checkout <commit>`). Each of the six configurations (PPO, PPO_MS with a
fixed threshold low enough for MS to act, PPO_MS dynamic; Hopper-v4 and BipedalWalker-v3) is trained and
tested with both trainers, same seed, each run in its own process. Compared: progress.csv but its `sps`
column, summary.json but its code stamps, timings and machine fields, every tensor of agent.pt, and
eval.csv byte for byte. Exit code 0 when all six agree, 1 when one differs (each difference is listed).
Floats are compared exactly: run both trainers on one machine.
"""

import argparse
import csv
import json
import os
import subprocess
import sys
import tempfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import torch

HERE = Path(__file__).resolve().parent.parent
CONFIGS = {
    "Hopper-v4__ppo": ["--env-id", "Hopper-v4", "--no-ms"],
    "Hopper-v4__ms_fixed": ["--env-id", "Hopper-v4", "--ms-threshold", "100"],
    "Hopper-v4__ms_dynamic": ["--env-id", "Hopper-v4", "--ms-threshold-mode", "dynamic"],
    "BipedalWalker-v3__ppo": ["--env-id", "BipedalWalker-v3", "--no-ms"],
    "BipedalWalker-v3__ms_fixed": ["--env-id", "BipedalWalker-v3", "--ms-threshold", "-110"],
    "BipedalWalker-v3__ms_dynamic": ["--env-id", "BipedalWalker-v3", "--ms-threshold-mode", "dynamic"],
}
# summary.json's fields that name the code, the machine or the clock, not the computation
NOT_COMPARED = {
    "code_sha256",
    "git_commit",
    "sps",
    "time_rollout_s",
    "time_update_s",
    "wall_s",
    "machine",
    "compiled",
    # --compile's record: each process's mode, and how many minibatch steps ran compiled (null when eager)
    "compiled_by_process",
    "compiled_steps",
    # the std's mode and the entropy weight, copied from the flags (new with --std-mode), and the last std
    "std_mode",
    "ent_coef",
    "final_std",
    # a --no-ms run's default name is ppo now (ppo_ms before), and --compile's warm-up seconds (null eager)
    "exp_name",
    "compile_warmup_s",
}


def train(trainer_dir, out_dir, name, flags, steps):
    command = [sys.executable, str(Path(trainer_dir, "ppo_ms.py")), *flags, "--total-timesteps", str(steps)]
    command += ["--output-dir", str(out_dir), "--run-name", name, "--no-progress", "--seed", "1"]
    done = subprocess.run(command, capture_output=True, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
    if done.returncode != 0:
        raise SystemExit(f"{' '.join(command)} failed:\n{done.stderr[-2000:]}")
    return Path(out_dir, name)


def differences(before, after):
    """What differs between two run folders of one configuration (an empty list: nothing)."""
    found = []

    def progress_rows(run):
        with open(run / "progress.csv") as f:
            return [{k: v for k, v in row.items() if k != "sps"} for row in csv.DictReader(f)]

    if progress_rows(before) != progress_rows(after):
        found.append("progress.csv")
    summaries = [json.loads((run / "summary.json").read_text()) for run in (before, after)]
    for key in sorted(set(summaries[0]) | set(summaries[1])):
        if key in NOT_COMPARED or key == "eval":
            continue
        if summaries[0].get(key) != summaries[1].get(key):
            found.append(f"summary.json {key}: {summaries[0].get(key)!r} != {summaries[1].get(key)!r}")
    agents = [torch.load(run / "agent.pt", weights_only=True) for run in (before, after)]
    for part in ("agent", "ms"):
        nets = [a.get(part) or {} for a in agents]
        if nets[0].keys() != nets[1].keys():
            found.append(f"agent.pt {part}: other tensors")
        for key in nets[0]:
            if key in nets[1] and not torch.equal(nets[0][key], nets[1][key]):
                found.append(f"agent.pt {part}.{key}")
    if (before / "eval.csv").read_bytes() != (after / "eval.csv").read_bytes():
        found.append("eval.csv")
    return found


def main():
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--before", required=True, help="folder of the ppo_ms.py to compare against")
    parser.add_argument("--steps", type=int, default=51_200, help="env steps of each run")
    parser.add_argument("--jobs", type=int, default=2, help="runs at a time")
    parser.add_argument("--only", nargs="+", choices=CONFIGS, help="some of the configurations")
    a = parser.parse_args()
    configs = {name: CONFIGS[name] for name in a.only or CONFIGS}
    if not Path(a.before, "ppo_ms.py").is_file():
        parser.error(f"{a.before} holds no ppo_ms.py")
    with tempfile.TemporaryDirectory() as tmp:
        jobs = [(side, name) for name in configs for side in ("before", "after")]
        trainers = {"before": a.before, "after": HERE}
        with ThreadPoolExecutor(a.jobs) as pool:
            runs = pool.map(
                lambda j: train(trainers[j[0]], Path(tmp, j[0]), j[1], configs[j[1]], a.steps), jobs
            )
            runs = dict(zip(jobs, runs))
        failed = 0
        for name in configs:
            found = differences(runs[("before", name)], runs[("after", name)])
            failed += bool(found)
            active = json.loads((runs[("after", name)] / "summary.json").read_text())["ms_active_from_step"]
            ms = "" if active is None else f" (MS active from step {active:,})"
            print(f"{name:<30} {'same bits' if not found else 'DIFFERS: ' + '; '.join(found)}{ms}")
    print(f"{len(configs) - failed} of {len(configs)} configurations bit for bit the same")
    sys.exit(1 if failed else 0)


if __name__ == "__main__":
    main()
