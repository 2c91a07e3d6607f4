"""The figures of a study: training curves (with MS's activation and the std schedule's steps), noisy-test
violins, the penalty, rliable's performance profiles, the factor sweep (Fig. 3), clean against noisy test,
a learned std over training, and a baseline study's standard PPO beside this one's greedy (Fig. 7) or
learned-std PPO. Per-env figures put at most MAX_COLUMNS envs side by side."""

import os
import textwrap

import numpy as np
from declared_tests import scored

from .aggregates import BOOTSTRAP_REPS, MIN_SEEDS, bootstrap_seed
from .groups import (
    NAMES,
    PAPER_METHODS,
    SCORES,
    SHORT,
    UNPAIRED,
    factor_runs,
    groups_of,
    label,
    matrix,
    normalisable,
    pick_word,
    picked_factor,
    scores_in,
)
from .runs import code_versions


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
    """The steps where Table 1's std schedule steps down, read from progress.csv's std column: the iteration
    with the new std starts at the step of the row before it (a learned std changes every iteration: none)."""
    steps = set()
    for r in runs:
        if r.get("std_preset") == "learned":
            continue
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


MAX_COLUMNS = 4  # envs side by side in a figure; more go on to further rows


def env_axes(envs, rows, panel_width, panel_height, min_width=7.0):
    """A figure of `rows` panels per env, at most MAX_COLUMNS envs to a row of them: (fig, [[one axes per env]
    per row], its width); the panels no env fills are hidden."""
    columns = min(len(envs), MAX_COLUMNS)
    blocks = -(-len(envs) // columns)
    width = max(min_width, panel_width * columns)
    fig, axes = pyplot().subplots(
        rows * blocks, columns, figsize=(width, panel_height * rows * blocks), squeeze=False
    )
    by_row = [[axes[j // columns * rows + r][j % columns] for j in range(len(envs))] for r in range(rows)]
    used = {id(ax) for row in by_row for ax in row}
    for ax in axes.flat:
        ax.set_visible(id(ax) in used)
    return fig, by_row, width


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
    fig, axes, width = env_axes(envs, len(keys), 4.5, 3.8)
    for row, key, ylabel in zip(axes, keys, ylabels):
        for ax, env in zip(row, envs):
            members = [(name(k, g), g) for k, g in groups.items() if k[0] == env and which(k[1]) and g]
            draw_curves(ax, members, key) if key else draw_violins(ax, members, test)
            ax.set_title(env, pad=10)  # above the activation ticks on the top edge
            ax.set_ylabel(ylabel)
            ax.grid(alpha=0.3)
    suptitle(fig, title, width)
    save(fig, path)


def figure_preset(groups):
    """The preset whose runs the profiles and the clean-against-noisy figure draw: the standard schedule's,
    else a learned std's (None: neither, as in the greedy study)."""
    presets = {p for _, _, p in groups}
    return next((p for p in ("standard", "learned") if p in presets), None)


def plot_profiles(groups, path, preset="standard"):
    """Performance profiles (rliable): the fraction of runs whose normalised score exceeds tau."""
    from rliable import library as rly
    from rliable import plot_utils

    envs = normalisable(groups, "ppo_ms", preset)
    names = [n for n in NAMES if envs and normalisable(groups, n, preset) == envs]
    if not names:
        return
    measured = scores_in(groups)
    fig, axes = pyplot().subplots(1, len(measured), figsize=(5.5 * len(measured), 4))
    for ax, score in zip(axes, measured):
        scores = {
            label(n, preset): matrix(groups, [(e, n, preset) for e in envs], score, normalise=True)
            for n in names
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
        where = ", ".join(envs) if len(envs) <= MAX_COLUMNS else f"{len(envs)} envs"  # many: in the title
        ax.set_title(f"{SCORES[score]} ({where})", fontsize=9)
        ax.legend(fontsize=8)
    listed = "" if len(envs) <= MAX_COLUMNS else f"\nenvs: {', '.join(envs)}"
    title = f"Performance profiles (bands: 95% CIs, groups of {MIN_SEEDS}+ seeds only){listed}"
    fig.suptitle(title, fontsize=11)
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


def plot_clean_against_noisy(groups, path, preset="standard"):
    """Per env: each agent's clean-test mean against its noisy-test mean, one marker per method, the seed
    beside it; the diagonal: equal scores."""
    envs = sorted({e for (e, n, p), g in groups.items() if p == preset and scored(g, "clean_mean")})
    if not envs:
        return
    fig, axes, width = env_axes(envs, 1, 4.2, 4.0, min_width=0.0)
    for ax, env in zip(axes[0], envs):
        points = []
        for k, name in enumerate(n for n in NAMES if scored(groups.get((env, n, preset), []), "clean_mean")):
            runs = [
                r for r in scored(groups[(env, name, preset)], "clean_mean") if r["test_mean"] is not None
            ]
            x, y = [r["test_mean"] for r in runs], [r["clean_mean"] for r in runs]
            ax.scatter(x, y, s=22, color=f"C{k}", marker="os^D"[k % 4], label=label(name, preset), zorder=3)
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
        width,
    )
    save(fig, path)


def budget_label(runs, what):
    """what, with the runs' budget and code version: the Fig. 7 curves come from different studies."""
    budgets = "/".join(f"{b / 1e6:g}M" for b in sorted({r["total_timesteps"] for r in runs}))
    return f"{what}, {budgets} steps, ppo_ms.py {'/'.join(v[:8] for v in code_versions(runs))}"


# plot_baseline's title, by the study's preset: the greedy schedule is the paper's (Fig. 7), a learned std not
BESIDE_STANDARD = {
    "greedy": "Fig. 7: PPO with the greedy std schedule beside the standard one",
    "learned": "PPO with a learned std beside the standard schedule's fixed std (Table 1)",
}


def plot_baseline(groups, baseline, out_dir):
    """Fig. 7: the study's PPO of each non-standard preset beside the baseline study's standard PPO, on the
    envs both have, into <preset>_vs_standard.png (greedy_vs_standard.png: Fig. 7)."""
    standard = {k: g for k, g in baseline.items() if k[1:] == ("ppo", "standard") and g}
    study = {
        k: g
        for k, g in groups.items()
        if k[1] == "ppo" and k[2] != "standard" and g and (k[0], "ppo", "standard") in standard
    }
    both = {**study, **{k: g for k, g in standard.items() if any(e == k[0] for e, _, _ in study)}}

    def named(key, group):
        return budget_label(group, label(*key[1:]) + ("" if key in study else ", baseline"))

    presets = sorted({k[2] for k in study})
    if study:
        plot_per_env(
            both,
            os.path.join(out_dir, f"{'_'.join(presets)}_vs_standard.png"),
            f"{'; '.join(BESIDE_STANDARD.get(p, p) for p in presets)} (two "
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

    scheduled = any(r.get("std_preset") != "learned" for r in runs)  # a learned std has no steps to draw
    band = (
        "line: mean over seeds; band: min-max over seeds; ticks on the top edge and shading: each seed's "
        "MS activation and their range" + ("; dashed: the std schedule's steps" if scheduled else "")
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
    preset = figure_preset(groups)
    if preset:
        plot_profiles(groups, path("profile.png"), preset)
        plot_clean_against_noisy(groups, path("clean_vs_noisy.png"), preset)
    plot_sweep(groups, path("sweep.png"))
    if baseline:
        plot_baseline(groups, groups_of(baseline), out_dir)
    learned = {k: g for k, g in groups.items() if k[2] == "learned" and any(r["progress"] for r in g)}
    if learned:  # the learned std over training (progress.csv's std: the mean over the action's dims)
        plot_per_env(
            learned,
            path("std.png"),
            f"The learned std over training (the mean over the action's dimensions)\n{band}",
            ["std"],
            ["std"],
        )
