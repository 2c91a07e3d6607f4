"""The bugs tools/mutate.py plants, one at a time: {file: [(what the bug is, a line of the file, what it
becomes)]}. Each is a plausible mistake in the file's own terms; its line must be in the file exactly once
(`python tools/mutate.py --check`), so a line that moved or changed is refused before anything runs."""

from mutants_run import RUN_MUTANTS  # the run's groups, a room of their own (tools/ is mutate.py's folder)

LOSS = "loss = pg_loss - args.ent_coef * entropy_of(log_std, agent.act_dim) + args.vf_coef * v_loss"
V_LOSS = 'new_value, b["values"][idx], b["returns"][idx], args.clip_coef, args.clip_vloss'
PENALTY = 'loss = loss + args.penalty_coef * penalty(new_mean, b["actions"][idx])'
SCALED = "return (rewards / math.sqrt(self.var + 1e-8)).clip(-10.0, 10.0)"
NUMPY_NORM = "x = np.clip((raw_obs - mean) * scale, -10.0, 10.0) if obs_norm.enabled else raw_obs"
MS_LOSS = "ms_loss = ((ms(ms_nobs[ms_idx]) - ms_actions[ms_idx]) ** 2).mean()"
PPO_VALUES = '    x = values_of(groups, (env, "ppo", preset), unit_score)'
MUTANTS = {
    "ppo_ms.py": [
        (
            "Eq. 4.2: MS never draws an action",
            "mean = np.where(use_agent[step][:, None], mean, ms_policy(r.obs[step]))",
            "mean = mean",
        ),
        ("Eq. 4.2: MS draws with probability p, not 1 - p", "< args.ms_p).numpy()", "> args.ms_p).numpy()"),
        ("Eq. 4.2: MS never becomes active", "ms_active = run.ms_trained", "ms_active = False"),
        (
            "Eq. 4.3: mixture weights swapped",
            "torch.stack([agent_lp + log_p, ms_lp + log_1mp])",
            "torch.stack([agent_lp + log_1mp, ms_lp + log_p])",
        ),
        (
            "Eq. 4.3: selected reads the other policy",
            "torch.where(use_agent, agent_lp, ms_lp)",
            "torch.where(use_agent, ms_lp, agent_lp)",
        ),
        (
            "Eq. 4.3: the drawer's flag inverted",
            'args.ms_p, ~b["ms_drawn"], args.behavior_logprob',
            'args.ms_p, b["ms_drawn"], args.behavior_logprob',
        ),
        (
            "Eq. 4.3: the ratio inverted",
            "log_ratio = logprob - behavior_lp",
            "log_ratio = behavior_lp - logprob",
        ),
        ("Eq. 4.4: max instead of min", "surrogate = torch.min(", "surrogate = torch.max("),
        (
            "Eq. 4.4: clip range too wide",
            "ratio.clamp(1 - clip_coef, 1 + clip_coef)",
            "ratio.clamp(1 - clip_coef, 2 + clip_coef)",
        ),
        (
            "Eq. 4.1: MS's targets shuffled",
            MS_LOSS,
            "ms_loss = ((ms(ms_nobs[ms_idx]) - ms_actions[ms_idx.flip(0)]) ** 2).mean()",
        ),
        (
            "Eq. 4.1: MS's target sign flipped",
            MS_LOSS,
            "ms_loss = ((ms(ms_nobs[ms_idx]) + ms_actions[ms_idx]) ** 2).mean()",
        ),
        (
            "Dataset_MS stores unclipped actions",
            "ms_dataset.record(run.next_obs, policy_action)",
            "ms_dataset.record(run.next_obs, action)",
        ),
        ("Dataset_MS gate inverted", "if episode_return < threshold or", "if episode_return > threshold or"),
        ("Dataset_MS ignores its bound", "while self.num_pairs > self.max_pairs:", "while False:"),
        ("time-limit truncation bootstrapped with 0", "r.truncated_final[(step, i)] = final_obs[i]", "pass"),
        ("termination bootstrapped with V", "next_values[rollout.terminations] = 0.0", "pass"),
        (
            "next values shifted",
            "np.concatenate([values[1:], value_of",
            "np.concatenate([values[:-1], value_of",
        ),
        (
            "GAE runs across episode ends",
            "last = delta + gamma * gae_lambda * (1.0 - dones[t]) * last",
            "last = delta + gamma * gae_lambda * last",
        ),
        (
            "reward scaling resets on termination only",
            "reward_scaler(reward, done)",
            "reward_scaler(reward, term)",
        ),
        ("reward scaling never resets", "ret[dones] = 0.0", "pass"),
        (
            "normaliser updated twice an iteration",
            'agent.obs_norm.update(batch["obs"])',
            'agent.obs_norm.update(batch["obs"]) or agent.obs_norm.update(batch["obs"])',
        ),
        (
            "std schedule on iterations",
            "    std = std_schedule(run.global_step,",  # the indent: not last_std's line in train()
            "    std = std_schedule(iteration * 100,",
        ),
        ("dynamic threshold keeps what falls below", "ms_dataset.drop_below(run.threshold)", "pass"),
        (
            "Table 4 counts swapped",
            "counts = torch.stack([(is_clipped & ~ms_drawn).sum(), (is_clipped & ms_drawn).sum()])",
            "counts = torch.stack([(is_clipped & ms_drawn).sum(), (is_clipped & ~ms_drawn).sum()])",
        ),
        (
            "approx KL from log(ratio)",
            "return ((ratio - 1) - log_ratio).mean(), counts",
            "return ((ratio - 1) - ratio.log()).mean(), counts",
        ),
        (
            "Eq. 4.5: gap against the actions",
            'penalty(actor_mean, b["behavior_mean"])',
            'penalty(actor_mean, b["actions"])',
        ),
        (
            "Eq. 4.5: drawer's mean swapped",
            'torch.where(b["ms_drawn"][:, None], ms_mean, agent_mean)',
            'torch.where(b["ms_drawn"][:, None], agent_mean, ms_mean)',
        ),
        (
            "Sec. 7: the test ignores the noise",
            "action = agent.act(perturb_state(obs[None], rng, noise))[0]",
            "action = agent.act(obs[None])[0]",
        ),
        (
            "Sec. 7: additive noise times zero",
            "added = state + rng.uniform(-0.1, 0.1, state.shape)",
            "added = state + 0 * rng.uniform(-0.1, 0.1, state.shape)",
        ),
        (
            "Sec. 7: multiplicative noise is one",
            "multiplied = state * rng.uniform(0.9, 1.1, state.shape)",
            "multiplied = state * rng.uniform(1.0, 1.0, state.shape)",
        ),
        (
            "act() forgets the env's bounds",
            "return to_env_action(mean.clip(-1.0, 1.0), self.low, self.high)",
            "return mean.clip(-1.0, 1.0)",
        ),
        (
            "the rollout forgets the env's bounds",
            "env_action = to_env_action(policy_action, agent.low, agent.high)",
            "env_action = policy_action",
        ),
        ("value loss not halved", "return 0.5 * loss.mean()", "return loss.mean()"),
        (
            "a flag's range not checked",
            'raise UsageError(f"{flag} must lie in {interval}, got {value}")',
            "pass",
        ),
        ("NaN flags pass", "if isinstance(value, float) and not math.isfinite(value):", "if False:"),
        (
            "the video records a frame too few",
            "if video_dir and k < video_episodes:  # the frame of the state acted on",
            "if video_dir and k < video_episodes and episode_length:  # the frame of the state acted on",
        ),
        # the update's own arithmetic
        (
            "gradient ascent on the clipped objective",
            LOSS,
            "loss = -pg_loss - args.ent_coef * entropy_of(log_std, agent.act_dim) + args.vf_coef * v_loss",
        ),
        (
            "the value loss's sign flipped",
            LOSS,
            "loss = pg_loss - args.ent_coef * entropy_of(log_std, agent.act_dim) - args.vf_coef * v_loss",
        ),
        (
            "the critic trained towards the advantages",
            V_LOSS,
            'new_value, b["values"][idx], b["advantages"][idx], args.clip_coef, args.clip_vloss',
        ),
        (
            "no learning-rate annealing",
            "remaining = 1.0 - (iteration - 1.0) / num_iterations if args.anneal_lr else 1.0",
            "remaining = 1.0",
        ),
        (
            "the annealed rate never reaches the optimizer",
            'param_groups[0]["lr"] = lr',
            'param_groups[0]["lr"] = args.learning_rate',
        ),
        ("target_kl ignored", "if args.target_kl is not None and kl > args.target_kl:", "if False:"),
        ("Eq. 4.5: the penalty left out of the loss", PENALTY, "loss = loss"),
        (
            "Eq. 4.5: the penalty's sign flipped",
            PENALTY,
            'loss = loss - args.penalty_coef * penalty(new_mean, b["actions"][idx])',
        ),
        ("no gradient clipping", "clip_grad_norms_(param_lists, args.max_grad_norm)", "pass"),
        ("MS's gradient not clipped", "param_lists.append(list(ms.parameters()))", "pass"),
        (
            "one norm over agent and MS together",
            "norms[start : start + len(net_grads)]",
            "norms",
        ),
        ("norm_adv ignored", "if args.norm_adv:", "if False:"),
        # --std-mode learned
        (
            "learned std: the entropy's sign flipped",
            LOSS,
            "loss = pg_loss + args.ent_coef * entropy_of(log_std, agent.act_dim) + args.vf_coef * v_loss",
        ),
        (
            "learned std: a denominator at the std being trained, not the rollout's",
            'new_logprob, b["behavior_lp"][idx], mb_advantages, args.clip_coef',
            'new_logprob, gaussian_logprob(b["actions"][idx], b["behavior_mean"][idx], std, log_std),'
            " mb_advantages, args.clip_coef",
        ),
        (
            "learned std: the ratio's numerator at the rollout's std, not the one being trained",
            "std, log_std = agent.actor_logstd.exp(), agent.actor_logstd",
            "pass",
        ),
        (
            "learned std: the log-std left out of Adam and agent.pt (not a parameter)",
            "self.actor_logstd = nn.Parameter(torch.zeros(act_dim)) if learned_std else None",
            "self.actor_logstd = torch.zeros(act_dim, requires_grad=True) if learned_std else None",
        ),
        (
            "learned std: the rollout drawn with std 1",
            "draw_std = std.numpy() if torch.is_tensor(std) else std",
            "draw_std = 1.0 if torch.is_tensor(std) else std",
        ),
        (
            "learned std: every rollout with the first std, not the agent's now",
            "else agent.actor_logstd.detach().exp()\n",
            "else torch.ones(agent.act_dim)\n",
        ),
        (
            "learned std: Table 1's flags accepted beside it",
            'if args.std_mode == "learned" and (given :=',
            "if False and (given :=",
        ),
        (
            "a learned agent.pt loaded as a fixed one",
            'learned = ckpt["args"].get("std_mode", "fixed") == "learned"',
            "learned = False",
        ),
        # exact values
        ("rewards left unscaled", SCALED, "return rewards.clip(-10.0, 10.0)"),
        ("scaled rewards not clipped", SCALED, "return rewards / math.sqrt(self.var + 1e-8)"),
        (
            "merge_moments without its delta^2 term",
            "m2 = var * count + batch_var * batch_count + delta**2 * count * batch_count / total",
            "m2 = var * count + batch_var * batch_count",
        ),
        (
            "the normaliser's batch variance unbiased",
            "raw_obs.var(0, unbiased=False)",
            "raw_obs.var(0, unbiased=True)",
        ),
        (
            "the numpy policy without its +-10 clip",
            NUMPY_NORM,
            "x = (raw_obs - mean) * scale if obs_norm.enabled else raw_obs",
        ),
        (
            "the numpy policy normalises with norm_obs off",
            NUMPY_NORM,
            "x = np.clip((raw_obs - mean) * scale, -10.0, 10.0)",
        ),
        (
            "check_args reads ] as open",
            'below_high = value <= high if interval[-1] == "]" else value < high',
            'below_high = value < high if interval[-1] == "]" else value < high',
        ),
        (
            "check_args reads [ as open",
            'above_low = low <= value if interval[0] == "[" else low < value',
            'above_low = low < value if interval[0] == "[" else low < value',
        ),
        # round trips
        (
            "load_agent ignores norm_obs",
            'agent = Agent(ckpt["obs_dim"], ckpt["act_dim"], ckpt["args"]["norm_obs"], low, high, learned)',
            'agent = Agent(ckpt["obs_dim"], ckpt["act_dim"], True, low, high, learned)',
        ),
        (
            "load_agent drops the action bounds",
            'low, high = (None if ckpt.get(k) is None else np.array(ckpt[k]) for k in ("low", "high"))',
            "low, high = None, None",
        ),
        (
            "save_agent drops the action bounds",
            "ckpt.update(low=low, high=high)",
            "ckpt.update(low=None, high=None)",
        ),
        (
            "--save-best saves every iteration",
            "if args.save_best and avg_return > run.best_avg_return:",
            "if args.save_best:",
        ),
        ("--save-best never raises its bar", "run.best_avg_return = avg_return", "pass"),
        (
            "every noisy-test episode from reset(seed=eval_seed)",
            "obs, _ = env.reset(seed=seed + k)",
            "obs, _ = env.reset(seed=seed)",
        ),
        (
            "SIGTERM's handler restored only when the loop ends normally",
            "    finally:\n        for signum, handler in handlers.items():\n"
            "            signal.signal(signum, handler)",
            "    except BaseException:\n        raise\n    for signum, handler in handlers.items():\n"
            "        signal.signal(signum, handler)",
        ),
        # nothing lost: --resume, the run folder, the test's records
        ("a resume forgets Adam's moments", 'self.optimizer.load_state_dict(state["optimizer"])', "pass"),
        ("a resume forgets MS's generator", "self.ms_rng.set_state(ms_rng)", "pass"),
        (
            "a resume keeps progress.csv's rows after resume.pt (those iterations logged twice)",
            "os.truncate(path, progress_bytes)",
            "pass",
        ),
        ("a finished run keeps its resume.pt", 'Path(run_dir, "resume.pt").unlink(missing_ok=True)', "pass"),
        ("SIGTERM and Ctrl-C ignored: the run goes on to its end", "stop.append(signum)", "pass"),
        (
            "--eval-only writes beside the checkpoint by default again",
            "run_dir = os.path.join(args.output_dir, args.run_name or "
            'f"{trained_run}__test__{int(time.time())}")',
            "run_dir = os.path.join(args.output_dir, args.run_name) if args.run_name "
            'else (os.path.dirname(path) or ".")',
        ),
        (
            "--eval-only replaces a test record without --overwrite",
            "if os.path.exists(record) and not args.overwrite:",
            "if False:",
        ),
        (
            "a new run trains into a folder that holds a run",
            "if kept and not args.resume and not args.overwrite:",
            "if False:",
        ),
        ("--resume lets other flags through (and drops them)", "if others:", "if False:"),
    ],
    **RUN_MUTANTS,  # tools/mutants_run.py: the stops, --resume and records; --compile
    "tools/reporting/runs.py": [
        (
            "the early-stopped test reads the final agent's eval files",
            'run["eval_best"], run["eval_best_returns"] = noisy_test(folder, "eval_best")',
            'run["eval_best"], run["eval_best_returns"] = noisy_test(folder, "eval")',
        ),
    ],
    "tools/reporting/aggregates.py": [
        (
            "the IQM's CI is a 50% interval",
            '{"x": x}, interquartile_mean, reps=BOOTSTRAP_REPS)',
            '{"x": x}, interquartile_mean, reps=BOOTSTRAP_REPS, confidence_interval_size=0.5)',
        ),
        (
            "P(improvement)'s CI is a 50% interval",
            '{"p": (x, y)}, probability_of_improvement, reps=BOOTSTRAP_REPS)',
            '{"p": (x, y)}, probability_of_improvement, reps=BOOTSTRAP_REPS, confidence_interval_size=0.5)',
        ),
    ],
    "tools/reporting/groups.py": [
        (
            "the factor pick's tie goes to the smaller factor",
            "return max(f for f, m in means.items() if m >= top - TIE)",
            "return min(f for f, m in means.items() if m >= top - TIE)",
        ),
        (
            "the factor pick reads the final return, not the AUC",
            'means = {f: np.mean([r["auc"] for r in rs])',
            'means = {f: np.mean([r["final_avg_return"] for r in rs])',
        ),
        (
            "Eq. 5.1 read back without |best| (wrong for a negative best return)",
            'return round(1 - (best - run["ms_threshold"]) / abs(best), 2) if best else None',
            'return round(run["ms_threshold"] / best, 2) if best else None',
        ),
        (
            "the factor runs of an env mix its presets",
            "runs = [r for (e, _, p), g in groups.items() if (e, p) == (env, preset) for r in g]",
            "runs = [r for (e, _, p), g in groups.items() if e == env for r in g]",
        ),
    ],
    "tools/reporting/figures.py": [
        (
            "a learned std's curves get a schedule step at every iteration",
            'if r.get("std_preset") == "learned":',
            "if False:",
        ),
        (
            "a learned-std study's profiles and clean-against-noisy figure are not drawn",
            'return next((p for p in ("standard", "learned") if p in presets), None)',
            'return "standard" if "standard" in presets else None',
        ),
    ],
    "tools/reporting/pages.py": [
        (
            "results.md says a learned std's actions were sampled with Table 1's fixed std",
            'std = "the learned std" if learned else "the schedule\'s fixed std"',
            'std = "the schedule\'s fixed std"',
        ),
    ],
    "tools/reporting/tables.py": [
        (
            "the early-stopping table's PPO_MS columns swapped",
            # the two cells are on lines of their own since `ruff format`: the swap spans both
            'cell(ms, base, "test_mean"),\n            cell(ms, base, "test_best_mean"),\n',
            'cell(ms, base, "test_best_mean"),\n            cell(ms, base, "test_mean"),\n',
        ),
        (
            "the IQM over envs leaves out a method not in NAMES (the factor test's)",
            "for name in dict.fromkeys([*NAMES, *sorted({k[1] for k in groups})]):  "
            "# every method of the study",
            "for name in NAMES:",
        ),
    ],
    "tools/reporting/cli.py": [
        (
            "pick-factor accepts a missing factor",
            "if len(by_factor.get(f, [])) < need",
            "if f in by_factor and len(by_factor[f]) < need",
        ),
        (
            "pick-factor without --expect-seeds accepts a factor short of the fullest",
            "need = a.expect_seeds or max((len(rs) for rs in by_factor.values()), default=1)",
            "need = a.expect_seeds or 1",
        ),
    ],
    "tools/declared_tests.py": [
        (
            "the learned-std design keeps an env where PPO is no better than random",
            "if d and unit and (unit > 0 or not positive):",
            "if d and unit:",
        ),
        (
            "the noisy test normalised by PPO's training mean",
            PPO_VALUES,
            '    x = values_of(groups, (env, "ppo", preset), "final_avg_return")',
        ),
        (
            "the early-stopped test is not a primary test",
            'PRIMARY = ("final_avg_return", "test_mean", "test_best_mean")',
            'PRIMARY = ("final_avg_return", "test_mean")',
        ),
        (
            "the clean test normalised by PPO's clean mean",
            'NORMALISED_BY = {"clean_mean": "final_avg_return"}',
            "NORMALISED_BY = {}",
        ),
        (
            "the clean test in the Holm family of the other primary tests",
            'PRIMARY = ("final_avg_return", "test_mean", "test_best_mean")',
            'PRIMARY = ("final_avg_return", "test_mean", "test_best_mean", "clean_mean")',
        ),
    ],
    "run_all.sh": [
        (
            "TUNED_FROM runs ppo_ms_tuned without the picked factor",
            """if [ -n "$TUNED_FROM" ]; then job "$env" "$preset" "$seed" ppo_ms_tuned ppo """
            """--ms-threshold-factor '$f'""",
            """if [ -n "$TUNED_FROM" ]; then job "$env" "$preset" "$seed" ppo_ms_tuned ppo""",
        ),
    ],
}
