"""Tables and figures of the paper's study from run folders (run_all.sh writes them).

    python report.py --runs runs --out results        # results/*.png, results/results.md
    python report.py best-return --runs runs --env-id Hopper-v4 --preset standard --exp-name ppo
"""
import argparse
import csv
import glob
import json
import os
import sys

import numpy as np
from scipy import stats


def load_runs(runs_dir):
    """Every finished run: its summary.json, with progress.csv rows and eval.csv returns when present."""
    runs = []
    for path in sorted(glob.glob(os.path.join(runs_dir, "*", "summary.json"))):
        folder = os.path.dirname(path)
        with open(path) as f:
            run = json.load(f)
        if run.get("interrupted"):
            continue
        run["folder"] = folder
        progress = os.path.join(folder, "progress.csv")
        run["progress"] = list(csv.DictReader(open(progress))) if os.path.exists(progress) else []
        eval_csv = os.path.join(folder, "eval.csv")
        run["eval_returns"] = [float(r["return"]) for r in csv.DictReader(open(eval_csv))] if os.path.exists(eval_csv) else []
        runs.append(run)
    return runs


def best_return(runs, env_id, preset, exp_name):
    """Eq. 5.1's PPO_BestReturn: the best training episode over the group's runs."""
    values = [r["best_return"] for r in runs if r["env_id"] == env_id and r.get("std_preset") == preset
              and r.get("exp_name") == exp_name and r["best_return"] is not None]
    return max(values) if values else None


# The paper's numbers (Table 2: final average training return; Table 3: noisy-test mean)
PAPER_TABLE2 = {"BipedalWalker-v3": (150.21, 190.15), "Ant-v4": (800.32, 1100.42), "Hopper-v4": (1450.77, 2270.31),
                "HalfCheetah-v4": (1179.65, 1730.74)}
PAPER_TABLE3_MEAN = {"BipedalWalker-v3": (75.23, 170.82), "Ant-v4": (943.21, 1243.21), "Hopper-v4": (1489.08, 2420.57),
                     "HalfCheetah-v4": (432.1, 1003.31)}


def iqm_ci(values, seed=0):
    """Interquartile mean and a 95% percentile-bootstrap interval over seeds (None with < 2 values)."""
    x = np.asarray(values, dtype=float)
    iqm = float(stats.trim_mean(x, 0.25))
    if len(x) < 2 or np.all(x == x[0]):
        return iqm, None
    res = stats.bootstrap((x,), lambda v, axis=-1: stats.trim_mean(v, 0.25, axis=axis), confidence_level=0.95,
                          n_resamples=2000, method="percentile", random_state=seed)
    return iqm, (float(res.confidence_interval.low), float(res.confidence_interval.high))


def groups_of(runs):
    """{(env_id, exp_name, std_preset): [runs]} in a stable order."""
    out = {}
    for r in sorted(runs, key=lambda r: (r["env_id"], r.get("std_preset", ""), r.get("exp_name", ""), r["seed"])):
        out.setdefault((r["env_id"], r.get("exp_name", "?"), r.get("std_preset", "standard")), []).append(r)
    return out


NAMES = {"ppo": "PPO", "ppo_ms": "PPO_MS", "ppo_ms_selected": "PPO_MS selected", "ppo_ms_dynamic": "PPO_MS dynamic",
         "ppo_weak": "PPO weak base", "ppo_ms_weak": "PPO_MS weak base"}
PAPER_METHODS = ("ppo", "ppo_ms")  # the paper's figures; the study's questions get a figure of their own


def label(exp_name, preset):
    name = NAMES.get(exp_name, exp_name)
    return name if preset == "standard" else f"{name} ({preset})"


def curve(run, key):
    """(steps, values) of a progress.csv column, skipping empty cells."""
    rows = [(int(r["global_step"]), float(r[key])) for r in run["progress"] if r.get(key, "") != ""]
    return np.array([s for s, _ in rows]), np.array([v for _, v in rows])


def mean_band(group, key):
    """Seeds on a common step grid: (grid, mean, min, max)."""
    curves = [curve(r, key) for r in group]
    curves = [c for c in curves if len(c[0])]
    if not curves:
        return None
    grid = np.linspace(max(c[0][0] for c in curves), min(c[0][-1] for c in curves), 200)
    values = np.array([np.interp(grid, s, v) for s, v in curves])
    return grid, values.mean(0), values.min(0), values.max(0)


def fmt(x, digits=1):
    return "n/a" if x is None else f"{x:.{digits}f}"


def plot_per_env(groups, path, title, ylabel, key=None, which=lambda name: True, violin=False):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    envs = sorted({env for env, name, _ in groups if which(name)})
    if not envs:
        return False
    fig, axes = plt.subplots(1, len(envs), figsize=(max(7.0, 4.5 * len(envs)), 3.8), squeeze=False)
    for ax, env in zip(axes[0], envs):
        members = [(label(name, preset), g) for (e, name, preset), g in groups.items() if e == env and which(name)]
        if violin:
            data = [(lab, [x for r in g for x in r["eval_returns"]]) for lab, g in members]
            data = [(lab, d) for lab, d in data if d]
            if data:
                ax.violinplot([d for _, d in data], showmedians=True)
                ax.set_xticks(range(1, len(data) + 1), [lab for lab, _ in data], rotation=20)
        else:
            for lab, g in members:
                band = mean_band(g, key)
                if band:
                    line, = ax.plot(band[0], band[1], label=f"{lab} ({len(g)} seeds)")
                    ax.fill_between(band[0], band[2], band[3], alpha=0.2)
                    starts = [r["ms_active_from_step"] for r in g if r.get("ms_active_from_step") is not None]
                    if starts:  # when MS first drew actions in any seed
                        ax.axvline(min(starts), color=line.get_color(), linestyle=":", linewidth=1)
            ax.set_xlabel("environment steps")
            ax.legend(fontsize=8)
        ax.set_title(env)
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
    fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return True


def write_report(runs, out_dir):
    os.makedirs(out_dir, exist_ok=True)
    groups = groups_of(runs)
    plot_per_env(groups, os.path.join(out_dir, "curves.png"), "Training return (mean over seeds, band: min-max, dotted: MS first active; Fig. 4, 7-8)",
                 "episodic return", key="episodic_return", which=lambda n: n in PAPER_METHODS)
    plot_per_env(groups, os.path.join(out_dir, "violins.png"), "Noisy test of the trained agents, MS dropped, mean action (Fig. 5)",
                 "episode return", violin=True, which=lambda n: n in PAPER_METHODS)
    plot_per_env(groups, os.path.join(out_dir, "penalty.png"), "Penalty of Eq. 4.5 (Fig. 6)", "mean squared error",
                 key="penalty", which=lambda n: n == "ppo_ms")
    question_envs = {env for env, name, _ in groups if name in NAMES and name not in PAPER_METHODS}
    plot_per_env({k: g for k, g in groups.items() if k[0] in question_envs and k[2] == "standard"},
                 os.path.join(out_dir, "questions.png"), "The study's questions (mean over seeds,\nband: min-max, dotted: MS first active)", "episodic return", key="episodic_return",
                 which=lambda n: n in NAMES)
    lines = ["# Results", "", f"{len(runs)} finished runs. Final average return = mean of the last 10 training episodes; "
             "IQM and 95% bootstrap CI over seeds.", "",
             "## Table 2: final average training return", "",
             "PPO_MS runs equal PPO's of the same seed bit for bit until MS activates, so the last column pairs them.", "",
             "| env | method | seeds | steps | IQM | 95% CI | paper | minus PPO, per seed |", "|-|-|-|-|-|-|-|-|"]
    for (env, name, preset), g in groups.items():
        iqm, ci = iqm_ci([r["final_avg_return"] for r in g if r["final_avg_return"] is not None])
        paper = PAPER_TABLE2.get(env, (None, None))[1 if name == "ppo_ms" else 0] if name in ("ppo", "ppo_ms") and preset == "standard" else None
        ci_text = "n/a" if ci is None else f"[{ci[0]:.1f}, {ci[1]:.1f}]"
        base = {r["seed"]: r["final_avg_return"] for r in groups.get((env, "ppo_weak" if name.endswith("_weak") else "ppo", preset), [])}
        paired = ", ".join(f"{r['final_avg_return'] - base[r['seed']]:+.1f}" for r in g
                           if name.startswith("ppo_ms") and r["seed"] in base)
        lines.append(f"| {env} | {label(name, preset)} | {len(g)} | {g[0]['global_step']} | {iqm:.1f} | {ci_text} | "
                     f"{fmt(paper, 2)} | {paired} |")
    lines += ["", "## Table 3: noisy test (all seeds' episodes pooled)", "",
              "| env | method | episodes | noise | mean | std | median | max | min | paper mean |", "|-|-|-|-|-|-|-|-|-|-|"]
    for (env, name, preset), g in groups.items():
        x = np.array([v for r in g for v in r["eval_returns"]])
        if not len(x):
            continue
        noise = sorted({json.load(open(os.path.join(r["folder"], "eval.json")))["noise"] for r in g
                        if os.path.exists(os.path.join(r["folder"], "eval.json"))})
        paper = PAPER_TABLE3_MEAN.get(env, (None, None))[1 if name == "ppo_ms" else 0] if name in ("ppo", "ppo_ms") and preset == "standard" else None
        lines.append(f"| {env} | {label(name, preset)} | {len(x)} | {','.join(noise)} | {x.mean():.1f} | {x.std():.1f} | "
                     f"{np.median(x):.1f} | {x.max():.1f} | {x.min():.1f} | {fmt(paper, 2)} |")
    lines += ["", "## Table 4: sampling and clipping shares (after MS activated; mean over the seeds where it did)", "",
              "| env | method | MS sampled | agent sampled | MS share of clipped | agent share of clipped | MS active from step (per seed) |",
              "|-|-|-|-|-|-|-|"]
    for (env, name, preset), g in groups.items():
        if not name.startswith("ppo_ms"):
            continue
        active_runs = [r for r in g if r["ms_active_from_step"] is not None]
        active = ", ".join(str(r["ms_active_from_step"]) for r in g)
        if not active_runs:
            lines.append(f"| {env} | {label(name, preset)} | MS never active | | | | {active} |")
            continue
        ms_sample = np.mean([r["ms_sample_fraction"] for r in active_runs])
        ms_clip = np.mean([r["ms_clip_share"] for r in active_runs])
        lines.append(f"| {env} | {label(name, preset)} ({len(active_runs)} of {len(g)} seeds active) | "
                     f"{100 * ms_sample:.2f}% | {100 * (1 - ms_sample):.2f}% | "
                     f"{100 * ms_clip:.2f}% | {100 * (1 - ms_clip):.2f}% | {active} |")
    if question_envs:
        lines += ["", "## The study's questions", "",
                  "mixture vs selected (Eq. 4.3's reading), fixed vs dynamic threshold, default vs weak PPO base. "
                  "*: over the seeds where MS activated.", "",
                  "| env | variant | seeds | final return IQM | 95% CI | noisy-test mean | MS sampled* | MS share of clipped* |",
                  "|-|-|-|-|-|-|-|-|"]
        for (env, name, preset), g in groups.items():
            if env not in question_envs or name not in NAMES or preset != "standard":
                continue
            iqm, ci = iqm_ci([r["final_avg_return"] for r in g])
            x = [v for r in g for v in r["eval_returns"]]
            ms = name.startswith("ppo_ms") and any(r["ms_active_from_step"] is not None for r in g)
            g_active = [r for r in g if r["ms_active_from_step"] is not None]  # shares: as in Table 4
            lines.append(f"| {env} | {label(name, preset)} | {len(g)} | {iqm:.1f} | "
                         f"{'n/a' if ci is None else f'[{ci[0]:.1f}, {ci[1]:.1f}]'} | {fmt(np.mean(x) if x else None)} | "
                         f"{fmt(100 * np.mean([r['ms_sample_fraction'] for r in g_active]) if ms else None, 2)}{'%' if ms else ''} | "
                         f"{fmt(100 * np.mean([r['ms_clip_share'] for r in g_active]) if ms else None, 2)}{'%' if ms else ''} |")
    sweep = {(env, float(name[len("ppo_ms_f"):])): g for (env, name, _), g in groups.items() if name.startswith("ppo_ms_f")}
    if sweep:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        fig, ax = plt.subplots(figsize=(6, 3.6))
        for env in sorted({e for e, _ in sweep}):
            pts = sorted((f, iqm_ci([r["final_avg_return"] for r in g])[0]) for (e, f), g in sweep.items() if e == env)
            ax.plot([f for f, _ in pts], [v for _, v in pts], marker="o", label=env)
        ax.set_xlabel("threshold factor (Eq. 5.1)")
        ax.set_ylabel("final average return (IQM)")
        ax.set_title("Threshold sweep (Fig. 3)")
        ax.legend()
        ax.grid(alpha=0.3)
        fig.tight_layout()
        fig.savefig(os.path.join(out_dir, "sweep.png"), dpi=80)
        plt.close(fig)
    with open(os.path.join(out_dir, "results.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    return lines


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] == "best-return":
        parser = argparse.ArgumentParser(prog="report.py best-return")
        parser.add_argument("--runs", default="runs")
        parser.add_argument("--env-id", required=True)
        parser.add_argument("--preset", default="standard")
        parser.add_argument("--exp-name", default="ppo")
        a = parser.parse_args(argv[1:])
        value = best_return(load_runs(a.runs), a.env_id, a.preset, a.exp_name)
        if value is None:
            print(f"error: no finished {a.exp_name} run of {a.env_id} ({a.preset}) in {a.runs}", file=sys.stderr)
            sys.exit(2)
        print(repr(value))
        return
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", default="runs")
    parser.add_argument("--out", default="results")
    a = parser.parse_args(argv)
    write_report(load_runs(a.runs), a.out)


if __name__ == "__main__":
    main()
