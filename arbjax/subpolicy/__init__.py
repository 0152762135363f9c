"""Robot sub-policies (Sec. IV-B): one goal-conditioned network pi(s~, g) -> a^R_g by imitation.

The sub-policy state s~ of Sec. IV-B is the gripper position, `[cos phi, sin phi]` and the
obstacle position (with its radius); the network is conditioned on the goal's position.
Evaluating it for every goal of the scene with `vmap` gives the paper's "sub-policies".

`SubPolicyConfig.inputs` picks the state: `"position"` (the default, Sec. IV-B's list) or
`"position_velocity"`, which adds the gripper's velocity over the last step (the paper's
"In the training phase, we only consider the end-effector state (i.e., position and
velocity)" read literally). With the velocity the network learns mostly to continue the
motion it is given (its output follows the velocity input about one for one), so the three
goals' sub-policies barely differ and a noisy user's noise is integrated; it is kept for the
ablation in docs/results.md.

Inputs are expressed in the workspace frame (centred on the table, scaled by half its side) and
the goal and obstacle also relative to the gripper, which are functions of s~ and g; the output
is the planar gripper velocity divided by the top speed (a normalised action, |a| <= 1).

`python -m arbjax.subpolicy --dataset FILE --out DIR` trains it with optax (Adam, MSE on the
normalised actions), reports held-out imitation error with a progress bar, evaluates
robot-only control in the environment, and writes an orbax checkpoint with its config.
"""

from __future__ import annotations

import dataclasses
import glob
import json
import os
import pathlib
import shutil
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from arbjax import env as env_lib
from arbjax import errors
from arbjax._validate import Fields

CHECKPOINT_VERSION = 1
NUM_FEATURES = {"position": 11, "position_velocity": 13}  # network inputs per `SubPolicyConfig.inputs`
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


def _task_fields(env_config: env_lib.EnvConfig) -> env_lib.EnvConfig:
    """`env_config` without what does not change a sub-policy's demonstrations: the ending rule
    (`end_at_any_goal`; the dataset discards every trajectory that reaches another object,
    under either rule) and the reward of such an ending."""
    return env_config.replace(end_at_any_goal=True, reward_wrong_goal=0.0)


@dataclasses.dataclass(frozen=True)
class SubPolicyConfig:
    """Network and imitation settings (static)."""

    hidden: tuple[int, ...] = (128, 128, 128)
    learning_rate: float = 1e-3
    final_learning_rate: float = 1e-5
    steps: int = 20_000
    batch_size: int = 512
    holdout_fraction: float = 0.05
    weight_decay: float = 1e-5
    seed: int = 0
    inputs: str = "position"  # "position" (Sec. IV-B) or "position_velocity" (module docstring)

    @property
    def num_features(self) -> int:
        return NUM_FEATURES[self.inputs]

    def replace(self, **kwargs: Any) -> SubPolicyConfig:
        return dataclasses.replace(self, **kwargs)

    def validate(self) -> SubPolicyConfig:
        check = Fields(self)
        check.integers("hidden", nonempty=True)
        check.number("learning_rate", "final_learning_rate", low=0, open_low=True)
        check.integer("steps", "batch_size", low=1)
        check.number("holdout_fraction", low=0, high=0.5, open_low=True, open_high=True)
        check.choice("inputs", NUM_FEATURES)
        check.number("weight_decay", low=0)
        return self


def default_config() -> SubPolicyConfig:
    return SubPolicyConfig()


class MLP(nn.Module):
    hidden: tuple[int, ...]
    out: int = 2

    @nn.compact
    def __call__(self, x):
        for h in self.hidden:
            x = nn.gelu(nn.Dense(h)(x))
        return nn.Dense(self.out)(x)


def apply_mlp(params: Any, x: jax.Array, depth: int) -> jax.Array:
    """``MLP(hidden).apply(params, x)`` for ``depth = len(hidden)`` hidden layers, its products
    in full float32 on every platform (a GPU's default is TF32)."""
    layers = params["params"]
    for i in range(depth + 1):
        x = jnp.matmul(x, layers[f"Dense_{i}"]["kernel"], precision=jax.lax.Precision.HIGHEST) \
            + layers[f"Dense_{i}"]["bias"]
        if i < depth:
            x = nn.gelu(x)
    return x


def features(gripper_pos, gripper_vel, rot, obstacle_pos, obstacle_radius, goal_pos,
             env_config: env_lib.EnvConfig, inputs: str = "position") -> jax.Array:
    """The network input for one state and one goal: (NUM_FEATURES[inputs],) float32
    (`gripper_vel` is read only for "position_velocity")."""
    centre = jnp.asarray(env_config.workspace_center, jnp.float32)
    scale = 0.5 * env_config.workspace_size
    velocity = [gripper_vel / env_config.max_speed] if inputs == "position_velocity" else []
    return jnp.concatenate([
        (gripper_pos - centre) / scale,
        *velocity,
        rot,
        (obstacle_pos - gripper_pos) / scale,
        jnp.reshape(obstacle_radius, (1,)) / 0.05,
        (goal_pos - gripper_pos) / scale,
        (obstacle_pos - centre) / scale,
    ])


@struct.dataclass
class SubPolicy:
    """A trained sub-policy: the network's parameters and static settings."""

    params: Any
    config: SubPolicyConfig = struct.field(pytree_node=False)
    env_config: env_lib.EnvConfig = struct.field(pytree_node=False)

    def normalised(self, obs: env_lib.Observation, goal_pos: jax.Array) -> jax.Array:
        """a^R_g / max_speed for one goal position (2,), norm clipped to 1."""
        return self._normalised_at(obs, goal_pos[None])[0]

    def _normalised_at(self, obs: env_lib.Observation, goal_positions: jax.Array) -> jax.Array:
        # The K goals' inputs, then the network once on the (K, features) rows.
        x = jax.vmap(lambda g: features(obs.gripper_pos, obs.gripper_vel, obs.rot, obs.obstacle_pos,
                                        obs.obstacle_radius, g, self.env_config, self.config.inputs))(goal_positions)
        a = apply_mlp(self.params, x, len(self.config.hidden))
        norm = jnp.sqrt(jnp.sum(a * a, axis=-1, keepdims=True) + 1e-12)
        return a * jnp.minimum(1.0, 1.0 / norm)

    def __call__(self, obs: env_lib.Observation, goal_pos: jax.Array) -> jax.Array:
        """a^R_g in m/s: the planar velocity toward goal position `goal_pos` (2,)."""
        return self.env_config.max_speed * self.normalised(obs, goal_pos)

    def all_goals(self, obs: env_lib.Observation) -> jax.Array:
        """(G, 2) the sub-policy actions (m/s) for every goal of the scene."""
        return self.at(obs, obs.goal_pos)

    def at(self, obs: env_lib.Observation, goal_positions: jax.Array) -> jax.Array:
        """(K, 2) the sub-policy actions (m/s) for K goal positions (K, 2), one batched pass."""
        return self.env_config.max_speed * self._normalised_at(obs, goal_positions)


def init_params(config: SubPolicyConfig, key: jax.Array):
    return MLP(config.hidden).init(key, jnp.zeros(config.num_features, jnp.float32))


def _sample_arrays(samples: dict[str, np.ndarray], env_config: env_lib.EnvConfig, inputs: str):
    x = jax.vmap(lambda p, v, r, o, orad, g: features(p, v, r, o, orad, g, env_config, inputs))(
        *(jnp.asarray(samples[k], jnp.float32) for k in
          ("gripper_pos", "gripper_vel", "rot", "obstacle_pos", "obstacle_radius", "goal")))
    y = jnp.asarray(samples["action"], jnp.float32) / env_config.max_speed
    return x, y


def train(samples: dict[str, np.ndarray], env_config: env_lib.EnvConfig, config: SubPolicyConfig | None = None,
          progress: bool = False) -> tuple[SubPolicy, dict[str, float]]:
    """Behaviour cloning on dataset samples (`Dataset.samples()`); held-out split by trajectory.

    Impure only through the optional progress bar (training runs as compiled chunks).

    Returns:
      The sub-policy and metrics: train and held-out MSE of the normalised action, and the
      held-out mean cosine between predicted and demonstrated directions.
    """
    config = (default_config() if config is None else config).validate()
    traj = np.asarray(samples["trajectory"])
    rng = np.random.default_rng(config.seed)
    ids = np.unique(traj)
    held = rng.choice(ids, size=max(1, int(len(ids) * config.holdout_fraction)), replace=False)
    is_held = np.isin(traj, held)
    x, y = _sample_arrays(samples, env_config, config.inputs)
    x_tr, y_tr = x[~is_held], y[~is_held]
    x_te, y_te = x[is_held], y[is_held]
    model = MLP(config.hidden)
    schedule = optax.cosine_decay_schedule(config.learning_rate, config.steps,
                                           alpha=config.final_learning_rate / config.learning_rate)
    opt = optax.adamw(schedule, weight_decay=config.weight_decay)
    key = jax.random.PRNGKey(config.seed)
    key_init, key_data = jax.random.split(key)
    params = init_params(config, key_init)
    opt_state = opt.init(params)
    n = x_tr.shape[0]

    def loss_fn(p, xb, yb):
        return jnp.mean(jnp.sum((model.apply(p, xb) - yb) ** 2, -1))

    def step(carry, key):
        p, s = carry
        idx = jax.random.randint(key, (config.batch_size,), 0, n)
        loss, grads = jax.value_and_grad(loss_fn)(p, x_tr[idx], y_tr[idx])
        updates, s = opt.update(grads, s, p)
        return (optax.apply_updates(p, updates), s), loss

    chunk = min(1000, config.steps)

    @jax.jit
    def run_chunk(carry, keys):
        return jax.lax.scan(step, carry, keys)

    keys = jax.random.split(key_data, config.steps)
    carry = (params, opt_state)
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=config.steps, desc="imitation", unit="step")
    done = 0
    while done < config.steps:
        k = keys[done:done + chunk]
        if k.shape[0] < chunk:  # keep one compiled shape: pad with extra (unused) keys
            k = jnp.concatenate([k, keys[: chunk - k.shape[0]]])
        carry, losses = run_chunk(carry, k)
        done += chunk
        if bar is not None:
            bar.update(chunk)
            bar.set_postfix(train_mse=f"{float(losses.mean()):.4f}")
    if bar is not None:
        bar.close()
    params = carry[0]
    pred = model.apply(params, x_te)
    cos = jnp.sum(pred * y_te, -1) / (jnp.linalg.norm(pred, axis=-1) * jnp.linalg.norm(y_te, axis=-1) + 1e-9)
    metrics = {
        "train_mse": float(loss_fn(params, x_tr[:20000], y_tr[:20000])),
        "heldout_mse": float(loss_fn(params, x_te, y_te)),
        "heldout_cosine": float(jnp.mean(cos)),
        "train_samples": int(n),
        "heldout_samples": int(x_te.shape[0]),
    }
    return SubPolicy(params=params, config=config, env_config=env_config), metrics


def robot_only_rollouts(env: env_lib.BaxterReach, policy: SubPolicy, key: jax.Array, num_episodes: int):
    """Robot-only control: the true goal's sub-policy drives the env. Returns per-episode stats."""

    def episode(key):
        state = env.reset(key)

        def body(s, _):
            a = policy(s.obs, s.info["scene"].goal_pos[s.info["true_goal"]])
            nxt = env.step(s, a)
            alive = 1.0 - s.done
            nxt = env_lib.hold_when_done(s, nxt)
            return nxt, (alive * nxt.metrics["collision"], alive * nxt.metrics["boundary"])

        final, (col, bnd) = jax.lax.scan(body, state, None, length=env.config.episode_length)
        success = final.metrics["goal_reached"] * final.info["terminated"]
        return {"success": success, "collision_steps": col.sum(), "boundary_steps": bnd.sum(),
                "steps": final.info["step"].astype(jnp.float32)}

    return jax.jit(jax.vmap(episode))(jax.random.split(key, num_episodes))


def summarise_rollouts(stats) -> dict[str, float]:
    s = {k: np.asarray(v) for k, v in stats.items()}
    clean = (s["success"] > 0) & (s["collision_steps"] == 0)
    return {
        "episodes": int(s["success"].shape[0]),
        "success": float(s["success"].mean()),
        "success_without_collision": float(clean.mean()),
        "collision_episodes": float((s["collision_steps"] > 0).mean()),
        "boundary_episodes": float((s["boundary_steps"] > 0).mean()),
        "mean_steps": float(s["steps"].mean()),
    }


# ------------------------------------------------------------------ checkpoints
def _config_json(policy_config: SubPolicyConfig, env_config: env_lib.EnvConfig) -> dict[str, Any]:
    return {"version": CHECKPOINT_VERSION, "subpolicy": dataclasses.asdict(policy_config),
            "env": dataclasses.asdict(env_config)}


def is_checkpoint_folder(path: pathlib.Path) -> bool:
    """Whether `path` holds a sub-policy checkpoint (its `config.json` names a sub-policy): the
    `legacy` rule of `arbjax.errors` for a folder written before the output markers."""
    try:
        meta = json.loads((pathlib.Path(path) / "config.json").read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError):
        return False
    return isinstance(meta, dict) and isinstance(meta.get("subpolicy"), dict)


def save(policy: SubPolicy, directory: str | pathlib.Path, metrics: dict | None = None,
         overwrite: bool = False) -> pathlib.Path:
    """Writes an orbax checkpoint of the parameters plus `config.json` (impure).

    The checkpoint is written into a new folder beside `directory` (`NAME.tmp`, or the first free
    `NAME.tmp-N`) and renamed into place; with `overwrite`, an existing checkpoint folder of
    arbjax's is moved aside first and deleted last. A folder arbjax did not write is never
    replaced, and the unfinished folders of a killed save are removed.
    """
    import orbax.checkpoint as ocp

    directory = pathlib.Path(directory).resolve()
    if directory.exists() and not overwrite:
        raise FileExistsError(f"{directory} exists; pass overwrite=True (--overwrite) to replace it")
    if os.path.lexists(directory) and not errors.is_arbjax_output(directory, is_checkpoint_folder):
        raise FileExistsError(f"{directory}: not a sub-policy folder arbjax wrote; nothing there is replaced")
    directory.parent.mkdir(parents=True, exist_ok=True)
    for old in directory.parent.glob(glob.escape(directory.name) + ".tmp*"):
        if old.is_dir() and not old.is_symlink() and (errors.marker(old) or {}).get("unfinished"):
            shutil.rmtree(old)
    tmp = errors.claim_free(directory, ".tmp")
    errors.write_atomic(tmp / errors.MARKER, json.dumps({"written_by": "arbjax.subpolicy", "unfinished": True}))
    ocp.PyTreeCheckpointer().save(tmp / "params", jax.tree_util.tree_map(np.asarray, policy.params))
    meta = _config_json(policy.config, policy.env_config)
    meta["metrics"] = metrics or {}
    errors.write_atomic(tmp / "config.json", json.dumps(meta, indent=2))
    errors.write_atomic(tmp / errors.MARKER, json.dumps({"written_by": "arbjax.subpolicy"}))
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
        meta = json.loads(meta_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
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
    target = jax.tree_util.tree_map(np.asarray, init_params(config, jax.random.PRNGKey(0)))
    try:
        params = ocp.PyTreeCheckpointer().restore((directory / "params").resolve(), item=target)
    except Exception as err:  # orbax raises many types for damaged files
        raise ValueError(f"{directory}: could not restore the parameters ({err})") from err
    shapes_ok = jax.tree_util.tree_all(jax.tree_util.tree_map(lambda a, b: np.shape(a) == np.shape(b), params, target))
    if not shapes_ok:
        raise ValueError(f"{directory}: parameter shapes do not match the config's network {config.hidden}")
    params = jax.tree_util.tree_map(jnp.asarray, params)
    if not all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree_util.tree_leaves(params)):
        raise ValueError(f"{directory}: parameters hold non-finite values")
    return SubPolicy(params=params, config=config, env_config=saved_env)
