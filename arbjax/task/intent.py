"""Goal prediction from the gripper's path (Dragan & Srinivasa), as a recursive Bayes filter.

The paper scores each goal by its posterior given the path so far (Section IV-C, following
Dragan and Srinivasa, "A policy-blending formalism for shared control", 2013), with the sum of
squared velocities as the cost:

    P(g | xi_{S->U})  ∝  exp(-beta * [C(xi_{S->U}) + V_g(U)]) / exp(-beta * V_g(S)) * P(g)

where S is the start, U the current position, C the cost of the path travelled and V_g the
optimal cost-to-go from a point to goal g under the same cost.

Discretisation. A path is the sequence of gripper positions x_0 .. x_T one environment step
`dt` apart, and its cost is the sum of squared velocities, scaled into metres by the top speed
v = `max_speed` (l = v * dt is the length of one step at top speed):

    C(xi) = sum_t ||v_t||^2 dt / v = sum_t ||x_{t+1} - x_t||^2 / l.

Without a time limit this cost has no minimum (moving ever slower is ever cheaper), so the
cost-to-go is taken over the fastest arrivals, the paths that reach g in the fewest steps the
top speed allows, K = d / l with d = ||x - g|| (relaxed to a real number). For K steps the sum of
squares is least when the steps are equal and on the straight line, K * (d / K)^2 / l, so

    V_g(x) = d^2 / (K l) = ||x - g||,

the Euclidean distance. A top-speed step straight at g then costs exactly what it saves in
V_g and any other top-speed step costs more (the triangle inequality), so for a path at top
speed C + V_g(U) - V_g(S) >= 0 is its detour in metres against going straight to g. (Slower
steps cost less than their length; that shifts every goal's score alike.)

Temperature. `beta` (1/m) is the evidence in nats against a goal per metre of detour. The
paper gives no value; its Fig. 2 does give scores, and the default 30 / m is set to them. Fig.
2e, at the obstacle, has the two leading goals at 0.445 and 0.524, and Fig. 2f, between two
goals near the far edge, 0.503 and 0.362; only next to an object (Fig. 2c) does one score reach
0.973. In our scene the start is about 40 cm from the middle goal and 44 cm from the side
goals (18 cm to either side). Going straight at the middle goal, at the obstacle (21 cm on)
a side goal has accrued a detour of 3.2 cm, so beta = 30 / m gives the middle goal
1 / (1 + 2 exp(-0.96)) = 0.57; 5 cm before it, 9.4 cm of detour, 0.89; at the object 0.97. A
path that bends around the obstacle, as the sub-policies' do, stays more ambiguous still.
`tests/test_task_structure.py` checks these levels on the sub-policy's own paths. (A beta of
250 / m pushes the top score past 0.9 within a few steps, so every mixture is unimodal from
the start.) Probabilities are then clipped to [eps, 1 - eps] and
renormalised so no score is exactly 0 or 1.

Evidence. Whose motion is the path xi_{S->U}? Under Direct control the gripper goes where the
user points, so the question does not arise. Under assistance it does: the executed path is
partly the robot's, and a predictor that reads it confirms its own guess (the robot leans toward
the goal it predicts, the path bends that way, the score rises). The paper's predictor is there
to infer the *user's* goal (Sec. IV-C), so by default (`evidence="user"`) each step's evidence is
the step the user commanded, from where the gripper is: x_t + dt * v^H_t in place of x_{t+1}
(`update_step`). `evidence="path"` reads the executed path (for the ablation).

Recursion. C is a sum over steps and the V_g terms telescope, so the posterior after step t is
the posterior after step t - 1 times the one-step likelihood exp(-beta * [c_t + V_g(x_{t+1}) -
V_g(x_t)]), renormalised. The step cost c_t is the same for every goal and cancels in the
renormalisation, so `update` leaves it out; `batch_posterior` evaluates the formula above as
written, with C, and the tests hold the two equal.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from arbjax._validate import Fields

EVIDENCE = ("user", "path")
COSTS = ("obstacle", "euclidean")


@struct.dataclass
class IntentConfig:
    """Configuration of the goal predictor. Every field is a traced pytree leaf.

    Attributes:
        evidence: "user" (the user's commanded steps) or "path" (the executed path); module
            docstring. Static.
        beta: temperature, nats of evidence per metre of detour (1/m), >= 0. Zero ignores the
            motion and keeps the prior.
        eps: probabilities are clipped to [eps, 1 - eps] and renormalised; in (0, 0.5).
        max_speed: top gripper speed v (m/s), > 0; with `dt` sets the step length l = v * dt
            that scales the path cost C. C cancels in the posterior, so these two change
            `trajectory_cost` but not the scores.
        dt: environment step (s), > 0.
        cost: the cost-to-go V_g, static: "obstacle", the shortest path around the obstacle
            (`cost_to_go`), or "euclidean", the straight line through it.
        clearance: "obstacle": the shortest path keeps this far (m) from the obstacle's edge,
            >= 0 (about the gripper's radius).
    """

    evidence: str = struct.field(pytree_node=False, default="user")
    cost: str = struct.field(pytree_node=False, default="euclidean")
    beta: float = 30.0
    eps: float = 1e-3
    max_speed: float = 0.15
    dt: float = 0.1
    clearance: float = 0.03

    def __post_init__(self):
        check = Fields(self, placeholders=True)
        check.choice("evidence", EVIDENCE)
        check.choice("cost", COSTS)
        check.number("clearance", "beta", low=0)
        check.number("eps", low=0, high=0.5, open_low=True, open_high=True)
        check.number("max_speed", "dt", low=0, open_low=True)


def default_config() -> IntentConfig:
    """The default predictor configuration (see the module docstring for the choice of beta)."""
    return IntentConfig()


@struct.dataclass
class IntentState:
    """The predictor's recursive state for one episode.

    Attributes:
        log_posterior: log P(g | xi_{S->U}) before clipping, normalised. (G,) float32
        pos: the last position seen, U. (2,) float32
        goals: the goal positions. (G, 2) float32
        obstacle: the disk that V_g's paths go around: centre x, y and radius (clearance
            included; 0: none). (3,) float32
    """

    log_posterior: jax.Array  # (G,) float32
    pos: jax.Array  # (2,) float32
    goals: jax.Array  # (G, 2) float32
    obstacle: jax.Array  # (3,) float32


def _safe_norm(x: jax.Array) -> jax.Array:
    """Euclidean norm over the last axis, with a zero (not NaN) gradient at the origin."""
    sq = jnp.sum(jnp.square(x), axis=-1)
    positive = sq > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, sq, 1.0)), 0.0)


def cost_to_go(pos: jax.typing.ArrayLike, goals: jax.typing.ArrayLike,
               obstacle: jax.typing.ArrayLike | None = None) -> jax.Array:
    """Optimal cost-to-go V_g(x) (m) from `pos` to each goal: the length of the shortest path.

    Without an obstacle (None, or radius 0) that is the straight line, ||x - g||. With a disk
    of centre o and radius r in the way it is the taut string around it: the tangent from x,
    the arc, the tangent to g,

        sqrt(|x - o|^2 - r^2) + sqrt(|g - o|^2 - r^2) + r (angle(x, o, g) - acos(r / |x - o|) - acos(r / |g - o|)),

    where the segment from x to g passes closer than r to o, else the straight line. Points
    inside the disk see it shrunk to their distance from o (the formula stays continuous).

    Args:
        pos: gripper position x, (2,).
        goals: goal positions, (G, 2).
        obstacle: (3,) centre x, y and radius r, or None.

    Returns:
        (G,) lengths; finite with finite gradients also where x coincides with a goal.
    """
    pos, goals = jnp.asarray(pos), jnp.asarray(goals)
    straight = _safe_norm(goals - pos)
    if obstacle is None:
        return straight
    obstacle = jnp.asarray(obstacle, pos.dtype)
    centre, radius = obstacle[:2], obstacle[2]
    a, b = pos - centre, goals - centre  # (2,), (G, 2)
    da, db = _safe_norm(a), _safe_norm(b)
    r = jnp.minimum(radius, jnp.minimum(da, db) * (1.0 - 1e-4))  # inside the disk: shrunk to fit
    # Closest point of the segment x -> g to the centre.
    seg = goals - pos
    seg_sq = jnp.sum(seg * seg, -1)
    t = jnp.clip(jnp.sum(-a * seg, -1) / jnp.where(seg_sq > 0, seg_sq, 1.0), 0.0, 1.0)
    closest = _safe_norm(a + t[..., None] * seg)
    blocked = (closest < r) & (r > 0)
    cross = a[0] * b[..., 1] - a[1] * b[..., 0]
    angle = jnp.arctan2(_safe_norm(cross[..., None]), jnp.sum(a * b, -1))  # in [0, pi]
    ra = jnp.clip(r / jnp.maximum(da, 1e-12), 0.0, 1.0 - 1e-7)
    rb = jnp.clip(r / jnp.maximum(db, 1e-12), 0.0, 1.0 - 1e-7)
    tangents = da * jnp.sqrt(1.0 - ra * ra) + db * jnp.sqrt(1.0 - rb * rb)
    arc = r * jnp.maximum(angle - jnp.arccos(ra) - jnp.arccos(rb), 0.0)
    return jnp.where(blocked, tangents + arc, straight)


def trajectory_cost(trajectory: jax.typing.ArrayLike, config: IntentConfig) -> jax.Array:
    """Sum-of-squared-velocities cost of a path, in metres.

    C(xi) = sum_t ||x_{t+1} - x_t||^2 / l with l = max_speed * dt, which equals
    sum_t ||v_t||^2 dt / max_speed; a straight path at top speed costs its length.

    Args:
        trajectory: positions x_0 .. x_T, (T + 1, 2).
        config: predictor configuration.

    Returns:
        Scalar cost C(xi) >= 0 (zero for T = 0).
    """
    steps = jnp.diff(jnp.asarray(trajectory), axis=0)
    return jnp.sum(jnp.square(steps)) / (config.max_speed * config.dt)


def _clipped_probs(log_p: jax.Array, eps: jax.typing.ArrayLike) -> jax.Array:
    p = jnp.clip(jax.nn.softmax(log_p, axis=-1), eps, 1.0 - eps)
    return p / jnp.sum(p, axis=-1, keepdims=True)


def _log_prior(prior: jax.typing.ArrayLike | None, num_goals: int) -> jax.Array:
    if prior is None:
        return jnp.full((num_goals,), -jnp.log(num_goals), dtype=jnp.float32)
    log_p = jnp.log(jnp.asarray(prior, dtype=jnp.float32))
    return log_p - jax.nn.logsumexp(log_p)


def init(
    goals: jax.typing.ArrayLike,
    start_pos: jax.typing.ArrayLike,
    config: IntentConfig,
    prior: jax.typing.ArrayLike | None = None,
    obstacle: tuple[jax.typing.ArrayLike, jax.typing.ArrayLike] | None = None,
) -> IntentState:
    """Start the filter at S = `start_pos` with the prior P(g).

    Args:
        goals: goal positions, (G, 2).
        start_pos: start position S, (2,).
        config: predictor configuration (`cost` and `clearance` are read here).
        prior: P(g), (G,), non-negative, normalised here; uniform 1/G when None.
        obstacle: (centre (2,), radius) of the scene's obstacle, which the cost-to-go's paths go
            around (radius + `config.clearance`) when `config.cost` is "obstacle"; None: none.

    Returns:
        The state whose scores are the (clipped) prior.
    """
    goals = jnp.asarray(goals, dtype=jnp.float32)
    disk = jnp.zeros((3,), jnp.float32)
    if obstacle is not None and config.cost == "obstacle":
        centre, radius = obstacle
        disk = jnp.concatenate([jnp.asarray(centre, jnp.float32).reshape(2),
                                (jnp.asarray(radius, jnp.float32) + config.clearance).reshape(1)])
    return IntentState(
        log_posterior=_log_prior(prior, goals.shape[0]),
        pos=jnp.asarray(start_pos, dtype=jnp.float32),
        goals=goals,
        obstacle=disk,
    )


def update(state: IntentState, new_pos: jax.typing.ArrayLike, config: IntentConfig) -> IntentState:
    """One Bayes step from the last position x_t to `new_pos` x_{t+1}.

    log P_{t+1}(g) = log P_t(g) - beta * [V_g(x_{t+1}) - V_g(x_t)] - log Z,

    with Z the normaliser; the step cost c_t is the same for every goal and cancels in Z.

    Args:
        state: the filter state after x_t.
        new_pos: the new position x_{t+1}, (2,).
        config: predictor configuration.

    Returns:
        The state after x_{t+1}.
    """
    new_pos = jnp.asarray(new_pos, dtype=state.pos.dtype)
    obstacle = state.obstacle if config.cost == "obstacle" else None
    delta_v = cost_to_go(new_pos, state.goals, obstacle) - cost_to_go(state.pos, state.goals, obstacle)
    log_p = state.log_posterior - config.beta * delta_v
    return state.replace(log_posterior=log_p - jax.nn.logsumexp(log_p, axis=-1)[..., None], pos=new_pos)


def update_step(state: IntentState, new_pos: jax.typing.ArrayLike, user_step: jax.typing.ArrayLike,
                config: IntentConfig) -> IntentState:
    """The filter after one environment step that moved the gripper to `new_pos` while the user
    commanded the displacement `user_step` (m, velocity times dt).

    `config.evidence` "user": the evidence is the commanded step from the last position,
    `update` to `pos + user_step`, and the filter then stands at `new_pos`; "path": `update` to
    `new_pos`.
    """
    if config.evidence == "path":
        return update(state, new_pos, config)
    moved = update(state, state.pos + jnp.asarray(user_step, state.pos.dtype), config)
    return moved.replace(pos=jnp.asarray(new_pos, state.pos.dtype))


def scores(state: IntentState, config: IntentConfig) -> jax.Array:
    """Goal scores b_g: the posterior clipped to [eps, 1 - eps] and renormalised.

    Args:
        state: filter state.
        config: predictor configuration.

    Returns:
        (G,) probabilities summing to 1, none exactly 0 or 1.
    """
    return _clipped_probs(state.log_posterior, config.eps)


def batch_posterior(
    trajectory: jax.typing.ArrayLike,
    goals: jax.typing.ArrayLike,
    config: IntentConfig,
    prior: jax.typing.ArrayLike | None = None,
    obstacle: tuple[jax.typing.ArrayLike, jax.typing.ArrayLike] | None = None,
) -> jax.Array:
    """The posterior from a whole path, evaluated directly (the reference for `update`).

    P(g | xi_{S->U}) ∝ exp(-beta * [C(xi_{S->U}) + V_g(U) - V_g(S)]) * P(g), with S = x_0,
    U = x_T, then clipped to [eps, 1 - eps] and renormalised as in `scores`.

    Args:
        trajectory: positions x_0 .. x_T, (T + 1, 2).
        goals: goal positions, (G, 2).
        config: predictor configuration.
        prior: P(g), (G,); uniform when None.
        obstacle: as `init`'s.

    Returns:
        (G,) probabilities, equal to `scores` after `init` at x_0 and `update` with x_1 .. x_T.
    """
    trajectory = jnp.asarray(trajectory, dtype=jnp.float32)
    goals = jnp.asarray(goals, dtype=jnp.float32)
    disk = init(goals, trajectory[0], config, obstacle=obstacle).obstacle if config.cost == "obstacle" else None
    detour = (
        trajectory_cost(trajectory, config)
        + cost_to_go(trajectory[-1], goals, disk)
        - cost_to_go(trajectory[0], goals, disk)
    )
    log_p = _log_prior(prior, goals.shape[0]) - config.beta * detour
    return _clipped_probs(log_p, config.eps)
