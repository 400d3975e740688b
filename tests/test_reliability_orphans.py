"""No orphans: `prepare --jobs` killed with SIGKILL leaves no process behind, and a rerun
removes the temporary folders a killed run left.

The takes are tests/egoexo_fixture.py's (`egoexo_copy`). To kill `prepare` while its workers
are surely busy, each take's video is a FIFO nobody writes: a worker that opens it waits
there forever, as one decoding a long video would for minutes.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from processes import descendants, running

from data_pipeline import prepare
from data_pipeline.scene import SCENES_DIR

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_killing_prepare_jobs_leaves_no_process_alive(egoexo_copy, tmp_path):
    for video in egoexo_copy.glob("takes/*/frame_aligned_videos/*.mp4"):
        video.unlink()
        os.mkfifo(video)  # the worker that opens it blocks
    argv = ["--root", str(egoexo_copy), "--out", str(tmp_path / "out"), "--jobs", "2"]
    with open(tmp_path / "stderr.txt", "w") as log:
        proc = subprocess.Popen(
            [sys.executable, "-m", "data_pipeline", "prepare", *argv],
            cwd=REPO,
            stdout=subprocess.DEVNULL,
            stderr=log,
        )
    started: set[int] = set()
    try:
        # The resource tracker, the fork server and the two workers (the server's children).
        deadline = time.time() + 120
        while time.time() < deadline and len(descendants(proc.pid)) < 4:
            assert proc.poll() is None, (tmp_path / "stderr.txt").read_text()[-2000:]
            time.sleep(0.1)
        started = descendants(proc.pid)
        assert len(started) >= 4, started
        time.sleep(0.5)  # the workers are in the take, blocked on its video
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        time.sleep(2.0)
        alive = {p: Path(f"/proc/{p}/cmdline").read_bytes()[:80] for p in started if running(p)}
        assert not alive, f"alive 2 s after kill -9 of prepare: {alive}"
    finally:
        proc.kill()
        proc.wait()
        for pid in started:  # never leave them behind, even when the test fails
            if running(pid):
                os.kill(pid, signal.SIGKILL)


def test_a_rerun_removes_the_temporary_folders_a_killed_run_left(egoexo_copy, tmp_path, capsys):
    out = tmp_path / "out"
    scenes = out / SCENES_DIR
    ours = scenes / ".fixt_k1_1.k9x2_abc.tmp"  # what mkdtemp made for a take, then kill -9
    (ours / "frames").mkdir(parents=True)
    (ours / "frames" / "000000.jpg").write_bytes(b"half a frame")
    other = scenes / ".another_take.x1y2z3.tmp"  # not a take of this run: not ours to remove
    other.mkdir()
    argv = ["--root", str(egoexo_copy), "--out", str(out), "--min-still-frames", "5"]
    assert prepare.main([*argv, "--takes", "fixt_k1_1"]) == 0
    capsys.readouterr()
    assert not ours.exists() and other.is_dir()
    assert (scenes / "fixt_k1_1" / "scene.json").is_file()
    assert sorted(p.name for p in scenes.iterdir()) == [other.name, "fixt_k1_1"]
