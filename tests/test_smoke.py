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
    check_navigation_table(workdir, tmp_path / "navigation")


def check_navigation_table(workdir, out):
    """`navigate --table` on the trained smoke run (its synthetic kitchens): navigation.json
    holds the four cells for each number of views, and a cell is the one-setting command's
    episodes, exactly (same seed, same episodes)."""
    from navigation_checks import check_table

    navigate = [sys.executable, "-m", "slapjax", "navigate", "--workdir", str(workdir)]
    flags = ["--episodes", "2", "--plots", "0"]
    table = navigate + flags + ["--table", "--look-around", "1,2", "--out", str(out / "table")]
    res = subprocess.run(table, cwd=REPO, capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stderr[-3000:]
    report = json.loads((out / "table" / "navigation.json").read_text())
    check_table(report, [1, 2], 2)
    assert (out / "table" / "look_around_1" / "seen_station" / "task_obstacle.png").exists()
    one = navigate + flags + ["--tasks", "seen", "--start", "free", "--look-around", "2"]
    res = subprocess.run(
        one + ["--out", str(out / "one")], cwd=REPO, capture_output=True, text=True, timeout=900
    )
    assert res.returncode == 0, res.stderr[-3000:]
    cell = json.loads(
        (out / "table" / "look_around_2" / "seen_free" / "navigation.json").read_text()
    )
    alone = json.loads((out / "one" / "navigation.json").read_text())
    assert alone["episodes"] == cell["episodes"] and alone["summary"] == cell["summary"]
    assert all(r["look_around"] == 2 for r in alone["episodes"])
