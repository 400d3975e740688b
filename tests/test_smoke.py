"""`make train EXP=smoke` from nothing: tiny synthetic data is made, training learns."""

import json
import os
import subprocess
import sys

import pytest

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.mark.slow
def test_smoke_experiment_trains_from_scratch(tmp_path):
    workdir, root = tmp_path / "run", tmp_path / "data"
    cmd = [
        sys.executable,
        "-m",
        "slapjax",
        "train",
        "--exp",
        "smoke",
        "--arg",
        f"root={root}",
        "--workdir",
        str(workdir),
    ]
    res = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    # The data steps ran through the real reader and builder.
    assert (root / "egoexo" / "takes.json").exists()
    assert any((root / "prepared" / "scenes").iterdir())
    rows = [json.loads(line) for line in open(workdir / "metrics.jsonl")]
    loss = [r["loss"] for r in rows if "loss" in r]
    assert len(loss) >= 20
    # Batches differ a lot in difficulty: compare means of the first and last five logs.
    assert sum(loss[-5:]) / 5 < 0.85 * sum(loss[:5]) / 5, loss
    assert any(s.isdigit() for s in os.listdir(workdir / "checkpoints"))
    # A second call finds the finished run and its data and does not redo them.
    res = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    assert "[synthetic]" not in res.stdout
