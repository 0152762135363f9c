"""An evaluation's rollouts: users x methods x seeds x episodes of a run's task as one compiled,
vmapped program (`run_evaluation`; both protocols in one call, `start_protocols`). All methods
of one (user, seed, episode) see the same scene and user noise. `arbjax.run.evaluation` turns
them into Table 1; `arbjax.evaluate` is the command; recorded human episodes are replayed by
`arbjax.run.recorded`.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import threading
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from arbjax import compilation, vonmises
from arbjax import env as env_lib
from arbjax.report import figure_data
from arbjax.report.tables import Evaluation
from arbjax.run import exported
from arbjax.task import arbitration
from arbjax.task.methods import METHODS, method_action


def score_entropy(scores: jax.Array) -> jax.Array:
    """Entropy of the goal scores over the last axis, divided by log G (1: uniform, 0: certain)."""
    p = jnp.clip(scores, 1e-12, 1.0)
    return -jnp.sum(p * jnp.log(p), -1) / np.log(scores.shape[-1])


def subpolicy_spread(sub_actions: jax.Array) -> jax.Array:
    """Largest angle (degrees) between two goals' sub-policy directions: (..., G, 2) -> (...)."""
    u = sub_actions / jnp.maximum(jnp.linalg.norm(sub_actions, axis=-1, keepdims=True), 1e-9)
    cos = jnp.einsum("...gi,...hi->...gh", u, u)
    return jnp.degrees(jnp.arccos(jnp.clip(jnp.min(cos, (-2, -1)), -1.0, 1.0)))


def episode_stats(trace: dict[str, jax.Array], success: jax.Array, dt: float) -> dict[str, jax.Array]:
    """Table 1 metrics of one episode from its per-step trace (pure).

    Args:
      trace: per step t (leading axis T): `pos` and `next_pos` (2,) gripper before and after
        the step (m), `alive` (1 while the episode runs), `collision` and `boundary` (0/1
        after the step), `multimodal` (FVMM verdict at s_t).
      success: 1 if the episode ended by reaching the true goal.
      dt: control period (s).
    """
    alive = trace["alive"]
    step = jnp.sqrt(jnp.sum((trace["next_pos"] - trace["pos"]) ** 2, -1) + 1e-18)
    steps = jnp.sum(alive)
    collision_steps = jnp.sum(alive * trace["collision"])
    return {
        "success": success,
        "travel_cm": 100.0 * jnp.sum(alive * step),
        "collision": (collision_steps > 0).astype(jnp.float32),
        "collision_steps": collision_steps,
        "boundary": (jnp.sum(alive * trace["boundary"]) > 0).astype(jnp.float32),
        "time_to_goal_s": jnp.where(success > 0, steps * dt, jnp.nan),
        "steps": steps,
        "decision_fraction": jnp.sum(trace["multimodal"] * alive) / jnp.maximum(steps, 1.0),
    }


def make_rollout(arb_env: arbitration.ArbitrationEnv, extras: bool = False):
    """rollout(actor_params, method, user, key) -> (episode stats, per-step trace); pure.

    With `extras`, a third output: the episode's start (`scene`, `true_goal`) and at every s_t
    the sub-policy actions (`sub_actions`, (T, G, 2), normalised) and goal scores (`scores`),
    from which the trajectory figure draws its mixtures (`report.figure_data`).
    """
    actor = arb_env.actor()
    g = arb_env.num_goals
    horizon = arb_env.env.config.episode_length
    dt = arb_env.env.config.dt

    def act(params, method, s):
        return method_action(method, actor.apply(params, s.obs), s.obs, s.user_action, g)

    def rollout(params, method, user, key):
        s = arb_env.reset_with_user(key, user)

        def body(s, _):
            a = act(params, method, s)
            nxt = arb_env.step(s, a)
            alive = 1.0 - s.done
            nxt = env_lib.hold_when_done(s, nxt)
            trace = {"pos": s.base.obs.gripper_pos, "next_pos": nxt.base.obs.gripper_pos, "alive": alive,
                     "sub_actions": s.sub_actions, "scores": s.scores, "dist_human": nxt.metrics["dist_to_human"],
                     "dist_predicted": nxt.metrics["dist_to_predicted"],
                     "collision": nxt.metrics["collision"], "boundary": nxt.metrics["boundary"]}
            return nxt, trace

        final, trace = jax.lax.scan(body, s, None, length=horizon)
        # The FVMM verdict at every s_t, for the whole episode at once after the loop (as the
        # training program's relabelling does), not on the sequential path of each step.
        sub, scores = trace.pop("sub_actions"), trace.pop("scores")
        trace["multimodal"] = vonmises.is_decision_point(sub, scores, arb_env.vonmises_config)
        trace["score_entropy"] = score_entropy(scores)
        trace["spread_deg"] = subpolicy_spread(sub)
        success = final.base.metrics["goal_reached"] * final.base.info["terminated"]
        if extras:
            start = {"scene": s.base.info["scene"], "true_goal": s.base.info["true_goal"], "sub_actions": sub,
                     "scores": scores}
            return episode_stats(trace, success, dt), trace, start
        return episode_stats(trace, success, dt), trace

    return rollout


@functools.lru_cache(maxsize=8)
def _compiled_rollout(arb_env: arbitration.ArbitrationEnv, keep_trace: bool = True, figure: bool = False,
                      trace_actors: int | None = None):
    """The rollouts of an evaluation as one program, one per env (and outputs) so that every
    evaluation of a task and shape shares its compile cache: vmapped over actors (one per method
    and seed), and for each actor over its rollouts (users x episodes), which share its
    parameters, so the actor runs as matrix products over the rollouts rather than one per
    rollout with per-rollout weights.

    Each actor's parameters are picked from the run's inside it; the rollouts' keys are
    `episode_keys`'. `keep_trace`: the per-step traces are outputs (of the first `trace_actors`
    actors only, where given: `start_protocols`' sound protocol); `figure`: so are the extras
    (`make_rollout`) of the trajectory figure's episode, the one `grid["figure"]` names (actor,
    rollout).
    """
    rollouts = jax.vmap(jax.vmap(make_rollout(arb_env, extras=figure), in_axes=(None, None, 0, 0)),
                        in_axes=(0, 0, 0, 0))

    def program(actor_params, grid, keys):
        params = jax.tree_util.tree_map(lambda x: x[grid["program"]], actor_params)
        users = jnp.broadcast_to(grid["user"], keys.shape[:2])
        out = rollouts(params, grid["method"], users, keys)
        stats, trace = out[0], (out[1] if keep_trace else None)
        if trace is not None and trace_actors is not None:
            trace = jax.tree_util.tree_map(lambda x: x[:trace_actors], trace)
        if not figure:
            return stats, trace
        actor, rollout = grid["figure"][0], grid["figure"][1]
        return stats, trace, jax.tree_util.tree_map(lambda x: x[actor, rollout], out[2])

    return jax.jit(program)


@jax.jit
def episode_keys(key: jax.Array, grid: dict[str, jax.Array]) -> jax.Array:
    """(actors, rollouts) keys of an evaluation, one small program: common random numbers, the
    key depends on (user, seed, episode), not on the method. `key`: one key data (2,) for every
    actor, or one per actor (actors, 2) (`start_protocols`: the two protocols' keys)."""
    keys = jnp.broadcast_to(key, grid["seed"].shape + key.shape[-1:]) if key.ndim == 1 else key
    fold = jax.vmap(jax.vmap(lambda k, u, s, e: jax.random.fold_in(jax.random.fold_in(jax.random.fold_in(k, u), s), e),
                             in_axes=(None, 0, None, 0)), in_axes=(0, None, 0, None))
    return fold(keys, grid["user_position"], grid["seed"], grid["episode"])


_EXECUTABLES: dict[Any, Any] = {}  # (task, outputs, shapes) -> the compile's Future
_EXECUTABLES_LOCK = threading.Lock()


def _executable(arb_env: arbitration.ArbitrationEnv, args: tuple, keep_trace: bool, figure: bool,
                background: bool = False, trace_actors: int | None = None) -> Any:
    """The evaluation program compiled for these arguments' shapes (arrays or
    `jax.ShapeDtypeStruct`s), once per task, outputs and shapes, with a line saying so
    (`arbjax.compilation`): a Future of it, begun in a worker thread where `background`."""
    shapes = jax.tree_util.tree_map(lambda x: (tuple(np.shape(x)), str(np.dtype(x.dtype))), args)
    key = (arb_env, keep_trace, figure, trace_actors, str(jax.tree_util.tree_structure(args)), str(shapes))
    with _EXECUTABLES_LOCK:
        if key not in _EXECUTABLES:
            if len(_EXECUTABLES) > 16:
                _EXECUTABLES.clear()
            rollouts = args[1]["method"].size * args[1]["user"].size
            compile_args = (f"evaluation program ({rollouts} rollouts)",
                            _compiled_rollout(arb_env, keep_trace, figure, trace_actors), args,
                            ("evaluation", keep_trace, figure, trace_actors, exported.env_key(arb_env)))
            if background:
                _EXECUTABLES[key] = compilation.ahead(exported.compile_exported, *compile_args)
            else:
                done = concurrent.futures.Future()
                _EXECUTABLES[key] = done
        else:
            return _EXECUTABLES[key]
    if not background:
        try:
            done.set_result(exported.compile_exported(*compile_args))
        except BaseException as err:
            done.set_exception(err)
            with _EXECUTABLES_LOCK:
                _EXECUTABLES.pop(key, None)
            raise
    return _EXECUTABLES[key]


def run_evaluation(arb_env, actor_params, variants, users, methods, seeds, episodes, key, keep_trace=True,
                   seed_index=None, figure: tuple[str, str] | None = None):
    """Rolls out users x methods x seeds x episodes in one compiled call.

    Args:
      actor_params: the trained actors stacked over programs (variant-major, seeds inner).
      variants: the run's variant names, the order of `actor_params`.
      key: the evaluation's PRNG key (`jax.random.PRNGKey`).
      seed_index: which trained seeds to evaluate (default all `seeds`).
      figure: (user, method): the returned `Evaluation.figure` is the trajectory figure's data
        (`report.figure_data`) of that user's first episode of the first seed under that method.
    """
    return start_evaluation(arb_env, actor_params, variants, users, methods, seeds, episodes, key, keep_trace,
                            seed_index, figure).result()


@dataclasses.dataclass(frozen=True)
class PendingEvaluation:
    """An evaluation program's call, dispatched (its device work under way); `result()` waits for
    it and returns the `Evaluation`. Several may share one call (`start_protocols`): each reads
    its own actors, `actors` (first, last + 1) of the call's, and the first `episodes` of the
    `padded` rollouts per user the call gave each of them."""

    arb_env: Any
    out: Any  # the program's outputs, not yet waited for
    users: tuple[str, ...]
    methods: tuple[str, ...]
    counts: tuple[int, int, int]  # methods, seeds, users
    episodes: int
    keep_trace: bool
    figure: tuple[str, str] | None
    actors: tuple[int, int] | None = None  # default: all the call's
    padded: int | None = None  # default: `episodes`

    def result(self) -> Evaluation:
        (m_n, s_n, u_n), episodes, out, figure = self.counts, self.episodes, self.out, self.figure
        first, last = self.actors if self.actors is not None else (0, m_n * s_n)
        padded = episodes if self.padded is None else self.padded

        def arrange(x):  # (A, U E', ...) -> (U, M, S, E, ...)
            x = np.asarray(x)[first:last].reshape((m_n, s_n, u_n, padded) + x.shape[2:])[:, :, :, :episodes]
            return np.moveaxis(x, 2, 0)

        stats = {k: arrange(v) for k, v in out[0].items()}
        trace = {k: arrange(v) for k, v in out[1].items()} if self.keep_trace else None
        fig = None
        if figure is not None:
            fig = {"user": figure[0], "method": figure[1],
                   **jax.tree_util.tree_map(np.asarray, figure_data.episode_figure(out[2],
                                                                                   self.arb_env.vonmises_config))}
        return Evaluation(self.users, self.methods, s_n, episodes, stats, trace, fig)


def start_evaluation(arb_env, actor_params, variants, users, methods, seeds, episodes, key, keep_trace=True,
                     seed_index=None, figure: tuple[str, str] | None = None) -> PendingEvaluation:
    """`run_evaluation`'s call dispatched and not waited for: the host is free (to draw, or to
    dispatch the next evaluation) while the device rolls out; `.result()` is `run_evaluation`'s."""
    args, counts = _evaluation_args(arb_env, actor_params, variants, users, methods, seeds, episodes, key,
                                    seed_index, figure)
    out = _executable(arb_env, args, keep_trace, figure is not None).result()(*args)
    return PendingEvaluation(arb_env, out, tuple(users), tuple(methods), counts, episodes, keep_trace, figure)


def compile_protocols(arb_env, actor_params, variants, users, methods, seeds, episodes, paper_episodes,
                      figure: tuple[str, str] | None = None) -> concurrent.futures.Future:
    """Begins compiling, in a worker thread, the program `start_protocols` will call with these
    arguments (`actor_params` may be shapes); a Future of it."""
    args, _ = _protocol_args(arb_env, actor_params, variants, users, methods, seeds, episodes, None,
                             paper_episodes, None, [0] * len(methods), figure, shapes_only=True)
    return _executable(arb_env, args, True, figure is not None, background=True,
                       trace_actors=len(methods) * seeds)


def start_protocols(arb_env, actor_params, variants, users, methods, seeds, episodes, key, paper_episodes,
                    paper_key, paper_seeds, figure: tuple[str, str] | None = None
                    ) -> tuple[PendingEvaluation, list[PendingEvaluation]]:
    """Both protocols of an evaluation as one compiled call, dispatched and not waited for:
    the sound protocol's rollouts (`start_evaluation`'s, with the per-step traces and `figure`)
    and the paper protocol's, for each method `paper_episodes` episodes per user of its seed
    `paper_seeds[i]` from `paper_key`. One program instead of two: every actor of the call
    gets max(`episodes`, `paper_episodes`) rollouts per user, the extra ones rolled out and not
    read. Returns (the sound protocol's `PendingEvaluation`, the paper protocol's per method),
    whose results are those of `start_evaluation` called once for each."""
    args, counts = _protocol_args(arb_env, actor_params, variants, users, methods, seeds, episodes, key,
                                  paper_episodes, paper_key, paper_seeds, figure)
    sound_actors = len(methods) * seeds
    out = _executable(arb_env, args, True, figure is not None, trace_actors=sound_actors).result()(*args)
    padded, users, methods = max(episodes, paper_episodes), tuple(users), tuple(methods)
    sound = PendingEvaluation(arb_env, out, users, methods, counts, episodes, True, figure, (0, sound_actors),
                              padded)
    paper = [PendingEvaluation(arb_env, out, users, (m,), (1, 1, len(users)), paper_episodes, False, None,
                               (sound_actors + i, sound_actors + i + 1), padded) for i, m in enumerate(methods)]
    return sound, paper


def lower_protocols(arb_env, actor_params, variants, users, methods, seeds, episodes, paper_episodes,
                    platforms: tuple[str, ...] | None = None, figure: tuple[str, str] | None = None):
    """`start_protocols`' program, lowered (`jax.stages.Lowered`) for `platforms`; `actor_params`
    may be shapes (`jax.ShapeDtypeStruct`)."""
    args, _ = _protocol_args(arb_env, actor_params, variants, users, methods, seeds, episodes, None,
                             paper_episodes, None, [0] * len(methods), figure, shapes_only=True)
    jitted = _compiled_rollout(arb_env, True, figure is not None, len(methods) * seeds)
    return jitted.lower(*args) if platforms is None else jitted.trace(*args).lower(lowering_platforms=platforms)


def _key_data(key) -> np.ndarray:
    """A PRNG key (typed, or raw uint32 data) as its uint32 data, on the host."""
    if isinstance(key, jax.Array) and jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key):
        key = jax.random.key_data(key)
    return np.asarray(key)


def _grid_args(arb_env, actor_params, variants, users, actors, seeds, episodes, keys, figure, shapes_only):
    """The evaluation program's arguments (the run's actors, the grid of index arrays, the
    rollouts' keys) for `actors`, (method, seed) pairs, each rolled out `episodes` times per
    user. `keys`: one key for every actor, or one per actor (`episode_keys`). `figure`: the
    (actor, user) of the trajectory figure's episode, its first. The arrays are made in numpy
    and placed; the keys are `episode_keys`' (their shapes alone with `shapes_only`)."""
    method_ids = np.asarray([METHODS.index(m) for m, _ in actors])
    program = np.asarray([variants.index(m if m in variants else variants[0]) for m, _ in actors])
    seed = np.asarray([s for _, s in actors])
    user_ids = np.asarray([arb_env.user_names.index(u) for u in users])
    runs = np.stack(np.meshgrid(np.arange(len(users)), np.arange(episodes), indexing="ij"), -1).reshape(-1, 2)
    grid = {"program": program * seeds + seed, "method": method_ids, "seed": seed,
            "user_position": runs[:, 0], "user": user_ids[runs[:, 0]], "episode": runs[:, 1]}
    if figure is not None:
        grid["figure"] = np.asarray([figure[0], users.index(figure[1]) * episodes])
    grid = jax.device_put({k: v.astype(np.int32) for k, v in grid.items()})
    keys = jax.device_put(keys)
    keys = jax.eval_shape(episode_keys, keys, grid) if shapes_only else episode_keys(keys, grid)
    return actor_params, grid, keys


def _evaluation_args(arb_env, actor_params, variants, users, methods, seeds, episodes, key, seed_index, figure=None):
    """`start_evaluation`'s program arguments and (methods, seeds, users) counts: actors one
    per (method, seed), methods outer."""
    seed_index = np.arange(seeds) if seed_index is None else np.asarray(seed_index)
    actors = [(m, int(s)) for m in methods for s in seed_index]
    fig = None if figure is None else (methods.index(figure[1]) * len(seed_index), figure[0])
    args = _grid_args(arb_env, actor_params, variants, users, actors, seeds, episodes, _key_data(key), fig, False)
    return args, (len(methods), len(seed_index), len(users))


def _protocol_args(arb_env, actor_params, variants, users, methods, seeds, episodes, key, paper_episodes,
                   paper_key, paper_seeds, figure=None, shapes_only=False):
    """`start_protocols`' program arguments and the sound protocol's (methods, seeds, users)
    counts: the sound protocol's actors (`_evaluation_args`') then one per method, its paper
    seed, each actor with its protocol's key (zeros for `None`: shapes only)."""
    actors = [(m, s) for m in methods for s in range(seeds)] + [(m, int(s)) for m, s in zip(methods, paper_seeds)]
    zero = np.zeros(2, np.uint32)
    sound_key = zero if key is None else _key_data(key)
    paper_key = zero if paper_key is None else _key_data(paper_key)
    keys = np.stack([sound_key] * (len(methods) * seeds) + [paper_key] * len(methods))
    fig = None if figure is None else (methods.index(figure[1]) * seeds, figure[0])
    args = _grid_args(arb_env, actor_params, variants, users, actors, seeds, max(episodes, paper_episodes), keys,
                      fig, shapes_only)
    return args, (len(methods), seeds, len(users))


@functools.partial(jax.jit, static_argnums=0)
def protocol_keys(seed: int) -> tuple[jax.Array, jax.Array]:
    """The sound protocol's key `PRNGKey(seed)` and the paper protocol's, `fold_in(that, 7)`, as
    one small program."""
    key = jax.random.PRNGKey(seed)
    return key, jax.random.fold_in(key, 7)


def figure_of(methods: tuple[str, ...]) -> tuple[str, str]:
    """(user, method) of trajectories.png's episode: Noisy 0.5 under Combined (else the first method)."""
    return "noisy_0.5", "combined" if "combined" in methods else methods[0]
