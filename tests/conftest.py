"""Test-session settings.

The tests build many small programs that are compiled again and again in one process (every
`python -m arbjax.train` run of test_train.py makes a new `Program`, whose jitted functions
share no in-memory cache with the last one's). A persistent compilation cache in a fresh
temporary folder, for this test session only, lets a repeated program load its executable
instead of compiling it: the same executable, so no result changes, in a fraction of the
time. Subprocesses a test starts do not inherit it.
"""

import shutil
import tempfile

import jax

_CACHE = tempfile.mkdtemp(prefix="arbjax-tests-jax-cache-")
jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


def pytest_unconfigure(config):
    del config
    shutil.rmtree(_CACHE, ignore_errors=True)
