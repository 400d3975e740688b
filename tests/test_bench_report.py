"""BENCHMARKS.md regeneration keeps the sections that other benchmark commands wrote."""

from __future__ import annotations

from benchmarks import run_all


def test_sections_below_the_marker_survive_a_rewrite(tmp_path):
    path = tmp_path / "BENCHMARKS.md"
    kept = "## Serving\n\nthroughput 3.3x\n"
    path.write_text(f"# old figures\n\n{run_all.KEPT_MARKER}\n\n{kept}")
    assert run_all.kept_sections(path) == kept
    assert run_all.kept_sections(tmp_path / "missing.md") == ""
    path.write_text("# a file from before the marker\n")
    assert run_all.kept_sections(path) == ""
