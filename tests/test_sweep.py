"""Sweeps: validation, sharding, skipping finished runs, and the comparison table."""

import json
import sys
import types

import pytest

from experiments.orchestrate import sweep
from slapjax import config as cfg
from slapjax import train


@pytest.fixture
def fake_sweep(monkeypatch):
    module = types.ModuleType("experiments.sweeps.fake")
    module.EXPERIMENT = "smoke"
    module.RUNS = [{"name": f"r{i}", "set": [f"optim.lr={i + 1}e-3"]} for i in range(5)]
    monkeypatch.setitem(sys.modules, "experiments.sweeps.fake", module)
    monkeypatch.setattr(sweep, "sweep_names", lambda: ["fake", "smoke_lr"])
    trained = []

    def fake_train(config, workdir, **kw):
        trained.append((workdir, config.optim.lr))
        return {"eval/unseen_dF": config.optim.lr * 100, "step": 3}

    monkeypatch.setattr(train, "train_and_evaluate", fake_train)
    import experiments.smoke

    monkeypatch.setattr(experiments.smoke, "prepare", lambda c: None)
    return module, trained


def test_shards_split_the_runs_and_finished_runs_are_skipped(fake_sweep, tmp_path):
    _, trained = fake_sweep
    sweep.run_sweep("fake", (2, 2), root=str(tmp_path))
    assert [lr for _, lr in trained] == [2e-3, 4e-3]  # runs 2 and 4 of 5
    table = sweep.run_sweep("fake", (1, 2), root=str(tmp_path))
    assert [lr for _, lr in trained] == [2e-3, 4e-3, 1e-3, 3e-3, 5e-3]
    sweep.run_sweep("fake", (1, 1), root=str(tmp_path))
    assert len(trained) == 5  # everything has a result.json now
    rows = json.loads((tmp_path / "fake" / "summary.json").read_text())
    assert [r["name"] for r in rows] == ["r0", "r1", "r2", "r3", "r4"]
    assert rows[2]["eval/unseen_dF"] == pytest.approx(0.3)
    assert "| r2 | optim.lr=3e-3 |" in table and "Not finished" not in table


def test_table_lists_unfinished_runs(fake_sweep, tmp_path):
    module, _ = fake_sweep
    (tmp_path / "r1").mkdir()
    (tmp_path / "r1" / "result.json").write_text(json.dumps({"loss": 0.5}))
    text = sweep.write_table(str(tmp_path), module.RUNS)
    assert "| r1 |" in text and "Not finished yet: r0, r2, r3, r4" in text


@pytest.mark.parametrize(
    "shard, message", [("3", "i/n"), ("0/2", "1 <= i <= n"), ("3/2", "1 <= i <= n")]
)
def test_bad_shards(shard, message):
    with pytest.raises(cfg.ConfigError, match=message):
        sweep.parse_shard(shard)


def test_unknown_sweep_and_bad_override_fail_before_training(fake_sweep, tmp_path):
    module, trained = fake_sweep
    with pytest.raises(cfg.ConfigError, match="unknown sweep 'nope'; valid: fake, smoke_lr"):
        sweep.run_sweep("nope", root=str(tmp_path))
    module.RUNS = [*module.RUNS, {"name": "bad", "set": ["optim.lrr=1"]}]
    with pytest.raises(cfg.ConfigError, match="optim has no 'lrr'"):
        sweep.run_sweep("fake", root=str(tmp_path))
    assert not trained


def test_shipped_sweeps_load():
    for name in sweep.sweep_names():
        module = sweep.load_sweep(name)
        for run in module.RUNS:
            cfg.load_experiment(module.EXPERIMENT, getattr(module, "ARG", None), run.get("set", []))
