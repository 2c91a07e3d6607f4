"""A study's pages: results.md (its sections in order, each with whether the README's block shows it) and
the block between a README's marker lines; report(), one study's report from its runs folder."""

import os
import sys

from declared_tests import compared

from .aggregates import BOOTSTRAP_REPS, BOOTSTRAP_SEED, MIN_SEEDS
from .comparisons import per_env_table, primary_tables, secondary_table
from .designs import DESIGNS
from .figures import draw_figures
from .groups import NAMES, PAPER_METHODS, SCORES, UNPAIRED, groups_of, names_of, scores_in, seeds_counter
from .runs import ReportError, code_versions, load_runs, version_lines
from .tables import (
    agents_table,
    aggregate_table,
    early_stopping_table,
    factor_table,
    noise_line,
    not_finished,
    pairing_table,
    questions_table,
    score_table,
    shares_table,
    std_modes_table,
    unfinished_table,
)


def markers(block="results"):
    """The README lines that enclose a generated block: one block per study (results, results-5m, ...)."""
    return f"<!-- {block}:begin -->", f"<!-- {block}:end -->"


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


def intro_lines(runs, unfinished, design):
    """results.md's opening: the code versions, the budget, what each score is and where the tests are
    declared."""
    clean = any(r.get("clean_mean") is not None for r in runs)
    clean_test = " and the clean-test mean (the same agent on the env's own states)" if clean else ""
    learned = runs and all(r.get("std_preset") == "learned" for r in runs)
    std = "the learned std" if learned else "the schedule's fixed std"
    return version_lines(runs) + [
        "",
        budget_line(runs),
        "",
        (
            f"{len(runs)} finished runs, {len(unfinished)} unfinished. Scores, one number per run (the seed "
            "is the unit): the final average training return (the mean return of the last 10 training "
            f"episodes: the behaviour policy's, its actions sampled with {std} and, for "
            "PPO_MS once MS is active, a share 1 - p of them from MS), the learning curve's AUC (the mean of "
            "progress.csv's episodic_return over every iteration that has one)"
            f"{',' if clean else ' and'} the noisy-test mean (the agent alone, its mean action, MS "
            f"dropped, on noisy states){clean_test}. Groups of {MIN_SEEDS}+ seeds: IQM and 95% "
            f"stratified-bootstrap CI over seeds (rliable, {BOOTSTRAP_REPS} resamples, seed "
            f"{BOOTSTRAP_SEED}); smaller groups: the mean and each seed's value. Seeds: runs with the "
            "score, of those expected. A PPO_MS run with the fixed threshold is the PPO run of its seed "
            "until MS activates, bit for bit on one machine (results.md's pairing check shows where it "
            "held): they are analysed as pairs. PPO_MS dynamic's runs share only their first iteration "
            "with PPO's, so they are not pairs and get unpaired statistics. The primary tests and the "
            f"rule for every row: {DESIGNS[design].page}, "
            '"The declared tests"; per-env rows are descriptive.'
        ),
    ]


def sections(runs, unfinished, expect=(), primary="ppo_ms", design="default", baseline=()):
    """[(title, lines, whether the README's block shows it)] of results.md; design: DESIGNS' of the primary
    tests; baseline: another study's runs (a learned std's PPO is set beside its fixed-std PPO)."""
    groups = groups_of(runs, unfinished)
    seeds = seeds_counter(groups, unfinished, expect)
    question_envs = {env for env, name, _ in groups if name in NAMES and name not in PAPER_METHODS}
    tested = primary != "none"  # tuning seeds (--primary none): the README block is the factor table alone
    presets = sorted({k[2] for k in groups}, key=lambda p: (p != "standard", p))
    variants = [
        (n, p)
        for n in dict.fromkeys([primary, *NAMES])
        for p in presets
        if n != "ppo" and compared(groups, n, p)
    ]
    out = [
        ("", intro_lines(runs, unfinished, design), True),
        ("Unfinished runs", unfinished_table(runs, unfinished), True),
    ]
    for name, preset in variants:
        what, base = names_of(name, preset)
        if name == primary:
            tests, robust = primary_tables(groups, name, preset, design)
            out += [
                (f"Primary tests: {what} against {base}, paired by seed, pooled over envs", tests, True),
                (f"{DESIGNS[design].robustness}: {what} against {base}", robust, True),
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
        (
            "Descriptive, no claim: PPO with a learned std beside PPO with Table 1's fixed std (the baseline "
            "study's), and CleanRL's published PPO",
            std_modes_table(groups, groups_of(baseline)) if baseline else [],
            False,
        ),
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
    parts = sections(runs, list(unfinished), expect, primary, design, baseline)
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
