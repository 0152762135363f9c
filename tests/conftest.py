"""Test-session settings.

The tests build many small programs that are compiled again and again in one process (every
`python -m arbjax.train` run of test_train.py makes a new `Program`, whose jitted functions
share no in-memory cache with the last one's). A persistent compilation cache in a fresh
temporary folder, for this test session only, lets a repeated program load its executable
instead of compiling it: the same executable, so no result changes, in a fraction of the
time. Subprocesses a test starts do not inherit it unless they are given it.

The suite runs in two processes (pytest-xdist, `-n 2 --dist loadfile` in pyproject.toml: each
test file in one of them, so a file's fixtures are built once); both share the one cache
folder, which the controller makes before it starts them (`ARBJAX_TESTS_JAX_CACHE`) and removes
when they are done. The files are handed out longest first (`FILE_SECONDS`,
`--no-loadscope-reorder`), so that the last file to start is a short one and the two processes
end together, instead of one running a long file alone.

Each process generates a program's machine code on one thread (`_ONE_PIECE`, XLA_FLAGS, which
the workers and the subprocesses they start inherit): XLA's default splits it into parts compiled
side by side, which on two cores busy with two processes only adds the threads' overhead. The
code and the bits are the same (docs/performance.md, "The test suite on 2 cores").

Shared fixtures: `env` (the paper scene) and `policy` (its packaged sub-policy).

`ARBJAX_TEST_COMPILE_LOG=FILE` appends a JSON line per XLA program each test compiles or reads
back from the cache (`"stage": "compile"`: its name, its cache key, whether it was a hit, the
seconds): where the suite's compile time goes, and which tests could share a program. It also
writes a line per outermost trace to a jaxpr and per lowering to StableHLO (`"stage": "trace"`
and `"lower"`, the function's name and the seconds; a trace or lowering inside another is the
outer one's), the Python work before a program reaches the compiler.
"""

import json
import logging
import os
import re
import shutil
import tempfile
import threading

import jax
import pytest

_CACHE_VAR = "ARBJAX_TESTS_JAX_CACHE"
_ONE_PIECE = "--xla_cpu_parallel_codegen_split_count=1"  # each program's machine code on one thread
_MADE: list[str] = []  # the folder this process made (and removes), if it made one


def pytest_configure(config):
    """The controller (or a run without workers) makes the cache folder and names it in the
    environment, which the worker processes it starts afterwards inherit; every process then
    compiles into it."""
    if not hasattr(config, "workerinput") and _CACHE_VAR not in os.environ:
        _MADE.append(tempfile.mkdtemp(prefix="arbjax-tests-jax-cache-"))
        os.environ[_CACHE_VAR] = _MADE[-1]
    flags = os.environ.get("XLA_FLAGS", "")
    if _ONE_PIECE.split("=")[0] not in flags:  # read when the backend starts, after this
        os.environ["XLA_FLAGS"] = f"{flags} {_ONE_PIECE}".strip()
    jax.config.update("jax_compilation_cache_dir", os.environ[_CACHE_VAR])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


_LOG = os.environ.get("ARBJAX_TEST_COMPILE_LOG")


class _CompileLog(logging.Handler):
    """The compiler's cache-hit and cache-miss lines (their keys), then JAX's backend-compile
    event (its seconds), written as one JSON line for the test that is running; and JAX's
    trace and lowering events, each outermost one a line (JAX marks an event's start with a
    scalar of the same name, which counts the nesting in each thread)."""

    _KEY = re.compile(r"(hit|MISS) for '([^']*)' with key '?([0-9a-zA-Z_-]+)")
    _STAGES = {"/jax/core/compile/jaxpr_trace_duration": "trace",
               "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower"}

    def __init__(self, path):
        super().__init__(logging.DEBUG)
        self.path, self.test, self.pending = path, None, []
        self.depth = threading.local()

    def emit(self, record):
        m = self._KEY.search(record.getMessage())
        if m:
            self.pending.append((m.group(1) == "hit", m.group(2), m.group(3)))

    def started(self, event, value, **kwargs):
        if event in self._STAGES:
            setattr(self.depth, self._STAGES[event], getattr(self.depth, self._STAGES[event], 0) + 1)

    def compiled(self, event, seconds, **kwargs):
        if event in self._STAGES:
            stage = self._STAGES[event]
            depth = getattr(self.depth, stage, 1) - 1
            setattr(self.depth, stage, depth)
            if depth == 0:
                self._write({"stage": stage, "module": kwargs.get("fun_name")}, seconds)
            return
        if event != "/jax/core/compile/backend_compile_duration":
            return
        hit, module, key = self.pending.pop() if self.pending else (None, kwargs.get("fun_name"), None)
        self._write({"stage": "compile", "module": module, "key": key, "hit": hit}, seconds)

    def _write(self, line, seconds):
        with open(self.path, "a") as f:
            f.write(json.dumps({"test": self.test, **line, "seconds": round(seconds, 3), "pid": os.getpid()}) + "\n")


if _LOG:
    _HANDLER = _CompileLog(_LOG)
    _logger = logging.getLogger("jax._src.compiler")
    _logger.setLevel(logging.DEBUG)
    _logger.addHandler(_HANDLER)
    jax.monitoring.register_event_duration_secs_listener(_HANDLER.compiled)
    jax.monitoring.register_scalar_listener(_HANDLER.started)

    @pytest.hookimpl(tryfirst=True)
    def pytest_runtest_setup(item):
        _HANDLER.test = item.nodeid


# Seconds each file took on 2 busy CPU cores (--dist loadfile, a cold compilation cache), for the
# order the files are handed out in: longest first; a file not named here goes last. Rough is
# enough, only the order counts.
FILE_SECONDS = {
    "test_train.py": 350, "test_authority.py": 300, "test_ddpg.py": 290, "test_arbitration.py": 200,
    "test_readme.py": 145, "test_rrt_dataset.py": 130, "test_env.py": 125, "test_task_structure.py": 120,
    "test_subpolicy.py": 115, "test_evaluate.py": 105, "test_gym_adapter.py": 90, "test_teleop.py": 85,
    "test_properties.py": 80, "test_compile_size.py": 65, "test_vonmises.py": 65, "test_diagnostics.py": 55,
    "test_users.py": 40, "test_unsteadiness.py": 80, "test_sharding.py": 35, "test_intent.py": 30, "test_teleop_browser.py": 15,
}


def pytest_collection_modifyitems(items):
    """Longest files first (`FILE_SECONDS`), each file's tests in their own order: the order in
    which `--dist loadfile` hands the files to the processes (pyproject.toml turns off its own
    reordering, by the number of tests)."""
    first = {}
    for i, item in enumerate(items):
        first.setdefault(item.path, i)
    items.sort(key=lambda item: (-FILE_SECONDS.get(item.path.name, 0), first[item.path]))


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
    while _MADE:
        shutil.rmtree(_MADE.pop(), ignore_errors=True)
        os.environ.pop(_CACHE_VAR, None)
