"""Throughput of ppo_ms.py against the env's own stepping speed and against plain PPO.

    OMP_NUM_THREADS=1 python tools/bench_sps.py [--envs Hopper-v4 HalfCheetah-v4] [--repeats 3]

For each env, alternating the configurations in every repeat (median and spread reported):
  raw     the env stepped with random actions through the trainer's own step_envs (the ceiling);
  ppo     `--no-ms` training at CleanRL's shape (1 env, 2048 steps, 10 epochs, 32 minibatches);
  ppo_ms  PPO_MS with `--ms-threshold -1e9`: Dataset_MS fills in the first iteration, MS is
          trained after it and draws actions from the second on.
Training is timed over iterations 2-4: a run of 4 iterations minus the same run (same seed, so the
same first iteration) stopped after 1, which leaves out start-up and warm-up.
"""

import argparse
import contextlib
import io
import os
import sys
import tempfile
import time
import warnings

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # ppo_ms.py
import ppo_ms  # noqa: E402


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


def train_times(env_id, iterations, threads, **flags):
    with tempfile.TemporaryDirectory() as tmp:
        args = ppo_ms.Args(
            env_id=env_id,
            total_timesteps=2048 * iterations,
            progress=False,
            eval_episodes=0,
            output_dir=tmp,
            run_name="bench",
            torch_threads=threads,
            **flags,
        )
        with contextlib.redirect_stdout(io.StringIO()):  # the trainer's own summary line
            s = ppo_ms.train(args)
    return s["time_rollout_s"], s["time_update_s"]


def timed_config(env_id, threads, **flags):
    """(SPS, rollout s, update s) over iterations 2-4."""
    r1, u1 = train_times(env_id, 1, threads, **flags)
    r4, u4 = train_times(env_id, 4, threads, **flags)
    rollout, update = r4 - r1, u4 - u1
    return 3 * 2048 / (rollout + update), rollout, update


def main():
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--envs", nargs="+", default=["Hopper-v4", "HalfCheetah-v4"])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--torch-threads", type=int, default=1)
    a = parser.parse_args()
    warnings.filterwarnings("ignore", category=DeprecationWarning)  # gymnasium: "v4 is out of date"
    torch.set_num_threads(a.torch_threads)
    configs = {
        "raw": lambda env: (raw_sps(env, 3 * 2048), None, None),
        "ppo": lambda env: timed_config(env, a.torch_threads, ms=False),
        "ppo_ms": lambda env: timed_config(env, a.torch_threads, ms=True, ms_threshold=-1e9),
    }
    results = {}
    for rep in range(a.repeats):
        for env in a.envs:
            # alternate, so drift is no bias
            order = list(configs) if rep % 2 == 0 else list(reversed(configs))
            for name in order:
                results.setdefault((env, name), []).append(configs[name](env))

    def med(env, name, k):
        return float(np.median([r[k] for r in results[(env, name)]]))

    def spread(env, name):
        return min(r[0] for r in results[(env, name)]), max(r[0] for r in results[(env, name)])

    print(f"\nsteps/s, median of {a.repeats} repeats [min-max]; torch threads {a.torch_threads}")
    print(f"{'env':<16}{'raw env':>22}{'ppo (--no-ms)':>22}{'ppo_ms (MS on)':>22}{'ppo/raw':>9}{'ms/ppo':>8}")
    for env in a.envs:
        cells = [f"{med(env, n, 0):7.0f} [{spread(env, n)[0]:.0f}-{spread(env, n)[1]:.0f}]" for n in configs]
        print(
            f"{env:<16}"
            + "".join(f"{c:>22}" for c in cells)
            + f"{med(env, 'ppo', 0) / med(env, 'raw', 0):>9.1%}"
            + f"{med(env, 'ppo_ms', 0) / med(env, 'ppo', 0):>8.2f}"
        )
    print("\ntime split over iterations 2-4, seconds (median): rollout / update; MS's cost is the difference")
    for env in a.envs:
        ppo_r, ppo_u, ms_r, ms_u = (
            med(env, "ppo", 1),
            med(env, "ppo", 2),
            med(env, "ppo_ms", 1),
            med(env, "ppo_ms", 2),
        )
        print(
            f"{env:<16} ppo {ppo_r:.2f} / {ppo_u:.2f}   ppo_ms {ms_r:.2f} / {ms_u:.2f}   "
            f"MS adds {ms_r - ppo_r:+.2f} s rollout, {ms_u - ppo_u:+.2f} s update"
        )


if __name__ == "__main__":
    main()
