"""Where a run's time goes: ppo_ms.py's throughput against the env's own step rate, PPO against PPO_MS,
eager against --compile, and (with --baseline) against another checkout of ppo_ms.py.

    OMP_NUM_THREADS=1 python tools/bench_sps.py [--envs Hopper-v4] [--repeats 3] [--baseline ../old_checkout]

Configurations, each at CleanRL's shape (1 env, 2048 steps, 10 epochs, 32 minibatches):
  raw              the env stepped with random actions through the trainer's own step_envs (the ceiling);
  ppo, ppo_ms      `--no-ms`, and PPO_MS with `--ms-threshold -1e9` (Dataset_MS fills in the first
                   iteration, MS trains after it and draws actions from the second on), eager;
  ppo/ppo_ms +compile  the same with --compile;
  base ppo/ppo_ms  the eager two with the ppo_ms.py of --baseline, run as its own processes.
Each training figure is steady state: a run of N iterations minus the same run (same seed, so the same
first iterations) stopped after 2, each in its own process, from the trainer's own rollout and update
timers. That cancels start-up, the first iteration and, with --compile, the warm-up and any recompile
of the first two iterations; the warm-up is reported apart. Every repeat runs every configuration, in
alternating order, so drift is no bias; the median and the range over repeats are reported.
"""

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(HERE))  # ppo_ms.py
import ppo_ms  # noqa: E402

STEPS, EPOCHS, MINIBATCHES = 2048, 10, 32  # CleanRL's shape, ppo_ms.py's defaults


def raw_sps(env_id, steps, warmup=2048):
    envs, _ = ppo_ms.make_envs(env_id, 1, 0)
    act_dim = envs[0].action_space.shape[0]
    actions = np.random.default_rng(0).uniform(-1, 1, (warmup + steps, 1, act_dim))
    for a in actions[:warmup]:
        ppo_ms.step_envs(envs, a)
    start = time.perf_counter()
    for a in actions[warmup:]:
        ppo_ms.step_envs(envs, a)
    return steps / (time.perf_counter() - start)


def trained(trainer, env_id, iterations, threads, flags):
    """(rollout s, update s, wall s, warm-up s or None) of one run in its own process."""
    with tempfile.TemporaryDirectory() as tmp:
        command = [sys.executable, str(Path(trainer, "ppo_ms.py")), "--env-id", env_id, *flags]
        command += ["--total-timesteps", str(STEPS * iterations), "--no-progress", "--eval-episodes", "0"]
        command += ["--output-dir", tmp, "--run-name", "bench", "--torch-threads", str(threads)]
        env = {**os.environ, "OMP_NUM_THREADS": str(threads), "PYTHONWARNINGS": "ignore"}
        done = subprocess.run(command, capture_output=True, text=True, env=env)
        if done.returncode:
            raise SystemExit(f"{' '.join(command)} failed:\n{done.stderr[-2000:]}")
        s = json.loads(Path(tmp, "bench", "summary.json").read_text())
    warmup = re.search(r"warm-up ([0-9.]+) s", done.stdout)
    return s["time_rollout_s"], s["time_update_s"], s["wall_s"], float(warmup.group(1)) if warmup else None


def steady_state(trainer, env_id, iterations, threads, flags):
    """Iterations 3..N: {sps, rollout_us, update_us (a step), minibatch_us, warmup_s, timed}; timed: the
    share of the two runs' wall_s difference that the rollout and update timers cover (the rest: records)."""
    r2, u2, w2, _ = trained(trainer, env_id, 2, threads, flags)
    rn, un, wn, warmup = trained(trainer, env_id, iterations, threads, flags)
    steps = STEPS * (iterations - 2)
    rollout, update = rn - r2, un - u2
    return {
        "timed": (rollout + update) / (wn - w2),
        "sps": steps / (rollout + update),
        "rollout_us": rollout / steps * 1e6,
        "update_us": update / steps * 1e6,
        "minibatch_us": update / ((iterations - 2) * EPOCHS * MINIBATCHES) * 1e6,
        "warmup_s": warmup,
    }


def main():
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--envs", nargs="+", default=["Hopper-v4"])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument(
        "--iterations", type=int, default=8, help="N: each figure is a run of N minus one of 2"
    )
    parser.add_argument("--torch-threads", type=int, default=1)
    parser.add_argument("--baseline", help="a folder holding another ppo_ms.py, timed eager beside this one")
    parser.add_argument("--no-compile", action="store_true", help="leave out the --compile configurations")
    a = parser.parse_args()
    if a.baseline and not Path(a.baseline, "ppo_ms.py").is_file():
        parser.error(f"--baseline {a.baseline} holds no ppo_ms.py")
    if a.iterations < 3:
        parser.error("--iterations must be at least 3")
    warnings.filterwarnings("ignore", category=DeprecationWarning)  # gymnasium: "v4 is out of date"
    ms_flags = ["--ms-threshold", "-1e9"]
    configs = {"ppo": (HERE, ["--no-ms"]), "ppo_ms": (HERE, ms_flags)}
    if not a.no_compile:
        configs.update(
            {
                "ppo +compile": (HERE, ["--no-ms", "--compile"]),
                "ppo_ms +compile": (HERE, ms_flags + ["--compile"]),
            }
        )
    if a.baseline:
        configs.update({"base ppo": (a.baseline, ["--no-ms"]), "base ppo_ms": (a.baseline, ms_flags)})
    results = {}
    for rep in range(a.repeats):
        for env in a.envs:
            results.setdefault((env, "raw"), []).append({"sps": raw_sps(env, 3 * STEPS)})
            order = list(configs) if rep % 2 == 0 else list(reversed(configs))  # alternate: drift is no bias
            for name in order:
                trainer, flags = configs[name]
                results.setdefault((env, name), []).append(
                    steady_state(trainer, env, a.iterations, a.torch_threads, flags)
                )
                sps = results[(env, name)][-1]["sps"]
                print(f"repeat {rep + 1}/{a.repeats} {env} {name}: {sps:.0f} steps/s", file=sys.stderr)

    def med(env, name, key):
        return float(np.median([r[key] for r in results[(env, name)]]))

    machine = f"{os.cpu_count()} cores, {ppo_ms.machine()['cpu']}"
    print(f"\n{time.strftime('%Y-%m-%d')}, {machine}; torch threads {a.torch_threads}")
    print(
        f"median of {a.repeats} repeats, steady state over iterations 3-{a.iterations}: env steps per second,"
    )
    print("and microseconds per env step (rollout, update) and per minibatch step")
    header = f"{'env':<16}{'configuration':<17}{'steps/s [range]':>22}{'of raw':>8}"
    print(header + f"{'rollout us':>12}{'update us':>11}{'minibatch us':>14}{'warm-up s':>11}{'timed':>7}")
    for env in a.envs:
        for name in ["raw", *configs]:
            runs = results[(env, name)]
            sps = [r["sps"] for r in runs]
            cells = f"{med(env, name, 'sps'):7.0f} [{min(sps):.0f}-{max(sps):.0f}]"
            line = f"{env:<16}{name:<17}{cells:>22}{med(env, name, 'sps') / med(env, 'raw', 'sps'):>8.1%}"
            if name != "raw":
                line += f"{med(env, name, 'rollout_us'):>12.0f}{med(env, name, 'update_us'):>11.0f}"
                line += f"{med(env, name, 'minibatch_us'):>14.0f}"
                warmups = [r["warmup_s"] for r in runs if r["warmup_s"] is not None]
                line += f"{np.median(warmups):>11.1f}" if warmups else f"{'':>11}"
                line += f"{min(r['timed'] for r in runs):>7.0%}"
            print(line)
        print("ratios of the medians:")
        pairs = [
            ("ppo_ms", "ppo"),
            ("ppo +compile", "ppo"),
            ("ppo_ms +compile", "ppo_ms"),
            ("ppo_ms +compile", "ppo +compile"),
        ]
        pairs += [
            ("ppo", "base ppo"),
            ("ppo_ms", "base ppo_ms"),
            ("ppo +compile", "base ppo"),
            ("ppo_ms +compile", "base ppo_ms"),
        ]
        for x, y in pairs:
            if x in configs and y in configs:
                print(f"  {x} / {y}: {med(env, x, 'sps') / med(env, y, 'sps'):.2f}x the steps per second")
    print("\nminibatch us: the update's time over its minibatch steps (the batch's preparation included)")
    print("timed: the least share, over repeats, of the wall-clock difference the two timers cover")


if __name__ == "__main__":
    main()
