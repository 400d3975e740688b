"""`make install ACCEL=...` asks pip for the right extras, with the same JAX each time."""

from __future__ import annotations

import pathlib
import re
import shutil
import subprocess
import tomllib

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.skipif(shutil.which("make") is None, reason="needs make")


def _install_commands(*args) -> subprocess.CompletedProcess:
    # -n: print, do not run; -B: as if nothing were installed yet. No network is used.
    return subprocess.run(
        ["make", "-n", "-B", "install", *args], cwd=ROOT, capture_output=True, text=True
    )


@pytest.mark.parametrize(
    "accel, extras",
    [(None, "torch,onnx,serve,dev"), ("cpu", "torch,onnx,serve,dev"),
     ("cuda", "cuda,torch,onnx,serve,dev"),
     ("tpu", "tpu,torch,onnx,serve,dev")],
)  # fmt: skip
def test_each_accelerator_installs_its_extra(accel, extras):
    done = _install_commands(*([f"ACCEL={accel}"] if accel else []))
    assert done.returncode == 0, done.stderr
    assert f"pip install --quiet -e '.[{extras}]'" in done.stdout
    assert "pip install --quiet torch==2.13.0" in done.stdout


def test_an_unknown_accelerator_is_refused_by_name():
    done = _install_commands("ACCEL=rocm")
    assert done.returncode != 0
    assert "ACCEL=rocm: choose one of cpu cuda tpu" in done.stderr


def test_the_accelerator_extras_pin_the_same_jax_as_the_cpu_build():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    base = next(d for d in project["dependencies"] if re.match(r"jax[<>=]", d))
    base_range = base[len("jax") :]
    extras = project["optional-dependencies"]
    assert extras["cuda"] == [f"jax[cuda12]{base_range}"]
    assert extras["tpu"] == [f"jax[tpu]{base_range}"]
