"""The tests' tables: a variant against its base, the declared pooled tests (primary, with the design's
robustness rows; secondary, unpaired, for the dynamic threshold) and the descriptive per-env rows, each with
rliable's unpaired P beside it."""

import numpy as np
from declared_tests import (
    ALPHA,
    EXACT_MAX_PAIRS,
    OWN_FAMILY,
    PERMUTATIONS,
    TEST_RESAMPLES,
    TEST_SEED,
    adjusted,
    base_of,
    bootstrap_ci,
    compared,
    holm,
    normalised_groups,
    outcome,
    paired_differences,
    primaries,
    scale,
    scipy_p,
    sign_flip_p,
    unpaired_pooled_test,
    values_of,
    weighted_mean,
)

from .aggregates import MIN_SEEDS, improvement
from .cells import fmt, fmt_p, header, interval
from .designs import DESIGNS
from .groups import SCORES, UNPAIRED, fullest, matrix, names_of


def improvement_cell(groups, keys, score):
    """rliable's P(variant > its base), unpaired, averaged over the keys' envs: 'P [95% CI]' (5+ seeds),
    or 'P'."""
    x, y = matrix(groups, keys, score), matrix(groups, [base_of(k) for k in keys], score)
    if not (len(x) and len(y)):
        return "n/a"
    p = improvement(x, y, min(len(x), len(y)) >= MIN_SEEDS)
    return fmt(p[0], 2) if p[1] is None else interval(*p, digits=2)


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
    of DESIGNS, and the design's robustness rows (the default design: the check of the normalisation; the
    held-out design: its declared robustness rows): (primary table, robustness table)."""
    declared = DESIGNS[design]
    family = declared.family
    strata, tests, holm_p = declared.pooled_tests(
        groups, name, preset, [s for s in SCORES if s in family + declared.apart]
    )
    if not any(strata.values()):
        return [], []
    what, base = names_of(name, preset)
    envs = ", ".join(sorted(set().union(*strata.values())))
    left_out = ""  # a design with a positive scale names the envs that left its pool
    if declared.positive_scale:
        unit = declared.unit_of.get(family[0], family[0])  # its one scale (the held-out design's)
        paired = sorted({key[0] for key in compared(groups, name, preset)})
        left = [e for e in paired if (scale(groups, e, preset, unit, unit_score=unit) or 0) <= 0]
        left_out = (
            f" Left out of the pool, {base}'s scale at or below 0 there: {', '.join(left)}." if left else ""
        )
    lines = [
        f"{what} minus {base} of the same seed, divided by {base}'s mean "
        + declared.d_scale.format(base=base)
        + f", pooled over {envs}.{left_out} p: "
        "two-sided sign-flip permutation test of the mean of d (exact over all 2^n sign patterns up to "
        f"{EXACT_MAX_PAIRS} pairs, else {PERMUTATIONS:,} random ones, seed {TEST_SEED}); CI: percentile "
        f"bootstrap, seeds resampled within each env ({TEST_RESAMPLES:,} resamples, seed {TEST_SEED}). "
        f"Holm over the {primaries(tests, family)} primary tests; a test passes when its Holm-adjusted p < "
        f"{ALPHA}" + declared.rule_end + (declared.own_family if tests.get("clean_mean") else ""),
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
    return lines, declared.robust(groups, name, preset, family, strata, tests, holm_p)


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
