"""Sub-policy checkpoints: `save` and `load` (orbax, with the config they were trained with),
and the checkpoints shipped with the package."""

from __future__ import annotations

import dataclasses
import glob
import json
import os
import pathlib
import shutil
from typing import Any

import jax
import numpy as np

from arbjax import env as env_lib
from arbjax import errors
from arbjax.subpolicy.network import SubPolicy, SubPolicyConfig, _task_fields, init_params

CHECKPOINT_VERSION = 1
WRITER = "arbjax.subpolicy"  # the name in a checkpoint folder's marker (`arbjax.errors`)
CHECKPOINT_ENTRIES = dict.fromkeys(("config.json", "params"))  # what `save` writes there (`errors.unowned`)
PACKAGED_CHECKPOINT = pathlib.Path(__file__).parents[1] / "data" / "subpolicy"
# The checkpoint shipped for each named scene (`arbjax.env.SCENES`).
PACKAGED_CHECKPOINTS = {"paper": PACKAGED_CHECKPOINT, "tall": PACKAGED_CHECKPOINT.with_name("subpolicy_tall")}


def packaged_checkpoint(env_config: env_lib.EnvConfig | None = None) -> pathlib.Path:
    """The shipped checkpoint for `env_config`'s scene (the "paper" scene's for None)."""
    if env_config is None:
        return PACKAGED_CHECKPOINT
    for name, scene in env_lib.SCENES.items():
        if _task_fields(scene) == _task_fields(env_config):
            return PACKAGED_CHECKPOINTS[name]
    raise ValueError("no sub-policy ships for this env config (only for the scenes "
                     f"{tuple(env_lib.SCENES)}): train one (python -m arbjax.subpolicy) and pass its folder")



def _config_json(policy_config: SubPolicyConfig, env_config: env_lib.EnvConfig) -> dict[str, Any]:
    return {"version": CHECKPOINT_VERSION, "subpolicy": dataclasses.asdict(policy_config),
            "env": dataclasses.asdict(env_config)}


def remove_unfinished(directory: str | pathlib.Path) -> list[pathlib.Path]:
    """Removes the folders that killed saves of `directory` left beside it (`NAME.tmp`,
    `NAME.tmp-N`, marked unfinished), except a save's still running. Returns what was removed."""
    directory = pathlib.Path(directory).resolve()
    removed = []
    for old in directory.parent.glob(glob.escape(directory.name) + ".tmp*"):
        meta = errors.marker(old) or {}
        if (old.is_dir() and not old.is_symlink() and meta.get("written_by") == WRITER and meta.get("unfinished")
                and not errors.process_alive(meta.get("pid"))):
            shutil.rmtree(old)
            removed.append(old)
    return removed


def save(policy: SubPolicy, directory: str | pathlib.Path, metrics: dict | None = None,
         overwrite: bool = False) -> pathlib.Path:
    """Writes an orbax checkpoint of the parameters plus `config.json` (impure).

    The checkpoint is written into a new folder beside `directory` (`NAME.tmp`, or the first free
    `NAME.tmp-N`) and renamed into place; with `overwrite`, an existing checkpoint folder (one
    whose marker names `WRITER`, holding only what this writes) is moved aside first and deleted
    last. Any other folder is never replaced, and the unfinished folders of a killed save are
    removed.
    """
    import orbax.checkpoint as ocp

    directory = pathlib.Path(directory).resolve()
    if directory.exists() and not overwrite:
        raise FileExistsError(f"{directory} exists; pass overwrite=True (--overwrite) to replace it")
    if os.path.lexists(directory) and not (directory.is_dir() and not directory.is_symlink()
                                           and errors.written_by(directory) == WRITER):
        raise FileExistsError(f"{directory}: not a sub-policy folder arbjax wrote (no {errors.MARKER} marker of "
                              f"{WRITER}); nothing there is replaced")
    extra = errors.unowned(directory, CHECKPOINT_ENTRIES) if directory.exists() else []
    if extra:
        raise FileExistsError(f"{directory}: holds what {WRITER} did not write there ({', '.join(extra)}); "
                              "nothing there is replaced")
    directory.parent.mkdir(parents=True, exist_ok=True)
    remove_unfinished(directory)
    tmp = errors.claim_free(directory, ".tmp")
    errors.write_atomic(tmp / errors.MARKER, json.dumps({"written_by": WRITER, "unfinished": True,
                                                         "pid": os.getpid()}))
    ocp.PyTreeCheckpointer().save(tmp / "params", jax.tree_util.tree_map(np.asarray, policy.params))
    meta = _config_json(policy.config, policy.env_config)
    meta["metrics"] = metrics or {}
    errors.write_atomic(tmp / "config.json", json.dumps(meta, indent=2))
    errors.write_atomic(tmp / errors.MARKER, json.dumps({"written_by": WRITER}))
    aside = errors.move_aside(directory, ".replaced") if directory.exists() else None
    tmp.rename(directory)
    if aside is not None:
        shutil.rmtree(aside)  # the checkpoint this call moved aside, and nothing else
    return directory


def _tuples(d: dict[str, Any]) -> dict[str, Any]:
    return {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}


_LOADED: dict[tuple, SubPolicy] = {}


def _stamp(directory: pathlib.Path) -> tuple:
    """What identifies a checkpoint folder's contents: each file's path, size and mtime."""
    try:
        return tuple(sorted((str(f.relative_to(directory)), f.stat().st_size, f.stat().st_mtime_ns)
                            for f in directory.rglob("*") if f.is_file()))
    except OSError:
        return ()


def load(directory: str | pathlib.Path | None = None, env_config: env_lib.EnvConfig | None = None) -> SubPolicy:
    """Loads a sub-policy checkpoint; default: the one shipped for `env_config`'s scene.

    A folder loaded before in this process, unchanged since (its files' sizes and times), is not
    read again: orbax's restore takes seconds, and the trainer, the evaluation and the tests
    load the same checkpoint many times.

    Raises:
      ValueError: the checkpoint is missing or damaged, of another version, or was trained for
        an environment config other than `env_config` (when given).
    """
    directory = pathlib.Path(packaged_checkpoint(env_config) if directory is None else directory)
    key = (str(directory.resolve()), _stamp(directory), env_config)
    if key not in _LOADED:
        if len(_LOADED) > 8:
            _LOADED.clear()
        _LOADED[key] = _load(directory, env_config)
    return _LOADED[key]


def _load(directory: pathlib.Path, env_config: env_lib.EnvConfig | None) -> SubPolicy:
    import orbax.checkpoint as ocp

    meta_path = directory / "config.json"
    if not meta_path.exists():
        raise ValueError(f"{directory}: no sub-policy checkpoint (config.json missing)")
    try:
        meta = errors.json_loads(meta_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError, OSError) as err:  # OSError: a folder of that name, say
        raise ValueError(f"{meta_path}: damaged config ({err})") from err
    if not isinstance(meta, dict) or not isinstance(meta.get("subpolicy"), dict) or not isinstance(meta.get("env"), dict):
        raise ValueError(f"{directory}: not a sub-policy checkpoint (its config.json has no sub-policy; "
                         "a training run's folder?)")
    if meta.get("version") != CHECKPOINT_VERSION:
        raise ValueError(f"{directory}: checkpoint version {meta.get('version')!r}, expected {CHECKPOINT_VERSION}")
    try:
        # A checkpoint written before `inputs` existed read the velocity.
        config = SubPolicyConfig(**{"inputs": "position_velocity", **_tuples(meta["subpolicy"])}).validate()
        saved_env = env_lib.config_from_dict(meta["env"]).validate()
    except (TypeError, KeyError, ValueError) as err:
        raise ValueError(f"{meta_path}: damaged config ({type(err).__name__}: {err})") from err
    if env_config is not None and _task_fields(saved_env) != _task_fields(env_config):
        diff = {k: (getattr(saved_env, k), getattr(env_config, k)) for k in dataclasses.asdict(env_config)
                if getattr(saved_env, k) != getattr(env_config, k)}
        raise ValueError(f"{directory}: trained for another environment config (saved, asked): {diff}")
    # The parameters' shapes alone (nothing of the network's init runs), as orbax's target.
    shapes = jax.eval_shape(lambda: init_params(config, jax.random.PRNGKey(0)))
    target = jax.tree_util.tree_map(lambda x: np.zeros(x.shape, x.dtype), shapes)
    # Before the read: a damaged file's other reads, still in flight when the first fails, report
    # into orbax's closed event loop, from the moment it fails.
    errors.quiet_failed_restore(directory / "params")
    try:
        params = ocp.PyTreeCheckpointer().restore((directory / "params").resolve(), item=target)
    except Exception as err:  # orbax raises many types for damaged files
        raise ValueError(f"{directory}: could not restore the parameters ({err})") from err
    shapes_ok = jax.tree_util.tree_all(jax.tree_util.tree_map(lambda a, b: np.shape(a) == np.shape(b), params, target))
    if not shapes_ok:
        raise ValueError(f"{directory}: parameter shapes do not match the config's network {config.hidden}")
    # Checked and placed on the device as the numbers they are, without an XLA program each.
    if not all(np.all(np.isfinite(x)) for x in jax.tree_util.tree_leaves(params)):
        raise ValueError(f"{directory}: parameters hold non-finite values")
    params = jax.device_put(jax.tree_util.tree_map(np.asarray, params))
    return SubPolicy(params=params, config=config, env_config=saved_env)
