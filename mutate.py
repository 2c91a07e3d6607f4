"""Mutation check of the test suite: plant one plausible bug at a time in ppo_ms.py's mechanism and
count the bugs the suite catches (a test fails) and the ones it misses.

    OMP_NUM_THREADS=1 MUJOCO_GL=egl python mutate.py            # every mutant, about 10 minutes
    python mutate.py --only 3 7                                 # some of them

Each mutant is a copy of the repository in a temporary folder with one line of ppo_ms.py changed;
the suite runs there with `pytest -x` (stop at the first failure), minus its slowest CLI tests.
"""
import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
# (what the bug is, a line of ppo_ms.py, what it becomes)
MUTANTS = [
    ("Eq. 4.2: MS never draws an action",
     "mean = np.where(use_agent[step][:, None], mean, ms_policy(r.obs[step]))", "mean = mean"),
    ("Eq. 4.2: MS draws with probability p, not 1 - p", "< args.ms_p).numpy()", "> args.ms_p).numpy()"),
    ("Eq. 4.2: MS never becomes active", "ms_active = ms_trained", "ms_active = False"),
    ("Eq. 4.3: mixture weights swapped", "torch.stack([agent_lp + log_p, ms_lp + log_1mp])",
     "torch.stack([agent_lp + log_1mp, ms_lp + log_p])"),
    ("Eq. 4.3: selected reads the other policy", "torch.where(use_agent, agent_lp, ms_lp)",
     "torch.where(use_agent, ms_lp, agent_lp)"),
    ("Eq. 4.3: the drawer's flag inverted", '~b["ms_drawn"], args.behavior_logprob)',
     'b["ms_drawn"], args.behavior_logprob)'),
    ("Eq. 4.3: the ratio inverted", "log_ratio = logprob - behavior_lp", "log_ratio = behavior_lp - logprob"),
    ("Eq. 4.4: max instead of min", "surrogate = torch.min(", "surrogate = torch.max("),
    ("Eq. 4.4: clip range too wide", "ratio.clamp(1 - clip_coef, 1 + clip_coef)",
     "ratio.clamp(1 - clip_coef, 2 + clip_coef)"),
    ("Eq. 4.1: MS's targets shuffled", "ms_loss = ((ms(ms_nstates[ms_idx]) - ms_actions[ms_idx]) ** 2).mean()",
     "ms_loss = ((ms(ms_nstates[ms_idx]) - ms_actions[ms_idx.flip(0)]) ** 2).mean()"),
    ("Eq. 4.1: MS's target sign flipped", "ms_loss = ((ms(ms_nstates[ms_idx]) - ms_actions[ms_idx]) ** 2).mean()",
     "ms_loss = ((ms(ms_nstates[ms_idx]) + ms_actions[ms_idx]) ** 2).mean()"),
    ("Dataset_MS stores unclipped actions", "ms_dataset.record(run.next_obs, policy_action)",
     "ms_dataset.record(run.next_obs, action)"),
    ("Dataset_MS gate inverted", "if episode_return < threshold or", "if episode_return > threshold or"),
    ("Dataset_MS ignores its bound", "while self.num_pairs > self.max_pairs:", "while False:"),
    ("time-limit truncation bootstrapped with 0", "r.truncated_final[(step, i)] = final_obs[i]", "pass"),
    ("termination bootstrapped with V", "next_values[rollout.terminations] = 0.0", "pass"),
    ("next values shifted", "np.concatenate([values[1:], value_of", "np.concatenate([values[:-1], value_of"),
    ("GAE runs across episode ends", "last = delta + gamma * gae_lambda * (1.0 - dones[t]) * last",
     "last = delta + gamma * gae_lambda * last"),
    ("reward scaling resets on termination only", "reward_scaler(reward, done)", "reward_scaler(reward, term)"),
    ("reward scaling never resets", "ret[dones] = 0.0", "pass"),
    ("normaliser updated twice an iteration", 'agent.obs_norm.update(batch["obs"])',
     'agent.obs_norm.update(batch["obs"]) or agent.obs_norm.update(batch["obs"])'),
    ("std schedule on iterations", "std = std_schedule(run.global_step,", "std = std_schedule(iteration * 100,"),
    ("dynamic threshold keeps what falls below", "ms_dataset.drop_below(run.threshold)", "pass"),
    ("Table 4 counts swapped",
     "counts = torch.stack([(is_clipped & ~ms_drawn).sum(), (is_clipped & ms_drawn).sum()])",
     "counts = torch.stack([(is_clipped & ms_drawn).sum(), (is_clipped & ~ms_drawn).sum()])"),
    ("approx KL from log(ratio)", "return ((ratio - 1) - log_ratio).mean(), counts",
     "return ((ratio - 1) - ratio.log()).mean(), counts"),
    ("Eq. 4.5: gap against the actions", "((actor_mean - behavior_mean) ** 2).mean()",
     "((actor_mean - actions) ** 2).mean()"),
    ("Eq. 4.5: drawer's mean swapped", 'torch.where(b["ms_drawn"][:, None], ms_mean, agent_mean)',
     'torch.where(b["ms_drawn"][:, None], agent_mean, ms_mean)'),
    ("Sec. 7: the test ignores the noise", "action = agent.act(perturb_state(obs[None], rng, noise))[0]",
     "action = agent.act(obs[None])[0]"),
    ("Sec. 7: additive noise times zero", "added = state + rng.uniform(-0.1, 0.1, state.shape)",
     "added = state + 0 * rng.uniform(-0.1, 0.1, state.shape)"),
    ("Sec. 7: multiplicative noise is one", "multiplied = state * rng.uniform(0.9, 1.1, state.shape)",
     "multiplied = state * rng.uniform(1.0, 1.0, state.shape)"),
    ("act() forgets the env's bounds", "return to_env_action(mean.clip(-1.0, 1.0), self.low, self.high)",
     "return mean.clip(-1.0, 1.0)"),
    ("the rollout forgets the env's bounds", "env_action = to_env_action(policy_action, agent.low, agent.high)",
     "env_action = policy_action"),
    ("value loss not halved", "return 0.5 * loss.mean()", "return loss.mean()"),
    ("a flag's range not checked", 'raise UsageError(f"{flag(f.name)} must lie in {interval}, got {value}")', "pass"),
    ("NaN flags pass", "if isinstance(value, float) and not math.isfinite(value):", "if False:"),
    ("the video records a frame too few", "if video_dir and k < video_episodes:  # the frame of the state acted on",
     "if video_dir and k < video_episodes and lengths[-1]:  # the frame of the state acted on"),
]
SLOW = "not sigint and not through_the_cli and not end_to_end and not readme and not eval_episodes_zero"


def run_mutant(description, old, new):
    """True if the suite catches the mutant."""
    with tempfile.TemporaryDirectory() as tmp:
        for name in ("ppo_ms.py", "test_ppo_ms.py", "README.md"):
            shutil.copy(os.path.join(HERE, name), tmp)
        path = os.path.join(tmp, "ppo_ms.py")
        source = open(path).read()
        if source.count(old) != 1:
            raise SystemExit(f"error: mutant {description!r}: its line is not in ppo_ms.py exactly once")
        with open(path, "w") as f:
            f.write(source.replace(old, new))
        try:
            r = subprocess.run([sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", "-k", SLOW,
                                "test_ppo_ms.py"], cwd=tmp, capture_output=True, text=True, timeout=300)
        except subprocess.TimeoutExpired:  # the suite, which takes a minute, hung on the bug: caught
            return True
        return r.returncode != 0


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--only", type=int, nargs="*", help="mutant numbers (1-based)")
    a = parser.parse_args()
    chosen = [(k, m) for k, m in enumerate(MUTANTS, 1) if not a.only or k in a.only]
    caught = 0
    for k, (description, old, new) in chosen:
        start = time.time()
        hit = run_mutant(description, old, new)
        caught += hit
        print(f"{k:3d} {'caught' if hit else 'MISSED':7s} {time.time() - start:5.0f} s  {description}", flush=True)
    print(f"mutation score: {caught} of {len(chosen)} mutants caught")
    sys.exit(0 if caught == len(chosen) else 1)


if __name__ == "__main__":
    main()
