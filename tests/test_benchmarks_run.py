"""Every benchmark of `benchmarks.run_all.REGISTRY` runs end to end at a tiny size.

So that a broken benchmark cannot land again (`make bench` once stopped in
`benchmarks.accelerator` on a retraced step, and nothing in the suite ran it): each entry runs
its `run` with its tiny arguments, then its `figures` and its section of BENCHMARKS.md from the
result. One process each; the timings themselves are not checked (they are noise at this size),
only that every figure is a finite number and the section renders.
"""

from __future__ import annotations

import json
import math

import pytest

from benchmarks import run_all
from data_pipeline import builder, fake_scenes
from slapjax import config as config_lib
from slapjax import train
from slapjax.export import cli as export_cli


@pytest.fixture(scope="module")
def export(tmp_path_factory):
    """A one-step smoke run's export with both formats: what `serve_load` and `backends` load."""
    root = tmp_path_factory.mktemp("bench_export")
    fake_scenes.write_scenes(root / "prepared")
    builder.build(root / "prepared", root / "tfds")
    config = config_lib.load_experiment(
        "smoke", None, [f"data.dir={root / 'tfds'}", "train.epochs=1", "train.batch_size=8"]
    )
    workdir = root / "runs" / "smoke"
    train.train_and_evaluate(config, str(workdir), stop_after=1, progress=False)
    argv = ["--workdir", str(workdir), "--out", str(root / "export"), "--format", "both"]
    assert export_cli.main(argv) == 0
    return root / "export"


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(run_all.REGISTRY))
def test_every_benchmark_runs_at_a_tiny_size(name, request, tmp_path):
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
