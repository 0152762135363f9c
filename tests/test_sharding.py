"""arbjax.sharding: padding, meshes, env-configured multi-host start, and sharded == unsharded.

The multi-device checks run in subprocesses (`XLA_FLAGS` is read when jax starts, and this
process already runs jax on 1 device). One has 4 forced host devices: 5 DDPG programs on the
probe `PointMass` are trained sharded over them, so 3 padding programs are exercised; this
process meanwhile computes the same programs on its single device and compares, and resumes the
sharded run's checkpoint here. Two more are 2 processes of 2 CPU devices each forming one
4-device mesh through `jax.distributed` (gloo collectives).

Sharded and single-device runs agree to float32 rounding, not bit for bit: XLA compiles the
partitioned program separately and its float results differ in the last bits (measured: at
most 1.2e-7 after these 4 episodes). Integer leaves (counters, buffer indices, keys) must match
exactly, and a resume on the same mesh must be exact.

Run as a script (`python tests/test_sharding.py sharded|multihost OUT_DIR`) it is one of those
subprocesses.
"""

from __future__ import annotations

import os
import pathlib
import socket
import subprocess
import sys

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from arbjax import ddpg, sharding
from arbjax.run import folder as runs

pytestmark = pytest.mark.slow  # whole training runs, planning or servers: `-m "not slow"` skips them

WORKER_DEVICES = 4
PROGRAMS = 5  # not a multiple of WORKER_DEVICES: padded to 8
FIRST, SECOND = 2, 2  # episodes before and after the checkpoint


def probe_programs():
    """The DDPG train functions on PointMass (tiny networks) and one key per program."""
    from probe_envs import PointMass

    config = ddpg.default_config().replace(
        num_episodes=FIRST + SECOND, episode_length=30, warmup_episodes=1, buffer_size=200,
        batch_size=16, actor_hidden=(16,), critic_hidden=(16,))
    fns = ddpg.make_train_fns(config, PointMass())
    base = jax.random.PRNGKey(7)
    keys = jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(PROGRAMS))
    return fns, keys


def flat(tree) -> dict[str, np.ndarray]:
    """Leaves by path, as numpy (for npz files and comparisons)."""
    return {jax.tree_util.keystr(p): np.asarray(x) for p, x in jax.tree_util.tree_leaves_with_path(tree)}


def assert_close(actual: dict[str, np.ndarray], expected: dict[str, np.ndarray], exact: bool = False) -> None:
    """Integer leaves bit-equal; float leaves within float32 rounding (or bit-equal if `exact`)."""
    assert sorted(actual) == sorted(expected)
    for name, want in expected.items():
        got = actual[name]
        assert got.shape == want.shape and got.dtype == want.dtype, name
        if exact or not np.issubdtype(want.dtype, np.floating):
            np.testing.assert_array_equal(got, want, err_msg=name)
        else:
            np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6, err_msg=name)


# ------------------------------------------------------------------ the 4-device subprocess
def worker(out_dir: pathlib.Path) -> None:
    """Trains the probe programs sharded over 4 devices, checkpoints, resumes; writes npz files."""

    assert len(jax.devices()) == WORKER_DEVICES, jax.devices()
    mesh = sharding.make_mesh()
    assert mesh.size == WORKER_DEVICES
    fns, keys = probe_programs()

    with pytest.raises(ValueError, match="pad_to_multiple"):
        sharding.shard_programs(keys, mesh)
    padded, length = sharding.pad_to_multiple(keys, mesh.size)
    placed = sharding.shard_programs(padded, mesh)
    assert length == PROGRAMS and placed.shape == (8, 2)
    assert sorted(s.data.shape for s in placed.addressable_shards) == [(2, 2)] * WORKER_DEVICES
    assert len({s.device for s in placed.addressable_shards}) == WORKER_DEVICES

    init = sharding.sharded_vmap(fns.init, mesh)
    run = sharding.sharded_vmap(fns.run_episodes, mesh, static_argnums=1)
    state = init(keys)
    state, first = run(state, FIRST)
    assert sharding.num_programs((state, first)) == PROGRAMS
    ckpt = runs.save_checkpoint(out_dir, sharding.unshard(state), FIRST)
    end, second = run(state, SECOND)

    # Resuming on the same mesh from the checkpoint is exact.
    restored = runs.load_checkpoint(ckpt, jax.eval_shape(init, keys))
    end_resumed, second_resumed = run(restored, SECOND)
    assert_close(flat((end_resumed, second_resumed)), flat((end, second)), exact=True)

    # A program count that divides the devices stays sharded, one program per device.
    for x in jax.tree.leaves(init(keys[:WORKER_DEVICES])):
        assert x.sharding.spec == jax.sharding.PartitionSpec(sharding.AXIS)
        assert x.addressable_shards[0].data.shape[0] == 1

    np.savez(out_dir / "first.npz", **flat(first))
    np.savez(out_dir / "end.npz", **flat((end, second)))


@pytest.fixture(scope="module")
def sharded_run(tmp_path_factory) -> tuple[pathlib.Path, dict[str, dict[str, np.ndarray]]]:
    """The 4-device subprocess's folder, and the same programs run on this process's single
    device while it runs ({"first": ..., "end": ...}, as its npz files)."""
    out = tmp_path_factory.mktemp("sharded")
    tests = pathlib.Path(__file__).parent
    env = {**os.environ, "XLA_FLAGS": f"--xla_force_host_platform_device_count={WORKER_DEVICES}",
           "JAX_PLATFORMS": "cpu", "PYTHONPATH": os.pathsep.join([str(tests), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.Popen([sys.executable, str(pathlib.Path(__file__)), "sharded", str(out)], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        fns, keys = probe_programs()
        run = single_device_run(fns)
        state, first = run(jax.jit(jax.vmap(fns.init))(keys), FIRST)
        end, second = run(state, SECOND)
        reference = {"first": flat(first), "end": flat((end, second))}
        stdout, stderr = proc.communicate(timeout=600)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, stdout[-3000:] + stderr[-3000:]
    return out, reference


def load_npz(path: pathlib.Path) -> dict[str, np.ndarray]:
    with np.load(path) as data:
        return dict(data)


def single_device_run(fns):
    """`train.Program`'s pre-sharding form: `jax.jit(jax.vmap(...))` on the default device."""
    return jax.jit(lambda s, n: jax.vmap(lambda one: fns.run_episodes(one, n))(s), static_argnums=1)


def test_sharded_run_equals_single_device_run(sharded_run):
    out, reference = sharded_run
    assert_close(load_npz(out / "first.npz"), reference["first"])
    assert_close(load_npz(out / "end.npz"), reference["end"])


def test_sharded_checkpoint_resumes_on_one_device(sharded_run):

    out, _ = sharded_run
    fns, keys = probe_programs()
    ckpt, episodes = runs.latest_checkpoint(out)
    assert episodes == FIRST
    restored = runs.load_checkpoint(ckpt, jax.eval_shape(jax.vmap(fns.init), keys))
    run = single_device_run(fns)
    end, second = run(restored, SECOND)
    assert_close(load_npz(out / "end.npz"), flat((end, second)))


# ------------------------------------------------------------------ two processes, one mesh
def two_step(key: jax.Array, scale: jax.Array, size: int) -> dict[str, jax.Array]:
    """A small per-program function: a draw from the program's key and a counter."""
    return {"draw": scale * jax.random.normal(key, (size,)), "scale": scale + 1.0}


def multihost_worker(out_dir: pathlib.Path) -> None:
    """One of 2 processes (2 CPU devices each) sharing a 4-device mesh; process 0 writes."""
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    assert sharding.initialize_distributed_from_env()
    assert jax.process_count() == 2 and len(jax.devices()) == 4 and len(jax.local_devices()) == 2
    mesh = sharding.make_mesh()
    f = sharding.sharded_vmap(two_step, mesh, static_argnums=2)
    keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(3), i))(jnp.arange(PROGRAMS))
    out = f(keys, jnp.arange(PROGRAMS, dtype=jnp.float32), 3)
    assert not jax.tree.leaves(out)[0].is_fully_addressable  # a global array over both processes
    out = sharding.unshard(f(keys, out["scale"], 3))  # the carried output goes back in
    if sharding.is_primary():
        np.savez(out_dir / "multihost.npz", **flat(out))
    sharding.barrier("written")
    assert (out_dir / "multihost.npz").exists()


def test_two_processes_share_one_mesh(tmp_path):
    with socket.socket() as s:
        s.bind(("localhost", 0))
        port = s.getsockname()[1]
    tests = pathlib.Path(__file__).parent
    procs = []
    for rank in range(2):
        env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=2", "JAX_PLATFORMS": "cpu",
               "ARBJAX_COORDINATOR": f"localhost:{port}", "ARBJAX_NUM_PROCESSES": "2",
               "ARBJAX_PROCESS_ID": str(rank)}
        procs.append(subprocess.Popen([sys.executable, str(pathlib.Path(__file__)), "multihost", str(tmp_path)],
                                      env=env, cwd=tests, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                      text=True))
    logs = [p.communicate(timeout=300)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], "\n".join(log[-2000:] for log in logs)
    keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(3), i))(jnp.arange(PROGRAMS))
    # scale_i = i after the first call, i + 1 after the second.
    expected = jax.vmap(two_step, in_axes=(0, 0, None))(keys, jnp.arange(PROGRAMS, dtype=jnp.float32) + 1, 3)
    assert_close(load_npz(tmp_path / "multihost.npz"), flat(expected))


# ------------------------------------------------------------------ one device, this process
def test_pad_to_multiple_repeats_the_last_program():
    tree = {"a": jnp.arange(5), "b": np.arange(10.0).reshape(5, 2)}
    padded, length = sharding.pad_to_multiple(tree, 4)
    assert length == 5
    # 5 -> 8: three copies of row 4.
    np.testing.assert_array_equal(padded["a"], [0, 1, 2, 3, 4, 4, 4, 4])
    np.testing.assert_array_equal(padded["b"][5:], [[8.0, 9.0]] * 3)
    assert isinstance(padded["b"], np.ndarray)  # numpy stays on the host
    chex.assert_trees_all_equal(sharding.unpad(padded, length), tree)
    same, length = sharding.pad_to_multiple(tree, 5)
    assert same is tree and length == 5


@pytest.mark.parametrize(  # numpy: no jax array may exist at import (see multihost_worker)
    "tree, n, message",
    [
        ({"a": np.zeros(3), "b": np.zeros(4)}, 2, "differ"),
        ({"a": np.zeros(())}, 2, "scalar"),
        ({}, 2, "no leaves"),
        ({"a": np.zeros((0, 2))}, 2, "empty"),
        ({"a": np.zeros(3)}, 0, "n=0"),
    ],
)
def test_pad_to_multiple_rejects_bad_trees(tree, n, message):
    with pytest.raises(ValueError, match=message):
        sharding.pad_to_multiple(tree, n)


def test_make_mesh_names_a_bad_device_count():
    available = len(jax.devices())
    assert sharding.make_mesh().size == available
    assert sharding.make_mesh(1).axis_names == (sharding.AXIS,)
    for bad in (0, available + 1, 1.5, True):
        with pytest.raises(ValueError, match=f"num_devices={bad!r}"):
            sharding.make_mesh(bad)


def test_sharded_vmap_on_one_device_equals_jit_and_vmap_combined():
    @chex.assert_max_traces(n=1)
    def fn(x, scale, power):
        return {"y": scale * x**power, "total": jnp.sum(x)}

    mesh = sharding.make_mesh(1)
    f = sharding.sharded_vmap(fn, mesh, static_argnums=2)
    x = jnp.arange(6.0).reshape(3, 2)
    scale = jnp.asarray([1.0, 2.0, 3.0])
    out = f(x, scale, 2)
    # Row i: scale_i * x_i^2 and sum(x_i); x = [[0, 1], [2, 3], [4, 5]].
    np.testing.assert_array_equal(out["y"], [[0.0, 1.0], [8.0, 18.0], [48.0, 75.0]])
    np.testing.assert_array_equal(out["total"], [1.0, 5.0, 9.0])
    f(x + 1, scale, 2)  # the same shapes: no retrace
    shapes = jax.eval_shape(lambda a, b: f(a, b, 2), x, scale)
    assert shapes["y"].shape == (3, 2) and shapes["total"].shape == (3,)
    chex.assert_trees_all_equal(sharding.unshard(out), jax.device_get(out))
    assert isinstance(sharding.unshard(out)["y"], np.ndarray)
    assert sharding.is_primary()
    sharding.barrier("one process: returns at once")


def test_sharded_vmap_passes_compiler_options_to_xla():
    """The training program's XLA options name a real option and value (XLA checks both at
    every compile, on the CPU too), and sharded_vmap hands its options to the compile: a
    misspelt one fails there."""
    mesh = sharding.make_mesh(1)
    x = jnp.arange(4.0).reshape(2, 2)
    f = sharding.sharded_vmap(lambda v: 2.0 * v, mesh, compiler_options=sharding.LOOP_COMPILER_OPTIONS)
    np.testing.assert_array_equal(f(x), 2.0 * x)
    bad = {"xla_gpu_command_buffer_scheduling_mode": "CONCURENT"}
    with pytest.raises(Exception, match="CONCURENT"):
        sharding.sharded_vmap(lambda v: 3.0 * v, mesh, compiler_options=bad)(x)


def test_compile_program_and_jit_add_the_compilation_options_and_the_cpu_ignores_them(monkeypatch):
    """`compilation.compile_program` adds `COMPILER_OPTIONS` to a program's own (here the
    training program's `LOOP_COMPILER_OPTIONS`), and `compilation.jit` to a jitted function's:
    XLA reads them (a wrong value fails the compile, naming it), and on the CPU the executable
    computes the same bits as one compiled without them."""
    from arbjax import compilation

    assert compilation.COMPILER_OPTIONS == {"xla_gpu_enable_triton_gemm": False}
    mesh = sharding.make_mesh(1)
    w = jax.random.normal(jax.random.PRNGKey(0), (16, 32))
    x = jax.random.normal(jax.random.PRNGKey(1), (3, 5, 16))

    def net(v):
        return jnp.tanh(jnp.tanh(v @ w) @ w.T).sum(-1)

    f = sharding.sharded_vmap(net, mesh, compiler_options=sharding.LOOP_COMPILER_OPTIONS)
    jitted, placed = f.placed((x,))
    with open(os.devnull, "w") as quiet:
        with_options = compilation.compile_program("probe", lambda: jitted.lower(*placed), out=quiet)
        without = jax.jit(jax.vmap(net)).lower(x).compile()
        np.testing.assert_array_equal(np.asarray(with_options(*placed)), np.asarray(without(x)))
        # The programs that are called rather than compiled ahead (`compilation.jit`) too.
        np.testing.assert_array_equal(np.asarray(compilation.jit(jax.vmap(net))(x)), np.asarray(without(x)))
        monkeypatch.setattr(compilation, "COMPILER_OPTIONS", {"xla_gpu_enable_triton_gemm": "sometimes"})
        with pytest.raises(Exception, match="sometimes"):
            compilation.compile_program("probe", lambda: jitted.lower(*placed), out=quiet)
        with pytest.raises(Exception, match="sometimes"):
            compilation.jit(lambda v: 2.0 * v)(x)


def test_a_flag_of_the_users_own_wins_over_the_compilation_options(monkeypatch):
    """An option `XLA_FLAGS` names is left out of `compilation.options()`, so the user's flag
    decides it (XLA would apply the compile's option over the flag); the others stay."""
    from arbjax import compilation

    monkeypatch.setattr(compilation, "COMPILER_OPTIONS", {"xla_gpu_enable_triton_gemm": "sometimes",
                                                          "xla_gpu_autotune_level": 0})
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=1 --xla_gpu_enable_triton_gemm=true")
    assert compilation.options() == {"xla_gpu_autotune_level": 0}
    x = jnp.arange(3.0)
    np.testing.assert_array_equal(compilation.jit(lambda v: 2.0 * v)(x), 2.0 * x)  # the bad value is not passed
    monkeypatch.setenv("XLA_FLAGS", "--xla_gpu_enable_triton_gemm_any=true")  # another flag, a longer name
    assert "xla_gpu_enable_triton_gemm" in compilation.options()


def test_the_packages_programs_are_made_through_arbjax_compilation():
    """Every `jax.jit` in arbjax/'s code is one that `compile_program` compiles ahead (it adds
    the options then), one traced inside other programs (JAX takes no options there), or a small
    program of keys or IK without a matrix product; the rest use `compilation.jit`."""
    import ast

    root = pathlib.Path(sharding.__file__).parent
    allowed = {
        "compilation.py": 1,  # compilation.jit itself
        "sharding.py": 2,  # sharded_vmap: traced under eval_shape, compiled ahead by compile_program
        "run/exported.py": 2,  # the export's trace, and its call compiled by compile_program
        "run/rollouts.py": 3,  # the evaluation program (compile_exported); its two key programs
        "run/program.py": 1,  # the seeds' keys, traced under eval_shape too
        "robot/workspace.py": 1,  # the workspace check's IK grid: no matrix product
    }
    found = {}
    for path in sorted(root.rglob("*.py")):
        tree = ast.parse(path.read_text())
        n = sum(isinstance(node, ast.Attribute) and node.attr == "jit" and isinstance(node.value, ast.Name)
                and node.value.id == "jax" for node in ast.walk(tree))
        if n:
            found[path.relative_to(root).as_posix()] = n
    assert found == allowed


def test_initialize_distributed_from_env(monkeypatch):
    calls = []
    monkeypatch.setattr(jax.distributed, "initialize", lambda **kw: calls.append(kw))
    assert sharding.initialize_distributed_from_env({}) is False
    assert sharding.initialize_distributed_from_env({"ARBJAX_COORDINATOR": ""}) is False
    assert not calls
    env = {"ARBJAX_COORDINATOR": "node0:1234", "ARBJAX_NUM_PROCESSES": "2", "ARBJAX_PROCESS_ID": "1"}
    assert sharding.initialize_distributed_from_env(env) is True
    assert calls[-1] == {"coordinator_address": "node0:1234", "num_processes": 2, "process_id": 1,
                         "local_device_ids": None}
    sharding.initialize_distributed_from_env({**env, "ARBJAX_LOCAL_DEVICE_IDS": "0,1"})
    assert calls[-1]["local_device_ids"] == [0, 1]
    sharding.initialize_distributed_from_env({"ARBJAX_COORDINATOR": "auto"})
    assert calls[-1] == {}
    assert len(calls) == 3


@pytest.mark.parametrize(
    "env, message",
    [
        ({"ARBJAX_COORDINATOR": "node0:1234"}, "ARBJAX_NUM_PROCESSES, ARBJAX_PROCESS_ID not set"),
        ({"ARBJAX_PROCESS_ID": "0"}, "ARBJAX_COORDINATOR, ARBJAX_NUM_PROCESSES not set"),
        ({"ARBJAX_COORDINATOR": "node0", "ARBJAX_NUM_PROCESSES": "2", "ARBJAX_PROCESS_ID": "0"}, "host:port"),
        ({"ARBJAX_COORDINATOR": "n:1", "ARBJAX_NUM_PROCESSES": "two", "ARBJAX_PROCESS_ID": "0"}, "'two'"),
        ({"ARBJAX_COORDINATOR": "n:1", "ARBJAX_NUM_PROCESSES": "2", "ARBJAX_PROCESS_ID": "2"}, "PROCESS_ID=2"),
        ({"ARBJAX_COORDINATOR": "n:1", "ARBJAX_NUM_PROCESSES": "2", "ARBJAX_PROCESS_ID": "0",
          "ARBJAX_LOCAL_DEVICE_IDS": "0;1"}, "'0;1'"),
    ],
)
def test_initialize_distributed_names_bad_variables(env, message, monkeypatch):
    monkeypatch.setattr(jax.distributed, "initialize", lambda **kw: pytest.fail("must not be called"))
    with pytest.raises(ValueError, match=message):
        sharding.initialize_distributed_from_env(env)


if __name__ == "__main__":
    {"sharded": worker, "multihost": multihost_worker}[sys.argv[1]](pathlib.Path(sys.argv[2]))
