"""The atomic writers: whole files or none, modes like open() gives, no leftovers."""

from __future__ import annotations

import os

import pytest

from slapjax import files


def _umask() -> int:
    umask = os.umask(0)
    os.umask(umask)
    return umask


def test_text_is_written_whole_with_open_modes(tmp_path):
    path = tmp_path / "sub" / "report.md"
    files.atomic_write_text(path, "hello\n")
    assert path.read_text() == "hello\n"
    assert path.stat().st_mode & 0o777 == 0o666 & ~_umask()
    assert sorted(os.listdir(path.parent)) == ["report.md"]


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    path = tmp_path / "report.json"
    files.atomic_write_json(path, {"a": 1})
    with pytest.raises(TypeError):
        files.atomic_write_json(path, {"a": object()})
    assert path.read_text() == '{\n  "a": 1\n}'
    assert os.listdir(tmp_path) == ["report.json"]


def test_figures_are_saved_atomically_and_closed(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots()
    ax.plot([0, 1], [1, 0])
    files.atomic_save_figure(fig, tmp_path / "plot.png", dpi=50)
    assert (tmp_path / "plot.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not plt.fignum_exists(fig.number)
    fig, _ = plt.subplots()
    with pytest.raises(ValueError):
        files.atomic_save_figure(fig, tmp_path / "plot.png", dpi=-1)
    assert os.listdir(tmp_path) == ["plot.png"]
