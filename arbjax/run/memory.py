"""The memory a run's programs hold, checked before anything is compiled.

Each check turns a size that cannot fit into a `UsageError` naming the flag behind it: past
int32 indices, or past 80% of the memory the arrays live in (the training's: this machine's on
a CPU, the accelerators' allocator limit elsewhere; the evaluation's traces come back to this
machine on any device). The bytes per item are covers of what the programs hold, which the
tests pin against the programs' own shapes.
"""

from __future__ import annotations

import os
from typing import Any

import jax

from arbjax.errors import UsageError
from arbjax.run.loading import run_methods
from arbjax.task import arbitration

# Bytes of replay buffer per stored transition and agent (s_t, s_t+1, a, r, flags, the cached
# head features, the episode extras): the presets' largest (the beyond preset's 368 B) within
# 10%; tests/test_memory.py pins it against the set-up program's state shapes.
REPLAY_BYTES_PER_TRANSITION = 400
# Copies of the replay buffers held at once (`python benchmarks/training_memory.py`: the peak
# resident memory of runs whose checkpoint writes overlap their chunks, against their buffer
# size, each program read from the compilation cache). On the devices: the set-up program two (the
# buffers it fills and its output), the training three (a chunk's input and output, as no buffer
# is donated, and the state a checkpoint write still reads). A checkpoint write's own copies lie
# in this machine's memory: on an accelerator's host the state read back and its serialised form
# (2.1-2.9 copies measured, on GPUs' hosts); on a CPU, where the read-back is the devices' own
# memory, its serialised form beside the training's three (3.0-4.1 in all measured).
SETUP_BUFFER_COPIES = 2
TRAINING_BUFFER_COPIES = 3
CHECKPOINT_HOST_COPIES = 3
CPU_CHECKPOINT_COPIES = 1
# Bytes of the set-up program's working memory per pretraining state (a step of one of the
# `--pretrain-episodes` rollouts) and agent: s_t, the actions it is fitted to, the rollouts'
# stacked outputs. XLA's memory analysis of the cpu preset's set-up program grows by about
# 141 B a state (`python benchmarks/setup_memory.py`); tests/test_memory.py pins the figure above
# the bytes of s_t and its two targets.
PRETRAIN_BYTES_PER_STATE = 160
# Bytes of each row of the batches an episode's updates draw (every step's `--updates-per-step`
# batches of `--batch-size` rows, per agent): XLA's out-of-memory message for the TINY run of
# tests/tiny.py at 10**8 updates a step asked for 208 B a row; a transition's bytes cover it
# (tests/test_memory.py).
DRAWN_BYTES_PER_ROW = REPLAY_BYTES_PER_TRANSITION
# Bytes of the sound protocol's per-step trace per step and rollout (45 for the paper's task:
# positions, actions, flags, the decision-point verdict and its measures), and of its per-episode
# statistics; tests/test_evaluate.py pins them against the rollout's output shapes.
TRACE_BYTES_PER_STEP = 48
STATS_BYTES_PER_EPISODE = 32


def machine_bytes() -> int | None:
    """This machine's memory, or None where the system does not say."""
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return None


def device_bytes(devices: int | None = None) -> tuple[int | None, str]:
    """(bytes, whose) the training's arrays may take: this machine's memory on a CPU, else the
    allocator's limit of each accelerator (`memory_stats()["bytes_limit"]`, the smallest) times
    the devices the agents are spread over (`devices`, default all); None where nothing says."""
    if jax.default_backend() == "cpu":
        return machine_bytes(), "this machine's"
    try:
        limits = [d.memory_stats()["bytes_limit"] for d in jax.local_devices()]
    except (KeyError, TypeError, AttributeError, RuntimeError):  # a backend that keeps no such count
        return None, ""
    count = jax.device_count() if devices is None else devices
    return min(limits) * count, f"the {count} {jax.default_backend()} device(s)'"


def check_host(need: int, subject: str, detail: str = "", any_device: bool = False) -> None:
    """UsageError "`subject` about N GiB `detail`, more than 80% of this machine's M GiB allows" if
    `need` bytes pass 80% of this machine's memory: on a CPU, where the arrays live in it, or
    on any device (`any_device`) for what comes back to the host."""
    have = machine_bytes()
    if have is not None and (any_device or jax.default_backend() == "cpu") and need > 0.8 * have:
        raise UsageError(f"{subject} about {need / 2**30:.1f} GiB{detail}, more than 80% of this machine's "
                         f"{have / 2**30:.1f} GiB allows")


def check_training(config: Any, devices: int | None = None) -> None:
    """UsageError naming --buffer-size, --pretrain-episodes or --updates-per-step if the replay
    buffers, the pretraining's states or an episode's drawn batches cannot fit: past int32
    indices, or past the memory of the devices they live on (`device_bytes`), with what the
    same program holds beside."""
    if config.ddpg.buffer_size > 2**31 - 1:
        raise UsageError(f"--buffer-size={config.ddpg.buffer_size}: must be < 2**31 (the buffer's int32 indices)")
    steps = config.ddpg.episode_length
    states = config.pretrain_episodes * steps
    if states > 2**31 - 1:
        raise UsageError(f"--pretrain-episodes={config.pretrain_episodes}: x {steps} steps is {states} states, "
                         "must be < 2**31 (the pretraining's int32 indices)")
    agents = config.seeds * len(config.variants)
    ddpg = config.ddpg
    on_cpu = jax.default_backend() == "cpu"
    buffers = ddpg.buffer_size * agents * REPLAY_BYTES_PER_TRANSITION
    what = f"{ddpg.buffer_size} transitions x {agents} agents x ~{REPLAY_BYTES_PER_TRANSITION} B"
    parts = {  # flag: (value, bytes, what they hold)
        "--pretrain-episodes": (config.pretrain_episodes, states * agents * PRETRAIN_BYTES_PER_STATE,
                                f"the pretraining's states ({config.pretrain_episodes} rollouts x {steps} steps x "
                                f"{agents} agents x ~{PRETRAIN_BYTES_PER_STATE} B)"),
        "--updates-per-step": (ddpg.updates_per_step,
                               steps * ddpg.updates_per_step * ddpg.batch_size * agents * DRAWN_BYTES_PER_ROW,
                               f"an episode's drawn batches ({steps} steps x {ddpg.updates_per_step} updates x "
                               f"{ddpg.batch_size} rows x {agents} agents x ~{DRAWN_BYTES_PER_ROW} B)"),
    }
    # The set-up program holds the buffers and the pretraining's states, the training program
    # the buffers and the drawn batches, each with the copies of the buffers it holds: the one
    # that holds the more is what must fit.
    copies = {"--pretrain-episodes": SETUP_BUFFER_COPIES,
              "--updates-per-step": TRAINING_BUFFER_COPIES + on_cpu * CPU_CHECKPOINT_COPIES}
    other = max(copies, key=lambda f: copies[f] * buffers + parts[f][1])
    held = {"--buffer-size": (ddpg.buffer_size, copies[other] * buffers,
                              f"the replay buffers ({what}, {copies[other]} copies)"), other: parts[other]}
    (have, whose), need = device_bytes(devices), sum(size for _, size, _ in held.values())
    if have is not None and need > 0.8 * have:
        flag = max(held, key=lambda f: held[f][1])  # the larger is the one named
        (beside,) = [f for f in held if f != flag]
        value, size, text = held[flag]
        raise UsageError(f"{flag}={value}: {text} need about {size / 2**30:.1f} GiB (with {held[beside][1] / 2**30:.1f} "
                         f"GiB for {beside}), more than 80% of {whose} {have / 2**30:.1f} GiB allows")
    if not on_cpu:  # a checkpoint reads the buffers back to this machine
        check_host(CHECKPOINT_HOST_COPIES * buffers, f"--buffer-size={ddpg.buffer_size}: a checkpoint's copies of the "
                   "replay buffers need", f" ({what}, {CHECKPOINT_HOST_COPIES} copies)", any_device=True)


def check_evaluation(config: Any, episodes: int, paper_episodes: int, flag: str = "--episodes",
                     paper_flag: str | None = "--paper-episodes") -> None:
    """UsageError naming `flag` (or `paper_flag`, where the paper protocol's episodes are the
    more) if the sound protocol's traces cannot fit in this machine's memory: every user x
    method x seed x episode (at least `paper_episodes`, as the program that also rolls out the
    paper protocol gives each), each step's trace, held by the program's output and by its
    host copy."""
    rollouts = len(arbitration.EVAL_USERS) * len(run_methods(config)) * config.seeds * max(episodes, paper_episodes)
    if paper_flag is not None and paper_episodes > episodes:
        flag, episodes = paper_flag, paper_episodes
    check_rollouts(rollouts, config.ddpg.episode_length, flag, episodes)


def check_rollouts(rollouts: int, steps: int, flag: str, value: Any) -> None:
    """UsageError naming `flag=value` if `rollouts` evaluation rollouts of `steps` steps, their
    per-step traces held by the program's output and by its host copy, cannot fit in this
    machine's memory."""
    check_host(2 * rollouts * (steps * TRACE_BYTES_PER_STEP + STATS_BYTES_PER_EPISODE),
               f"{flag}={value}: the evaluation's per-step traces need", f" ({rollouts} rollouts x {steps} steps, twice)",
               any_device=True)
