"""The bugs tools/mutate.py plants in the run around ppo_ms.py's method: its stops, --resume and records, and
--compile's one-call step, each group run against its own tests (mutate.py's TESTS). tools/mutants.py holds
them in its table, after the method's own; the same format and rule."""

RESUME_MODE = (
    'given["compile"] = args.compile if {"--compile", "--no-compile"} & set(argv) else saved["compile"]'
)
RUN_MUTANTS = {
    # stops, --resume and the records, against the tests of that code (mutate.py's TESTS)
    "ppo_ms.py (stops, resume, records)": [
        ("a resume restores no weights", 'learner.load_state(state["learner"])', "pass"),
        ("a resume forgets the run's counters", 'vars(run).update(state["run"])', "pass"),
        (
            "a resume forgets Dataset_MS",
            'self.ms_dataset.episodes = deque(state["ms_dataset"])',
            "self.ms_dataset.episodes = deque()",
        ),
        (
            "a resume miscounts Dataset_MS's pairs",
            "self.ms_dataset.num_pairs = sum(len(states) for _, states, _ in self.ms_dataset.episodes)",
            "self.ms_dataset.num_pairs = 0",
        ),
        (
            "a resume forgets the reward scaler",
            'self.reward_scaler.count = state["reward_scaler"]',
            "self.reward_scaler.count = 0.0, 1.0, 1e-4",  # the statistics of a new scaler
        ),
        ("a resume forgets numpy's generator", "np.random.set_state(numpy_rng)", "pass"),
        ("a resume forgets torch's generator", "torch.set_rng_state(torch_rng)", "pass"),
        ("a resume is not recorded in summary.json", "run.resumed_at.append(resumed_step)", "pass"),
        (
            "resume.pt holds no length of progress.csv",
            "save_resume(run_dir, iteration, learner, run, args, progress_file.tell())",
            "save_resume(run_dir, iteration, learner, run, args, 0)",
        ),
        ("--resume reads a foreign resume.pt", 'if state["format"] != RESUME_FORMAT:', "if False:"),
        (
            "--resume of a missing folder says resume.pt is missing",
            "if not os.path.isdir(run_dir):",
            "if False:",
        ),
        (
            "--eval-only --eval-noise none guards eval.json, not eval_clean.json",
            'record = os.path.join(run_dir, "eval_clean.json" if args.eval_noise == "none" else "eval.json")',
            'record = os.path.join(run_dir, "eval.json")',
        ),
        (
            "the test's folder is made before the test (a failed one leaves it behind)",
            "    return run_evaluation(agent, args, env_id, run_dir, trained_by)",
            "    return os.makedirs(run_dir, exist_ok=True) or run_evaluation("
            "agent, args, env_id, run_dir, trained_by)",
        ),
        (
            "a finished run's folder is trained over (only resume.pt refused)",
            'kept = [name for name in ("summary.json", "resume.pt") if',
            'kept = [name for name in ("resume.pt",) if',
        ),
        (
            "the first Ctrl-C stops at once",
            "if stop and signum == signal.SIGINT and not writing_records:",
            "if signum == signal.SIGINT and not writing_records:",
        ),
        (
            "a second Ctrl-C inside an iteration's records stops at once (summary.json lags progress.csv)",
            "            writing_records = True",
            "            writing_records = False",
        ),
        (
            "the records never end (every second Ctrl-C waits for the end of an iteration)",
            "            writing_records = False",
            "            writing_records = True",
        ),
        (
            "a stop asked after the look at it ends the run unsaved (the stop flag read twice)",
            "                    break\n                bar.update(batch_size)",
            "                    pass\n                if stop:\n"
            "                    break\n                bar.update(batch_size)",
        ),
        ("a second Ctrl-C waits for the iteration's end", "raise KeyboardInterrupt", "stop.append(signum)"),
        (
            "SIGTERM is not handled",
            "for s in (signal.SIGINT, signal.SIGTERM)}",
            "for s in (signal.SIGINT,)}",
        ),
        (
            "a stop saves no resume.pt",
            "if interrupted or iteration % args.save_every == 0:",
            "if iteration % args.save_every == 0:",
        ),
        ("the caller's handlers are not given back", "signal.signal(signum, handler)", "pass"),
        ("summary.json names an older resume.pt", "resume_step = run.global_step", "pass"),
        (
            "summary.json written only at the start and the end",
            "summary = save_summary(interrupted=True)  # after progress.csv's row and resume.pt",
            "pass",
        ),
        (
            "a finished run's summary.json says interrupted",
            "summary = save_summary(interrupted=False)",
            "summary = save_summary(interrupted=True)",
        ),
        (
            "an interrupted run exits 0",
            "sys.exit(130)  # as a shell reports Ctrl-C; the run's files are saved",
            "sys.exit(0)",
        ),
        (
            "a flag tyro cannot read prints tyro's box",
            'raise UsageError(tyro_message(box.getvalue()) + " (see --help)") from None',
            "raise",
        ),
        (
            "--resume's bar counts the resumed steps as this process's",
            "initial=done_steps",
            "initial=0",
        ),
    ],
    # --compile's one-call minibatch step, run against the tests of --compile (COMPILE in mutate.py)
    "ppo_ms.py (--compile)": [
        (
            "compiled: no gradient clipping",
            "torch._foreach_mul_(net_grads, torch.clamp(args.max_grad_norm / (norm + 1e-6), max=1.0))",
            "pass",
        ),
        (
            "compiled: one norm over agent and MS together",
            'by_net = [[g for k, g in grads.items() if k.split(".")[0] == net] for net in ("agent", "ms")]',
            "by_net = [list(grads.values())]",
        ),
        ("compiled: Adam's step count not written back", "step.add_(1)", "step = step + 1"),
        (
            "compiled: exp_avg not written back",
            "exp_avg.lerp_(grad, 1 - beta1)",
            "exp_avg = exp_avg.lerp(grad, 1 - beta1)",
        ),
        (
            "compiled: exp_avg_sq not written back",
            "exp_avg_sq.mul_(beta2).addcmul_(grad, grad, value=1 - beta2)",
            "exp_avg_sq = exp_avg_sq.mul(beta2).addcmul(grad, grad, value=1 - beta2)",
        ),
        (
            "compiled: Adam's first moment in place of the gradient's square",
            "exp_avg_sq.mul_(beta2).addcmul_(grad, grad, value=1 - beta2)",
            "exp_avg_sq.mul_(beta2).addcmul_(grad, grad.abs(), value=1 - beta2)",
        ),
        (
            "compiled: the optimizer's state copied at the warm-up, not read at each call",
            "states = {name: optimizer.state[param] for name, param in self.params.items()}",
            "states = self.__dict__.setdefault('s', {n: optimizer.state[p] for n, p in self.params.items()})",
        ),
        (
            "compiled: the learning rate of the warm-up, not the annealed one",
            'lr = torch.tensor(optimizer.param_groups[0]["lr"], dtype=torch.float64)',
            "lr = torch.tensor(3e-4, dtype=torch.float64)",
        ),
        (
            "compiled: the first batch's std and data at every update, not the rollout's",
            "if b is not self.batch:",
            "if self.batch is None:",
        ),
        (
            "compiled: the update silently eager",
            "return self.compiled_step(*inputs) if self.compiled else minibatch_step(*inputs)",
            "return minibatch_step(*inputs)",
        ),
        (
            "compiled: a fallback tries again at every call",
            "            self.compiled = None",
            "            pass",
        ),
        (
            "compiled: a fallback said nowhere",
            'print(f"warning: --compile gave up ({type(e).__name__}); eager from here on", file=sys.stderr)',
            "pass",
        ),
        ("compiled: the compiled steps not counted", "self.calls += 1", "pass"),
        (
            "compiled: Adam's eps inside the square root",
            "(exp_avg_sq.sqrt() / bias2.sqrt() + eps)",
            "(exp_avg_sq / bias2 + eps).sqrt()",
        ),
        (
            "--resume ignores --compile and --no-compile",
            RESUME_MODE,
            'given["compile"] = saved["compile"]',
        ),
        (
            "--resume forgets the saved mode when no flag is given",
            RESUME_MODE,
            'given["compile"] = args.compile',
        ),
        ("a process's mode not recorded", "run.compiled_by_process.append(args.compile)", "pass"),
    ],
    # summary.json after each kind of stop and after a resume, each window of a stop, the machine record,
    # the console's first and last lines: run against their tests (RECORDS in mutate.py)
    "ppo_ms.py (summary, windows, machine, console)": [
        (
            "summary.json names the step of now as resume.pt's",
            'summary["resume_step"] = resume_step',
            'summary["resume_step"] = run.global_step',
        ),
        (
            "a resumed run's summary says no resume.pt until it saves one",
            "resume_step = resumed_step  # the step resume.pt holds",
            "resume_step = None  # the step resume.pt holds",
        ),
        ("a finished run's summary names the resume.pt it deleted", "            resume_step = None", "pass"),
        (
            "summary.json's final_std left out",
            'summary["final_std"] = last_std',
            'summary["final_std"] = None',
        ),
        ("summary.json's final_std the first rollout's", 'last_std = row["std"]', "pass"),
        (
            "the warm-up's seconds not recorded",
            'summary["compile_warmup_s"] = None if warmup_s is None else round(warmup_s, 2)',
            'summary["compile_warmup_s"] = None',
        ),
        (
            "an iteration's summary.json says the run is complete",
            "summary = save_summary(interrupted=True)  # after progress.csv's row and resume.pt",
            "summary = save_summary(interrupted=False)  # after progress.csv's row and resume.pt",
        ),
        (
            "a stop never ends the loop",
            "interrupted = bool(stop)  # one look",
            "interrupted = False  # one look",
        ),
        ("a stopped write leaves its .tmp", 'Path(f"{path}.tmp").unlink(missing_ok=True)', "pass"),
        (
            "SIGTERM kills the process in the middle of a write",
            "signal.signal(signal.SIGTERM, lambda signum, frame: sys.exit(143))",
            "pass",
        ),
        (
            "--resume and --overwrite of a run leave a kill -9's .tmp",
            "    if args.resume or args.overwrite:\n        remove_leftovers(run_dir)",
            "    if False:\n        remove_leftovers(run_dir)",
        ),
        (
            "--eval-only --overwrite leaves a kill -9's .tmp",
            "    if args.overwrite:\n        remove_leftovers(run_dir)",
            "    if False:\n        remove_leftovers(run_dir)",
        ),
        (
            "a stop during the final records still runs the test",
            "elif args.eval_episodes and not stop:",
            "elif args.eval_episodes:",
        ),
        (
            "a second Ctrl-C in the final records stops them (no agent.pt)",
            "        writing_records = True  # the final records",
            "        writing_records = False  # the final records",
        ),
        (
            "a Ctrl-C is not answered until the iteration ends",
            '            os.write(2, ("\\n" * args.progress + answer).encode())',
            "            pass",
        ),
        (
            "every signal is answered",
            "if not stop:  # at once, by os.write",
            "if True:  # at once, by os.write",
        ),
        (
            "the machine record's cpu is platform's guess",
            '"cpu": models[0] if models else platform.processor()',
            '"cpu": platform.processor()',
        ),
        ("the machine record's cores wrong", '"cores": os.cpu_count()', '"cores": 1'),
        (
            "the machine record's os is only the system's name",
            "os=platform.platform()",
            "os=platform.system()",
        ),
        (
            "the machine record's python is the build string",
            "python=platform.python_version()",
            "python=sys.version",
        ),
        (
            "the machine record leaves Box2D out",
            '("torch", "numpy", "gymnasium", "mujoco", "box2d")',
            '("torch", "numpy", "gymnasium", "mujoco")',
        ),
        (
            "the machine record's torch threads the default",
            '"torch_threads": torch.get_num_threads()',
            '"torch_threads": 1',
        ),
        (
            "the start line counts one env's steps a rollout",
            "iterations x {batch_size} steps",
            "iterations x {args.num_steps} steps",
        ),
        (
            "the start line's dropped steps counted for one env",
            "unspent = args.total_timesteps - steps",
            "unspent = args.total_timesteps - num_iterations * args.num_steps",
        ),
        (
            "the end line counts env steps as episodes",
            "(of {s['episodes']} episodes)",
            "(of {s['global_step']} episodes)",
        ),
        (
            "the interrupted line offers a --resume with no resume.pt",
            'then = f"--resume {run_dir} goes on" if resume_step is not None else "no resume.pt yet"',
            'then = f"--resume {run_dir} goes on"',
        ),
        (
            "the end lines do not say the run was interrupted",
            '(" (interrupted)" if s["interrupted"] else "")',
            '("")',
        ),
        (
            "a --no-ms run's default name says ppo_ms",
            '("ppo_ms" if args.ms else "ppo")',
            '("ppo_ms")',
        ),
    ],
}
