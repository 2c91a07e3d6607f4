"""Tables and figures of the paper's study from run folders (run_all.sh writes them).

    python report.py --runs runs --out results [--expect-seeds 10] [--readme README.md]
    python report.py best-return --runs runs --env-id Hopper-v4 [--preset standard --exp-name ppo --seed 1]
    python report.py random-return --env-id Hopper-v4 [--episodes 100] [--seed 0]
    python report.py reference-returns --runs results/runs    # ppo_ms.py's REFERENCE_BEST_RETURNS
    python report.py filmstrip runs/<run>/videos/episode-0.mp4 --out results/filmstrip.png [--frames 6]

One run (one seed, one agent) is the unit and gives one number per score: its final average training return
and its noisy-test mean. Groups of 5 or more seeds get an IQM with a stratified-bootstrap 95% CI, and
probabilities of improvement get CIs (rliable, Agarwal et al. 2021); smaller groups get the mean and every
seed's value, with no IQM and no CI.
"""
import argparse
import contextlib
import csv
import functools
import json
import os
import subprocess
import sys

import numpy as np

MIN_SEEDS = 5  # fewer seeds: no IQM, no CI
BOOTSTRAP_REPS, BOOTSTRAP_SEED = 2000, 0
# Mean episode return of uniform random actions (env.action_space.sample()), 100 episodes, gymnasium 1.4:
#   python report.py random-return --env-id ENV --episodes 100 --seed 0
# Ant-v4's random episodes end early (139 steps on average) when the torso leaves the healthy height range.
RANDOM_RETURN = {"Hopper-v4": 17.67, "HalfCheetah-v4": -282.49, "BipedalWalker-v3": -102.82, "Ant-v4": -46.95}
SCORES = {"final_avg_return": "final average training return", "test_mean": "noisy-test mean"}
# The paper's numbers, (PPO, PPO_MS): Table 2's final average training return, Table 3's noisy-test mean
PAPER = {"final_avg_return": {"BipedalWalker-v3": (150.21, 190.15), "Ant-v4": (800.32, 1100.42),
                              "Hopper-v4": (1450.77, 2270.31), "HalfCheetah-v4": (1179.65, 1730.74)},
         "test_mean": {"BipedalWalker-v3": (75.23, 170.82), "Ant-v4": (943.21, 1243.21),
                       "Hopper-v4": (1489.08, 2420.57), "HalfCheetah-v4": (432.1, 1003.31)}}
NAMES = {"ppo": "PPO", "ppo_ms": "PPO_MS", "ppo_ms_selected": "PPO_MS selected",
         "ppo_ms_dynamic": "PPO_MS dynamic", "ppo_weak": "PPO weak base", "ppo_ms_weak": "PPO_MS weak base"}
PAPER_METHODS = ("ppo", "ppo_ms")  # the paper's figures; the study's questions get a figure of their own
README_BEGIN, README_END = "<!-- results:begin -->", "<!-- results:end -->"
# progress.csv's training columns: a PPO_MS run shares them with the PPO run of its seed until MS activates
SHARED_COLUMNS = ("global_step", "episodic_return", "std", "learning_rate", "policy_loss", "value_loss",
                  "entropy", "approx_kl", "agent_clip_fraction")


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


def noisy_test(folder):
    """(eval.json's fields, every episode's return); without eval.json's mean, the mean of eval.csv's."""
    returns = [float(r["return"]) for r in read_csv(os.path.join(folder, "eval.csv"))]
    info = {}
    if os.path.exists(os.path.join(folder, "eval.json")):
        with open(os.path.join(folder, "eval.json")) as f:
            info = json.load(f)
    if "mean" not in info and returns:
        info["mean"] = float(np.mean(returns))
    return info, returns


def load_runs(runs_dir):
    """(finished, unfinished) runs. A run is a folder under runs_dir or a <name>.log there; it finished when
    its summary.json exists and does not say interrupted. Finished runs carry progress.csv and test_mean."""
    if not os.path.isdir(runs_dir):
        raise ReportError(f"no folder {runs_dir!r}")
    entries = os.listdir(runs_dir)
    names = {e for e in entries if os.path.isdir(os.path.join(runs_dir, e))}
    finished, unfinished = [], []
    for name in sorted(names | {e[:-len(".log")] for e in entries if e.endswith(".log")}):
        folder = os.path.join(runs_dir, name)
        run = {**name_fields(name), "name": name, "folder": folder,
               "log": folder + ".log" if os.path.exists(folder + ".log") else None}
        if not os.path.exists(os.path.join(folder, "summary.json")):
            unfinished.append({**run, "reason": "no summary.json"})
            continue
        with open(os.path.join(folder, "summary.json")) as f:
            run.update(json.load(f))
        if run.get("interrupted"):
            unfinished.append({**run, "reason": "interrupted"})
            continue
        run["progress"] = read_csv(os.path.join(folder, "progress.csv"))
        run["eval"], run["eval_returns"] = noisy_test(folder)
        run["test_mean"] = run["eval"].get("mean")
        finished.append(run)
    return finished, unfinished


def best_return(runs, env_id, preset, exp_name, seed=None):
    """Eq. 5.1's PPO_BestReturn: the best training episode over the group's runs (or of one seed's run)."""
    values = [r["best_return"] for r in runs if (r["env_id"], r.get("std_preset"), r.get("exp_name")) ==
              (env_id, preset, exp_name) and r["best_return"] is not None and seed in (None, r["seed"])]
    return max(values) if values else None


def reference_returns(runs, preset="standard", exp_name="ppo"):
    """ppo_ms.py's REFERENCE_BEST_RETURNS: per env, the median over seeds of each PPO run's best training
    episode (the best return a single PPO run typically reaches), and the runs' seeds and budgets."""
    out = {}
    for (env, name, p), g in groups_of(runs).items():
        if (name, p) == (exp_name, preset) and g:
            out[env] = (round(float(np.median([r["best_return"] for r in g])), 1), [r["seed"] for r in g],
                        sorted({str(r.get("total_timesteps", "?")) for r in g}))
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
            git = (f"; HEAD was one of {len(commits)} git commits when they finished, "
                   + (f"the newest {newest}" if newest else ", ".join(commits)))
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


def iqm_ci(scores):
    """IQM of a runs x envs array (values pooled, 25% cut on each side), its stratified-bootstrap 95% CI."""
    from rliable import library as rly, metrics
    x = np.asarray(scores, float).reshape(len(scores), -1)
    with bootstrap_seed():
        point, ci = rly.get_interval_estimates({"x": x}, lambda s: np.array([metrics.aggregate_iqm(s)]),
                                               reps=BOOTSTRAP_REPS)
    return float(point["x"][0]), tuple(float(v) for v in np.ravel(ci["x"]))


def improvement(x, y, with_ci=True):
    """P(X > Y) of two runs x envs arrays (Mann-Whitney per env, averaged over envs), its 95% CI or None."""
    from rliable import library as rly, metrics
    x, y = (np.asarray(a, float).reshape(len(a), -1) for a in (x, y))
    if not with_ci:
        return float(metrics.probability_of_improvement(x, y)), None
    with bootstrap_seed():
        point, ci = rly.get_interval_estimates({"p": (x, y)}, metrics.probability_of_improvement,
                                               reps=BOOTSTRAP_REPS)
    return float(point["p"]), tuple(float(v) for v in np.ravel(ci["p"]))


def interval(point, ci, digits=1):
    return f"{point:.{digits}f} [{ci[0]:.{digits}f}, {ci[1]:.{digits}f}]"


def fmt(x, digits=1):
    return "n/a" if x is None else f"{x:.{digits}f}"


@functools.lru_cache(maxsize=None)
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
    return name if preset == "standard" else f"{name} ({preset})"


def base_of(key):
    """The PPO group a PPO_MS variant is compared with (same env and preset), or None."""
    env, name, preset = key
    if not name.startswith("ppo_ms"):
        return None
    return env, "ppo_weak" if name.endswith("_weak") else "ppo", preset


def scored(group, score):
    """The group's runs that have the score (all of them for score None)."""
    return [r for r in group if score is None or r.get(score) is not None]


def paper_value(key, score):
    env, name, preset = key
    if name not in PAPER_METHODS or preset != "standard":
        return None
    return PAPER[score].get(env, (None, None))[name == "ppo_ms"]


def matrix(groups, keys, score, normalise=False):
    """Runs x envs array of a score over the seeds all groups in keys have; normalised: PPO 1, random 0."""
    common = set.intersection(*({r["seed"] for r in scored(groups[k], score)} for k in keys))
    columns = []
    for key in keys:
        x = np.array([r[score] for r in scored(groups[key], score) if r["seed"] in common])
        if normalise:
            ppo_mean = np.mean([r[score] for r in scored(groups[(key[0], "ppo", key[2])], score)])
            x = (x - RANDOM_RETURN[key[0]]) / (ppo_mean - RANDOM_RETURN[key[0]])
        columns.append(x)
    return np.stack(columns, axis=1)


def normalisable(groups, name):
    """Envs with a random-policy return where PPO and the method both have runs with both scores."""
    return [env for env in sorted({k[0] for k in groups}) if env in RANDOM_RETURN and all(
        scored(groups.get((env, n, "standard"), []), s) for n in ("ppo", name) for s in SCORES)]


def fullest(groups, keys):
    """The keys whose group has the most seeds: an average over envs leaves out an env still filling up."""
    counts = {k: len({r["seed"] for r in groups[k]}) for k in keys}
    return [k for k in keys if counts[k] == max(counts.values(), default=0)]


def paired_differences(groups, key, score):
    """The group's score minus its PPO's of the same seed, for each seed both have ([] for PPO itself)."""
    base = {r["seed"]: r[score] for r in scored(groups.get(base_of(key), []), score)}
    return [r[score] - base[r["seed"]] for r in scored(groups[key], score) if r["seed"] in base]


# ----------------------------------------------------------------------------- tables
def score_table(groups, score, seeds):
    """Table 2 or 3, one value per run: mean, IQM [95% CI] (5+ seeds), each seed's, PPO_MS minus PPO."""
    lines = ["| env | method | seeds | mean | IQM [95% CI] | per seed | paper | minus PPO, per seed |",
             "|-|-|-|-|-|-|-|-|"]
    for key, g in groups.items():
        x = [r[score] for r in scored(g, score)]
        paired = [f"{d:+.1f}" for d in paired_differences(groups, key, score)]
        cells = [seeds(key, score), fmt(np.mean(x) if x else None), iqm_cell(tuple(x)),
                 ", ".join(f"{v:.1f}" for v in x), fmt(paper_value(key, score), 2), ", ".join(paired)]
        lines.append(f"| {key[0]} | {label(*key[1:])} | {' | '.join(cells)} |")
    return lines


def noise_line(runs):
    tested = [r for r in runs if r["eval"]]
    noise = sorted({str(r["eval"].get("noise", "?")) for r in tested})
    episodes = sorted({str(r["eval"].get("episodes", len(r["eval_returns"]))) for r in tested})
    return [f"Noise: {', '.join(noise) or 'none'}; episodes per agent: {', '.join(episodes) or 'none'}.", ""]


def seeds_above(groups, keys, score):
    """'k of n': of the seeds both the variant and its PPO have, those where the variant scored higher."""
    diffs = [d for key, _ in keys for d in paired_differences(groups, key, score)]
    return f"{sum(d > 0 for d in diffs)} of {len(diffs)}"


def improvement_table(groups):
    """P(PPO_MS variant > its PPO) per env and averaged over envs, for both scores (CIs: 5+ seeds each),
    and the count of seeds where the variant beat the PPO run of the same seed."""
    lines = ["| env | comparison | seeds | P, training return [95% CI] | P, noisy test [95% CI] | "
             "seeds above PPO's same seed: training / noisy test |", "|-|-|-|-|-|-|"]
    pairs = [(k, base_of(k)) for k in groups if k[1] in NAMES and base_of(k) in groups]
    for variant in sorted({(k[1], k[2]) for k, _ in pairs}):
        members = [(k, b) for k, b in pairs if (k[1], k[2]) == variant]
        rows = [(k[0], [(k, b)]) for k, b in members]
        full_envs = fullest(groups, [k for k, _ in members])
        full = [(k, b) for k, b in members if k in full_envs]
        rows += [(f"mean of {len(full)} envs", full)] if len(full) > 1 else []
        for env, keys in rows:
            cells, counts = [], []
            for score in SCORES:
                x, y = (matrix(groups, [pair[i] for pair in keys], score) for i in (0, 1))
                counts.append(f"{len(x)} vs {len(y)}")
                p = improvement(x, y, min(len(x), len(y)) >= MIN_SEEDS) if len(x) and len(y) else None
                cells.append("n/a" if p is None else fmt(p[0], 2) if p[1] is None else interval(*p, digits=2))
            above = " / ".join(seeds_above(groups, keys, score) for score in SCORES)
            lines.append(f"| {env} | {label(*variant)} > {label(keys[0][1][1], variant[1])} | "
                         f"{' / '.join(dict.fromkeys(counts))} | {' | '.join(cells)} | {above} |")
    return lines


def aggregate_table(groups):
    """IQM over envs of normalised scores, per method: on the envs it shares with PPO, the fullest ones."""
    randoms = ", ".join(f"{e} {v:g}" for e, v in RANDOM_RETURN.items())
    lines = ["Normalised score per env: (x - random) / (PPO mean - random), so PPO's mean over seeds is 1 "
             f"and a uniform random policy 0 ({randoms}); over the envs where the method has the most seeds, "
             "and the seeds all of them have.", "",
             "| method | envs | seeds per env | IQM, training return [95% CI] | IQM, noisy test [95% CI] |",
             "|-|-|-|-|-|"]
    for name in NAMES:
        keys = fullest(groups, [(e, name, "standard") for e in normalisable(groups, name)])
        if len(keys) < 2:
            continue
        envs = [k[0] for k in keys]
        x = [matrix(groups, keys, s, normalise=True) for s in SCORES]
        cells = [interval(*iqm_ci(v), digits=2) if len(v) >= MIN_SEEDS else
                 f"mean {fmt(np.mean(v) if len(v) else None, 2)} (n < {MIN_SEEDS})" for v in x]
        seeds = " / ".join(dict.fromkeys(str(len(v)) for v in x))
        lines.append(f"| {NAMES[name]} | {', '.join(envs)} | {seeds} | {' | '.join(cells)} |")
    return lines if len(lines) > 4 else []


def shares_table(groups, seeds):
    """Table 4: MS's shares of sampled and of clipped actions, over the seeds where MS activated."""
    lines = ["| env | method | seeds | MS sampled | agent sampled | MS share of clipped | "
             "agent share of clipped | MS active from step (per seed) |", "|-|-|-|-|-|-|-|-|"]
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
        lines.append(row + "".join(f" | {v:.2f}%" for v in (ms[0], 100 - ms[0], ms[1], 100 - ms[1]))
                     + f" | {steps} |")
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
    lines = ["| env | method | pairs identical until MS activated | per seed: first differing step "
             "(MS active from) |", "|-|-|-|-|"]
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


def questions_table(groups, envs, seeds):
    lines = ["mixture vs selected (Eq. 4.3's reading), fixed vs dynamic threshold, default vs weak PPO base. "
             "*: over the seeds where MS activated.", "",
             "| env | variant | seeds | final return: mean | IQM [95% CI] | noisy test: mean | MS sampled* | "
             "MS share of clipped* |", "|-|-|-|-|-|-|-|-|"]
    for key, g in groups.items():
        if key[0] not in envs or key[1] not in NAMES or key[2] != "standard" or not g:
            continue
        x, tests = ([r[s] for r in scored(g, s)] for s in SCORES)
        active = [r for r in g if key[1].startswith("ppo_ms") and r["ms_active_from_step"] is not None]
        shares = [f"{100 * np.mean([r[k] for r in active]):.2f}%" if active else "n/a"
                  for k in ("ms_sample_fraction", "ms_clip_share")]
        lines.append(f"| {key[0]} | {label(*key[1:])} | {seeds(key, 'final_avg_return')} | "
                     f"{fmt(np.mean(x) if x else None)} | {iqm_cell(tuple(x))} | "
                     f"{fmt(np.mean(tests) if tests else None)} | {' | '.join(shares)} |")
    return lines


def not_finished(runs, unfinished):
    """(name, why, log) of every run that did not finish its training or its noisy test."""
    return [(u["name"], u["reason"], u["log"] or "none") for u in unfinished] + [
        (r["name"], "trained, no noisy test", r["log"] or "none") for r in runs if r["test_mean"] is None]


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


def draw_curves(ax, members, key):
    for lab, g in members:
        band = mean_band(g, key)
        if band:
            line, = ax.plot(band[0], band[1], label=f"{lab} ({len(g)} seeds)")
            ax.fill_between(band[0], band[2], band[3], alpha=0.2)
            starts = [r["ms_active_from_step"] for r in g if r.get("ms_active_from_step") is not None]
            if starts:  # when MS first drew actions in any seed
                ax.axvline(min(starts), color=line.get_color(), linestyle=":", linewidth=1)
    ax.set_xlabel("environment steps")
    if ax.get_lines():
        ax.legend(fontsize=8)
    else:
        ax.text(0.5, 0.5, f"no {key} logged", ha="center", transform=ax.transAxes)


def draw_violins(ax, members):
    data = [(lab, [x for r in g for x in r["eval_returns"]]) for lab, g in members]
    data = [(lab, d) for lab, d in data if d]
    if data:
        ax.violinplot([d for _, d in data], showmedians=True)
        ax.set_xticks(range(1, len(data) + 1), [lab for lab, _ in data], rotation=20)


def plot_per_env(groups, path, title, ylabels, keys=(None,), which=lambda name: True):
    """One column per env; one row per progress.csv column in keys, or noisy-test violins for key None."""
    envs = sorted({env for (env, name, _), g in groups.items() if which(name) and g})
    if not envs:
        return
    fig, axes = pyplot().subplots(len(keys), len(envs), figsize=(max(7.0, 4.5 * len(envs)), 3.8 * len(keys)),
                             squeeze=False)
    for row, key, ylabel in zip(axes, keys, ylabels):
        for ax, env in zip(row, envs):
            members = [(label(n, p), g) for (e, n, p), g in groups.items() if e == env and which(n) and g]
            draw_curves(ax, members, key) if key else draw_violins(ax, members)
            ax.set(title=env, ylabel=ylabel)
            ax.grid(alpha=0.3)
    fig.suptitle(title, fontsize=11)
    save(fig, path)


def plot_profiles(groups, path):
    """Performance profiles (rliable): the fraction of runs whose normalised score exceeds tau."""
    from rliable import library as rly, plot_utils
    envs = normalisable(groups, "ppo_ms")
    names = [n for n in NAMES if envs and normalisable(groups, n) == envs]
    if not names:
        return
    fig, axes = pyplot().subplots(1, len(SCORES), figsize=(11, 4))
    for ax, score in zip(axes, SCORES):
        scores = {NAMES[n]: matrix(groups, [(e, n, "standard") for e in envs], score, normalise=True)
                  for n in names}
        values = np.concatenate([x.ravel() for x in scores.values()])
        taus = np.linspace(min(0.0, values.min()), max(1.5, values.max()), 101)
        distribution = lambda s, t: (s.reshape(-1, 1) > t).mean(0)  # rliable's score distribution, vectorised
        with bootstrap_seed():
            profiles, cis = rly.create_performance_profile(scores, taus, custom_profile_func=distribution,
                                                           reps=BOOTSTRAP_REPS)
        plot_utils.plot_performance_profiles(
            profiles, taus, {n: ci for n, ci in cis.items() if len(scores[n]) >= MIN_SEEDS}, ax=ax,
            xlabel="normalised score (PPO mean = 1, random = 0)", ylabel="fraction of runs above")
        ax.set_title(f"{SCORES[score]} ({', '.join(envs)})", fontsize=9)
        ax.legend(fontsize=8)
    fig.suptitle(f"Performance profiles (bands: 95% CIs, groups of {MIN_SEEDS}+ seeds only)", fontsize=11)
    save(fig, path)


def plot_sweep(groups, path):
    sweep = {(env, float(name[len("ppo_ms_f"):])): [r["final_avg_return"] for r in
                                                   scored(g, "final_avg_return")]
             for (env, name, _), g in groups.items() if name.startswith("ppo_ms_f")}
    if not any(sweep.values()):
        return
    fig, ax = pyplot().subplots(figsize=(6, 3.6))
    for env in sorted({e for e, _ in sweep}):
        points = sorted((f, np.mean(x)) for (e, f), x in sweep.items() if e == env and x)
        ax.plot([f for f, _ in points], [v for _, v in points], marker="o", label=env)
    ax.set(xlabel="threshold factor (Eq. 5.1)", ylabel="final average return (mean over seeds)",
           title="Threshold sweep (Fig. 3)")
    ax.legend()
    ax.grid(alpha=0.3)
    save(fig, path)


def draw_figures(runs, out_dir):
    groups, paper = groups_of(runs), lambda n: n in PAPER_METHODS
    path = lambda name: os.path.join(out_dir, name)
    band = "mean over seeds, band: min-max, dotted: MS first active"
    plot_per_env(groups, path("curves.png"), f"Training return ({band}; Fig. 4, 7-8)", ["episodic return"],
                 ["episodic_return"], paper)
    plot_per_env(groups, path("violins.png"), "Noisy test of the trained agents, MS dropped, mean action "
                 "(Fig. 5)", ["episode return"], which=paper)
    plot_per_env(groups, path("penalty.png"), "Penalty of Eq. 4.5 (Fig. 6); below: its std-free part, the "
                 "mean squared gap to the behaviour policy's mean", ["L^E, mean squared error",
                                                                      "mean squared gap"],
                 ["penalty", "penalty_mean_gap"], lambda n: n == "ppo_ms")
    question_envs = {env for env, name, _ in groups if name in NAMES and name not in PAPER_METHODS}
    plot_per_env({k: g for k, g in groups.items() if k[0] in question_envs and k[2] == "standard"},
                 path("questions.png"), "The study's questions\n(" + band + ")", ["episodic return"],
                 ["episodic_return"], lambda n: n in NAMES)
    plot_profiles(groups, path("profile.png"))
    plot_sweep(groups, path("sweep.png"))


# ----------------------------------------------------------------------------- report
def sections(runs, unfinished, expect=()):
    """[(title, lines, whether the README's block shows it)] of results.md."""
    groups = groups_of(runs, unfinished)
    seeds = seeds_counter(groups, unfinished, expect)
    intro = version_lines(runs) + ["", f"{len(runs)} finished runs, {len(unfinished)} unfinished. Scores, "
             "one number per run (the seed is the unit): the final average training return (mean of the last "
             "10 training episodes) and the noisy-test mean of that agent. "
             f"Groups of {MIN_SEEDS}+ seeds: IQM and 95% stratified-bootstrap CI over seeds (rliable, "
             f"{BOOTSTRAP_REPS} resamples, seed {BOOTSTRAP_SEED}); smaller groups: the mean and each seed's "
             "value. Seeds: runs with the score, of those expected. PPO_MS runs equal PPO's of the same seed "
             "bit for bit until MS activates (results.md's pairing check tests it), so 'minus PPO' pairs "
             "them by seed."]
    question_envs = {env for env, name, _ in groups if name in NAMES and name not in PAPER_METHODS}
    out = [("", intro, True), ("Unfinished runs", unfinished_table(runs, unfinished), True),
           ("Table 2: final average training return", score_table(groups, "final_avg_return", seeds), True),
           ("Table 3: noisy test, one value per agent (its mean over episodes)",
            noise_line(runs) + score_table(groups, "test_mean", seeds), True),
           ("Probability of improvement (rliable: Mann-Whitney over runs, averaged over envs)",
            improvement_table(groups), True),
           ("IQM over envs of normalised scores", aggregate_table(groups), True),
           ("Table 4: sampling and clipping shares (after MS activated; mean over the seeds where it did)",
            shares_table(groups, seeds), False),
           ("Pairing check: PPO_MS's progress.csv against PPO's of the same seed",
            pairing_table(groups), False),
           ("The study's questions", questions_table(groups, question_envs, seeds) if question_envs else [],
            False)]
    return [part for part in out if part[1]]


def write_report(runs, out_dir, unfinished=(), expect=()):
    """results.md and the figures into out_dir; returns results.md's lines and its sections."""
    os.makedirs(out_dir, exist_ok=True)
    parts = sections(runs, list(unfinished), expect)
    draw_figures(runs, out_dir)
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


def replace_between_markers(path, block):
    """The text of the README at path with the lines between its two marker lines replaced by block."""
    with open(path) as f:
        lines = f.read().splitlines(keepends=True)
    begin = [k for k, line in enumerate(lines) if line.strip() == README_BEGIN]
    end = [k for k, line in enumerate(lines) if line.strip() == README_END]
    if len(begin) != 1 or len(end) != 1 or end[0] < begin[0]:
        raise ReportError(f"{path} needs one line {README_BEGIN} and, below it, one line {README_END}")
    return "".join(lines[:begin[0] + 1] + [line + "\n" for line in block] + lines[end[0]:])


def group_parser(command):
    """A sub-command's parser with the flags that pick a group of runs: --runs, --preset, --exp-name."""
    parser = argparse.ArgumentParser(prog=f"report.py {command}")
    parser.add_argument("--runs", default="runs")
    parser.add_argument("--preset", default="standard")
    parser.add_argument("--exp-name", default="ppo")
    return parser


def point_command(argv):
    """best-return and random-return: one number on stdout."""
    parser = group_parser(argv[0])
    parser.add_argument("--env-id", required=True)
    parser.add_argument("--seed", type=int, default=None if argv[0] == "best-return" else 0)
    parser.add_argument("--expect-seeds", type=int, help="best-return only: refuse with fewer finished runs")
    parser.add_argument("--episodes", type=int, default=100, help="random-return only")
    a = parser.parse_args(argv[1:])
    if argv[0] == "random-return":
        return f"{random_return(a.env_id, a.episodes, a.seed):.2f}"
    runs = load_runs(a.runs)[0]
    have = len({r["seed"] for r in runs if key_of(r) == (a.env_id, a.exp_name, a.preset)})
    if have < (a.expect_seeds or 0):
        raise ReportError(f"{have} of {a.expect_seeds} {a.exp_name} runs of {a.env_id} ({a.preset}) finished "
                          f"in {a.runs}")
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
        print(f"# {env}: median over {len(seeds)} {a.exp_name} runs (seeds {seed_ranges(seeds)}, "
              f"{'/'.join(budgets)} steps) of each run's best training episode: {value}")
    return "REFERENCE_BEST_RETURNS = {" + ", ".join(f'"{env}": {v[0]}' for env, v in table.items()) + "}"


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
        raise ReportError(f"cannot read the video {a.video!r} ({type(e).__name__}: {e})")
    picks = np.linspace(0, len(frames) - 1, min(a.frames, len(frames))).round().astype(int)
    tiles = [Image.fromarray(frames[i]) for i in picks]
    width = round(tiles[0].width * a.height / tiles[0].height)
    strip = Image.new("RGB", (len(tiles) * (width + 4) - 4, a.height), "white")
    for k, tile in enumerate(tiles):
        strip.paste(tile.resize((width, a.height), Image.LANCZOS), (k * (width + 4), 0))
    strip.save(a.out, optimize=True)


def report_command(argv):
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", default="runs")
    parser.add_argument("--out", default="results")
    parser.add_argument("--expect-seeds", action="append", default=[], metavar="N|METHOD=N",
                        help="seeds each group should have (METHOD=N: that exp name's groups); repeatable")
    parser.add_argument("--readme", help="rewrite the results block between this README's marker lines")
    parser.add_argument("--allow-mixed-versions", action="store_true",
                        help="aggregate runs of different ppo_ms.py versions (code_sha256)")
    a = parser.parse_args(argv)
    if not all(e.split("=")[-1].isdigit() for e in a.expect_seeds):
        raise ReportError(f"--expect-seeds takes N or METHOD=N, not {' '.join(a.expect_seeds)}")
    runs, unfinished = load_runs(a.runs)
    versions = code_versions(runs)
    if len(versions) > 1 and not a.allow_mixed_versions:
        raise ReportError(f"runs of {len(versions)} versions of ppo_ms.py (sha256 {', '.join(versions)}); "
                          "aggregate them anyway with --allow-mixed-versions")
    if a.readme:
        replace_between_markers(a.readme, [])  # refuse before writing anything
    for name, why, log in not_finished(runs, unfinished):
        print(f"report.py: unfinished run {name} ({why}), log: {log}", file=sys.stderr)
    print("\n".join(version_lines(runs)))
    _, parts = write_report(runs, a.out, unfinished, a.expect_seeds)
    if a.readme:
        results_md = os.path.relpath(os.path.join(a.out, "results.md"),
                                     os.path.dirname(os.path.abspath(a.readme)))
        text = replace_between_markers(a.readme, readme_block(parts, results_md))
        with open(a.readme, "w") as f:
            f.write(text)


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    try:
        if argv and argv[0] in ("best-return", "random-return"):
            print(point_command(argv))
        elif argv and argv[0] == "reference-returns":
            print(reference_command(argv))
        elif argv and argv[0] == "filmstrip":
            filmstrip_command(argv)
        else:
            report_command(argv)
    except ReportError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
