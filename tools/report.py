"""Tables and figures of the paper's study from run folders (run_all.sh writes them).

    python tools/report.py --runs runs --out runs_report [--expect-seeds 10] [--readme PAGE.md] [--no-figures]
    python tools/report.py --runs results/heldout/runs --out results/heldout --design heldout --expect-seeds 5
    python tools/report.py best-return --runs runs --env-id Hopper-v4
        [--preset standard --exp-name ppo --seed 1]
    python tools/report.py random-return --env-id Hopper-v4 [--episodes 100] [--seed 0]
    python tools/report.py pick-factor --runs results/factor/runs/tuning --env-id Hopper-v4 [--expect-seeds 3]
    python tools/report.py reference-returns --runs results/5m/runs  # ppo_ms.py's REFERENCE_BEST_RETURNS
    python tools/report.py filmstrip runs/<run>/videos/episode-0.mp4 --out results/filmstrip.png [--frames 6]
    python tools/report.py act-check --runs results/5m/runs  # act_check.json beside each agent.pt lacking one

One run (one seed, one agent) is the unit and gives one number per score: its final average training return,
the area under its learning curve and its noisy-test mean. Groups of 5 or more seeds get an IQM with a
stratified-bootstrap 95% CI, and probabilities of improvement get CIs (rliable, Agarwal et al. 2021); smaller
groups get the mean and every seed's value, with no IQM and no CI. PPO_MS and PPO are compared as pairs by
seed, with the declared tests (declared_tests.py; results/README.md); from Python, report(runs_dir, out_dir).
"""

import argparse
import contextlib
import csv
import functools
import glob
import json
import os
import subprocess
import sys
import textwrap

import numpy as np
from declared_tests import (
    ALPHA,
    DESIGNS,
    EXACT_MAX_PAIRS,
    OWN_FAMILY,
    PERMUTATIONS,
    PRIMARY,
    RANDOM_RETURN,  # noqa: F401
    TEST_RESAMPLES,
    TEST_SEED,
    TIE,
    adjusted,
    base_of,
    bootstrap_ci,
    compared,
    holm,
    normalised_groups,
    outcome,
    paired_differences,
    pooled_differences,
    pooled_test,
    pooled_tests,
    primaries,
    scale,
    scipy_p,
    scored,
    sign_flip_p,
    unpaired_pooled_test,
    values_of,
    weighted_mean,
)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))  # the repository: ppo_ms.py, results/
sys.path.insert(0, ROOT)

MIN_SEEDS = 5  # fewer seeds: no IQM, no CI
BOOTSTRAP_REPS, BOOTSTRAP_SEED = 2000, 0
SCORES = {
    "final_avg_return": "final average training return",
    "auc": "learning curve's AUC",
    "test_mean": "noisy-test mean",
    "test_best_mean": "early-stopped agent's noisy-test mean",
    "clean_mean": "clean-test mean",
}
SHORT = {
    "final_avg_return": "training return",
    "auc": "AUC",
    "test_mean": "noisy test",
    "test_best_mean": "early-stopped test",
    "clean_mean": "clean test",
}
# The paper's numbers, (PPO, PPO_MS): Table 2's final average training return, Table 3's noisy-test mean
PAPER = {
    "final_avg_return": {
        "BipedalWalker-v3": (150.21, 190.15),
        "Ant-v4": (800.32, 1100.42),
        "Hopper-v4": (1450.77, 2270.31),
        "HalfCheetah-v4": (1179.65, 1730.74),
    },
    "test_mean": {
        "BipedalWalker-v3": (75.23, 170.82),
        "Ant-v4": (943.21, 1243.21),
        "Hopper-v4": (1489.08, 2420.57),
        "HalfCheetah-v4": (432.1, 1003.31),
    },
}
NAMES = {
    "ppo": "PPO",
    "ppo_ms": "PPO_MS",
    "ppo_ms_selected": "PPO_MS selected",
    "ppo_ms_dynamic": "PPO_MS dynamic",
    "ppo_weak": "PPO weak base",
    "ppo_ms_weak": "PPO_MS weak base",
}
PAPER_METHODS = ("ppo", "ppo_ms")  # the paper's figures; the study's questions get a figure of their own
UNPAIRED = ("ppo_ms_dynamic",)  # their runs share only the first iteration with PPO's of the seed: not pairs
# Per design of DESIGNS: the page that declares its tests, the title of its robustness table
DECLARED_IN = {"default": "results/README.md", "heldout": "results/heldout/README.md"}
ROBUSTNESS = {"default": "Robustness of the normalisation", "heldout": "Robustness rows, no claim"}


def markers(block="results"):
    """The README lines that enclose a generated block: one block per study (results, results-5m, ...)."""
    return f"<!-- {block}:begin -->", f"<!-- {block}:end -->"


# progress.csv's training columns: a PPO_MS run shares them with the PPO run of its seed until MS activates
SHARED_COLUMNS = (
    "global_step",
    "episodic_return",
    "std",
    "learning_rate",
    "policy_loss",
    "value_loss",
    "entropy",
    "approx_kl",
    "agent_clip_fraction",
)


class ReportError(Exception):
    """Input that report.py refuses: one error line, exit code 2."""


# ----------------------------------------------------------------------------- reading runs
def read_csv(path):
    if not os.path.exists(path):
        return []
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def name_fields(name):
    """run_all.sh's run name <env>__<method>__<preset>__s<seed> as summary fields ({} for other names)."""
    parts = name.split("__")
    if len(parts) != 4 or not parts[3].startswith("s") or not parts[3][1:].isdigit():
        return {}
    return {"env_id": parts[0], "exp_name": parts[1], "std_preset": parts[2], "seed": int(parts[3][1:])}


def noisy_test(folder, stem="eval"):
    """(eval.json's fields, every episode's return); without eval.json's mean, the mean of eval.csv's.
    stem eval_best: the early-stopped agent's test (run_all.sh's EVAL_BEST=1)."""
    try:
        returns = [float(r["return"]) for r in read_csv(os.path.join(folder, f"{stem}.csv"))]
    except (KeyError, TypeError, ValueError) as e:
        raise ReportError(
            f"{os.path.join(folder, stem + '.csv')}: not a noisy test's returns ({e})"
        ) from None
    info = {}
    if os.path.exists(os.path.join(folder, f"{stem}.json")):
        with open(os.path.join(folder, f"{stem}.json")) as f:
            info = json.load(f)
    if "mean" not in info and returns:
        info["mean"] = float(np.mean(returns))
    return info, returns


def area_under_curve(progress):
    """The AUC score: the mean of progress.csv's episodic_return over every iteration that has one."""
    returns = [float(r["episodic_return"]) for r in progress if r.get("episodic_return", "") != ""]
    return float(np.mean(returns)) if returns else None


def load_runs(runs_dir):
    """(finished, unfinished) runs. A run is a folder under runs_dir or a <name>.log there; it finished when
    its summary.json exists and does not say interrupted. Finished runs carry progress.csv, auc and
    test_mean."""
    if not os.path.isdir(runs_dir):
        raise ReportError(f"no folder {runs_dir!r}")
    entries = os.listdir(runs_dir)
    names = {e for e in entries if os.path.isdir(os.path.join(runs_dir, e))}
    finished, unfinished = [], []
    for name in sorted(names | {e[: -len(".log")] for e in entries if e.endswith(".log")}):
        folder = os.path.join(runs_dir, name)
        run = {
            **name_fields(name),
            "name": name,
            "folder": folder,
            "log": folder + ".log" if os.path.exists(folder + ".log") else None,
        }
        if not os.path.exists(os.path.join(folder, "summary.json")):
            unfinished.append({**run, "reason": "no summary.json"})
            continue
        with open(os.path.join(folder, "summary.json")) as f:
            run.update(json.load(f))
        if run.get("interrupted"):
            unfinished.append({**run, "reason": "interrupted"})
            continue
        run["progress"] = read_csv(os.path.join(folder, "progress.csv"))
        run["auc"] = area_under_curve(run["progress"])
        run["eval"], run["eval_returns"] = noisy_test(folder)
        run["test_mean"] = run["eval"].get("mean")
        run["eval_best"], run["eval_best_returns"] = noisy_test(folder, "eval_best")
        run["test_best_mean"] = run["eval_best"].get("mean")
        run["eval_clean"], run["eval_clean_returns"] = noisy_test(folder, "eval_clean")  # the clean test
        run["clean_mean"] = run["eval_clean"].get("mean")
        finished.append(run)
    return finished, unfinished


def best_return(runs, env_id, preset, exp_name, seed=None):
    """Eq. 5.1's PPO_BestReturn: the best training episode over the group's runs (or of one seed's run)."""
    values = [
        r["best_return"]
        for r in runs
        if (r["env_id"], r.get("std_preset"), r.get("exp_name")) == (env_id, preset, exp_name)
        and r["best_return"] is not None
        and seed in (None, r["seed"])
    ]
    return max(values) if values else None


def reference_returns(runs, preset="standard", exp_name="ppo"):
    """ppo_ms.py's REFERENCE_BEST_RETURNS: per env, the median over seeds of each PPO run's best training
    episode (the best return a single PPO run typically reaches), and the runs' seeds and budgets."""
    out = {}
    for (env, name, p), g in groups_of(runs).items():
        if (name, p) == (exp_name, preset) and g:
            out[env] = (
                round(float(np.median([r["best_return"] for r in g])), 1),
                [r["seed"] for r in g],
                sorted({str(r.get("total_timesteps", "?")) for r in g}),
            )
    return out


def random_return(env_id, episodes, seed):
    """Mean episode return of uniform random actions: the 0 of the normalised scores."""
    import gymnasium as gym

    env = gym.make(env_id)
    env.action_space.seed(seed)
    returns = []
    for k in range(episodes):
        env.reset(seed=seed + k)
        total, done = 0.0, False
        while not done:
            _, reward, terminated, truncated, _ = env.step(env.action_space.sample())
            total, done = total + float(reward), terminated or truncated
        returns.append(total)
    env.close()
    return float(np.mean(returns))


def code_versions(runs):
    """{sha256 of ppo_ms.py ("unknown" where a run lacks it): [runs]}."""
    out = {}
    for r in runs:
        out.setdefault(r.get("code_sha256") or "unknown", []).append(r)
    return dict(sorted(out.items()))


def newest_commit(commits):
    """The newest of these git commits in this checkout's history (None without git or history)."""
    here = os.path.dirname(os.path.abspath(__file__))
    try:
        history = subprocess.run(["git", "-C", here, "rev-list", "HEAD"], capture_output=True, text=True)
    except OSError:
        return None
    return next((c for c in history.stdout.split() if c in commits), None)


def version_lines(runs):
    """One line per sha256 of ppo_ms.py (the identity), and the git commits HEAD was on as the runs ended."""
    lines = []
    for sha, rs in code_versions(runs).items():
        commits = sorted({str(r["git_commit"]) for r in rs if r.get("git_commit")})
        if len(commits) > 1:
            newest = newest_commit(commits)
            git = f"; HEAD was one of {len(commits)} git commits when they finished, " + (
                f"the newest {newest}" if newest else ", ".join(commits)
            )
        else:
            git = f", git {commits[0]}" if commits else ""
        lines.append(f"Code: ppo_ms.py sha256 {sha} ({len(rs)} runs{git}).")
    return lines or ["Code: no finished runs."]


# ----------------------------------------------------------------------------- statistics (rliable)
@contextlib.contextmanager
def bootstrap_seed():
    """rliable 1.2 resamples with numpy's global generator (it ignores random_state): seed it, restore it."""
    state = np.random.get_state()
    np.random.seed(BOOTSTRAP_SEED)
    try:
        yield
    finally:
        np.random.set_state(state)


def interquartile_mean(scores):
    """rliable's metrics.aggregate_iqm (scipy's trim_mean of the pooled values, 25% cut on each side) in
    numpy: rliable calls it once per resample, and scipy's overhead made it most of report.py's time."""
    x = np.sort(np.ravel(scores))
    cut = int(0.25 * len(x))
    return np.array([x[cut : len(x) - cut].mean()])


def iqm_ci(scores):
    """IQM of a runs x envs array (values pooled, 25% cut on each side), its stratified-bootstrap 95% CI."""
    from rliable import library as rly

    x = np.asarray(scores, float).reshape(len(scores), -1)
    with bootstrap_seed():
        point, ci = rly.get_interval_estimates({"x": x}, interquartile_mean, reps=BOOTSTRAP_REPS)
    return float(point["x"][0]), tuple(float(v) for v in np.ravel(ci["x"]))


def probability_of_improvement(x, y):
    """rliable's metrics.probability_of_improvement in numpy (it calls scipy once per env and resample): per
    env, P(X > Y) + P(X = Y) / 2 over all pairs of runs (Mann-Whitney's U / (n m)), averaged over envs."""
    x, y = x[:, None, :], y[None, :, :]
    return float(np.mean(np.sum((x > y) + 0.5 * (x == y), axis=(0, 1)) / (x.shape[0] * y.shape[1])))


def improvement(x, y, with_ci=True):
    """P(X > Y) of two runs x envs arrays (Mann-Whitney per env, averaged over envs), its 95% CI or None."""
    from rliable import library as rly

    x, y = (np.asarray(a, float).reshape(len(a), -1) for a in (x, y))
    if not with_ci:
        return probability_of_improvement(x, y), None
    with bootstrap_seed():
        point, ci = rly.get_interval_estimates({"p": (x, y)}, probability_of_improvement, reps=BOOTSTRAP_REPS)
    return float(point["p"]), tuple(float(v) for v in np.ravel(ci["p"]))


def interval(point, ci, digits=1, sign=""):
    return f"{point:{sign}.{digits}f} [{ci[0]:{sign}.{digits}f}, {ci[1]:{sign}.{digits}f}]"


def fmt_p(p):
    return "n/a" if p is None else f"{p:.1e}" if p < 1e-4 else f"{p:.4f}"


def fmt(x, digits=1):
    return "n/a" if x is None else f"{x:.{digits}f}"


@functools.cache
def iqm_cell(values, digits=1):
    """'IQM [CI]' of a tuple of per-seed values, or no number at all below MIN_SEEDS seeds."""
    return interval(*iqm_ci(values), digits=digits) if len(values) >= MIN_SEEDS else f"n/a (n < {MIN_SEEDS})"


# ----------------------------------------------------------------------------- groups
def key_of(run):
    return run["env_id"], run.get("exp_name", "?"), run.get("std_preset", "standard")


def groups_of(runs, unfinished=()):
    """{(env_id, exp_name, std_preset): finished runs by seed}; a group whose runs all failed stays, empty."""
    out = {}
    named = [u for u in unfinished if "env_id" in u]
    for r in sorted([*runs, *named], key=lambda r: (*key_of(r), r["seed"])):
        out.setdefault(key_of(r), []).extend([] if "reason" in r else [r])
    return dict(sorted(out.items(), key=lambda item: (item[0][0], item[0][2], item[0][1])))


def seeds_counter(groups, unfinished, expect):
    """seeds(key, score): 'have of expected' for a group's runs with the score, naming the seeds without it.
    Expected: --expect-seeds (N for all, METHOD=N for one method), else the largest seed count, finished or
    not, among the env's methods."""
    tried = {k: {r["seed"] for r in g} for k, g in groups.items()}
    for u in unfinished:
        if "env_id" in u:
            tried[key_of(u)].add(u["seed"])
    largest = {env: max(len(s) for (e, _, _), s in tried.items() if e == env) for env, _, _ in tried}
    given = dict(e.split("=") if "=" in e else ("", e) for e in expect)

    def seeds(key, score):
        have = {r["seed"] for r in scored(groups[key], score)}
        expected = max(int(given.get(key[1], given.get("", largest[key[0]]))), len(have))
        missing = ", ".join(f"s{s}" for s in sorted(tried[key] - have))
        return f"{len(have)} of {expected}" + (f" (not {missing})" if missing else "")

    return seeds


def label(exp_name, preset):
    name = NAMES.get(exp_name, exp_name)
    if exp_name.startswith("ppo_ms_f"):  # the factor sweep's runs (run_all.sh SWEEP=1)
        name = f"PPO_MS factor {exp_name[len('ppo_ms_f') :]}"
    elif exp_name == "ppo_ms_tuned":  # the factor picked on the tuning seeds (run_all.sh TUNED_FROM=)
        name = "PPO_MS picked factor"
    return name if preset == "standard" else f"{name} ({preset})"


def paper_value(key, score):
    env, name, preset = key
    if name not in PAPER_METHODS or preset != "standard":
        return None
    return PAPER.get(score, {}).get(env, (None, None))[name == "ppo_ms"]


def matrix(groups, keys, score, normalise=False):
    """Runs x envs array of a score over the seeds all groups in keys have; normalised: PPO 1, random 0."""
    common = set.intersection(*({r["seed"] for r in scored(groups[k], score)} for k in keys))
    columns = []
    for env, name, preset in keys:
        x = np.array([r[score] for r in scored(groups[(env, name, preset)], score) if r["seed"] in common])
        columns.append((x - RANDOM_RETURN[env]) / scale(groups, env, preset, score) if normalise else x)
    return np.stack(columns, axis=1)


def scores_in(groups):
    """The scores some run of the study has (the early-stopped test only where EVAL_BEST=1 made one)."""
    return [s for s in SCORES if any(r.get(s) is not None for g in groups.values() for r in g)]


def normalisable(groups, name):
    """Envs with a random-policy return where PPO and the method both have runs with every score."""
    return [
        env
        for env in sorted({k[0] for k in groups})
        if env in RANDOM_RETURN
        and all(
            scored(groups.get((env, n, "standard"), []), s) for n in ("ppo", name) for s in scores_in(groups)
        )
    ]


def fullest(groups, keys):
    """The keys whose group has the most seeds: an average over envs leaves out an env still filling up."""
    counts = {k: len({r["seed"] for r in groups[k]}) for k in keys}
    return [k for k in keys if counts[k] == max(counts.values(), default=0)]


# ----------------------------------------------------------------------------- tables
def score_table(groups, score, seeds):
    """Table 2 or 3, one value per run: mean, IQM [95% CI] (5+ seeds), each seed's, PPO_MS minus PPO."""
    lines = header(
        "env",
        "method",
        "seeds",
        "mean",
        "IQM [95% CI]",
        "per seed",
        "paper (5M steps)",
        "minus PPO, per seed",
    )
    for key, g in groups.items():
        x = [r[score] for r in scored(g, score)]
        paired = ", ".join(f"{d:+.1f}" for d in paired_differences(groups, key, score))
        cells = [
            seeds(key, score),
            fmt(np.mean(x) if x else None),
            iqm_cell(tuple(x)),
            ", ".join(f"{v:.1f}" for v in x),
            fmt(paper_value(key, score), 2),
            "not pairs" if key[1] in UNPAIRED else paired,
        ]
        lines.append(f"| {key[0]} | {label(*key[1:])} | {' | '.join(cells)} |")
    return lines


def noise_line(runs, test="eval"):
    tested = [r for r in runs if r[test]]
    noise = sorted({str(r[test].get("noise", "?")) for r in tested})
    episodes = sorted({str(r[test].get("episodes", len(r[f"{test}_returns"]))) for r in tested})
    return [f"Noise: {', '.join(noise) or 'none'}; episodes per agent: {', '.join(episodes) or 'none'}.", ""]


def improvement_cell(groups, keys, score):
    """rliable's P(variant > its base), unpaired, averaged over the keys' envs: 'P [95% CI]' (5+ seeds),
    or 'P'."""
    x, y = matrix(groups, keys, score), matrix(groups, [base_of(k) for k in keys], score)
    if not (len(x) and len(y)):
        return "n/a"
    p = improvement(x, y, min(len(x), len(y)) >= MIN_SEEDS)
    return fmt(p[0], 2) if p[1] is None else interval(*p, digits=2)


def names_of(name, preset):
    """(the variant's label, its base's label)."""
    return label(name, preset), label(base_of(("", name, preset))[1], preset)


def header(*cells):
    return ["| " + " | ".join(cells) + " |", "|" + "-|" * len(cells)]


def pooled_row(score, t, p_holm, what, improvement_p, role=()):
    """A row of a pooled test: score, [role], n, mean [95% CI], [pairs above 0], p, Holm p, result, P."""
    above = [f"{t['above']} of {t['n']}"] if "above" in t else []
    cells = [
        SCORES[score],
        *role,
        str(t["n"]),
        interval(t["mean"], t["ci"], 2, "+"),
        *above,
        fmt_p(t["p"]),
        fmt_p(p_holm),
        outcome(p_holm, t["mean"], what),
        improvement_p,
    ]
    return "| " + " | ".join(cells) + " |"


def pooled_rows(groups, name, preset, tests, holm_p, envs, what, role=lambda score: ()):
    """A pooled table's rows, one per score with a test (envs[score]: its envs), rliable's unpaired P over
    the fullest of those envs beside each."""
    cells = {
        s: improvement_cell(groups, fullest(groups, [(e, name, preset) for e in envs[s]]), s)
        for s, t in tests.items()
        if t
    }
    return [pooled_row(s, tests[s], holm_p[s], what, cell, role(s)) for s, cell in cells.items()]


def primary_tables(groups, name, preset, design="default"):
    """The declared pooled tests of a paired variant against PPO on normalised differences under a design
    of DESIGNS, and the robustness check of the normalisation (the held-out design: its declared robustness
    rows): (primary table, robustness table)."""
    family, _, alone = DESIGNS[design]
    strata, tests, holm_p = pooled_tests(
        groups, name, preset, [s for s in SCORES if s in family + alone], design
    )
    if not any(strata.values()):
        return [], []
    what, base = names_of(name, preset)
    envs = ", ".join(sorted(set().union(*strata.values())))
    default = design == "default"
    lines = [
        f"{what} minus {base} of the same seed, divided by {base}'s mean "
        + (
            f"minus the random return on the env (d, the normalised score's difference: {base} 1, random 0)"
            if default
            else "final training return minus the random return on the env, the same scale for every "
            "score (d)"
        )
        + f", pooled over {envs}. p: "
        "two-sided sign-flip permutation test of the mean of d (exact over all 2^n sign patterns up to "
        f"{EXACT_MAX_PAIRS} pairs, else {PERMUTATIONS:,} random ones, seed {TEST_SEED}); CI: percentile "
        f"bootstrap, seeds resampled within each env ({TEST_RESAMPLES:,} resamples, seed {TEST_SEED}). "
        f"Holm over the {primaries(tests, family)} primary tests; a test passes when its Holm-adjusted p < "
        f"{ALPHA}"
        + (
            ". The AUC's test is secondary, a family of its own."
            if default
            else ", in the direction of the sign of its mean."
        )
        + (
            " The clean test (the agent alone on un-noised states) is a primary test in a family of its "
            "own, its d divided by PPO's mean final training return minus the random return."
            if default and tests.get("clean_mean")
            else ""
        ),
        "",
        *header(
            "score",
            "test",
            "pairs",
            "mean of d [95% CI]",
            "pairs above 0",
            "p",
            "Holm p",
            "result",
            f"P({what} > {base}), unpaired, mean over envs [95% CI]",
        ),
    ]
    lines += pooled_rows(
        groups,
        name,
        preset,
        tests,
        holm_p,
        strata,
        what,
        role=lambda s: [
            "primary" if s in family else "primary, own family" if s in OWN_FAMILY else "secondary"
        ],
    )
    if not default:
        return lines, robustness_rows(strata, family)
    wilcoxon = {}
    for s in PRIMARY + OWN_FAMILY:
        d = np.concatenate(list(strata[s].values())) if strata[s] else np.zeros(0)
        p = scipy_p("wilcoxon", d) if len(d) else None
        wilcoxon[s] = None if p is None else {"n": len(d), "p": p, "mean": d.mean(), "median": np.median(d)}
    standardised = {
        s: pooled_differences(groups, name, preset, s, "standardised") for s in PRIMARY + OWN_FAMILY
    }
    checks = {
        "sign-flip, standardised differences": {
            s: pooled_test(x) if x else None for s, x in standardised.items()
        },
        "Wilcoxon signed-rank, d": wilcoxon,
    }
    robust = [
        f"The same pooled test on standardised differences, (x_{what} - x_{base}) / the std (ddof 1) "
        f"of {base}'s seeds on the env, and the two-sided Wilcoxon signed-rank test (scipy) on d; each "
        "Holm over the primary scores.",
        "",
        *header(
            "check", "score", "pairs", "effect", "p", "Holm p", "result", "same result as the primary test"
        ),
    ]
    for check, results in checks.items():
        check_p = adjusted(results)
        for s, t in results.items():
            if t and tests[s]:
                effect = (
                    f"median of d {t['median']:+.2f}"
                    if "median" in t
                    else f"mean {interval(t['mean'], t['ci'], 2, '+')} stds"
                )
                result = outcome(check_p[s], t["mean"], what)
                same = "yes" if result == outcome(holm_p[s], tests[s]["mean"], what) else "no"
                robust.append(
                    f"| {check} | {SCORES[s]} | {t['n']} | {effect} | {fmt_p(t['p'])} | "
                    f"{fmt_p(check_p[s])} | {result} | {same} |"
                )
    return lines, robust


def robustness_rows(strata, family):
    """The held-out design's robustness rows, no claim (strata: {score: {env: d}}): per primary score each
    env left out in turn (the mean of d and its sign-flip p over the other envs' pairs), the largest env's
    share of the sum of d, and the median of d."""
    lines = [
        "Read after the primary tests; they carry no claim. Each env left out in turn: the mean of d over "
        "the other envs' pairs and its two-sided sign-flip p (no correction); the env whose pairs give the "
        "largest share of the sum of d (above 100%: the other envs' pairs pull the other way); the median "
        "of d over all pairs.",
        "",
        *header("score", "row", "pairs", "value", "p"),
    ]
    for s in (s for s in SCORES if s in family and strata[s]):
        d = np.concatenate(list(strata[s].values()))
        for env in sorted(strata[s]) if len(strata[s]) > 1 else []:
            rest = np.concatenate([x for e, x in strata[s].items() if e != env])
            lines.append(
                f"| {SCORES[s]} | {env} left out | {len(rest)} | mean of d {rest.mean():+.2f} | "
                f"{fmt_p(sign_flip_p(rest))} |"
            )
        env, share = largest_share(strata[s])
        lines += [
            f"| {SCORES[s]} | the largest env's share of the sum of d | {len(d)} | {env} {share:.0%} | |",
            f"| {SCORES[s]} | median of d | {len(d)} | {np.median(d):+.2f} | |",
        ]
    return lines


def secondary_table(groups, name, preset):
    """The declared secondary test of an unpaired variant (the dynamic threshold) against PPO, pooled."""
    samples = {s: normalised_groups(groups, name, preset, s) for s in SCORES}
    if not any(samples.values()):
        return []
    what, base = names_of(name, preset)
    tests = {s: unpaired_pooled_test(x) if x else None for s, x in samples.items()}
    holm_p = adjusted(tests)
    envs = ", ".join(sorted(set().union(*samples.values())))
    lines = [
        f"Not pairs: {what}'s runs share only their first iteration with {base}'s of the same seed, so "
        f"they are compared group against group. Over {envs}: the mean over envs of the difference of "
        f"the normalised group means ({base} 1, random 0); CI: each group of each env resampled on its "
        f"own ({TEST_RESAMPLES:,} resamples); p: the method labels shuffled within each env "
        f"({PERMUTATIONS:,} times, seed {TEST_SEED}). Holm over the "
        f"{primaries(tests)} scores as above (the "
        "AUC: its own" + (", the clean test: its own" if tests.get("clean_mean") else "") + "); a "
        "secondary test, never a primary claim.",
        "",
        *header(
            "score",
            "seeds",
            "mean difference [95% CI]",
            "p",
            "Holm p",
            "result",
            f"P({what} > {base}), unpaired, mean over envs [95% CI]",
        ),
    ]
    lines += pooled_rows(groups, name, preset, tests, holm_p, samples, what)
    return lines


def per_env_table(groups, name, preset, score):
    """Descriptive rows, one per env: the variant against its base in the env's own units; paired by seed
    (sign-flip p), or for an unpaired variant group against group (exact Mann-Whitney p); Holm over the
    rows."""
    what, base = names_of(name, preset)
    paired, rows = name not in UNPAIRED, []
    for key in sorted(compared(groups, name, preset)):
        a, b = (values_of(groups, k, score) for k in (key, base_of(key)))
        if paired:
            d = paired_differences(groups, key, score)
            strata, n, count = [(1.0, d)], len(d), f"{len(d)}"
            above, p = [f"{sum(x > 0 for x in d)} of {len(d)}"], sign_flip_p(d) if d else None
        else:
            strata, n, count, above = [(1.0, a), (-1.0, b)], min(len(a), len(b)), f"{len(a)} vs {len(b)}", []
            p = scipy_p("mannwhitneyu", a, b, method="exact") if n else None
        if n:
            mean = weighted_mean(strata)
            diff = (
                interval(mean, bootstrap_ci(strata), sign="+")
                if n >= MIN_SEEDS
                else f"{mean:+.1f} (n < {MIN_SEEDS})"
            )
            rows.append((key, [count, fmt(np.mean(b)), diff, *above], p))
    if not rows:
        return []
    if paired:
        lines = [
            f"{what} minus {base} of the same seed, in the env's units; CI: bootstrap over the pairs "
            f"({MIN_SEEDS}+ pairs). p: two-sided sign-flip test (exact up to {EXACT_MAX_PAIRS} pairs); "
            "Holm over this table's rows. Descriptive.",
            "",
            *header(
                "env",
                "pairs",
                f"{base} mean",
                "mean difference [95% CI]",
                "pairs above 0",
                "p",
                "Holm p",
                f"P({what} > {base}), unpaired [95% CI]",
            ),
        ]
    else:
        lines = [
            f"Not pairs (they share only the first iteration): {what}'s mean minus {base}'s, in the "
            f"env's units; CI: each group resampled on its own ({MIN_SEEDS}+ seeds each). p: two-sided "
            "exact Mann-Whitney; Holm over this table's rows. Descriptive.",
            "",
            *header(
                "env",
                "seeds",
                f"{base} mean",
                "difference of the means [95% CI]",
                "p",
                "Holm p",
                f"P({what} > {base}), unpaired [95% CI]",
            ),
        ]
    for (key, cells, p), p_holm in zip(rows, holm([p for *_, p in rows])):
        cells += [fmt_p(p), fmt_p(p_holm), improvement_cell(groups, [key], score)]
        lines.append(f"| {key[0]} | {' | '.join(cells)} |")
    return lines


def aggregate_table(groups):
    """IQM over envs of normalised scores, per method: on the envs it shares with PPO, the fullest ones."""
    envs = {env for env, _, _ in groups}
    randoms = ", ".join(f"{e} {v:g}" for e, v in RANDOM_RETURN.items() if e in envs)
    lines = [
        "Normalised score per env: (x - random) / (PPO mean - random), so PPO's mean over seeds is 1 "
        f"and a uniform random policy 0 ({randoms}); over the envs where the method has the most seeds, "
        "and the seeds all of them have.",
        "",
        *header("method", "envs", "seeds per env", *(f"IQM, {SHORT[s]} [95% CI]" for s in scores_in(groups))),
    ]
    for name in dict.fromkeys([*NAMES, *sorted({k[1] for k in groups})]):  # every method of the study
        keys = fullest(groups, [(e, name, "standard") for e in normalisable(groups, name)])
        if len(keys) < 2:
            continue
        envs = [k[0] for k in keys]
        x = [matrix(groups, keys, s, normalise=True) for s in scores_in(groups)]
        cells = [
            interval(*iqm_ci(v), digits=2)
            if len(v) >= MIN_SEEDS
            else f"mean {fmt(np.mean(v) if len(v) else None, 2)} (n < {MIN_SEEDS})"
            for v in x
        ]
        seeds = " / ".join(dict.fromkeys(str(len(v)) for v in x))
        lines.append(f"| {label(name, 'standard')} | {', '.join(envs)} | {seeds} | {' | '.join(cells)} |")
    return lines if len(lines) > 4 else []


def shares_table(groups, seeds):
    """Table 4: MS's shares of sampled and of clipped actions, over the seeds where MS activated."""
    lines = [
        "| env | method | seeds | MS sampled | agent sampled | MS share of clipped | "
        "agent share of clipped | MS active from step (per seed) |",
        "|-|-|-|-|-|-|-|-|",
    ]
    for key, g in groups.items():
        if not key[1].startswith("ppo_ms") or not g:
            continue
        active = [r for r in g if r["ms_active_from_step"] is not None]
        steps = ", ".join(str(r["ms_active_from_step"]) for r in g)
        row = f"| {key[0]} | {label(*key[1:])} ({len(active)} of {len(g)} seeds active) | {seeds(key, None)}"
        if not active:
            lines.append(f"{row} | MS never active | | | | {steps} |")
            continue
        ms = [100 * np.mean([r[k] for r in active]) for k in ("ms_sample_fraction", "ms_clip_share")]
        lines.append(
            row + "".join(f" | {v:.2f}%" for v in (ms[0], 100 - ms[0], ms[1], 100 - ms[1])) + f" | {steps} |"
        )
    return lines


def first_difference(run, base):
    """The first global_step at which run's progress.csv differs from base's in SHARED_COLUMNS, or None."""
    for row, base_row in zip(run["progress"], base["progress"]):
        if any(row.get(c) != base_row.get(c) for c in SHARED_COLUMNS):
            return int(row["global_step"])
    shorter, longer = sorted((run["progress"], base["progress"]), key=len)
    return None if len(shorter) == len(longer) else int(longer[len(shorter)]["global_step"])  # one stopped


def pairing_table(groups):
    """Each PPO_MS run against the PPO run of its seed: the same numbers up to the step MS activated at?"""
    lines = [
        "| env | method | pairs identical until MS activated | per seed: first differing step "
        "(MS active from) |",
        "|-|-|-|-|",
    ]
    for key, g in groups.items():
        base = {r["seed"]: r for r in groups.get(base_of(key), [])}
        pairs = [(r, base[r["seed"]]) for r in g if r["seed"] in base and r["progress"]]
        if not pairs or not all(b["progress"] for _, b in pairs):
            continue
        cells, same = [], 0
        for r, b in pairs:
            diff, active = first_difference(r, b), r["ms_active_from_step"]
            same += diff is None or (active is not None and diff > active)
            cells.append(f"s{r['seed']}: {diff or 'none'} ({'never' if active is None else active})")
        lines.append(f"| {key[0]} | {label(*key[1:])} | {same} of {len(pairs)} | {', '.join(cells)} |")
    return lines if len(lines) > 2 else []


def early_stopping_table(groups):
    """What early stopping (agent_best.pt) and MS each buy on the noisy test, in the env's units: per env
    and preset, differences paired by seed against the PPO final agent of the same seed. Descriptive."""
    lines = [
        "The noisy-test mean of each agent minus that of the final PPO agent of the same seed (the same "
        "training run for PPO's early-stopped agent), in the env's units: mean over seeds and the pairs "
        "above 0. Early-stopped: agent_best.pt, the agent as it was at the run's best training episode. "
        "Descriptive.",
        "",
        *header(
            "env", "PPO final agent: mean", "PPO early-stopped", "PPO_MS final agent", "PPO_MS early-stopped"
        ),
    ]

    def cell(runs, base, score):
        d = [r[score] - base[r["seed"]] for r in scored(runs, score) if r["seed"] in base]
        return f"{np.mean(d):+.1f} ({sum(x > 0 for x in d)} of {len(d)})" if d else "n/a"

    for (env, name, preset), g in groups.items():
        ms = groups.get((env, "ppo_ms", preset), [])
        if name != "ppo" or not scored(g, "test_best_mean"):
            continue
        base = {r["seed"]: r["test_mean"] for r in scored(g, "test_mean")}
        cells = [
            fmt(np.mean(list(base.values())) if base else None),
            cell(g, base, "test_best_mean"),
            cell(ms, base, "test_mean"),
            cell(ms, base, "test_best_mean"),
        ]
        lines.append(f"| {env}{'' if preset == 'standard' else f' ({preset})'} | {' | '.join(cells)} |")
    return lines if len(lines) > 4 else []


def factor_of(run, groups):
    """Eq. 5.1's factor of a fixed-threshold PPO_MS run (threshold = best - (1 - factor) |best|), from its
    threshold and the best return of the PPO run of its seed; None for other runs."""
    name = run["exp_name"]
    fixed = name in ("ppo_ms", "ppo_ms_tuned") or name.startswith("ppo_ms_f")
    if not fixed or run.get("ms_threshold") is None:
        return None
    base = groups.get(base_of(key_of(run)), [])
    best = next((r["best_return"] for r in base if r["seed"] == run["seed"]), None)
    return round(1 - (best - run["ms_threshold"]) / abs(best), 2) if best else None


def factor_runs(groups, env, preset="standard"):
    """{factor: its fixed-threshold PPO_MS runs on env}, factors ascending."""
    out = {}
    runs = [r for (e, _, p), g in groups.items() if (e, p) == (env, preset) for r in g]
    for r in runs:
        factor = factor_of(r, groups)
        if factor is not None:
            out.setdefault(factor, []).append(r)
    return dict(sorted(out.items()))


def picked_factor(by_factor):
    """The declared pick (results/README.md) among factor_runs' {factor: runs}: the highest mean AUC over
    its runs; a tie (within TIE) goes to the larger factor. None with fewer than two factors."""
    means = {f: np.mean([r["auc"] for r in rs]) for f, rs in by_factor.items()}
    if len(means) < 2:
        return None
    top = max(means.values())
    return max(f for f, m in means.items() if m >= top - TIE)


def pick_word(by_factor, ppo):
    """'picked' once every factor has as many runs as PPO (ppo: its runs), 'best so far' while the sweep
    fills up."""
    return "picked" if all(len(rs) == len(ppo) for rs in by_factor.values()) else "best so far"


def factor_table(groups, seeds):
    """Fig. 3's numbers: per env, PPO and each factor's means over seeds, MS's activation steps, the pick."""
    rows = []
    for env, _, preset in [k for k in groups if k[1] == "ppo"]:
        by_factor = factor_runs(groups, env, preset)
        if not any(r["exp_name"] != "ppo_ms" for rs in by_factor.values() for r in rs):
            continue  # no sweep or picked-factor runs: the plain PPO_MS study
        pick, ppo = picked_factor(by_factor), groups[(env, "ppo", preset)]
        for factor, rs in [(None, ppo), *by_factor.items()]:
            means = [
                fmt(np.mean([r[s] for r in scored(rs, s)]) if scored(rs, s) else None)
                for s in ("final_avg_return", "auc", "test_mean")
            ]
            steps = ", ".join(f"s{r['seed']}: {r['ms_active_from_step'] or 'never'}" for r in rs)
            word = f" ({pick_word(by_factor, ppo)})" if factor == pick else ""
            what = "PPO" if factor is None else f"{factor:.2f}{word}"
            seed_list = seeds((env, "ppo", preset), None) if factor is None else str(len(rs))
            rows.append(
                f"| {env} | {what} | {seed_list} | {' | '.join(means)} | {'' if factor is None else steps} |"
            )
    if not rows:
        return []
    return [
        "Eq. 5.1's factor of each PPO_MS run, from its threshold and the best return of the PPO run of "
        "its seed. The pick (declared before the runs): per env, the highest mean AUC over "
        "the factors, a tie to the larger factor. Means over seeds; descriptive.",
        "",
        *header(
            "env", "factor", "seeds", "final training return", "AUC", "noisy test", "MS active from step"
        ),
        *rows,
    ]


def questions_table(groups, envs, seeds):
    lines = [
        "mixture vs selected (Eq. 4.3's reading), fixed vs dynamic threshold, default vs weak PPO base. "
        "*: over the seeds where MS activated.",
        "",
        "| env | variant | seeds | final return: mean | IQM [95% CI] | noisy test: mean | MS sampled* | "
        "MS share of clipped* |",
        "|-|-|-|-|-|-|-|-|",
    ]
    for key, g in groups.items():
        if key[0] not in envs or key[1] not in NAMES or key[2] != "standard" or not g:
            continue
        x, tests = ([r[s] for r in scored(g, s)] for s in ("final_avg_return", "test_mean"))
        active = [r for r in g if key[1].startswith("ppo_ms") and r["ms_active_from_step"] is not None]
        shares = [
            f"{100 * np.mean([r[k] for r in active]):.2f}%" if active else "n/a"
            for k in ("ms_sample_fraction", "ms_clip_share")
        ]
        lines.append(
            f"| {key[0]} | {label(*key[1:])} | {seeds(key, 'final_avg_return')} | "
            f"{fmt(np.mean(x) if x else None)} | {iqm_cell(tuple(x))} | "
            f"{fmt(np.mean(tests) if tests else None)} | {' | '.join(shares)} |"
        )
    return lines if len(lines) > 4 else []


def agents_table(groups):
    """The committed agents (agent.pt in a run's folder) per env and method, with the path of each."""
    rows = []
    for (env, name, preset), g in groups.items():
        have = [r for r in g if os.path.exists(os.path.join(r["folder"], "agent.pt"))]
        if have:
            run = f"{env}__{name}__{preset}__s<seed>"
            path = os.path.join(os.path.dirname(have[0]["folder"]), run, "agent.pt")
            rows.append(
                f"| {env} | {label(name, preset)} | {seed_ranges(r['seed'] for r in have)} | `{path}` |"
            )
    return (
        [
            "Each agent with its observation normaliser (and, for PPO_MS, MS's weights). Its noisy test "
            "re-runs with `python ppo_ms.py --eval-only --checkpoint PATH --eval-episodes N --output-dir "
            "/tmp --run-name check` (N: the record's eval.json episodes): its eval.csv again on the machine "
            "that made it, its mean within the standard error on another (act_check.json checks the agent "
            "itself).",
            "",
            *header("env", "method", "seeds", "path"),
            *rows,
        ]
        if rows
        else []
    )


def not_finished(runs, unfinished):
    """(name, why, log) of every run that did not finish its training or its noisy test."""
    return [(u["name"], u["reason"], u["log"] or "none") for u in unfinished] + [
        (r["name"], "trained, no noisy test", r["log"] or "none") for r in runs if r["test_mean"] is None
    ]


def unfinished_table(runs, unfinished):
    rows = [f"| {name} | {why} | {log} |" for name, why, log in not_finished(runs, unfinished)]
    return ["| run | why | log |", "|-|-|-|"] + rows if rows else []


# ----------------------------------------------------------------------------- figures
def pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save(fig, path):
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    pyplot().close(fig)


def curve(run, key):
    """(steps, values) of a progress.csv column, skipping empty cells."""
    rows = [(int(r["global_step"]), float(r[key])) for r in run["progress"] if r.get(key, "") != ""]
    return np.array([s for s, _ in rows]), np.array([v for _, v in rows])


def mean_band(group, key):
    """Seeds on a common step grid: (grid, mean, min, max)."""
    curves = [c for c in (curve(r, key) for r in group) if len(c[0])]
    if not curves:
        return None
    grid = np.linspace(max(c[0][0] for c in curves), min(c[0][-1] for c in curves), 200)
    values = np.array([np.interp(grid, s, v) for s, v in curves])
    return grid, values.mean(0), values.min(0), values.max(0)


def std_steps(runs):
    """The steps where the std schedule steps down, read from progress.csv's std column: the iteration with
    the new std starts at the step of the row before it."""
    steps = set()
    for r in runs:
        rows = [row for row in r["progress"] if row.get("std", "") != ""]
        steps |= {int(a["global_step"]) for a, b in zip(rows, rows[1:]) if a["std"] != b["std"]}
    return sorted(steps)


def draw_curves(ax, members, key):
    for lab, g in members:
        band = mean_band(g, key)
        if band:
            (line,) = ax.plot(band[0], band[1], label=f"{lab} ({len(g)} seeds)")
            ax.fill_between(band[0], band[2], band[3], color=line.get_color(), alpha=0.2)
            starts = sorted(r["ms_active_from_step"] for r in g if r.get("ms_active_from_step") is not None)
            if starts:  # every seed's activation as a tick on the top edge, their range shaded
                ax.axvspan(starts[0], starts[-1], color=line.get_color(), alpha=0.12, linewidth=0)
                ax.plot(
                    starts,
                    np.ones(len(starts)),
                    "|",
                    color=line.get_color(),
                    markersize=12,
                    markeredgewidth=1.5,
                    transform=ax.get_xaxis_transform(),
                    clip_on=False,
                    label=f"{lab}: MS active from",
                )
    for k, step in enumerate(std_steps([r for _, g in members for r in g])):
        ax.axvline(step, color="0.3", linestyle="--", linewidth=0.8, label=None if k else "std steps down")
    ax.set_xlabel("environment steps")
    if ax.get_lines():
        ax.legend(fontsize=7)
    else:
        ax.text(0.5, 0.5, f"no {key} logged", ha="center", transform=ax.transAxes)


def draw_violins(ax, members, test="eval"):
    """Per method a violin of every episode of every agent, and over it a dot per agent: its mean (the
    unit). test eval_best: the early-stopped agents'."""
    score = {"eval": "test_mean", "eval_best": "test_best_mean"}[test]
    data = [
        (lab, [x for r in g for x in r[f"{test}_returns"]], [r[score] for r in scored(g, score)])
        for lab, g in members
    ]
    data = [d for d in data if d[1]]
    if data:
        ax.violinplot([episodes for _, episodes, _ in data], showextrema=False)
        for k, (_, _, means) in enumerate(data, start=1):
            ax.scatter(k + np.linspace(-0.12, 0.12, len(means)), means, s=14, color="black", zorder=3)
        ax.set_xticks(range(1, len(data) + 1), [lab for lab, _, _ in data], rotation=20)


def suptitle(fig, title, width, fontsize=11):
    """The figure's title; a line wider than the figure (one env) wraps, at about 12 characters an inch."""
    fig.suptitle(
        "\n".join(textwrap.fill(line, int(12 * width)) for line in title.split("\n")), fontsize=fontsize
    )


def plot_per_env(
    groups,
    path,
    title,
    ylabels,
    keys=(None,),
    which=lambda name: True,
    test="eval",
    name=lambda key, group: label(*key[1:]),
):
    """One column per env; one row per progress.csv column in keys, or noisy-test violins for key None (test
    eval_best: the early-stopped agents'); name: each group's legend label."""
    envs = sorted({env for (env, name, _), g in groups.items() if which(name) and g})
    if not envs:
        return
    width = max(7.0, 4.5 * len(envs))
    fig, axes = pyplot().subplots(len(keys), len(envs), figsize=(width, 3.8 * len(keys)), squeeze=False)
    for row, key, ylabel in zip(axes, keys, ylabels):
        for ax, env in zip(row, envs):
            members = [(name(k, g), g) for k, g in groups.items() if k[0] == env and which(k[1]) and g]
            draw_curves(ax, members, key) if key else draw_violins(ax, members, test)
            ax.set_title(env, pad=10)  # above the activation ticks on the top edge
            ax.set_ylabel(ylabel)
            ax.grid(alpha=0.3)
    suptitle(fig, title, width)
    save(fig, path)


def plot_profiles(groups, path):
    """Performance profiles (rliable): the fraction of runs whose normalised score exceeds tau."""
    from rliable import library as rly
    from rliable import plot_utils

    envs = normalisable(groups, "ppo_ms")
    names = [n for n in NAMES if envs and normalisable(groups, n) == envs]
    if not names:
        return
    measured = scores_in(groups)
    fig, axes = pyplot().subplots(1, len(measured), figsize=(5.5 * len(measured), 4))
    for ax, score in zip(axes, measured):
        scores = {
            NAMES[n]: matrix(groups, [(e, n, "standard") for e in envs], score, normalise=True) for n in names
        }
        values = np.concatenate([x.ravel() for x in scores.values()])
        taus = np.linspace(min(0.0, values.min()), max(1.5, values.max()), 101)

        def distribution(s, t):  # rliable's score distribution, vectorised
            return (s.reshape(-1, 1) > t).mean(0)

        with bootstrap_seed():
            profiles, cis = rly.create_performance_profile(
                scores, taus, custom_profile_func=distribution, reps=BOOTSTRAP_REPS
            )
        plot_utils.plot_performance_profiles(
            profiles,
            taus,
            {n: ci for n, ci in cis.items() if len(scores[n]) >= MIN_SEEDS},
            ax=ax,
            xlabel="normalised score (PPO mean = 1, random = 0)",
            ylabel="fraction of runs above",
        )
        ax.set_title(f"{SCORES[score]} ({', '.join(envs)})", fontsize=9)
        ax.legend(fontsize=8)
    fig.suptitle(f"Performance profiles (bands: 95% CIs, groups of {MIN_SEEDS}+ seeds only)", fontsize=11)
    save(fig, path)


def plot_sweep(groups, path):
    """Fig. 3: per env (columns) the final training return, the AUC, the noisy-test mean and MS's activation
    step against the factor: a dot per run, the mean over seeds as a line, PPO's min-max over seeds as a band
    and its mean dashed, the pick as a vertical line."""
    envs = sorted({(e, p) for e, n, p in groups if n == "ppo" and len(factor_runs(groups, e, p)) > 1})
    if not envs:
        return
    rows = ("final_avg_return", "auc", "test_mean", "ms_active_from_step")
    fig, axes = pyplot().subplots(
        len(rows), len(envs), figsize=(4.8 * len(envs), 2.7 * len(rows)), squeeze=False, sharex="col"
    )
    for col, (env, preset) in enumerate(envs):
        by_factor, ppo = factor_runs(groups, env, preset), groups[(env, "ppo", preset)]
        pick, word = picked_factor(by_factor), pick_word(by_factor, ppo)
        budget = max(r.get("total_timesteps") or r["global_step"] for rs in by_factor.values() for r in rs)
        for ax, key in zip(axes[:, col], rows):
            never = key == "ms_active_from_step"  # a run where MS never activated: a cross at the budget
            values = {f: [r[key] for r in scored(rs, key)] for f, rs in by_factor.items()}
            for f, v in values.items():
                ax.scatter([f] * len(v), v, s=12, color="C0", alpha=0.7, zorder=3)
            gone = {f: sum(r[key] is None for r in rs) for f, rs in by_factor.items()} if never else {}
            for k, f in enumerate(f for f, n in gone.items() if n):
                ax.scatter(
                    [f] * gone[f],
                    [budget] * gone[f],
                    marker="x",
                    color="C3",
                    zorder=4,
                    label=None if k else f"MS never active (at the budget, {budget:,})",
                )
            points = [(f, np.mean(v)) for f, v in values.items() if v]
            ax.plot(*zip(*points), color="C0", label="mean over seeds" + (" where active" if never else ""))
            base = [r[key] for r in scored(ppo, key)] if not never else []
            if base:
                ax.axhspan(min(base), max(base), color="0.5", alpha=0.2, label=f"PPO, {len(base)} seeds")
                ax.axhline(np.mean(base), color="0.3", linestyle="--", linewidth=0.8)
            ax.axvline(pick, color="C2", linestyle=":", label=f"{word}: {pick:.2f}")
            ax.set_ylabel("MS active from step" if never else SHORT[key])
            ax.grid(alpha=0.3)
            ax.legend(fontsize=6)
        axes[0, col].set_title(env if preset == "standard" else f"{env} ({preset})")
        axes[-1, col].set_xlabel("threshold factor (Eq. 5.1)")
    title = (
        "Threshold factor (Fig. 3): one dot per run; band: PPO's min-max over seeds, dashed its mean;\n"
        "the pick: the best mean AUC"
    )
    suptitle(fig, title, 4.8 * len(envs), fontsize=10)
    save(fig, path)


def plot_clean_against_noisy(groups, path):
    """Per env: each agent's clean-test mean against its noisy-test mean, one marker per method, the seed
    beside it; the diagonal: equal scores."""
    envs = sorted({e for (e, n, p), g in groups.items() if p == "standard" and scored(g, "clean_mean")})
    if not envs:
        return
    fig, axes = pyplot().subplots(1, len(envs), figsize=(4.2 * len(envs), 4.0), squeeze=False)
    for ax, env in zip(axes[0], envs):
        points = []
        for k, name in enumerate(
            n for n in NAMES if scored(groups.get((env, n, "standard"), []), "clean_mean")
        ):
            runs = [
                r for r in scored(groups[(env, name, "standard")], "clean_mean") if r["test_mean"] is not None
            ]
            x, y = [r["test_mean"] for r in runs], [r["clean_mean"] for r in runs]
            ax.scatter(
                x, y, s=22, color=f"C{k}", marker="os^D"[k % 4], label=label(name, "standard"), zorder=3
            )
            for r in runs:
                ax.annotate(
                    str(r["seed"]),
                    (r["test_mean"], r["clean_mean"]),
                    fontsize=6,
                    xytext=(3, 2),
                    textcoords="offset points",
                )
            points += x + y
        low, high = min(points), max(points)
        ax.plot([low, high], [low, high], color="0.5", linestyle="--", linewidth=0.8, label="clean = noisy")
        ax.set_title(env)
        ax.set_xlabel("noisy-test mean (the agent alone, noisy states)")
        ax.set_ylabel("clean-test mean (the agent alone, clean states)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    suptitle(
        fig,
        "The agents alone: clean test against noisy test, one point per agent (its mean over "
        "episodes); numbers: seeds",
        4.2 * len(envs),
    )
    save(fig, path)


def budget_label(runs, what):
    """what, with the runs' budget and code version: the Fig. 7 curves come from different studies."""
    budgets = "/".join(f"{b / 1e6:g}M" for b in sorted({r["total_timesteps"] for r in runs}))
    return f"{what}, {budgets} steps, ppo_ms.py {'/'.join(v[:8] for v in code_versions(runs))}"


def plot_baseline(groups, baseline, path):
    """Fig. 7: the study's PPO of each non-standard preset beside the baseline study's standard PPO, on the
    envs both have."""
    standard = {k: g for k, g in baseline.items() if k[1:] == ("ppo", "standard") and g}
    study = {
        k: g
        for k, g in groups.items()
        if k[1] == "ppo" and k[2] != "standard" and g and (k[0], "ppo", "standard") in standard
    }
    both = {**study, **{k: g for k, g in standard.items() if any(e == k[0] for e, _, _ in study)}}

    def named(key, group):
        return budget_label(group, label(*key[1:]) + ("" if key in study else ", baseline"))

    if study:
        plot_per_env(
            both,
            path,
            "Fig. 7: PPO with the greedy std schedule beside the standard one (two "
            "studies: their budgets and code versions in the legend)\nline: mean over seeds; band: "
            "min-max; dashed: the std schedule's steps",
            ["episodic return"],
            ["episodic_return"],
            name=named,
        )


def draw_figures(runs, out_dir, primary="ppo_ms", baseline=()):
    """Every figure of a study into out_dir; baseline: another study's runs, whose standard PPO Fig. 7 draws
    beside this study's PPO of another preset."""
    groups = groups_of(runs)

    def paper(n):
        return n in PAPER_METHODS or n == primary

    def path(name):
        return os.path.join(out_dir, name)

    band = (
        "line: mean over seeds; band: min-max over seeds; ticks on the top edge and shading: each seed's "
        "MS activation and their range; dashed: the std schedule's steps"
    )
    plot_per_env(
        groups,
        path("curves.png"),
        f"Training return (Fig. 4, 7-8)\n{band}",
        ["episodic return"],
        ["episodic_return"],
        paper,
    )
    plot_per_env(
        groups,
        path("violins.png"),
        "Noisy test of the trained agents, MS dropped, mean action "
        "(Fig. 5)\nviolins: every episode of every agent; dots: each agent's mean (the tables' "
        "unit)",
        ["episode return"],
        which=lambda n: paper(n) or n in UNPAIRED,
    )
    if "test_best_mean" in scores_in(groups):
        plot_per_env(
            groups,
            path("violins_best.png"),
            "Noisy test of the early-stopped agents "
            "(agent_best.pt: the agent at its run's best training episode)\nviolins: every "
            "episode of every agent; dots: each agent's mean",
            ["episode return"],
            which=paper,
            test="eval_best",
        )
    plot_per_env(
        groups,
        path("penalty.png"),
        "Penalty of Eq. 4.5 (Fig. 6); below: its std-free part, the "
        f"mean squared gap to the behaviour policy's mean\n{band}",
        ["L^E, mean squared error", "mean squared gap"],
        ["penalty", "penalty_mean_gap"],
        lambda n: n == primary,
    )
    question_envs = {env for env, name, _ in groups if name in NAMES and name not in PAPER_METHODS}
    plot_per_env(
        {k: g for k, g in groups.items() if k[0] in question_envs and k[2] == "standard"},
        path("questions.png"),
        "The study's questions\n" + band,
        ["episodic return"],
        ["episodic_return"],
        lambda n: n in NAMES,
    )
    plot_profiles(groups, path("profile.png"))
    plot_clean_against_noisy(groups, path("clean_vs_noisy.png"))
    plot_sweep(groups, path("sweep.png"))
    if baseline:
        plot_baseline(groups, groups_of(baseline), path("greedy_vs_standard.png"))


# ----------------------------------------------------------------------------- report
def budget_line(runs):
    """The study's budget from the records' total_timesteps, and what the paper column holds."""
    budgets = sorted({r["total_timesteps"] for r in runs if r.get("total_timesteps") is not None})
    missing = sum(r.get("total_timesteps") is None for r in runs)
    text = " / ".join(f"{b:,}" for b in budgets) or "not recorded"
    missing = f"; {missing} runs do not record it" if missing and budgets else ""
    return (
        f"Budget: {text} environment steps per run (the records' total_timesteps{missing}). Column "
        "'paper': the paper's own numbers, at 5M steps (its Tables 2 and 3), whatever this study's "
        "budget."
    )


def sections(runs, unfinished, expect=(), primary="ppo_ms", design="default"):
    """[(title, lines, whether the README's block shows it)] of results.md; design: DESIGNS' of the primary
    tests."""
    groups = groups_of(runs, unfinished)
    seeds = seeds_counter(groups, unfinished, expect)
    intro = version_lines(runs) + [
        "",
        budget_line(runs),
        "",
        (
            f"{len(runs)} finished runs, {len(unfinished)} unfinished. Scores, one number per run (the seed "
            "is the unit): the final average training return (the mean return of the last 10 training "
            "episodes: the behaviour policy's, its actions sampled with the schedule's fixed std and, for "
            "PPO_MS once MS is active, a share 1 - p of them from MS), the learning curve's AUC (the mean of "
            "progress.csv's episodic_return over every iteration that has one) and the noisy-test mean (the "
            f"agent alone, its mean action, MS dropped). Groups of {MIN_SEEDS}+ seeds: IQM and 95% "
            f"stratified-bootstrap CI over seeds (rliable, {BOOTSTRAP_REPS} resamples, seed "
            f"{BOOTSTRAP_SEED}); smaller groups: the mean and each seed's value. Seeds: runs with the score, "
            "of those expected. A PPO_MS run with the fixed threshold equals PPO's of its seed bit for bit "
            "until MS activates (results.md's pairing check tests it): they are analysed as pairs. PPO_MS "
            "dynamic's runs share only their first iteration with PPO's, so they are not pairs and get "
            f"unpaired statistics. The primary tests and the rule for every row: {DECLARED_IN[design]}, "
            '"The declared tests"; per-env rows are descriptive.'
        ),
    ]
    question_envs = {env for env, name, _ in groups if name in NAMES and name not in PAPER_METHODS}
    tested = primary != "none"  # tuning seeds (--primary none): the README block is the factor table alone
    presets = sorted({k[2] for k in groups}, key=lambda p: (p != "standard", p))
    variants = [
        (n, p)
        for n in dict.fromkeys([primary, *NAMES])
        for p in presets
        if n != "ppo" and compared(groups, n, p)
    ]
    out = [("", intro, True), ("Unfinished runs", unfinished_table(runs, unfinished), True)]
    for name, preset in variants:
        what, base = names_of(name, preset)
        if name == primary:
            tests, robust = primary_tables(groups, name, preset, design)
            out += [
                (f"Primary tests: {what} against {base}, paired by seed, pooled over envs", tests, True),
                (f"{ROBUSTNESS[design]}: {what} against {base}", robust, True),
            ]
        elif name in UNPAIRED:
            out.append(
                (
                    f"Secondary test: {what} against {base}, unpaired, pooled over envs",
                    secondary_table(groups, name, preset),
                    True,
                )
            )
    out += [
        ("Table 2: final average training return", score_table(groups, "final_avg_return", seeds), False),
        (
            "Learning curve: area under it (AUC, the mean training return over the run)",
            score_table(groups, "auc", seeds),
            False,
        ),
        (
            "Table 3: noisy test, one value per agent (its mean over episodes)",
            noise_line(runs) + score_table(groups, "test_mean", seeds),
            False,
        ),
    ]
    if "clean_mean" in scores_in(groups):
        out.append(
            (
                "Clean test: the agent alone on un-noised states, one value per agent",
                noise_line(runs, "eval_clean") + score_table(groups, "clean_mean", seeds),
                False,
            )
        )
    if "test_best_mean" in scores_in(groups):
        out += [
            (
                "Noisy test of the early-stopped agents (agent_best.pt), one value per agent",
                noise_line(runs, "eval_best") + score_table(groups, "test_best_mean", seeds),
                False,
            ),
            ("Early stopping and MS on the noisy test", early_stopping_table(groups), True),
        ]
    out.append(
        ("Threshold factor (Fig. 3): each factor's runs and the pick", factor_table(groups, seeds), True)
    )
    for name, preset in variants:
        what, base = names_of(name, preset)
        how = "unpaired" if name in UNPAIRED else "paired by seed"
        out += [
            (
                f"Per env: {what} against {base}, {how}: {SCORES[s]}",
                per_env_table(groups, name, preset, s),
                tested,
            )
            for s in SCORES
        ]
    out += [
        ("IQM over envs of normalised scores", aggregate_table(groups), tested),
        (
            "Table 4: sampling and clipping shares (after MS activated; mean over the seeds where it did)",
            shares_table(groups, seeds),
            False,
        ),
        ("The trained agents", agents_table(groups), True),
        ("Pairing check: PPO_MS's progress.csv against PPO's of the same seed", pairing_table(groups), False),
        (
            "The study's questions",
            questions_table(groups, question_envs, seeds) if question_envs else [],
            False,
        ),
    ]
    return [part for part in out if part[1]]


def write_report(
    runs, out_dir, unfinished=(), expect=(), figures=True, primary="ppo_ms", baseline=(), design="default"
):
    """results.md (and, with figures, the figures) into out_dir; returns results.md's lines and its
    sections."""
    os.makedirs(out_dir, exist_ok=True)
    parts = sections(runs, list(unfinished), expect, primary, design)
    if figures:
        draw_figures(runs, out_dir, primary, baseline)
    lines = ["# Results", ""]
    for title, body, _ in parts:
        lines += ([f"## {title}", ""] if title else []) + body + [""]
    with open(os.path.join(out_dir, "results.md"), "w") as f:
        f.write("\n".join(lines))
    return lines, parts


def readme_block(parts, results_md):
    lines = []
    for title, body, in_readme in parts:
        lines += (([f"**{title}**", ""] if title else []) + body + [""]) if in_readme else []
    return lines + [f"Every table and figure: `{results_md}`."]


def replace_between_markers(path, block, name="results"):
    """The text of the README at path with the lines between its two marker lines replaced by block."""
    with open(path) as f:
        lines = f.read().splitlines(keepends=True)
    first, last = markers(name)
    begin = [k for k, line in enumerate(lines) if line.strip() == first]
    end = [k for k, line in enumerate(lines) if line.strip() == last]
    if len(begin) != 1 or len(end) != 1 or end[0] < begin[0]:
        raise ReportError(f"{path} needs one line {first} and, below it, one line {last}")
    return "".join(lines[: begin[0] + 1] + [line + "\n" for line in block] + lines[end[0] :])


def group_parser(command):
    """A sub-command's parser with the flags that pick a group of runs: --runs, --preset, --exp-name."""
    parser = argparse.ArgumentParser(prog=f"report.py {command}")
    parser.add_argument("--runs", default="runs")
    parser.add_argument("--preset", default="standard")
    parser.add_argument("--exp-name", default="ppo")
    return parser


def pick_command(runs, a):
    """pick-factor: the declared pick on the tuning runs, refused while a factor's runs are missing."""
    groups = groups_of(runs)
    by_factor = factor_runs(groups, a.env_id, a.preset)
    expected = [round(float(f), 2) for f in (a.expect_factors or "").replace(",", " ").split()]
    need = a.expect_seeds or max((len(rs) for rs in by_factor.values()), default=1)  # or the fullest factor's
    short = [
        f"{f:.2f} ({len(by_factor.get(f, []))} runs)"
        for f in sorted(set(expected) | set(by_factor))
        if len(by_factor.get(f, [])) < need
    ]
    if short:
        raise ReportError(
            f"factors of {a.env_id} ({a.preset}) in {a.runs} with fewer than "
            f"{need} finished runs: {', '.join(short)}"
        )
    factor = picked_factor(by_factor)
    if factor is None:
        raise ReportError(f"fewer than two factors of {a.env_id} ({a.preset}) in {a.runs}: nothing to pick")
    return f"{factor:.2f}"


def point_command(argv):
    """best-return, random-return and pick-factor: one number on stdout."""
    parser = group_parser(argv[0])
    parser.add_argument("--env-id", required=True)
    parser.add_argument("--seed", type=int, default=None if argv[0] == "best-return" else 0)
    parser.add_argument(
        "--expect-seeds",
        type=int,
        help="best-return, pick-factor: refuse with fewer finished runs (pick-factor: per "
        "factor; without it, every factor needs as many runs as the fullest one)",
    )
    parser.add_argument(
        "--expect-factors",
        metavar="LIST",
        help="pick-factor only: these factors, each with --expect-seeds runs, or refuse",
    )
    parser.add_argument("--episodes", type=int, default=100, help="random-return only")
    a = parser.parse_args(argv[1:])
    if argv[0] == "random-return":
        return f"{random_return(a.env_id, a.episodes, a.seed):.2f}"
    runs = load_runs(a.runs)[0]
    if argv[0] == "pick-factor":
        return pick_command(runs, a)
    have = len({r["seed"] for r in runs if key_of(r) == (a.env_id, a.exp_name, a.preset)})
    if have < (a.expect_seeds or 0):
        raise ReportError(
            f"{have} of {a.expect_seeds} {a.exp_name} runs of {a.env_id} ({a.preset}) finished in {a.runs}"
        )
    value = best_return(runs, a.env_id, a.preset, a.exp_name, a.seed)
    if value is None:
        seed = "" if a.seed is None else f" of seed {a.seed}"
        raise ReportError(f"no finished {a.exp_name} run{seed} of {a.env_id} ({a.preset}) in {a.runs}")
    return repr(value)


def seed_ranges(seeds):
    """Seeds as runs of consecutive numbers: [1, 2, 3, 10] -> '1-3, 10'."""
    runs = []
    for seed in sorted(seeds):
        if runs and seed == runs[-1][1] + 1:
            runs[-1][1] = seed
        else:
            runs.append([seed, seed])
    return ", ".join(str(a) if a == b else f"{a}-{b}" for a, b in runs)


def reference_command(argv):
    """reference-returns: REFERENCE_BEST_RETURNS as a Python line, with its rule and its runs."""
    a = group_parser(argv[0]).parse_args(argv[1:])
    table = reference_returns(load_runs(a.runs)[0], a.preset, a.exp_name)
    if not table:
        raise ReportError(f"no finished {a.exp_name} runs ({a.preset}) in {a.runs}")
    for env, (value, seeds, budgets) in table.items():
        print(
            f"# {env}: median over {len(seeds)} {a.exp_name} runs (seeds {seed_ranges(seeds)}, "
            f"{'/'.join(budgets)} steps) of each run's best training episode: {value}"
        )
    return "REFERENCE_BEST_RETURNS = {" + ", ".join(f'"{env}": {v[0]}' for env, v in table.items()) + "}"


# The front page's table: every study's declared primary tests, (study, records, variant, preset, page,
# design of DESIGNS)
STUDIES = [
    ("1M", "results/1m/runs", "ppo_ms", "standard", "results/1m/README.md", "default"),
    ("5M", "results/5m/runs", "ppo_ms", "standard", "results/5m/README.md", "default"),
    ("factor", "results/factor/runs/test", "ppo_ms_tuned", "standard", "results/factor/README.md", "default"),
    ("greedy", "results/greedy/runs", "ppo_ms", "greedy", "results/greedy/README.md", "default"),
    ("heldout", "results/heldout/runs", "ppo_ms", "standard", "results/heldout/README.md", "heldout"),
]
AFTER_READING = ("1M",)  # the rule came after these records had been read: the outcome is exploratory
CLAIMS = {
    "final_avg_return": "PPO_MS reaches a higher training return (Table 2)",
    "test_mean": "PPO_MS's agent does better on noisy states (Table 3)",
    "test_best_mean": "MS with early stopping rescues a greedy PPO (Sec. 8)",
    "clean_mean": "(ours, not the paper's) PPO_MS trains a better agent",
}
MEASURES = {
    "final_avg_return": "the behaviour policy: last 10 training episodes, actions sampled with the std, "
    "5% of them from MS once it is active",
    "test_mean": "the agent alone: its mean action, on noisy states",
    "test_best_mean": "the early-stopped agent alone, on noisy states",
    "clean_mean": "the agent alone: its mean action, on the env's own states",
}


def study_tests(groups_by_study):
    """[(study, page, score, pooled differences {env: d}, test, Holm p within the study)] of every study's
    declared primary tests."""
    rows = []
    for study, _, name, preset, page, design in STUDIES:
        scores = tuple(dict.fromkeys(DESIGNS[design][0] + OWN_FAMILY))  # the held-out's family holds both
        strata, tests, holm_p = pooled_tests(groups_by_study[study], name, preset, scores, design)
        rows += [(study, page, s, strata[s], tests[s], holm_p[s]) for s in strata if tests[s]]
    return rows


def largest_share(strata):
    """The env whose pairs give the largest share of the sum of d, and that share."""
    sums = {env: float(np.sum(d)) for env, d in strata.items()}
    env = max(sums, key=lambda e: abs(sums[e]))
    return env, sums[env] / sum(sums.values())


def summary_lines(root=ROOT):
    """The front page's results: one row per declared primary test of every study, then the exploratory
    re-readings (post hoc): every test under one Holm correction, and the noisy tests on the training
    return's scale."""
    groups_by_study = {
        study: groups_of(load_runs(os.path.join(root, records))[0]) for study, records, *_ in STUDIES
    }  # every study's committed records, read once
    rows = study_tests(groups_by_study)
    overall = holm([t["p"] for *_, t, _ in rows])
    lines = [
        "d: PPO_MS minus PPO of the same env and seed, divided by PPO's mean minus the random return on "
        "the env (the clean test, and every test of the held-out study: by PPO's mean final training return "
        "minus the random return), pooled over the study's envs; 0 is no effect, +1 is as much again as "
        "PPO's score above random. A test passes when its Holm-adjusted p (over the study's primary "
        "tests) is below 0.05. The largest env's share above 100%: the other envs' pairs pull the other way.",
        "",
        *header(
            "study",
            "the paper's claim",
            "score: what it measures",
            "mean of d [95% CI]",
            "pairs above 0",
            "Holm p",
            "result",
            "exploratory: Holm p over all",
            "exploratory: the largest env's share of the sum of d",
        ),
    ]
    for (study, page, s, strata, t, p_holm), p_all in zip(rows, overall):
        env, share = largest_share(strata)
        lines.append(
            f"| [{study}]({page}) | {CLAIMS[s]} | {SHORT[s]}: {MEASURES[s]} | "
            f"{interval(t['mean'], t['ci'], 2, '+')} | {t['above']} of {t['n']} | {fmt_p(p_holm)} | "
            f"{outcome(p_holm, t['mean'], 'PPO_MS')}"
            f"{' (rule fixed after reading)' * (study in AFTER_READING)}"
            f" | {fmt_p(p_all)} | {env} {share:.0%} |"
        )
    lines += [
        "",
        "Exploratory, post hoc, no claim: the noisy tests re-read with d divided by PPO's mean final "
        "training return minus the random return (the clean test's scale), and the dynamic threshold's "
        "secondary test on that scale; each p as declared for its test, no correction.",
        "",
        *header("study", "test", "mean of d [95% CI]", "p", "the largest env's share of the sum of d"),
    ]
    for study, _, name, preset, page, _ in STUDIES[:2]:
        groups = groups_by_study[study]
        strata = pooled_differences(groups, name, preset, "test_mean", unit_score="final_avg_return")
        t, (env, share) = pooled_test(strata), largest_share(strata)
        lines.append(
            f"| [{study}]({page}) | noisy test, PPO_MS against PPO, paired | "
            f"{interval(t['mean'], t['ci'], 2, '+')} | {fmt_p(t['p'])} | {env} {share:.0%} |"
        )
        dynamic = normalised_groups(
            groups, "ppo_ms_dynamic", preset, "test_mean", unit_score="final_avg_return"
        )
        t = unpaired_pooled_test(dynamic)
        lines.append(
            f"| [{study}]({page}) | noisy test, PPO_MS dynamic against PPO, unpaired | "
            f"{interval(t['mean'], t['ci'], 2, '+')} | {fmt_p(t['p'])} | |"
        )
    return lines


def summary_command(argv):
    """summary: the front page's table of every study's primary tests (--readme: into its summary block)."""
    parser = argparse.ArgumentParser(prog="report.py summary")
    parser.add_argument("--readme")
    a = parser.parse_args(argv[1:])
    lines = summary_lines()
    if a.readme:
        text = replace_between_markers(a.readme, lines, "summary")
        with open(a.readme, "w") as f:
            f.write(text)
    print("\n".join(lines))


def act_check(agent, env_id, seed=12345):
    """An agent's act_check: 16 states of its own un-noised episode from reset(seed) (every 8th of its first
    128 steps) and act() on them, so that a copy of the agent can be checked on any machine."""
    import gymnasium as gym

    env, states = gym.make(env_id), []
    obs = env.reset(seed=seed)[0]
    for _ in range(128):
        states.append(obs)
        obs, _, terminated, truncated, _ = env.step(agent.act(obs))
        obs = env.reset()[0] if terminated or truncated else obs
    states = np.array(states[::8], np.float32)
    return {
        "states": states.tolist(),
        "actions": agent.act(states).astype(float).tolist(),
        "how": "report.py act-check: every 8th state of the agent's un-noised episode from "
        f"reset(seed={seed}), first 128 steps; actions: agent.act(states)",
    }


def act_check_command(argv):
    """act-check: act_check.json beside each agent.pt of --runs that has none (see act_check)."""
    parser = argparse.ArgumentParser(prog="report.py act-check")
    parser.add_argument("--runs", required=True)
    parser.add_argument("--seed", type=int, default=12345)
    a = parser.parse_args(argv[1:])
    import ppo_ms

    paths = sorted(glob.glob(os.path.join(a.runs, "*", "agent.pt")))
    if not paths:
        raise ReportError(f"no agent.pt in {a.runs}/*/")
    for path in paths:
        out = os.path.join(os.path.dirname(path), "act_check.json")
        if not os.path.exists(out):
            agent, ckpt = ppo_ms.load_agent(path)
            with open(out, "w") as f:
                json.dump({**act_check(agent, ckpt["args"]["env_id"], a.seed), **ppo_ms.code_version()}, f)
            print(out)


def filmstrip_command(argv):
    """A PNG of a few frames of an mp4 (--capture-video's), evenly spaced from first to last, side by side."""
    parser = argparse.ArgumentParser(prog="report.py filmstrip")
    parser.add_argument("video")
    parser.add_argument("--out", required=True)
    parser.add_argument("--frames", type=int, default=6)
    parser.add_argument("--height", type=int, default=160)
    a = parser.parse_args(argv[1:])
    import imageio.v2 as imageio
    from PIL import Image

    try:
        frames = imageio.mimread(a.video, memtest=False)
    except (OSError, ValueError, RuntimeError) as e:
        raise ReportError(f"cannot read the video {a.video!r} ({type(e).__name__}: {e})") from None
    picks = np.linspace(0, len(frames) - 1, min(a.frames, len(frames))).round().astype(int)
    tiles = [Image.fromarray(frames[i]) for i in picks]
    width = round(tiles[0].width * a.height / tiles[0].height)
    strip = Image.new("RGB", (len(tiles) * (width + 4) - 4, a.height), "white")
    for k, tile in enumerate(tiles):
        strip.paste(tile.resize((width, a.height), Image.LANCZOS), (k * (width + 4), 0))
    strip.save(a.out, optimize=True)


def report(
    runs_dir,
    out_dir,
    expect=(),
    readme=None,
    allow_mixed_versions=False,
    figures=True,
    primary="ppo_ms",
    block="results",
    baseline=None,
    design="default",
):
    """One study's report: the runs folder's results.md (and figures) into out_dir, and with readme, the
    README's block between the markers named block. primary: the exp name whose pairs with PPO make the
    primary tests; design: their design (DESIGNS: the Holm family and each score's scale)."""
    runs, unfinished = load_runs(runs_dir)
    versions = code_versions(runs)
    if len(versions) > 1 and not allow_mixed_versions:
        raise ReportError(
            f"runs of {len(versions)} versions of ppo_ms.py (sha256 {', '.join(versions)}); "
            "aggregate them anyway with --allow-mixed-versions"
        )
    if readme:
        replace_between_markers(readme, [], block)  # refuse before writing anything
    for name, why, log in not_finished(runs, unfinished):
        print(f"report.py: unfinished run {name} ({why}), log: {log}", file=sys.stderr)
    print("\n".join(version_lines(runs)))
    baseline = load_runs(baseline)[0] if baseline else ()
    lines, parts = write_report(runs, out_dir, unfinished, expect, figures, primary, baseline, design)
    if readme:
        results_md = os.path.relpath(
            os.path.join(out_dir, "results.md"), os.path.dirname(os.path.abspath(readme))
        )
        text = replace_between_markers(readme, readme_block(parts, results_md), block)
        with open(readme, "w") as f:
            f.write(text)
    return lines


def report_command(argv):
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--runs", default="runs")
    parser.add_argument("--out", default="results")
    parser.add_argument(
        "--expect-seeds",
        action="append",
        default=[],
        metavar="N|METHOD=N",
        help="seeds each group should have (METHOD=N: that exp name's groups); repeatable",
    )
    parser.add_argument("--readme", help="rewrite the results block between this README's marker lines")
    parser.add_argument(
        "--allow-mixed-versions",
        action="store_true",
        help="aggregate runs of different ppo_ms.py versions (code_sha256)",
    )
    parser.add_argument(
        "--primary",
        default="ppo_ms",
        metavar="EXP_NAME",
        help="the variant whose pairs with PPO make the primary tests (default ppo_ms; none: "
        "no primary tests, as for tuning seeds)",
    )
    parser.add_argument(
        "--baseline",
        metavar="RUNS",
        help="another study's runs: Fig. 7 draws their standard PPO beside this one's",
    )
    parser.add_argument(
        "--design",
        default="default",
        choices=DESIGNS,
        help="the primary tests' design: default (every study before the held-out one: Holm over the "
        "training return, the noisy and the early-stopped test, each d on its own score's scale), heldout "
        "(results/heldout/README.md: the clean test, the training return and the noisy test in one Holm "
        "family, every d on the training return's scale, and its robustness rows)",
    )
    parser.add_argument("--no-figures", action="store_true", help="write results.md only")
    parser.add_argument(
        "--readme-block",
        default="results",
        metavar="NAME",
        help="with --readme: the block between <!-- NAME:begin --> and <!-- NAME:end -->",
    )
    a = parser.parse_args(argv)
    if not all(e.split("=")[-1].isdigit() for e in a.expect_seeds):
        raise ReportError(f"--expect-seeds takes N or METHOD=N, not {' '.join(a.expect_seeds)}")
    report(
        a.runs,
        a.out,
        a.expect_seeds,
        a.readme,
        a.allow_mixed_versions,
        not a.no_figures,
        a.primary,
        a.readme_block,
        a.baseline,
        a.design,
    )


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    try:
        if argv and argv[0] in ("best-return", "random-return", "pick-factor"):
            print(point_command(argv))
        elif argv and argv[0] == "reference-returns":
            print(reference_command(argv))
        elif argv and argv[0] == "filmstrip":
            filmstrip_command(argv)
        elif argv and argv[0] == "act-check":
            act_check_command(argv)
        elif argv and argv[0] == "summary":
            summary_command(argv)
        else:
            report_command(argv)
    except ReportError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
