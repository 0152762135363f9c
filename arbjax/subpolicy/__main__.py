"""`python -m arbjax.subpolicy --dataset FILE --out DIR`: train the sub-policy by imitation.

Every option, the dataset and the output folder are checked before the training, which takes
minutes to hours; the checkpoint is written as `arbjax.subpolicy.save` does (a marked folder,
renamed into place; `--overwrite` replaces only a checkpoint folder arbjax wrote).
"""

from __future__ import annotations

import argparse
import os
import pathlib

import jax

from arbjax import cli, subpolicy
from arbjax import env as env_lib
from arbjax.errors import UsageError, check_overwrite, check_writable_folder, run_cli
from arbjax.run import memory
from arbjax.subpolicy.checkpoint import CHECKPOINT_ENTRIES


def main(argv: list[str] | None = None) -> int:
    return run_cli(lambda: _main(argv))


EVAL_EPISODES = 1000  # robot-only episodes rolled out after training
MAX_EVAL_EPISODES = 100_000


def check_memory(config: subpolicy.SubPolicyConfig) -> None:
    """UsageError naming --hidden and --batch-size if the training cannot fit in this machine's
    memory (on a CPU, where the arrays live in it): float32 parameters four times over (themselves, their gradients, Adam's two
    moments), and each layer's activations for a batch, forward and backward."""
    widths = [config.num_features, *config.hidden, 2]
    params = sum((a + 1) * b for a, b in zip(widths[:-1], widths[1:]))
    need = 4 * (4 * params + 2 * config.batch_size * sum(widths))
    memory.check_host(need, f"--hidden={' '.join(map(str, config.hidden))} with --batch-size={config.batch_size}: "
                            "the training needs", f" ({params} parameters)")


def parse_args(argv: list[str] | None) -> tuple[argparse.Namespace, subpolicy.SubPolicyConfig]:
    """The options and the network's config, every one checked (UsageError naming the flag)."""
    defaults = subpolicy.default_config()
    parser = cli.ArgumentParser(prog="python -m arbjax.subpolicy",
                                description="Train the goal-conditioned sub-policy by imitation.")
    parser.add_argument("--dataset", required=True, help="dataset file from `python -m arbjax.rrt_dataset`")
    parser.add_argument("--out", required=True, help="checkpoint directory to write")
    parser.add_argument("--steps", type=int, default=defaults.steps)
    parser.add_argument("--batch-size", type=int, default=defaults.batch_size)
    parser.add_argument("--hidden", type=int, nargs="+", default=list(defaults.hidden))
    parser.add_argument("--seed", type=int, default=defaults.seed)
    parser.add_argument("--inputs", default=defaults.inputs, choices=tuple(subpolicy.NUM_FEATURES),
                        help="the network's state: position (Sec. IV-B) or position_velocity (ablation)")
    parser.add_argument("--eval-episodes", type=int, default=EVAL_EPISODES,
                        help="robot-only episodes rolled out after training (success rates in config.json)")
    parser.add_argument("--overwrite", action="store_true", help="replace a sub-policy folder arbjax wrote")
    args = parser.parse_args(argv)
    flags = {f: "--" + f.replace("_", "-") for f in ("steps", "batch_size", "hidden", "seed", "inputs")}
    config = defaults.replace(steps=args.steps, batch_size=args.batch_size, hidden=tuple(args.hidden),
                              seed=args.seed, inputs=args.inputs).validate(flags=flags, error=UsageError)
    check_memory(config)
    # Checked before the training: the rollouts after it are one vmapped batch, every episode's
    # state at once, so a count past memory would fail only then, the trained network unsaved.
    if not 1 <= args.eval_episodes <= MAX_EVAL_EPISODES:
        raise UsageError(f"--eval-episodes={args.eval_episodes}: must be an integer in [1, {MAX_EVAL_EPISODES}]")
    if not 0 <= args.seed < 2**32:
        raise UsageError(f"--seed={args.seed}: must be an integer in [0, 2**32)")
    out = pathlib.Path(args.out)
    if os.path.lexists(out) and not args.overwrite:
        raise UsageError(f"--out={out}: exists; pass --overwrite to replace it")
    check_overwrite(out, subpolicy.WRITER, own=CHECKPOINT_ENTRIES)
    check_writable_folder(out.parent, "--out")
    return args, config


def _main(argv: list[str] | None) -> int:
    from arbjax import rrt_dataset

    args, config = parse_args(argv)
    try:
        dataset = rrt_dataset.load(args.dataset)
    except (ValueError, OSError) as err:
        raise UsageError(f"--dataset={args.dataset}: {err}") from None
    env_config = dataset.meta.env_config
    subpolicy.remove_unfinished(args.out)  # a killed save's folder, before the training
    policy, metrics = subpolicy.train(dataset.samples(), env_config, config, progress=True)
    print(f"held-out imitation MSE {metrics['heldout_mse']:.4f} (normalised action), "
          f"cosine {metrics['heldout_cosine']:.3f}")
    env = env_lib.BaxterReach(env_config)
    stats = subpolicy.summarise_rollouts(subpolicy.robot_only_rollouts(
        env, policy, jax.random.PRNGKey(args.seed + 1), args.eval_episodes))
    print(f"robot-only control over {stats['episodes']} episodes: success {stats['success']:.3f}, "
          f"success without collision {stats['success_without_collision']:.3f}")
    metrics.update({f"robot_only_{k}": v for k, v in stats.items()})
    metrics["dataset"] = str(args.dataset)
    metrics["dataset_trajectories"] = dataset.num_trajectories
    try:
        out = subpolicy.save(policy, args.out, metrics, overwrite=args.overwrite)
    except FileExistsError as err:  # a folder that appeared during the training
        raise UsageError(f"--out={args.out}: {err}") from None
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
