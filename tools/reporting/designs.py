"""The study designs: what each one declares (its Holm family of primary tests, the scale of each score's d,
the scores tested apart, the page that declares it, its robustness rows and how results.md words them). A new
design is one entry of DESIGNS; `python tools/report.py --design NAME` then reports a study under it."""

from collections.abc import Callable
from typing import NamedTuple

from declared_tests import NORMALISED_BY, OWN_FAMILY, PRIMARY, pooled_tests

from .robustness import leave_one_out_rows, normalisation_checks


class Design(NamedTuple):
    family: tuple  # its Holm family of primary tests
    unit_of: dict  # {score: the score whose PPO mean divides its d}; any other score: its own
    apart: tuple  # the scores tested beside the family, each a family of its own
    page: str  # the page that declares its tests
    robustness: str  # the title of its robustness table
    robust: Callable  # its rows: robust(groups, name, preset, family, strata, tests, holm_p) -> lines
    d_scale: str  # results.md's words for what divides d ({base}: the base method's label)
    rule_end: str  # ... the end of the rule for a test to pass
    own_family: str  # ... the clean test in a family of its own, where a study has one
    about: str  # the design in --design's help
    positive_scale: bool = False  # an env whose scale is at or below 0 leaves the pool (and is named)

    def pooled_tests(self, groups, name, preset, scores):
        """The declared pooled tests of a paired variant against PPO under this design: ({score: {env: d}},
        {score: test}, {score: Holm-adjusted p})."""
        return pooled_tests(groups, name, preset, scores, self.family, self.unit_of, self.positive_scale)


# The held-out study's (results/heldout/README.md): the clean test, the final training return and the noisy
# test in one Holm family, every d divided by PPO's mean final training return minus the random return
HELDOUT = ("clean_mean", "final_avg_return", "test_mean")
DESIGNS = {
    # every study before the held-out one
    "default": Design(
        family=PRIMARY,
        unit_of=NORMALISED_BY,
        apart=("auc",) + OWN_FAMILY,
        page="results/README.md",
        robustness="Robustness of the normalisation",
        robust=normalisation_checks,
        d_scale="minus the random return on the env (d, the normalised score's difference: {base} 1, "
        "random 0)",
        rule_end=". The AUC's test is secondary, a family of its own.",
        own_family=" The clean test (the agent alone on un-noised states) is a primary test in a family of "
        "its own, its d divided by PPO's mean final training return minus the random return.",
        about="every study before the held-out one: Holm over the training return, the noisy and the "
        "early-stopped test, each d on its own score's scale",
    ),
    "heldout": Design(
        family=HELDOUT,
        unit_of=dict.fromkeys(HELDOUT, "final_avg_return"),
        apart=(),
        page="results/heldout/README.md",
        robustness="Robustness rows, no claim",
        robust=leave_one_out_rows,
        d_scale="final training return minus the random return on the env, the same scale for every "
        "score (d)",
        rule_end=", in the direction of the sign of its mean.",
        own_family="",
        about="results/heldout/README.md: the clean test, the training return and the noisy test in one Holm "
        "family, every d on the training return's scale, and its robustness rows",
    ),
}
# The learned-std study's (results/learned_std/README.md): the held-out design, and an env whose scale is at
# or below 0 (PPO no better than random there) leaves the pool, declared before the study's first run
DESIGNS["learned_std"] = DESIGNS["heldout"]._replace(
    page="results/learned_std/README.md",
    about="results/learned_std/README.md: the held-out design, and an env whose scale (PPO's mean final "
    "training return minus random) is at or below 0 leaves the pool",
    positive_scale=True,
)
