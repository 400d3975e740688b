"""BENCHMARKS.md regeneration rewrites only the sections of the benchmarks it ran."""

from __future__ import annotations

from benchmarks import run_all


def test_a_rewrite_replaces_its_sections_and_keeps_the_hand_written_text():
    old = "<!-- begin gemm -->\n## old matmuls\n<!-- end gemm -->"
    kept = "<!-- begin scaling -->\n## scaling\nlosses agree\n<!-- end scaling -->"
    text = f"# Benchmarks\n\nFindings, by hand.\n\n{old}\n\nMore prose.\n\n{kept}\n"
    new = "<!-- begin gemm -->\n## new matmuls\n<!-- end gemm -->"
    added = "<!-- begin optimizer -->\n## optimizer\n<!-- end optimizer -->"
    out = run_all.update_sections(text, {"gemm": new, "optimizer": added})
    assert out == (
        f"# Benchmarks\n\nFindings, by hand.\n\n{new}\n\nMore prose.\n\n{kept}\n\n{added}\n"
    )
    assert run_all.sections_of(out) == {"gemm": new, "scaling": kept, "optimizer": added}
    assert run_all.update_sections(out, {}) == out


def test_the_registry_names_modules_with_run_markdown_and_figures():
    for name, bench in run_all.REGISTRY.items():
        module = bench.load()
        for attr in (bench.run, "markdown", "figures"):
            assert callable(getattr(module, attr, None)), (
                f"{name}: benchmarks.{bench.module}.{attr}"
            )
