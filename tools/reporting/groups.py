"""Runs grouped by (env, method, preset): the scores a run has, the methods' labels, how many seeds each group
has of those expected, normalised score arrays, the factor sweep's runs and its pick, and the best returns
that ppo_ms.py's thresholds read."""

import numpy as np
from declared_tests import RANDOM_RETURN, TIE, base_of, scale, scored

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


def names_of(name, preset):
    """(the variant's label, its base's label)."""
    return label(name, preset), label(base_of(("", name, preset))[1], preset)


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


def normalisable(groups, name, preset="standard"):
    """Envs with a random-policy return where PPO and the method of preset both have runs with every score."""
    return [
        env
        for env in sorted({k[0] for k in groups})
        if env in RANDOM_RETURN
        and all(scored(groups.get((env, n, preset), []), s) for n in ("ppo", name) for s in scores_in(groups))
    ]


def fullest(groups, keys):
    """The keys whose group has the most seeds: an average over envs leaves out an env still filling up."""
    counts = {k: len({r["seed"] for r in groups[k]}) for k in keys}
    return [k for k in keys if counts[k] == max(counts.values(), default=0)]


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


def ppo_runs(runs, env_id, preset, exp_name=None, seed=None):
    """Eq. 5.1's PPO runs of env_id and preset: their record has MS off; exp_name and seed, given, narrow."""
    return [
        r
        for r in runs
        if (r["env_id"], r.get("std_preset"), r.get("ms_enabled")) == (env_id, preset, False)
        and exp_name in (None, r.get("exp_name"))
        and seed in (None, r["seed"])
    ]


def best_return(runs, env_id, preset, exp_name=None, seed=None):
    """Eq. 5.1's PPO_BestReturn: the best training episode over the PPO runs (or of one seed's run)."""
    values = [
        r["best_return"]
        for r in ppo_runs(runs, env_id, preset, exp_name, seed)
        if r["best_return"] is not None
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


def seed_ranges(seeds):
    """Seeds as runs of consecutive numbers: [1, 2, 3, 10] -> '1-3, 10'."""
    runs = []
    for seed in sorted(seeds):
        if runs and seed == runs[-1][1] + 1:
            runs[-1][1] = seed
        else:
            runs.append([seed, seed])
    return ", ".join(str(a) if a == b else f"{a}-{b}" for a, b in runs)
