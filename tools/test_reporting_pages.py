"""Tests of tools/reporting/pages.py: a README's block between its marker lines."""

import pytest
from fake_studies import PAIRED_FINAL, PRIMARY, fake_group, run_report

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")


def test_readme_block_is_replaced_between_the_markers_only(tmp_path):
    fake_group(tmp_path / "runs", "Hopper-v4", "ppo", [1.0, 2.0])
    fake_group(tmp_path / "runs", "Hopper-v4", "ppo_ms", [3.0, 4.0])
    before, after = "# Title\n\nSome text.\n\n<!-- results:begin -->\n", "<!-- results:end -->\n\nMore text\n"
    readme = tmp_path / "README.md"
    readme.write_text(before + "old results\n" + after)
    flags = [
        "--runs",
        str(tmp_path / "runs"),
        "--out",
        str(tmp_path / "out"),
        "--readme",
        str(readme),
        "--no-figures",
    ]
    assert run_report(*flags).returncode == 0
    text = readme.read_text()
    assert text.startswith(before) and text.endswith(after) and "old results" not in text
    block = text[len(before) : -len(after)]
    assert f"**{PRIMARY[3:]}**" in block and f"**{PAIRED_FINAL[3:]}**" in block
    assert "| Hopper-v4 | 2 | 1.5 | +2.0 (n < 5) | 2 of 2 |" in block and "Table 2" not in block
    assert "Code: ppo_ms.py sha256 c0de" in block and "Table 4" not in block and "`out/results.md`" in block
    assert run_report(*flags).returncode == 0 and readme.read_text() == text  # the same runs, the same block
    # a second study's block: only its own markers' lines change
    second = "<!-- results-5m:begin -->\nold 5m\n<!-- results-5m:end -->\n"
    readme.write_text(text + second)
    assert run_report(*flags, "--readme-block", "results-5m").returncode == 0
    both = readme.read_text()
    assert both.startswith(text) and "old 5m" not in both and both.count("Code: ppo_ms.py sha256 c0de") == 2
    readme.write_text("# Title\nno markers\n")
    refused = run_report(*flags)
    assert refused.returncode == 2 and "results:begin" in refused.stderr
    assert readme.read_text() == "# Title\nno markers\n"
