"""A run's `config.json`: its `TrainConfig` as JSON, written whole, and read back from a folder of
any version of it (`migrate`), each key checked for its field's type and the configs' own
rules; `portable`: a config as its `config.json` will read back."""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import pathlib
import types
import typing
from collections.abc import Callable
from typing import Any

import numpy as np

from arbjax._validate import Fields
from arbjax.errors import UsageError, json_loads, write_atomic
from arbjax.run.program import TrainConfig

RUN_VERSION = 4
# What `migrate` fills in for a folder of an older version: version 1 had no task fields (it ran
# the "tall" scene, ending only at the true goal, with beta 250 / m read off the executed path
# and the legacy users; its sub-policy folder, if any, is kept); versions 1 and 2 no intent cost.
_V1_TASK = {"scene": "tall", "episode_end": "true_goal", "intent_beta": 250.0, "intent_evidence": "path",
            "user_set": "legacy"}
_V2_TASK = {"intent_cost": "euclidean"}
# Versions 1 to 3 hold these DDPG settings among the run's own keys (the rest are the task's
# defaults, `program.TASK_DDPG`); version 4 holds the whole DDPGConfig under "ddpg".
_V3_DDPG = {"episodes": "num_episodes", **{k: k for k in (
    "warmup_episodes", "actor_delay_episodes", "batch_size", "buffer_size", "actor_lr", "critic_lr", "gamma",
    "tau", "exploration_noise", "unroll")}}
# Settings of GPU kernels that some folders name; "off" is the only value this arbjax runs.
_KERNEL_KEYS = ("fused_update", "fused_step")


def config_to_json(config: TrainConfig) -> dict[str, Any]:
    data = dataclasses.asdict(config)
    data["ddpg"] = {f.name: getattr(config.ddpg, f.name) for f in dataclasses.fields(config.ddpg)}
    return {"version": RUN_VERSION, **data}


def config_from_json(data: Any, source: str = "config.json") -> TrainConfig:
    """The `TrainConfig` of a parsed `config.json`; UsageError naming `source` if it is not one."""
    if not isinstance(data, dict):
        raise UsageError(f"{source}: not a run config (a JSON object is expected)")
    data, ddpg, ddpg_names = migrate(data, source)
    fields = {f.name for f in dataclasses.fields(TrainConfig)} - {"ddpg"}
    unknown = sorted(set(data) - fields) + sorted(f"ddpg.{k}" for k in set(ddpg) - {
        f.name for f in dataclasses.fields(TrainConfig().ddpg)})
    if unknown:
        raise UsageError(f"{source}: unknown keys {unknown} (written by another version of arbjax?)")
    return _checked(data, ddpg, source, ddpg_names)


def migrate(data: dict[str, Any], source: str) -> tuple[dict[str, Any], dict[str, Any], dict[str, str]]:
    """A `config.json` of any version in this version's layout: (the run's keys, DDPG's keys,
    {DDPG field: the key the file names it by}); UsageError naming `source` for a version this
    arbjax cannot read."""
    data = dict(data)
    version = data.pop("version", None)
    for key in _KERNEL_KEYS:
        value = data.pop(key, "off")
        if value != "off":
            raise UsageError(f"{source}: {key}={value!r}: this run used GPU kernels that arbjax does not have; "
                             "it cannot be continued here")
    if type(version) is not int or version not in (1, 2, 3, RUN_VERSION):  # 4.0 and true are not versions
        raise UsageError(f"{source}: run folder version {version!r}, expected {RUN_VERSION}")
    if version == RUN_VERSION:  # a key this version added later is missing from older folders: its default
        ddpg = data.pop("ddpg", {})
        if not isinstance(ddpg, dict):
            raise UsageError(f"{source}: ddpg={ddpg!r} is not an object")
        return data, ddpg, {}
    data = {**(_V1_TASK if version == 1 else {}), **(_V2_TASK if version in (1, 2) else {}), **data}
    if "ddpg" in data:
        raise UsageError(f"{source}: unknown keys ['ddpg'] (written by another version of arbjax?)")
    ddpg = {new: data.pop(old) for old, new in _V3_DDPG.items() if old in data}
    return data, ddpg, {new: old for old, new in _V3_DDPG.items()}


_hints = functools.cache(typing.get_type_hints)  # a config class's field types, read once


def _checked(data: dict[str, Any], ddpg: dict[str, Any], source: str, ddpg_names: dict[str, str]) -> TrainConfig:
    """The config of a file's keys, each checked for its field's type, then by the configs' own
    validation; UsageError naming `source`, the key and its JSON value."""
    base = TrainConfig().ddpg
    check = Fields(types.SimpleNamespace(**data), "", where=source, error=UsageError)
    check.types(_hints(TrainConfig))
    # A version-3 file keeps DDPG's settings among the run's keys (`_V3_DDPG`), version 4 under "ddpg".
    ddpg_check = Fields(types.SimpleNamespace(**ddpg), "" if ddpg_names else "ddpg", where=source,
                        error=UsageError, flags=ddpg_names)
    ddpg_check.types(_hints(type(base)))
    ddpg = base.replace(**{k: tuple(v) if isinstance(v, list) else v for k, v in ddpg.items()})
    _validated(ddpg.validate, ddpg_check, source)
    config = TrainConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in data.items()}, ddpg=ddpg)
    return _validated(config.validate, check, source)


def _validated(validate: Callable[[], Any], check: Fields, source: str) -> Any:
    """`validate()`, its error naming the file's key and JSON value where it names a field of the file."""
    try:
        return validate()
    except ValueError as err:
        field = getattr(err, "field", None)
        if field is not None and hasattr(check.config, field):
            check.fail(field, err.why)
        raise UsageError(f"{source}: {err}") from None


def read_config(run_dir: pathlib.Path) -> TrainConfig:
    """The run's config; UsageError naming the file if it is missing, damaged or not a run's."""
    path = pathlib.Path(run_dir) / "config.json"
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise UsageError(f"{run_dir}: not a run folder (no config.json)") from None
    except (OSError, UnicodeDecodeError) as err:
        raise UsageError(f"{path}: cannot be read ({err})") from None
    try:
        data = json_loads(text)
    except json.JSONDecodeError as err:
        raise UsageError(f"{path}: damaged, not JSON ({err})") from None
    return config_from_json(data, str(path))


def _plain(value: Any) -> Any:
    """A config value as JSON holds it: a NumPy scalar as its Python number, a path as its string."""
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    raise TypeError(f"Object of type {type(value).__name__} is not JSON serializable")


def write_config(run_dir: pathlib.Path, config: TrainConfig) -> None:
    write_atomic(pathlib.Path(run_dir) / "config.json", json.dumps(config_to_json(config), indent=2, default=_plain))


def portable(config: TrainConfig) -> TrainConfig:
    """`config` as its `config.json` will read back, whatever folder it is read from: its lists as
    tuples (`variants=[...]` given from Python would otherwise differ from its own run at a
    resume) and a relative sub-policy path made absolute."""
    def tuples(c):
        lists = {f.name: tuple(getattr(c, f.name)) for f in dataclasses.fields(c) if isinstance(getattr(c, f.name), list)}
        return c.replace(**lists) if lists else c

    config = tuples(config)
    if dataclasses.is_dataclass(config.ddpg):
        config = config.replace(ddpg=tuples(config.ddpg))
    if config.subpolicy is not None:
        config = config.replace(subpolicy=os.path.abspath(os.fspath(config.subpolicy)))
    return config
