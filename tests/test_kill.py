"""Real SIGKILLs at chosen moments of `python -m arbjax.train` (arbjax.runs' fault points),
then `--resume`: the run ends as the uninterrupted one did, bit for bit. A file of its own, so
the two test processes run it beside test_train.py."""

import os
import signal
import subprocess
import sys

import jax
import numpy as np
import pytest
from test_train import TINY

from arbjax import runs, train

pytestmark = pytest.mark.slow  # whole training runs in fresh processes: `-m "not slow"` skips them


KILLS = ("metrics-append@2", "checkpoint-done@1")


@pytest.fixture(scope="module")
def killed_runs(tmp_path_factory):
    """TINY uninterrupted (in this process, which fills the compilation cache), and TINY in three
    fresh processes at once, each killed with SIGKILL at one of `KILLS` (arbjax.runs' fault points)."""
    root = tmp_path_factory.mktemp("kills")
    assert train.main(TINY + ["--run", str(root / "full")]) == 0
    env = dict(os.environ)
    env.update(JAX_COMPILATION_CACHE_DIR=jax.config.jax_compilation_cache_dir,
               JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0.2", JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0")
    procs = {fault: subprocess.Popen([sys.executable, "-m", "arbjax.train", *TINY, "--run", str(root / str(i))],
                                     env={**env, "ARBJAX_FAULT": fault}, stdout=subprocess.DEVNULL,
                                     stderr=subprocess.PIPE, text=True)
             for i, fault in enumerate(KILLS)}
    done = {}
    for i, (fault, proc) in enumerate(procs.items()):
        _, err = proc.communicate(timeout=600)
        done[fault] = (root / str(i), proc.returncode, err)
    return root / "full", done


def _checkpoint_leaves(run):
    import orbax.checkpoint as ocp

    path, _ = runs.latest_checkpoint(run)
    return path.name, jax.tree_util.tree_leaves(ocp.PyTreeCheckpointer().restore(path.resolve()))


@pytest.mark.parametrize("fault", KILLS)
def test_kill_9_at_any_point_resumes_to_the_same_run(killed_runs, fault):
    """A real SIGKILL mid-append of the metrics, and mid-checkpoint (orbax's files and the DONE
    marker written, the rename not done): --resume then ends with the uninterrupted run's metrics
    and final checkpoint, bit for bit."""
    full, killed = killed_runs
    run, status, err = killed[fault]
    assert status == -signal.SIGKILL, err[-2000:]
    assert train.main(TINY + ["--run", str(run), "--resume"]) == 0
    assert (run / "metrics.jsonl").read_bytes() == (full / "metrics.jsonl").read_bytes()
    (name_a, a), (name_b, b) = _checkpoint_leaves(full), _checkpoint_leaves(run)
    assert name_a == name_b == "000004" and len(a) == len(b)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
