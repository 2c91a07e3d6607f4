"""The rows that re-read a study's primary tests, as its design declares them: the check of the
normalisation (standardised differences, Wilcoxon) and the held-out rows (each env left out, the largest
env's share of the sum of d, the median)."""

import numpy as np
from declared_tests import (
    OWN_FAMILY,
    PRIMARY,
    adjusted,
    outcome,
    pooled_differences,
    pooled_test,
    scipy_p,
    sign_flip_p,
)

from .cells import fmt_p, header, interval
from .groups import SCORES, names_of


def largest_share(strata):
    """The env whose pairs give the largest share of the sum of d, and that share."""
    sums = {env: float(np.sum(d)) for env, d in strata.items()}
    env = max(sums, key=lambda e: abs(sums[e]))
    return env, sums[env] / sum(sums.values())


def normalisation_checks(groups, name, preset, family, strata, tests, holm_p):
    """The default design's robustness check of the normalisation: the pooled test on standardised
    differences, and the Wilcoxon signed-rank test on d, each Holm over the primary scores; per row, whether
    its result is the primary test's."""
    what, base = names_of(name, preset)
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
    return robust


def leave_one_out_rows(groups, name, preset, family, strata, tests, holm_p):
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
