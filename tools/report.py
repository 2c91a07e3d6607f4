"""Tables and figures of the paper's study from run folders (run_all.sh writes them).

    python tools/report.py --runs runs --out runs_report [--expect-seeds 10] [--readme PAGE.md] [--no-figures]
    python tools/report.py --runs results/heldout/runs --out results/heldout --design heldout --expect-seeds 5
    python tools/report.py best-return --runs runs --env-id Hopper-v4  # of the runs with MS off
        [--preset standard --exp-name ppo --seed 1]
    python tools/report.py random-return --env-id Hopper-v4 [--episodes 100] [--seed 0]
    python tools/report.py pick-factor --runs results/factor/runs/tuning --env-id Hopper-v4 [--expect-seeds 3]
    python tools/report.py reference-returns --runs results/5m/runs  # ppo_ms.py's REFERENCE_BEST_RETURNS
    python tools/report.py filmstrip runs/<run>/videos/episode-0.mp4 --out results/filmstrip.png [--frames 6]
    python tools/report.py act-check --runs results/5m/runs  # act_check.json beside each agent.pt lacking one
    python tools/report.py summary [--readme README.md]  # the front page's table of the declared tests

One run (one seed, one agent) is the unit and gives one number per score: its final average training return,
the area under its learning curve and its noisy-test mean. Groups of 5 or more seeds get an IQM with a
stratified-bootstrap 95% CI, and probabilities of improvement get CIs (rliable, Agarwal et al. 2021); smaller
groups get the mean and every seed's value, with no IQM and no CI. PPO_MS and PPO are compared as pairs by
seed, with the declared tests (declared_tests.py; results/README.md); from Python, report(runs_dir, out_dir).
"""

# The entry only: the code is the package tools/reporting/, one room a file (its __init__.py maps them)
from reporting.cli import main as command_line
from reporting.measures import act_check  # noqa: F401  (from Python: act_check(agent, env_id))
from reporting.pages import report  # noqa: F401  (from Python: report(runs_dir, out_dir))


def main(argv=None):
    """The commands above (argv: their words; sys.argv's by default)."""
    command_line(argv, usage=__doc__)


if __name__ == "__main__":
    main()
