"""A tiny run folder for the teleoperation tests (shared by test_teleop and test_teleop_browser).

Training even the smallest run compiles the whole DDPG program (about 40 s on 2 cores), while
teleoperation reads only the actors. So the folder is a run at episode 0: `config.json` of a
tiny config and a checkpoint `000000` whose actors are the ones `Program.init` pretrains (the
same key, `learning.pretrain` with the run's pretraining config, for both variants as
`init` gives them), the rest of the training state zeros. It loads through the same path as
any run (`runs.latest_checkpoint`, `runs.load_checkpoint`). Built once per pytest session
(under the session's base temp folder) and reused, as are its loaded actors and compiled step.
"""

from __future__ import annotations

import json
import pathlib

import jax
import jax.numpy as jnp

import arbjax
from arbjax import train
from arbjax.run import folder as runs
from arbjax.task import learning
from arbjax.teleop import server

CONFIG = arbjax.TrainConfig(seeds=1, chunk=2, pretrain_episodes=8, pretrain_steps=600, ddpg=arbjax.TrainConfig().ddpg.replace(
    num_episodes=2, warmup_episodes=2, actor_delay_episodes=0, batch_size=16, buffer_size=500))


def tiny_run(tmp_path_factory) -> pathlib.Path:
    run = tmp_path_factory.getbasetemp() / "teleop_tiny_run"
    if runs.latest_checkpoint(run) is not None:
        return run
    config = CONFIG.validate()
    program = train.Program(config)
    key_pre, _ = jax.random.split(program.keys()[0])  # Program.init's split of seed 0's key
    actor, _ = jax.jit(lambda k: learning.pretrain(program.arb_env, k, config.pretrain_config()))(key_pre)
    state = jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), program.state_shape())
    programs = len(config.variants) * config.seeds
    state = state.replace(actor_params=jax.tree_util.tree_map(lambda a: jnp.stack([a] * programs), actor))
    run.mkdir(parents=True, exist_ok=True)
    (run / "config.json").write_text(json.dumps(runs.config_to_json(config), indent=2))
    runs.save_checkpoint(run, state, 0)
    return run


_LOADED: dict[pathlib.Path, tuple[server.LoadedRun, server.CompiledStep]] = {}


def loaded_run(tmp_path_factory) -> tuple[pathlib.Path, server.LoadedRun, server.CompiledStep]:
    """The tiny run, loaded by `server.load_run` and compiled (`CompiledStep`), once per session."""
    run = tiny_run(tmp_path_factory)
    if run not in _LOADED:
        loaded = server.load_run(run)
        _LOADED[run] = (loaded, server.CompiledStep(loaded))
    return (run, *_LOADED[run])
