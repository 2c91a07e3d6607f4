"""The declared statistics of the studies (results/README.md, "The declared tests"), apart from tables,
figures and page editing: paired differences and their normalisation, the sign-flip test, the stratified
bootstrap, Holm's correction, and the unpaired comparison of the dynamic threshold. The report's tables
(tools/reporting/) are built from these functions; tools/test_declared_tests.py checks them against hand
computations.

One run (one seed, one agent) is the unit. A PPO_MS run and the PPO run of the same env, preset and seed form
a pair; d = (x_PPO_MS - x_PPO) / (m_e - random_e), m_e PPO's mean over seeds on env e (scale()).
"""

import warnings

import numpy as np

# Mean episode return of uniform random actions (env.action_space.sample()), 100 episodes, gymnasium 1.4:
#   python tools/report.py random-return --env-id ENV --episodes 100 --seed 0
# Ant-v4's random episodes end early (139 steps on average) when the torso leaves the healthy height range.
# The held-out envs' three were measured before any run of that study (results/heldout/README.md).
RANDOM_RETURN = {
    "Hopper-v4": 17.67,
    "HalfCheetah-v4": -282.49,
    "BipedalWalker-v3": -102.82,
    "Ant-v4": -46.95,
    "Walker2d-v5": 1.77,
    "Swimmer-v5": 0.80,
    "LunarLanderContinuous-v3": -212.68,
}
# The declared primary tests, Holm over those a study has (the early-stopped agents' test: the greedy
# study's, from eval_best.json); the AUC's is secondary
PRIMARY = ("final_avg_return", "test_mean", "test_best_mean")
# The clean test of the 5M agents: a primary test in a family of its own, its d normalised by PPO's final
# training return (fixed before its data existed; its own scale would be PPO's clean mean)
OWN_FAMILY = ("clean_mean",)
NORMALISED_BY = {"clean_mean": "final_avg_return"}
# The declared tests (results/README.md): sign-flip p exact over all 2^n patterns up to EXACT_MAX_PAIRS
# pairs, else PERMUTATIONS random ones; TEST_RESAMPLES bootstrap resamples; every draw from
# default_rng(TEST_SEED)
EXACT_MAX_PAIRS, PERMUTATIONS, TEST_RESAMPLES, TEST_SEED, ALPHA, TIE = 16, 100_000, 10_000, 0, 0.05, 1e-9


# ----------------------------------------------------------------------------- pairs and the normalisation
def base_of(key):
    """The PPO group a PPO_MS variant is compared with (same env and preset), or None."""
    env, name, preset = key
    if not name.startswith("ppo_ms"):
        return None
    return env, "ppo_weak" if name.endswith("_weak") else "ppo", preset


def scored(group, score):
    """The group's runs that have the score (all of them for score None)."""
    return [r for r in group if score is None or r.get(score) is not None]


def values_of(groups, key, score):
    return [r[score] for r in scored(groups.get(key, []), score)]


def scale(groups, env, preset, score, how="normalised", unit_score=None):
    """What a difference on env is divided by: normalised, PPO's mean for this score (NORMALISED_BY's, or
    unit_score's) minus the random return (the normalised score's unit: PPO 1, random 0); standardised, the
    std (ddof 1) of PPO's seeds for this score. None where it is undefined or zero."""
    unit_score = unit_score or NORMALISED_BY.get(score, score) if how == "normalised" else score
    x = values_of(groups, (env, "ppo", preset), unit_score)
    if how == "normalised":
        value = np.mean(x) - RANDOM_RETURN[env] if x and env in RANDOM_RETURN else None
    else:
        value = np.std(x, ddof=1) if len(x) > 1 else None
    return float(value) if value else None


def paired_differences(groups, key, score):
    """The group's score minus its PPO's of the same seed, for each seed both have ([] for PPO itself)."""
    base = {r["seed"]: r[score] for r in scored(groups.get(base_of(key), []), score)}
    return [r[score] - base[r["seed"]] for r in scored(groups[key], score) if r["seed"] in base]


def compared(groups, name, preset):
    """The keys (env, name, preset) of a variant's groups that have runs and a base group to compare with."""
    return [k for k in groups if k[1:] == (name, preset) and groups[k] and base_of(k) in groups]


def pooled_differences(groups, name, preset, score, how="normalised", unit_score=None, positive=False):
    """{env: the paired differences divided by scale()}, over the envs with pairs and a scale (positive: a
    scale above 0, a design's rule that an env where PPO is no better than random leaves the pool)."""
    out = {}
    for key in compared(groups, name, preset):
        d = paired_differences(groups, key, score)
        unit = scale(groups, key[0], preset, score, how, unit_score)
        if d and unit and (unit > 0 or not positive):
            out[key[0]] = np.array(d) / unit
    return out


def normalised_groups(groups, name, preset, score, unit_score=None):
    """{env: (the variant's values, PPO's values) divided by the normalised scale}: unpaired samples."""
    out = {}
    for key in compared(groups, name, preset):
        a, b = (values_of(groups, k, score) for k in (key, base_of(key)))
        unit = scale(groups, key[0], preset, score, unit_score=unit_score)
        if a and b and unit:
            out[key[0]] = (np.array(a) / unit, np.array(b) / unit)
    return out


# ----------------------------------------------------------------------------- the tests
def sign_flip_p(d):
    """Two-sided sign-flip permutation p of mean(d): the share of sign patterns s with |mean(s d)| >=
    |mean(d)| (ties within TIE count), over all 2^n patterns up to EXACT_MAX_PAIRS pairs, else
    (1 + hits) / (1 + PERMUTATIONS) over random patterns."""
    d = np.asarray(d, float)
    if len(d) <= EXACT_MAX_PAIRS:
        signs = 1 - 2 * ((np.arange(2 ** len(d))[:, None] >> np.arange(len(d))) & 1)
        return float(np.mean(np.abs(signs @ d) / len(d) >= abs(d.mean()) - TIE))
    signs = np.random.default_rng(TEST_SEED).choice([-1.0, 1.0], size=(PERMUTATIONS, len(d)))
    return float((1 + np.sum(np.abs(signs @ d) / len(d) >= abs(d.mean()) - TIE)) / (1 + PERMUTATIONS))


def label_permutation_p(samples):
    """Two-sided permutation p of the mean over envs of mean(a) - mean(b), samples [(a, b)] one per env: the
    method labels shuffled within each env, (1 + hits) / (1 + PERMUTATIONS)."""
    rng = np.random.default_rng(TEST_SEED)
    stat = np.zeros(PERMUTATIONS)
    for a, b in samples:
        pool = rng.permuted(np.tile(np.concatenate([a, b]), (PERMUTATIONS, 1)), axis=1)
        stat += (pool[:, : len(a)].mean(1) - pool[:, len(a) :].mean(1)) / len(samples)
    observed = np.mean([np.mean(a) - np.mean(b) for a, b in samples])
    return float((1 + np.sum(np.abs(stat) >= abs(observed) - TIE)) / (1 + PERMUTATIONS))


def weighted_mean(strata):
    return float(sum(w * np.mean(x) for w, x in strata))


def bootstrap_ci(strata, reps=TEST_RESAMPLES):
    """Percentile 95% CI of weighted_mean(strata), strata [(weight, values)], each stratum resampled with
    replacement on its own: the envs of a pooled test, or the two groups of an unpaired comparison."""
    rng = np.random.default_rng(TEST_SEED)
    stat = np.zeros(reps)
    for w, x in strata:
        x = np.asarray(x, float)
        stat += w * x[rng.integers(0, len(x), (reps, len(x)))].mean(1)
    return tuple(float(v) for v in np.percentile(stat, [2.5, 97.5]))


def holm(pvalues):
    """Holm's step-down adjusted p-values in the given order (None: not a test): the k-th smallest p times
    (m - k + 1), never below the adjusted p before it, at most 1."""
    adjusted, running = list(pvalues), 0.0
    ranked = sorted((p, k) for k, p in enumerate(pvalues) if p is not None)
    for rank, (p, k) in enumerate(ranked):
        running = adjusted[k] = max(running, min(1.0, (len(ranked) - rank) * p))
    return adjusted


def scipy_p(test, *samples, **kw):
    """A scipy.stats test's two-sided p, or None where it is undefined (all differences zero, ...)."""
    from scipy import stats

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            p = float(getattr(stats, test)(*samples, alternative="two-sided", **kw).pvalue)
        except ValueError:  # too few runs for it
            return None
    return None if np.isnan(p) else p


def pooled_test(strata):
    """The declared pooled test of {env: differences}: n, mean, bootstrap CI (seeds resampled within each
    env), sign-flip p, pairs above 0."""
    d = np.concatenate(list(strata.values()))
    ci = bootstrap_ci([(len(x) / len(d), x) for x in strata.values()])
    return {"n": len(d), "mean": float(d.mean()), "ci": ci, "p": sign_flip_p(d), "above": int(np.sum(d > 0))}


def unpaired_pooled_test(samples):
    """{env: (a, b)} normalised: the mean over envs of mean(a) - mean(b), its CI (each group of each env
    resampled on its own) and its label-permutation p."""
    pairs = list(samples.values())
    strata = [(sign / len(pairs), x) for a, b in pairs for sign, x in ((1.0, a), (-1.0, b))]
    return {
        "n": f"{sum(len(a) for a, _ in pairs)} vs {sum(len(b) for _, b in pairs)}",
        "mean": weighted_mean(strata),
        "ci": bootstrap_ci(strata),
        "p": label_permutation_p(pairs),
    }


def outcome(p_adjusted, mean, name):
    """A test's result: it passes when its Holm-adjusted p is below ALPHA, in the direction of its mean."""
    if p_adjusted is None:
        return "n/a"
    return f"passes: {name} {'higher' if mean > 0 else 'lower'}" if p_adjusted < ALPHA else "does not pass"


def primaries(tests, family=PRIMARY):
    """How many primary tests the study has: Holm's family."""
    return sum(tests.get(s) is not None for s in family)


def pooled_tests(groups, name, preset, scores, family=PRIMARY, unit_of=NORMALISED_BY, positive=False):
    """The declared pooled tests of a paired variant against PPO, Holm over family, each score's d divided by
    the scale of unit_of's score for it (a study design's: tools/reporting/designs.py; positive: only envs
    whose scale is above 0): ({score: {env: d}}, {score: test}, {score: Holm-adjusted p})."""
    strata = {
        s: pooled_differences(groups, name, preset, s, unit_score=unit_of.get(s), positive=positive)
        for s in scores
    }
    tests = {s: pooled_test(x) if x else None for s, x in strata.items()}
    return strata, tests, adjusted(tests, family)


def adjusted(tests, family=PRIMARY):
    """{score: Holm-adjusted p}: over the primary scores (family) together; any other score (the AUC, the
    clean test outside the held-out design) is a family of its own."""
    p = {s: t["p"] if t else None for s, t in tests.items()}
    primary = dict(zip(family, holm([p.get(s) for s in family])))
    return {s: primary[s] if s in family else p[s] for s in tests}
