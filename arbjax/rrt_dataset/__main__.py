"""`python -m arbjax.rrt_dataset --num-trajectories 24000 --out DIR`: writes the dataset.

Impure shell: a tqdm bar over the jitted batches, then an atomic write of
`DIR/rrt_dataset.npz` (arrays + header, the file `load` reads) and `DIR/rrt_dataset.json`
(a copy of the header for reading without numpy).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys
import time

import jax
import tqdm

from arbjax import cli
from arbjax import env as env_lib
from arbjax._validate import Fields
from arbjax.errors import (
    UsageError,
    check_output_folder,
    check_overwrite,
    claim_output_folder,
    only_files,
    remove_stale_temps,
    run_cli,
)
from arbjax.rrt_dataset import dataset as dataset_lib
from arbjax.rrt_dataset import files
from arbjax.rrt_dataset.config import DatasetConfig
from arbjax.run import memory

FILE_NAME = "rrt_dataset.npz"
# An --out folder of an arbjax older than the output markers holds only these (`arbjax.errors`).
OUTPUT_FILES = only_files((FILE_NAME, "rrt_dataset.json"))
WRITER = "arbjax.rrt_dataset"  # the name in the marker of an --out folder
DEFAULT_REPLAY_NOISE = DatasetConfig().replay_noise


def default_batch_size() -> int:
    """Problems per compiled call: small on the CPU, large on an accelerator."""
    return 256 if jax.default_backend() == "cpu" else 8192


PAPER_TRAJECTORIES = 24000  # the dataset's size in the paper (Sec. IV-B)


def main(argv: list[str] | None = None) -> int:
    return run_cli(lambda: _main(argv))


# Bytes of the batch program's working memory and outputs per problem: XLA's memory analysis of
# the default config's compiled batch grows by 280 kB a problem from 4 to 68 problems (CPU).
BYTES_PER_PROBLEM = 300_000


def parser() -> argparse.ArgumentParser:
    """The command line's flags."""
    parser = cli.ArgumentParser(prog="python -m arbjax.rrt_dataset", description=__doc__)
    parser.add_argument("--num-trajectories", type=int, default=PAPER_TRAJECTORIES,
                        help=f"kept trajectories to write (default: {PAPER_TRAJECTORIES}, the paper's)")
    parser.add_argument("--out", type=pathlib.Path, required=True, help="output directory")
    parser.add_argument("--seed", type=int, default=0, help="PRNG seed of the problem stream")
    parser.add_argument("--batch-size", type=int, default=None,
                        help="problems per compiled call (default: 256 on CPU, 8192 otherwise); "
                             "the dataset does not depend on it")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace the dataset in an --out folder this command wrote")
    parser.add_argument("--scene", default=env_lib.DEFAULT_SCENE, choices=tuple(env_lib.SCENES),
                        help="the env scene the problems are drawn in (arbjax.env.SCENES)")
    parser.add_argument("--replay-noise", type=float, default=DEFAULT_REPLAY_NOISE,
                        help="DART noise of the replay, per-axis std as a multiple of max_speed (0: none)")
    parser.add_argument("--env-starts", action="store_true",
                        help="start problems in the env's own start box, not over the workspace")
    return parser


def _main(argv: list[str] | None) -> int:
    args = parser().parse_args(argv)

    path = args.out / FILE_NAME
    # Everything is checked before the generation, which takes hours at 24K trajectories.
    if path.exists() and not args.overwrite:
        raise UsageError(f"--out={args.out}: {path} exists; pass --overwrite to replace it")
    if path.exists():  # --overwrite replaces a dataset only in a folder this command marked
        check_overwrite(args.out, WRITER)
    check_output_folder(args.out, "--out", OUTPUT_FILES, WRITER)
    batch_size = default_batch_size() if args.batch_size is None else args.batch_size
    flags = Fields(args, "--", error=UsageError)
    flags.integer("num_trajectories", low=1, high=2**31 - 1)
    flags.seed("seed")
    try:
        config = DatasetConfig(batch_size=batch_size, replay_noise=args.replay_noise)
        if args.env_starts:
            config = config.replace(start_x_range=None, start_y_range=None)
        config.validate()
    except ValueError as e:  # the config's fields that are flags, named as the flags
        raise UsageError(str(e).replace("DatasetConfig.batch_size=", "--batch-size=")
                         .replace("DatasetConfig.replay_noise=", "--replay-noise=")) from None
    memory.check_host(batch_size * BYTES_PER_PROBLEM, f"--batch-size={batch_size}: a batch needs",
                      f" (~{BYTES_PER_PROBLEM // 1000} kB a problem)")
    remove_stale_temps(args.out)  # a killed run's half-written dataset, before the generation
    env = env_lib.BaxterReach(env_lib.scene_config(args.scene))
    print(f"devices: {jax.devices()}; batch size {batch_size}", flush=True)

    bar = tqdm.tqdm(total=args.num_trajectories, unit="traj", desc="rrt_dataset")

    def progress(kept: int, attempted: int, discarded: int) -> None:
        bar.update(min(kept, args.num_trajectories) - bar.n)
        bar.set_postfix(attempted=attempted, discarded=discarded)

    start = time.perf_counter()
    try:
        data = dataset_lib.generate(env, jax.random.PRNGKey(args.seed), args.num_trajectories,
                                    config, seed=args.seed, progress=progress)
    except dataset_lib.TooFewKept as e:
        bar.close()
        raise UsageError(f"{e}: nothing written; the options discard (nearly) every problem "
                         f"(--replay-noise={args.replay_noise}, --scene={args.scene})") from None
    seconds = time.perf_counter() - start
    bar.close()
    meta = data.meta
    discarded = dict(meta.discarded)
    total = sum(discarded.values())
    print(f"kept {data.num_trajectories} of {meta.attempted} problems "
          f"({data.num_trajectories / meta.attempted:.1%}); discarded {total}: "
          + ", ".join(f"{k} {v}" for k, v in discarded.items()))
    print(f"{int(data.length.sum())} samples; {seconds:.1f} s including compilation "
          f"({data.num_trajectories / seconds:.1f} kept trajectories/s)")
    claim_output_folder(args.out, WRITER, "--out", OUTPUT_FILES)
    try:
        files.save(data, path, overwrite=args.overwrite)
    except FileExistsError as e:
        raise UsageError(str(e)) from None
    head = files.read_header(path)
    side = path.with_suffix(".json")
    tmp = side.with_name(f".{side.name}.{os.getpid()}.header.tmp")
    tmp.write_text(json.dumps(head, indent=2, sort_keys=True) + "\n")
    os.replace(tmp, side)
    print(f"wrote {path} (sha256 of arrays {head['sha256'][:16]}...) and {side}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
