"""What tests/conftest.py sets up for the whole session: one compilation cache that this
process and the processes it starts write to and read from, and the groups `make test`'s
workers take."""

import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

# A program no other test and no earlier session compiled (its constant is drawn each time),
# then the same in a child.
PROGRAM = """
import sys
import jax, jax.numpy as jnp
x = jnp.arange(7.0)
hits = []
jax.monitoring.register_event_listener(
    lambda event, **kw: hits.append(1) if event == "/jax/compilation_cache/cache_hits" else None
)
c = float(sys.argv[1])
print(float(jax.jit(lambda x: (x * c).sum())(x)), len(hits))
"""


def _entries(folder) -> set[str]:
    return {name for name in os.listdir(folder) if name.endswith("-cache")}


def test_a_compile_lands_in_the_session_cache_and_a_child_reads_it():
    folder = os.environ.get("JAX_COMPILATION_CACHE_DIR")
    assert folder, "the session has no compilation cache (tests/conftest.py)"
    assert jax.config.jax_compilation_cache_dir == folder
    before = _entries(folder)
    c = float(np.random.default_rng().integers(1, 2**20))
    got = float(jax.jit(lambda x: (x * c).sum())(jnp.arange(7.0)))
    new = _entries(folder) - before
    assert new, f"no compile written to {folder}"
    # A child inherits the folder and finds the program there (the other worker may write
    # to the folder meanwhile, so the child's hit is counted, not the folder's files).
    res = subprocess.run([sys.executable, "-c", PROGRAM, str(c)], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr[-2000:]
    value, hits = res.stdout.split()[-2:]
    assert float(value) == got and int(hits) == 1, res.stdout


@pytest.fixture(scope="module")
def shared():
    return np.arange(3)


@pytest.mark.slow
def test_a_slow_test_without_module_fixtures_is_free(request):
    assert request.node.get_closest_marker("xdist_group") is None


@pytest.mark.slow
def test_a_slow_test_with_module_fixtures_is_grouped_with_them(request, shared):
    mark = request.node.get_closest_marker("xdist_group")
    assert mark.args == ("test_session.py[shared]",)


def test_any_other_test_is_grouped_with_its_file(request):
    assert request.node.get_closest_marker("xdist_group").args == ("test_session.py",)
