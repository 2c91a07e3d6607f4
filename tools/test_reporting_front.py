"""Tests of tools/reporting/front.py: the front page's summary block from the committed records, and a
held-out study read with its design."""

import os

import pytest
from declared_tests import holm
from fake_studies import ROOT, existing_fake_study, heldout_study
from reporting import front
from reporting.groups import groups_of
from reporting.runs import load_runs

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")


def test_the_readme_summary_block_is_the_summary_of_the_committed_records():
    """The front page's numbers come from the records: its block is `tools/report.py summary`'s output."""
    with open(os.path.join(ROOT, "README.md")) as f:
        text = f.read()
    block = text.split("<!-- summary:begin -->\n")[1].split("<!-- summary:end -->")[0]
    assert block.splitlines() == front.summary_lines()
    assert block.count("| [") >= 9  # every study's primary tests


def test_the_front_page_reads_a_heldout_study_with_its_design(tmp_path, monkeypatch):
    """study_tests: a study marked heldout in STUDIES gets the held-out family (three rows, Holm over three,
    one scale); the default studies keep theirs."""
    d, _, _ = heldout_study(tmp_path / "heldout")
    existing_fake_study(tmp_path / "default")
    monkeypatch.setattr(
        front,
        "STUDIES",
        [
            ("old", "", "ppo_ms", "standard", "old.md", "default"),
            ("held-out", "", "ppo_ms", "standard", "heldout.md", "heldout"),
        ],
    )
    groups = {
        s: groups_of(load_runs(str(tmp_path / f))[0])
        for s, f in (("old", "default"), ("held-out", "heldout"))
    }
    rows = front.study_tests(groups)
    heldout = {s: (strata, t, p) for study, _, s, strata, t, p in rows if study == "held-out"}
    assert sorted(heldout) == ["clean_mean", "final_avg_return", "test_mean"]
    p = {s: t["p"] for s, (_, t, _) in heldout.items()}
    assert {s: h for s, (_, _, h) in heldout.items()} == pytest.approx(dict(zip(p, holm(list(p.values())))))
    assert heldout["test_mean"][0]["Swimmer-v5"] == pytest.approx(d["test_mean"]["Swimmer-v5"])
    old = [(s, t["p"], h) for study, _, s, _, t, h in rows if study == "old"]
    assert [s for s, *_ in old] == ["final_avg_return", "test_mean", "test_best_mean", "clean_mean"]
    assert old[-1][1] == old[-1][2]  # the default design: the clean test a family of its own
