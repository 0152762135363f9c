"""The suite's own settings (tests/conftest.py): its two worker processes share one persistent
compilation cache, and the folder is gone when the run ends, failed or not; both generate
machine code on one thread."""

import os
import pathlib
import shutil
import subprocess
import sys

_PROBE = '''
import os
import jax


def test_names_its_cache(tmp_path_factory):
    folder = os.environ["PROBE_OUT"]
    worker = os.environ.get("PYTEST_XDIST_WORKER", "main")
    with open(os.path.join(folder, worker), "w") as f:
        f.write(jax.config.jax_compilation_cache_dir + "\\n" + os.environ.get("XLA_FLAGS", ""))


def test_second(tmp_path_factory):
    pass
'''


def test_the_workers_share_one_cache_folder_and_a_failed_run_removes_it(tmp_path):
    suite, tmp, out = tmp_path / "suite", tmp_path / "tmp", tmp_path / "out"
    for d in (suite, tmp, out):
        d.mkdir()
    shutil.copy(pathlib.Path(__file__).with_name("conftest.py"), suite / "conftest.py")
    (suite / "test_a.py").write_text(_PROBE)
    (suite / "test_b.py").write_text(_PROBE + "\n\ndef test_that_fails():\n    assert False\n")
    env = {k: v for k, v in os.environ.items() if k != "ARBJAX_TESTS_JAX_CACHE" and not k.startswith("PYTEST_")}
    env.update(TMPDIR=str(tmp), PROBE_OUT=str(out), JAX_PLATFORMS="cpu",
               XLA_FLAGS="--xla_cpu_enable_fast_math=false")
    r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-n", "2",
                        "--dist", "loadfile", "--rootdir", str(suite), str(suite)],
                       cwd=suite, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 1 and "1 failed, 4 passed" in r.stdout, r.stdout + r.stderr
    seen = {p.name: p.read_text().split("\n")[0] for p in out.iterdir()}
    assert sorted(seen) == ["gw0", "gw1"], seen
    # Both workers generate machine code on one thread, beside the flags the caller set.
    flags = {p.name: p.read_text().split("\n")[1].split() for p in out.iterdir()}
    assert all(f == ["--xla_cpu_enable_fast_math=false", "--xla_cpu_parallel_codegen_split_count=1"]
               for f in flags.values()), flags
    assert len(set(seen.values())) == 1, seen
    folder = pathlib.Path(next(iter(seen.values())))
    assert folder.parent == tmp and folder.name.startswith("arbjax-tests-jax-cache-"), folder
    assert not folder.exists(), f"the run left {folder} behind"
    assert [p.name for p in tmp.iterdir() if p.name.startswith("arbjax-tests-jax-cache-")] == []
