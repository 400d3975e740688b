"""Every benchmark of `benchmarks.run_all.REGISTRY` runs end to end at a tiny size.

So that a broken benchmark cannot land again (`make bench` once stopped in
`benchmarks.accelerator` on a retraced step, and nothing in the suite ran it): each entry runs
its `run` with its tiny arguments, then its `figures` and its section of BENCHMARKS.md from the
result. One process each; the timings themselves are not checked (they are noise at this size),
only that every figure is a finite number and the section renders.

The processes a benchmark starts compile their programs themselves, as under `make bench`:
the session's compilation cache (tests/conftest.py) is taken out of their environment
(`compile_breakdown` reads XLA's compile log, which a cached program does not write).
"""

from __future__ import annotations

import json
import math

import pytest

from benchmarks import run_all


@pytest.fixture(scope="module")
def export(smoke_onnx):
    """The session's one-step smoke export with both formats (tests/conftest.py): what
    `serve_load` and `backends` load."""
    return smoke_onnx


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(run_all.REGISTRY))
def test_every_benchmark_runs_at_a_tiny_size(name, request, tmp_path, monkeypatch):
    for var in ("JAX_COMPILATION_CACHE_DIR", "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"):
        monkeypatch.delenv(var, raising=False)
    bench = run_all.REGISTRY[name]
    extra = {k: str(request.getfixturevalue(k)) for k in bench.needs}
    result, spreads, loads = run_all.measure(name, 1, tiny=True, extra=extra)
    json.dumps(result, default=str)  # a result is what a child process sends back
    assert spreads, f"{name}: no figures"
    for figure, s in spreads.items():
        assert math.isfinite(s["median"]), f"{name}: {figure} = {s['median']}"
    text = run_all.section(name, result, spreads, loads, "test")
    assert text.startswith(f"<!-- begin {name} -->") and text.endswith(f"<!-- end {name} -->")
    assert run_all.sections_of(f"# hand-written\n\n{text}\n") == {name: text}
