"""The main job's programs keep their size: a deterministic stand-in for compile time.

A GPU compile that grew from 3 to more than 9 minutes went unseen for a week because nothing
measured what XLA is given. Here the paper preset's programs are lowered on shapes alone, for
the CPU and for CUDA (no GPU needed), and their StableHLO op counts are pinned within a margin.
Pinned: `python benchmarks/compile_time.py --presets paper --sizes-only` (its table is in
benchmarks/README.md). A change that moves a count past the
margin must say why, and update the pin.
"""

import pathlib
import sys

import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "benchmarks"))
import compile_time  # noqa: E402

import arbjax

pytestmark = pytest.mark.slow  # whole training runs, planning or servers: `-m "not slow"` skips them

PINNED = {  # program: (ops for the CPU, ops for CUDA)
    # Each program resets episodes, whose IK's Newton step is in it once: one loop over both
    # halves of the iterations (-7% to -10% over one loop per half).
    "set-up": (7657, 6153),
    # The chunk's PRNG is lowered as XLA ops on a GPU, not as one kernel a draw
    # (`compilation.prng_lowering`): +16% CUDA ops (8104 with the kernel), for a chunk that runs in
    # 0.23-0.24 s where it took 0.38-0.40 s (the paper preset's, one H100, docs/performance.md).
    "training chunk": (8532, 9406),
    # The evaluation picks each actor's parameters itself and returns the trajectory figure's
    # episode (its start, sub-policy actions and scores), so that no figure or argument of the
    # evaluation runs op by op: +5% over the program without them. It rolls out both protocols,
    # each actor from its own protocol's key, and returns the sound protocol's traces alone.
    "evaluation": (6242, 5886),
}
MARGIN = 0.05


@pytest.fixture(scope="module")
def paper_program():
    from arbjax import compilation, train

    compilation.configure()
    return train.Program(arbjax.PRESETS["paper"])


@pytest.fixture(scope="module")
def lowered(paper_program):
    """{platform: {program: lowered}} of the paper preset's main job (`compile_time.sizes`' lowering)."""
    from arbjax import train

    return {platform: train.lower_main_job(paper_program, (platform,)) for platform in ("cpu", "cuda")}


@pytest.fixture(scope="module")
def sizes(lowered):
    return {name: {platform: compile_time.op_count(lowered[platform][name]) for platform in lowered}
            for name in lowered["cpu"]}


@pytest.mark.parametrize("program", sorted(PINNED))
def test_program_size_is_pinned(sizes, program):
    for platform, pinned in zip(("cpu", "cuda"), PINNED[program]):
        got = sizes[program][platform]
        assert abs(got - pinned) <= MARGIN * pinned, f"{program} for {platform}: {got} ops, pinned {pinned}"


RUN_BOUND = ("training chunk",)  # lowered with the PRNG in XLA ops (`Program.run_chunk`)


def test_the_gpu_is_given_no_more_than_the_cpu(sizes):
    # No per-platform branch of arbjax's own: what CUDA compiles is the CPU's program (its
    # PRNG as one kernel, arbjax.compilation), so the CPU-side pins cover the GPU. The training
    # chunk's PRNG is the hash's rounds as XLA ops on a GPU, where the CPU's is a loop of them.
    for program, size in sizes.items():
        if program not in RUN_BOUND:
            assert size["cuda"] <= size["cpu"], (program, size)


def test_only_the_training_chunk_draws_without_the_prng_kernel(lowered):
    """On a GPU the set-up and the evaluation (each run once) call JAX's threefry kernel, the
    training chunk (run for every step) has the rounds in XLA ops, which fuse: the kernel there
    made the paper preset's chunk 0.38-0.40 s against 0.23-0.24 s (H100, docs/performance.md)."""
    import re

    for name, program in lowered["cuda"].items():
        calls = set(re.findall(r"custom_call @(\w+)", program.as_text()))
        kernel = any("threefry" in call for call in calls)
        assert kernel == (name not in RUN_BOUND), (name, sorted(calls))


def test_op_count_counts_ops():
    import jax
    import jax.numpy as jnp

    lowered = jax.jit(lambda x: jnp.sin(x) + 1.0).lower(jnp.zeros(3))
    assert compile_time.op_count(lowered) >= 3  # sine, add, return (and the function)
    bigger = jax.jit(lambda x: jnp.cos(jnp.sin(x) + 1.0) * 2.0).lower(jnp.zeros(3))
    assert compile_time.op_count(bigger) > compile_time.op_count(lowered)


def test_the_main_job_compiles_its_chunk_without_the_prng_kernel(paper_program, monkeypatch):
    """The main job's compile path (`training.compiled_program`, through `jax.export`, in a worker
    thread) lowers the chunk with the kernel off and the set-up with it on: the setting each
    program's export and cache key see (nothing is compiled here)."""
    import jax

    from arbjax import compilation
    from arbjax.run import exported, training

    seen = {}

    def record(label, *args, **kwargs):
        seen[label] = jax.config.jax_threefry_gpu_kernel_lowering
        return lambda *a: None

    monkeypatch.setattr(exported, "compile_exported", record)
    program = paper_program
    state = training.state_shape(program)
    compilation.ahead(training.compiled_program, program, "chunk", program.run_chunk,
                      (state, program.variant_ids)).result()
    training.compiled_program(program, "set-up", program.init, (program.keys(), program.variant_ids))
    assert seen == {"chunk": False, "set-up": True}
    assert jax.config.jax_threefry_gpu_kernel_lowering  # the process's setting is left as it was


def test_the_training_chunk_donates_no_buffer(lowered):
    """A chunk's input state outlives it (a checkpoint write may still read it), so no buffer is
    donated and a chunk holds its input's replay buffers and its output's: the copies
    `arbjax.run.memory.TRAINING_BUFFER_COPIES` counts. A change that donates the state must
    count the copies anew (`benchmarks/training_memory.py`)."""
    import jax
    import jax.numpy as jnp

    from arbjax.run import memory

    def donates(text: str) -> bool:
        return "tf.aliasing_output" in text or "jax.buffer_donor" in text

    assert donates(jax.jit(lambda x: x + 1, donate_argnums=0).lower(jnp.zeros(3)).as_text())
    for platform in lowered:
        assert not donates(lowered[platform]["training chunk"].as_text()), platform
    assert memory.TRAINING_BUFFER_COPIES == 3
