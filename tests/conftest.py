"""Test-session settings.

The tests build many small programs that are compiled again and again in one process (every
`python -m arbjax.train` run of test_train.py makes a new `Program`, whose jitted functions
share no in-memory cache with the last one's). A persistent compilation cache in a fresh
temporary folder, for this test session only, lets a repeated program load its executable
instead of compiling it: the same executable, so no result changes, in a fraction of the
time. Subprocesses a test starts do not inherit it unless they are given it.

The suite runs in two processes (pytest-xdist, `-n 2 --dist loadfile` in pyproject.toml: each
test file in one of them, so a file's fixtures are built once); both share the one cache
folder, named after the run, and the first process to start makes it.

Shared fixtures: `env` (the paper scene) and `policy` (its packaged sub-policy).
"""

import os
import shutil
import tempfile

import jax
import pytest

_RUN = os.environ.get("PYTEST_XDIST_TESTRUNUID")
if _RUN:
    _CACHE = os.path.join(tempfile.gettempdir(), f"arbjax-tests-jax-cache-{_RUN}")
    os.makedirs(_CACHE, exist_ok=True)
else:
    _CACHE = tempfile.mkdtemp(prefix="arbjax-tests-jax-cache-")
jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


@pytest.fixture(scope="module")
def env():
    """The paper scene's BaxterReach (each test module builds its own)."""
    from arbjax import env as env_lib

    return env_lib.BaxterReach()


@pytest.fixture(scope="module")
def policy(env):
    """The sub-policy shipped for `env`'s scene."""
    from arbjax import subpolicy

    return subpolicy.load(None, env.config)


def pytest_unconfigure(config):
    if not hasattr(config, "workerinput"):  # the controller (or a run without workers) cleans up
        shutil.rmtree(_CACHE, ignore_errors=True)
