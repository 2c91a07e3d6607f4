"""Fake run folders, small constructed studies and the helpers that read a results.md back, shared by the
tooling's tests (tools/test_report.py, tools/test_declared_tests.py, tools/test_reporting_*.py)."""

import contextlib
import io
import itertools
import json
import os
import re
import types

import numpy as np
import report
from reporting.groups import SCORES
from reporting.pages import write_report
from reporting.runs import load_runs

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))  # ppo_ms.py, run_all.sh, results/


def run_report(*flags):
    """report.py's command line, in this process: (returncode, stdout, stderr)."""
    out, err, code = io.StringIO(), io.StringIO(), 0
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            report.main(list(flags))
        except SystemExit as e:
            code = e.code
    return types.SimpleNamespace(returncode=code, stdout=out.getvalue(), stderr=err.getvalue())


def write_fake_run(
    root,
    env_id,
    exp_name,
    seed,
    final,
    returns,
    eval_returns,
    preset="standard",
    penalty_mean_gap=True,
    **summary,
):
    """A finished run's folder as ppo_ms.py writes it, named as run_all.sh names it."""
    run_dir = root / f"{env_id}__{exp_name}__{preset}__s{seed}"
    run_dir.mkdir(parents=True)
    summary = {
        "env_id": env_id,
        "exp_name": exp_name,
        "seed": seed,
        "std_preset": preset,
        "ms_enabled": exp_name != "ppo",
        "global_step": 3000,
        "final_avg_return": final,
        "best_return": max(returns),
        "ms_sample_fraction": 0.05 * seed,
        "ms_clip_share": 0.1 * seed,
        "ms_active_from_step": 1000 * seed,
        "interrupted": False,
        "code_sha256": "c0de",
        "git_commit": "abc1234",
        **summary,
    }
    (run_dir / "summary.json").write_text(json.dumps(summary))
    with open(run_dir / "progress.csv", "w") as f:
        f.write("global_step,episodic_return,penalty" + (",penalty_mean_gap\n" if penalty_mean_gap else "\n"))
        for k, ret in enumerate(returns):
            gap = f",{0.05 / (k + 1)}" if penalty_mean_gap else ""
            f.write(f"{1000 * (k + 1)},{ret},{0.1 / (k + 1)}{gap}\n")
    with open(run_dir / "eval.csv", "w") as f:
        f.write("episode,return,length\n" + "".join(f"{k},{r!r},10\n" for k, r in enumerate(eval_returns)))
    (run_dir / "eval.json").write_text(
        json.dumps({"noise": "mixed", "episodes": len(eval_returns), "mean": float(np.mean(eval_returns))})
    )
    return run_dir


def fake_group(root, env_id, exp_name, finals, offset=0.0, **kw):
    """One fake run per seed 1..n; the noisy-test episodes are final + offset -1, +0, +1."""
    for seed, final in enumerate(finals, start=1):
        write_fake_run(
            root,
            env_id,
            exp_name,
            seed,
            final,
            [1.0, final, 2.0],
            [final + offset + d for d in (-1.0, 0.0, 1.0)],
            **kw,
        )


def write_early_stopped_test(run_dir, returns, stem="eval_best", noise="mixed"):
    """A test's records beside a run (the early-stopped agent's; stem eval_clean, noise none: the clean
    test): <stem>.csv, every episode's return, and <stem>.json."""
    (run_dir / f"{stem}.csv").write_text(
        "episode,return,length\n" + "".join(f"{k},{x!r},10\n" for k, x in enumerate(returns))
    )
    (run_dir / f"{stem}.json").write_text(
        json.dumps({"noise": noise, "episodes": len(returns), "mean": float(np.mean(returns))})
    )


def report_of(root, out, expect=(), figures=False, **kw):
    runs, unfinished = load_runs(str(root))
    return write_report(runs, str(out), unfinished, expect, figures=figures, **kw)[0]


def section(lines, title):
    """The lines of one section of results.md: from its title to the next."""
    start = lines.index(title) + 1
    return lines[
        start : next((k for k in range(start, len(lines)) if lines[k].startswith("## ")), len(lines))
    ]


def row(lines, env, method, section=None):
    start = lines.index(section) if section else 0
    line = next(candidate for candidate in lines[start:] if candidate.startswith(f"| {env} | {method} |"))
    return [c.strip() for c in line.split("|")]


TABLE2, TABLE3 = (
    "## Table 2: final average training return",
    "## Table 3: noisy test, one value per agent (its mean over episodes)",
)


TABLE2, TABLE3 = (
    "## Table 2: final average training return",
    "## Table 3: noisy test, one value per agent (its mean over episodes)",
)


AGGREGATE = "## IQM over envs of normalised scores"


PRIMARY = "## Primary tests: PPO_MS against PPO, paired by seed, pooled over envs"


ROBUSTNESS = "## Robustness of the normalisation: PPO_MS against PPO"


SECONDARY = "## Secondary test: PPO_MS dynamic against PPO, unpaired, pooled over envs"


PER_ENV = "## Per env: {} against PPO, {}: {}"


PAIRED_FINAL, PAIRED_AUC, PAIRED_TEST = (
    PER_ENV.format("PPO_MS", "paired by seed", SCORES[s]) for s in ("final_avg_return", "auc", "test_mean")
)


PAIRED_FINAL, PAIRED_AUC, PAIRED_TEST = (
    PER_ENV.format("PPO_MS", "paired by seed", SCORES[s]) for s in ("final_avg_return", "auc", "test_mean")
)


PAIRED_FINAL, PAIRED_AUC, PAIRED_TEST = (
    PER_ENV.format("PPO_MS", "paired by seed", SCORES[s]) for s in ("final_avg_return", "auc", "test_mean")
)


DYNAMIC_TEST = PER_ENV.format("PPO_MS dynamic", "unpaired", "noisy-test mean")


def sign_flip_by_enumeration(d):
    """The two-sided sign-flip p written out: every sign pattern, |mean(s d)| >= |mean(d)| up to 1e-9."""
    d = np.asarray(d, float)
    stats = np.array([abs(np.mean(np.array(s) * d)) for s in itertools.product((1, -1), repeat=len(d))])
    return float(np.mean(stats >= abs(d.mean()) - 1e-9))


def numpy_bootstrap(columns, statistic, size=0.95, reps=4000, seed=1):
    """A plain-numpy stratified bootstrap: each column resampled with replacement on its own, then the
    percentile interval of statistic(resampled columns)."""
    rng = np.random.default_rng(seed)
    stats = [statistic([c[rng.integers(0, len(c), len(c))] for c in columns]) for _ in range(reps)]
    return np.percentile(stats, [50 - 50 * size, 50 + 50 * size])


def iqm(columns):
    x = np.sort(np.concatenate(columns))
    cut = len(x) // 4
    return x[cut : len(x) - cut].mean()


def cell_interval(cell):
    """'1.08 [0.95, 1.20]' -> (1.08, 0.95, 1.20)."""
    point, low, high = re.fullmatch(r"(\S+) \[(\S+), (\S+)\]", cell).groups()
    return float(point), float(low), float(high)


def constructed_study(root):
    """Two envs x 6 seeds of PPO and PPO_MS: in training Hopper's PPO_MS is above its PPO partner in every
    seed, Ant's about even; the noisy test lies far from the training return (PPO's: +1000 on Hopper, +400 on
    Ant)."""
    ppo = {
        "Hopper-v4": [1000.0, 1400.0, 800.0, 1200.0, 900.0, 1300.0],
        "Ant-v4": [200.0, 260.0, 180.0, 240.0, 300.0, 220.0],
    }
    gain = {
        "Hopper-v4": [300.0, 250.0, 450.0, 200.0, 150.0, 380.0],
        "Ant-v4": [-35.0, 10.0, -8.0, 3.0, -6.0, -2.0],
    }
    test_gain = {
        "Hopper-v4": [500.0, -120.0, 700.0, 310.0, -90.0, 260.0],
        "Ant-v4": [-60.0, 30.0, -90.0, -10.0, -80.0, 5.0],
    }
    offset = {"Hopper-v4": 1000.0, "Ant-v4": 400.0}
    for env in ppo:
        for seed, (x, g, t) in enumerate(zip(ppo[env], gain[env], test_gain[env]), start=1):
            write_fake_run(root, env, "ppo", seed, x, [1.0, x, 2.0], [x + offset[env]])
            write_fake_run(root, env, "ppo_ms", seed, x + g, [1.0, x + g, 2.0], [x + offset[env] + t])
    return ppo, gain, test_gain, offset


def eq_5_1(best, factor):
    return best - (1 - factor) * abs(best)


def factor_study(root, hopper_aucs, walker_aucs):
    """Tuning seeds 101 and 102 of PPO and PPO_MS at four factors (0.8 as plain ppo_ms, as run_all.sh names
    it); each PPO_MS run's threshold is Eq. 5.1 on the best return of its seed's PPO run, and its AUC (the
    mean of [a, a, a]) is given per factor. BipedalWalker's PPO has a negative best return."""
    bests = {"Hopper-v4": (200.0, 300.0), "BipedalWalker-v3": (-50.0, -80.0)}
    for env, aucs in (("Hopper-v4", hopper_aucs), ("BipedalWalker-v3", walker_aucs)):
        for seed, best in zip((101, 102), bests[env]):
            write_fake_run(
                root,
                env,
                "ppo",
                seed,
                best,
                [best, best - 60.0, best - 50.0],
                [best],
                ms_threshold=None,
                ms_active_from_step=None,
            )
            for factor, auc in aucs.items():
                name = "ppo_ms" if factor == 0.8 else f"ppo_ms_f{factor:.2f}"
                write_fake_run(
                    root,
                    env,
                    name,
                    seed,
                    100.0 - auc,
                    [auc] * 3,
                    [auc],  # final: not the AUC
                    ms_threshold=eq_5_1(best, factor),
                    ms_active_from_step=None if factor == 0.9 else 500,
                )


HELDOUT_ENVS = ("LunarLanderContinuous-v3", "Swimmer-v5", "Walker2d-v5")


HELDOUT_PRIMARY = "## Primary tests: PPO_MS against PPO, paired by seed, pooled over envs"


HELDOUT_ROBUST = "## Robustness rows, no claim: PPO_MS against PPO"


def heldout_study(root):
    """3 envs x 5 seeds of PPO and PPO_MS with a training-return scale (PPO's mean minus random) of 1000 on
    Walker2d, 40 on Swimmer and 300 on LunarLander: {score: {env: d by hand}}. PPO's noisy-test means lie
    far from its training returns (its own noisy-test scale would be 1300, 5 and 100), and so do its
    clean-test means."""
    ppo = {
        "Walker2d-v5": [991.77, 1011.77, 1001.77, 996.77, 1006.77],
        "Swimmer-v5": [38.8, 42.8, 40.8, 39.8, 41.8],
        "LunarLanderContinuous-v3": [77.32, 97.32, 87.32, 82.32, 92.32],
    }
    scale = {"Walker2d-v5": 1000.0, "Swimmer-v5": 40.0, "LunarLanderContinuous-v3": 300.0}
    noisy = {  # PPO's noisy-test means
        "Walker2d-v5": [x + 300.0 for x in ppo["Walker2d-v5"]],
        "Swimmer-v5": [5.8, 5.3, 6.3, 5.8, 5.8],
        "LunarLanderContinuous-v3": [x - 200.0 for x in ppo["LunarLanderContinuous-v3"]],
    }
    gain = {  # PPO_MS minus PPO of the same seed, in the env's units
        "final_avg_return": {
            "Walker2d-v5": [100.0, -50.0, 200.0, 150.0, 50.0],
            "Swimmer-v5": [20.0, 10.0, 40.0, -10.0, 30.0],
            "LunarLanderContinuous-v3": [-30.0, 15.0, -15.0, 30.0, -66.0],
        },
        "test_mean": {
            "Walker2d-v5": [-150.0, 80.0, 40.0, -60.0, 20.0],
            "Swimmer-v5": [4.0, 2.0, 6.0, -1.0, 3.0],
            "LunarLanderContinuous-v3": [30.0, -45.0, 15.0, -9.0, 60.0],
        },
        "clean_mean": {
            "Walker2d-v5": [120.0, 90.0, 300.0, 60.0, -30.0],
            "Swimmer-v5": [8.0, 12.0, 4.0, 16.0, 6.0],
            "LunarLanderContinuous-v3": [45.0, 30.0, -15.0, 60.0, 90.0],
        },
    }
    for env in ppo:
        for k, (x, t) in enumerate(zip(ppo[env], noisy[env])):
            g = {s: gain[s][env][k] for s in gain}
            c = 2 * x + 100.0  # PPO's clean-test mean
            for method, (final, test, clean) in (
                ("ppo", (x, t, c)),
                ("ppo_ms", (x + g["final_avg_return"], t + g["test_mean"], c + g["clean_mean"])),
            ):
                folder = write_fake_run(root, env, method, k + 1, final, [1.0, final, 2.0], [test])
                write_early_stopped_test(folder, [clean], "eval_clean", "none")
    return {s: {e: np.array(gain[s][e]) / scale[e] for e in ppo} for s in gain}, gain, noisy


def existing_fake_study(root):
    """A study of the default design with every kind of primary row: constructed_study's two envs, their
    clean and early-stopped tests, and PPO_MS dynamic's (unpaired) runs on Hopper."""
    ppo, _, _, _ = constructed_study(root)
    fake_group(root, "Hopper-v4", "ppo_ms_dynamic", [x + 100.0 for x in ppo["Hopper-v4"]], offset=900.0)
    for k, folder in enumerate(sorted(root.iterdir())):
        final = json.loads((folder / "summary.json").read_text())["final_avg_return"]
        write_early_stopped_test(folder, [2 * final + 7.0 * k], "eval_clean", "none")
        write_early_stopped_test(folder, [final + 50.0 + 3.0 * k, final + 60.0])
