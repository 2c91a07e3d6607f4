"""The descriptive tables of results.md: Tables 2 and 3 (one value per run), the IQM over envs of
normalised scores, Table 4's shares, the pairing check, early stopping, the factor sweep, the study's
questions, the trained agents, the unfinished runs, and a learned std's PPO beside a fixed one's."""

import os

import numpy as np
from declared_tests import RANDOM_RETURN, base_of, paired_differences, scored

from .aggregates import MIN_SEEDS, iqm_ci
from .cells import fmt, header, interval, iqm_cell
from .groups import (
    NAMES,
    PAPER_METHODS,
    SHORT,
    UNPAIRED,
    factor_runs,
    fullest,
    label,
    matrix,
    normalisable,
    pick_word,
    picked_factor,
    scores_in,
    seed_ranges,
)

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


# CleanRL's published PPO (ppo_continuous_action.py, learned std) at 1M steps: (mean, std) over its seeds
CLEANRL_1M = {"Hopper-v4": (2383.0, 272.0), "HalfCheetah-v4": (1443.0, 46.0)}


def std_modes_table(groups, baseline, preset="learned"):
    """Descriptive, no claim: this study's PPO (preset: its groups' name for a learned std) beside a
    baseline study's PPO with Table 1's fixed std (its standard preset), per env both have, for the final
    training return and the noisy test; and CleanRL's published 1M PPO where there is a figure."""
    lines = header(
        "env",
        "training return, learned std (mean +- std [seeds])",
        "fixed std",
        "noisy test, learned std",
        "fixed std",
        "CleanRL's published 1M (training return)",
    )
    envs = sorted(k[0] for k in groups if k[1:] == ("ppo", preset) and (k[0], "ppo", "standard") in baseline)
    for env in envs:
        cells = []
        for score in ("final_avg_return", "test_mean"):
            for study, key in ((groups, (env, "ppo", preset)), (baseline, (env, "ppo", "standard"))):
                x = [r[score] for r in scored(study.get(key, []), score)]
                spread = np.std(x, ddof=1) if len(x) > 1 else 0.0
                cells.append(f"{np.mean(x):.1f} +- {spread:.1f} [{len(x)}]" if x else "n/a")
        published = "{:.0f} +- {:.0f}".format(*CLEANRL_1M[env]) if env in CLEANRL_1M else "-"
        lines.append(f"| {env} | " + " | ".join(cells) + f" | {published} |")
    return lines if len(lines) > 2 else []


def paper_value(key, score):
    env, name, preset = key
    if name not in PAPER_METHODS or preset != "standard":
        return None
    return PAPER.get(score, {}).get(env, (None, None))[name == "ppo_ms"]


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
    apart = []  # the pairs that differ before MS activated
    for key, g in groups.items():
        base = {r["seed"]: r for r in groups.get(base_of(key), [])}
        pairs = [(r, base[r["seed"]]) for r in g if r["seed"] in base and r["progress"]]
        if not pairs or not all(b["progress"] for _, b in pairs):
            continue
        cells, same = [], 0
        for r, b in pairs:
            diff, active = first_difference(r, b), r["ms_active_from_step"]
            held = diff is None or (active is not None and diff > active)
            same += held
            cells.append(f"s{r['seed']}: {diff or 'none'} ({'never' if active is None else active})")
            if not held:  # the same code and seed differ before MS: most likely two machines' rounding
                pair = f"{key[0]} {label(*key[1:])} s{r['seed']}"
                apart.append(f"{pair}: PPO_MS on {machine_of(r)}; PPO on {machine_of(b)}")
        lines.append(f"| {key[0]} | {label(*key[1:])} | {same} of {len(pairs)} | {', '.join(cells)} |")
    if apart:
        lines += ["", "The pairs that differ before MS activated, and the machines their records name:", ""]
        lines += [f"- {line}" for line in apart]
    return lines if len(lines) > 2 else []


def machine_of(run):
    """The CPU, core count and torch version a run's summary.json names, if it names them."""
    m = run.get("machine")
    return (
        f"{m['cpu']}, {m['cores']} cores, torch {m['torch']}" if m else "a machine its record does not name"
    )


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
