"""PPO with Model-Support (PPO_MS), in one file.

Paper: "Towards Optimizing Proximal Policy Optimization PPO through Supervised Model-Support".
CleanRL's continuous PPO plus Model-Support (MS): a copy of the actor, trained by MSE on the
state-action pairs of high-return episodes (Eq. 4.1), draws a share 1 - p of the actions
(Eq. 4.2), and the clipped objective takes its ratio against that mixture (Eq. 4.3-4.4). Both
sample with one fixed, decaying std (Table 1). After training the agent alone is tested on
noisy states (Sec. 7). Comments cite the README's "Implementation details" as "detail N".

    python ppo_ms.py --env-id Ant-v4 --ms-threshold-factor 0.8   # PPO_MS
    python ppo_ms.py --env-id Ant-v4 --no-ms                     # plain PPO, same seed
    python ppo_ms.py --eval-only --checkpoint runs/<run>         # noisy test of its agent.pt
"""

import contextlib
import copy
import csv
import hashlib
import io
import json
import math
import os
import platform
import random
import shutil
import signal
import subprocess
import sys
import time
import warnings
from collections import deque
from dataclasses import asdict, dataclass, field, fields
from importlib.metadata import version
from itertools import takewhile
from pathlib import Path
from typing import Literal

import gymnasium as gym
import mujoco
import numpy as np
import torch
import torch.nn as nn
import tyro
from tqdm import tqdm

# Eq. 5.1's PPO_BestReturn per env, used without --ms-threshold, --ppo-best-return or dynamic mode:
# the median of 5 --no-ms runs' best episodes at the paper's 5M steps (README, "The threshold table").
REFERENCE_BEST_RETURNS = {
    "Ant-v4": 5398.5,
    "BipedalWalker-v3": 312.0,
    "HalfCheetah-v4": 9709.3,
    "Hopper-v4": 3960.5,
    "LunarLanderContinuous-v3": 311.1,
    "Swimmer-v5": 136.7,
    "Walker2d-v5": 5373.7,
}
# Table 1: (std_init, std_decay_rate, std_decay_freq, std_min)
STD_PRESETS = {"standard": (0.6, 0.05, 250_000, 0.1), "greedy": (0.6, 0.08, 150_000, 0.01)}
MS_SEED_OFFSET = 1_000_003  # MS's own generator is seeded with seed + this (detail 6)
TRACKING_CAMERA = ("Ant", "HalfCheetah", "Hopper", "Humanoid", "Swimmer", "Walker2d")  # MuJoCo's "track"


# ----------------------------------------------------------------------------- the maths
def std_schedule(step, std_init, decay_rate, decay_freq, std_min):
    """Fig. 2 / Table 1: a fixed std, lowered by decay_rate every decay_freq env steps; rounded to 6 places,
    so that 0.6 - 0.05 is 0.55 (in floats it is 0.5499999...)."""
    return max(std_min, round(std_init - decay_rate * (step // decay_freq), 6))


def threshold_ms(best_return, factor):
    """Eq. 5.1's threshold for one factor (the flag --ms-threshold-factor; the paper's argmax over factors is
    Fig. 3's sweep): factor * best, written as best - (1 - factor) |best| so that a negative best gives a
    threshold below it. best: PPO's best episode, which fixed_threshold (after the divider) looks up."""
    return best_return - (1.0 - factor) * abs(best_return)


def gaussian_logprob(action, mean, std, log_std):
    """log N(action; mean, std^2 I), summed over action dims. std and log_std are both numbers (Table 1's std
    and math.log(std)) or both tensors of one per action dim (exp(log-std) and the learned log-std)."""
    z = (action - mean) / std
    return (-0.5 * z * z - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)


def entropy_of(log_std, act_dim):
    """Eq. 3.4's entropy S of N(mean, std^2 I) over the action's dims: constant for a fixed std (detail 1)."""
    per_dim = 0.5 + 0.5 * math.log(2 * math.pi) + log_std
    return per_dim.sum() if torch.is_tensor(per_dim) else act_dim * per_dim


def behavior_logprob(action, agent_mean, ms_mean, std, log_std, p, use_agent, mode):
    """Eq. 4.2-4.3, the behaviour policy's log-density. mixture (the default): the whole mixture's, log(p
    N(a; mu_agent) + (1 - p) N(a; mu_ms)); selected: that of the one policy, agent or MS, that drew a."""
    agent_lp = gaussian_logprob(action, agent_mean, std, log_std)
    ms_lp = gaussian_logprob(action, ms_mean, std, log_std)
    if mode == "selected":
        return torch.where(use_agent, agent_lp, ms_lp)
    # log(p e^agent_lp + (1 - p) e^ms_lp) as a logsumexp of the two logs: the densities themselves underflow.
    # At p = 1 (or 0) the weight log(1 - p) (or log p) is -inf: that term adds e^-inf = 0 and drops out
    log_p = math.log(p) if p > 0 else -math.inf
    log_1mp = math.log1p(-p) if p < 1 else -math.inf
    return torch.logsumexp(torch.stack([agent_lp + log_p, ms_lp + log_1mp]), dim=0)


def clipped_policy_loss(logprob, behavior_lp, advantages, clip_coef):
    """Eq. 4.4 (Eq. 3.2 with the ratio of Eq. 4.3), as a loss to minimise. Returns (loss, log-ratio)."""
    log_ratio = logprob - behavior_lp
    ratio = log_ratio.exp()
    surrogate = torch.min(ratio * advantages, ratio.clamp(1 - clip_coef, 1 + clip_coef) * advantages)
    return -surrogate.mean(), log_ratio


def ratio_stats(log_ratio, ms_drawn, clip_coef):
    """CleanRL's approximate KL from the log-ratio; Table 4's clipped samples, [agent's, MS's] (detail 9)."""
    ratio = log_ratio.exp()
    is_clipped = (ratio - 1).abs() > clip_coef
    counts = torch.stack([(is_clipped & ~ms_drawn).sum(), (is_clipped & ms_drawn).sum()])
    return ((ratio - 1) - log_ratio).mean(), counts


def value_loss(new_value, old_value, returns, clip_coef, clip):
    """Eq. 3.5 as 0.5 * mean squared error, clipped around the old value as CleanRL does. With vf_coef's 0.5
    on top, the plain MSE's weight is 0.25, CleanRL's (detail 2)."""
    loss = (new_value - returns) ** 2
    if clip:
        clipped = old_value + (new_value - old_value).clamp(-clip_coef, clip_coef)
        loss = torch.max(loss, (clipped - returns) ** 2)
    return 0.5 * loss.mean()


def penalty(actor_mean, actions):
    """Eq. 4.5's L^E: the mean squared gap between the actor's means and `actions`, the sampled actions as
    Eq. 4.5 has them (noise included). update() also logs it against the means that drew the actions, which
    leaves out the noise the std adds (detail 11)."""
    return ((actor_mean - actions) ** 2).mean()


def compute_gae(rewards, values, next_values, dones, gamma, gae_lambda):
    """GAE over [T, N] arrays; returns (advantages, returns = advantages + values). dones[t]: step t ended its
    episode, so step t + 1's advantage is not carried back into step t (CleanRL's nextnonterminal).
    next_values[t]: V of the state step t reached, 0 if terminal, V(final state) at a time limit."""
    advantages = np.zeros_like(rewards)
    last = np.zeros_like(rewards[0])
    for t in reversed(range(len(rewards))):
        delta = rewards[t] + gamma * next_values[t] - values[t]
        last = delta + gamma * gae_lambda * (1.0 - dones[t]) * last
        advantages[t] = last
    return advantages, advantages + values


def perturb_state(state, rng, noise):
    """Sec. 7: add U[-0.1, 0.1] or multiply by U[0.9, 1.1] element-wise; `mixed` picks one per row."""
    if noise == "none":
        return state
    # Both noises (add and mul) are drawn for every row and the unused one dropped: the random stream then
    # runs the same whichever noise a row gets, and a seed's test is reproducible
    added = state + rng.uniform(-0.1, 0.1, state.shape)
    multiplied = state * rng.uniform(0.9, 1.1, state.shape)
    if noise == "mixed":
        use_add = rng.random((len(state), 1)) < 0.5
    else:
        use_add = noise == "add"
    return np.where(use_add, added, multiplied)


def merge_moments(mean, var, count, batch_mean, batch_var, batch_count):
    """Running mean/var update from a batch's moments (Chan et al.); numpy or torch."""
    delta = batch_mean - mean
    total = count + batch_count
    m2 = var * count + batch_var * batch_count + delta**2 * count * batch_count / total
    return mean + delta * batch_count / total, m2 / total, total


# ----------------------------------------------------------------------------- networks and Dataset_MS
class ObsNormalizer(nn.Module):
    """Running mean/var of raw observations, inside the model and shared by all nets (detail 3)."""

    def __init__(self, obs_dim, enabled=True):
        super().__init__()
        self.enabled = enabled
        self.register_buffer("mean", torch.zeros(obs_dim))
        self.register_buffer("var", torch.ones(obs_dim))
        self.register_buffer("count", torch.tensor(1e-4))  # as CleanRL's: the first batch all but replaces it

    def update(self, raw_obs):
        batch = raw_obs.mean(0), raw_obs.var(0, unbiased=False), len(raw_obs)
        mean, var, count = merge_moments(self.mean, self.var, self.count, *batch)
        self.mean = mean  # assigning a tensor to a registered buffer's name replaces the buffer
        self.var = var
        self.count = count

    def forward(self, raw_obs):
        if not self.enabled:
            return raw_obs
        return ((raw_obs - self.mean) / torch.sqrt(self.var + 1e-8)).clamp(-10.0, 10.0)


def make_mlp(obs_dim, out_dim, out_std, tanh_out, generator=None):
    """Sec. 4: three Linear layers (64-64 hidden), a Tanh after every one but the critic's last (the actor's
    last Tanh is the paper's; CleanRL's actor has none)."""

    def linear(n_in, n_out, std=math.sqrt(2)):
        layer = nn.Linear(n_in, n_out)
        nn.init.orthogonal_(layer.weight, std, generator=generator)
        nn.init.zeros_(layer.bias)
        return layer

    layers = [linear(obs_dim, 64), nn.Tanh(), linear(64, 64), nn.Tanh(), linear(64, out_dim, out_std)]
    if tanh_out:
        layers.append(nn.Tanh())
    return nn.Sequential(*layers)


class Agent(nn.Module):
    """Sec. 4's actor-critic, its normaliser, and the env's action bounds (None: they are [-1, 1])."""

    def __init__(self, obs_dim, act_dim, norm_obs=True, low=None, high=None, learned_std=False):
        super().__init__()
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.low, self.high = low, high
        self.obs_norm = ObsNormalizer(obs_dim, norm_obs)
        self.critic = make_mlp(obs_dim, 1, 1.0, tanh_out=False)
        self.actor_mean = make_mlp(obs_dim, act_dim, 0.01, tanh_out=True)
        self.actor_logstd = nn.Parameter(torch.zeros(act_dim)) if learned_std else None  # CleanRL's, from 0

    def mean_action(self, raw_obs):
        return self.actor_mean(self.obs_norm(raw_obs))

    @torch.no_grad()
    def act(self, raw_obs):
        """The env's action for raw observations: the mean action, clipped (a no-op after the actor's Tanh,
        kept for safety), rescaled (Sec. 7's tester)."""
        mean = self.mean_action(torch.as_tensor(raw_obs, dtype=torch.float32)).numpy()
        return to_env_action(mean.clip(-1.0, 1.0), self.low, self.high)


def numpy_policy(actor, obs_norm):
    """Speed code: the rollout's means, computed in numpy from copies of obs_norm and of the actor's Linear
    layers (actor[::2], each followed by a Tanh): neither actor nor normaliser changes during a rollout
    (detail 3). The plain form, Agent.mean_action under no_grad, costs 35 us more a step (Hopper)."""
    kinds = [type(m) for m in actor]
    if not kinds or kinds != [nn.Linear, nn.Tanh] * (len(kinds) // 2):
        raise ValueError(f"numpy_policy mirrors Linear-Tanh stacks only, not {kinds}")
    layers = [(m.weight.detach().numpy().T.copy(), m.bias.detach().numpy().copy()) for m in actor[::2]]
    mean = obs_norm.mean.numpy().copy()
    scale = (1.0 / torch.sqrt(obs_norm.var + 1e-8)).numpy()

    def mean_action(raw_obs):
        x = np.clip((raw_obs - mean) * scale, -10.0, 10.0) if obs_norm.enabled else raw_obs
        for w, b in layers:
            x = np.tanh(x @ w + b)
        return x

    return mean_action


class MSDataset:
    """Dataset_MS (Alg. 1): (raw state, action) pairs of whole episodes whose return reached the
    threshold, FIFO, at most `max_pairs`; and each env's episode in progress (detail 5)."""

    def __init__(self, max_pairs, num_envs):
        self.max_pairs = max_pairs
        self.num_pairs = 0
        self.episodes = deque()  # (return, states, actions), oldest first
        self.current = [([], []) for _ in range(num_envs)]

    def __len__(self):
        return self.num_pairs

    def record(self, states, actions):
        """One step of every env: the states acted on and the actions taken (stored without a copy: the
        rollout hands new arrays at every step)."""
        for (ep_states, ep_actions), state, action in zip(self.current, states, actions):
            ep_states.append(state)
            ep_actions.append(action)

    def end_episode(self, env_index, episode_return, threshold):
        """Alg. 1: the episode of env `env_index` ended; keep it if its return reaches the threshold."""
        states, actions = self.current[env_index]
        self.current[env_index] = ([], [])
        if episode_return < threshold or len(states) > self.max_pairs:  # longer than the bound: never stored
            return
        self.episodes.append((episode_return, np.array(states, np.float32), np.array(actions, np.float32)))
        self.num_pairs += len(states)
        while self.num_pairs > self.max_pairs:
            self.num_pairs -= len(self.episodes.popleft()[1])

    def drop_below(self, threshold):
        self.episodes = deque(e for e in self.episodes if e[0] >= threshold)
        self.num_pairs = sum(len(e[1]) for e in self.episodes)

    def tensors(self):
        """(states, actions) of every stored pair."""
        states = np.concatenate([states for _, states, _ in self.episodes])
        actions = np.concatenate([actions for _, _, actions in self.episodes])
        return torch.from_numpy(states), torch.from_numpy(actions)


# ----------------------------------------------------------------------------- envs
def make_envs(env_id, num_envs, seed, **make_kwargs):
    envs = [gym.make(env_id, **make_kwargs) for _ in range(num_envs)]
    return envs, np.stack([env.reset(seed=seed + i)[0] for i, env in enumerate(envs)])  # the first obs


def step_envs(envs, env_actions):
    """Step every env; an ended episode resets in the same step, its last obs in `final_obs` {env: obs}.
    Returns (obs, rewards, terminations, truncations, final_obs)."""
    steps, final_obs = [], {}
    for i, (env, action) in enumerate(zip(envs, env_actions)):
        obs, reward, term, trunc, _ = env.step(action)
        if term or trunc:
            final_obs[i] = obs
            obs = env.reset()[0]
        steps.append((obs, reward, term, trunc))
    obs, rewards, terminations, truncations = map(np.array, zip(*steps))  # each env's, as arrays
    return obs, rewards, terminations, truncations, final_obs


class RewardScaler:
    """CleanRL's reward scaling: by the running std of the discounted return, clipped (detail 10)."""

    def __init__(self, num_envs, gamma):
        self.gamma = gamma
        self.ret = np.zeros(num_envs)
        self.mean, self.var, self.count = 0.0, 1.0, 1e-4

    def __call__(self, rewards, dones):
        ret = self.ret * self.gamma + rewards
        n = len(rewards)
        ret_mean = float(ret.sum()) / n  # np.mean(ret), np.var(ret) written out: the same bits, 12 us less
        ret_var = float(((ret - ret_mean) ** 2).sum()) / n
        self.mean, self.var, self.count = merge_moments(self.mean, self.var, self.count, ret_mean, ret_var, n)
        ret[dones] = 0.0  # after the statistics took this step's return, as gymnasium's NormalizeReward
        self.ret = ret
        return (rewards / math.sqrt(self.var + 1e-8)).clip(-10.0, 10.0)


def to_env_action(policy_action, low, high):
    """Policy space [-1, 1] (already clipped) to the env's bounds; as is for [-1, 1] bounds."""
    return policy_action if low is None else low + (policy_action + 1.0) * 0.5 * (high - low)


def std_params(args):
    """Table 1's (std_init, decay_rate, decay_freq, std_min) of the preset, with any flag given instead."""
    given = (args.std_init, args.std_decay_rate, args.std_decay_freq, args.std_min)
    return tuple(p if g is None else g for g, p in zip(given, STD_PRESETS[args.std_preset]))


# ----------------------------------------------------------------------------- training: Alg. 1's two phases
@dataclass
class RunState:
    """What carries over from one iteration to the next, besides the nets and the optimizer."""

    next_obs: np.ndarray  # each env's state
    ep_return: np.ndarray  # each env's episode in progress
    ep_length: np.ndarray
    threshold: float | None  # threshold_MS (None: dynamic mode before the first episode ends)
    global_step: int = 0
    returns: list = field(default_factory=list)  # of every episode that ended, in order
    ms_trained: bool = False  # MS has had at least one update (detail 7)
    ms_active_from: int | None = None  # the env step MS first drew actions at
    # Table 4's counts from the iteration MS became active on: actions drawn, and of them by MS;
    # clipped samples (over all epochs and minibatches), and of them MS-drawn
    actions_since_active: int = 0
    ms_drawn: int = 0
    clipped: int = 0
    clipped_ms: int = 0
    # The run's own bookkeeping, for its records and --resume, not the method's
    best_avg_return: float = -math.inf  # the best 10-episode training return (--save-best)
    seconds: dict = field(default_factory=lambda: {"rollout": 0.0, "update": 0.0})
    wall_s: float = 0.0  # the run's time so far, over every process that trained it
    resumed_at: list = field(default_factory=list)  # the steps it was resumed from
    compiled_by_process: list = field(default_factory=list)  # --compile or not, of each process


@dataclass
class Rollout:
    """One rollout, Alg. 1's replay buffer, as [T, N] arrays."""

    obs: np.ndarray  # the raw states acted on
    actions: np.ndarray  # the sampled actions, before clipping
    rewards: np.ndarray  # scaled rewards
    terminations: np.ndarray
    dones: np.ndarray  # terminated or truncated
    use_agent: np.ndarray  # Eq. 4.2's draw: True where the agent acted, False where MS did
    truncated_final: dict = field(default_factory=dict)  # {(t, i): final obs} where a time limit cut
    last_obs: np.ndarray | None = None  # the state after the last step


def collect_rollout(envs, agent, acting_ms, ms_dataset, reward_scaler, run, std, args, ms_rng, writer=None):
    """Alg. 1's loop body for T steps of N envs: pick a policy, act, step, store (acting_ms: MS if active)."""
    T, N = args.num_steps, len(envs)
    # A threshold given as --ms-threshold is fixed: it wins over dynamic mode, as over every other source
    dynamic = ms_dataset is not None and args.ms_threshold is None and args.ms_threshold_mode == "dynamic"
    # Fig. 2's eps from the main generator, all T steps' in one call (CleanRL draws each step's at that step)
    noise = torch.randn((T, N, agent.act_dim)).numpy()
    draw_std = std.numpy() if torch.is_tensor(std) else std  # a learned std is a tensor: make it numpy
    acting = acting_ms is not None
    use_agent = np.ones((T, N), bool)  # the agent draws every action while MS is inactive
    if acting:  # Eq. 4.2: the drawing policy per env and step, from MS's own generator
        use_agent = (torch.rand((T, N), generator=ms_rng) < args.ms_p).numpy()
    r = Rollout(
        obs=np.zeros((T, N, agent.obs_dim), np.float32),
        actions=np.zeros((T, N, agent.act_dim), np.float32),
        rewards=np.zeros((T, N)),
        terminations=np.zeros((T, N), bool),
        dones=np.zeros((T, N), bool),
        use_agent=use_agent,
    )
    agent_policy = numpy_policy(agent.actor_mean, agent.obs_norm)
    ms_policy = numpy_policy(acting_ms, agent.obs_norm) if acting else None
    ms_draws = ~use_agent.all(axis=1)  # the steps where MS draws for at least one env
    for step in range(T):
        r.obs[step] = run.next_obs
        mean = agent_policy(r.obs[step])
        if acting and ms_draws[step]:  # speed code: MS's mean only at those steps (12 us a step saved)
            mean = np.where(use_agent[step][:, None], mean, ms_policy(r.obs[step]))
        # Alg. 1: action <- pi(action | state), a = mu(s) + std * eps (Fig. 2)
        action = mean + draw_std * noise[step]
        r.actions[step] = action
        policy_action = np.clip(action, -1.0, 1.0)
        if ms_dataset is not None:  # each env's episode in progress, clipped actions (detail 5)
            ms_dataset.record(run.next_obs, policy_action)
        env_action = to_env_action(policy_action, agent.low, agent.high)
        run.next_obs, reward, term, trunc, final_obs = step_envs(envs, env_action)
        done = term | trunc
        r.rewards[step] = reward_scaler(reward, done) if reward_scaler else reward
        r.terminations[step] = term
        r.dones[step] = done
        run.ep_return += reward
        run.ep_length += 1
        for i in final_obs:  # the envs whose episode ended in this step
            if trunc[i] and not term[i]:  # a time limit: keep the final state to bootstrap its value
                r.truncated_final[(step, i)] = final_obs[i]
            run.returns.append(run.ep_return[i])
            if writer:  # at step global_step + i: two episodes that end in the same step get distinct points
                writer.add_scalar("charts/episodic_return", run.ep_return[i], run.global_step + i)
                writer.add_scalar("charts/episodic_length", run.ep_length[i], run.global_step + i)
            if ms_dataset is not None:
                if dynamic:  # Sec. 10: Eq. 5.1 on this run's best so far; drop what is below (detail 8)
                    run.threshold = threshold_ms(max(run.returns), args.ms_threshold_factor)
                    ms_dataset.drop_below(run.threshold)
                # Alg. 1: if sum_rewards >= threshold_MS then Dataset_MS <- (states, actions)
                ms_dataset.end_episode(i, run.ep_return[i], run.threshold)
            run.ep_return[i] = 0.0
            run.ep_length[i] = 0
        run.global_step += N
    r.last_obs = run.next_obs
    return r


@torch.no_grad()
def prepare_batch(agent, acting_ms, rollout, std, log_std, args):
    """The rollout as flat tensors with values, GAE and the behaviour policy, in one batched pass; std and
    log_std: the rollout's."""
    T, N = rollout.rewards.shape

    def flat_tensor(x, *shape):
        return torch.as_tensor(x.reshape(*shape), dtype=torch.float32)

    def value_of(raw_obs):
        nobs = agent.obs_norm(flat_tensor(raw_obs, -1, agent.obs_dim))
        return agent.critic(nobs).double().numpy()[:, 0]  # float64, as GAE's rewards

    b = {
        "obs": flat_tensor(rollout.obs, T * N, -1),
        "actions": flat_tensor(rollout.actions, T * N, -1),
        "ms_drawn": torch.from_numpy(~rollout.use_agent.reshape(T * N)),
        "std": std,  # Fig. 2: the std that drew the rollout, the behaviour policy's
        "log_std": log_std,
    }
    b["nobs"] = agent.obs_norm(b["obs"])  # the normaliser stays frozen through the update
    agent_mean = agent.actor_mean(b["nobs"])
    values = value_of(rollout.obs).reshape(T, N)
    # V of the state each step reached: the next step's, V(final obs) on truncation, 0 on termination
    next_values = np.concatenate([values[1:], value_of(rollout.last_obs)[None]])
    if rollout.truncated_final:
        final_values = value_of(np.stack(list(rollout.truncated_final.values())))
        for (t, i), v in zip(rollout.truncated_final, final_values):
            next_values[t, i] = v
    next_values[rollout.terminations] = 0.0
    # GAE (Schulman et al.), as in PPO
    advantages, returns = compute_gae(
        rollout.rewards, values, next_values, rollout.dones, args.gamma, args.gae_lambda
    )
    b["advantages"] = flat_tensor(advantages, -1)
    b["returns"] = flat_tensor(returns, -1)
    b["values"] = flat_tensor(values, -1)
    # Eq. 4.3: the denominator, the behaviour policy's density (PPO's old policy while MS is off), from the
    # stored actions and the rollout's nets (CleanRL stores it as it samples); behavior_mean: penalty_mean_gap
    if acting_ms is None:
        b["behavior_lp"] = gaussian_logprob(b["actions"], agent_mean, std, log_std)
        b["behavior_mean"] = agent_mean
    else:
        ms_mean = acting_ms(b["nobs"])
        b["behavior_lp"] = behavior_logprob(
            b["actions"], agent_mean, ms_mean, std, log_std, args.ms_p, ~b["ms_drawn"], args.behavior_logprob
        )
        b["behavior_mean"] = torch.where(b["ms_drawn"][:, None], ms_mean, agent_mean)
    return b


def minibatch_loss(agent, ms, b, idx, ms_nobs, ms_actions, ms_idx, args):
    """Eq. 3.4 with the ratio of Eq. 4.3-4.4 on minibatch `idx` of the batch, plus Eq. 4.1's MS loss on pairs
    `ms_idx` of Dataset_MS (ms None: no MS update). Returns (loss, pg_loss, v_loss, ms_loss, log_ratio)."""
    nobs = b["nobs"][idx]
    new_mean = agent.actor_mean(nobs)
    new_value = agent.critic(nobs).view(-1)
    # The ratio's numerator: with Table 1's std, the rollout's std; with a learned std, the std being
    # trained. The denominator (b["behavior_lp"]) always has the rollout's
    std, log_std = b["std"], b["log_std"]
    if agent.actor_logstd is not None:
        std, log_std = agent.actor_logstd.exp(), agent.actor_logstd
    new_logprob = gaussian_logprob(b["actions"][idx], new_mean, std, log_std)
    mb_advantages = b["advantages"][idx]
    if args.norm_adv:
        mb_advantages = (mb_advantages - mb_advantages.mean()) / (mb_advantages.std() + 1e-8)
    # Eq. 4.3-4.4: clipped surrogate with the ratio against the behaviour policy
    pg_loss, log_ratio = clipped_policy_loss(
        new_logprob, b["behavior_lp"][idx], mb_advantages, args.clip_coef
    )
    v_loss = value_loss(new_value, b["values"][idx], b["returns"][idx], args.clip_coef, args.clip_vloss)
    # Eq. 3.4; its entropy S is a constant with a fixed std (no gradient), kept in the loss (detail 1)
    loss = pg_loss - args.ent_coef * entropy_of(log_std, agent.act_dim) + args.vf_coef * v_loss
    if args.penalty_coef:  # Eq. 4.5's penalty in the loss only if --penalty-coef > 0
        loss = loss + args.penalty_coef * penalty(new_mean, b["actions"][idx])
    ms_loss = None
    if ms is not None:  # Eq. 4.1, Alg. 1's update(MS, Dataset_MS): MSE to the stored actions (detail 5)
        ms_loss = ((ms(ms_nobs[ms_idx]) - ms_actions[ms_idx]) ** 2).mean()
        loss = loss + ms_loss  # disjoint parameters: one backward gives both gradients
    return loss, pg_loss, v_loss, ms_loss, log_ratio


def clip_grad_norms_(param_lists, max_norm):
    """Gradient-norm clipping with a norm per net, the agent's and MS's (CleanRL clips its one net; a joint
    norm would let MS's gradients scale the agent's). Speed code: bit for bit what nn.utils.clip_grad_norm_
    called once per list gives, in a third of its torch calls (the plain form slows an eager run by 4%)."""
    grads = [[p.grad for p in params] for params in param_lists]
    norms = torch._foreach_norm([g for net_grads in grads for g in net_grads], 2.0)
    start = 0
    for net_grads in grads:
        total_norm = torch.linalg.vector_norm(torch.stack(norms[start : start + len(net_grads)]), 2.0)
        torch._foreach_mul_(net_grads, torch.clamp(max_norm / (total_norm + 1e-6), max=1.0))
        start += len(net_grads)


def minibatch_step(agent, ms, optimizer, param_lists, b, idx, ms_batch, args):
    """A step of update(): minibatch_loss, its gradient, a norm clip per net (param_lists), Adam."""
    loss, *parts = minibatch_loss(agent, ms, b, idx, *ms_batch, args)
    optimizer.zero_grad()  # every grad to None
    loss.backward()
    clip_grad_norms_(param_lists, args.max_grad_norm)
    optimizer.step()
    return parts


def update(agent, ms, optimizer, b, ms_dataset, args, ms_rng, step_fn=minibatch_step):
    """Alg. 1: for K epochs, update(agent, Replay) and update(MS, Dataset_MS). Returns the statistics.
    step_fn: minibatch_step, or its compiled form (--compile)."""
    batch_size, act_dim = b["actions"].shape
    minibatch_size = batch_size // args.num_minibatches
    clipped = torch.zeros(2)  # clipped samples drawn by [agent, MS], over all epochs
    train_ms = ms is not None and len(ms_dataset) > 0
    ms_nobs = ms_actions = ms_idx = ms_loss = None
    param_lists = [list(agent.parameters())]
    if train_ms:
        ms_states, ms_actions = ms_dataset.tensors()  # Dataset_MS keeps raw states
        ms_nobs = agent.obs_norm(ms_states)  # normalised like the batch's, by the normaliser of now
        param_lists.append(list(ms.parameters()))
    epochs_run = 0  # all K, unless --target-kl stops them
    for _ in range(args.update_epochs):
        epochs_run += 1
        perm = torch.randperm(batch_size)
        epoch_log_ratio = torch.empty(batch_size)
        for start in range(0, batch_size, minibatch_size):
            idx = perm[start : start + minibatch_size]
            # MS's minibatch: with replacement (Dataset_MS may be smaller), its own generator (detail 6)
            if train_ms:
                ms_idx = torch.randint(len(ms_nobs), (minibatch_size,), generator=ms_rng)
            ms_batch = (ms_nobs, ms_actions, ms_idx)
            pg_loss, v_loss, ms_loss, log_ratio = step_fn(
                agent, ms if train_ms else None, optimizer, param_lists, b, idx, ms_batch, args
            )
            epoch_log_ratio[idx] = log_ratio.detach()
        # The approximate KL by CleanRL's formula, over the whole epoch (CleanRL: over the last minibatch)
        kl, epoch_clipped = ratio_stats(epoch_log_ratio, b["ms_drawn"], args.clip_coef)
        clipped += epoch_clipped
        if args.target_kl is not None and kl > args.target_kl:
            break
    with torch.no_grad():  # Eq. 4.5: penalty, the updated actor's means against the behaviour actions
        actor_mean = agent.actor_mean(b["nobs"])
        l_e, mean_gap = penalty(actor_mean, b["actions"]), penalty(actor_mean, b["behavior_mean"])
    n_ms = int(b["ms_drawn"].sum())
    n_clipped_agent, n_clipped_ms = clipped.tolist()
    agent_samples = epochs_run * (batch_size - n_ms)  # agent-drawn samples over the epochs run
    return {  # the losses: the last minibatch's, as CleanRL logs them
        "policy_loss": pg_loss.item(),
        "value_loss": v_loss.item(),
        "entropy": float(entropy_of(b["log_std"], act_dim)),  # at the std that drew the rollout
        "approx_kl": kl.item(),
        "ms_loss": "" if ms_loss is None else ms_loss.item(),
        "ms_trained": train_ms,
        "penalty": l_e.item(),
        "penalty_mean_gap": mean_gap.item(),
        "ms_drawn": n_ms,
        "ms_sample_fraction": n_ms / batch_size,
        "clipped_agent": n_clipped_agent,
        "clipped_ms": n_clipped_ms,
        "ms_clip_share": n_clipped_ms / max(1.0, n_clipped_agent + n_clipped_ms),  # of the clipped (Table 4)
        "agent_clip_fraction": n_clipped_agent / max(1, agent_samples),  # of the agent's (CleanRL's clipfrac)
    }


@dataclass
class Learner:
    """The nets, their optimizer, Dataset_MS, the reward scaler and MS's generator (the agent draws from the
    global ones); state() and load_state() are resume.pt's part (--resume, after the divider)."""

    agent: Agent
    ms: nn.Sequential | None
    optimizer: torch.optim.Optimizer
    ms_dataset: MSDataset | None
    reward_scaler: RewardScaler | None
    ms_rng: torch.Generator
    step_fn: object = minibatch_step  # or its compiled form (--compile)

    def state(self):
        """resume.pt's learner: every weight, moment, statistic and generator (not episodes in progress)."""
        scaler = self.reward_scaler
        return {
            "agent": self.agent.state_dict(),  # with the observation normaliser
            "ms": None if self.ms is None else self.ms.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "ms_dataset": None if self.ms_dataset is None else list(self.ms_dataset.episodes),
            "reward_scaler": None if scaler is None else (scaler.mean, scaler.var, scaler.count),
            "rng": (random.getstate(), np.random.get_state(), torch.get_rng_state(), self.ms_rng.get_state()),
        }

    def load_state(self, state):
        self.agent.load_state_dict(state["agent"])
        self.optimizer.load_state_dict(state["optimizer"])
        if self.ms is not None:
            self.ms.load_state_dict(state["ms"])
            self.ms_dataset.episodes = deque(state["ms_dataset"])
            self.ms_dataset.num_pairs = sum(len(states) for _, states, _ in self.ms_dataset.episodes)
        if self.reward_scaler is not None:
            self.reward_scaler.mean, self.reward_scaler.var, self.reward_scaler.count = state["reward_scaler"]
        python_rng, numpy_rng, torch_rng, ms_rng = state["rng"]
        random.setstate(python_rng)
        np.random.set_state(numpy_rng)
        torch.set_rng_state(torch_rng)
        self.ms_rng.set_state(ms_rng)


def make_learner(args, obs_dim, act_dim, low, high):
    """Seeding, then the agent, MS, their Adam, Dataset_MS and the reward scaler (detail 6)."""
    # The agent draws from the global generators, everything MS adds from ms_rng
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.set_num_threads(args.torch_threads)
    ms_rng = torch.Generator().manual_seed(args.seed + MS_SEED_OFFSET)
    agent = Agent(obs_dim, act_dim, args.norm_obs, low, high, args.std_mode == "learned")
    ms = None
    params = list(agent.parameters())
    if args.ms:  # MS: the actor's architecture (Sec. 4), its weights drawn from ms_rng
        # nn.Linear's constructor draws a default init from the main generator before make_mlp replaces
        # it; fork_rng puts the main generator back, so PPO and PPO_MS of one seed draw the same numbers
        with torch.random.fork_rng(devices=[]):
            ms = make_mlp(obs_dim, act_dim, 0.01, tanh_out=True, generator=ms_rng)
        params += list(ms.parameters())
    # One Adam for both: Adam works per parameter, so it is two Adams at one learning rate
    optimizer = torch.optim.Adam(params, lr=args.learning_rate, eps=1e-5, fused=True)  # fused: one kernel
    ms_dataset = None if ms is None else MSDataset(args.ms_dataset_size, args.num_envs)
    reward_scaler = RewardScaler(args.num_envs, args.gamma) if args.norm_reward else None
    return Learner(agent, ms, optimizer, ms_dataset, reward_scaler, ms_rng)


# Logging only: progress.csv's columns after global_step and episodic_return, by TensorBoard group
TAG_GROUPS = {
    "charts": "std sps learning_rate",
    "losses": "policy_loss value_loss entropy approx_kl agent_clip_fraction penalty penalty_mean_gap",
    "ms": "ms_active ms_threshold ms_dataset_pairs ms_loss ms_sample_fraction ms_clip_share",
}
# A column's tag: its group, then its name without "ms_" (ms_loss: ms/loss; penalty: losses/penalty)
TAGS = {k: f"{group}/{k.removeprefix('ms_')}" for group, keys in TAG_GROUPS.items() for k in keys.split()}
TAGS["sps"] = "charts/SPS"


def run_iteration(iteration, num_iterations, envs, learner, run, args, writer):
    """One iteration of Alg. 1: the mixture's rollout, then agent's and MS's update; its progress.csv row."""
    tick = time.time()
    agent, ms, ms_dataset = learner.agent, learner.ms, learner.ms_dataset
    remaining = 1.0 - (iteration - 1.0) / num_iterations if args.anneal_lr else 1.0  # linear, to 0
    lr = args.learning_rate * remaining
    learner.optimizer.param_groups[0]["lr"] = lr  # one group holds agent and MS
    # Fig. 2: one std for agent and MS through the rollout: Table 1's, set by env steps (detail 4), or with
    # --std-mode learned the agent's own as it is at the rollout's start (a tensor, a std per action dim)
    fixed = agent.actor_logstd is None
    std = std_schedule(run.global_step, *std_params(args)) if fixed else agent.actor_logstd.detach().exp()
    log_std = math.log(std) if fixed else agent.actor_logstd.detach().clone()
    # Alg. 1 "check model-support conditions": Dataset_MS non-empty and MS trained (Sec. 5). MS trains (ms,
    # in update) from the first update that finds an episode in Dataset_MS; it acts (acting_ms, here) from
    # the iteration after, and then stays active (detail 7)
    ms_active = run.ms_trained
    if ms_active and run.ms_active_from is None:
        run.ms_active_from = run.global_step
    acting_ms = ms if ms_active else None
    # Alg. 1, phase 1: act with the mixture, step, store the replay buffer and Dataset_MS
    episodes_before = len(run.returns)
    rollout = collect_rollout(
        envs, agent, acting_ms, ms_dataset, learner.reward_scaler, run, std, args, learner.ms_rng, writer
    )
    run.seconds["rollout"] += time.time() - tick
    tick = time.time()
    # Alg. 1, phase 2: K epochs of update(agent, Replay) and update(MS, Dataset_MS)
    batch = prepare_batch(agent, acting_ms, rollout, std, log_std, args)
    stats = update(agent, ms, learner.optimizer, batch, ms_dataset, args, learner.ms_rng, learner.step_fn)
    run.ms_trained = run.ms_trained or stats["ms_trained"]
    agent.obs_norm.update(batch["obs"])  # once per iteration, after the update (detail 3)
    run.seconds["update"] += time.time() - tick
    if ms_active:
        run.actions_since_active += rollout.rewards.size  # the rollout's T * N actions
        run.ms_drawn += stats["ms_drawn"]
        run.clipped += stats["clipped_agent"] + stats["clipped_ms"]
        run.clipped_ms += stats["clipped_ms"]
    returns = run.returns[episodes_before:]
    return {
        "global_step": run.global_step,
        "episodic_return": np.mean(returns) if returns else "",
        "std": std if fixed else float(std.mean()),  # learned: the mean over the action's dims
        "sps": int(run.global_step / sum(run.seconds.values())),
        "learning_rate": lr,
        "ms_active": int(ms_active),
        "ms_threshold": run.threshold,
        "ms_dataset_pairs": 0 if ms_dataset is None else len(ms_dataset),
        **{k: stats[k] for k in TAGS if k in stats},  # update()'s statistics that progress.csv logs
    }


# ----------------------------------------------------------------------------- noisy testing (Sec. 7)
def evaluate(agent, env_id, episodes, noise, seed, video_dir=None, video_episodes=0):
    """Sec. 7: the agent (MS dropped) acts on noisy states; episode k starts from reset(seed + k) and
    is filmed to video_dir when k < video_episodes (detail 12). Returns (returns, lengths)."""
    rng = np.random.default_rng(seed)
    render = {"render_mode": "rgb_array"} if video_dir else {}
    if video_dir and env_id.split("-")[0] in TRACKING_CAMERA:
        render["camera_name"] = "track"
    env = gym.make(env_id, **render)
    returns, lengths = [], []
    for k in range(episodes):
        obs, _ = env.reset(seed=seed + k)
        frames = []
        episode_return = 0.0
        episode_length = 0
        done = False
        while not done:
            if video_dir and k < video_episodes:  # the frame of the state acted on
                frames.append(env.render())
            action = agent.act(perturb_state(obs[None], rng, noise))[0]
            obs, reward, term, trunc, _ = env.step(action)
            episode_return += float(reward)
            episode_length += 1
            done = term or trunc
        returns.append(episode_return)
        lengths.append(episode_length)
        if frames:  # named by the episode's row in eval.csv
            import imageio.v2 as imageio  # only here: --capture-video's own dependency

            os.makedirs(video_dir, exist_ok=True)
            path = os.path.join(video_dir, f"episode-{k}.mp4")
            imageio.mimwrite(path, frames, fps=env.metadata["render_fps"], macro_block_size=1)
            print(f"  {path}: return {episode_return:.2f}, {len(frames)} steps")
    env.close()
    return returns, lengths


# ============ The method ends here. Below: the run around it (flags, records, --compile, --resume, console)


# ----------------------------------------------------------------------------- flags and their checks
@dataclass
class Args:
    # --- the run
    exp_name: str | None = None  # the experiment's name, in the default run name; None: ppo_ms (--no-ms: ppo)
    seed: int = 1  # seed of torch, numpy and the envs; MS uses its own generator seeded from it
    torch_threads: int = 1  # torch CPU threads (1 is fastest for nets this small on 2 cores)
    compile: bool = False  # torch.compile each update step (faster once warm; needs a C++ compiler)
    output_dir: str = "runs"  # folder of run folders; progress.csv's row of an iteration: the step it ends at
    run_name: str | None = None  # run folder name; None: {env_id}__{exp_name}__{seed}__{unix time}
    progress: bool = True  # show a progress bar
    resume: str | None = None  # a run folder: continue its run from its resume.pt, with its own flags
    save_every: int = 100  # iterations between resume.pt snapshots (also written at Ctrl-C or SIGTERM)
    env_id: str | None = None  # gymnasium id, Box actions; None: Hopper-v4 (--eval-only: the saved env)
    # --- PPO (CleanRL's defaults where the paper is silent)
    total_timesteps: int = 5_000_000  # env steps of training, the paper's 5M (spent in whole rollouts)
    learning_rate: float = 3e-4  # Adam learning rate of the agent and of MS
    num_envs: int = 1  # parallel envs
    num_steps: int = 2048  # steps per env per rollout
    anneal_lr: bool = True  # anneal the learning rate linearly to 0
    gamma: float = 0.99  # discount factor
    gae_lambda: float = 0.95  # GAE lambda (1.0 gives Monte-Carlo returns minus the value)
    num_minibatches: int = 32  # minibatches per epoch
    update_epochs: int = 10  # epochs K per update
    norm_adv: bool = True  # normalise advantages per minibatch
    clip_coef: float = 0.2  # PPO clip epsilon (Eq. 3.2, 4.4)
    clip_vloss: bool = True  # clip the value loss as CleanRL does
    ent_coef: float = 0.01  # entropy weight c2 (Eq. 3.4; a constant when the std is fixed)
    vf_coef: float = 0.5  # value loss weight c1 (Eq. 3.4), on 0.5 * MSE: an effective 0.25 (detail 2)
    max_grad_norm: float = 0.5  # gradient-norm clip of the agent and of MS
    target_kl: float | None = None  # stop the epochs early past this approximate KL; None: never
    norm_obs: bool = True  # normalise observations by running statistics kept inside the model
    norm_reward: bool = True  # scale rewards by the running std of the discounted return
    # --- the std: Table 1's fixed schedule, or learned
    std_mode: Literal["fixed", "learned"] = "fixed"  # learned: a state-independent log-std, as CleanRL's PPO
    std_preset: Literal["standard", "greedy"] = "standard"  # std schedule of Table 1
    std_init: float | None = None  # initial std; None: the preset's
    std_decay_rate: float | None = None  # std decrement per decay period; None: the preset's
    std_decay_freq: int | None = None  # env steps per decay period; None: the preset's
    std_min: float | None = None  # minimum std; None: the preset's
    # --- Model-Support
    ms: bool = True  # use Model-Support (--no-ms: plain PPO); "active from step S": from row S's next rollout
    ms_p: float = 0.95  # probability p that the agent, not MS, draws an action (Eq. 4.2)
    ms_threshold_factor: float = 0.8  # factor in [0, 1) of Eq. 5.1: threshold = best - (1 - factor) * |best|
    ms_threshold: float | None = None  # absolute threshold_MS, which wins over every other source
    ppo_best_return: str | None = None  # Eq. 5.1's PPO best: number or PPO run folder; None: the table
    ms_threshold_mode: Literal["fixed", "dynamic"] = "fixed"  # dynamic: Eq. 5.1 on this run's best so far
    ms_dataset_size: int = 200_000  # Dataset_MS bound in state-action pairs (FIFO over whole episodes)
    behavior_logprob: Literal["mixture", "selected"] = "mixture"  # Eq. 4.3: mixture density or drawer's
    penalty_coef: float = 0.0  # weight of Eq. 4.5's penalty in the loss (0: logged only)
    # --- the test (Sec. 7) and the saved agent
    eval_episodes: int = 10  # test episodes after training (the paper uses 500; 0: no test)
    eval_noise: Literal["none", "add", "mul", "mixed"] = "mixed"  # Sec. 7; none: the clean test, eval_clean.*
    eval_seed: int = 12345  # seed of the test's envs and noise
    eval_only: bool = False  # only test the agent of --checkpoint
    checkpoint: str | None = None  # agent.pt, or its run folder, to test with --eval-only
    overwrite: bool = False  # replace a run's records, or a test record (eval*.json), that exists already
    save_best: bool = False  # also keep agent_best.pt, the agent at its best 10-episode training return
    capture_video: bool = False  # record episodes of the test to <run>/videos/ as mp4
    video_episodes: int = 3  # how many of the test's episodes --capture-video records


class UsageError(Exception):
    """Bad input: main() prints `error: <message>` and exits with code 2."""


def spaces_of(env_id):
    """(obs_dim, act_dim, low, high) of a Box-action env, or a UsageError."""
    try:
        env = gym.make(env_id)
    except Exception as e:  # gymnasium raises several types for ids and missing extras
        raise UsageError(f"cannot make env {env_id!r} ({type(e).__name__}: {e}); try Hopper-v4") from None
    act, obs = env.action_space, env.observation_space
    env.close()
    if not isinstance(act, gym.spaces.Box) or not isinstance(obs, gym.spaces.Box) or len(obs.shape) != 1:
        raise UsageError(
            f"{env_id} has action space {act} and observation space {obs}; "
            "PPO_MS needs Box actions and flat Box observations (e.g. Hopper-v4)"
        )
    low, high = act.low.astype(np.float64), act.high.astype(np.float64)
    if np.all(low == -1.0) and np.all(high == 1.0):  # the policy's own [-1, 1]: no rescaling
        low = high = None
    return obs.shape[0], act.shape[0], low, high


STD_FLAGS = ("--std-preset", "--std-init", "--std-decay-rate", "--std-decay-freq", "--std-min")  # Table 1's
# Each float flag must be finite; these flags must also lie in their interval, "[" and "]" closed ends
POSITIVE_FLAGS = (
    "total_timesteps num_envs num_steps num_minibatches update_epochs ms_dataset_size torch_threads "
    "video_episodes save_every learning_rate clip_coef max_grad_norm target_kl"
).split()
INTERVALS = {
    "gamma": "(0, 1]",
    "ms_threshold_factor": "[0, 1)",
    **dict.fromkeys(["gae_lambda", "ms_p"], "[0, 1]"),
    **dict.fromkeys(["ent_coef", "vf_coef", "penalty_coef", "eval_episodes"], "[0, inf)"),
    **dict.fromkeys(POSITIVE_FLAGS, "(0, inf)"),
}


def check_args(args, argv=()):  # argv: the command line, where a flag counts as given
    for f in fields(args):
        value = getattr(args, f.name)
        flag = "--" + f.name.replace("_", "-")
        if isinstance(value, float) and not math.isfinite(value):
            raise UsageError(f"{flag} must be a finite number, got {value}")
        if f.name not in INTERVALS or value is None:
            continue
        interval = INTERVALS[f.name]
        low, high = (float(end) for end in interval[1:-1].split(","))
        above_low = low <= value if interval[0] == "[" else low < value
        below_high = value <= high if interval[-1] == "]" else value < high
        if not (above_low and below_high):
            raise UsageError(f"{flag} must lie in {interval}, got {value}")
    if args.env_id is not None and not args.env_id.strip():
        raise UsageError("--env-id is empty: pass a gymnasium id, such as Hopper-v4")
    if (name := args.run_name) is not None and (not name.strip() or name == ".." or Path(name).name != name):
        raise UsageError(f"--run-name {name!r} must name one folder; --output-dir gives where it goes")
    if args.std_mode == "learned" and (given := {a.split("=")[0] for a in argv} & set(STD_FLAGS)):
        raise UsageError(f"{' '.join(sorted(given))} set Table 1's fixed std: drop with --std-mode learned")
    std_init, decay_rate, decay_freq, std_min = std_params(args)
    if std_min <= 0 or std_init < std_min or decay_rate < 0 or decay_freq <= 0:
        raise UsageError("the std schedule needs std_init >= std_min > 0, decay_rate >= 0, decay_freq > 0")
    batch_size = args.num_envs * args.num_steps
    if batch_size % args.num_minibatches:
        raise UsageError(f"--num-minibatches must divide num_envs * num_steps ({batch_size})")
    if args.eval_only and not (args.checkpoint and args.eval_episodes):
        raise UsageError("--eval-only needs --checkpoint PATH/agent.pt and a positive --eval-episodes")
    if args.resume and args.eval_only:
        raise UsageError("--resume continues a training run; --eval-only tests an agent: pass one of them")
    if args.checkpoint and not args.eval_only:
        raise UsageError("--checkpoint is read only with --eval-only (training always starts from scratch)")
    if not args.eval_only and args.total_timesteps < batch_size:
        raise UsageError("--total-timesteps must cover one rollout (num_envs * num_steps)")


def fixed_threshold(args):
    """Sec. 5.1: (threshold_MS, where it came from), first match wins; None in dynamic mode. Eq. 5.1's PPO
    best: --ppo-best-return (a number, or a PPO run's folder or summary.json), else the built-in table."""
    factor, given = args.ms_threshold_factor, args.ppo_best_return
    if args.ms_threshold is not None:
        return args.ms_threshold, f"{args.ms_threshold:g} (--ms-threshold)"
    if args.ms_threshold_mode == "dynamic":
        return None, f"dynamic, Eq. 5.1 with factor {factor:g} on this run's best episode so far"
    best, source = REFERENCE_BEST_RETURNS.get(args.env_id, math.nan), "the built-in table"
    if given is not None:
        path = os.path.join(given, "summary.json") if os.path.isdir(given) else given
        try:
            if os.path.exists(path):
                best, source = float(json.loads(Path(path).read_text())["best_return"]), path
            else:
                best, source = float(given), "--ppo-best-return"
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise UsageError(
                f"--ppo-best-return {given!r} is neither a number nor a run folder or summary.json "
                f"with a best_return ({type(e).__name__})"
            ) from None
    if not math.isfinite(best):
        raise UsageError(
            f"no finite PPO best return for {args.env_id} from {source}: add --ppo-best-return R or a PPO "
            "run's folder, --ms-threshold T, --ms-threshold-mode dynamic or --no-ms"
        )
    threshold = threshold_ms(best, factor)
    return threshold, f"{threshold:.1f}, Eq. 5.1 with factor {factor:g} on PPO's best {best:g} ({source})"


# ----------------------------------------------------------------------------- records
def code_version():
    """The sha256 of this file and, in a git checkout, its commit: stamped on every run record."""
    commit = None
    if shutil.which("git"):
        here = os.path.dirname(os.path.abspath(__file__))
        git = subprocess.run(["git", "-C", here, "rev-parse", "HEAD"], capture_output=True, text=True)
        commit = git.stdout.strip() or None
    return {"code_sha256": hashlib.sha256(Path(__file__).read_bytes()).hexdigest(), "git_commit": commit}


def machine():
    """The CPU, OS and library versions a record was made on: floats differ from one machine to another."""
    cpuinfo = Path("/proc/cpuinfo").read_text() if os.path.isfile("/proc/cpuinfo") else ""  # Linux names it
    models = [line.split(":", 1)[1].strip() for line in cpuinfo.splitlines() if line.startswith("model name")]
    found = {"cpu": models[0] if models else platform.processor(), "cores": os.cpu_count()}
    found.update(os=platform.platform(), python=platform.python_version())
    found.update({name: version(name) for name in ("torch", "numpy", "gymnasium", "mujoco", "box2d")})
    return {**found, "torch_threads": torch.get_num_threads()}


def atomic_save(write, path):
    """Write to a temporary file, then rename: a crash never leaves half a file, nor a stop a .tmp (Ctrl-C
    raises here, and SIGTERM too: main makes it an exit). A kill -9 can leave one: remove_leftovers."""
    try:
        write(f"{path}.tmp")
        os.replace(f"{path}.tmp", path)
    except BaseException:
        Path(f"{path}.tmp").unlink(missing_ok=True)
        raise


def remove_leftovers(run_dir):
    """--resume and --overwrite: the .tmp files a kill -9 in atomic_save left (never a record)."""
    for leftover in Path(run_dir).glob("*.tmp"):
        leftover.unlink()


def save_json(obj, path):
    atomic_save(lambda tmp: Path(tmp).write_text(json.dumps(obj, indent=2)), path)


def save_agent(path, agent, ms, args):
    low, high = (None if bound is None else bound.tolist() for bound in (agent.low, agent.high))
    ckpt = dict(agent=agent.state_dict(), args=asdict(args), obs_dim=agent.obs_dim, act_dim=agent.act_dim)
    ckpt.update(low=low, high=high)
    if ms is not None:
        ckpt["ms"] = ms.state_dict()
    ckpt.update(code_version())
    atomic_save(lambda tmp: torch.save(ckpt, tmp), path)


def load_agent(path):
    """(agent, checkpoint dict) from an agent.pt, or a UsageError; agent.act(obs) gives the env's action."""
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
        low, high = (None if ckpt.get(k) is None else np.array(ckpt[k]) for k in ("low", "high"))
        learned = ckpt["args"].get("std_mode", "fixed") == "learned"  # an agent.pt older than the mode: fixed
        agent = Agent(ckpt["obs_dim"], ckpt["act_dim"], ckpt["args"]["norm_obs"], low, high, learned)
        agent.load_state_dict(ckpt["agent"])
    except Exception as e:  # torch's own message runs to hundreds of characters: its type says enough
        raise UsageError(f"cannot load {path!r}: not an agent.pt of ppo_ms.py ({type(e).__name__})") from None
    return agent.eval(), ckpt


def run_evaluation(agent, args, env_id, run_dir, trained_by=None):
    """Table 3: the test's statistics into eval.json, every episode into eval.csv (eval_clean.* without
    noise); `trained_by`, the sha256 of the ppo_ms.py that trained the agent, beside this one's."""
    start = time.time()
    video_dir = os.path.join(run_dir, "videos") if args.capture_video else None
    try:
        returns, lengths = evaluate(
            agent, env_id, args.eval_episodes, args.eval_noise, args.eval_seed, video_dir, args.video_episodes
        )
    except Exception as e:  # no GL backend or no video writer: MuJoCo and imageio raise several types
        if not video_dir:
            raise
        sys.unraisablehook = lambda failure: None  # the failed renderer's __del__ raises again at exit
        raise UsageError(
            f"--capture-video failed ({type(e).__name__}: {e}); MuJoCo renders offscreen with "
            f"MUJOCO_GL=egl or osmesa (now {os.environ.get('MUJOCO_GL')})"
        ) from None
    r = np.array(returns)
    stats = {"env_id": env_id, "episodes": len(r), "noise": args.eval_noise}
    stats.update(mean=r.mean(), std=r.std(), median=np.median(r), max=r.max(), min=r.min())
    stats.update(eval_seed=args.eval_seed, wall_s=round(time.time() - start, 2), **code_version())
    stats.update(trained_code_sha256=trained_by, machine=machine())
    test = "clean" if args.eval_noise == "none" else "noisy"
    name = os.path.join(run_dir, "eval_clean" if test == "clean" else "eval")
    os.makedirs(run_dir, exist_ok=True)  # only now, with a record to write: a failed test leaves no folder
    rows = [("episode", "return", "length"), *zip(range(len(r)), map(repr, returns), lengths)]
    with open(name + ".csv", "w", newline="") as f:
        csv.writer(f).writerows(rows)
    save_json(stats, name + ".json")
    wall_s = stats["wall_s"]
    print(f"{test} test of {env_id}: {len(r)} episodes, noise {args.eval_noise}, {wall_s} s, {name}.json")
    for key in ("mean", "std", "median", "max", "min"):
        print(f"  {key:<7}{stats[key]:>12.2f}")
    return stats


def evaluate_checkpoint(args):
    """--eval-only: test a saved agent (a run folder: its agent.pt), on its env unless --env-id is given."""
    path = os.path.join(args.checkpoint, "agent.pt") if os.path.isdir(args.checkpoint) else args.checkpoint
    if not os.path.isfile(path):
        raise UsageError(f"checkpoint {path!r} does not exist")
    agent, ckpt = load_agent(path)
    env_id = args.env_id or ckpt["args"]["env_id"]
    obs_dim, act_dim, agent.low, agent.high = spaces_of(env_id)
    if (obs_dim, act_dim) != (agent.obs_dim, agent.act_dim):
        raise UsageError(
            f"the checkpoint has observation/action sizes {agent.obs_dim}/{agent.act_dim}, "
            f"{env_id} has {obs_dim}/{act_dim}: pass the env it was trained on"
        )
    trained_by = ckpt.get("code_sha256")  # the ppo_ms.py that trained it; older agents: in summary.json
    summary = Path(os.path.dirname(path), "summary.json")
    if trained_by is None and summary.is_file():
        trained_by = json.loads(summary.read_text()).get("code_sha256")
    # A new folder by default, so a committed agent's record stays; the study tooling names the agent's
    trained_run = os.path.basename(os.path.dirname(os.path.abspath(path)))
    run_dir = os.path.join(args.output_dir, args.run_name or f"{trained_run}__test__{int(time.time())}")
    record = os.path.join(run_dir, "eval_clean.json" if args.eval_noise == "none" else "eval.json")
    if os.path.exists(record) and not args.overwrite:
        raise UsageError(f"{record} exists: pass --overwrite to replace it, or test into another folder")
    if args.overwrite:
        remove_leftovers(run_dir)
    torch.set_num_threads(args.torch_threads)  # --compile has nothing to compile here: one state at a time
    return run_evaluation(agent, args, env_id, run_dir, trained_by)


# ----------------------------------------------------------------------------- --compile
class StepNets(nn.ModuleDict):  # {"agent", "ms"} as one module, its forward minibatch_loss: functional_call's
    def forward(self, *inputs):  # torch.func.grad's aux holds tensors only: no ms_loss without MS
        loss, *parts = minibatch_loss(self["agent"], self["ms"], *inputs)
        return loss, [part for part in parts if part is not None]


def functional_step(nets, params, states, b, idx, ms_batch, numbers, args):
    """minibatch_step on {name: parameter} and {name: Adam's state}, in place; numbers: lr, betas, eps"""
    lr, beta1, beta2, eps = numbers
    grads, (pg_loss, v_loss, *ms_loss, log_ratio) = torch.func.grad(
        lambda named: torch.func.functional_call(nets, named, (b, idx, *ms_batch, args)), has_aux=True
    )(params)
    by_net = [[g for k, g in grads.items() if k.split(".")[0] == net] for net in ("agent", "ms")]
    for net_grads in filter(None, by_net):  # clip_grad_norms_ (a norm a net) with inductor's own norms
        norm = torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(g) for g in net_grads]))
        torch._foreach_mul_(net_grads, torch.clamp(args.max_grad_norm / (norm + 1e-6), max=1.0))
    for name, grad in grads.items():  # Adam, as fused torch.optim.Adam computes it
        step, exp_avg, exp_avg_sq = (states[name][k] for k in ("step", "exp_avg", "exp_avg_sq"))
        step.add_(1)
        exp_avg.lerp_(grad, 1 - beta1)
        exp_avg_sq.mul_(beta2).addcmul_(grad, grad, value=1 - beta2)
        bias1, bias2 = (1 - beta ** step.double() for beta in (beta1, beta2))  # in float64, as Adam's
        params[name].sub_(lr / bias1 * exp_avg / (exp_avg_sq.sqrt() / bias2.sqrt() + eps))
    return pg_loss, v_loss, ms_loss[0] if ms_loss else None, log_ratio


class CompiledStep:
    """update()'s step_fn under --compile: functional_step compiled, one call a minibatch step (eager's is a
    dozen, each with its dispatch), on the run's parameters and optimizer state as they are at each call.
    Warmed up on a copy of the learner (a failure: a UsageError); if dynamo gives up later, one line says so
    and minibatch_step goes on. `calls` counts the compiled steps."""

    def __init__(self, args, learner):
        print("--compile: warming up torch.compile on a copy of the nets ...", flush=True)
        start = time.time()
        # fullgraph: a graph break is an error; cpp_wrapper: the graph's calls from C++ (an update 7% faster)
        self.compiled = torch.compile(functional_step, fullgraph=True, options={"cpp_wrapper": True})
        self.pair, self.batch, self.calls, batch_size = None, None, 0, args.num_envs * args.num_steps
        data = torch.Generator().manual_seed(0)
        agent, ms, optimizer = copy.deepcopy((learner.agent, learner.ms, learner.optimizer))  # draws nothing
        obs_dim, act_dim = agent.obs_dim, agent.act_dim
        dims = dict(advantages=(), behavior_lp=(), values=(), returns=(), nobs=(obs_dim,), actions=(act_dim,))
        b = {k: torch.randn(batch_size, *dim, generator=data) for k, dim in dims.items()}
        ms_states, ms_actions = (torch.randn(1000, dim, generator=data) for dim in (obs_dim, act_dim))
        for dataset_tensor in (ms_states, ms_actions):  # Dataset_MS grows: one graph for every size
            torch._dynamo.mark_dynamic(dataset_tensor, 0)
        idx = torch.arange(batch_size // args.num_minibatches)
        ms_batch = (ms_states, ms_actions, idx.clone())  # a clone: dynamo would guard on one idx twice
        b.update(std=0.5, log_std=math.log(0.5))  # a rollout's std
        try:  # without MS (PPO, or Dataset_MS still empty), then with it
            for warm_ms in (None, ms) if ms else (None,):
                self.compiled_step(agent, warm_ms, optimizer, None, b, idx, ms_batch, args)
        except Exception as e:  # inductor raises many types: no compiler, an unsupported platform
            reason = f"{type(e).__name__}: {(str(e).strip().splitlines() or [''])[0]}"[:300]
            raise UsageError(f"--compile failed ({reason}); the run works without --compile") from None
        self.pair, self.batch, self.calls, self.warmup_s = None, None, 0, time.time() - start  # the copy goes

    def __call__(self, *inputs):  # minibatch_step's
        try:
            return self.compiled_step(*inputs) if self.compiled else minibatch_step(*inputs)
        except (torch._dynamo.exc.TorchDynamoException, torch._dynamo.exc.FailOnRecompileLimitHit) as e:
            print(f"warning: --compile gave up ({type(e).__name__}); eager from here on", file=sys.stderr)
            self.compiled = None
            return minibatch_step(*inputs)

    @torch.no_grad()  # in-place updates of parameters; torch.func.grad takes its gradient all the same
    def compiled_step(self, agent, ms, optimizer, param_lists, b, idx, ms_batch, args):
        if (agent, ms) != self.pair:  # a new learner, or MS joins
            self.pair, self.nets = (agent, ms), StepNets(dict(agent=agent, ms=ms))
            self.params = dict(self.nets.named_parameters())  # functional_call's names
        for param in self.params.values():  # a parameter's first step: its state as fused Adam makes it
            if not optimizer.state[param]:
                zeros = torch.zeros_like(param)
                optimizer.state[param].update(step=torch.zeros(()), exp_avg=zeros, exp_avg_sq=zeros.clone())
        states = {name: optimizer.state[param] for name, param in self.params.items()}
        lr = torch.tensor(optimizer.param_groups[0]["lr"], dtype=torch.float64)  # tensors: no recompile
        numbers = (lr, *optimizer.defaults["betas"], optimizer.defaults["eps"])
        if b is not self.batch:  # the std as a tensor of one per action dim, Table 1's too: one graph for all
            self.batch = b
            self.tensors = {**b, **{k: torch.ones(agent.act_dim) * b[k] for k in ("std", "log_std")}}
        parts = self.compiled(self.nets, self.params, states, self.tensors, idx, ms_batch, numbers, args)
        self.calls += 1
        return parts


# ----------------------------------------------------------------------------- logs and --resume
COLUMNS = ["global_step", "episodic_return", *TAGS]  # progress.csv's
RESUME_FORMAT = "ppo_ms resume 1"  # resume.pt's "format": a file without it is not one of ours


def save_resume(run_dir, iteration, learner, run, args, progress_bytes):
    """resume.pt after `iteration`: the learner's state, the run's counters and progress.csv's length."""
    run_state = {k: v for k, v in vars(run).items() if k not in ("next_obs", "ep_return", "ep_length")}
    state = dict(format=RESUME_FORMAT, args=asdict(args), iteration=iteration, learner=learner.state())
    state.update(run=run_state, progress_bytes=progress_bytes)
    atomic_save(lambda tmp: torch.save(state, tmp), os.path.join(run_dir, "resume.pt"))


def read_resume(run_dir):
    """The resume.pt of a run folder, or a UsageError."""
    path = os.path.join(run_dir, "resume.pt")
    if not os.path.isdir(run_dir):
        raise UsageError(f"--resume {run_dir}: no such folder; pass a run folder, such as runs/<run>")
    if not os.path.isfile(path):
        raise UsageError(f"{path} does not exist: the run finished, or stopped before its first save")
    try:  # a pickle: our own file, in the user's own run folder
        state = torch.load(path, map_location="cpu", weights_only=False)
        if state["format"] != RESUME_FORMAT:
            raise ValueError(state["format"])
    except Exception as e:  # a truncated or foreign file: torch and pickle raise several types
        raise UsageError(f"cannot read {path}: not a resume file of ppo_ms.py ({type(e).__name__})") from None
    return state


def resume_args(args, argv):
    """--resume: the saved run's flags; beside --resume only --progress, --torch-threads and --compile or
    --no-compile may be given (given, --compile's mode overrides the saved one; absent, the saved stays)."""
    free = ("--resume", "--progress", "--no-progress", "--torch-threads", "--compile", "--no-compile")
    others = [a.split("=")[0] for a in argv if a.startswith("--") and a.split("=")[0] not in free]
    if others:
        raise UsageError(f"--resume goes on with the run's own flags: drop {' '.join(others)}")
    saved = read_resume(args.resume)["args"]
    run_dir = os.path.normpath(args.resume)
    location = {"output_dir": os.path.dirname(run_dir), "run_name": os.path.basename(run_dir)}
    given = {"progress": args.progress, "torch_threads": args.torch_threads, "resume": args.resume}
    given["compile"] = args.compile if {"--compile", "--no-compile"} & set(argv) else saved["compile"]
    return Args(**{**saved, **given, **location})


def open_run(args):
    """The run's name and folder; a folder that holds a run is refused unless --resume or --overwrite."""
    env_name = "".join(c if c.isalnum() or c in "._-" else "_" for c in args.env_id)  # module:Env-v0 ids
    run_name = args.run_name or f"{env_name}__{args.exp_name}__{args.seed}__{int(time.time())}"
    run_dir = os.path.join(args.output_dir, run_name)
    kept = [name for name in ("summary.json", "resume.pt") if os.path.exists(os.path.join(run_dir, name))]
    if kept and not args.resume and not args.overwrite:
        raise UsageError(f"{run_dir} holds a run ({kept[0]}): --resume it, --overwrite or another --run-name")
    try:
        os.makedirs(run_dir, exist_ok=True)
    except OSError as e:
        raise UsageError(f"cannot create the run folder {run_dir} ({e}); pass another --output-dir") from None
    if args.resume or args.overwrite:
        remove_leftovers(run_dir)
    return run_name, run_dir


def open_logs(args, run_dir, resumed_step, progress_bytes):
    """TensorBoard's writer and progress.csv; a resumed run drops the rows and events after its resume.pt."""
    from torch.utils.tensorboard import SummaryWriter

    path = os.path.join(run_dir, "progress.csv")
    writer = SummaryWriter(run_dir, purge_step=None if resumed_step is None else resumed_step + 1)
    if resumed_step is None:
        hyperparameters = "\n".join(f"|{k}|{v}|" for k, v in vars(args).items())
        writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" + hyperparameters)
        progress_file = open(path, "w", newline="")
        csv.writer(progress_file).writerow(COLUMNS)
    else:
        os.truncate(path, progress_bytes)
        progress_file = open(path, "a", newline="")
    return writer, progress_file, csv.DictWriter(progress_file, fieldnames=COLUMNS)


def log_iteration(writer, progress_file, progress_csv, row):
    progress_csv.writerow(row)
    progress_file.flush()
    for key, tag in TAGS.items():
        if row[key] not in ("", None):
            writer.add_scalar(tag, row[key], row["global_step"])


# ----------------------------------------------------------------------------- train() and the console
def train(args):
    args.exp_name = args.exp_name or ("ppo_ms" if args.ms else "ppo")  # the default names what runs
    obs_dim, act_dim, low, high = spaces_of(args.env_id)
    batch_size = args.num_steps * args.num_envs
    num_iterations = args.total_timesteps // batch_size
    threshold, threshold_source = fixed_threshold(args) if args.ms else (None, "none, MS is off (--no-ms)")
    learner = make_learner(args, obs_dim, act_dim, low, high)
    if args.compile:  # before the run folder: a failed compile leaves nothing behind
        learner.step_fn = CompiledStep(args, learner)
    warmup_s = learner.step_fn.warmup_s if args.compile else None
    run_name, run_dir = open_run(args)
    resumed_step = progress_bytes = None
    run = RunState(None, np.zeros(args.num_envs), np.zeros(args.num_envs, dtype=int), threshold)
    last_iteration = 0
    if args.resume:  # everything as resume.pt saved it; the envs start new episodes
        state = read_resume(run_dir)
        learner.load_state(state["learner"])
        vars(run).update(state["run"])
        last_iteration, progress_bytes = state["iteration"], state["progress_bytes"]
        resumed_step = run.global_step
        run.resumed_at.append(resumed_step)
    run.compiled_by_process.append(args.compile)
    print(describe_start(args, num_iterations, batch_size, threshold_source, resumed_step, warmup_s))
    # Each env's first episode from reset(seed + i); a resumed run starts new ones, seeded by its step too
    envs, run.next_obs = make_envs(args.env_id, args.num_envs, args.seed + run.global_step)
    writer, progress_file, progress_csv = open_logs(args, run_dir, resumed_step, progress_bytes)
    start_time = time.time() - run.wall_s
    stamps = {**code_version(), "machine": machine()}  # once: every summary.json names code and machine
    resume_step = resumed_step  # the step resume.pt holds (None: no resume.pt yet)

    last_std = std_schedule(run.global_step, *std_params(args))  # the last rollout's (learned: its mean)
    if args.std_mode == "learned":
        last_std = float(learner.agent.actor_logstd.detach().exp().mean())

    def save_summary(interrupted):  # summary.json describes the folder: its last complete iteration
        wall_s = time.time() - start_time
        summary = make_summary(args, run, run_name, learner.ms_dataset, wall_s, interrupted, stamps)
        summary["resume_step"] = resume_step
        summary["final_std"] = last_std
        summary["compiled_steps"] = learner.step_fn.calls if args.compile else None  # this process's
        summary["compile_warmup_s"] = None if warmup_s is None else round(warmup_s, 2)  # this process's
        save_json(summary, os.path.join(run_dir, "summary.json"))
        return summary

    summary = save_summary(interrupted=True)  # not finished: what a stop now leaves
    bar = progress_bar(num_iterations * batch_size, run.global_step, args.progress)
    interrupted = False
    stop = []  # Ctrl-C or SIGTERM: stop once this iteration is done and saved; a second Ctrl-C stops now,
    writing_records = False  # but not while an iteration's records are written: there it counts as a first

    def request_stop(signum, frame):
        if stop and signum == signal.SIGINT and not writing_records:
            raise KeyboardInterrupt
        if not stop:  # at once, by os.write: a print while tqdm writes can raise (a new line ends the bar's)
            answer = "stopping after this iteration, its records saved; Ctrl-C again stops now\n"
            os.write(2, ("\n" * args.progress + answer).encode())
        stop.append(signum)

    handlers = {s: signal.signal(s, request_stop) for s in (signal.SIGINT, signal.SIGTERM)}
    try:  # the caller's handlers come back once the final records are written, whatever ends the loop
        try:
            for iteration in range(last_iteration + 1, num_iterations + 1):
                row = run_iteration(iteration, num_iterations, envs, learner, run, args, writer)
                last_std = row["std"]
                writing_records = True
                log_iteration(writer, progress_file, progress_csv, row)
                avg_return = np.mean(run.returns[-10:]) if run.returns else -math.inf
                if args.save_best and avg_return > run.best_avg_return:
                    run.best_avg_return = avg_return
                    save_agent(os.path.join(run_dir, "agent_best.pt"), learner.agent, learner.ms, args)
                run.wall_s = time.time() - start_time
                interrupted = bool(stop)  # one look: a signal after it stops the run after the next iteration
                if interrupted or iteration % args.save_every == 0:  # the snapshot a --resume continues from
                    save_resume(run_dir, iteration, learner, run, args, progress_file.tell())
                    resume_step = run.global_step
                summary = save_summary(interrupted=True)  # after progress.csv's row and resume.pt
                writing_records = False
                if interrupted:
                    break
                bar.update(batch_size)
                bar.set_postfix(SPS=row["sps"], ret=f"{avg_return:.1f}", std=last_std, MS=row["ms_active"])
        except KeyboardInterrupt:  # a second Ctrl-C: stop now; summary.json and resume.pt stay as they are
            interrupted = True
        writing_records = True  # the final records (agent.pt at a second Ctrl-C too): a signal waits for them
        bar.close()
        for env in envs:
            env.close()
        save_agent(os.path.join(run_dir, "agent.pt"), learner.agent, learner.ms, args)
        if not interrupted:
            Path(run_dir, "resume.pt").unlink(missing_ok=True)  # the run is complete: its records stay small
            resume_step = None
            summary = save_summary(interrupted=False)
    finally:
        for signum, handler in handlers.items():
            signal.signal(signum, handler)
    writer.close()
    progress_file.close()
    if interrupted:  # after a second Ctrl-C before the first save, nothing to resume from
        then = f"--resume {run_dir} goes on" if resume_step is not None else "no resume.pt yet"
        print(f"interrupted: agent.pt, summary.json in {run_dir}; {then}", file=sys.stderr)
    elif args.eval_episodes and not stop:  # a stop asked for while the final records were written: no test
        summary["eval"] = run_evaluation(learner.agent, args, args.env_id, run_dir, summary["code_sha256"])
    print(describe_end(summary, run_dir, last_std, args))
    return summary


def progress_bar(total_steps, done_steps, show):
    """tqdm over env steps; a resumed run's bar starts at its step, its rate and ETA this process's own."""
    return tqdm(total=total_steps, initial=done_steps, disable=not show, unit="step", dynamic_ncols=True)


def make_summary(args, run, run_name, ms_dataset, wall_s, interrupted, stamps):
    """summary.json: the run's settings, its training returns, what MS did (Table 4), its timings."""
    copied = "env_id exp_name seed total_timesteps std_mode std_preset ent_coef ms_p behavior_logprob"
    copied += " ms_threshold_mode"
    summary = {k: getattr(args, k) for k in copied.split()}
    summary.update(ms_enabled=args.ms, run_name=run_name, global_step=run.global_step)
    summary.update(ms_active_from_step=run.ms_active_from, ms_threshold=run.threshold)
    summary.update(ms_dataset_pairs=len(ms_dataset or ()))
    # Table 4: MS's share of the actions once it is active, and of the clipped samples
    summary.update(ms_sample_fraction=run.ms_drawn / max(1, run.actions_since_active))
    summary.update(ms_clip_share=run.clipped_ms / max(1, run.clipped))
    last_10 = float(np.mean(run.returns[-10:])) if run.returns else None
    best = float(max(run.returns)) if run.returns else None
    summary.update(final_avg_return=last_10, best_return=best, episodes=len(run.returns))
    summary.update(sps=int(run.global_step / max(1e-9, sum(run.seconds.values()))))
    summary.update({f"time_{phase}_s": round(seconds, 3) for phase, seconds in run.seconds.items()})
    summary.update(wall_s=round(wall_s, 2), resumed_at_steps=run.resumed_at, compiled=args.compile)
    summary.update(compiled_by_process=run.compiled_by_process)
    # interrupted: True until the run completes (a stop, or a run still going)
    return {**summary, "interrupted": interrupted, **stamps}


def describe_start(args, num_iterations, batch_size, source, resumed_step=None, warmup_s=None):
    """The console's first lines: the budget as Alg. 1 spends it, the std schedule, threshold_MS's source."""
    init, rate, freq, floor = std_params(args)
    std = f"std (Table 1, {args.std_preset}): {init:g}, minus {rate:g} every {freq:,} steps, floor {floor:g}"
    if args.std_mode == "learned":
        std = f"std: learned (a log-std per action dim, from 0), entropy weight {args.ent_coef:g}"
    steps = num_iterations * batch_size
    unspent = args.total_timesteps - steps  # Alg. 1 spends the budget in whole rollouts
    dropped = f" ({unspent:,} dropped: whole rollouts)" if unspent else ""
    return (
        f"{args.env_id}, {'PPO_MS' if args.ms else 'PPO'}, seed {args.seed}: "
        f"{num_iterations} iterations x {batch_size} steps = {steps:,} env steps{dropped}\n"
        f"{std}\nMS threshold: {source}"
        + ("" if warmup_s is None else f"\nupdate: compiled by torch.compile, warm-up {warmup_s:.1f} s")
        + ("" if resumed_step is None else f"\nresumed from step {resumed_step:,}")
    )


def describe_end(s, run_dir, std, args):
    """The console's last lines: where the files are, the two scores and what each measures, what MS did."""
    best, threshold, last_10 = (
        "none" if x is None else f"{x:.1f}"
        for x in (s["best_return"], s["ms_threshold"], s["final_avg_return"])
    )
    if not args.ms:
        ms = "off (--no-ms, plain PPO)"
    elif s["ms_active_from_step"] is None:  # no episode reached the threshold, or only in the last iteration
        below = None in (s["best_return"], s["ms_threshold"]) or s["best_return"] < s["ms_threshold"]
        ms = f"never active: best episode {best} {'<' if below else '>='} threshold {threshold}"
    else:
        ms = f"active from step {s['ms_active_from_step']:,} of {s['global_step']:,}, "
        ms += f"drew {s['ms_sample_fraction']:.1%} of the actions since"
    share = f"; once MS is active, {1 - args.ms_p:.0%} of the actions from MS" if args.ms else ""
    lines = [
        f"run folder: {run_dir}" + (" (interrupted)" if s["interrupted"] else ""),
        f"training return, the behaviour policy (sampled with std {std:g}{share}):",
        f"  last 10 episodes {last_10}, best episode {best} (of {s['episodes']} episodes)",
        f"MS: {ms}",
    ]
    scores = "no test"
    if test := s.get("eval"):
        kind = "clean" if test["noise"] == "none" else "noisy"
        scores = f"{kind} test, the agent alone (mean action): mean {test['mean']:.1f} of "
        scores += f"{test['episodes']} episodes ({test['noise']})"
    return "\n".join([*lines, scores])


def parse_args(argv):
    """tyro's parse; a flag it cannot read gives one `error:` line and exit 2, as all bad input does."""
    # --help shows the docstring's title and examples: tyro prints a paragraph as one unwrapped line
    title, _, *examples = __doc__.split("\n\n")
    box = io.StringIO()
    try:
        with contextlib.redirect_stderr(box):
            try:
                return tyro.cli(Args, args=argv, description="\n\n".join([title, *examples]))
            finally:
                sys.stdout.flush()  # --help's text now: a closed pipe fails here, not at Python's exit
    except BrokenPipeError:  # --help into a closed pipe (`--help | head -1`): a quiet end, as cat's
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # Python's own flush at exit too
        sys.exit(0)
    except SystemExit as e:
        if e.code in (0, None):
            raise
        raise UsageError(tyro_message(box.getvalue()) + " (see --help)") from None


def tyro_message(box):
    """tyro's error box as one line: its message (up to the box's first rule); unknown flags named as flags
    (their values left out), with the flags tyro suggests instead ("perhaps you meant")."""
    lines = [line.strip("│╭╮╰╯ ") for line in box.splitlines()[1:]]  # the title's line dropped
    rules = set("─-")  # a box's, or a plain one's (tyro writes a plain box where it cannot draw one)
    body = lines[1:] if lines and set(lines[0]) <= rules else lines
    message = " ".join(takewhile(lambda text: text and not set(text) <= rules, body))
    if not message.startswith("Unrecognized options: "):
        return message.removeprefix("Error parsing ")
    words = message.removeprefix("Unrecognized options: ").split(", ")
    flags = [word for word in words if word.startswith("-")]  # the others: values
    flag_lines = [line for line in lines if line[:2] == "--" and line.strip("-")]  # not a plain box's rule
    guesses = [word.strip(",") for line in flag_lines for word in line.split() if word[:2] == "--"]
    message = f"unrecognized flag {' '.join(flags)}" if flags else f"unexpected value {' '.join(words)}"
    return message + (
        f"; perhaps you meant {', '.join(sorted(guesses))}" if guesses else ""
    )  # tyro's order varies


def main(argv=None):
    # MuJoCo's warnings as Python warnings, instead of a MUJOCO_LOG.TXT in the working folder
    mujoco.set_mju_user_warning(lambda m: warnings.warn(f"MuJoCo: {m.strip()}", RuntimeWarning, stacklevel=1))
    # Silenced, so that bad input prints one line: gymnasium's warning on v4 ids, MuJoCo's on settotalmass
    warnings.filterwarnings("ignore", ".*is out of date", DeprecationWarning)
    warnings.filterwarnings("ignore", "MuJoCo: compiler attribute 'settotalmass'", RuntimeWarning)
    # SIGTERM as an exit (code 143, a shell's): a write it stops removes its .tmp (atomic_save)
    signal.signal(signal.SIGTERM, lambda signum, frame: sys.exit(143))
    try:
        args = parse_args(argv)
        if args.capture_video:
            os.environ.setdefault("MUJOCO_GL", "egl")  # offscreen MuJoCo rendering on machines with no screen
        argv = sys.argv[1:] if argv is None else argv
        check_args(args, argv)
        if args.eval_only:
            evaluate_checkpoint(args)
        else:
            if args.resume:
                args = resume_args(args, argv)
            args.env_id = args.env_id or "Hopper-v4"
            if train(args)["interrupted"]:
                sys.exit(130)  # as a shell reports Ctrl-C; the run's files are saved
    except UsageError as e:
        print("error: " + " ".join(str(e).split()), file=sys.stderr)  # one line, whatever e holds
        sys.exit(2)
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        sys.exit(130)


if __name__ == "__main__":
    main()
