"""Command-line flags for a run's options, made from `TrainConfig`'s fields (`program.option`).

Every command that takes run options (`arbjax.train`, `arbjax.diagnostics`) adds them with
`add_flags` and reads them back with `config_from_flags`: a flag's default is None, so a value
not given is the preset's (or the config's) own, and each option's default lives in one place,
its `TrainConfig` field. DDPG's flags are `program.DDPG_FLAGS`.
"""

from __future__ import annotations

import argparse
import dataclasses
from typing import Any

from arbjax.run.program import DDPG_FLAGS, PRESETS, TrainConfig

# The options of the task alone (no training, `program.option`'s `task`): what
# `arbjax.diagnostics` takes without a run.
TASK_OPTIONS = tuple(f.name for f in dataclasses.fields(TrainConfig) if f.metadata.get("task"))
# Fields that are not flags: the preset is `--preset`, DDPG's fields have flags of their own.
_NOT_FLAGS = ("preset", "ddpg")


class DefaultsHelp(argparse.ArgumentDefaultsHelpFormatter):
    """Help that shows a flag's default, except None (an option's value is then the preset's)."""

    def _get_help_string(self, action):
        return action.help if action.default is None else super()._get_help_string(action)


def flag_of(field: str) -> str:
    return "--" + field.replace("_", "-")


def _flag_type(field: dataclasses.Field) -> Any:
    if field.metadata.get("names") is not None:
        return lambda text: tuple(x for x in text.split(",") if x)
    return str if field.default is None else type(field.default)


def _shown(value: Any) -> str:
    return ",".join(value) if isinstance(value, tuple) else str(value)


def add_flags(parser: argparse.ArgumentParser, fields: tuple[str, ...] | None = None, ddpg: bool = True) -> None:
    """Adds a flag for each of `fields` (default: every option) and, with `ddpg`, DDPG's."""
    chosen = [f for f in dataclasses.fields(TrainConfig) if f.name not in _NOT_FLAGS
              and (fields is None or f.name in fields)]
    for f in chosen:
        values = [f"{name} {_shown(getattr(config, f.name))}" for name, config in PRESETS.items()]
        choices = f.metadata.get("choices") or f.metadata.get("names")
        extra = f"; choose from {', '.join(choices)}" if choices is not None else ""
        parser.add_argument(flag_of(f.name), type=_flag_type(f), default=None,
                            help=f"{f.metadata['help']}{extra} (preset value: {', '.join(values)})")
    parser.set_defaults(run_options=tuple(f.name for f in chosen), ddpg_options=ddpg)
    if ddpg:
        for name, flag in DDPG_FLAGS.items():
            values = [f"{p} {getattr(config.ddpg, name)}" for p, config in PRESETS.items()]
            parser.add_argument(flag, dest="ddpg." + name, metavar=flag[2:].upper().replace("-", "_"),
                                type=type(getattr(TrainConfig().ddpg, name)), default=None,
                                help=f"DDPG (preset value: {', '.join(values)})")


def config_from_flags(args: argparse.Namespace, base: TrainConfig) -> TrainConfig:
    """`base` with every option the flags gave (the ones `add_flags` added)."""
    changes = {name: getattr(args, name) for name in args.run_options if getattr(args, name) is not None}
    ddpg_changes = {name: getattr(args, "ddpg." + name) for name in DDPG_FLAGS
                    if args.ddpg_options and getattr(args, "ddpg." + name) is not None}
    if ddpg_changes:
        changes["ddpg"] = base.ddpg.replace(**ddpg_changes)
    return base.replace(**changes)
