"""A lead not taken: loading the one-seed vs_sb3 run program with
`jax.experimental.serialize_executable` instead of the persistent cache, which would skip the
lowering before the cache read (docs/performance.md, "On a GPU"). Run from the repository root:

    python docs/results/leads/serialize_executable.py save   # compile, serialize to /tmp
    python docs/results/leads/serialize_executable.py load   # in a new process: read it back, timed

Compare the load's seconds with a warm vs_sb3 row's cache read of the same program
(`python benchmarks/vs_sb3.py --skip-sb3 --skip-one-seed --seeds 1 --arbjax-nets paper
--run-form one-loop --no-append`, its "cache reads").
"""

import argparse
import pathlib
import pickle
import sys
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[3] / "benchmarks"))
import jax  # noqa: E402
import vs_sb3  # noqa: E402
from jax.experimental import serialize_executable  # noqa: E402

from arbjax import compilation, sharding, train  # noqa: E402
from arbjax.task import gym_adapter  # noqa: E402

PATH = pathlib.Path("/tmp/arbjax_vs_sb3_run.exe")


def main(mode: str) -> None:
    compilation.configure()
    paper, cpu = train.PRESETS["paper"], train.PRESETS["cpu"]
    args = argparse.Namespace(
        episodes=20, warmup_episodes=paper.ddpg.warmup_episodes, batch_size=paper.ddpg.batch_size,
        buffer_size=paper.ddpg.buffer_size, actor_lr=paper.ddpg.actor_lr, critic_lr=paper.ddpg.critic_lr,
        gamma=paper.ddpg.gamma, tau=paper.ddpg.tau, noise=paper.ddpg.exploration_noise,
        pretrain_episodes=cpu.pretrain_episodes, pretrain_steps=cpu.pretrain_steps, unroll=1)
    _, run, _, shapes_of = vs_sb3.make_arbjax(gym_adapter.default_arb_env(), args, "paper", "one-loop")
    shape = jax.eval_shape(shapes_of, jax.random.split(jax.random.PRNGKey(0), 1))
    if mode == "save":
        start = time.perf_counter()
        compiled = jax.jit(run, compiler_options=dict(sharding.LOOP_COMPILER_OPTIONS)).lower(shape).compile()
        print(f"compile {time.perf_counter() - start:.2f} s")
        PATH.write_bytes(pickle.dumps(serialize_executable.serialize(compiled)))
        return
    start = time.perf_counter()
    payload, in_tree, out_tree = pickle.loads(PATH.read_bytes())
    serialize_executable.deserialize_and_load(payload, in_tree, out_tree)
    print(f"read and deserialize_and_load {time.perf_counter() - start:.3f} s")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "load")
