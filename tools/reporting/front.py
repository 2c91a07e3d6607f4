"""The front page's table (README.md's summary block): every study's declared primary tests from its
committed records, then the exploratory re-readings across studies."""

import os

from declared_tests import (
    OWN_FAMILY,
    holm,
    normalised_groups,
    outcome,
    pooled_differences,
    pooled_test,
    unpaired_pooled_test,
)

from . import ROOT
from .cells import fmt_p, header, interval
from .designs import DESIGNS
from .groups import SHORT, groups_of
from .robustness import largest_share
from .runs import load_runs

# The front page's table: every study's declared primary tests, (study, records, variant, preset, page,
# design of DESIGNS)
STUDIES = [
    ("1M", "results/1m/runs", "ppo_ms", "standard", "results/1m/README.md", "default"),
    ("5M", "results/5m/runs", "ppo_ms", "standard", "results/5m/README.md", "default"),
    ("factor", "results/factor/runs/test", "ppo_ms_tuned", "standard", "results/factor/README.md", "default"),
    ("greedy", "results/greedy/runs", "ppo_ms", "greedy", "results/greedy/README.md", "default"),
    ("heldout", "results/heldout/runs", "ppo_ms", "standard", "results/heldout/README.md", "heldout"),
    (
        "learned std",
        "results/learned_std/runs",
        "ppo_ms",
        "learned",
        "results/learned_std/README.md",
        "learned_std",
    ),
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
        declared = DESIGNS[design]
        scores = tuple(dict.fromkeys(declared.family + OWN_FAMILY))  # the held-out's family holds both
        strata, tests, holm_p = declared.pooled_tests(groups_by_study[study], name, preset, scores)
        rows += [(study, page, s, strata[s], tests[s], holm_p[s]) for s in strata if tests[s]]
    return rows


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
        "d: for each env and seed, PPO_MS's score minus PPO's, divided by how far PPO's mean score on "
        "that env lies above a random policy's (for the clean test, and for every test of the held-out "
        "and learned-std studies, PPO's mean final training return above the random return instead); the "
        "study's d pools its envs. d = 0: no difference; d = +1: PPO_MS gains as much again as PPO's score "
        "above random. A test passes when its Holm-adjusted p (over the study's primary tests) is below "
        "0.05. An env's share of the sum of d above 100% means the other envs' differences, taken together, "
        "went the other way.",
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
            f"{'exploratory (its rule was set after its records were read); ' * (study in AFTER_READING)}"
            f"{outcome(p_holm, t['mean'], 'PPO_MS')}"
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
