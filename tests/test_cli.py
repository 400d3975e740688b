"""The two command-line entry points list their commands and refuse unknown ones."""

import subprocess
import sys

import pytest

from slapjax import cli


@pytest.mark.parametrize(
    "prog, commands",
    [
        ("slapjax", ["train", "eval", "sweep", "export", "predict", "navigate", "demo"]),
        ("data_pipeline", ["prepare", "synth", "build"]),
    ],
)
def test_help_lists_every_command(prog, commands):
    res = subprocess.run([sys.executable, "-m", prog, "--help"], capture_output=True, text=True)
    assert res.returncode == 0
    for name in commands:
        assert f"  {name} " in res.stdout


def test_unknown_and_unbuilt_commands(capsys):
    table = {"ok": ("slapjax.geometry", "x"), "later": ("slapjax.not_written_yet", "y")}
    assert cli.dispatch("prog", table, ["nope"]) == 2
    assert "unknown command 'nope'; choose one of: ok, later" in capsys.readouterr().err
    assert cli.dispatch("prog", table, ["later"]) == 1
    assert "`later` is not built yet" in capsys.readouterr().err
