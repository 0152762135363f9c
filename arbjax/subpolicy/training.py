"""Imitation training of the sub-policy (Adam, MSE on the normalised actions), and its robot-only
rollouts in the environment."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax

from arbjax import compilation
from arbjax import env as env_lib
from arbjax.subpolicy.network import (
    MLP,
    SubPolicy,
    SubPolicyConfig,
    default_config,
    features,
    init_params,
)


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

    @compilation.jit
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

    return compilation.jit(jax.vmap(episode))(jax.random.split(key, num_episodes))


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
