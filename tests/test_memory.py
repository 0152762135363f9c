"""The sizes `arbjax.run.memory` checks before anything compiles: its bytes per item cover what
the programs hold (their shapes), and a size that cannot fit is one error naming its flag."""

import jax
import numpy as np
import pytest

import arbjax
from arbjax.errors import UsageError
from arbjax.run import memory
from arbjax.run.program import Program

GIB = 2**30


def _bytes(tree) -> int:
    return sum(int(np.prod(x.shape)) * x.dtype.itemsize for x in jax.tree_util.tree_leaves(tree))


@pytest.fixture(scope="module")
def programs():
    return {name: Program(config) for name, config in arbjax.PRESETS.items()}


def test_the_replay_bytes_cover_every_presets_buffers_within_10_percent(programs):
    per_transition = {}
    for name, program in programs.items():
        config = program.config
        buffers = program.state_shape().buffer  # shapes alone: the pretraining is not traced
        per_transition[name] = _bytes(buffers) / (config.ddpg.buffer_size * config.seeds * len(config.variants))
    largest = max(per_transition.values())
    assert largest <= memory.REPLAY_BYTES_PER_TRANSITION <= 1.1 * largest, per_transition


def test_the_pretraining_bytes_cover_s_t_and_the_two_actions_it_is_fitted_to(programs):
    for name, program in programs.items():
        floor = 4 * (program.arb_env.observation_size + 2 + 2)  # float32 s_t, the head's and the actor's targets
        assert floor <= memory.PRETRAIN_BYTES_PER_STATE <= 2 * floor, (name, floor)


@pytest.fixture
def machine(monkeypatch):
    """A CPU machine of 16 GiB."""
    monkeypatch.setattr(memory, "machine_bytes", lambda: 16 * GIB)
    monkeypatch.setattr(jax, "default_backend", lambda: "cpu")


def _config(buffer_size=20_000, pretrain_episodes=16, seeds=2, updates_per_step=1):
    cpu = arbjax.PRESETS["cpu"]
    return cpu.replace(seeds=seeds, pretrain_episodes=pretrain_episodes,
                       ddpg=cpu.ddpg.replace(buffer_size=buffer_size, updates_per_step=updates_per_step))


def test_sizes_that_fit_pass(machine):
    for config in arbjax.PRESETS.values():
        memory.check_training(config)
    # The set-up: 2 copies of the buffers (3.0 GiB) + 4.8 GiB of states, of 12.8 GiB.
    memory.check_training(_config(buffer_size=1_000_000, pretrain_episodes=100_000))
    # The pretraining's states and the drawn batches are held by two programs, one after the other:
    # the training, 4 copies on a CPU (6.0 GiB) + 3.8 GiB of batches.
    memory.check_training(_config(buffer_size=1_000_000, pretrain_episodes=100_000, updates_per_step=500))


def test_a_drawn_row_is_counted_as_a_buffered_transition(programs):
    """A row of the batches the updates draw is a transition gathered from the buffer: the
    drawn bytes a row cover every preset's transition."""
    for name, program in programs.items():
        config = program.config
        per_transition = _bytes(program.state_shape().buffer) / (
            config.ddpg.buffer_size * config.seeds * len(config.variants))
        assert per_transition <= memory.DRAWN_BYTES_PER_ROW, (name, per_transition)


@pytest.mark.parametrize("kwargs, words", [
    ({"pretrain_episodes": 1_000_000},
     "--pretrain-episodes=1000000: the pretraining's states (1000000 rollouts x 80 steps x 4 agents x ~160 B) "
     "need about 47.7 GiB (with 0.1 GiB for --buffer-size), more than 80% of this machine's 16.0 GiB allows"),
    ({"buffer_size": 10**8},
     "--buffer-size=100000000: the replay buffers (100000000 transitions x 4 agents x ~400 B, 4 copies) need about "
     "596.0 GiB (with 0.0 GiB for --updates-per-step), more than 80% of this machine's 16.0 GiB allows"),
    # Neither alone is too much, the two together are: the larger is named, with the other's share,
    # and each program with the copies of the buffers it holds (the set-up 2, a training chunk on a CPU 4).
    ({"buffer_size": 1_500_000, "updates_per_step": 600},
     "--buffer-size=1500000: the replay buffers (1500000 transitions x 4 agents x ~400 B, 4 copies) need about "
     "8.9 GiB (with 4.6 GiB for --updates-per-step), more than 80% of this machine's 16.0 GiB allows"),
    ({"buffer_size": 1_000_000, "pretrain_episodes": 220_000},
     "--pretrain-episodes=220000: the pretraining's states (220000 rollouts x 80 steps x 4 agents x ~160 B) need "
     "about 10.5 GiB (with 3.0 GiB for --buffer-size), more than 80% of this machine's 16.0 GiB allows"),
    ({"updates_per_step": 10**5},
     "--updates-per-step=100000: an episode's drawn batches (80 steps x 100000 updates x 64 rows x 4 agents x "
     "~400 B) need about 762.9 GiB (with 0.1 GiB for --buffer-size), more than 80% of this machine's 16.0 GiB "
     "allows"),
    ({"pretrain_episodes": 30_000_000},
     "--pretrain-episodes=30000000: x 80 steps is 2400000000 states, must be < 2**31 (the pretraining's int32 "
     "indices)"),
    ({"buffer_size": 2**31}, f"--buffer-size={2**31}: must be < 2**31 (the buffer's int32 indices)"),
])
def test_a_size_that_cannot_fit_is_named(machine, kwargs, words):
    with pytest.raises(UsageError) as err:
        memory.check_training(_config(**kwargs))
    assert str(err.value) == words


class _Accelerator:
    def __init__(self, stats):
        self.stats = stats

    def memory_stats(self):
        return self.stats


def test_on_an_accelerator_its_own_memory_counts(monkeypatch):
    """On a GPU the arrays live in its memory: the allocator's limit of the smallest device,
    times the devices the agents are spread over. This machine's memory holds what a checkpoint
    reads back of the buffers."""
    host = {"bytes": 2 * GIB}
    monkeypatch.setattr(memory, "machine_bytes", lambda: host["bytes"])
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    monkeypatch.setattr(jax, "local_devices", lambda: [_Accelerator({"bytes_limit": 60 * GIB}),
                                                       _Accelerator({"bytes_limit": 40 * GIB})])
    monkeypatch.setattr(jax, "device_count", lambda: 2)
    memory.check_training(_config(pretrain_episodes=100_000))  # 4.8 GiB of states: the machine's 2 GiB do not count
    host["bytes"] = 1024 * GIB
    with pytest.raises(UsageError) as err:  # 3 copies on the devices, 89.4 GiB, past 0.8 x 2 x 40
        memory.check_training(_config(buffer_size=20_000_000))
    assert str(err.value).endswith("(20000000 transitions x 4 agents x ~400 B, 3 copies) need about 89.4 GiB (with "
                                   "0.0 GiB for --updates-per-step), more than 80% of the 2 gpu device(s)' 80.0 GiB "
                                   "allows"), err.value
    memory.check_training(_config(buffer_size=20_000_000), devices=4)  # spread over 4 of them: 160 GiB
    host["bytes"] = 16 * GIB
    with pytest.raises(UsageError) as err:  # the devices hold 22.4 GiB; a checkpoint brings as much here
        memory.check_training(_config(buffer_size=5_000_000))
    assert str(err.value) == ("--buffer-size=5000000: a checkpoint's copies of the replay buffers need about 22.4 GiB "
                              "(5000000 transitions x 4 agents x ~400 B, 3 copies), more than 80% of this machine's "
                              "16.0 GiB allows"), err.value
    with pytest.raises(UsageError, match="^--pretrain-episodes=30000000: "):  # the int32 bounds hold everywhere
        memory.check_training(_config(pretrain_episodes=30_000_000))
    # A backend that keeps no count: the devices are not checked, this machine still is.
    monkeypatch.setattr(jax, "local_devices", lambda: [_Accelerator(None)])
    host["bytes"] = 1024 * GIB
    memory.check_training(_config(buffer_size=50_000_000))
    host["bytes"] = 16 * GIB
    with pytest.raises(UsageError, match="^--buffer-size=50000000: a checkpoint's copies"):
        memory.check_training(_config(buffer_size=50_000_000))
