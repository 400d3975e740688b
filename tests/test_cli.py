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


def test_atomic_writes_replace_whole_files_with_normal_modes(tmp_path):
    import json
    import os

    from slapjax import files

    path = tmp_path / "sub" / "a.json"
    files.atomic_write_json(path, {"x": 1})
    files.atomic_write_json(path, {"x": 2}, indent=1)
    assert json.loads(path.read_text()) == {"x": 2}
    assert path.read_text() == json.dumps({"x": 2}, indent=1)
    umask = os.umask(0)
    os.umask(umask)
    assert (path.stat().st_mode & 0o777) == 0o666 & ~umask
    assert os.listdir(path.parent) == ["a.json"]  # no temporary left behind
