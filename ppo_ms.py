"""PPO with Model-Support (PPO_MS), in one file.

Paper: "Towards Optimizing Proximal Policy Optimization PPO through Supervised Model-Support".
PPO (CleanRL's continuous-action machinery) plus Model-Support: a supervised copy of the actor,
trained by MSE on the state-action pairs of high-return episodes (Dataset_MS, Eq. 4.1), that
draws a share 1 - p of the rollout's actions (the mixture behaviour policy, Eq. 4.2). The
clipped objective uses the ratio against that behaviour policy (Eq. 4.3-4.4). Both policies
sample with one fixed, decaying std (Table 1, Fig. 2). After training MS is dropped and the
agent is tested with its mean action on noisy states (Sec. 7).

    python ppo_ms.py --env-id Ant-v4 --ms-threshold-factor 0.8    # PPO_MS
    python ppo_ms.py --env-id Ant-v4 --no-ms                      # plain PPO, same seed
    python ppo_ms.py --eval-only --checkpoint runs/<run>/agent.pt --eval-episodes 500
"""
import csv
import json
import math
import os
import random
import signal
import sys
import time
from collections import deque
from dataclasses import asdict, dataclass
from typing import Literal, Optional

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
import tyro

# PPO's best training episode return per paper env (Eq. 5.1's PPO_BestReturn), used when neither
# --ms-threshold, --ppo-best-return nor dynamic mode is given. Measured by this script's own `--no-ms`
# runs: default flags, 500k steps (half the default budget: what fitted the first session), the best
# episode over seeds 1-3, 2026-12-14 (runs of run_all.sh; README, "Results"). v5 envs are not listed.
REFERENCE_BEST_RETURNS = {
    "Hopper-v4": 3164.9,
    "HalfCheetah-v4": 2541.7,
    "Ant-v4": 264.6,
    "BipedalWalker-v3": 271.4,
}
# Table 1: (std_init, std_decay_rate, std_decay_freq, std_min)
STD_PRESETS = {"standard": (0.6, 0.05, 250_000, 0.1), "greedy": (0.6, 0.08, 150_000, 0.01)}
MS_SEED_OFFSET = 1_000_003  # MS's own generator: seed + this (DESIGN.md, section 2)


@dataclass
class Args:
    exp_name: str = "ppo_ms"  # the name of this experiment (part of the default run name)
    seed: int = 1  # seed of torch, numpy, the envs; MS uses its own generator seeded from it
    torch_deterministic: bool = True  # torch.backends.cudnn.deterministic
    cuda: bool = False  # use CUDA when available (these 64-unit nets are faster on the CPU)
    torch_threads: int = 1  # torch CPU threads (1 is fastest for nets this small on 2 cores)
    track: bool = False  # log to Weights and Biases (needs the wandb package)
    wandb_project_name: str = "ppo_ms"  # the wandb project
    wandb_entity: Optional[str] = None  # the wandb entity (team)
    output_dir: str = "runs"  # folder holding the run folders
    run_name: Optional[str] = None  # run folder name (default {env_id}__{exp_name}__{seed}__{unix time})
    progress: bool = True  # show a progress bar

    env_id: Optional[str] = None  # gymnasium id, Box actions (default Hopper-v4; --eval-only: the checkpoint's)
    total_timesteps: int = 1_000_000  # total env steps of training (the paper uses 5M)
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
    ent_coef: float = 0.01  # entropy weight c2 (Eq. 3.4; a constant here, the std being fixed)
    vf_coef: float = 0.5  # value loss weight c1 (Eq. 3.4)
    max_grad_norm: float = 0.5  # gradient-norm clip (agent and MS)
    target_kl: Optional[float] = None  # stop the epochs early past this approximate KL
    norm_obs: bool = True  # normalise observations by running statistics kept inside the model
    norm_reward: bool = True  # scale rewards by the running std of the discounted return

    std_preset: Literal["standard", "greedy"] = "standard"  # std schedule of Table 1
    std_init: Optional[float] = None  # initial std (overrides the preset)
    std_decay_rate: Optional[float] = None  # std decrement per decay period (overrides the preset)
    std_decay_freq: Optional[int] = None  # env steps per decay period (overrides the preset)
    std_min: Optional[float] = None  # minimum std (overrides the preset)

    ms: bool = True  # use Model-Support (--no-ms is plain PPO)
    ms_p: float = 0.95  # probability p that the agent, not MS, draws an action (Eq. 4.2)
    ms_threshold_factor: float = 0.8  # factor in [0, 1) of Eq. 5.1: threshold = best - (1 - factor) * |best|
    ms_threshold: Optional[float] = None  # absolute threshold_MS (wins over everything else)
    ppo_best_return: Optional[float] = None  # PPO's best return for Eq. 5.1 (default: the built-in table)
    ms_threshold_mode: Literal["fixed", "dynamic"] = "fixed"  # dynamic: Eq. 5.1 on this run's best so far (Sec. 10)
    ms_dataset_size: int = 200_000  # Dataset_MS bound in state-action pairs (FIFO over whole episodes)
    behavior_logprob: Literal["mixture", "selected"] = "mixture"  # Eq. 4.3: mixture density or drawing policy's
    penalty_coef: float = 0.0  # weight of the penalty of Eq. 4.5 in the loss (0: logged only)

    eval_episodes: int = 10  # noisy-test episodes after training (the paper uses 500)
    eval_noise: Literal["none", "add", "mul", "mixed"] = "mixed"  # Sec. 7 state noise; mixed: add or mul per step
    eval_seed: int = 12345  # seed of the test's envs and noise
    eval_envs: int = 8  # parallel envs of the test
    eval_only: bool = False  # only test the agent of --checkpoint
    checkpoint: Optional[str] = None  # agent.pt to test with --eval-only
    save_best: bool = False  # also keep agent_best.pt, the agent at its best average training return


class UsageError(Exception):
    """Bad input: main() prints `error: <message>` and exits with code 2."""


# ----------------------------------------------------------------------------- the maths
def std_schedule(step, std_init, decay_rate, decay_freq, std_min):
    """Fig. 2 / Table 1: a fixed std, lowered by decay_rate every decay_freq env steps."""
    return max(std_min, round(std_init - decay_rate * (step // decay_freq), 6))


def threshold_ms(best_return, factor):
    """Eq. 5.1: factor * best for best >= 0; never above best when best < 0."""
    return best_return - (1.0 - factor) * abs(best_return)


def gaussian_logprob(action, mean, std):
    """log N(action; mean, std^2 I), summed over action dims."""
    z = (action - mean) / std
    return (-0.5 * z * z - math.log(std) - 0.5 * math.log(2 * math.pi)).sum(-1)


def behavior_logprob(action, agent_mean, ms_mean, std, p, use_agent, mode):
    """Eq. 4.2-4.3: log-density of the behaviour policy that drew `action`.
    mixture: log(p N(a; mu_agent) + (1 - p) N(a; mu_ms)); selected: the drawing policy's."""
    agent_lp, ms_lp = gaussian_logprob(action, agent_mean, std), gaussian_logprob(action, ms_mean, std)
    if mode == "selected":
        return torch.where(use_agent, agent_lp, ms_lp)
    log_p, log_1mp = (math.log(p) if p > 0 else -math.inf), (math.log1p(-p) if p < 1 else -math.inf)
    return torch.logsumexp(torch.stack([agent_lp + log_p, ms_lp + log_1mp]), dim=0)


def clipped_policy_loss(logprob, behavior_lp, advantages, clip_coef):
    """Eq. 4.4 (Eq. 3.2 with the ratio of Eq. 4.3), as a loss to minimise. Returns (loss, ratio)."""
    ratio = (logprob - behavior_lp).exp()
    surrogate = torch.min(ratio * advantages, ratio.clamp(1 - clip_coef, 1 + clip_coef) * advantages)
    return -surrogate.mean(), ratio


def compute_gae(rewards, values, next_values, dones, gamma, gae_lambda):
    """GAE over [T, N] arrays. next_values[t] is the value of the state step t reached
    (V(final obs) on truncation, 0 on termination); dones[t] cuts the recursion."""
    advantages = np.zeros_like(rewards)
    last = np.zeros_like(rewards[0])
    for t in reversed(range(len(rewards))):
        delta = rewards[t] + gamma * next_values[t] - values[t]
        last = delta + gamma * gae_lambda * (1.0 - dones[t]) * last
        advantages[t] = last
    return advantages, advantages + values


def perturb_state(state, rng, noise):
    """Sec. 7: additive U[-0.1, 0.1] or multiplicative U[0.9, 1.1] noise, element-wise on the raw
    state [N, obs_dim]; `mixed` picks one of the two per env at every step."""
    if noise == "none":
        return state
    added = state + rng.uniform(-0.1, 0.1, state.shape)
    multiplied = state * rng.uniform(0.9, 1.1, state.shape)
    use_add = np.full((len(state), 1), noise == "add") if noise != "mixed" else rng.random((len(state), 1)) < 0.5
    return np.where(use_add, added, multiplied)


def merge_moments(mean, var, count, batch_mean, batch_var, batch_count):
    """Running mean/var update from a batch's moments (Chan et al.); numpy or torch."""
    delta, total = batch_mean - mean, count + batch_count
    m2 = var * count + batch_var * batch_count + delta**2 * count * batch_count / total
    return mean + delta * batch_count / total, m2 / total, total


# ----------------------------------------------------------------------------- networks
class ObsNormalizer(nn.Module):
    """Running mean/var of raw observations, inside the model (DESIGN.md, section 1): shared by
    actor, critic and MS, updated once per iteration, frozen at evaluation, saved with the agent."""

    def __init__(self, obs_dim, enabled=True):
        super().__init__()
        self.enabled = enabled
        self.register_buffer("mean", torch.zeros(obs_dim))
        self.register_buffer("var", torch.ones(obs_dim))
        self.register_buffer("count", torch.tensor(1e-4))

    def update(self, raw_obs):
        self.mean, self.var, self.count = merge_moments(
            self.mean, self.var, self.count, raw_obs.mean(0), raw_obs.var(0, unbiased=False), len(raw_obs))

    def forward(self, raw_obs):
        if not self.enabled:
            return raw_obs
        return ((raw_obs - self.mean) / torch.sqrt(self.var + 1e-8)).clamp(-10.0, 10.0)


def layer_init(layer, std=math.sqrt(2), generator=None):
    nn.init.orthogonal_(layer.weight, std, generator=generator)
    nn.init.zeros_(layer.bias)
    return layer


def make_mlp(obs_dim, out_dim, out_std, tanh_out, generator=None):
    """Sec. 4: three Linear layers (64-64 hidden), Tanh after each hidden layer, and after the
    output for the actor and MS (mean action in [-1, 1])."""
    layers = [layer_init(nn.Linear(obs_dim, 64), generator=generator), nn.Tanh(),
              layer_init(nn.Linear(64, 64), generator=generator), nn.Tanh(),
              layer_init(nn.Linear(64, out_dim), out_std, generator=generator)]
    return nn.Sequential(*layers, *([nn.Tanh()] if tanh_out else []))


class Agent(nn.Module):
    def __init__(self, obs_dim, act_dim, norm_obs=True):
        super().__init__()
        self.obs_norm = ObsNormalizer(obs_dim, norm_obs)
        self.critic = make_mlp(obs_dim, 1, 1.0, tanh_out=False)
        self.actor_mean = make_mlp(obs_dim, act_dim, 0.01, tanh_out=True)

    def mean_action(self, raw_obs):
        return self.actor_mean(self.obs_norm(raw_obs))


def clip_grad_norms_(nets, max_norm):
    """nn.utils.clip_grad_norm_ on each net, in one pass: the same arithmetic with a fraction of the
    calls (measured: a third of an MS gradient step went to two clip_grad_norm_ calls)."""
    grads = [[p.grad for p in net.parameters()] for net in nets]
    norms = torch._foreach_norm([g for net_grads in grads for g in net_grads], 2.0)
    start = 0
    for net_grads in grads:
        total_norm = torch.linalg.vector_norm(torch.stack(norms[start:start + len(net_grads)]), 2.0)
        torch._foreach_mul_(net_grads, torch.clamp(max_norm / (total_norm + 1e-6), max=1.0))
        start += len(net_grads)


def numpy_policy(actor, obs_norm):
    """A numpy copy of obs_norm + actor (or MS) for the rollout, where both are fixed: on one small
    state numpy's calls cost a fraction of torch's. Same maths; float rounding may differ (1e-7)."""
    cpu = lambda t: t.detach().cpu().numpy().copy()
    layers = [(cpu(m.weight).T.copy(), cpu(m.bias)) for m in actor if isinstance(m, nn.Linear)]
    mean, scale = cpu(obs_norm.mean), cpu(1.0 / torch.sqrt(obs_norm.var + 1e-8))

    def mean_action(raw_obs):
        x = np.clip((raw_obs - mean) * scale, -10.0, 10.0) if obs_norm.enabled else raw_obs
        for w, b in layers:
            x = np.tanh(x @ w + b)
        return x
    return mean_action


def make_ms(obs_dim, act_dim, generator):
    """MS: the actor's architecture (Sec. 4), initialised from MS's own generator. nn.Linear's
    default init draws from the global generator, so its state is restored afterwards."""
    with torch.random.fork_rng(devices=[]):
        return make_mlp(obs_dim, act_dim, 0.01, tanh_out=True, generator=generator)


# ----------------------------------------------------------------------------- Dataset_MS
class MSDataset:
    """Dataset_MS (Alg. 1): whole episodes whose return reached threshold_MS, as (raw state,
    action in [-1, 1]) pairs; FIFO over episodes, at most `max_pairs` pairs. It also keeps each
    env's episode in progress, across rollouts, until it ends."""

    def __init__(self, max_pairs, num_envs):
        self.max_pairs, self.episodes, self.num_pairs, self._cache = max_pairs, deque(), 0, None
        self.current = [([], []) for _ in range(num_envs)]

    def __len__(self):
        return self.num_pairs

    def record(self, states, actions):
        """One step of every env: the states acted on and the actions taken (not modified later)."""
        for (ep_states, ep_actions), state, action in zip(self.current, states, actions):
            ep_states.append(state)
            ep_actions.append(action)

    def end_episode(self, env_index, episode_return, threshold):
        """Alg. 1: the episode of env `env_index` ended; keep it if its return reaches the threshold."""
        states, actions = self.current[env_index]
        self.current[env_index] = ([], [])
        if episode_return >= threshold:
            self.add(np.array(states, np.float32), np.array(actions, np.float32), episode_return)

    def add(self, states, actions, episode_return):
        if len(states) > self.max_pairs:
            return
        self.episodes.append((episode_return, states, actions))
        self.num_pairs += len(states)
        while self.num_pairs > self.max_pairs:
            self.num_pairs -= len(self.episodes.popleft()[1])
        self._cache = None

    def drop_below(self, threshold):
        kept = deque(e for e in self.episodes if e[0] >= threshold)
        if len(kept) < len(self.episodes):
            self.episodes, self.num_pairs, self._cache = kept, sum(len(e[1]) for e in kept), None

    def tensors(self):
        if self._cache is None:
            self._cache = (torch.from_numpy(np.concatenate([e[1] for e in self.episodes])).float(),
                           torch.from_numpy(np.concatenate([e[2] for e in self.episodes])).float())
        return self._cache


# ----------------------------------------------------------------------------- envs
def make_envs(env_id, num_envs, seed):
    envs = [gym.make(env_id) for _ in range(num_envs)]
    obs = np.stack([env.reset(seed=seed + i)[0] for i, env in enumerate(envs)])
    return envs, obs


def step_envs(envs, env_actions):
    """Step every env; one whose episode ends is reset in the same step (so no fake transition
    exists), its last observation returned in `final_obs` {env index: obs}."""
    obs, rewards, terminations, truncations, final_obs = [], [], [], [], {}
    for i, (env, action) in enumerate(zip(envs, env_actions)):
        o, r, term, trunc, _ = env.step(action)
        if term or trunc:
            final_obs[i], (o, _) = o, env.reset()
        obs.append(o), rewards.append(r), terminations.append(term), truncations.append(trunc)
    return np.stack(obs), np.array(rewards), np.array(terminations), np.array(truncations), final_obs


class RewardScaler:
    """CleanRL's reward normalisation: divide by the running std of the discounted return, clip
    to +-10. Episode returns are recorded before it."""

    def __init__(self, num_envs, gamma):
        self.gamma, self.ret = gamma, np.zeros(num_envs)
        self.mean, self.var, self.count = 0.0, 1.0, 1e-4

    def __call__(self, rewards, dones):
        ret, n = self.ret * self.gamma + rewards, len(rewards)
        batch_mean = float(ret.sum()) / n  # np.mean's and np.var's arithmetic, without their overhead
        batch_var = float(((ret - batch_mean) ** 2).sum()) / n
        self.mean, self.var, self.count = merge_moments(self.mean, self.var, self.count, batch_mean, batch_var, n)
        ret[dones] = 0.0
        self.ret = ret
        return (rewards / math.sqrt(self.var + 1e-8)).clip(-10.0, 10.0)


def to_env_action(policy_action, low, high):
    """Policy space [-1, 1] (already clipped) to the env's bounds; as is for [-1, 1] bounds."""
    if low is None:
        return policy_action
    return low + (policy_action + 1.0) * 0.5 * (high - low)


# ----------------------------------------------------------------------------- checks and files
def std_params(args):
    preset = STD_PRESETS[args.std_preset]
    given = (args.std_init, args.std_decay_rate, args.std_decay_freq, args.std_min)
    return tuple(p if g is None else g for g, p in zip(given, preset))


def spaces_of(env_id):
    """(obs_dim, act_dim, low, high) of a Box-action env, or a UsageError."""
    try:
        env = gym.make(env_id)
    except Exception as e:  # gymnasium raises several types for ids and missing extras
        raise UsageError(f"cannot make env {env_id!r} ({type(e).__name__}: {e}); pass a gymnasium id such as Hopper-v4")
    act, obs = env.action_space, env.observation_space
    env.close()
    if not isinstance(act, gym.spaces.Box) or not isinstance(obs, gym.spaces.Box) or len(obs.shape) != 1:
        raise UsageError(f"{env_id} has action space {act} and observation space {obs}; "
                         "PPO_MS needs Box actions and flat Box observations (e.g. Hopper-v4)")
    low, high = act.low.astype(np.float64), act.high.astype(np.float64)
    if np.all(low == -1.0) and np.all(high == 1.0):
        low = high = None  # the policy's own range: no rescaling
    return obs.shape[0], act.shape[0], low, high


def check_args(args):
    positive = ["total_timesteps", "num_envs", "num_steps", "num_minibatches", "update_epochs",
                "ms_dataset_size", "eval_episodes", "eval_envs", "torch_threads"]
    for name in positive:
        if getattr(args, name) <= 0:
            raise UsageError(f"--{name.replace('_', '-')} must be positive, got {getattr(args, name)}")
    for name, low, high in (("learning_rate", 0, math.inf), ("gamma", 0, 1), ("gae_lambda", 0, 1), ("clip_coef", 0, math.inf)):
        value = getattr(args, name)
        if not (low < value <= high or (name == "gae_lambda" and value == 0)):
            raise UsageError(f"--{name.replace('_', '-')} must lie in {'[' if name == 'gae_lambda' else '('}{low}, {high}], got {value}")
    if not 0.0 <= args.ms_p <= 1.0:
        raise UsageError(f"--ms-p is a probability, in [0, 1]; got {args.ms_p}")
    if not 0.0 <= args.ms_threshold_factor < 1.0:
        raise UsageError(f"--ms-threshold-factor must lie in [0, 1) (Eq. 5.1); got {args.ms_threshold_factor}")
    std_init, decay_rate, decay_freq, std_min = std_params(args)
    if std_min <= 0 or std_init < std_min or decay_rate < 0 or decay_freq <= 0:
        raise UsageError("the std schedule needs std_init >= std_min > 0, decay_rate >= 0, decay_freq > 0")
    if (args.num_envs * args.num_steps) % args.num_minibatches:
        raise UsageError(f"--num-minibatches ({args.num_minibatches}) must divide num_envs * num_steps")
    if args.eval_only and not args.checkpoint:
        raise UsageError("--eval-only needs --checkpoint PATH/agent.pt")
    if not args.eval_only and args.total_timesteps < args.num_envs * args.num_steps:
        raise UsageError("--total-timesteps must cover one rollout (num_envs * num_steps)")


def fixed_threshold(args):
    """Sec. 5.1: threshold_MS for the fixed mode, first match wins; None in dynamic mode."""
    if args.ms_threshold is not None:
        return args.ms_threshold
    if args.ms_threshold_mode == "dynamic":
        return None
    best = args.ppo_best_return if args.ppo_best_return is not None else REFERENCE_BEST_RETURNS.get(args.env_id)
    if best is None:
        raise UsageError(f"no PPO best return is known for {args.env_id}: add --ppo-best-return R (from a --no-ms "
                         "run's summary.json), --ms-threshold T, --ms-threshold-mode dynamic, or --no-ms")
    return threshold_ms(best, args.ms_threshold_factor)


def atomic_save(write, path):
    """Write to a temporary file, then rename: a crash never leaves half a file."""
    write(f"{path}.tmp")
    os.replace(f"{path}.tmp", path)


def save_json(obj, path):
    def write(tmp):
        with open(tmp, "w") as f:
            json.dump(obj, f, indent=2)
    atomic_save(write, path)


def save_agent(path, agent, ms, args, spaces):
    obs_dim, act_dim, low, high = spaces
    ckpt = {"agent": agent.state_dict(), "args": asdict(args), "obs_dim": obs_dim, "act_dim": act_dim}
    if ms is not None:
        ckpt["ms"] = ms.state_dict()
    atomic_save(lambda tmp: torch.save(ckpt, tmp), path)


def load_agent(path):
    """(agent, checkpoint dict) from an agent.pt, or a UsageError."""
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
        agent = Agent(ckpt["obs_dim"], ckpt["act_dim"], ckpt["args"]["norm_obs"])
        agent.load_state_dict(ckpt["agent"])
    except Exception as e:
        raise UsageError(f"cannot load checkpoint {path!r} ({type(e).__name__}: {e}); pass an agent.pt that ppo_ms.py wrote")
    return agent.eval(), ckpt


class StopFlag:
    """Ctrl-C (SIGINT) or SIGTERM: the run ends after the current env step and saves what it has.
    A second signal acts as usual."""

    def __init__(self):
        self.requested = False
        self.previous = {s: signal.signal(s, self) for s in (signal.SIGINT, signal.SIGTERM)}

    def __call__(self, signum, frame):
        self.requested = True
        self.restore()

    def restore(self):
        for s, handler in self.previous.items():
            signal.signal(s, handler)


# ----------------------------------------------------------------------------- noisy testing
def evaluate(agent, env_id, episodes, noise, seed, num_envs, low, high):
    """Sec. 7: MS dropped, the agent acts with its mean action (normaliser frozen) while `noise`
    perturbs every raw state. Runs exactly `episodes` episodes; returns (returns, lengths)."""
    rng = np.random.default_rng(seed)
    envs, obs = make_envs(env_id, min(num_envs, episodes), seed)
    active, started = list(range(len(envs))), len(envs)
    ep_return, ep_length = np.zeros(len(envs)), np.zeros(len(envs), dtype=int)
    returns, lengths = [], []
    while active:
        with torch.inference_mode():
            mean = agent.mean_action(torch.as_tensor(perturb_state(obs, rng, noise), dtype=torch.float32))
        obs, rewards, term, trunc, _ = step_envs([envs[i] for i in active], to_env_action(mean.numpy().clip(-1.0, 1.0), low, high))
        ep_return += rewards
        ep_length += 1
        keep = np.ones(len(active), dtype=bool)
        for j in np.flatnonzero(term | trunc):
            returns.append(float(ep_return[j]))
            lengths.append(int(ep_length[j]))
            ep_return[j], ep_length[j] = 0.0, 0
            if started < episodes:
                started += 1
            else:
                keep[j] = False
        active = [e for e, k in zip(active, keep) if k]
        obs, ep_return, ep_length = obs[keep], ep_return[keep], ep_length[keep]
    for env in envs:
        env.close()
    return returns, lengths


def run_evaluation(agent, args, env_id, spaces, run_dir):
    """Table 3: the noisy test's statistics into eval.json, every episode into eval.csv."""
    start = time.time()
    returns, lengths = evaluate(agent, env_id, args.eval_episodes, args.eval_noise, args.eval_seed,
                                args.eval_envs, spaces[2], spaces[3])
    r = np.array(returns)
    stats = {"env_id": env_id, "episodes": len(r), "noise": args.eval_noise, "mean": float(r.mean()),
             "std": float(r.std()), "median": float(np.median(r)), "max": float(r.max()), "min": float(r.min()),
             "eval_seed": args.eval_seed, "wall_s": round(time.time() - start, 2)}
    with open(os.path.join(run_dir, "eval.csv"), "w", newline="") as f:
        rows = csv.writer(f)
        rows.writerow(["episode", "return", "length"])
        rows.writerows((k, repr(ret), n) for k, (ret, n) in enumerate(zip(returns, lengths)))
    save_json(stats, os.path.join(run_dir, "eval.json"))
    print(f"noisy test of {env_id}: {len(r)} episodes, noise {args.eval_noise}, {stats['wall_s']} s")
    for key in ("mean", "std", "median", "max", "min"):
        print(f"  {key:<7}{stats[key]:>12.2f}")
    return stats


def evaluate_checkpoint(args):
    """--eval-only: test a saved agent, on its own env unless --env-id is given."""
    if not os.path.isfile(args.checkpoint):
        raise UsageError(f"checkpoint {args.checkpoint!r} does not exist")
    agent, ckpt = load_agent(args.checkpoint)
    env_id = args.env_id or ckpt["args"]["env_id"]
    spaces = spaces_of(env_id)
    if spaces[:2] != (ckpt["obs_dim"], ckpt["act_dim"]):
        raise UsageError(f"the checkpoint was saved for observation/action sizes {ckpt['obs_dim']}/{ckpt['act_dim']}, "
                         f"but {env_id} has {spaces[0]}/{spaces[1]}: pass the env it was trained on")
    run_dir = os.path.join(args.output_dir, args.run_name) if args.run_name else os.path.dirname(args.checkpoint)
    os.makedirs(run_dir or ".", exist_ok=True)
    torch.set_num_threads(args.torch_threads)
    return run_evaluation(agent, args, env_id, spaces, run_dir or ".")


# ----------------------------------------------------------------------------- training
def train(args):
    spaces = spaces_of(args.env_id)
    obs_dim, act_dim, low, high = spaces
    threshold = fixed_threshold(args) if args.ms else None
    dynamic = args.ms and threshold is None
    std_init, decay_rate, decay_freq, std_min = std_params(args)
    T, N = args.num_steps, args.num_envs
    batch_size = T * N
    minibatch_size = batch_size // args.num_minibatches
    num_iterations = args.total_timesteps // batch_size
    run_name = args.run_name or f"{args.env_id}__{args.exp_name}__{args.seed}__{int(time.time())}"
    run_dir = os.path.join(args.output_dir, run_name)
    try:
        os.makedirs(run_dir, exist_ok=True)
    except OSError as e:
        raise UsageError(f"cannot create the run folder {run_dir!r} ({e}); pass another --output-dir")
    if args.track:
        import wandb
        wandb.init(project=args.wandb_project_name, entity=args.wandb_entity, sync_tensorboard=True,
                   config=vars(args), name=run_name, save_code=True)
    from torch.utils.tensorboard import SummaryWriter
    writer = SummaryWriter(run_dir)
    writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in vars(args).items()))

    # Seeding: the agent draws from the global generators, everything MS adds from ms_rng
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.backends.cudnn.deterministic = args.torch_deterministic
    torch.set_num_threads(args.torch_threads)
    ms_rng = torch.Generator().manual_seed(args.seed + MS_SEED_OFFSET)
    device = torch.device("cuda" if args.cuda and torch.cuda.is_available() else "cpu")  # for the update

    envs, next_obs = make_envs(args.env_id, N, args.seed)
    agent = Agent(obs_dim, act_dim, args.norm_obs).to(device)
    ms = make_ms(obs_dim, act_dim, ms_rng).to(device) if args.ms else None
    # One Adam for agent and MS: Adam acts per parameter, so this is two Adams at the same learning rate
    params = list(agent.parameters()) + (list(ms.parameters()) if ms else [])
    optimizer = torch.optim.Adam(params, lr=args.learning_rate, eps=1e-5, fused=True)
    ms_dataset = MSDataset(args.ms_dataset_size, N)
    reward_scaler = RewardScaler(N, args.gamma) if args.norm_reward else None

    # Rollout storage (the replay buffer of Alg. 1): raw states, unclipped actions
    obs_buf = np.zeros((T, N, obs_dim), dtype=np.float32)
    actions_buf = np.zeros((T, N, act_dim), dtype=np.float32)
    rewards_buf, terms_buf, dones_buf = np.zeros((T, N)), np.zeros((T, N), bool), np.zeros((T, N), bool)
    ep_return, ep_length = np.zeros(N), np.zeros(N, dtype=int)  # each env's episode in progress
    recent_returns, best_return, episodes = deque(maxlen=10), -math.inf, 0
    ms_trained, ms_active_from = False, None
    run_totals = dict.fromkeys(["ms_drawn", "actions_after_activation", "clipped", "ms_clipped"], 0)
    global_step, best_avg_return, interrupted = 0, -math.inf, False
    seconds = {"rollout": 0.0, "update": 0.0}  # training time, split
    start_time = time.time()

    columns = ["global_step", "std", "episodic_return", "ms_active", "ms_dataset_pairs", "ms_sample_fraction",
               "ms_loss", "ms_clip_share", "agent_clip_fraction", "penalty", "policy_loss", "value_loss",
               "entropy", "approx_kl", "sps"]
    progress_file = open(os.path.join(run_dir, "progress.csv"), "w", newline="")
    progress_csv = csv.DictWriter(progress_file, fieldnames=columns)
    progress_csv.writeheader()
    from tqdm import tqdm
    bar = tqdm(total=num_iterations * batch_size, disable=not args.progress, unit="step", dynamic_ncols=True)
    stop = StopFlag()

    for iteration in range(1, num_iterations + 1):
        iteration_start = time.time()
        lr = args.learning_rate * (1.0 - (iteration - 1.0) / num_iterations) if args.anneal_lr else args.learning_rate
        for group in optimizer.param_groups:
            group["lr"] = lr
        # Fig. 2: one fixed std for agent and MS through the rollout
        std = std_schedule(global_step, std_init, decay_rate, decay_freq, std_min)
        # Alg. 1 "check model-support conditions": Dataset_MS non-empty and MS trained (Sec. 5)
        ms_active = ms_trained
        if ms_active and ms_active_from is None:
            ms_active_from = global_step
        # Eq. 4.2: eps from the main generator whichever policy draws; the choice from MS's own
        noise = torch.randn((T, N, act_dim)).numpy()
        use_agent = (torch.rand((T, N), generator=ms_rng) < args.ms_p).numpy() if ms_active else np.ones((T, N), bool)
        iteration_returns, truncated_final = [], []

        agent_policy = numpy_policy(agent.actor_mean, agent.obs_norm)
        ms_policy = numpy_policy(ms, agent.obs_norm) if ms_active else None
        for step in range(T):
            obs_buf[step] = next_obs
            mean = agent_policy(obs_buf[step])
            if ms_active and not use_agent[step].all():  # MS's mean only where MS draws
                mean = np.where(use_agent[step][:, None], mean, ms_policy(obs_buf[step]))
            # Alg. 1: action <- pi(action | state), a = mu(s) + std * eps
            action = mean + std * noise[step]
            actions_buf[step] = action
            policy_action, raw_obs = np.minimum(np.maximum(action, -1.0), 1.0), next_obs  # np.clip, faster
            next_obs, reward, term, trunc, final_obs = step_envs(envs, to_env_action(policy_action, low, high))
            done = term | trunc
            rewards_buf[step] = reward_scaler(reward, done) if reward_scaler else reward
            terms_buf[step], dones_buf[step] = term, done
            if final_obs:  # truncated (time limit): keep the final state to bootstrap its value; not on termination
                truncated_final.extend((step, i, o) for i, o in final_obs.items() if trunc[i] and not term[i])
            ep_return += reward
            ep_length += 1
            if ms is not None:
                ms_dataset.record(raw_obs, policy_action)
            for i in np.flatnonzero(done) if final_obs else ():  # final_obs: the envs whose episode ended
                episodes += 1
                best_return = max(best_return, ep_return[i])
                recent_returns.append(ep_return[i])
                iteration_returns.append(ep_return[i])
                writer.add_scalar("charts/episodic_return", ep_return[i], global_step + i)
                writer.add_scalar("charts/episodic_length", ep_length[i], global_step + i)
                if ms is not None:
                    # Alg. 1: store the episode in Dataset_MS if its return reaches threshold_MS
                    if dynamic:  # Sec. 10: Eq. 5.1 on this run's best return so far
                        new_threshold = threshold_ms(best_return, args.ms_threshold_factor)
                        if threshold is not None and new_threshold > threshold:
                            ms_dataset.drop_below(new_threshold)
                        threshold = new_threshold
                    ms_dataset.end_episode(i, ep_return[i], threshold)
                ep_return[i], ep_length[i] = 0.0, 0
            global_step += N
            if stop.requested:
                break
        if stop.requested:
            interrupted = True
            break
        seconds["rollout"] += time.time() - iteration_start
        update_start = time.time()

        # Values and the behaviour log-prob, batched: agent, MS and normaliser were fixed in the rollout
        to_device = lambda x: torch.as_tensor(x, dtype=torch.float32).to(device)
        value_of = lambda raw: agent.critic(agent.obs_norm(to_device(raw))).view(-1).cpu().numpy().astype(np.float64)
        b_obs = to_device(obs_buf.reshape(batch_size, obs_dim))
        b_actions = to_device(actions_buf.reshape(batch_size, act_dim))
        b_ms_drawn = torch.from_numpy(~use_agent.reshape(batch_size)).to(device)
        with torch.no_grad():
            b_nobs = agent.obs_norm(b_obs)  # the normaliser stays frozen through the update
            b_agent_mean = agent.actor_mean(b_nobs)
            values = value_of(b_obs).reshape(T, N)
            # value of the state each step reached: the next step's, V(final state) on truncation, 0 on termination
            next_values = np.empty_like(values)
            next_values[:-1], next_values[-1] = values[1:], value_of(next_obs)
            if truncated_final:
                for (t, i, _), v in zip(truncated_final, value_of(np.stack([o for _, _, o in truncated_final]))):
                    next_values[t, i] = v
            next_values[terms_buf] = 0.0
            # Eq. 4.3: the denominator is the behaviour policy's density (PPO's old policy while MS is off)
            if ms_active:
                b_behavior_lp = behavior_logprob(b_actions, b_agent_mean, ms(b_nobs), std, args.ms_p,
                                                 ~b_ms_drawn, args.behavior_logprob)
            else:
                b_behavior_lp = gaussian_logprob(b_actions, b_agent_mean, std)
        # GAE (Schulman et al.), as in PPO
        advantages, returns = compute_gae(rewards_buf, values, next_values, dones_buf, args.gamma, args.gae_lambda)
        b_advantages, b_returns, b_values = (to_device(x.reshape(-1)) for x in (advantages, returns, values))

        # Eq. 3.4's entropy S: a constant with a fixed std (no gradient); kept in the loss and logged
        entropy = act_dim * (0.5 + 0.5 * math.log(2 * math.pi) + math.log(std))
        clipped = torch.zeros(2, device=device)  # clipped samples drawn by [agent, MS], over all epochs and minibatches
        ms_loss, train_ms = None, ms is not None and len(ms_dataset) > 0
        epochs_run = 0
        if train_ms:
            ms_states, ms_actions = (x.to(device) for x in ms_dataset.tensors())
            ms_nstates = agent.obs_norm(ms_states)
        for epoch in range(args.update_epochs):
            perm = torch.randperm(batch_size)
            epoch_ratio = torch.empty(batch_size, device=device)
            for start in range(0, batch_size, minibatch_size):
                idx = perm[start:start + minibatch_size]
                mb_nobs, mb_values = b_nobs[idx], b_values[idx]
                new_mean = agent.actor_mean(mb_nobs)
                new_value = agent.critic(mb_nobs).view(-1)
                new_logprob = gaussian_logprob(b_actions[idx], new_mean, std)
                mb_advantages = b_advantages[idx]
                if args.norm_adv:
                    mb_advantages = (mb_advantages - mb_advantages.mean()) / (mb_advantages.std() + 1e-8)
                # Eq. 4.3-4.4: clipped surrogate with the ratio against the behaviour policy
                pg_loss, ratio = clipped_policy_loss(new_logprob, b_behavior_lp[idx], mb_advantages, args.clip_coef)
                # Eq. 3.5: value loss (clipped around the old value, as CleanRL does)
                mb_returns = b_returns[idx]
                v_loss = (new_value - mb_returns) ** 2
                if args.clip_vloss:
                    v_clipped = mb_values + (new_value - mb_values).clamp(-args.clip_coef, args.clip_coef)
                    v_loss = torch.max(v_loss, (v_clipped - mb_returns) ** 2)
                v_loss = 0.5 * v_loss.mean()
                # Eq. 3.4 with the ratio of Eq. 4.3; Eq. 4.5's penalty only if --penalty-coef > 0
                loss = pg_loss - args.ent_coef * entropy + args.vf_coef * v_loss
                if args.penalty_coef:
                    loss = loss + args.penalty_coef * ((new_mean - b_actions[idx]) ** 2).mean()
                if train_ms:  # Eq. 4.1 / Alg. 1 update(MS, Dataset_MS): MSE to the stored actions
                    ms_idx = torch.randint(len(ms_states), (minibatch_size,), generator=ms_rng)
                    ms_loss = ((ms(ms_nstates[ms_idx]) - ms_actions[ms_idx]) ** 2).mean()
                    loss = loss + ms_loss  # disjoint parameters: one backward gives both gradients
                optimizer.zero_grad()
                loss.backward()
                clip_grad_norms_([agent, ms] if train_ms else [agent], args.max_grad_norm)
                optimizer.step()
                epoch_ratio[idx] = ratio.detach()
            # Table 4: clipped samples (|ratio - 1| > eps) by source; CleanRL's approximate KL
            approx_kl = ((epoch_ratio - 1) - epoch_ratio.log()).mean()
            is_clipped = (epoch_ratio - 1).abs() > args.clip_coef
            clipped += torch.stack([(is_clipped & ~b_ms_drawn).sum(), (is_clipped & b_ms_drawn).sum()])
            epochs_run += 1
            if args.target_kl is not None and approx_kl > args.target_kl:
                break

        ms_trained = ms_trained or train_ms
        with torch.no_grad():
            # Eq. 4.5: penalty, MSE between the behaviour actions and the updated actor's mean actions
            penalty = ((agent.actor_mean(b_nobs) - b_actions) ** 2).mean().item()
        agent.obs_norm.update(b_obs)  # once per iteration, after the update (DESIGN.md, section 1)
        seconds["update"] += time.time() - update_start
        train_time = sum(seconds.values())

        # Logging (Table 4 shares; Fig. 6 penalty)
        n_ms = int(b_ms_drawn.sum())
        n_clipped_agent, n_clipped_ms = clipped.tolist()
        if ms_active:
            run_totals["ms_drawn"] += n_ms
            run_totals["actions_after_activation"] += batch_size
            run_totals["clipped"] += n_clipped_agent + n_clipped_ms
            run_totals["ms_clipped"] += n_clipped_ms
        sps = int(global_step / train_time)
        row = {"global_step": global_step, "std": std,
               "episodic_return": np.mean(iteration_returns) if iteration_returns else "",
               "ms_active": int(ms_active), "ms_dataset_pairs": len(ms_dataset), "ms_sample_fraction": n_ms / batch_size,
               "ms_loss": "" if ms_loss is None else ms_loss.item(),
               "ms_clip_share": n_clipped_ms / max(1.0, n_clipped_agent + n_clipped_ms),
               "agent_clip_fraction": n_clipped_agent / max(1, epochs_run * (batch_size - n_ms)),
               "penalty": penalty, "policy_loss": pg_loss.item(), "value_loss": v_loss.item(), "entropy": entropy,
               "approx_kl": approx_kl.item(), "sps": sps}
        progress_csv.writerow(row)
        progress_file.flush()
        tags = {"learning_rate": lr, "ms_threshold": threshold, **row}
        for key, value in tags.items():  # CleanRL's groups: charts/, losses/; MS's own: ms/
            group = "ms" if key.startswith("ms_") else "charts" if key in ("std", "sps", "learning_rate") else "losses"
            if key not in ("global_step", "episodic_return") and value not in ("", None):
                writer.add_scalar(f"{group}/{key.removeprefix('ms_')}", value, global_step)
        if args.save_best and recent_returns and np.mean(recent_returns) > best_avg_return:
            best_avg_return = float(np.mean(recent_returns))
            save_agent(os.path.join(run_dir, "agent_best.pt"), agent, ms, args, spaces)
        bar.update(batch_size)
        bar.set_postfix_str(f"SPS {sps} | return {np.mean(recent_returns) if recent_returns else float('nan'):.1f} "
                            f"| std {std:g} | MS {'on' if ms_active else ('off' if ms else 'none')} {len(ms_dataset)} pairs")

    stop.restore()
    bar.close()
    for env in envs:
        env.close()
    summary = {
        "env_id": args.env_id, "exp_name": args.exp_name, "seed": args.seed, "total_timesteps": args.total_timesteps,
        "global_step": global_step,
        "ms_enabled": args.ms, "ms_p": args.ms_p, "behavior_logprob": args.behavior_logprob,
        "ms_threshold_mode": args.ms_threshold_mode, "ms_threshold": None if threshold is None else float(threshold),
        "ms_active_from_step": ms_active_from, "ms_dataset_pairs": len(ms_dataset),
        "ms_sample_fraction": run_totals["ms_drawn"] / max(1, run_totals["actions_after_activation"]),
        "ms_clip_share": run_totals["ms_clipped"] / max(1, run_totals["clipped"]),
        "final_avg_return": float(np.mean(recent_returns)) if recent_returns else None,
        "best_return": float(best_return) if episodes else None, "episodes": episodes,
        "sps": int(global_step / max(1e-9, sum(seconds.values()))),
        **{f"time_{k}_s": round(v, 3) for k, v in seconds.items()}, "wall_s": round(time.time() - start_time, 2),
        "std_preset": args.std_preset, "run_name": run_name, "interrupted": interrupted}
    save_agent(os.path.join(run_dir, "agent.pt"), agent, ms, args, spaces)
    save_json(summary, os.path.join(run_dir, "summary.json"))
    writer.close()
    progress_file.close()
    print(f"{run_name}: {global_step} steps, final avg return {summary['final_avg_return']}, "
          f"best {summary['best_return']}, {summary['sps']} SPS, MS active from {ms_active_from}")
    if interrupted:
        print(f"interrupted: saved agent.pt and summary.json in {run_dir}", file=sys.stderr)
    elif args.eval_episodes:
        summary["eval"] = run_evaluation(agent.cpu(), args, args.env_id, spaces, run_dir)
    return summary


def main(argv=None):
    args = tyro.cli(Args, args=argv, description=__doc__)
    try:
        check_args(args)
        if args.eval_only:
            evaluate_checkpoint(args)
        else:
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
