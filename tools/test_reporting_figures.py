"""Tests of tools/reporting/figures.py: the penalty figure with and without its mean-gap column, Fig. 3,
Fig. 7 and the early-stopped agents' violins."""

import pytest
from fake_studies import factor_study, fake_group, write_early_stopped_test
from reporting.figures import budget_label, draw_figures, env_axes, mean_band, std_steps
from reporting.runs import load_runs

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")


def test_penalty_figure_with_and_without_the_mean_gap_column(tmp_path):
    fake_group(tmp_path / "runs", "Hopper-v4", "ppo_ms", [1.0, 2.0])
    fake_group(tmp_path / "runs", "Ant-v4", "ppo_ms", [1.0, 2.0], penalty_mean_gap=False)
    runs, _ = load_runs(str(tmp_path / "runs"))
    hopper = [r for r in runs if r["env_id"] == "Hopper-v4"]
    assert mean_band(hopper, "penalty_mean_gap")[1][0] == pytest.approx(0.05)
    assert mean_band([r for r in runs if r["env_id"] == "Ant-v4"], "penalty_mean_gap") is None
    (tmp_path / "out").mkdir()
    draw_figures(runs, str(tmp_path / "out"))
    assert (tmp_path / "out" / "penalty.png").stat().st_size > 0


def test_fig_3_fig_7_and_the_early_stopped_violins_are_drawn(tmp_path):
    factor_study(
        tmp_path / "tune",
        {0.2: 10.0, 0.5: 30.0, 0.8: 30.0, 0.9: 20.0},
        {0.2: 50.0, 0.5: 40.0, 0.8: -10.0, 0.9: 0.0},
    )
    (tmp_path / "tune_out").mkdir()
    draw_figures(load_runs(str(tmp_path / "tune"))[0], str(tmp_path / "tune_out"))
    greedy, standard = tmp_path / "greedy", tmp_path / "standard"
    fake_group(greedy, "Hopper-v4", "ppo", [100.0, 200.0], preset="greedy", total_timesteps=1500000)
    fake_group(greedy, "Hopper-v4", "ppo_ms", [150.0, 250.0], preset="greedy", total_timesteps=1500000)
    for run_dir in greedy.iterdir():
        write_early_stopped_test(run_dir, [300.0, 310.0])
    fake_group(standard, "Hopper-v4", "ppo", [100.0, 150.0], total_timesteps=1000000, code_sha256="0ther")
    (tmp_path / "greedy_out").mkdir()
    draw_figures(
        load_runs(str(greedy))[0],
        str(tmp_path / "greedy_out"),
        baseline=load_runs(str(standard))[0],
    )
    assert (tmp_path / "tune_out" / "sweep.png").stat().st_size > 20000
    assert not (tmp_path / "tune_out" / "violins_best.png").exists()
    for name in ("greedy_vs_standard.png", "violins_best.png", "curves.png"):
        assert (tmp_path / "greedy_out" / name).stat().st_size > 10000
    assert not (tmp_path / "greedy_out" / "sweep.png").exists()
    assert budget_label(load_runs(str(standard))[0], "PPO") == "PPO, 1M steps, ppo_ms.py 0ther"


def test_a_learned_std_study_gets_its_std_curves_its_own_profiles_and_no_schedule_steps(tmp_path):
    """A learned std changes every iteration: no "std steps down" line for it (Table 1's runs keep theirs).
    A study of learned-std runs only gets the profiles and the clean-against-noisy figure of those runs,
    std.png (the learned std over training) and, with a baseline, learned_vs_standard.png."""
    rows = [{"global_step": str(1000 * k), "std": str(1.0 - 0.1 * k)} for k in (1, 2, 3)]
    assert std_steps([{"std_preset": "standard", "progress": rows}]) == [1000, 2000]
    assert std_steps([{"std_preset": "learned", "progress": rows}]) == []
    learned, standard = tmp_path / "learned", tmp_path / "standard"
    for env in ("Hopper-v4", "Ant-v4"):
        for method, finals in (("ppo", [100.0, 200.0, 150.0]), ("ppo_ms", [150.0, 250.0, 160.0])):
            fake_group(learned, env, method, finals, preset="learned", total_timesteps=3000)
        fake_group(standard, env, "ppo", [100.0, 150.0], total_timesteps=3000)
    for run_dir in learned.iterdir():
        write_early_stopped_test(run_dir, [300.0, 310.0], stem="eval_clean", noise="none")
    for out, baseline in (("alone", ()), ("beside", load_runs(str(standard))[0])):
        (tmp_path / out).mkdir()
        draw_figures(load_runs(str(learned))[0], str(tmp_path / out), baseline=baseline)
        for name in ("profile.png", "clean_vs_noisy.png", "std.png", "curves.png"):
            assert (tmp_path / out / name).stat().st_size > 10000, (out, name)
    assert (tmp_path / "beside" / "learned_vs_standard.png").stat().st_size > 10000
    assert not (tmp_path / "alone" / "learned_vs_standard.png").exists()
    assert not list(tmp_path.glob("*/greedy_vs_standard.png"))


def test_more_than_four_envs_wrap_onto_further_rows_of_panels():
    """Seven envs, two panels each: two blocks of four columns, each env's two panels one above the other,
    the last block's empty column hidden; four envs or fewer stay on one row per panel."""
    envs = [f"Env{k}-v0" for k in range(7)]
    fig, by_row, width = env_axes(envs, 2, 4.5, 3.8)
    assert (len(by_row), [len(row) for row in by_row], width) == (2, [7, 7], 18.0)
    assert [ax.get_subplotspec().get_topmost_subplotspec().rowspan.start for ax in by_row[1]] == [1] * 4 + [
        3
    ] * 3
    assert sum(ax.get_visible() for ax in fig.axes) == 14 and len(fig.axes) == 16
    fig, by_row, width = env_axes(envs[:3], 1, 4.2, 4.0, min_width=0.0)
    assert (len(fig.axes), width) == (3, 4.2 * 3)
