"""Tests of ppo_ms.py: the paper's invariants (hypothesis where inputs vary), the files a run
writes, bad input, noisy testing and interruption. `pytest` runs them in a few minutes."""
import csv
import json
import math
import os
import signal
import subprocess
import sys
import time

import gymnasium as gym
import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import ppo_ms
from ppo_ms import (STD_PRESETS, Args, MSDataset, behavior_logprob, clipped_policy_loss, compute_gae,
                    gaussian_logprob, make_mlp, perturb_state, std_schedule, threshold_ms)

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")  # gymnasium: "v4 is out of date"
HERE = os.path.dirname(os.path.abspath(__file__))
# A few iterations of 2 envs x 64 steps: seconds per run, episodes spanning rollouts
TINY = dict(env_id="Hopper-v4", num_envs=2, num_steps=64, num_minibatches=4, update_epochs=2,
            total_timesteps=512, progress=False, eval_episodes=0)


def tiny_args(tmp_path, **kw):
    return Args(**{**TINY, "output_dir": str(tmp_path), "run_name": "run", **kw})


def load_progress(run_dir):
    with open(os.path.join(run_dir, "progress.csv")) as f:
        return list(csv.DictReader(f))


def load_ckpt(run_dir, name="agent.pt"):
    return torch.load(os.path.join(run_dir, name), weights_only=True)


def run_cli(*flags, timeout=300):
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, os.path.join(HERE, "ppo_ms.py"), *flags], capture_output=True,
                          text=True, timeout=timeout, env=env, cwd=HERE)


# ----------------------------------------------------------------------------- 1. p = 1 is PPO
@pytest.mark.parametrize("mode", ["mixture", "selected"])
def test_p_one_is_ppo_bit_for_bit(tmp_path, mode):
    ppo = ppo_ms.train(tiny_args(tmp_path / "ppo", ms=False))
    ms = ppo_ms.train(tiny_args(tmp_path / "ms", ms=True, ms_p=1.0, ms_threshold=-1e9, behavior_logprob=mode))
    assert ms["ms_active_from_step"] is not None and ms["ms_dataset_pairs"] > 0  # MS was on, and trained
    assert ms["ms_sample_fraction"] == 0.0
    a, b = load_ckpt(tmp_path / "ppo" / "run"), load_ckpt(tmp_path / "ms" / "run")
    for key, tensor in a["agent"].items():
        assert torch.equal(tensor, b["agent"][key]), key
    losses = ["policy_loss", "value_loss", "approx_kl", "penalty", "episodic_return"]
    for row_a, row_b in zip(load_progress(tmp_path / "ppo" / "run"), load_progress(tmp_path / "ms" / "run")):
        assert [row_a[k] for k in losses] == [row_b[k] for k in losses]
    assert ppo["final_avg_return"] == ms["final_avg_return"]


# ----------------------------------------------------------------------------- 2-3. the log-probs
@settings(max_examples=50, deadline=None)
@given(obs_dim=st.integers(1, 12), act_dim=st.integers(1, 6), batch=st.integers(1, 32),
       std=st.floats(0.01, 1.0), p=st.floats(0.0, 1.0), seed=st.integers(0, 2**31 - 1))
def test_ratio_is_one_when_ms_equals_actor(obs_dim, act_dim, batch, std, p, seed):
    gen = torch.Generator().manual_seed(seed)
    actor = make_mlp(obs_dim, act_dim, 0.01, True, generator=gen)
    ms = make_mlp(obs_dim, act_dim, 0.01, True, generator=gen)
    ms.load_state_dict(actor.state_dict())
    states = torch.randn(batch, obs_dim, generator=gen)
    actions = torch.randn(batch, act_dim, generator=gen)
    use_agent = torch.rand(batch, generator=gen) < p
    with torch.no_grad():
        agent_mean, ms_mean = actor(states), ms(states)
        agent_lp = gaussian_logprob(actions, agent_mean, std)
        for mode in ("mixture", "selected"):
            blp = behavior_logprob(actions, agent_mean, ms_mean, std, p, use_agent, mode)
            torch.testing.assert_close(blp, agent_lp, rtol=1e-5, atol=1e-4)
            _, ratio = clipped_policy_loss(agent_lp, blp, torch.randn(batch, generator=gen), 0.2)
            torch.testing.assert_close(ratio, torch.ones(batch), rtol=0, atol=1e-4)


@settings(max_examples=60, deadline=None)
@given(act_dim=st.integers(1, 6), batch=st.integers(1, 16), std=st.floats(0.05, 1.0),
       p=st.floats(0.0, 1.0), seed=st.integers(0, 2**31 - 1))
def test_mixture_logprob_formula_bounds_and_selected(act_dim, batch, std, p, seed):
    rng = np.random.default_rng(seed)
    a, mu1, mu2 = (rng.uniform(-1.5, 1.5, (batch, act_dim)) for _ in range(3))
    use_agent = rng.random(batch) < 0.5
    t = lambda x: torch.tensor(x, dtype=torch.float64)
    mix = behavior_logprob(t(a), t(mu1), t(mu2), std, p, torch.tensor(use_agent), "mixture").numpy()
    # reference in numpy: log(p N1 + (1 - p) N2), N the isotropic Gaussian density
    log_n = lambda mu: (-0.5 * ((a - mu) / std) ** 2 - math.log(std * math.sqrt(2 * math.pi))).sum(-1)
    l1, l2 = log_n(mu1), log_n(mu2)
    with np.errstate(divide="ignore"):
        ref = np.logaddexp(np.log(p) + l1, np.log1p(-p) + l2)
    np.testing.assert_allclose(mix, ref, rtol=1e-9, atol=1e-9)
    assert np.all(mix >= np.minimum(l1, l2) - 1e-9) and np.all(mix <= np.maximum(l1, l2) + 1e-9)
    at_one = behavior_logprob(t(a), t(mu1), t(mu2), std, 1.0, torch.tensor(use_agent), "mixture").numpy()
    np.testing.assert_array_equal(at_one, gaussian_logprob(t(a), t(mu1), std).numpy())
    selected = behavior_logprob(t(a), t(mu1), t(mu2), std, p, torch.tensor(use_agent), "selected").numpy()
    np.testing.assert_allclose(selected, np.where(use_agent, l1, l2), rtol=1e-12, atol=1e-9)


# ----------------------------------------------------------------------------- 4. std schedule
def test_std_schedule_table1_boundaries():
    std = lambda step, preset: std_schedule(step, *STD_PRESETS[preset])
    assert [std(s, "standard") for s in (0, 249_999, 250_000, 499_999, 500_000)] == [0.6, 0.6, 0.55, 0.55, 0.5]
    assert std(2_250_000, "standard") == 0.15 and std(2_500_000, "standard") == 0.1 and std(10**8, "standard") == 0.1
    assert [std(s, "greedy") for s in (0, 149_999, 150_000, 300_000)] == [0.6, 0.6, 0.52, 0.44]
    assert std(1_050_000, "greedy") == 0.04 and std(1_200_000, "greedy") == 0.01 and std(10**8, "greedy") == 0.01


@given(preset=st.sampled_from(["standard", "greedy"]), steps=st.lists(st.integers(0, 10**8), min_size=2, max_size=20))
def test_std_schedule_non_increasing_never_below_min(preset, steps):
    params = STD_PRESETS[preset]
    values = [std_schedule(s, *params) for s in sorted(steps)]
    assert all(b <= a for a, b in zip(values, values[1:]))
    assert all(params[3] <= v <= params[0] for v in values)


# ----------------------------------------------------------------------------- 5. threshold
@given(best=st.floats(-1e6, 1e6), f1=st.floats(0.0, 0.999), f2=st.floats(0.0, 0.999))
def test_threshold_rule(best, f1, f2):
    if best >= 0:
        assert math.isclose(threshold_ms(best, f1), f1 * best, rel_tol=1e-9, abs_tol=1e-6)
    assert threshold_ms(best, f1) <= best
    lo, hi = sorted((f1, f2))
    assert threshold_ms(best, lo) <= threshold_ms(best, hi)


def test_threshold_sources_and_missing_table_entry():
    a = Args(env_id="Pendulum-v1")
    with pytest.raises(ppo_ms.UsageError, match="--ppo-best-return"):
        ppo_ms.fixed_threshold(a)
    assert ppo_ms.fixed_threshold(Args(env_id="Pendulum-v1", ppo_best_return=-200.0, ms_threshold_factor=0.5)) == -300.0
    assert ppo_ms.fixed_threshold(Args(env_id="Pendulum-v1", ms_threshold=7.0, ppo_best_return=1.0)) == 7.0
    assert ppo_ms.fixed_threshold(Args(env_id="Pendulum-v1", ms_threshold_mode="dynamic")) is None
    for env_id, best in ppo_ms.REFERENCE_BEST_RETURNS.items():
        assert ppo_ms.fixed_threshold(Args(env_id=env_id, ms_threshold_factor=0.5)) == threshold_ms(best, 0.5)


# ----------------------------------------------------------------------------- 6. Dataset_MS
@settings(max_examples=50, deadline=None)
@given(lengths=st.lists(st.integers(1, 30), min_size=1, max_size=30), max_pairs=st.integers(1, 100),
       threshold=st.floats(-5, 5), seed=st.integers(0, 1000))
def test_ms_dataset_gate_fifo_bound(lengths, max_pairs, threshold, seed):
    rng = np.random.default_rng(seed)
    data = MSDataset(max_pairs, num_envs=2)
    kept = []
    for k, length in enumerate(lengths):
        env = k % 2
        states = np.full((length, 3), k, np.float32)
        for t in range(length):  # the other env's steps interleave, as in a rollout
            step_states, step_actions = [np.full(3, -1, np.float32)] * 2, [np.zeros(2, np.float32)] * 2
            step_states[env], step_actions[env] = states[t], np.full(2, k, np.float32)
            data.record(step_states, step_actions)
        data.current[1 - env] = ([], [])  # the other env's episode is still running
        ret = float(rng.uniform(-5, 5))
        data.end_episode(env, ret, threshold)
        if ret >= threshold and length <= max_pairs:
            kept.append((k, length))
        assert len(data) <= max_pairs
    # what is left is the newest kept episodes, whole, in order
    expected, total = [], 0
    for k, length in reversed(kept):
        if total + length > max_pairs:
            break
        expected.insert(0, (k, length))
        total += length
    assert [(int(e[1][0, 0]), len(e[1])) for e in data.episodes] == expected
    for ret, states, actions in data.episodes:
        assert ret >= threshold and len(states) == len(actions) and np.all(states == states[0, 0])
    if len(data):
        states, actions = data.tensors()
        assert len(states) == len(data) == sum(length for _, length in expected)


def test_ms_dataset_drop_below():
    data = MSDataset(100, 1)
    for ret in (1.0, 5.0, 3.0):
        data.add(np.zeros((4, 2), np.float32), np.zeros((4, 1), np.float32), ret)
    data.drop_below(3.0)
    assert [e[0] for e in data.episodes] == [5.0, 3.0] and len(data) == 8


def test_dataset_episodes_are_whole_real_trajectories(tmp_path, monkeypatch):
    """Replays every stored Hopper episode from its first state: each next state matches and the
    episode ends exactly at its last action, so no autoreset step and no cut reached Dataset_MS."""
    made = []

    class Recorded(MSDataset):
        def __init__(self, *a):
            super().__init__(*a)
            made.append(self)
    monkeypatch.setattr(ppo_ms, "MSDataset", Recorded)
    threshold = 15.0
    ppo_ms.train(tiny_args(tmp_path, num_steps=32, total_timesteps=1024, ms_threshold=threshold, ms_dataset_size=400))
    data = made[0]
    assert 0 < len(data) <= 400 and len(data.episodes) >= 2
    env = gym.make("Hopper-v4").unwrapped
    env.reset(seed=0)
    lengths = []
    for ret, states, actions in data.episodes:
        assert ret >= threshold
        lengths.append(len(states))
        s0 = states[0].astype(np.float64)
        assert abs(s0[0] - 1.25) < 0.006 and np.all(np.abs(s0[1:]) < 0.006)  # a reset state of Hopper
        env.set_state(np.concatenate([[0.0], s0[:5]]), s0[5:])
        for t, action in enumerate(actions):
            obs, _, terminated, _, _ = env.step(action)
            if t + 1 < len(states):
                np.testing.assert_allclose(obs, states[t + 1], atol=5e-3)
                assert not terminated
        assert terminated  # Hopper's short early episodes end by falling, never by the time limit
    assert max(lengths) > 32  # some stored episode spanned two rollouts


# ----------------------------------------------------------------------------- 7. GAE
@settings(max_examples=50, deadline=None)
@given(T=st.integers(1, 20), N=st.integers(1, 3), gamma=st.floats(0.5, 1.0), lam=st.floats(0.0, 1.0),
       seed=st.integers(0, 10**6))
def test_gae_against_reference_loop(T, N, gamma, lam, seed):
    rng = np.random.default_rng(seed)
    rewards, values = rng.normal(size=(T, N)), rng.normal(size=(T, N))
    last_value, final_values = rng.normal(size=N), rng.normal(size=(T, N))
    term, trunc = rng.random((T, N)) < 0.2, rng.random((T, N)) < 0.2
    trunc &= ~term
    # the trainer's inputs: the value of the state each step reached
    next_values = np.vstack([values[1:], last_value[None]])
    next_values = np.where(trunc, final_values, next_values)
    next_values[term] = 0.0
    adv, ret = compute_gae(rewards, values, next_values, term | trunc, gamma, lam)
    for i in range(N):  # reference: episode by episode, plain sums of discounted TD errors
        for t in range(T):
            total, discount = 0.0, 1.0
            for k in range(t, T):
                if term[k, i]:
                    bootstrap = 0.0
                elif trunc[k, i]:
                    bootstrap = final_values[k, i]
                else:
                    bootstrap = values[k + 1, i] if k + 1 < T else last_value[i]
                total += discount * (rewards[k, i] + gamma * bootstrap - values[k, i])
                if term[k, i] or trunc[k, i]:
                    break
                discount *= gamma * lam
            assert math.isclose(adv[t, i], total, rel_tol=1e-9, abs_tol=1e-9)
    np.testing.assert_allclose(ret, adv + values)


# ----------------------------------------------------------------------------- 8. MS's share of actions
def test_ms_draws_about_one_minus_p(tmp_path):
    p = 0.7
    s = ppo_ms.train(tiny_args(tmp_path, ms_p=p, ms_threshold=-1e9, total_timesteps=1024))
    n = s["global_step"] - s["ms_active_from_step"]
    k = s["ms_sample_fraction"] * n
    assert n >= 768
    # binomial(n, 1 - p): 4.5 standard deviations (a false alarm about once in 150,000 seeds)
    assert abs(k - n * (1 - p)) <= 4.5 * math.sqrt(n * p * (1 - p))


# ----------------------------------------------------------------------------- 9. determinism
def test_same_seed_same_run(tmp_path):
    a = ppo_ms.train(tiny_args(tmp_path / "a", ms_threshold=-1e9))
    b = ppo_ms.train(tiny_args(tmp_path / "b", ms_threshold=-1e9))
    timing = {"wall_s", "sps", "time_rollout_s", "time_update_s"}
    assert {k: v for k, v in a.items() if k not in timing} == {k: v for k, v in b.items() if k not in timing}
    ca, cb = load_ckpt(tmp_path / "a" / "run"), load_ckpt(tmp_path / "b" / "run")
    for part in ("agent", "ms"):
        assert ca[part].keys() == cb[part].keys()
        assert all(torch.equal(ca[part][k], cb[part][k]) for k in ca[part])
    c = ppo_ms.train(tiny_args(tmp_path / "c", ms_threshold=-1e9, seed=2))
    assert not torch.equal(ca["agent"]["actor_mean.0.weight"], load_ckpt(tmp_path / "c" / "run")["agent"]["actor_mean.0.weight"])


# ----------------------------------------------------------------------------- 10. end to end
@pytest.mark.parametrize("env_id", ["Hopper-v4", "BipedalWalker-v3"])
def test_end_to_end_files(tmp_path, env_id):
    r = run_cli("--env-id", env_id, "--total-timesteps", "1536", "--num-steps", "256", "--num-minibatches", "4",
                "--update-epochs", "2", "--ms-threshold", "-1e9", "--output-dir", str(tmp_path), "--run-name", "e2e",
                "--eval-episodes", "2", "--no-progress")
    assert r.returncode == 0, r.stderr
    run_dir = tmp_path / "e2e"
    for name in ("progress.csv", "summary.json", "agent.pt", "eval.json", "eval.csv"):
        assert (run_dir / name).is_file(), name
    assert any(n.startswith("events.out.tfevents") for n in os.listdir(run_dir))
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["ms_active_from_step"] == 256 and summary["ms_sample_fraction"] > 0
    assert summary["global_step"] == 1536 and summary["episodes"] > 0 and not summary["interrupted"]
    rows = load_progress(run_dir)
    assert len(rows) == 6 and rows[0]["ms_active"] == "0" and rows[-1]["ms_active"] == "1"
    assert float(rows[-1]["ms_sample_fraction"]) > 0 and rows[-1]["ms_loss"] != ""
    ckpt = load_ckpt(run_dir)
    assert "ms" in ckpt and ckpt["args"]["env_id"] == env_id


# ----------------------------------------------------------------------------- bad input
BAD_INPUT = [
    (["--env-id", "NoSuchEnv-v0"], "NoSuchEnv"),
    (["--env-id", "CartPole-v1"], "Box"),
    (["--ms-p", "1.5"], "--ms-p"),
    (["--ms-threshold-factor", "1.0"], "--ms-threshold-factor"),
    (["--num-steps", "0"], "--num-steps"),
    (["--total-timesteps", "-5"], "--total-timesteps"),
    (["--env-id", "Pendulum-v1"], "--ppo-best-return"),
    (["--eval-episodes", "0"], "--eval-episodes"),
    (["--gamma", "1.5"], "--gamma"),
    (["--no-ms", "--output-dir", "/proc/no/such/dir"], "--output-dir"),
    (["--eval-only"], "--checkpoint"),
    (["--eval-only", "--checkpoint", "/no/such/agent.pt"], "does not exist"),
]


@pytest.mark.parametrize("flags,words", BAD_INPUT)
def test_bad_input_exits_2_with_one_line(tmp_path, capsys, flags, words):
    with pytest.raises(SystemExit) as exit_info:
        ppo_ms.main(["--output-dir", str(tmp_path), *flags])
    assert exit_info.value.code == 2
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert last.startswith("error:") and words in last
    assert not os.listdir(tmp_path)  # nothing was started


def test_bad_input_through_the_cli(tmp_path):
    r = run_cli("--env-id", "CartPole-v1", "--output-dir", str(tmp_path))
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.strip().splitlines()[-1].startswith("error:")
    assert run_cli("--eval-noise", "loud").returncode == 2  # tyro's own message


# ----------------------------------------------------------------------------- noisy testing (Sec. 7)
@settings(max_examples=30, deadline=None)
@given(n=st.integers(1, 8), d=st.integers(1, 10), seed=st.integers(0, 10**6), scale=st.floats(0.1, 100.0))
def test_noise_types(n, d, seed, scale):
    rng = np.random.default_rng(seed)
    state = rng.normal(size=(n, d)) * scale
    added = perturb_state(state, rng, "add")
    assert np.all(np.abs(added - state) <= 0.1 + 1e-12)
    multiplied = perturb_state(state, rng, "mul")
    ratio = multiplied[state != 0] / state[state != 0]
    assert np.all((ratio >= 0.9 - 1e-12) & (ratio <= 1.1 + 1e-12))
    assert perturb_state(state, rng, "none") is state


def test_mixed_noise_uses_both_types_equally():
    rng = np.random.default_rng(0)
    state = np.full((1, 50), 10.0)  # additive moves by <= 0.1, multiplicative by >= 0 and mostly more
    n, additive = 4000, 0
    for _ in range(n):
        moved = perturb_state(state, rng, "mixed") - state
        additive += bool(np.all(np.abs(moved) <= 0.1))  # 50 multiplicative draws all within 1% of 1: ~1e-40
    assert abs(additive - n / 2) <= 4.5 * math.sqrt(n / 4)


def test_saved_agent_acts_identically_and_normaliser_is_frozen(tmp_path):
    ppo_ms.train(tiny_args(tmp_path, ms=False))
    agent, ckpt = ppo_ms.load_agent(str(tmp_path / "run" / "agent.pt"))
    fresh = ppo_ms.Agent(11, 3)
    fresh.load_state_dict(ckpt["agent"])
    assert agent.obs_norm.count > 1  # statistics were saved
    states = torch.randn(64, 11) * 3
    with torch.no_grad():
        assert torch.equal(agent.mean_action(states), fresh.mean_action(states))
    before = {k: v.clone() for k, v in agent.obs_norm.state_dict().items()}
    returns, lengths = ppo_ms.evaluate(agent, "Hopper-v4", 5, "mixed", 0, 3, None, None)
    assert len(returns) == len(lengths) == 5
    assert all(torch.equal(before[k], v) for k, v in agent.obs_norm.state_dict().items())
    assert ppo_ms.evaluate(agent, "Hopper-v4", 5, "mixed", 0, 3, None, None) == (returns, lengths)


def test_eval_only_writes_both_files(tmp_path, capsys):
    ppo_ms.train(tiny_args(tmp_path, ms_threshold=-1e9))
    ppo_ms.main(["--eval-only", "--checkpoint", str(tmp_path / "run" / "agent.pt"), "--eval-episodes", "7",
                 "--eval-envs", "3", "--output-dir", str(tmp_path), "--run-name", "evaluated"])
    assert "median" in capsys.readouterr().out
    stats = json.loads((tmp_path / "evaluated" / "eval.json").read_text())
    with open(tmp_path / "evaluated" / "eval.csv") as f:
        rows = list(csv.DictReader(f))
    returns = np.array([float(r["return"]) for r in rows])
    assert stats["episodes"] == len(rows) == 7 and stats["env_id"] == "Hopper-v4" and stats["noise"] == "mixed"
    assert stats["mean"] == pytest.approx(returns.mean()) and stats["std"] == pytest.approx(returns.std())
    assert stats["median"] == pytest.approx(np.median(returns))
    assert stats["max"] == returns.max() and stats["min"] == returns.min()
    # beside the checkpoint when no run name is given
    ppo_ms.main(["--eval-only", "--checkpoint", str(tmp_path / "run" / "agent.pt"), "--eval-episodes", "2",
                 "--eval-noise", "none"])
    assert json.loads((tmp_path / "run" / "eval.json").read_text())["noise"] == "none"


def test_bad_checkpoints(tmp_path, capsys):
    bad = tmp_path / "corrupt.pt"
    bad.write_bytes(b"not a checkpoint")
    ppo_ms.train(tiny_args(tmp_path, ms=False))
    for flags, words in ((["--checkpoint", str(bad)], "cannot load"),
                         (["--checkpoint", str(tmp_path / "run" / "agent.pt"), "--env-id", "HalfCheetah-v4"], "sizes")):
        with pytest.raises(SystemExit) as exit_info:
            ppo_ms.main(["--eval-only", *flags])
        assert exit_info.value.code == 2
        assert capsys.readouterr().err.strip().splitlines()[-1].startswith("error:")


def test_save_best_keeps_the_best_agent(tmp_path):
    ppo_ms.train(tiny_args(tmp_path, ms=False, save_best=True))
    agent, _ = ppo_ms.load_agent(str(tmp_path / "run" / "agent_best.pt"))
    assert agent is not None


def test_sigint_keeps_checkpoint_and_logs(tmp_path):
    flags = ["--total-timesteps", "2000000", "--output-dir", str(tmp_path), "--run-name", "stopped",
             "--ms-threshold", "-1e9", "--num-steps", "256", "--no-progress"]
    proc = subprocess.Popen([sys.executable, os.path.join(HERE, "ppo_ms.py"), *flags], cwd=HERE,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "OMP_NUM_THREADS": "1"})
    progress = tmp_path / "stopped" / "progress.csv"
    deadline = time.time() + 120
    while time.time() < deadline and (not progress.exists() or len(progress.read_text().splitlines()) < 3):
        time.sleep(0.2)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    summary = json.loads((tmp_path / "stopped" / "summary.json").read_text())
    assert summary["interrupted"] is True and 0 < summary["global_step"] < 2_000_000
    agent, _ = ppo_ms.load_agent(str(tmp_path / "stopped" / "agent.pt"))
    rows = load_progress(tmp_path / "stopped")
    assert len(rows) >= 2 and int(rows[-1]["global_step"]) <= summary["global_step"]
    assert not any(name.endswith(".tmp") for name in os.listdir(tmp_path / "stopped"))


# ----------------------------------------------------------------------------- run_all.sh and report.py
def run_all(tmp_path, **env):
    env = {**os.environ, "PY": sys.executable, "OMP_NUM_THREADS": "1", "MPLBACKEND": "Agg",
           "OUT": str(tmp_path / "runs"), "RESULTS": str(tmp_path / "results"), **env}
    return subprocess.run(["bash", os.path.join(HERE, "run_all.sh")], capture_output=True, text=True,
                          env=env, timeout=600)


def test_run_all_dry_run_prints_the_grid_and_starts_nothing(tmp_path):
    r = run_all(tmp_path, DRY_RUN="1", SEEDS="2", QUESTIONS="1", SWEEP="1")
    assert r.returncode == 0, r.stderr
    commands = [line for line in r.stdout.splitlines() if line and not line.startswith("#")]
    runs = [c for c in commands if "ppo_ms.py" in c]
    # 4 envs x 2 seeds x (PPO, PPO_MS) + Hopper's 2 x (weak PPO, selected, dynamic, weak MS) + 20 sweep factors x 2
    assert len(runs) == 4 * 2 * 2 + 2 * 4 + 20 * 2
    assert sum("--no-ms" in c for c in runs) == 4 * 2 + 2
    assert all("--ppo-best-return $(" in c for c in runs if "--exp-name ppo_ms" in c and "dynamic" not in c)
    assert commands[-1].endswith(f"--out {tmp_path / 'results'}")
    assert not (tmp_path / "runs").exists()


def test_run_all_quick_end_to_end(tmp_path):
    start = time.time()
    r = run_all(tmp_path, QUICK="1")
    assert r.returncode == 0, r.stderr
    assert time.time() - start < 180
    for env_id in ("Hopper-v4", "BipedalWalker-v3"):
        for method in ("ppo", "ppo_ms"):
            run_dir = tmp_path / "runs" / f"{env_id}__{method}__standard__s1"
            assert (run_dir / "summary.json").is_file() and (run_dir / "eval.json").is_file(), run_dir
        ms_summary = json.loads((tmp_path / "runs" / f"{env_id}__ppo_ms__standard__s1" / "summary.json").read_text())
        ppo_summary = json.loads((tmp_path / "runs" / f"{env_id}__ppo__standard__s1" / "summary.json").read_text())
        assert ms_summary["ms_threshold"] == pytest.approx(threshold_ms(ppo_summary["best_return"], 0.8))
    for name in ("curves.png", "violins.png", "penalty.png", "results.md"):
        assert (tmp_path / "results" / name).stat().st_size > 0, name
    # resumable: a second call finds every run done and starts none
    again = run_all(tmp_path, QUICK="1")
    assert again.returncode == 0 and " steps, final avg return" not in again.stdout


def write_fake_run(root, env_id, exp_name, seed, final, returns, eval_returns):
    run_dir = root / f"{env_id}__{exp_name}__s{seed}"
    run_dir.mkdir(parents=True)
    summary = {"env_id": env_id, "exp_name": exp_name, "seed": seed, "std_preset": "standard", "global_step": 3000,
               "final_avg_return": final, "best_return": max(returns), "ms_sample_fraction": 0.05 * seed,
               "ms_clip_share": 0.1 * seed, "ms_active_from_step": 1000 * seed, "interrupted": False}
    (run_dir / "summary.json").write_text(json.dumps(summary))
    with open(run_dir / "progress.csv", "w") as f:
        f.write("global_step,episodic_return,penalty\n")
        for k, ret in enumerate(returns):
            f.write(f"{1000 * (k + 1)},{ret},{0.1 / (k + 1)}\n")
    with open(run_dir / "eval.csv", "w") as f:
        f.write("episode,return,length\n" + "".join(f"{k},{r!r},10\n" for k, r in enumerate(eval_returns)))
    (run_dir / "eval.json").write_text(json.dumps({"noise": "mixed"}))


def test_report_tables_match_direct_computation(tmp_path):
    import report
    from scipy import stats as sps
    finals = {"ppo": [10.0, 30.0, 20.0, 100.0], "ppo_ms": [15.0, 25.0, 35.0, 45.0]}
    evals = {}
    for method, values in finals.items():
        for seed, final in enumerate(values, start=1):
            e = [final + k for k in range(5)]
            evals.setdefault(method, []).extend(e)
            write_fake_run(tmp_path / "runs", "Hopper-v4", method, seed, final, [1.0, final, 2.0], e)
    lines = report.write_report(report.load_runs(str(tmp_path / "runs")), str(tmp_path / "out"))
    text = (tmp_path / "out" / "results.md").read_text()
    row = lambda method: next(l for l in lines if l.startswith(f"| Hopper-v4 | {method} |"))
    ppo_row, ms_row = row("PPO"), row("PPO_MS")
    assert float(ppo_row.split("|")[5]) == pytest.approx(25.0)  # IQM of 10, 20, 30, 100: mean of 20 and 30
    assert float(ms_row.split("|")[5]) == pytest.approx(sps.trim_mean(finals["ppo_ms"], 0.25))
    assert float(ppo_row.split("|")[7]) == 1450.77 and float(ms_row.split("|")[7]) == 2270.31  # the paper's
    assert ms_row.split("|")[8].strip() == "+5.0, -5.0, +15.0, -55.0"  # PPO_MS minus PPO, seed by seed
    low, high = (float(x) for x in ppo_row.split("|")[6].strip(" []").split(","))
    assert 10.0 <= low <= 25.0 <= high <= 100.0
    table3 = [l for l in lines if l.startswith("| Hopper-v4 | PPO_MS | 20 |")][0].split("|")
    x = np.array(evals["ppo_ms"])
    assert [float(v) for v in table3[5:10]] == pytest.approx([x.mean(), x.std(), np.median(x), x.max(), x.min()], abs=0.05)
    table4 = [l for l in lines if l.startswith("| Hopper-v4 | PPO_MS (4 of 4 seeds active) |")][0]
    assert "12.50%" in table4 and "87.50%" in table4 and "25.00%" in table4  # mean of 0.05..0.20; 0.1..0.4
    assert "1000, 2000, 3000, 4000" in table4 and "paper" in text
    for name in ("curves.png", "violins.png", "penalty.png"):
        assert (tmp_path / "out" / name).stat().st_size > 0
    assert report.best_return(report.load_runs(str(tmp_path / "runs")), "Hopper-v4", "standard", "ppo") == 100.0


def test_report_questions_table(tmp_path):
    import report
    for method, finals in (("ppo", [1.0, 2.0]), ("ppo_ms", [3.0, 4.0]), ("ppo_ms_dynamic", [5.0, 7.0])):
        for seed, final in enumerate(finals, start=1):
            write_fake_run(tmp_path / "runs", "Hopper-v4", method, seed, final, [final], [final, final + 2])
    lines = report.write_report(report.load_runs(str(tmp_path / "runs")), str(tmp_path / "out"))
    start = lines.index("## The study's questions")
    rows = [l for l in lines[start:] if l.startswith("| Hopper-v4 |")]
    assert [r.split("|")[2].strip() for r in rows] == ["PPO", "PPO_MS", "PPO_MS dynamic"]
    dynamic = rows[2].split("|")
    assert float(dynamic[4]) == 6.0 and float(dynamic[6]) == 7.0 and dynamic[7].strip() == "7.50%"
    assert (tmp_path / "out" / "questions.png").stat().st_size > 0
