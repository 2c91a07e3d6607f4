"""Tests of ppo_ms.py: the paper's invariants (hypothesis where inputs vary), each step of Alg. 1
checked inside the trainer's own phases, what one update() learns on a fixed batch, exact values
against numpy, the files a run writes and their round trips, bad input, noisy testing, videos and
interruption. `pytest` runs them and tools/test_report.py (README, "Tests and speed")."""

import copy
import csv
import dataclasses
import glob
import hashlib
import json
import math
import os
import platform
import random
import re
import shutil
import signal
import subprocess
import sys
import time

import gymnasium as gym
import numpy as np
import pytest
import torch
from hypothesis import example, given, settings
from hypothesis import strategies as st

import ppo_ms
from ppo_ms import (
    STD_PRESETS,
    Agent,
    Args,
    MSDataset,
    RunState,
    behavior_logprob,
    clipped_policy_loss,
    collect_rollout,
    compute_gae,
    gaussian_logprob,
    make_mlp,
    penalty,
    perturb_state,
    prepare_batch,
    ratio_stats,
    std_schedule,
    threshold_ms,
    update,
)

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")  # gymnasium: "v4 is out of date"
# The same examples on every machine, and no stored failure replayed on one machine only; loaded before
# the @settings below, which inherit it
settings.register_profile("ppo_ms", derandomize=True, database=None)
settings.load_profile("ppo_ms")
HERE = os.path.dirname(os.path.abspath(__file__))
# A few iterations of 2 envs x 64 steps: seconds per run, episodes spanning rollouts
TINY = dict(
    env_id="Hopper-v4",
    num_envs=2,
    num_steps=64,
    num_minibatches=4,
    update_epochs=2,
    total_timesteps=512,
    progress=False,
    eval_episodes=0,
)


def tiny_args(tmp_path, **kw):
    return Args(**{**TINY, "output_dir": str(tmp_path), "run_name": "run", **kw})


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory):
    """One tiny Hopper run with MS on, shared by the tests that only need a trained agent (read-only)."""
    out = tmp_path_factory.mktemp("trained")
    ppo_ms.train(tiny_args(out, ms_threshold=-1e9))
    return out / "run"


@pytest.fixture
def checkpoint(trained_run, tmp_path):
    """The shared run's agent.pt copied to tmp_path/run/agent.pt, so that a test may write beside it."""
    (tmp_path / "run").mkdir()
    shutil.copy(trained_run / "agent.pt", tmp_path / "run" / "agent.pt")
    return tmp_path / "run" / "agent.pt"


def log_of(std):
    """The log of a std: a number (Table 1's), or a tensor of one per action dim (a learned std)."""
    return std.log() if torch.is_tensor(std) else math.log(std)


def load_progress(run_dir):
    with open(os.path.join(run_dir, "progress.csv")) as f:
        return list(csv.DictReader(f))


def load_ckpt(run_dir, name="agent.pt"):
    return torch.load(os.path.join(run_dir, name), weights_only=True)


def run_cli(*flags, timeout=300):
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.run(
        [sys.executable, os.path.join(HERE, "ppo_ms.py"), *flags],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
        cwd=HERE,
    )


# ----------------------------------------------------------------------------- 1. p = 1 is PPO
@pytest.mark.parametrize(
    "mode, std_mode", [("mixture", "fixed"), ("selected", "fixed"), ("mixture", "learned")]
)
def test_p_one_is_ppo_bit_for_bit(tmp_path, mode, std_mode):
    ppo = ppo_ms.train(tiny_args(tmp_path / "ppo", ms=False, std_mode=std_mode))
    flags = dict(ms_p=1.0, ms_threshold=-1e9, behavior_logprob=mode, std_mode=std_mode)
    ms = ppo_ms.train(tiny_args(tmp_path / "ms", ms=True, **flags))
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
@given(
    obs_dim=st.integers(1, 12),
    act_dim=st.integers(1, 6),
    batch=st.integers(1, 32),
    std=st.floats(0.01, 1.0),
    p=st.floats(0.0, 1.0),
    seed=st.integers(0, 2**31 - 1),
)
@example(obs_dim=12, act_dim=6, batch=32, std=0.05, p=0.37, seed=89)  # float32: |ratio - 1| = 2.4e-4
def test_ratio_is_one_when_ms_equals_actor(obs_dim, act_dim, batch, std, p, seed):
    """In float64: log-probs reach -4000 at std 0.05, where float32's spacing is 2.4e-4."""
    gen = torch.Generator().manual_seed(seed)
    actor = make_mlp(obs_dim, act_dim, 0.01, True, generator=gen).double()
    ms = make_mlp(obs_dim, act_dim, 0.01, True, generator=gen).double()
    ms.load_state_dict(actor.state_dict())
    states = torch.randn(batch, obs_dim, generator=gen, dtype=torch.float64)
    actions = torch.randn(batch, act_dim, generator=gen, dtype=torch.float64)
    use_agent = torch.rand(batch, generator=gen) < p
    with torch.no_grad():
        agent_mean, ms_mean = actor(states), ms(states)
        agent_lp = gaussian_logprob(actions, agent_mean, std, math.log(std))
        for mode in ("mixture", "selected"):
            blp = behavior_logprob(actions, agent_mean, ms_mean, std, math.log(std), p, use_agent, mode)
            torch.testing.assert_close(blp, agent_lp, rtol=1e-12, atol=1e-9)
            advantages = torch.randn(batch, generator=gen, dtype=torch.float64)
            _, log_ratio = clipped_policy_loss(agent_lp, blp, advantages, 0.2)
            ones = torch.ones(batch, dtype=torch.float64)
            torch.testing.assert_close(log_ratio.exp(), ones, rtol=0, atol=1e-9)


@settings(max_examples=60, deadline=None)
@given(
    act_dim=st.integers(1, 6),
    batch=st.integers(1, 16),
    std=st.floats(0.05, 1.0),
    p=st.floats(0.0, 1.0),
    seed=st.integers(0, 2**31 - 1),
)
def test_mixture_logprob_formula_bounds_and_selected(act_dim, batch, std, p, seed):
    rng = np.random.default_rng(seed)
    a, mu1, mu2 = (rng.uniform(-1.5, 1.5, (batch, act_dim)) for _ in range(3))
    use_agent = rng.random(batch) < 0.5

    def t(x):
        return torch.tensor(x, dtype=torch.float64)

    log_std = math.log(std)

    mix = behavior_logprob(t(a), t(mu1), t(mu2), std, log_std, p, torch.tensor(use_agent), "mixture").numpy()

    # reference in numpy: log(p N1 + (1 - p) N2), N the isotropic Gaussian density
    def log_n(mu):
        return (-0.5 * ((a - mu) / std) ** 2 - math.log(std * math.sqrt(2 * math.pi))).sum(-1)

    l1, l2 = log_n(mu1), log_n(mu2)
    with np.errstate(divide="ignore"):
        ref = np.logaddexp(np.log(p) + l1, np.log1p(-p) + l2)
    np.testing.assert_allclose(mix, ref, rtol=1e-9, atol=1e-9)
    assert np.all(mix >= np.minimum(l1, l2) - 1e-9) and np.all(mix <= np.maximum(l1, l2) + 1e-9)
    at_one = behavior_logprob(t(a), t(mu1), t(mu2), std, log_std, 1.0, torch.tensor(use_agent), "mixture")
    np.testing.assert_array_equal(at_one.numpy(), gaussian_logprob(t(a), t(mu1), std, log_std).numpy())
    selected = behavior_logprob(t(a), t(mu1), t(mu2), std, log_std, p, torch.tensor(use_agent), "selected")
    np.testing.assert_allclose(selected.numpy(), np.where(use_agent, l1, l2), rtol=1e-12, atol=1e-9)


# ----------------------------------------------------------------------------- 4. std schedule
def test_std_schedule_table1_boundaries():
    def std(step, preset):
        return std_schedule(step, *STD_PRESETS[preset])

    steps = (0, 249_999, 250_000, 499_999, 500_000)
    assert [std(s, "standard") for s in steps] == [0.6, 0.6, 0.55, 0.55, 0.5]
    assert std(2_250_000, "standard") == 0.15 and std(2_500_000, "standard") == 0.1
    assert std(10**8, "standard") == 0.1
    assert [std(s, "greedy") for s in (0, 149_999, 150_000, 300_000)] == [0.6, 0.6, 0.52, 0.44]
    assert std(1_050_000, "greedy") == 0.04 and std(1_200_000, "greedy") == 0.01
    assert std(10**8, "greedy") == 0.01


@given(
    preset=st.sampled_from(["standard", "greedy"]),
    steps=st.lists(st.integers(0, 10**8), min_size=2, max_size=20),
)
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


def test_threshold_sources_and_missing_table_entry(tmp_path):
    a = Args(env_id="Pendulum-v1")
    with pytest.raises(ppo_ms.UsageError, match="--ppo-best-return"):
        ppo_ms.fixed_threshold(a)
    pendulum = Args(env_id="Pendulum-v1", ppo_best_return="-200", ms_threshold_factor=0.5)
    assert ppo_ms.fixed_threshold(pendulum) == (
        -300.0,
        "-300.0, Eq. 5.1 with factor 0.5 on PPO's best -200 (--ppo-best-return)",
    )
    assert ppo_ms.fixed_threshold(Args(env_id="Pendulum-v1", ms_threshold=7.0, ppo_best_return="1"))[0] == 7.0
    assert ppo_ms.fixed_threshold(Args(env_id="Pendulum-v1", ms_threshold_mode="dynamic"))[0] is None
    for env_id, best in ppo_ms.REFERENCE_BEST_RETURNS.items():
        threshold, source = ppo_ms.fixed_threshold(Args(env_id=env_id, ms_threshold_factor=0.5))
        assert threshold == threshold_ms(best, 0.5) and source.endswith("(the built-in table)")
    # the paper's rule in one step: a PPO run's folder or its summary.json gives its best_return
    (tmp_path / "ppo_run").mkdir()
    (tmp_path / "ppo_run" / "summary.json").write_text(json.dumps({"best_return": 250.0}))
    for best_from in (tmp_path / "ppo_run", tmp_path / "ppo_run" / "summary.json"):
        threshold, source = ppo_ms.fixed_threshold(Args(env_id="Pendulum-v1", ppo_best_return=str(best_from)))
        assert threshold == 200.0 and str(tmp_path / "ppo_run" / "summary.json") in source
    (tmp_path / "no_best").mkdir()
    (tmp_path / "no_best" / "summary.json").write_text(json.dumps({"best_return": None}))
    for best_from in (tmp_path / "no_best", tmp_path / "nothing_here", "inf"):
        with pytest.raises(ppo_ms.UsageError, match="--ppo-best-return"):
            ppo_ms.fixed_threshold(Args(env_id="Pendulum-v1", ppo_best_return=str(best_from)))


# ----------------------------------------------------------------------------- 6. Dataset_MS
@settings(max_examples=50, deadline=None)
@given(
    lengths=st.lists(st.integers(1, 30), min_size=1, max_size=30),
    max_pairs=st.integers(1, 100),
    threshold=st.floats(-5, 5),
    seed=st.integers(0, 1000),
)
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
        data.record(np.zeros((1, 2), np.float32), np.zeros((1, 1), np.float32))
        data.end_episode(0, ret, -math.inf)
    data.drop_below(3.0)
    assert [e[0] for e in data.episodes] == [5.0, 3.0] and len(data) == 2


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
    ppo_ms.train(
        tiny_args(tmp_path, num_steps=32, total_timesteps=1024, ms_threshold=threshold, ms_dataset_size=400)
    )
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
@given(
    T=st.integers(1, 20),
    N=st.integers(1, 3),
    gamma=st.floats(0.5, 1.0),
    lam=st.floats(0.0, 1.0),
    seed=st.integers(0, 10**6),
)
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
    ppo_ms.train(tiny_args(tmp_path / "c", ms_threshold=-1e9, seed=2))
    other = load_ckpt(tmp_path / "c" / "run")["agent"]["actor_mean.0.weight"]
    assert not torch.equal(ca["agent"]["actor_mean.0.weight"], other)


# ----------------------------------------------------------------------------- 10. end to end
@pytest.mark.parametrize("env_id", ["Hopper-v4", "BipedalWalker-v3"])
def test_end_to_end_files(tmp_path, env_id):
    r = run_cli(
        "--env-id",
        env_id,
        "--total-timesteps",
        "1600",
        "--num-steps",
        "256",
        "--num-minibatches",
        "4",
        "--update-epochs",
        "2",
        "--ms-threshold",
        "-1e9",
        "--output-dir",
        str(tmp_path),
        "--run-name",
        "e2e",
        "--eval-episodes",
        "2",
        "--no-progress",
    )
    assert r.returncode == 0, r.stderr
    run_dir = tmp_path / "e2e"
    for name in ("progress.csv", "summary.json", "agent.pt", "eval.json", "eval.csv"):
        assert (run_dir / name).is_file(), name
    assert any(n.startswith("events.out.tfevents") for n in os.listdir(run_dir))
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["ms_active_from_step"] == 256 and summary["ms_sample_fraction"] > 0
    assert summary["compile_warmup_s"] is None and summary["exp_name"] == "ppo_ms"
    assert summary["global_step"] == 1536 and summary["episodes"] > 0 and not summary["interrupted"]
    rows = load_progress(run_dir)
    assert len(rows) == 6 and rows[0]["ms_active"] == "0" and rows[-1]["ms_active"] == "1"
    assert float(rows[-1]["ms_sample_fraction"]) > 0 and rows[-1]["ms_loss"] != ""
    ckpt = load_ckpt(run_dir)
    assert "ms" in ckpt and ckpt["args"]["env_id"] == env_id
    with open(os.path.join(HERE, "ppo_ms.py"), "rb") as f:  # every record names the code that made it
        sha256 = hashlib.sha256(f.read()).hexdigest()
    assert summary["code_sha256"] == sha256 == json.loads((run_dir / "eval.json").read_text())["code_sha256"]
    # the console: the budget, the std schedule, the threshold's source first; what happened last
    out, test = r.stdout.splitlines(), json.loads((run_dir / "eval.json").read_text())
    assert out[:3] == [
        f"{env_id}, PPO_MS, seed 1: 6 iterations x 256 steps = 1,536 env steps (64 dropped: whole rollouts)",
        "std (Table 1, standard): 0.6, minus 0.05 every 250,000 steps, floor 0.1",
        "MS threshold: -1e+09 (--ms-threshold)",
    ]
    assert out[-5:] == [
        f"run folder: {run_dir}",
        "training return, the behaviour policy (sampled with std 0.6; once MS is active, "
        "5% of the actions from MS):",
        f"  last 10 episodes {summary['final_avg_return']:.1f}, "
        f"best episode {summary['best_return']:.1f} (of {summary['episodes']} episodes)",
        f"MS: active from step 256 of 1,536, drew {summary['ms_sample_fraction']:.1%} of the actions since",
        f"noisy test, the agent alone (mean action): mean {test['mean']:.1f} of 2 episodes (mixed)",
    ]
    assert f"{run_dir / 'eval.json'}" in r.stdout
    assert "is out of date" not in r.stderr and "\x1b[" not in r.stderr  # the expected warning: silenced


def test_the_console_says_why_ms_never_activated_and_run_folders_suit_every_file_system(tmp_path, capsys):
    """gymnasium's module:Env-v0 form makes a folder name without the colon; MS's threshold out of reach."""
    args = tiny_args(
        tmp_path,
        env_id="gymnasium.envs.classic_control:Pendulum-v1",
        ppo_best_return="1e9",
        ms_threshold_factor=0.5,
        run_name=None,
        total_timesteps=600,  # 2 envs x 64 steps a rollout: 4 of them, 88 steps left over
        std_decay_freq=128,  # a std a rollout: 0.6, 0.55, 0.5, 0.45
    )
    summary = ppo_ms.train(args)
    (run_dir,) = tmp_path.iterdir()
    assert run_dir.name.startswith("gymnasium.envs.classic_control_Pendulum-v1__ppo_ms__1__")
    out = capsys.readouterr().out.splitlines()
    assert out[:3] == [
        "gymnasium.envs.classic_control:Pendulum-v1, PPO_MS, seed 1: 4 iterations x 128 steps = 512 env "
        "steps (88 dropped: whole rollouts)",
        "std (Table 1, standard): 0.6, minus 0.05 every 128 steps, floor 0.1",
        "MS threshold: 500000000.0, Eq. 5.1 with factor 0.5 on PPO's best 1e+09 (--ppo-best-return)",
    ]
    assert summary["ms_active_from_step"] is None and summary["best_return"] < 0
    assert summary["final_std"] == 0.45 == float(load_progress(run_dir)[-1]["std"])
    assert out[-5:] == [
        f"run folder: {run_dir}",
        "training return, the behaviour policy (sampled with std 0.45; once MS is active, 5% of the actions "
        "from MS):",
        f"  last 10 episodes {summary['final_avg_return']:.1f}, "
        f"best episode {summary['best_return']:.1f} (of {summary['episodes']} episodes)",
        f"MS: never active: best episode {summary['best_return']:.1f} < threshold 500000000.0",
        "no test",
    ]


def test_a_no_ms_runs_default_folder_and_record_name_plain_ppo(tmp_path, capsys):
    summary = ppo_ms.train(tiny_args(tmp_path, ms=False, run_name=None, total_timesteps=128))
    (run_dir,) = tmp_path.iterdir()
    assert run_dir.name.startswith("Hopper-v4__ppo__1__") and summary["exp_name"] == "ppo"
    assert json.loads((run_dir / "summary.json").read_text())["ms_enabled"] is False
    named = ppo_ms.train(tiny_args(tmp_path, ms=False, run_name=None, exp_name="mine", total_timesteps=128))
    assert named["exp_name"] == "mine" and len(list(tmp_path.glob("Hopper-v4__mine__1__*"))) == 1


# ----------------------------------------------------------------------------- bad input
BAD_INPUT = [
    (["--env-id", "NoSuchEnv-v0"], "NoSuchEnv"),
    (["--env-id", "CartPole-v1"], "Box"),
    (["--ms-p", "1.5"], "--ms-p"),
    (["--ms-threshold-factor", "1.0"], "--ms-threshold-factor"),
    (["--num-steps", "0"], "--num-steps"),
    (["--total-timesteps", "-5"], "--total-timesteps"),
    (["--env-id", "Pendulum-v1"], "--ppo-best-return"),
    (["--eval-only", "--checkpoint", "x.pt", "--eval-episodes", "0"], "--eval-episodes"),
    (["--eval-episodes", "-1"], "--eval-episodes"),
    (["--std-init", "nan"], "--std-init"),
    (["--std-decay-rate", "nan"], "--std-decay-rate"),
    (["--std-min", "inf"], "--std-min"),
    (["--ms-threshold", "nan"], "--ms-threshold"),
    (["--ppo-best-return", "inf"], "--ppo-best-return"),
    (["--ent-coef", "nan"], "--ent-coef"),
    (["--ent-coef", "-0.1"], "--ent-coef"),
    (["--vf-coef", "-1"], "--vf-coef"),
    (["--penalty-coef", "-0.5"], "--penalty-coef"),
    (["--max-grad-norm", "-1"], "--max-grad-norm"),
    (["--max-grad-norm", "0"], "--max-grad-norm"),
    (["--target-kl", "0"], "--target-kl"),
    (["--learning-rate", "inf"], "--learning-rate"),
    (["--gae-lambda", "nan"], "--gae-lambda"),
    (["--ms-p", "nan"], "--ms-p"),
    (["--std-decay-freq", "0"], "std schedule"),
    (["--std-mode", "learned", "--std-preset", "greedy"], "--std-preset set Table 1's fixed std"),
    (["--std-mode", "learned", "--std-min=0.2", "--std-init", "0.5"], "--std-init --std-min set Table 1's"),
    (["--std-mode", "wide"], "--std-mode"),
    (["--gamma", "1.5"], "--gamma"),
    (["--no-ms", "--output-dir", "/proc/no/such/dir"], "--output-dir"),
    (["--eval-only"], "--checkpoint"),
    (["--eval-only", "--checkpoint", "/no/such/agent.pt"], "does not exist"),
    (["--checkpoint", "runs/x/agent.pt"], "--eval-only"),
    (["--num-minibatches", "7"], "must divide num_envs * num_steps (64)"),
    (["--env-id", "Pendulum-v1", "--ppo-best-return", "/no/such/run"], "--ppo-best-return"),
    (["--env-id", ""], "--env-id is empty"),
    (["--env-id", "  "], "--env-id is empty"),
    (["--run-name", "a/b"], "--run-name 'a/b' must name one folder"),
    (["--run-name", ".."], "--run-name '..' must name one folder"),
    (["--run-name", ""], "--run-name '' must name one folder"),
    (["--eval-only", "--checkpoint", "x.pt", "--run-name", "../x"], "--run-name '../x' must name one folder"),
]


@pytest.mark.parametrize(
    "flags, line",
    [
        (["--seed", "x"], "error: --seed: invalid literal for int() with base 10: 'x' (see --help)"),
        (
            ["--totl-timesteps", "4096"],
            "error: unrecognized flag --totl-timesteps; perhaps you meant --total-timesteps (see --help)",
        ),
        (
            ["--no-msx", "--sed", "3"],
            "error: unrecognized flag --no-msx --sed; perhaps you meant --ms, --no-ms, --seed (see --help)",
        ),
        (["--seed", "1", "2"], "error: unexpected value 2 (see --help)"),
        (
            ["--eval-noise", "loud"],
            "error: invalid choice 'loud' for argument '--eval-noise'. Expected one of "
            "('none', 'add', 'mul', 'mixed'). (see --help)",
        ),
    ],
)
def test_a_flag_tyro_cannot_read_is_one_clean_line_that_names_flags_as_flags(capsys, flags, line):
    """No doubled "Error"; an unknown flag named alone (its value left out), with tyro's own suggestions."""
    with pytest.raises(SystemExit) as exit_info:
        ppo_ms.main(flags)
    assert exit_info.value.code == 2 and capsys.readouterr().err.splitlines() == [line]


def test_help_and_readme_say_what_a_rows_step_is_and_where_active_from_is_read():
    """progress.csv's row of an iteration has the step it ends at; "active from step S": the rollout after
    row S (whose ms_active is 0), the end line's words."""
    shown = " ".join(word for word in run_cli("--help").stdout.split() if word != "│")  # tyro's box drawn
    assert "progress.csv's row of an iteration: the step it ends at" in shown
    assert '"active from step S": from row S\'s next rollout' in shown
    readme = " ".join(open(os.path.join(HERE, "README.md")).read().split())
    assert "stamped with the env step its iteration ends at" in readme
    assert '"MS active from step S" at the end means from the rollout after row S' in readme


def test_help_into_a_closed_pipe_ends_quietly_with_exit_0():
    """`--help | head -1`: the reader is gone before the parser writes; no traceback, exit 0, three times."""
    for _ in range(3):
        read_end, write_end = os.pipe()
        os.close(read_end)
        with open(write_end, "wb") as stdout:
            r = subprocess.run(
                [sys.executable, os.path.join(HERE, "ppo_ms.py"), "--help"],
                stdout=stdout,
                stderr=subprocess.PIPE,
                text=True,
                timeout=120,
                cwd=HERE,
            )
        assert (r.returncode, r.stderr) == (0, "")


@pytest.mark.parametrize("flags,words", BAD_INPUT)
def test_bad_input_exits_2_with_one_line(tmp_path, capsys, flags, words):
    # small, in case a check is missed
    small = ["--total-timesteps", "256", "--num-steps", "64", "--num-minibatches", "4"]
    with pytest.raises(SystemExit) as exit_info:
        ppo_ms.main(["--output-dir", str(tmp_path), *small, *flags])
    assert exit_info.value.code == 2
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert last.startswith("error:") and words in last
    assert not os.listdir(tmp_path)  # nothing was started


# Each checked flag's interval, written out here rather than read from ppo_ms.INTERVALS
CHECKED_INTERVALS = {
    "gamma": "(0, 1]",
    "gae_lambda": "[0, 1]",
    "ms_p": "[0, 1]",
    "ms_threshold_factor": "[0, 1)",
    **dict.fromkeys(["ent_coef", "vf_coef", "penalty_coef", "eval_episodes"], "[0, inf)"),
    **dict.fromkeys(
        [
            "total_timesteps",
            "num_envs",
            "num_steps",
            "num_minibatches",
            "update_epochs",
            "ms_dataset_size",
            "torch_threads",
            "video_episodes",
            "learning_rate",
            "clip_coef",
            "max_grad_norm",
            "target_kl",
            "save_every",
        ],
        "(0, inf)",
    ),
}


def test_check_args_at_both_ends_of_every_interval():
    """`[`/`]` accept their end, `(`/`)` refuse it; one step beyond an end is refused, one step inside
    accepted (a step: 1 for an int flag, the next float for a float one)."""
    assert set(CHECKED_INTERVALS) == set(ppo_ms.INTERVALS)
    base = dict(total_timesteps=1, num_steps=1, num_minibatches=1)  # 1 is inside every interval of these
    int_flags = {f.name for f in dataclasses.fields(Args) if f.type is int}
    wrong = []
    for name, interval in CHECKED_INTERVALS.items():

        def step(x, towards, name=name):  # name bound now: this iteration's flag
            if name in int_flags:
                return int(x + math.copysign(1, towards))
            return float(np.nextafter(x, towards))

        low, high = (float(x) for x in interval[1:-1].split(","))
        ends = ((low, interval[0] == "[", math.inf), (high, interval[-1] == "]", -math.inf))
        for end, closed, inward in ((e, c, i) for e, c, i in ends if math.isfinite(e)):
            end = int(end) if name in int_flags else end
            for value, ok in ((end, closed), (step(end, -inward), False), (step(end, inward), True)):
                try:
                    ppo_ms.check_args(Args(**{**base, name: value}))
                    accepted = True
                except ppo_ms.UsageError as e:
                    accepted = False
                    assert f"--{name.replace('_', '-')} must lie in {interval}" in str(e), str(e)
                if accepted != ok:
                    wrong.append(f"--{name} {value!r} {'accepted' if accepted else 'refused'}")
    assert not wrong, wrong


def test_bad_input_through_the_cli_is_one_line_and_nothing_else(tmp_path):
    """What a user sees: the error line alone; gymnasium's v4 warning and MuJoCo's are silenced."""
    for flags in (
        ["--env-id", "CartPole-v1"],
        [
            "--env-id",
            "Hopper-v4",
            "--ppo-best-return",
            str(tmp_path / "no_such_run"),
        ],  # after a v4 env is made
        ["--num-minibatches", "7"],
        ["--eval-noise", "loud"],  # tyro's own message
    ):
        r = run_cli(*flags, "--output-dir", str(tmp_path))
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(lines) == 1 and lines[0].startswith("error:"), (flags, r.stderr)
    assert "num_envs * num_steps (2048)" in run_cli("--num-minibatches", "7").stderr


def test_a_resumed_runs_progress_bar_shows_this_processs_rate_and_eta(capsys):
    """60,000 of 100,000 steps done before; this process does 1,000 in 0.2 s: the bar says about 5,000
    steps/s and about 8 s left (counting the resumed steps would say 300,000/s and nothing left)."""
    bar = ppo_ms.progress_bar(100_000, 60_000, True)
    time.sleep(0.2)
    bar.update(1_000)
    text = bar.format_meter(**bar.format_dict)
    bar.close()
    rate = float(re.search(r"([0-9.]+)step/s", text).group(1))
    minutes, seconds = map(int, re.search(r"<([0-9]+):([0-9]+)", text).groups())
    assert text.startswith(" 61%") and 1_000 < rate < 5_100, text
    assert 7 <= 60 * minutes + seconds <= 40, text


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


def test_saved_agent_acts_identically_and_normaliser_is_frozen(checkpoint):
    agent, ckpt = ppo_ms.load_agent(str(checkpoint))
    fresh = ppo_ms.Agent(11, 3)
    fresh.load_state_dict(ckpt["agent"])
    assert agent.obs_norm.count > 1  # statistics were saved
    states = torch.randn(64, 11) * 3
    with torch.no_grad():
        assert torch.equal(agent.mean_action(states), fresh.mean_action(states))
    before = {k: v.clone() for k, v in agent.obs_norm.state_dict().items()}
    returns, lengths = ppo_ms.evaluate(agent, "Hopper-v4", 5, "mixed", 0)
    assert len(returns) == len(lengths) == 5
    assert all(torch.equal(before[k], v) for k, v in agent.obs_norm.state_dict().items())
    assert ppo_ms.evaluate(agent, "Hopper-v4", 5, "mixed", 0) == (returns, lengths)


def test_eval_only_writes_both_files(tmp_path, capsys, checkpoint):
    ppo_ms.main(
        [
            "--eval-only",
            "--checkpoint",
            str(checkpoint),
            "--eval-episodes",
            "7",
            "--output-dir",
            str(tmp_path),
            "--run-name",
            "evaluated",
        ]
    )
    assert "median" in capsys.readouterr().out
    stats = json.loads((tmp_path / "evaluated" / "eval.json").read_text())
    with open(tmp_path / "evaluated" / "eval.csv") as f:
        rows = list(csv.DictReader(f))
    returns = np.array([float(r["return"]) for r in rows])
    assert stats["episodes"] == len(rows) == 7
    assert stats["env_id"] == "Hopper-v4" and stats["noise"] == "mixed"
    assert stats["mean"] == pytest.approx(returns.mean()) and stats["std"] == pytest.approx(returns.std())
    assert stats["median"] == pytest.approx(np.median(returns))
    assert stats["max"] == returns.max() and stats["min"] == returns.min()
    # beside the checkpoint when --output-dir and --run-name name its folder (the study tooling's choice)
    beside = ["--output-dir", str(tmp_path), "--run-name", "run"]
    ppo_ms.main(
        [
            "--eval-only",
            "--checkpoint",
            str(checkpoint),
            "--eval-episodes",
            "2",
            "--eval-noise",
            "none",
            *beside,
        ]
    )
    clean = json.loads((tmp_path / "run" / "eval_clean.json").read_text())  # the clean test's own files
    assert clean["noise"] == "none" and not (tmp_path / "run" / "eval.json").exists()
    assert (tmp_path / "run" / "eval_clean.csv").read_text().count("\n") == 3
    # stamped with the evaluating code's version and the training code's (the same file here)
    assert clean["code_sha256"] == clean["trained_code_sha256"] == load_ckpt(tmp_path / "run")["code_sha256"]


def test_bad_checkpoints(tmp_path, capsys, checkpoint):
    bad = tmp_path / "corrupt.pt"
    bad.write_bytes(b"not a checkpoint")
    (tmp_path / "empty_run").mkdir()
    for flags, words in (
        (["--checkpoint", str(bad)], "not an agent.pt of ppo_ms.py"),
        (["--checkpoint", str(tmp_path / "empty_run")], "empty_run/agent.pt' does not exist"),
        (["--checkpoint", str(checkpoint), "--env-id", "HalfCheetah-v4"], "sizes"),
    ):
        with pytest.raises(SystemExit) as exit_info:
            ppo_ms.main(["--eval-only", *flags])
        assert exit_info.value.code == 2
        last = capsys.readouterr().err.strip().splitlines()[-1]
        assert last.startswith("error:") and words in last and len(last) < 200, last


def test_a_run_folder_as_checkpoint_means_its_agent_pt(capsys, checkpoint):
    beside = ["--output-dir", str(checkpoint.parent.parent), "--run-name", checkpoint.parent.name]
    ppo_ms.main(["--eval-only", "--checkpoint", str(checkpoint.parent), "--eval-episodes", "1", *beside])
    assert json.loads((checkpoint.parent / "eval.json").read_text())["episodes"] == 1


def test_save_best_writes_at_each_new_maximum_of_the_10_episode_mean(tmp_path, monkeypatch):
    runs, episodes, saved = [], [], []

    class Recorded(RunState):
        def __init__(self, *a):
            super().__init__(*a)
            runs.append(self)

    real_log, real_save = ppo_ms.log_iteration, ppo_ms.save_agent

    def watched_log(*a):
        episodes.append(len(runs[0].returns))  # the episodes ended by the end of this iteration
        real_log(*a)

    def watched_save(path, agent, ms, args):
        saved.append((len(episodes), os.path.basename(path), copy.deepcopy(agent.state_dict())))
        real_save(path, agent, ms, args)

    watched = {"RunState": Recorded, "log_iteration": watched_log, "save_agent": watched_save}
    for name, replacement in watched.items():
        monkeypatch.setattr(ppo_ms, name, replacement)
    ppo_ms.train(tiny_args(tmp_path, ms=False, save_best=True, num_steps=32, total_timesteps=1024))
    returns, best, maxima = runs[0].returns, -math.inf, []
    for iteration, n in enumerate(episodes, 1):  # the mean of the last 10 episodes, computed here
        if n and np.mean(returns[:n][-10:]) > best:
            best = np.mean(returns[:n][-10:])
            maxima.append(iteration)
    best_saves = [(k, state) for k, name, state in saved if name == "agent_best.pt"]
    assert [k for k, _ in best_saves] == maxima and 2 <= len(maxima) < len(episodes) - 2, (maxima, episodes)
    on_disk = load_ckpt(tmp_path / "run", "agent_best.pt")["agent"]  # the agent of the last maximum
    assert all(torch.equal(on_disk[key], value) for key, value in best_saves[-1][1].items())


def test_inverted_pendulum_checkpoint_without_norm_obs_acts_as_the_agent_in_memory(tmp_path, monkeypatch):
    """Action bounds [-3, 3] and --no-norm-obs survive save and load: act() is the trained agent's."""
    made = []

    class Recorded(Agent):
        def __init__(self, *a):
            super().__init__(*a)
            made.append(self)

    monkeypatch.setattr(ppo_ms, "Agent", Recorded)
    ppo_ms.train(tiny_args(tmp_path, env_id="InvertedPendulum-v4", norm_obs=False, ms_threshold=-1e9))
    trained = made[0]
    loaded, ckpt = ppo_ms.load_agent(str(tmp_path / "run" / "agent.pt"))
    assert ckpt["args"]["norm_obs"] is False and not loaded.obs_norm.enabled
    assert trained.obs_norm.count > 100  # statistics were kept, and must stay unused
    assert loaded.low.tolist() == [-3.0] and loaded.high.tolist() == [3.0]
    states = np.random.default_rng(0).normal(size=(200, 4)) * np.array([0.2, 0.2, 1.0, 1.0]) * 5
    np.testing.assert_array_equal(loaded.act(states), trained.act(states))
    with torch.no_grad():  # the bounds at work: a mean action 0.6 is the env's 1.8
        loaded.actor_mean[-2].weight.zero_()
        loaded.actor_mean[-2].bias.fill_(math.atanh(0.6))
    np.testing.assert_allclose(loaded.act(states), 1.8, rtol=1e-6)


class ResetRecorder(gym.Wrapper):
    """Keeps the seed of every reset."""

    def __init__(self, env, seeds):
        super().__init__(env)
        self.seeds = seeds

    def reset(self, **kw):
        self.seeds.append(kw.get("seed"))
        return self.env.reset(**kw)


def test_noisy_test_episode_k_starts_from_reset_eval_seed_plus_k(tmp_path, monkeypatch):
    seeds, make = [], gym.make
    monkeypatch.setattr(ppo_ms.gym, "make", lambda *a, **k: ResetRecorder(make(*a, **k), seeds))
    args = Args(eval_episodes=4, eval_seed=77)
    stats = ppo_ms.run_evaluation(Agent(11, 3), args, "Hopper-v4", str(tmp_path))
    assert seeds == [77, 78, 79, 80] and stats["episodes"] == 4


def test_sigint_keeps_checkpoint_and_logs(tmp_path):
    flags = [
        "--total-timesteps",
        "2000000",
        "--output-dir",
        str(tmp_path),
        "--run-name",
        "stopped",
        "--ms-threshold",
        "-1e9",
        "--num-steps",
        "256",
        "--no-progress",
    ]
    # SIGINT as a terminal sends it: a shell that starts pytest in the background (`pytest &`) makes it
    # ignored, the child inherits that, and Python then never turns it into KeyboardInterrupt
    proc = subprocess.Popen(
        [sys.executable, os.path.join(HERE, "ppo_ms.py"), *flags],
        cwd=HERE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    progress = tmp_path / "stopped" / "progress.csv"
    deadline = time.time() + 900  # a hang guard only: the signal waits for the rows, however slow the machine

    def progress_rows():
        return len(progress.read_text().splitlines()) - 1 if progress.exists() else 0

    try:  # a failed test must not leave a 2M-step training behind
        while progress_rows() < 2 and proc.poll() is None and time.time() < deadline:
            time.sleep(0.2)
        assert proc.poll() is None and progress_rows() >= 2, "the run ended or wrote no two progress rows"
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=600)
    finally:
        proc.kill()
    assert proc.returncode == 130, err
    lines = err.splitlines()  # answered at once, once: before the run's last line
    answer = "stopping after this iteration, its records saved; Ctrl-C again stops now"
    assert lines.count(answer) == 1 and lines.index(answer) < len(lines) - 1, err
    assert lines[0] == answer, err  # no bar (--no-progress): no blank line before it
    assert lines[-1].startswith("interrupted: agent.pt, summary.json in ") and "--resume" in lines[-1], err
    summary = json.loads((tmp_path / "stopped" / "summary.json").read_text())
    assert summary["interrupted"] is True and 0 < summary["global_step"] < 2_000_000
    agent, _ = ppo_ms.load_agent(str(tmp_path / "stopped" / "agent.pt"))
    rows = load_progress(tmp_path / "stopped")
    assert len(rows) >= 2 and int(rows[-1]["global_step"]) == summary["global_step"] == summary["resume_step"]
    assert_folder_agrees(tmp_path / "stopped")
    assert not any(name.endswith(".tmp") for name in os.listdir(tmp_path / "stopped"))


def test_an_exception_in_training_gives_sigterm_its_handler_back(tmp_path, monkeypatch):
    """While train() runs, SIGTERM and SIGINT go to its own handler (stop after this iteration); any
    exception gives the caller's handlers back."""
    inside = []

    def broken_update(*a):
        inside.append((signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)))
        raise RuntimeError("a bug inside the loop")

    def own(signum, frame):
        pass

    monkeypatch.setattr(ppo_ms, "update", broken_update)
    previous = signal.signal(signal.SIGTERM, own)
    previous_int = signal.getsignal(signal.SIGINT)
    try:
        with pytest.raises(RuntimeError, match="inside the loop"):
            ppo_ms.train(tiny_args(tmp_path, ms=False))
        ((term_handler, int_handler),) = inside
        assert term_handler is int_handler and term_handler.__name__ == "request_stop"
        assert signal.getsignal(signal.SIGTERM) is own and signal.getsignal(signal.SIGINT) is previous_int
    finally:
        signal.signal(signal.SIGTERM, previous)


# A stop in the middle of a record's write: its atomic_save's write (torch.save or Path.write_text) sends the
# signal to the process once the .tmp is written; then the file's name, the exit code and what stays
SIGNAL_IN_A_WRITE = """
import os, pathlib, signal, sys, torch
sys.path.insert(0, {here!r})
import ppo_ms
targets, sig = {target!r}.split(), getattr(signal, {sig!r})
real_save, real_write = torch.save, pathlib.Path.write_text
def signalled(path):
    if any(str(path).endswith(target + ".tmp") for target in targets):
        os.kill(os.getpid(), sig)
def save(obj, path, *a, **kw):
    real_save(obj, path, *a, **kw)
    signalled(path)
def write_text(self, *a, **kw):
    real_write(self, *a, **kw)
    signalled(self)
torch.save, pathlib.Path.write_text = save, write_text
ppo_ms.main(sys.argv[1:])
"""


@pytest.mark.parametrize(
    "target, sig, code",
    [
        ("summary.json", "SIGINT", 130),  # the first one, before the loop: Python's own Ctrl-C
        ("resume.pt", "SIGINT", 130),  # in the loop: train's handler, a first Ctrl-C
        ("resume.pt agent.pt", "SIGINT", 130),  # the stop's, then a second in the final agent.pt's: it waits
        ("agent.pt", "SIGINT", 0),  # the final records: the run is complete, its test skipped
        ("agent.pt", "SIGTERM", 0),
        ("eval.json", "SIGTERM", 143),  # the test: main's SIGTERM exit
        ("eval.json", "SIGINT", 130),
    ],
)
def test_a_stop_in_the_middle_of_a_write_leaves_no_tmp(tmp_path, target, sig, code):
    flags = ["--output-dir", str(tmp_path), "--run-name", "run", "--total-timesteps", "512", "--num-steps"]
    flags += ["128", "--num-minibatches", "4", "--update-epochs", "1", "--no-ms", "--no-progress"]
    flags += ["--eval-episodes", "1", "--save-every", "2"]
    script = SIGNAL_IN_A_WRITE.format(here=HERE, target=target, sig=sig)
    r = subprocess.run(
        [sys.executable, "-c", script, *flags],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=HERE,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    assert r.returncode == code, r.stderr
    assert "Traceback" not in r.stderr and sorted(os.listdir(tmp_path / "run")) == sorted(
        n for n in os.listdir(tmp_path / "run") if not n.endswith(".tmp")
    )
    if target == "summary.json":  # stopped in its first record, before any training: that record not made
        assert not (tmp_path / "run" / "summary.json").exists()
        return
    assert (tmp_path / "run" / "agent.pt").is_file() and not (tmp_path / "run" / "eval.json").exists()
    stopped = target.startswith("resume.pt")  # in the loop: the run stopped; else complete, its test skipped
    assert json.loads((tmp_path / "run" / "summary.json").read_text())["interrupted"] == stopped


@pytest.mark.parametrize("how", ["resume", "overwrite", "eval-only overwrite"])
def test_a_tmp_that_a_kill_9_left_is_removed_by_the_next_resume_or_overwrite(tmp_path, monkeypatch, how):
    """A kill -9 in atomic_save leaves a half-written .tmp beside its record: the next --resume of the run,
    or --overwrite of its folder (a training's, a test's), removes it, also one of a record it does not write
    again (agent_best.pt without --save-best, the clean test's)."""
    folder = ["--output-dir", str(tmp_path), "--run-name", "run"]
    if how == "eval-only overwrite":
        ppo_ms.train(tiny_args(tmp_path, ms=False, run_name="trained"))
        again = ["--eval-only", "--checkpoint", str(tmp_path / "trained"), "--eval-episodes", "1", *folder]
        ppo_ms.main(again)
        left, again = ["eval.json.tmp", "eval_clean.json.tmp"], [*again, "--overwrite"]
    else:
        interrupted_run(tmp_path, monkeypatch)  # tmp_path/run: resume.pt after iteration 3
        left = ["summary.json.tmp", "resume.pt.tmp", "agent.pt.tmp", "agent_best.pt.tmp"]
        again = ["--resume", str(tmp_path / "run"), "--no-progress"]
        if how == "overwrite":
            again = [*folder, "--overwrite", "--no-ms", "--no-progress", "--eval-episodes", "0"]
            again += ["--total-timesteps", "128", "--num-steps", "64", "--num-minibatches", "4"]
    for name in left:
        (tmp_path / "run" / name).write_bytes(b"half")
    ppo_ms.main(again)
    assert not [name for name in os.listdir(tmp_path / "run") if name.endswith(".tmp")]


# ----------------------------------------------------------------------------- Alg. 1 in the trainer's phases
def constant_net(obs_dim, act_dim, value):
    """An MS whose mean action is `value` in every state (the Linear-Tanh stack numpy_policy mirrors)."""
    net = make_mlp(obs_dim, act_dim, 0.01, True)
    with torch.no_grad():
        net[-2].weight.zero_()
        net[-2].bias.fill_(math.atanh(value))
    return net


def phase_setup(env_id="Hopper-v4", num_envs=2, seed=0, ms_value=None, max_episode_steps=None, **kw):
    """What train() hands its phases: envs, a fresh agent (normaliser with some statistics), MS, args."""
    args = Args(env_id=env_id, num_envs=num_envs, **{"num_steps": 256, "num_minibatches": 4, **kw})
    torch.manual_seed(seed)
    obs_dim, act_dim, low, high = ppo_ms.spaces_of(env_id)
    make = {"max_episode_steps": max_episode_steps} if max_episode_steps else {}
    envs, obs = ppo_ms.make_envs(env_id, num_envs, seed, **make)
    agent = Agent(obs_dim, act_dim, True, low, high)
    agent.obs_norm.update(torch.as_tensor(obs, dtype=torch.float32).repeat(2, 1) * 1.5)
    ms = None if ms_value is None else constant_net(obs_dim, act_dim, ms_value)
    run = RunState(obs, np.zeros(num_envs), np.zeros(num_envs, dtype=int), args.ms_threshold)
    return envs, agent, ms, run, args


def test_eq_4_2_who_acts(tmp_path):
    """About 1 - p of the actions come from MS, centred on MS's mean; the rest on the actor's."""
    envs, agent, ms, run, args = phase_setup(ms_value=0.5, ms_p=0.7)
    std = 0.01
    r = collect_rollout(envs, agent, ms, None, None, run, std, args, torch.Generator().manual_seed(3))
    with torch.no_grad():
        agent_mean = agent.mean_action(torch.from_numpy(r.obs)).numpy()
    ms_drawn = ~r.use_agent
    n, k = ms_drawn.size, ms_drawn.sum()
    assert abs(k - n * 0.3) <= 4.5 * math.sqrt(n * 0.3 * 0.7)  # binomial(n, 1 - p)
    np.testing.assert_allclose(r.actions[ms_drawn], 0.5, atol=5 * std)
    np.testing.assert_allclose(r.actions[~ms_drawn], agent_mean[~ms_drawn], atol=5 * std)
    assert np.abs(agent_mean[~ms_drawn] - 0.5).min() > 0.2  # the two means are far apart
    # the executed actions are these, clipped to the bounds: the next state follows from them
    env = gym.make("Hopper-v4").unwrapped
    env.reset(seed=0)
    s0 = r.obs[0, 0].astype(np.float64)
    env.set_state(np.concatenate([[0.0], s0[:5]]), s0[5:])
    np.testing.assert_allclose(env.step(np.clip(r.actions[0, 0], -1, 1))[0], r.obs[1, 0], atol=5e-3)


@pytest.mark.parametrize("mode", ["mixture", "selected", "inactive"])
def test_eq_4_3_denominator_is_the_behaviour_density(mode):
    envs, agent, ms, run, args = phase_setup(ms_value=0.3, ms_p=0.8, behavior_logprob=mode)
    ms = None if mode == "inactive" else ms
    std = 0.2
    r = collect_rollout(envs, agent, ms, None, None, run, std, args, torch.Generator().manual_seed(1))
    b = prepare_batch(agent, ms, r, std, log_of(std), args)
    a = r.actions.reshape(-1, agent.act_dim).astype(np.float64)
    obs = torch.from_numpy(r.obs.reshape(-1, agent.obs_dim))
    with torch.no_grad():  # recomputed from the stored rollout, in float64 numpy
        mu_agent = agent.mean_action(obs).double().numpy()

    def log_n(mu):
        return (-0.5 * ((a - mu) / std) ** 2 - math.log(std * math.sqrt(2 * math.pi))).sum(-1)

    use_agent = r.use_agent.reshape(-1)
    if mode == "inactive":
        expected, drawer_mean = log_n(mu_agent), mu_agent
    else:
        mu_ms = np.full_like(mu_agent, 0.3)
        if mode == "mixture":
            expected = np.logaddexp(math.log(0.8) + log_n(mu_agent), math.log(0.2) + log_n(mu_ms))
        else:
            expected = np.where(use_agent, log_n(mu_agent), log_n(mu_ms))
        drawer_mean = np.where(use_agent[:, None], mu_agent, mu_ms)
        assert (~use_agent).sum() > 20
    np.testing.assert_allclose(b["behavior_lp"].numpy(), expected, rtol=1e-4, atol=1e-3)
    np.testing.assert_allclose(b["behavior_mean"].numpy(), drawer_mean, atol=1e-5)
    np.testing.assert_array_equal(b["ms_drawn"].numpy(), ~use_agent)


def test_eq_4_4_clipped_surrogate_values_and_gradient():
    ratio = torch.tensor([0.5, 0.9, 1.1, 1.5, 0.5, 0.9, 1.1, 1.5], dtype=torch.float64)
    advantages = torch.tensor([1.0, 1.0, 1.0, 1.0, -1.0, -1.0, -1.0, -1.0], dtype=torch.float64)
    behavior_lp = torch.full((8,), -2.0, dtype=torch.float64)
    logprob = (behavior_lp + ratio.log()).requires_grad_()
    loss, log_ratio = clipped_policy_loss(logprob, behavior_lp, advantages, 0.2)
    # min(r A, clip(r, 0.8, 1.2) A) by hand: A > 0 takes the smaller, A < 0 the more negative
    surrogate = [0.5, 0.9, 1.1, 1.2, -0.8, -0.9, -1.1, -1.5]
    assert loss.item() == pytest.approx(-sum(surrogate) / 8)
    torch.testing.assert_close(log_ratio.exp(), ratio)
    loss.backward()
    # d loss / d logprob = -r A / n where the unclipped term is the min, 0 where the clip binds
    expected_grad = torch.tensor([-0.5, -0.9, -1.1, 0.0, 0.0, 0.9, 1.1, 1.5], dtype=torch.float64) / 8
    torch.testing.assert_close(logprob.grad, expected_grad)


def test_eq_4_1_ms_learns_the_stored_actions():
    """Over updates, MS's MSE on Dataset_MS falls and its mean moves towards the stored actions."""
    envs, agent, ms, run, args = phase_setup(learning_rate=3e-3, update_epochs=10, num_minibatches=8)
    ms = make_mlp(agent.obs_dim, agent.act_dim, 0.01, True, generator=torch.Generator().manual_seed(5))
    ms_rng = torch.Generator().manual_seed(6)
    r = collect_rollout(envs, agent, None, None, None, run, 0.3, args, ms_rng)
    states = r.obs.reshape(-1, agent.obs_dim)
    above = states[:, :1] > np.median(states[:, 0])
    targets = np.where(above, 0.5, -0.5) * np.ones(agent.act_dim)  # zero mean
    data = MSDataset(10_000, 1)
    for state, target in zip(states, targets.astype(np.float32)):  # one env, one long episode
        data.record(state[None], target[None])
    data.end_episode(0, 1.0, 0.0)
    assert len(data) == len(states)
    optimizer = torch.optim.Adam(list(agent.parameters()) + list(ms.parameters()), lr=3e-3, eps=1e-5)
    ms_states, ms_actions = data.tensors()

    def mse():
        return ((ms(agent.obs_norm(ms_states)) - ms_actions) ** 2).mean().item()

    before = mse()
    for _ in range(4):
        b = prepare_batch(agent, None, r, 0.3, math.log(0.3), args)
        stats = update(agent, ms, optimizer, b, data, args, ms_rng)
    assert stats["ms_trained"] and stats["ms_loss"] != ""
    assert mse() < 0.4 * before, (before, mse())


def test_dataset_ms_holds_executed_actions_with_their_states():
    envs, agent, _, run, args = phase_setup(num_envs=1, num_steps=512, ms_threshold=-1e9)
    data = MSDataset(10_000, 1)
    r = collect_rollout(envs, agent, None, data, None, run, 1.5, args, torch.Generator())
    assert len(data.episodes) >= 2
    assert np.abs(r.actions).max() > 1.5  # std 1.5: many actions beyond the bounds
    states, actions = (x.numpy() for x in data.tensors())
    n = len(states)  # the stored episodes are the rollout's first n steps, in order
    np.testing.assert_array_equal(states, r.obs[:n, 0])
    np.testing.assert_array_equal(actions, np.clip(r.actions[:n, 0], -1.0, 1.0))
    assert r.dones[n - 1, 0] and not r.dones[: n - 1, 0].all()


# ----------------------------------------------------------------------------- learning: what update() does
@pytest.fixture(scope="module")
def learning_rollout():
    """One Hopper rollout of a fresh agent at std 0.5; each learning test updates its own copy."""
    envs, agent, _, run, args = phase_setup(num_steps=256)
    r = collect_rollout(envs, agent, None, None, None, run, 0.5, args, torch.Generator())
    return agent, r, args


class RecordingAdam(torch.optim.Adam):
    """Adam that records, before each step, the gradient norm of each part (a list of parameters) it holds."""

    def __init__(self, *parts, lr):
        self.parts, self.grad_norms = [list(part) for part in parts], []
        super().__init__([p for part in self.parts for p in part], lr=lr, eps=1e-5)

    def step(self, closure=None):
        self.grad_norms.append(
            [
                torch.linalg.vector_norm(torch.stack([p.grad.norm() for p in part])).item()
                for part in self.parts
            ]
        )
        return super().step(closure)


def one_update(learning_rollout, edit=lambda b: None, **kw):
    """(agent, batch, stats, optimizer) after one update() of a copy of the agent on the fixed batch,
    edited by edit(batch) first; kw changes the Args."""
    agent, r, args = learning_rollout
    agent, args = copy.deepcopy(agent), dataclasses.replace(args, **kw)
    b = prepare_batch(agent, None, r, 0.5, math.log(0.5), args)
    edit(b)
    optimizer = RecordingAdam(agent.parameters(), lr=args.learning_rate)
    torch.manual_seed(0)  # the minibatches' order
    stats = update(agent, None, optimizer, b, None, args, None)
    return agent, b, stats, optimizer


def test_one_update_lowers_both_losses_and_moves_the_log_probs_with_the_advantages(learning_rollout):
    """Advantage +1 where an action's first dimension lies above the actor's mean, -1 below: the update
    must raise the log-prob of the first group, lower the other's, lower the clipped surrogate (Eq. 4.4)
    and the value loss (Eq. 3.5) on this batch."""
    agent0, _, _ = learning_rollout

    def edit(b):
        with torch.no_grad():
            above = b["actions"][:, 0] > agent0.actor_mean(b["nobs"])[:, 0]
        b["advantages"] = torch.where(above, 1.0, -1.0)

    agent, b, _, _ = one_update(learning_rollout, edit)
    advantages = (b["advantages"] - b["advantages"].mean()) / b["advantages"].std()

    def losses(net):
        with torch.no_grad():
            logprob = gaussian_logprob(b["actions"], net.actor_mean(b["nobs"]), 0.5, math.log(0.5))
            pg_loss, _ = clipped_policy_loss(logprob, b["behavior_lp"], advantages, 0.2)
            v_loss = ppo_ms.value_loss(net.critic(b["nobs"]).view(-1), b["values"], b["returns"], 0.2, False)
        return logprob, pg_loss.item(), v_loss.item()

    logprob_before, pg_before, v_before = losses(agent0)
    logprob_after, pg_after, v_after = losses(agent)
    assert pg_before == pytest.approx(0.0, abs=1e-4)  # ratio 1 on the batch it was drawn from
    assert pg_after < pg_before - 0.05 and v_after < 0.97 * v_before, (pg_after, v_before, v_after)
    moved, positive = logprob_after - logprob_before, b["advantages"] > 0
    assert moved[positive].mean() > 0.05 and moved[~positive].mean() < -0.05
    assert (moved[positive] > 0).float().mean() > 0.7 and (moved[~positive] < 0).float().mean() > 0.7


def test_the_critic_learns_the_returns_not_the_advantages(learning_rollout):
    """Returns 1 above the old values and advantages 1 below them: the values must rise."""

    def edit(b):
        b["returns"], b["advantages"] = b["values"] + 1.0, b["values"] - 1.0

    agent0 = learning_rollout[0]
    agent, b, _, _ = one_update(learning_rollout, edit)
    with torch.no_grad():
        moved = agent.critic(b["nobs"]).view(-1) - agent0.critic(b["nobs"]).view(-1)
    assert moved.mean() > 0.2 and (moved > 0).all(), (moved.mean(), moved.min())


def test_target_kl_stops_the_epochs():
    """update_epochs 5 x 4 minibatches: a target_kl below the first epoch's KL stops after it."""
    envs, agent, _, run, args = phase_setup(num_steps=256, update_epochs=5)
    r = collect_rollout(envs, agent, None, None, None, run, 0.5, args, torch.Generator())
    for target_kl, steps in ((None, 20), (1e9, 20), (1e-12, 4)):
        _, _, stats, optimizer = one_update((agent, r, args), target_kl=target_kl)
        assert len(optimizer.grad_norms) == steps, target_kl
        assert stats["approx_kl"] > 1e-12
        if target_kl == 1e-12:
            assert stats["approx_kl"] > target_kl


def test_penalty_coef_pulls_the_actor_towards_the_behaviour_actions():
    """Eq. 4.5 in the loss: 70% of the actions drawn by an MS far from the actor (mean 0.5); the actor's
    mean ends nearer the batch's actions with --penalty-coef 2 than with 0."""
    envs, agent, ms, run, args = phase_setup(num_steps=256, ms_value=0.5, ms_p=0.3)
    std = 0.1
    r = collect_rollout(envs, agent, ms, None, None, run, std, args, torch.Generator().manual_seed(1))
    distance = {}
    for coef in (0.0, 2.0):
        net, coef_args = copy.deepcopy(agent), dataclasses.replace(args, penalty_coef=coef)
        b = prepare_batch(net, ms, r, std, log_of(std), coef_args)
        torch.manual_seed(0)
        optimizer = torch.optim.Adam(net.parameters(), lr=args.learning_rate, eps=1e-5)
        distance[coef] = update(net, None, optimizer, b, None, coef_args, None)["penalty"]
    assert distance[2.0] < 0.95 * distance[0.0], distance


def test_gradient_clipping_bounds_every_step_of_agent_and_ms(learning_rollout):
    """With max_grad_norm 1e-3 every optimizer step gets gradients of norm 1e-3 at most, agent and MS
    apart, and the clip binds (the raw norms are far larger)."""
    agent, r, args = learning_rollout
    agent, args = copy.deepcopy(agent), dataclasses.replace(args, max_grad_norm=1e-3, update_epochs=2)
    ms = make_mlp(agent.obs_dim, agent.act_dim, 0.01, True, generator=torch.Generator().manual_seed(5))
    data = MSDataset(1000, 1)
    for state in r.obs[:100, 0]:
        data.record(state[None], np.full((1, agent.act_dim), 0.5, np.float32))
    data.end_episode(0, 1.0, 0.0)
    optimizer = RecordingAdam(agent.parameters(), ms.parameters(), lr=args.learning_rate)
    b = prepare_batch(agent, None, r, 0.5, math.log(0.5), args)
    assert update(agent, ms, optimizer, b, data, args, torch.Generator().manual_seed(1))["ms_trained"]
    norms = np.array(optimizer.grad_norms)
    assert norms.shape == (8, 2) and np.all(norms <= 1e-3 * (1 + 1e-5)) and np.all(norms > 0.99e-3), norms


def test_norm_adv_normalises_each_minibatch_of_advantages(learning_rollout):
    """With --norm-adv the update cannot tell advantages A from 3 A + 5; without, it can."""
    for norm_adv in (True, False):
        actors = []
        for scale, shift in ((1.0, 0.0), (3.0, 5.0)):

            def edit(b, scale=scale, shift=shift):  # this iteration's values, bound now
                b["advantages"] = scale * (b["advantages"] - b["advantages"].mean()) + shift

            agent, _, _, _ = one_update(learning_rollout, edit, norm_adv=norm_adv)
            actors.append(torch.cat([p.detach().flatten() for p in agent.actor_mean.parameters()]))
        gap = (actors[0] - actors[1]).abs().max().item()
        assert gap < 1e-6 if norm_adv else gap > 1e-3, (norm_adv, gap)


@pytest.mark.parametrize("anneal", [True, False])
def test_learning_rate_anneals_linearly_or_stays(tmp_path, monkeypatch, anneal):
    """The optimizer's rate at iteration k of n is lr * (1 - (k - 1) / n), or lr with --no-anneal-lr; and
    progress.csv logs it."""
    used, real_update = [], ppo_ms.update

    def watched_update(agent, ms, optimizer, *a):
        used.append([group["lr"] for group in optimizer.param_groups])
        return real_update(agent, ms, optimizer, *a)

    monkeypatch.setattr(ppo_ms, "update", watched_update)
    ppo_ms.train(tiny_args(tmp_path, ms_threshold=-1e9, learning_rate=1e-3, anneal_lr=anneal))
    n = 512 // 128
    expected = [1e-3 * (1 - (k - 1) / n) if anneal else 1e-3 for k in range(1, n + 1)]
    assert [set(lrs) for lrs in used] == [{lr} for lr in expected]
    assert [float(row["learning_rate"]) for row in load_progress(tmp_path / "run")] == expected


class RewardRecorder(gym.Wrapper):
    """Keeps every raw reward the env pays, in order."""

    def __init__(self, env):
        super().__init__(env)
        self.rewards = []

    def step(self, action):
        obs, reward, *rest = self.env.step(action)
        self.rewards.append(float(reward))
        return obs, reward, *rest


@pytest.fixture(scope="module")
def pendulum_rollout():
    """InvertedPendulum with a 7-step time limit: episodes end both by falling and by the limit."""
    envs, agent, _, run, args = phase_setup(
        "InvertedPendulum-v4", num_envs=3, max_episode_steps=7, num_steps=96
    )
    envs = [RewardRecorder(env) for env in envs]
    scaler = ppo_ms.RewardScaler(3, args.gamma)
    r = collect_rollout(envs, agent, None, None, scaler, run, 0.8, args, torch.Generator())
    truncated = r.dones & ~r.terminations
    assert r.terminations.sum() >= 3 and truncated.sum() >= 3
    raw_rewards = np.array([env.rewards for env in envs]).T  # [T, N], as the rollout's
    return agent, r, args, scaler, raw_rewards


def test_bootstrap_termination_zero_truncation_final_value(pendulum_rollout):
    agent, r, args, _, _ = pendulum_rollout
    b = prepare_batch(agent, None, r, 0.8, math.log(0.8), args)

    def value(o):
        return agent.critic(agent.obs_norm(torch.as_tensor(np.asarray(o), dtype=torch.float32))).item()

    adv, ret = b["advantages"].numpy().reshape(r.rewards.shape), b["returns"].numpy().reshape(r.rewards.shape)
    T, N = r.rewards.shape
    with torch.no_grad():
        values = np.array([[value(r.obs[t, i]) for i in range(N)] for t in range(T)])
        assert set(r.truncated_final) == set(zip(*np.nonzero(r.dones & ~r.terminations)))
        for t, i in zip(*np.nonzero(r.dones)):  # a done step's advantage is its TD error alone
            bootstrap = 0.0 if r.terminations[t, i] else value(r.truncated_final[(t, i)])
            assert bootstrap != 0.0 or r.terminations[t, i]
            td_error = r.rewards[t, i] + args.gamma * bootstrap - values[t, i]
            assert adv[t, i] == pytest.approx(td_error, abs=1e-4)
        # value targets against a direct computation: GAE written out episode by episode
        last = [value(o) for o in r.last_obs]
        for i in range(N):
            for t in range(T):
                total, discount = 0.0, 1.0
                for k in range(t, T):
                    if r.terminations[k, i]:
                        nxt = 0.0
                    elif r.dones[k, i]:
                        nxt = value(r.truncated_final[(k, i)])
                    else:
                        nxt = values[k + 1, i] if k + 1 < T else last[i]
                    total += discount * (r.rewards[k, i] + args.gamma * nxt - values[k, i])
                    if r.dones[k, i]:
                        break
                    discount *= args.gamma * args.gae_lambda
                assert ret[t, i] == pytest.approx(total + values[t, i], abs=1e-4)


def test_reward_scaling_restarts_at_every_episode_end(pendulum_rollout):
    _, r, args, scaler, raw = pendulum_rollout
    assert raw.shape == r.rewards.shape and np.all(raw == 1.0)  # InvertedPendulum pays 1 per step
    ret = np.zeros(r.rewards.shape[1])
    for done in r.dones:
        ret = ret * args.gamma + 1.0
        ret[done] = 0.0
    np.testing.assert_allclose(scaler.ret, ret)


def test_each_scaled_reward_is_the_reward_over_the_running_std_of_the_returns(pendulum_rollout):
    """Detail 10, recomputed with numpy: reward / sqrt(var of every discounted return so far + 1e-8),
    clipped to +-10, the return restarting after each episode end."""
    _, r, args, _, raw = pendulum_rollout
    # RewardScaler starts from a prior of count 1e-4, mean 0 and variance 1: two pseudo-returns -1 and 1
    seen, weights, ret = [np.array([-1.0, 1.0])], [np.full(2, 0.5e-4)], np.zeros(raw.shape[1])
    expected = np.zeros_like(raw)
    for t in range(len(raw)):
        ret = ret * args.gamma + raw[t]
        seen.append(ret)
        weights.append(np.ones(len(ret)))
        x, w = np.concatenate(seen), np.concatenate(weights)
        var = np.average((x - np.average(x, weights=w)) ** 2, weights=w)
        expected[t] = np.clip(raw[t] / np.sqrt(var + 1e-8), -10.0, 10.0)
        ret = np.where(r.dones[t], 0.0, ret)
    np.testing.assert_allclose(r.rewards, expected, rtol=1e-9)
    assert (expected == 10.0).any() and (expected < 1.0).any()  # the clip binds early; later it does not


def test_obs_normaliser_updates_once_per_iteration_after_the_update(tmp_path, monkeypatch):
    seen, calls = [], []
    real_update, real_norm_update = ppo_ms.update, ppo_ms.ObsNormalizer.update

    def watched_update(agent, *a):
        count = agent.obs_norm.count.item()
        stats = real_update(agent, *a)
        seen.append((count, agent.obs_norm.count.item()))
        return stats

    def watched_norm_update(self, raw_obs):
        calls.append(raw_obs.clone())
        real_norm_update(self, raw_obs)

    monkeypatch.setattr(ppo_ms, "update", watched_update)
    monkeypatch.setattr(ppo_ms.ObsNormalizer, "update", watched_norm_update)
    ppo_ms.train(tiny_args(tmp_path, ms_threshold=-1e9))
    batch = 2 * 64
    assert len(calls) == len(seen) == 4 and all(len(c) == batch for c in calls)
    for k, (before, after) in enumerate(seen):  # the update saw the statistics of the rollouts before it
        assert before == after == pytest.approx(1e-4 + k * batch)
    run_dir = tmp_path / "run"
    agent, _ = ppo_ms.load_agent(str(run_dir / "agent.pt"))
    rows = load_progress(run_dir)
    assert agent.obs_norm.count.item() == pytest.approx(1e-4 + 4 * batch) and len(rows) == 4


def test_std_schedule_runs_on_env_steps_in_a_run(tmp_path):
    ppo_ms.train(tiny_args(tmp_path, total_timesteps=1024, std_decay_freq=300, std_decay_rate=0.1))
    rows = load_progress(tmp_path / "run")
    # iterations start at env steps 0, 128, ..., 896: floor(step / 300) = 0 0 0 1 1 2 2 2
    assert [float(r["std"]) for r in rows] == [0.6, 0.6, 0.6, 0.5, 0.5, 0.4, 0.4, 0.4]


def test_dynamic_threshold_drops_what_falls_below(tmp_path, monkeypatch):
    made, ended = [], []

    class Recorded(MSDataset):
        def __init__(self, *a):
            super().__init__(*a)
            made.append(self)

        def end_episode(self, env_index, episode_return, threshold):
            ended.append((float(episode_return), threshold))
            super().end_episode(env_index, episode_return, threshold)

    monkeypatch.setattr(ppo_ms, "MSDataset", Recorded)
    s = ppo_ms.train(
        tiny_args(tmp_path, ms_threshold_mode="dynamic", ms_threshold_factor=0.8, total_timesteps=1024)
    )
    final = threshold_ms(s["best_return"], 0.8)
    assert s["ms_threshold"] == pytest.approx(final)
    best = -math.inf
    for ret, threshold in ended:  # each episode met Eq. 5.1 on the best return up to and including it
        best = max(best, ret)
        assert threshold == pytest.approx(threshold_ms(best, 0.8))
    kept = sorted(e[0] for e in made[0].episodes)
    assert kept == sorted(ret for ret, _ in ended if ret >= final)  # the whole dataset is above the last one
    assert any(threshold <= ret < final for ret, threshold in ended)  # some were stored, then dropped


def test_table_4_counts_clipped_samples_by_drawing_policy():
    envs, agent, ms, run, args = phase_setup(
        ms_value=0.9, ms_p=0.7, behavior_logprob="selected", update_epochs=1
    )
    std = 0.05
    r = collect_rollout(envs, agent, ms, None, None, run, std, args, torch.Generator().manual_seed(2))
    b = prepare_batch(agent, ms, r, std, log_of(std), args)
    optimizer = torch.optim.Adam(agent.parameters(), lr=1e-5, eps=1e-5)
    stats = update(agent, None, optimizer, b, None, args, None)
    n_ms = int((~r.use_agent).sum())
    assert n_ms > 50 and stats["clipped_ms"] == n_ms  # far from the actor: every MS-drawn ratio is ~0
    assert stats["clipped_agent"] < 0.05 * (r.use_agent.sum())
    assert stats["ms_clip_share"] == pytest.approx(n_ms / (n_ms + stats["clipped_agent"]))
    log_ratio = torch.tensor([0.0, 0.5, -0.5, 0.1, 0.3])
    ms_drawn = torch.tensor([False, False, True, True, True])
    kl, counts = ratio_stats(log_ratio, ms_drawn, 0.2)
    assert counts.tolist() == [1, 2]


def test_approx_kl_is_finite_where_the_ratio_underflows():
    # std 0.01 and a 0.1 gap between the means: the ratio of an MS-drawn action is exp(-50) or less
    a, agent_mean, ms_mean = torch.zeros(1, 1), torch.full((1, 1), 0.1), torch.zeros(1, 1)
    log_ratio = gaussian_logprob(a, agent_mean, 0.01, math.log(0.01)) - gaussian_logprob(
        a, ms_mean, 0.01, math.log(0.01)
    )
    log_ratio = torch.cat([log_ratio * 20, torch.zeros(1)])  # and one far beyond float32's range
    kl, _ = ratio_stats(log_ratio, torch.tensor([True, False]), 0.2)
    assert math.isfinite(kl.item()) and kl.item() == pytest.approx((-1 - log_ratio[0].item()) / 2)


def test_eq_4_5_penalty_on_a_constructed_batch():
    actor_mean = torch.tensor([[0.0, 0.0], [1.0, 1.0]])
    actions = torch.tensor([[1.0, 0.0], [1.0, 3.0]])
    behavior_mean = torch.tensor([[0.5, 0.0], [1.0, 2.0]])
    l_e, gap = penalty(actor_mean, actions), penalty(actor_mean, behavior_mean)
    assert l_e.item() == pytest.approx((1 + 0 + 0 + 4) / 4)
    assert gap.item() == pytest.approx((0.25 + 0 + 0 + 1) / 4)


def test_penalty_columns_in_progress(trained_run):
    rows = load_progress(trained_run)
    for row in rows:  # L^E holds std^2 per dimension plus the gap; the gap is std-free
        assert float(row["penalty"]) > 0.5 * float(row["std"]) ** 2 > float(row["penalty_mean_gap"]) >= 0


# ----------------------------------------------------------------------------- Sec. 7: who acts in the test
class RecordingEnv(gym.Wrapper):
    steps = []

    def step(self, action):
        RecordingEnv.steps.append((self.env.unwrapped._get_obs().copy(), np.array(action)))
        return self.env.step(action)


@pytest.mark.parametrize("noise", ["none", "add", "mul"])
def test_sec_7_the_test_acts_with_the_agents_mean_action(monkeypatch, noise, checkpoint):
    agent, ckpt = ppo_ms.load_agent(str(checkpoint))
    assert "ms" in ckpt  # MS was saved, and the test does not use it
    make = gym.make
    monkeypatch.setattr(ppo_ms.gym, "make", lambda *a, **k: RecordingEnv(make(*a, **k)))
    RecordingEnv.steps = []
    perturbed = []
    real_perturb = ppo_ms.perturb_state
    monkeypatch.setattr(
        ppo_ms, "perturb_state", lambda s, rng, n: perturbed.append(real_perturb(s, rng, n)) or perturbed[-1]
    )
    returns, _ = ppo_ms.evaluate(agent, "Hopper-v4", 2, noise, 0)
    raw = np.array([s for s, _ in RecordingEnv.steps])
    actions = np.array([a for _, a in RecordingEnv.steps])
    seen = np.concatenate(perturbed)
    assert len(raw) == len(seen) > 10
    with torch.no_grad():  # the env got the actor's mean action of the state it was shown, clipped
        mean = [agent.mean_action(torch.as_tensor(x[None], dtype=torch.float32)).numpy()[0] for x in seen]
    np.testing.assert_array_equal(actions, np.clip(mean, -1, 1))
    np.testing.assert_array_equal(actions, np.concatenate([agent.act(x[None]) for x in seen]))
    if noise == "none":
        np.testing.assert_array_equal(seen, raw)
    elif noise == "add":
        moved = seen - raw
        assert np.abs(moved).max() <= 0.1 + 1e-9 and np.abs(moved).mean() > 0.03
    else:
        ratio = seen[raw != 0] / raw[raw != 0]
        assert np.all((ratio >= 0.9 - 1e-9) & (ratio <= 1.1 + 1e-9)) and np.abs(ratio - 1).mean() > 0.03
    assert ppo_ms.evaluate(agent, "Hopper-v4", 2, noise, 0)[0] == returns  # nothing sampled


def test_noise_is_uniform_over_its_whole_range():
    rng = np.random.default_rng(1)
    state = np.full((20000, 1), 2.0)
    added = perturb_state(state, rng, "add") - state
    factor = perturb_state(state, rng, "mul") / state
    for x, low in ((added, -0.1), (factor - 1.0, -0.1)):
        assert x.min() >= low - 1e-12 and x.max() <= -low + 1e-12
        assert x.std() == pytest.approx(0.2 / math.sqrt(12), rel=0.03)  # U[-0.1, 0.1]'s std, not 0
        assert abs(x.mean()) < 0.003


# ----------------------------------------------------------------------------- speed code and its reference
@settings(max_examples=30, deadline=None)
@given(
    obs_dim=st.integers(1, 20), act_dim=st.integers(1, 8), seed=st.integers(0, 10**6), norm_obs=st.booleans()
)
def test_numpy_policy_equals_the_torch_actor(obs_dim, act_dim, seed, norm_obs):
    gen = torch.Generator().manual_seed(seed)
    agent = Agent(obs_dim, act_dim, norm_obs)
    agent.obs_norm.update(torch.randn(50, obs_dim, generator=gen) * 3 + 1)  # train() updates it even when off
    with torch.no_grad():
        for p in agent.actor_mean.parameters():
            p.add_(torch.randn(p.shape, generator=gen) * 0.1)  # as training moves them
    states = (torch.randn(32, obs_dim, generator=gen) * 4).numpy()
    states = np.concatenate([states, 100 * states])  # x100 (iteration 1's HalfCheetah): the clip binds
    with torch.no_grad():
        reference = agent.mean_action(torch.from_numpy(states)).numpy()
    if norm_obs:
        scaled = (states - agent.obs_norm.mean.numpy()) / np.sqrt(agent.obs_norm.var.numpy() + 1e-8)
        assert np.abs(scaled).max() > 10.0
    mean_action = ppo_ms.numpy_policy(agent.actor_mean, agent.obs_norm)
    np.testing.assert_allclose(mean_action(states), reference, atol=1e-5)


def test_obs_normaliser_moments_equal_numpy_over_all_batches():
    """Detail 3's running statistics against numpy's over the concatenated batches (the merge is exact)."""
    rng = np.random.default_rng(4)
    norm = ppo_ms.ObsNormalizer(3)
    spec = ((0.0, 1.0, 1), (6.0, 0.5, 7), (-4.0, 2.0, 64), (3.0, 1.0, 200), (-8.0, 1.0, 3))  # mean, std, size
    batches = [rng.normal(m * np.array([1.0, -1.0, 0.5]), std, (n, 3)) for m, std, n in spec]
    for batch in batches:
        norm.update(torch.as_tensor(batch, dtype=torch.float32))
    # its prior, count 1e-4, mean 0 and variance 1, as two pseudo-observations -1 and 1 of weight 0.5e-4
    x = np.concatenate([np.full((1, 3), -1.0), np.ones((1, 3)), *(b.astype(np.float32) for b in batches)])
    w = np.concatenate([np.full(2, 0.5e-4), np.ones(len(x) - 2)])
    mean = np.average(x, axis=0, weights=w)
    var = np.average((x - mean) ** 2, axis=0, weights=w)
    assert norm.count.item() == pytest.approx(w.sum(), rel=1e-6)
    np.testing.assert_allclose(norm.mean.numpy(), mean, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(norm.var.numpy(), var, rtol=1e-5)
    # the batches' means differ by several stds: the spread between them is most of the variance
    within = np.average([b.var(0) for b in batches], axis=0, weights=[len(b) for b in batches])
    assert np.all(var > 2 * within)


def test_numpy_policy_refuses_other_architectures():
    agent = Agent(4, 2)
    with pytest.raises(ValueError, match="Linear-Tanh"):
        ppo_ms.numpy_policy(agent.critic, agent.obs_norm)  # no Tanh on its output
    with pytest.raises(ValueError, match="Linear-Tanh"):
        ppo_ms.numpy_policy(torch.nn.Sequential(torch.nn.Linear(4, 2), torch.nn.ReLU()), agent.obs_norm)


# ----------------------------------------------------------------------------- using a trained agent
def test_eval_episodes_zero_means_no_test(tmp_path):
    ppo_ms.main(
        [
            "--no-ms",
            "--total-timesteps",
            "256",
            "--num-steps",
            "256",
            "--num-minibatches",
            "4",
            "--update-epochs",
            "1",
            "--eval-episodes",
            "0",
            "--output-dir",
            str(tmp_path),
            "--run-name",
            "r",
            "--no-progress",
        ]
    )  # in the process: end_to_end runs the CLI
    assert (tmp_path / "r" / "summary.json").is_file() and not (tmp_path / "r" / "eval.json").exists()


def test_capture_video_records_the_scored_episode(tmp_path, capsys, monkeypatch, checkpoint):
    import imageio_ffmpeg

    monkeypatch.setenv("MUJOCO_GL", os.environ.get("MUJOCO_GL", "egl"))  # and main()'s setdefault stays here
    ppo_ms.main(
        [
            "--eval-only",
            "--checkpoint",
            str(checkpoint),
            "--eval-episodes",
            "2",
            "--capture-video",
            "--video-episodes",
            "1",
            "--eval-noise",
            "none",
            "--output-dir",
            str(tmp_path),
            "--run-name",
            "run",
        ]
    )
    out = capsys.readouterr().out
    video = tmp_path / "run" / "videos" / "episode-0.mp4"
    assert video.stat().st_size > 0 and not (tmp_path / "run" / "videos" / "episode-1.mp4").exists()
    with open(tmp_path / "run" / "eval_clean.csv") as f:  # --eval-noise none: the clean test's files
        rows = list(csv.DictReader(f))
    assert imageio_ffmpeg.count_frames_and_secs(str(video))[0] == int(rows[0]["length"])  # a frame per step
    assert f"episode-0.mp4: return {float(rows[0]['return']):.2f}" in out


def x_rendering_works():
    """Whether gymnasium renders with MUJOCO_GL=glx here (never without a DISPLAY, so no probe then)."""
    if not os.environ.get("DISPLAY"):
        return False
    probe = "import gymnasium as g; e = g.make('Hopper-v4', render_mode='rgb_array'); e.reset(); e.render()"
    env = {**os.environ, "MUJOCO_GL": "glx"}
    r = subprocess.run([sys.executable, "-c", probe], capture_output=True, env=env, timeout=120)
    return r.returncode == 0


def test_capture_video_without_a_gl_backend_is_one_error_line(checkpoint, tmp_path):
    if x_rendering_works():
        pytest.skip("X rendering works here: MUJOCO_GL=glx is a GL backend on this machine")
    # mujoco loads glx; gymnasium renders with none
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": "glx"}
    r = subprocess.run(
        [
            sys.executable,
            os.path.join(HERE, "ppo_ms.py"),
            "--eval-only",
            "--checkpoint",
            str(checkpoint),
            "--eval-episodes",
            "1",
            "--capture-video",
            "--output-dir",
            str(tmp_path / "tests"),
        ],
        capture_output=True,
        text=True,
        timeout=120,
        env=env,
        cwd=tmp_path,
    )
    assert r.returncode == 2 and "Traceback" not in r.stderr and "Exception ignored" not in r.stderr
    assert r.stderr.strip().splitlines()[-1].startswith("error: --capture-video failed")
    assert not (tmp_path / "tests").exists()  # the test's folder is removed again: nothing was written


def test_readme_act_example_runs_as_written(monkeypatch, capsys):
    """As a new user runs it, from the top of a fresh clone: on a committed agent; it prints what it did."""
    with open(os.path.join(HERE, "README.md")) as f:
        readme = f.read()
    code = readme.split("<!-- act example -->")[1].split("```python")[1].split("```")[0]
    assert "load_agent" in code and "agent.act(" in code
    monkeypatch.chdir(HERE)
    namespace = {}
    exec(code, namespace)
    assert namespace["steps"] > 100  # a trained Hopper: not a fall at the start
    printed = f"return {namespace['episode_return']:.1f} in {namespace['steps']} steps"
    assert capsys.readouterr().out.strip() == printed


def test_value_loss_is_half_the_clipped_mse():
    new, old = torch.tensor([1.0, 0.0, 2.0]), torch.tensor([0.0, 0.0, 1.9])
    returns = torch.tensor([2.0, 1.0, 2.5])
    # unclipped: 0.5 * mean((new - R)^2); clipped: the worse of that and old + clip(new - old, +-0.2)
    assert ppo_ms.value_loss(new, old, returns, 0.2, False).item() == pytest.approx(0.5 * (1 + 1 + 0.25) / 3)
    clipped = ppo_ms.value_loss(new, old, returns, 0.2, True).item()
    assert clipped == pytest.approx(0.5 * (1.8**2 + 1 + 0.25) / 3)


def test_actions_are_rescaled_to_the_env_bounds():
    """InvertedPendulum's actions lie in [-3, 3]: the rollout and act() both rescale the policy's [-1, 1]."""
    envs, agent, _, run, args = phase_setup("InvertedPendulum-v4", num_envs=1, num_steps=64)
    assert agent.low.tolist() == [-3.0] and agent.high.tolist() == [3.0]
    envs = [RecordingEnv(envs[0])]
    RecordingEnv.steps = []
    r = collect_rollout(envs, agent, None, None, None, run, 1.0, args, torch.Generator())
    sent = np.array([a for _, a in RecordingEnv.steps])
    np.testing.assert_allclose(sent, 3.0 * np.clip(r.actions[:, 0], -1, 1), atol=1e-6)
    assert np.abs(sent).max() > 1.5
    obs = r.obs[:, 0]
    with torch.no_grad():
        mean = agent.mean_action(torch.from_numpy(obs)).numpy()
    np.testing.assert_allclose(agent.act(obs), 3.0 * mean, atol=1e-6)


# act() against an act_check's recorded actions: a float32 forward pass whose kernels round differently on
# another CPU (or under MKL_CBWR, another thread count, float64) moves an action by at most 1.3e-6 here (60
# committed agents); two seeds' agents of one env differ by at least 0.48 on each other's states
ACT_ATOL = 1e-4


def act_gap(agent, check):
    """The largest |act(state) - recorded action| over an act_check; inf if the agent cannot take them."""
    try:
        actions = agent.act(np.asarray(check["states"], np.float32))
    except RuntimeError:  # another env's agent: the sizes do not fit
        return math.inf
    return float(np.abs(actions - np.asarray(check["actions"])).max())


def committed_agents():
    """Every committed agent.pt (the 5M study's 60, the held-out study's as they land), each with its
    act_check.json (report.py act-check)."""
    return sorted(glob.glob(os.path.join(HERE, "results", "**", "agent.pt"), recursive=True))


def act_check_of(path):
    with open(os.path.join(os.path.dirname(path), "act_check.json")) as f:
        return json.load(f)


def test_every_committed_agent_acts_as_its_act_check_records():
    """Portable: states and actions recorded on one machine, act() recomputed here within ACT_ATOL."""
    paths = committed_agents()
    assert len([p for p in paths if os.sep + "5m" + os.sep in p]) == 60
    assert all(os.path.exists(os.path.join(os.path.dirname(p), "act_check.json")) for p in paths)
    gaps = {
        os.path.basename(os.path.dirname(p)): act_gap(ppo_ms.load_agent(p)[0], act_check_of(p)) for p in paths
    }
    assert max(gaps.values()) < ACT_ATOL, {name: gap for name, gap in gaps.items() if gap >= ACT_ATOL}


def test_the_act_check_holds_under_another_kernel_mode():
    """MKL's reproducibility mode changes how the kernels round (the old exact test failed under it): the
    check above, run again in a process under each of two other modes."""
    check = f"{os.path.abspath(__file__)}::test_every_committed_agent_acts_as_its_act_check_records"
    for mode in ("COMPATIBLE", "AVX2"):
        r = subprocess.run(
            [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", check],
            capture_output=True,
            text=True,
            cwd=HERE,
            timeout=300,
            env={**os.environ, "MKL_CBWR": mode, "OMP_NUM_THREADS": "1"},
        )
        assert r.returncode == 0 and "1 passed" in r.stdout, r.stdout + r.stderr


def test_the_act_check_fails_on_every_wrong_agent_file(tmp_path):
    """Another seed's or env's agent, the normaliser not restored, MS's weights as the actor's, the action
    bounds lost: each fails the check that the right file passes."""
    runs = os.path.join(HERE, "results", "5m", "runs")
    right = os.path.join(runs, "Hopper-v4__ppo_ms__standard__s1", "agent.pt")
    check = act_check_of(right)
    assert act_gap(ppo_ms.load_agent(right)[0], check) < ACT_ATOL

    def edited(edit, source=right):
        ckpt = torch.load(source, weights_only=True)
        edit(ckpt)
        torch.save(ckpt, tmp_path / "wrong.pt")
        return ppo_ms.load_agent(str(tmp_path / "wrong.pt"))[0]

    def ms_as_actor(ckpt):
        ckpt["agent"].update({f"actor_mean.{k}": v for k, v in ckpt["ms"].items()})

    def normaliser_reset(ckpt):
        ckpt["agent"].update({"obs_norm.mean": torch.zeros(11), "obs_norm.var": torch.ones(11)})

    wrong = {
        "another seed": ppo_ms.load_agent(right.replace("s1", "s2"))[0],
        "another env": ppo_ms.load_agent(right.replace("Hopper", "HalfCheetah"))[0],
        "another method": ppo_ms.load_agent(right.replace("ppo_ms", "ppo"))[0],
        "normaliser not restored": edited(normaliser_reset),
        "normaliser off": edited(lambda ckpt: ckpt["args"].update(norm_obs=False)),
        "MS's weights as the actor's": edited(ms_as_actor),
    }
    for what, agent in wrong.items():
        assert act_gap(agent, check) > 100 * ACT_ATOL, what
    # the bounds: an agent of a [-3, 3] env whose mean action is 0.6, saved, with its act_check from report.py
    agent = Agent(4, 1, True, np.array([-3.0]), np.array([3.0]))
    with torch.no_grad():
        agent.actor_mean[-2].weight.zero_()
        agent.actor_mean[-2].bias.fill_(math.atanh(0.6))
    ppo_ms.save_agent(str(tmp_path / "bounded.pt"), agent, None, Args(env_id="InvertedPendulum-v4"))
    sys.path.insert(0, os.path.join(HERE, "tools"))
    import report

    bounded = report.act_check(ppo_ms.load_agent(str(tmp_path / "bounded.pt"))[0], "InvertedPendulum-v4")
    assert np.shape(bounded["states"]) == (16, 4)
    np.testing.assert_allclose(bounded["actions"], 1.8, rtol=1e-5)
    lost = edited(lambda ckpt: ckpt.update(low=None, high=None), tmp_path / "bounded.pt")
    assert act_gap(lost, bounded) > 100 * ACT_ATOL


# ----------------------------------------------------------------------------- nothing lost: resume, records
def stop_after(monkeypatch, iterations):
    """train() as if SIGTERM came while it logged iteration `iterations`: it stops once it has saved it."""
    real_log, logged = ppo_ms.log_iteration, []

    def log_then_stop(*a):
        real_log(*a)
        logged.append(1)
        if len(logged) == iterations:
            os.kill(os.getpid(), signal.SIGTERM)

    monkeypatch.setattr(ppo_ms, "log_iteration", log_then_stop)


def test_the_machine_record_names_the_cpu_the_cores_the_os_and_every_library_version():
    """Each field found here on its own: /proc/cpuinfo's first model name, the library versions by their
    distributions' metadata, torch's threads as they are when the record is made."""
    from importlib.metadata import version

    cpuinfo = open("/proc/cpuinfo").read() if os.path.isfile("/proc/cpuinfo") else ""
    models = re.findall(r"^model name\s*:\s*(.*?)\s*$", cpuinfo, re.M)
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        record = ppo_ms.machine()
    finally:
        torch.set_num_threads(threads)
    libraries = {name: version(name) for name in ("torch", "numpy", "gymnasium", "mujoco", "box2d")}
    assert record == {
        "cpu": models[0] if models else platform.processor(),
        "cores": os.cpu_count(),
        "os": platform.platform(),
        "python": platform.python_version(),
        **libraries,
        "torch_threads": 2,
    }
    assert record["torch"] == torch.__version__ and record["numpy"] == np.__version__ and record["cpu"]


def equal_states(a, b):
    """Bit-for-bit equality of nested state: tensors, arrays, numbers and their containers."""
    if isinstance(a, torch.Tensor):
        return isinstance(b, torch.Tensor) and a.dtype == b.dtype and torch.equal(a, b)
    if isinstance(a, np.ndarray):
        return isinstance(b, np.ndarray) and a.dtype == b.dtype and np.array_equal(a, b)
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(equal_states(a[k], b[k]) for k in a)
    if isinstance(a, list | tuple):
        return type(a) is type(b) and len(a) == len(b) and all(map(equal_states, a, b))
    return type(a) is type(b) and (a == b or (a != a and b != b))  # NaN is NaN here


def assert_folder_agrees(run_dir):
    """summary.json describes the folder: its last complete iteration is progress.csv's last row, and it
    names the step resume.pt holds (where a --resume goes on), null where there is none."""
    summary = json.loads((run_dir / "summary.json").read_text())
    rows = load_progress(run_dir)
    assert summary["global_step"] == (int(rows[-1]["global_step"]) if rows else 0), summary["global_step"]
    resume = run_dir / "resume.pt"
    held = torch.load(resume, weights_only=False)["run"]["global_step"] if resume.exists() else None
    assert summary["resume_step"] == held, (summary["resume_step"], held)
    assert summary["machine"]["cpu"] and summary["machine"]["torch"] == torch.__version__
    return summary


LATE_SIGINTS = ("SIGINT after the look", "SIGINT, then another in the records")  # in iteration 3's summary
STOPS = ["SIGTERM", "SIGINT", "second SIGINT", "second SIGINT before resume.pt", *LATE_SIGINTS]


@pytest.mark.parametrize("stop", STOPS)
def test_every_stop_leaves_a_summary_that_agrees_with_the_folder(tmp_path, monkeypatch, capfd, stop):
    """After iteration 3 of 8 (resume.pt every 2), a stop: SIGTERM or Ctrl-C at the end of the iteration,
    or a second Ctrl-C in the middle of the next one (or of the first, before any resume.pt). A Ctrl-C
    after iteration 3's look at the stop request (while its summary.json is written) stops after iteration
    4, saved: no stop leaves iterations in progress.csv that resume.pt lacks. A second Ctrl-C while the
    records of the stopping iteration are written waits for them: summary.json is never left behind."""
    signum = signal.SIGTERM if stop == "SIGTERM" else signal.SIGINT
    real_update, updates = ppo_ms.update, []
    real_summary, late_signals = ppo_ms.make_summary, []

    def summary_then_signal(args, run, *rest):
        if stop in LATE_SIGINTS and run.global_step == 384 and not late_signals:
            late_signals.append(1)
            os.kill(os.getpid(), signal.SIGINT)
        return real_summary(args, run, *rest)

    def update_then_signal(*a, **kw):
        updates.append(1)
        if stop.startswith("second") and len(updates) == (1 if "before" in stop else 4):
            os.kill(os.getpid(), signal.SIGINT)  # the first asks for a stop at the iteration's end,
            os.kill(os.getpid(), signal.SIGINT)  # the second stops it here, in the middle of the update
        stats = real_update(*a, **kw)
        if stop in ("SIGTERM", "SIGINT", "SIGINT, then another in the records") and len(updates) == 3:
            os.kill(os.getpid(), signum)
        return stats

    monkeypatch.setattr(ppo_ms, "update", update_then_signal)
    monkeypatch.setattr(ppo_ms, "make_summary", summary_then_signal)
    summary = ppo_ms.train(tiny_args(tmp_path, ms_threshold=-1e9, total_timesteps=128 * 8, save_every=2))
    run_dir = tmp_path / "run"
    assert summary["interrupted"] and assert_folder_agrees(run_dir)["interrupted"]
    expected = {
        "SIGTERM": (384, 384),
        "SIGINT": (384, 384),
        "second SIGINT": (384, 256),
        "second SIGINT before resume.pt": (0, None),
        "SIGINT after the look": (512, 512),  # it stops after the next iteration
        "SIGINT, then another in the records": (384, 384),
    }
    assert (summary["global_step"], summary["resume_step"]) == expected[stop]
    out, err = capfd.readouterr()  # the console: one answer to the signals, and what the stop left
    answer = "stopping after this iteration, its records saved; Ctrl-C again stops now"
    assert err.splitlines().count(answer) == 1, err
    then = "no resume.pt yet" if summary["resume_step"] is None else f"--resume {run_dir} goes on"
    assert err.splitlines()[-1] == f"interrupted: agent.pt, summary.json in {run_dir}; {then}"
    assert f"run folder: {run_dir} (interrupted)" in out.splitlines()


def interrupted_run(tmp_path, monkeypatch, iterations=3, **kw):
    """A tiny PPO_MS run (MS active from its second iteration) stopped after `iterations`, and what
    save_resume() was handed at each save: (learner state, run state), deep copies."""
    saved, real_save = [], ppo_ms.save_resume

    def watched_save(run_dir, iteration, learner, run, args, progress_bytes):
        saved.append((copy.deepcopy(learner.state()), copy.deepcopy(vars(run))))
        real_save(run_dir, iteration, learner, run, args, progress_bytes)

    monkeypatch.setattr(ppo_ms, "save_resume", watched_save)
    stop_after(monkeypatch, iterations)
    args = tiny_args(tmp_path, ms_threshold=-1e9, total_timesteps=64 * 2 * 8, save_every=2, **kw)
    summary = ppo_ms.train(args)
    monkeypatch.undo()
    return args, summary, saved


@pytest.mark.parametrize("std_mode", ["fixed", "learned"])
def test_the_resume_file_holds_the_learner_bit_for_bit(tmp_path, monkeypatch, std_mode):
    """...its learned log-std and the log-std's Adam moments too (--std-mode learned)."""
    args, summary, saved = interrupted_run(tmp_path, monkeypatch, std_mode=std_mode)
    assert summary["interrupted"] and summary["ms_active_from_step"] == 128 and summary["global_step"] == 384
    assert len(saved) == 2  # after iteration 2 (--save-every 2) and after iteration 3 (the stop)
    state = torch.load(tmp_path / "run" / "resume.pt", weights_only=False)
    learner_then, run_then = saved[-1]
    assert state["iteration"] == 3 and state["args"] == dataclasses.asdict(args)
    assert equal_states(state["learner"], learner_then)
    assert equal_states(state["run"], {k: v for k, v in run_then.items() if k in state["run"]})
    assert len(state["learner"]["ms_dataset"]) > 0 and state["learner"]["reward_scaler"] is not None
    # loaded into a new learner, everything is as it was saved: weights, Adam's moments, the normaliser,
    # Dataset_MS, the reward scaler and the four generators
    fresh = ppo_ms.make_learner(args, 11, 3, None, None)
    fresh.load_state(state["learner"])
    assert equal_states(fresh.state(), learner_then)
    log_std = state["learner"]["agent"].get("actor_logstd")
    assert (log_std is not None) == (std_mode == "learned")
    if log_std is not None:  # moved from 0, and Adam's moments of it came back (the agent's first parameter)
        assert [name for name, _ in fresh.agent.named_parameters()][0] == "actor_logstd"
        moments = state["learner"]["optimizer"]["state"][0]
        assert log_std.abs().max() > 0 and moments["exp_avg"].shape == log_std.shape == (3,)
        assert moments["exp_avg"].abs().max() > 0 and moments["step"] > 0
        assert torch.equal(fresh.optimizer.state[fresh.agent.actor_logstd]["exp_avg"], moments["exp_avg"])
    assert not equal_states(saved[0][0], learner_then)  # the check tells two iterations apart


def test_a_resumed_run_goes_on_with_ms_active_and_every_iteration_once(tmp_path, monkeypatch, capsys):
    """...from the very state resume.pt holds: the learner its first resumed iteration starts with is it."""
    interrupted_run(tmp_path, monkeypatch)
    saved = torch.load(tmp_path / "run" / "resume.pt", weights_only=False)
    real_iteration, started_with = ppo_ms.run_iteration, []

    def watched_iteration(iteration, num_iterations, envs, learner, run, *rest):
        if not started_with:
            state = copy.deepcopy(learner.state())
            started_with.append((state, run.global_step, list(run.returns), len(learner.ms_dataset)))
        return real_iteration(iteration, num_iterations, envs, learner, run, *rest)

    monkeypatch.setattr(ppo_ms, "run_iteration", watched_iteration)
    ppo_ms.main(["--resume", str(tmp_path / "run"), "--no-progress"])
    assert "resumed from step 384" in capsys.readouterr().out
    learner, step, returns, pairs = started_with[0]
    assert equal_states(learner, saved["learner"]) and step == 384 and returns == saved["run"]["returns"]
    assert pairs == sum(len(states) for _, states, _ in saved["learner"]["ms_dataset"]) > 0
    rows = load_progress(tmp_path / "run")
    assert [int(r["global_step"]) for r in rows] == [128 * k for k in range(1, 9)]
    assert [r["ms_active"] for r in rows] == ["0"] + ["1"] * 7
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["resumed_at_steps"] == [384] and summary["global_step"] == 1024
    assert not summary["interrupted"] and summary["ms_active_from_step"] == 128
    assert not (tmp_path / "run" / "resume.pt").exists()  # a finished run's records stay small
    assert assert_folder_agrees(tmp_path / "run")["resume_step"] is None


def test_a_resumed_runs_summary_names_the_resume_pt_it_went_on_from_until_it_saves_another(
    tmp_path, monkeypatch
):
    """A resumed run stopped by a second Ctrl-C in its first update: summary.json is the one written as the
    process started, and says resume.pt holds step 384 (the file the run was resumed from, still there)."""
    interrupted_run(tmp_path, monkeypatch)  # resume.pt after iteration 3

    def update_then_two_signals(*a, **kw):
        os.kill(os.getpid(), signal.SIGINT)
        os.kill(os.getpid(), signal.SIGINT)

    monkeypatch.setattr(ppo_ms, "update", update_then_two_signals)
    with pytest.raises(SystemExit) as exit_info:
        ppo_ms.main(["--resume", str(tmp_path / "run"), "--no-progress"])
    summary = assert_folder_agrees(tmp_path / "run")
    assert exit_info.value.code == 130 and summary["interrupted"] and summary["resumed_at_steps"] == [384]
    assert (summary["global_step"], summary["resume_step"]) == (384, 384)


def test_resume_refuses_other_flags_and_bad_files_with_one_line(tmp_path, monkeypatch, capsys):
    interrupted_run(tmp_path, monkeypatch)
    good = (tmp_path / "run" / "resume.pt").read_bytes()
    (tmp_path / "truncated").mkdir()
    (tmp_path / "truncated" / "resume.pt").write_bytes(good[: len(good) // 2])
    (tmp_path / "foreign").mkdir()
    torch.save({"agent": {}}, tmp_path / "foreign" / "resume.pt")
    tiny = ["--total-timesteps", "256", "--num-steps", "64", "--num-minibatches", "4", "--no-progress"]
    cases = [
        (["--resume", str(tmp_path / "run"), "--seed", "2"], "drop --seed"),
        (["--resume", str(tmp_path / "run"), "--no-ms", "--num-steps=32"], "drop --no-ms --num-steps"),
        (["--resume", str(tmp_path / "truncated")], "not a resume file of ppo_ms.py"),
        (["--resume", str(tmp_path / "foreign")], "not a resume file of ppo_ms.py"),
        (["--resume", str(tmp_path / "nowhere")], "nowhere: no such folder"),
        (["--resume", str(tmp_path)], "resume.pt does not exist: the run finished"),
        (["--resume", str(tmp_path / "run"), "--eval-only", "--checkpoint", "x"], "--resume"),
        (["--output-dir", str(tmp_path), "--run-name", "run", *tiny], "holds a run"),  # never trained over
        (["--output-dir", str(tmp_path), "--run-name", "done", *tiny], "holds a run (summary.json)"),
    ]
    ppo_ms.train(tiny_args(tmp_path, run_name="done", total_timesteps=128))  # a finished run: no resume.pt
    for flags, words in cases:
        with pytest.raises(SystemExit) as exit_info:
            ppo_ms.main(flags)
        last = capsys.readouterr().err.strip().splitlines()[-1]
        assert exit_info.value.code == 2 and last.startswith("error:") and words in last, (flags, last)
    assert (tmp_path / "run" / "resume.pt").read_bytes() == good  # nothing was touched


def test_a_resume_from_an_older_snapshot_drops_the_rows_after_it(tmp_path, monkeypatch):
    """As after a kill -9 between two saves: progress.csv holds rows that resume.pt does not; they go."""
    first_snapshot, real_save = [], ppo_ms.save_resume

    def keep_the_first(run_dir, *a):
        real_save(run_dir, *a)
        if not first_snapshot:
            first_snapshot.append((tmp_path / "run" / "resume.pt").read_bytes())

    monkeypatch.setattr(ppo_ms, "save_resume", keep_the_first)
    stop_after(monkeypatch, 3)
    ppo_ms.train(tiny_args(tmp_path, ms_threshold=-1e9, total_timesteps=64 * 2 * 8, save_every=2))
    monkeypatch.undo()
    (tmp_path / "run" / "resume.pt").write_bytes(first_snapshot[0])  # iteration 2's, one row behind
    assert len(load_progress(tmp_path / "run")) == 3
    ppo_ms.main(["--resume", str(tmp_path / "run"), "--no-progress"])
    assert [int(r["global_step"]) for r in load_progress(tmp_path / "run")] == [128 * k for k in range(1, 9)]


def test_a_run_killed_at_a_random_moment_resumes_to_its_full_budget(tmp_path):
    """SIGKILL (the OOM killer, a lost node): no handler runs; the last resume.pt is what is left."""
    save_every, iterations, batch = 3, 24, 256
    flags = [
        "--total-timesteps",
        str(iterations * batch),
        "--num-steps",
        str(batch),
        "--num-minibatches",
        "4",
    ]
    flags += ["--update-epochs", "2", "--ms-threshold", "-1e9", "--save-every", str(save_every)]
    flags += ["--output-dir", str(tmp_path), "--run-name", "killed", "--no-progress", "--eval-episodes", "1"]
    kill_at = 4 + int.from_bytes(os.urandom(1), "big") % 12  # rows: after iteration 3's save, before the end
    proc = subprocess.Popen(
        [sys.executable, os.path.join(HERE, "ppo_ms.py"), *flags],
        cwd=HERE,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    run_dir = tmp_path / "killed"

    def past_the_rows_records():  # progress.csv's row, then resume.pt and summary.json: all written
        try:
            rows, summary = load_progress(run_dir), json.loads((run_dir / "summary.json").read_text())
            return len(rows) >= kill_at and int(rows[-1]["global_step"]) == summary["global_step"]
        except (OSError, ValueError, TypeError):  # not there yet, or a row half flushed
            return False

    try:  # the run paused while its records are read, so that it cannot write the next row before the kill
        deadline = time.time() + 600
        while proc.poll() is None and time.time() < deadline:
            proc.send_signal(signal.SIGSTOP)
            if past_the_rows_records():
                break
            proc.send_signal(signal.SIGCONT)
            time.sleep(0.05)
        assert proc.poll() is None, "the run ended before it was killed"
        proc.kill()  # SIGKILL ends a stopped process too
        proc.wait()
    finally:
        proc.kill()
    rows_at_kill = len(load_progress(run_dir))
    assert_folder_agrees(run_dir)["interrupted"]  # no handler ran: the last iteration's summary
    r = run_cli("--resume", str(run_dir), "--no-progress")
    assert r.returncode == 0, r.stderr
    rows = load_progress(run_dir)
    assert [int(row["global_step"]) for row in rows] == [batch * k for k in range(1, iterations + 1)]
    summary = json.loads((run_dir / "summary.json").read_text())
    (resumed_from,) = summary["resumed_at_steps"]
    lost = rows_at_kill - resumed_from // batch  # iterations trained again after the kill
    assert 0 <= lost <= save_every, (kill_at, rows_at_kill, resumed_from)
    assert summary["global_step"] == iterations * batch and not summary["interrupted"]
    assert all(row["ms_active"] == "1" for row in rows[resumed_from // batch :])
    assert not (run_dir / "resume.pt").exists()
    assert json.loads((run_dir / "eval.json").read_text())["episodes"] == 1


def documented_eval_only_commands():
    """Every `python ppo_ms.py --eval-only ...` the README and the study pages print (as a list of words)."""
    commands = []
    for page in [
        os.path.join(HERE, "README.md"),
        *glob.glob(os.path.join(HERE, "results", "**", "README.md")),
    ]:
        text = open(page).read().replace("\\\n", " ")
        for found in re.findall(r"python ppo_ms\.py --eval-only[^`\n#]*", text):
            commands.append(found.split()[2:])
    return commands


def test_no_documented_eval_only_command_replaces_a_record(tmp_path):
    """Each --eval-only form of the docs, at a committed record in a git copy: git status stays clean."""
    record = "results/5m/runs/Hopper-v4__ppo__standard__s1"
    for path in ["ppo_ms.py", ".gitignore", *glob.glob(os.path.join(record, "*"), root_dir=HERE)]:
        os.makedirs(tmp_path / os.path.dirname(path), exist_ok=True)
        shutil.copy(os.path.join(HERE, path), tmp_path / path)
    git = ["git", "-c", "user.name=t", "-c", "user.email=t@t", "-C", str(tmp_path)]
    subprocess.run([*git, "init", "-q"], check=True)
    subprocess.run([*git, "add", "-A"], check=True)
    subprocess.run([*git, "commit", "-q", "-m", "records"], check=True)
    commands = documented_eval_only_commands()
    assert len(commands) >= 4, commands
    for words in commands:
        run = []
        for word in words:  # a user's own run folder is pointed at the committed record: the worst case
            if word.startswith(("runs/", "results/")) and "<" not in word and "/" in word:
                word = record if "agent.pt" not in word else record + "/agent.pt"
            word = word.replace("results/5m/runs/<run>", record).replace("runs/<run>", record)
            run.append(word.replace("<run>", os.path.basename(record)))
        run = [w for w in run if w != "--capture-video"]
        if "--eval-episodes" in run:
            run[run.index("--eval-episodes") + 1] = "1"
        else:
            run += ["--eval-episodes", "1"]
        r = subprocess.run(
            [sys.executable, "ppo_ms.py", *run],
            cwd=tmp_path,
            capture_output=True,
            text=True,
            env={**os.environ, "OMP_NUM_THREADS": "1"},
        )
        assert r.returncode in (0, 2), r.stderr
        status = subprocess.run([*git, "status", "--porcelain"], capture_output=True, text=True).stdout
        assert status == "", (run, status)


def test_eval_only_tests_into_a_new_folder_and_replaces_a_record_only_with_overwrite(
    tmp_path, capsys, checkpoint
):
    flags = ["--eval-only", "--checkpoint", str(checkpoint), "--eval-episodes", "1"]
    ppo_ms.main([*flags, "--output-dir", str(tmp_path / "tests")])
    (folder,) = os.listdir(tmp_path / "tests")  # named after the trained run, never the checkpoint's own
    assert folder.startswith("run__test__") and (tmp_path / "tests" / folder / "eval.json").exists()
    assert sorted(os.listdir(checkpoint.parent)) == ["agent.pt"]
    beside = [*flags, "--output-dir", str(tmp_path), "--run-name", "run"]
    ppo_ms.main(beside)
    record = (checkpoint.parent / "eval.json").read_text()
    with pytest.raises(SystemExit) as exit_info:
        ppo_ms.main([*beside, "--eval-seed", "7"])
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert exit_info.value.code == 2 and "exists: pass --overwrite" in last
    assert (checkpoint.parent / "eval.json").read_text() == record
    ppo_ms.main([*beside, "--eval-seed", "7", "--overwrite"])
    assert json.loads((checkpoint.parent / "eval.json").read_text())["eval_seed"] == 7
    # each test guards its own record: the clean test beside a noisy one, then not over itself
    ppo_ms.main([*beside, "--eval-noise", "none"])
    clean = (checkpoint.parent / "eval_clean.json").read_text()
    with pytest.raises(SystemExit) as exit_info:
        ppo_ms.main([*beside, "--eval-noise", "none", "--eval-seed", "7"])
    assert exit_info.value.code == 2 and "eval_clean.json exists" in capsys.readouterr().err
    assert (checkpoint.parent / "eval_clean.json").read_text() == clean


# ----------------------------------------------------------------------------- --compile
def learner_pair(agent, args):
    """make_learner's learner (its fused Adam) twice, and a CompiledStep for the second; Dataset_MS with
    100 pairs. Returns (the two learners, the step, Dataset_MS)."""
    data = MSDataset(1000, 1)
    for state in np.random.default_rng(0).normal(size=(100, 1, agent.obs_dim)).astype(np.float32):
        data.record(state, np.full((1, agent.act_dim), 0.5, np.float32))
    data.end_episode(0, 1.0, 0.0)
    learners = [ppo_ms.make_learner(args, agent.obs_dim, agent.act_dim, None, None) for _ in range(2)]
    step = ppo_ms.CompiledStep(dataclasses.replace(args, compile=True), learners[1])
    assert step.warmup_s > 0 and step.calls == 0  # the warm-up's steps are its copy's, not counted
    return learners, step, data


@pytest.mark.parametrize("std_mode", ["fixed", "learned"])
def test_compiled_updates_match_eager_within_float32_rounding(learning_rollout, std_mode):
    """Two update()s from one state, at two learning rates and two stds, eager and compiled: every weight and
    exp_avg of agent and MS within 1e-6 of eager's, exp_avg_sq within 1e-6 of its own maximum, step equal;
    every minibatch step ran compiled. An update moves a weight by about 1e-2. A learned log-std (its
    gradient, its net's clip, its moments) is held to the same."""
    agent, r, args = learning_rollout
    args = dataclasses.replace(args, std_mode=std_mode)
    (eager, compiled), step, data = learner_pair(agent, args)
    for learner in (eager, compiled):
        learner.agent.load_state_dict(agent.state_dict(), strict=std_mode == "fixed")  # a learned one: from 0
    for lr, std in ((3e-4, 0.5), (1e-4, 0.3)):
        std = std if std_mode == "fixed" else torch.full((agent.act_dim,), std)  # a rollout's, per dim
        b = prepare_batch(agent, None, r, std, log_of(std), args)
        for learner, step_fn in ((eager, ppo_ms.minibatch_step), (compiled, step)):
            learner.optimizer.param_groups[0]["lr"] = lr
            torch.manual_seed(int(lr * 1e4))  # the minibatches' permutation
            stats = update(
                learner.agent, learner.ms, learner.optimizer, b, data, args, learner.ms_rng, step_fn
            )
            assert stats["ms_trained"]
    assert step.calls == 2 * args.update_epochs * args.num_minibatches
    params = [[*learner.agent.parameters(), *learner.ms.parameters()] for learner in (eager, compiled)]
    start = dict(agent.named_parameters())
    moved = max((p - start[n]).abs().max().item() for n, p in eager.agent.named_parameters() if n in start)
    assert moved > 1e-3, moved
    for p, q in zip(*params):
        a, c = eager.optimizer.state[p], compiled.optimizer.state[q]
        assert (p - q).abs().max() < 1e-6 and (a["exp_avg"] - c["exp_avg"]).abs().max() < 1e-6
        assert (a["exp_avg_sq"] - c["exp_avg_sq"]).abs().max() <= 1e-6 * a["exp_avg_sq"].max()
        assert torch.equal(a["step"], c["step"]) and a["step"].dtype == c["step"].dtype
    # The optimizer's state is the optimizer's: saved, loaded and read back in its own format
    assert eager.optimizer.state_dict()["param_groups"] == compiled.optimizer.state_dict()["param_groups"]
    assert equal_states(
        *[
            {k: sorted(s) for k, s in learner.optimizer.state_dict()["state"].items()}
            for learner in (eager, compiled)
        ]
    )


def test_compiled_runs_of_one_seed_are_the_same_run_and_every_step_ran_compiled(tmp_path, capsys):
    """Two --compile runs of one seed: the same progress.csv (but sps) and weights, agent and MS; the start
    lines give the warm-up; summary.json counts every minibatch step as compiled (none ran eager)."""
    runs = []
    for name in ("a", "b"):
        ppo_ms.train(tiny_args(tmp_path, run_name=name, ms_threshold=-1e9, compile=True))
        out = capsys.readouterr().out
        assert re.search(r"update: compiled by torch.compile, warm-up [0-9.]+ s", out), out
        rows = [{k: v for k, v in row.items() if k != "sps"} for row in load_progress(tmp_path / name)]
        runs.append((rows, load_ckpt(tmp_path / name)))
    (rows_a, ckpt_a), (rows_b, ckpt_b) = runs
    assert rows_a == rows_b and rows_a[-1]["ms_active"] == "1"
    assert equal_states(ckpt_a["agent"], ckpt_b["agent"]) and equal_states(ckpt_a["ms"], ckpt_b["ms"])
    summary = json.loads((tmp_path / "a" / "summary.json").read_text())
    assert summary["compiled"] is True and summary["compiled_by_process"] == [True]
    assert summary["compiled_steps"] == 4 * TINY["update_epochs"] * TINY["num_minibatches"]
    warm_up = re.search(r"warm-up ([0-9.]+) s", out).group(1)  # the last run's: b's
    assert json.loads((tmp_path / "b" / "summary.json").read_text())["compile_warmup_s"] == pytest.approx(
        float(warm_up), abs=0.051
    )


@pytest.mark.parametrize("first, then", [(True, False), (False, True), (True, None)])
def test_a_run_resumes_in_the_mode_asked_for_with_every_step_once(tmp_path, monkeypatch, capsys, first, then):
    """--resume with --compile or --no-compile overrides the saved mode, without it the saved mode stays;
    summary.json records each process's mode, and progress.csv holds every step once."""
    interrupted_run(tmp_path, monkeypatch, compile=first)
    capsys.readouterr()
    mode = [] if then is None else ["--compile" if then else "--no-compile"]
    ppo_ms.main(["--resume", str(tmp_path / "run"), "--no-progress", *mode])
    out = capsys.readouterr().out
    resumed = first if then is None else then
    assert ("warm-up" in out) == resumed and "resumed from step 384" in out
    assert [int(r["global_step"]) for r in load_progress(tmp_path / "run")] == [128 * k for k in range(1, 9)]
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["compiled_by_process"] == [first, resumed] and summary["compiled"] is resumed
    assert summary["compiled_steps"] == (
        5 * TINY["update_epochs"] * TINY["num_minibatches"] if resumed else None
    )
    assert not summary["interrupted"] and "_orig_mod" not in str(load_ckpt(tmp_path / "run").keys())


def test_a_compiled_resume_reads_the_optimizer_as_loaded_and_updates_as_eager_does(tmp_path, monkeypatch):
    """One resume.pt, resumed with --compile and with --no-compile: the compiled step, made before the file
    is loaded, reads Adam's state as loaded (not a warm-up's), so the two first updates agree within 1e-6."""
    interrupted_run(tmp_path, monkeypatch, iterations=7)  # eager; resume.pt after iteration 7 of 8
    (tmp_path / "twin").mkdir()
    shutil.copytree(tmp_path / "run", tmp_path / "twin" / "run")
    ppo_ms.main(["--resume", str(tmp_path / "run"), "--no-progress", "--compile"])
    ppo_ms.main(["--resume", str(tmp_path / "twin" / "run"), "--no-progress"])
    compiled, eager = load_ckpt(tmp_path / "run"), load_ckpt(tmp_path / "twin" / "run")
    for part in ("agent", "ms"):
        for key, tensor in eager[part].items():
            assert (tensor - compiled[part][key]).abs().max() < 1e-6, (part, key)


def test_the_warm_up_leaves_the_generators_alone_and_a_fallback_says_so_once(capsys):
    """CompiledStep's warm-up draws nothing from the run's generators; past dynamo's recompile limit the step
    goes on eager, said in one line once: the next call does not try again, and it gives eager's values."""
    torch._dynamo.reset()  # no graph of the tests before: the one with MS must be a recompile
    args = Args(env_id="Hopper-v4", compile=True, ms=False)
    learner = ppo_ms.make_learner(args, 11, 3, None, None)
    states = (random.getstate(), np.random.get_state()[1].copy(), torch.get_rng_state())
    step = ppo_ms.CompiledStep(args, learner)
    assert states[0] == random.getstate() and np.array_equal(states[1], np.random.get_state()[1])
    assert torch.equal(states[2], torch.get_rng_state())
    ms = make_mlp(11, 3, 0.01, True)
    eager_agent, eager_ms = copy.deepcopy(learner.agent), copy.deepcopy(ms)
    optimizers = [
        torch.optim.Adam([*a.parameters(), *m.parameters()], fused=True)
        for a, m in ((learner.agent, ms), (eager_agent, eager_ms))
    ]
    b = {k: torch.randn(2048) for k in ("advantages", "behavior_lp", "values", "returns")}
    b.update(nobs=torch.randn(2048, 11), actions=torch.randn(2048, 3), std=0.5, log_std=math.log(0.5))
    ms_batch = (torch.randn(500, 11), torch.randn(500, 3), torch.arange(64))
    with pytest.MonkeyPatch.context() as m:
        m.setattr(torch._dynamo.config, "recompile_limit", 1)  # the graph with MS would be the second
        for _ in range(2):
            for (agent, net), optimizer, step_fn in zip(
                ((learner.agent, ms), (eager_agent, eager_ms)), optimizers, (step, ppo_ms.minibatch_step)
            ):
                param_lists = [list(agent.parameters()), list(net.parameters())]
                step_fn(agent, net, optimizer, param_lists, b, torch.arange(64), ms_batch, args)
    assert capsys.readouterr().err.count("warning: --compile gave up") == 1 and step.calls == 0
    assert equal_states(learner.agent.state_dict(), eager_agent.state_dict())
    assert equal_states(ms.state_dict(), eager_ms.state_dict())


def test_compile_without_a_cxx_compiler_is_one_error_line_and_leaves_no_folder(tmp_path):
    env = {**os.environ, "OMP_NUM_THREADS": "1", "CXX": str(tmp_path / "no-such-g++")}
    env["TORCHINDUCTOR_FORCE_DISABLE_CACHES"] = "1"  # a cached kernel would need no compiler
    flags = [
        "--compile",
        "--total-timesteps",
        "2048",
        "--output-dir",
        str(tmp_path / "runs"),
        "--no-progress",
    ]
    done = subprocess.run(
        [sys.executable, os.path.join(HERE, "ppo_ms.py"), *flags],
        capture_output=True,
        text=True,
        env=env,
        cwd=tmp_path,
        timeout=300,
    )
    errors = [line for line in done.stderr.splitlines() if line.startswith("error:")]
    assert done.returncode == 2 and len(errors) == 1 and "Traceback" not in done.stderr
    assert "--compile failed" in errors[0] and "works without --compile" in errors[0]
    assert not (tmp_path / "runs").exists()


# ----------------------------------------------------------------------------- --std-mode learned
def learned_agent(agent, log_std):
    """A copy of `agent` with a learned log-std (CleanRL's PPO), set to `log_std` per action dim."""
    learned = Agent(agent.obs_dim, agent.act_dim, True, agent.low, agent.high, learned_std=True)
    learned.load_state_dict(
        {**agent.state_dict(), "actor_logstd": torch.tensor(log_std, dtype=torch.float32)}
    )
    return learned


def test_a_learned_std_draws_for_both_policies_and_the_ratio_divides_by_the_rollouts_density():
    """--std-mode learned: agent and MS draw with the agent's std at the rollout's start, one per action dim;
    the ratio divides by the mixture's density at that std, so it is 1 where the two policies coincide (MS a
    copy of the actor); after an update its numerator takes the std being trained, its denominator stays."""
    envs, agent, _, run, args = phase_setup(std_mode="learned", ms_p=0.7)
    agent = learned_agent(agent, [math.log(0.3), math.log(0.5), math.log(0.7)])
    std, ms = agent.actor_logstd.detach().exp(), copy.deepcopy(agent.actor_mean)
    r = collect_rollout(envs, agent, ms, None, None, run, std, args, torch.Generator().manual_seed(1))
    assert (~r.use_agent).sum() > 50  # MS drew too
    with torch.no_grad():
        mean = agent.mean_action(torch.from_numpy(r.obs.reshape(-1, agent.obs_dim))).double().numpy()
    actions = r.actions.reshape(-1, agent.act_dim).astype(np.float64)
    np.testing.assert_allclose(((actions - mean) / std.numpy()).std(0), 1.0, atol=0.1)  # each dim its std
    b = prepare_batch(agent, ms, r, std, log_of(std), args)
    s = std.double().numpy()
    expected = (-0.5 * ((actions - mean) / s) ** 2 - np.log(s * math.sqrt(2 * math.pi))).sum(-1)
    np.testing.assert_allclose(b["behavior_lp"].numpy(), expected, rtol=1e-4, atol=1e-3)
    everything = torch.arange(len(actions))
    with torch.no_grad():
        log_ratio = ppo_ms.minibatch_loss(agent, None, b, everything, None, None, None, args)[-1]
    assert log_ratio.abs().max() < 1e-4
    update(agent, None, torch.optim.Adam(agent.parameters(), lr=3e-4, eps=1e-5), b, None, args, None)
    assert (agent.actor_logstd.detach().exp() - std).abs().min() > 1e-4  # the std being trained moved
    with torch.no_grad():
        log_ratio = ppo_ms.minibatch_loss(agent, None, b, everything, None, None, None, args)[-1]
        now = gaussian_logprob(
            b["actions"], agent.actor_mean(b["nobs"]), agent.actor_logstd.exp(), agent.actor_logstd
        )
    torch.testing.assert_close(log_ratio, now - b["behavior_lp"], rtol=0, atol=1e-4)


@pytest.mark.parametrize("advantages, ent_coef", [("rollout's", 0.0), ("zero", 0.0), ("zero", 0.01)])
def test_an_update_moves_the_learned_std_by_the_surrogate_and_the_entropy(
    learning_rollout, advantages, ent_coef
):
    """The log-std's gradient comes from the clipped surrogate (Eq. 4.4) and, with --ent-coef above 0, from
    the entropy (Eq. 3.4), which raises every dim's; with zero advantages and no entropy weight it stays."""
    agent, r, args = learning_rollout
    args = dataclasses.replace(args, std_mode="learned", ent_coef=ent_coef)
    agent = learned_agent(agent, [math.log(0.5)] * 3)  # the std the rollout drew with
    std = agent.actor_logstd.detach().exp()
    b = prepare_batch(agent, None, r, std, log_of(std), args)
    if advantages == "zero":
        b["advantages"] = torch.zeros_like(b["advantages"])
    torch.manual_seed(0)
    stats = update(agent, None, torch.optim.Adam(agent.parameters(), lr=3e-4, eps=1e-5), b, None, args, None)
    moved = agent.actor_logstd.detach() - math.log(0.5)
    if advantages != "zero":
        assert moved.abs().min() > 1e-4, moved
    elif ent_coef == 0:
        assert torch.equal(moved, torch.zeros(3))
    else:
        assert moved.min() > 1e-3, moved  # about lr a step, 40 steps
    assert stats["entropy"] == pytest.approx(3 * (0.5 + 0.5 * math.log(2 * math.pi) + math.log(0.5)))


def test_a_learned_std_run_records_its_mode_and_std_and_its_agent_loads_acts_and_tests(
    tmp_path, capsys, trained_run
):
    """A tiny PPO_MS run with a learned std: the start line says so; progress.csv's std is the mean over the
    dims of the std that drew each rollout (1 at first), summary.json's final_std the last one; its agent.pt
    holds the log-std, loads, acts with its mean and takes the noisy test. A fixed run's agent.pt has none."""
    summary = ppo_ms.train(tiny_args(tmp_path, std_mode="learned", ent_coef=0.0, ms_threshold=-1e9))
    assert "std: learned" in capsys.readouterr().out
    assert summary["std_mode"] == "learned" and summary["ent_coef"] == 0.0 and summary["ms_active_from_step"]
    rows = load_progress(tmp_path / "run")
    assert float(rows[0]["std"]) == 1.0 and float(rows[-1]["std"]) != 1.0
    assert summary["final_std"] == float(rows[-1]["std"]) and float(rows[0]["entropy"]) == pytest.approx(
        3 * (0.5 + 0.5 * math.log(2 * math.pi))
    )
    log_std = load_ckpt(tmp_path / "run")["agent"]["actor_logstd"]
    assert float(rows[-1]["std"]) != pytest.approx(float(log_std.exp().mean()))  # trained after its rollout
    agent, _ = ppo_ms.load_agent(str(tmp_path / "run" / "agent.pt"))
    assert torch.equal(agent.actor_logstd.detach(), log_std)
    obs = np.random.default_rng(0).normal(size=(4, 11))
    with torch.no_grad():
        mean = agent.mean_action(torch.as_tensor(obs, dtype=torch.float32)).numpy().clip(-1, 1)
    np.testing.assert_array_equal(agent.act(obs), ppo_ms.to_env_action(mean, agent.low, agent.high))
    run = ["--eval-only", "--checkpoint", str(tmp_path / "run"), "--eval-episodes", "2"]
    ppo_ms.main([*run, "--output-dir", str(tmp_path), "--run-name", "tested"])
    assert json.loads((tmp_path / "tested" / "eval.json").read_text())["episodes"] == 2
    assert "actor_logstd" not in load_ckpt(trained_run)["agent"]  # the fixed mode keeps its agent.pt's keys


# ----------------------------------------------------------------------------- the file's shape
def test_the_file_keeps_its_line_budget_with_the_method_first():
    """ppo_ms.py, as `ruff format` writes it (CI checks that it is), is at most 1,500 lines; one divider
    ends the method's part within the first 790, so that a student can stop reading there. The planned
    budget was 1,420; the one-call compiled step, the bad-input and stop edges and the method's comments
    took 80 more: the number is a decision to take, not this test's."""
    with open(ppo_ms.__file__) as f:
        lines = f.read().splitlines()
    dividers = [
        n for n, line in enumerate(lines, 1) if line.startswith("# ============ The method ends here")
    ]
    assert len(lines) <= 1500, f"{len(lines)} lines"
    assert len(dividers) == 1 and dividers[0] <= 790, dividers
