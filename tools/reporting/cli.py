"""The command line of tools/report.py: a study's report (the default), and the sub-commands best-return,
random-return, pick-factor, reference-returns, summary, act-check and filmstrip."""

import argparse
import glob
import json
import os
import sys
import warnings

from .designs import DESIGNS
from .front import summary_lines
from .groups import (
    best_return,
    factor_runs,
    groups_of,
    picked_factor,
    ppo_runs,
    reference_returns,
    seed_ranges,
)
from .measures import act_check, filmstrip, random_return
from .pages import replace_between_markers, report
from .runs import ReportError, load_runs


def group_parser(command):
    """A sub-command's parser with the flags that pick a group of runs: --runs, --preset, --exp-name
    (best-return: every run with MS off by default, whatever its name)."""
    parser = argparse.ArgumentParser(prog=f"report.py {command}")
    parser.add_argument("--runs", default="runs")
    parser.add_argument("--preset", default="standard")
    parser.add_argument("--exp-name", default=None if command == "best-return" else "ppo")
    return parser


def pick_command(runs, a):
    """pick-factor: the declared pick on the tuning runs, refused while a factor's runs are missing."""
    groups = groups_of(runs)
    by_factor = factor_runs(groups, a.env_id, a.preset)
    expected = [round(float(f), 2) for f in (a.expect_factors or "").replace(",", " ").split()]
    need = a.expect_seeds or max((len(rs) for rs in by_factor.values()), default=1)  # or the fullest factor's
    short = [
        f"{f:.2f} ({len(by_factor.get(f, []))} runs)"
        for f in sorted(set(expected) | set(by_factor))
        if len(by_factor.get(f, [])) < need
    ]
    if short:
        raise ReportError(
            f"factors of {a.env_id} ({a.preset}) in {a.runs} with fewer than "
            f"{need} finished runs: {', '.join(short)}"
        )
    factor = picked_factor(by_factor)
    if factor is None:
        raise ReportError(f"fewer than two factors of {a.env_id} ({a.preset}) in {a.runs}: nothing to pick")
    return f"{factor:.2f}"


def point_command(argv):
    """best-return, random-return and pick-factor: one number on stdout."""
    parser = group_parser(argv[0])
    parser.add_argument("--env-id", required=True)
    parser.add_argument("--seed", type=int, default=None if argv[0] == "best-return" else 0)
    parser.add_argument(
        "--expect-seeds",
        type=int,
        help="best-return, pick-factor: refuse with fewer finished runs (pick-factor: per "
        "factor; without it, every factor needs as many runs as the fullest one)",
    )
    parser.add_argument(
        "--expect-factors",
        metavar="LIST",
        help="pick-factor only: these factors, each with --expect-seeds runs, or refuse",
    )
    parser.add_argument("--episodes", type=int, default=100, help="random-return only")
    a = parser.parse_args(argv[1:])
    if argv[0] == "random-return":
        return f"{random_return(a.env_id, a.episodes, a.seed):.2f}"
    runs = load_runs(a.runs)[0]
    if argv[0] == "pick-factor":
        return pick_command(runs, a)
    have = len({r["seed"] for r in ppo_runs(runs, a.env_id, a.preset, a.exp_name)})
    named = "PPO (MS off)" if a.exp_name is None else f"{a.exp_name} (MS off)"
    if have < (a.expect_seeds or 0):
        raise ReportError(
            f"{have} of {a.expect_seeds} {named} runs of {a.env_id} ({a.preset}) finished in {a.runs}"
        )
    value = best_return(runs, a.env_id, a.preset, a.exp_name, a.seed)
    if value is None:
        seed = "" if a.seed is None else f" of seed {a.seed}"
        raise ReportError(f"no finished {named} run{seed} of {a.env_id} ({a.preset}) in {a.runs}")
    return repr(value)


def reference_command(argv):
    """reference-returns: REFERENCE_BEST_RETURNS as a Python line, with its rule and its runs."""
    a = group_parser(argv[0]).parse_args(argv[1:])
    table = reference_returns(load_runs(a.runs)[0], a.preset, a.exp_name)
    if not table:
        raise ReportError(f"no finished {a.exp_name} runs ({a.preset}) in {a.runs}")
    for env, (value, seeds, budgets) in table.items():
        print(
            f"# {env}: median over {len(seeds)} {a.exp_name} runs (seeds {seed_ranges(seeds)}, "
            f"{'/'.join(budgets)} steps) of each run's best training episode: {value}"
        )
    return "REFERENCE_BEST_RETURNS = {" + ", ".join(f'"{env}": {v[0]}' for env, v in table.items()) + "}"


def summary_command(argv):
    """summary: the front page's table of every study's primary tests (--readme: into its summary block)."""
    parser = argparse.ArgumentParser(prog="report.py summary")
    parser.add_argument("--readme")
    a = parser.parse_args(argv[1:])
    lines = summary_lines()
    if a.readme:
        text = replace_between_markers(a.readme, lines, "summary")
        with open(a.readme, "w") as f:
            f.write(text)
    print("\n".join(lines))


def act_check_command(argv):
    """act-check: act_check.json beside each agent.pt of --runs that has none (see act_check)."""
    parser = argparse.ArgumentParser(prog="report.py act-check")
    parser.add_argument("--runs", required=True)
    parser.add_argument("--seed", type=int, default=12345)
    a = parser.parse_args(argv[1:])
    import ppo_ms

    # MuJoCo's warnings as Python warnings, as ppo_ms.main routes them (no MUJOCO_LOG.TXT left behind)
    ppo_ms.mujoco.set_mju_user_warning(lambda m: warnings.warn(f"MuJoCo: {m}", RuntimeWarning, stacklevel=1))

    paths = sorted(glob.glob(os.path.join(a.runs, "*", "agent.pt")))
    if not paths:
        raise ReportError(f"no agent.pt in {a.runs}/*/")
    for path in paths:
        out = os.path.join(os.path.dirname(path), "act_check.json")
        if not os.path.exists(out):
            agent, ckpt = ppo_ms.load_agent(path)
            with open(out, "w") as f:
                json.dump({**act_check(agent, ckpt["args"]["env_id"], a.seed), **ppo_ms.code_version()}, f)
            print(out)


def filmstrip_command(argv):
    """A PNG of a few frames of an mp4 (--capture-video's), evenly spaced from first to last, side by side."""
    parser = argparse.ArgumentParser(prog="report.py filmstrip")
    parser.add_argument("video")
    parser.add_argument("--out", required=True)
    parser.add_argument("--frames", type=int, default=6)
    parser.add_argument("--height", type=int, default=160)
    a = parser.parse_args(argv[1:])
    filmstrip(a.video, a.out, a.frames, a.height)


def report_command(argv, usage=None):
    """A study's report (pages.report) from its flags; usage: --help's text above the flags."""
    parser = argparse.ArgumentParser(description=usage, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", default="runs")
    parser.add_argument("--out", default="results")
    parser.add_argument(
        "--expect-seeds",
        action="append",
        default=[],
        metavar="N|METHOD=N",
        help="seeds each group should have (METHOD=N: that exp name's groups); repeatable",
    )
    parser.add_argument("--readme", help="rewrite the results block between this README's marker lines")
    parser.add_argument(
        "--allow-mixed-versions",
        action="store_true",
        help="aggregate runs of different ppo_ms.py versions (code_sha256)",
    )
    parser.add_argument(
        "--primary",
        default="ppo_ms",
        metavar="EXP_NAME",
        help="the variant whose pairs with PPO make the primary tests (default ppo_ms; none: "
        "no primary tests, as for tuning seeds)",
    )
    parser.add_argument(
        "--baseline",
        metavar="RUNS",
        help="another study's runs: Fig. 7 draws their standard PPO beside this one's",
    )
    parser.add_argument(
        "--design",
        default="default",
        choices=DESIGNS,
        help="the primary tests' design: "
        + ", ".join(f"{name} ({design.about})" for name, design in DESIGNS.items()),
    )
    parser.add_argument("--no-figures", action="store_true", help="write results.md only")
    parser.add_argument(
        "--readme-block",
        default="results",
        metavar="NAME",
        help="with --readme: the block between <!-- NAME:begin --> and <!-- NAME:end -->",
    )
    a = parser.parse_args(argv)
    if not all(e.split("=")[-1].isdigit() for e in a.expect_seeds):
        raise ReportError(f"--expect-seeds takes N or METHOD=N, not {' '.join(a.expect_seeds)}")
    report(
        a.runs,
        a.out,
        a.expect_seeds,
        a.readme,
        a.allow_mixed_versions,
        not a.no_figures,
        a.primary,
        a.readme_block,
        a.baseline,
        a.design,
    )


def main(argv=None, usage=None):
    """tools/report.py's command line (argv: its words, sys.argv's by default); usage: the report's --help."""
    argv = sys.argv[1:] if argv is None else argv
    try:
        if argv and argv[0] in ("best-return", "random-return", "pick-factor"):
            print(point_command(argv))
        elif argv and argv[0] == "reference-returns":
            print(reference_command(argv))
        elif argv and argv[0] == "filmstrip":
            filmstrip_command(argv)
        elif argv and argv[0] == "act-check":
            act_check_command(argv)
        elif argv and argv[0] == "summary":
            summary_command(argv)
        else:
            report_command(argv, usage)
    except ReportError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
