"""Von Mises densities, the sub-policy mixture (FVMM) and the decision-point test.

Section III-D of the paper models each sub-policy pi(a | s, g) as a von Mises density over the
direction a of the planar action, with its mode at the direction of the sub-policy's action a^R_g
and a dispersion "related to the scores" b_g, and mixes them with the scores as weights into a
Finite von Mises Mixture Model (FVMM, Eq. 1):

    pi(a | s) = sum_g w_g f(a | mu_g, kappa_g),    f(x | mu, kappa) = exp(kappa cos(x - mu))
                                                                       / (2 pi I_0(kappa)).

A unimodal FVMM means the sub-policies agree (the robot should lead); a multimodal one marks a
decision point (the human should lead), which sets R_agree in Algorithm 2.

Dispersion. The paper gives no formula, so `from_subpolicies` uses the affine map

    kappa_g = kappa_min + kappa_scale * w_g,     w_g = b_g / sum_h b_h,

(defaults 8 + 24 w_g: a circular standard deviation of about 21 degrees for a score near 0 and
about 10 degrees for a score of 1). Its peak density is then about w_g sqrt(kappa_g / (2 pi)),
which grows like w_g^1.5 for large w_g, so one dominant score makes one tall narrow peak, while
spread scores make several low, wider ones. The floor kappa_min keeps low-score components
narrow enough that co-directed sub-policies still stack into one tall peak, and sub-policies
60-90 degrees apart still show a valley between their modes.

Decision test. Two methods, both on a fixed grid of K = `num_angles` directions
theta_k = 2 pi k / K and with "significant peak" counting that makes a flat density (no
significant peak at all) multimodal, as the paper's peak rule does:

* "peak" (the paper's rule, Section III-E): a circular local maximum of the mixture density is
  significant when it is taller than `peak_threshold` times the peak density
  1 / (2 pi I_0(kappa_min + kappa_scale)) of one fully confident sub-policy (b_g = 1). Exactly
  one significant peak: unimodal. None (or, with thresholds set low, two or more): multimodal.
  The default 0.52 sits midway (geometrically) between the golden cases of the tests: about
  0.64 for three co-directed sub-policies of equal score (the lowest unimodal case) and 0.42
  for two sub-policies 80 degrees apart with scores 0.52 and 0.45 (the highest multimodal
  one). An isolated component needs w_g above about 0.62 to pass alone, so two separated
  components never both pass. The verdict depends on G through the weights: G exactly
  co-directed sub-policies of equal score stand about sqrt(kappa(1/G) / kappa(1)) tall,
  which falls to sqrt(kappa_min / (kappa_min + kappa_scale)) = 0.5 as G grows; they stay
  unimodal up to G = 28.
* "prominence": counts circular local maxima whose prominence (height above the highest col
  through which the peak reaches taller ground; for the global maximum, height above the
  global minimum) is more than `prominence_threshold` times the global maximum. Two or more: multimodal; also multimodal when
  even the global maximum is not significant (a near-uniform density). Unlike "peak", this looks
  at the shape only, not the height, so it calls co-directed sub-policies unimodal whatever their
  scores and two well-separated modes multimodal whatever their weights, once the smaller one
  reaches the threshold. The default 0.2 lies between about 0.01 (a dominant 0.97 score with
  the others pointing elsewhere) and 0.6 (the second mode of the multimodal golden cases).

Zero-length sub-policy actions (norm <= `min_action_norm`, e.g. a sub-policy at its goal) have
no direction: their component is uniform (kappa_g = 0, mean 0) and keeps its weight.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from arbjax._validate import Fields

METHODS = ("peak", "prominence")

_LOG_TWO_PI = float(np.log(2.0 * np.pi))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class VonMisesConfig:
    """Configuration of the FVMM and its decision-point test.

    `num_angles` and `method` fix shapes and the program, so they are static (part of the
    pytree structure: changing them retraces); every other field is a traced leaf, so a
    threshold sweep can be a `vmap` over configs.

    Attributes:
        num_angles: K, number of grid directions the density is evaluated at, int >= 3.
            128 (2.8 degrees) resolves peaks of the default kappa <= 32 (10 degrees wide) to
            within 1% of their height.
        method: "peak" (the paper's threshold on peak height) or "prominence".
        kappa_min: concentration of a component with score 0, >= 0.
        kappa_scale: added concentration per unit of normalised score, >= 0.
        peak_threshold: "peak" method: a local maximum is significant when taller than this
            fraction of the peak density of one fully confident sub-policy, in [0, 1].
        prominence_threshold: "prominence" method: a local maximum is significant when its
            prominence is more than this fraction of the global maximum, in [0, 1].
        min_action_norm: sub-policy actions no longer than this have no direction and give a
            uniform component, >= 0.
    """

    num_angles: int = dataclasses.field(default=128, metadata={"static": True})
    method: str = dataclasses.field(default="peak", metadata={"static": True})
    kappa_min: float = 8.0
    kappa_scale: float = 24.0
    peak_threshold: float = 0.52
    prominence_threshold: float = 0.2
    min_action_norm: float = 1e-6

    def __post_init__(self):
        check = Fields(self, placeholders=True)
        check.integer("num_angles", low=3)
        check.choice("method", METHODS)
        check.number("kappa_min", "kappa_scale", "min_action_norm", low=0)
        check.number("peak_threshold", "prominence_threshold", low=0, high=1)


def default_config() -> VonMisesConfig:
    """The default configuration (the module docstring explains the choices)."""
    return VonMisesConfig()


class FVMM(NamedTuple):
    """A finite von Mises mixture over directions, batched over leading axes.

    Attributes:
        locs: component means mu_g (rad). (..., G)
        concentrations: component concentrations kappa_g >= 0. (..., G)
        weights: mixture weights w_g >= 0, summing to 1 over the last axis. (..., G)
    """

    locs: jax.Array  # (..., G) float32
    concentrations: jax.Array  # (..., G) float32
    weights: jax.Array  # (..., G) float32


def _as_float(value: jax.typing.ArrayLike) -> jax.Array:
    value = jnp.asarray(value)
    return value.astype(jnp.promote_types(value.dtype, jnp.float32))


@jax.custom_jvp
def _log_i0e(kappa: jax.Array) -> jax.Array:
    """log i0e(kappa) = log I_0(kappa) - |kappa|, for kappa >= 0."""
    return jnp.log(jax.scipy.special.i0e(kappa))


@_log_i0e.defjvp
def _log_i0e_jvp(primals, tangents):
    # d/dkappa = I_1 / I_0 - sign(kappa). JAX's own i0e derivative takes sign(0) = 0, which
    # makes d log f / dkappa at kappa = 0 come out as cos(x - mu) - 1 instead of the true
    # cos(x - mu); taking sign(0) = 1 gives the derivative from the side kappa >= 0.
    (kappa,), (tangent,) = primals, tangents
    ratio = jax.scipy.special.i1e(kappa) / jax.scipy.special.i0e(kappa)
    sign = jnp.where(kappa < 0, -1.0, 1.0).astype(ratio.dtype)
    return _log_i0e(kappa), (ratio - sign) * tangent


def log_prob(
    x: jax.typing.ArrayLike, loc: jax.typing.ArrayLike, concentration: jax.typing.ArrayLike
) -> jax.Array:
    """Von Mises log-density, stable for every concentration (Eq. 2 of the paper).

    log f(x | mu, kappa) = kappa (cos(x - mu) - 1) - log(2 pi i0e(kappa)),

    with i0e(kappa) = exp(-|kappa|) I_0(kappa), so nothing overflows in float32 (log(I_0(kappa))
    would, near kappa = 92). cos(x - mu) - 1 is evaluated as -2 sin^2((x - mu) / 2), which keeps
    its relative precision near the mode, where kappa multiplies it.

    Args:
        x: directions (rad); broadcasts with `loc` and `concentration`.
        loc: mean direction mu (rad).
        concentration: kappa >= 0; 0 is the uniform density 1 / (2 pi). The derivative in
            kappa at 0 is the one-sided (kappa >= 0) derivative, cos(x - mu).

    Returns:
        The log-density, of the broadcast shape. Finite, with finite gradients in x, mu and kappa
        at every kappa >= 0, 0 included.
    """
    x, loc, concentration = _as_float(x), _as_float(loc), _as_float(concentration)
    half = jnp.sin(0.5 * (x - loc))
    return -2.0 * concentration * half * half - _LOG_TWO_PI - _log_i0e(concentration)


def mixture_log_prob(
    x: jax.typing.ArrayLike,
    locs: jax.typing.ArrayLike,
    concentrations: jax.typing.ArrayLike,
    weights: jax.typing.ArrayLike,
) -> jax.Array:
    """FVMM log-density log sum_g w_g f(x | mu_g, kappa_g) (Eq. 1), through logsumexp.

    Args:
        x: directions (rad), (...); broadcasts with the batch shape of `locs` (all but its last
            axis); add axes to evaluate several directions per mixture.
        locs: component means mu_g (rad), (..., G).
        concentrations: kappa_g >= 0, (..., G).
        weights: w_g >= 0 summing to 1, (..., G); zero weights drop their component.

    Returns:
        (...) log-densities.
    """
    log_f = log_prob(jnp.asarray(x)[..., None], locs, concentrations)
    return jax.nn.logsumexp(log_f, axis=-1, b=jnp.asarray(weights))


def from_subpolicies(
    actions: jax.typing.ArrayLike,
    scores: jax.typing.ArrayLike,
    config: VonMisesConfig | None = None,
) -> FVMM:
    """The paper's FVMM from sub-policy actions and goal scores (the means, dispersions and
    mixture of Algorithm 2).

    mu_g = atan2(a_g,y, a_g,x),   w_g = b_g / sum_h b_h,
    kappa_g = kappa_min + kappa_scale * w_g   (0 where ||a_g|| <= min_action_norm).

    Negative scores count as 0; all-zero scores give equal weights 1 / G.

    Args:
        actions: sub-policy actions a^R_g as planar vectors, (..., G, 2).
        scores: goal scores b_g >= 0, (..., G).
        config: the dispersion map and the zero-length tolerance; `default_config()` if None.

    Returns:
        The FVMM, fields (..., G); finite, with finite gradients, for zero-length actions and
        scores of exactly 0 or 1 too.
    """
    config = default_config() if config is None else config
    actions = _as_float(actions)
    scores = jnp.maximum(_as_float(scores), 0.0)
    squared_norm = jnp.sum(actions * actions, axis=-1)
    has_direction = squared_norm > jnp.square(config.min_action_norm)
    # Both branches of a where are differentiated: atan2's gradient at (0, 0) is 0/0, so
    # zero-length actions are swapped for (1, 0) before it, not only after.
    safe = jnp.where(has_direction[..., None], actions, jnp.array([1.0, 0.0], actions.dtype))
    locs = jnp.where(has_direction, jnp.arctan2(safe[..., 1], safe[..., 0]), 0.0)
    total = jnp.sum(scores, axis=-1, keepdims=True)
    num_goals = scores.shape[-1]
    weights = jnp.where(total > 0, scores / jnp.where(total > 0, total, 1.0), 1.0 / num_goals)
    concentrations = jnp.where(has_direction, config.kappa_min + config.kappa_scale * weights, 0.0)
    return FVMM(locs=locs, concentrations=concentrations, weights=weights)


def grid_angles(num_angles: int) -> jax.Array:
    """The test grid theta_k = 2 pi k / K, k = 0 .. K - 1, (K,)."""
    return jnp.asarray(_grid_table(num_angles, 0)[0])


def _grid_table(num_angles: int, pad: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """theta_k, cos theta_k, sin theta_k for k = -pad .. K - 1 + pad, float32.

    Built on the host, once per trace; padded entries are copies of the ones they wrap to, so
    the density there equals the density at those grid points bit for bit.
    """
    index = np.arange(-pad, num_angles + pad) % num_angles
    theta = 2.0 * np.pi * index / num_angles
    return theta.astype(np.float32), np.cos(theta).astype(np.float32), np.sin(theta).astype(np.float32)


def _density(
    cos_theta: np.ndarray, sin_theta: np.ndarray, cos_loc: jax.Array, sin_loc: jax.Array, mixture: FVMM
) -> jax.Array:
    """Mixture density at the directions theta (N,), (..., N), from the means' unit vectors.

    cos(theta - mu_g) is expanded as cos theta cos mu_g + sin theta sin mu_g, so the (..., G, N)
    broadcast is one multiply-add and one exp per term, with no trigonometry, summed over the
    goal axis: one fusible elementwise-then-reduce. The direction axis is last so that it, not
    the short goal axis, is the one vectorised.
    """
    kappa = mixture.concentrations[..., None]
    cos_diff = cos_theta * cos_loc[..., None] + sin_theta * sin_loc[..., None]
    # w / (2 pi i0e(kappa)) * exp(kappa (cos - 1)) is the density without overflow; its
    # exponent is <= 0.
    scale = mixture.weights / (2.0 * np.pi * jax.scipy.special.i0e(mixture.concentrations))
    return jnp.sum(scale[..., None] * jnp.exp(kappa * (cos_diff - 1.0)), axis=-2)


def grid_density(mixture: FVMM, num_angles: int) -> jax.Array:
    """The FVMM density pi(theta_k | s) at the grid directions `grid_angles(num_angles)`.

    Args:
        mixture: the FVMM, fields (..., G).
        num_angles: K, a static int.

    Returns:
        (..., K) densities (not log).
    """
    _, cos_theta, sin_theta = _grid_table(num_angles, 0)
    return _density(cos_theta, sin_theta, jnp.cos(mixture.locs), jnp.sin(mixture.locs), mixture)


def _peak_unimodal(mixture: FVMM, config: VonMisesConfig) -> jax.Array:
    """Exactly one circular local maximum above the peak threshold.

    Local maxima are strict on the left and loose on the right, so a flat top two grid points
    wide counts once and a constant density has none. The density is evaluated at one extra
    direction each side (theta_{-1} = theta_{K-1}, theta_K = theta_0), so the neighbours are
    plain slices of one array rather than rolled copies.
    """
    _, cos_theta, sin_theta = _grid_table(config.num_angles, 1)
    padded = _density(cos_theta, sin_theta, jnp.cos(mixture.locs), jnp.sin(mixture.locs), mixture)
    density = padded[..., 1:-1]
    kappa_one = config.kappa_min + config.kappa_scale
    full_confidence_peak = 1.0 / (2.0 * np.pi * jax.scipy.special.i0e(kappa_one))
    is_peak = (
        (density > padded[..., :-2])
        & (density >= padded[..., 2:])
        & (density > config.peak_threshold * full_confidence_peak)
    )
    return jnp.sum(is_peak, axis=-1, dtype=jnp.int32) == 1


def _prominence_unimodal(mixture: FVMM, config: VonMisesConfig) -> jax.Array:
    """Exactly one local maximum with prominence above threshold * global maximum.

    The grid is rotated so its first point is the global maximum m. Walking from m either way
    round the circle, the lowest point passed before reaching a direction j is the running
    (prefix or suffix) minimum, and

        second = max_j [pi_j - max(min(pi_m .. pi_j), min(pi_j .. pi_m))]

    equals the largest prominence of any peak other than m: a peak's key col is no lower than
    these two minima (a taller point lies at or before m either way), and conversely the
    tallest point of the region above that level, reached from j, is a peak whose col is at
    most that level. So this is exact, with two cumulative minima and no sort. The global
    maximum's own prominence is pi_m - min_j pi_j.
    """
    num_angles = config.num_angles
    density = grid_density(mixture, num_angles)
    top = jnp.argmax(density, axis=-1, keepdims=True)
    rotated = jnp.take_along_axis(density, (top + jnp.arange(num_angles)) % num_angles, axis=-1)
    axis = rotated.ndim - 1
    col = jnp.maximum(jax.lax.cummin(rotated, axis=axis), jax.lax.cummin(rotated, axis=axis, reverse=True))
    top_value = rotated[..., 0]
    first = top_value - jnp.min(rotated, axis=-1)
    second = jnp.max(rotated - col, axis=-1)
    threshold = config.prominence_threshold * top_value
    return (first > threshold) & (second <= threshold)


def is_multimodal(mixture: FVMM, config: VonMisesConfig | None = None) -> jax.Array:
    """The decision-point test of Algorithm 2: is the FVMM multimodal?

    Evaluates the density on the grid theta_k = 2 pi k / K and counts significant circular
    local maxima, by height ("peak") or by prominence ("prominence"); the module docstring
    gives both rules. Exactly one significant maximum: unimodal (False); none or several:
    multimodal (True).

    Args:
        mixture: the FVMM, fields (..., G), weights summing to 1.
        config: method, grid size and thresholds; `default_config()` if None.

    Returns:
        (...) bool, True at decision points.
    """
    config = default_config() if config is None else config
    if config.method == "peak":
        return ~_peak_unimodal(mixture, config)
    return ~_prominence_unimodal(mixture, config)


def is_decision_point(
    actions: jax.typing.ArrayLike,
    scores: jax.typing.ArrayLike,
    config: VonMisesConfig | None = None,
) -> jax.Array:
    """`is_multimodal(from_subpolicies(actions, scores, config), config)`.

    Args:
        actions: sub-policy actions a^R_g, (..., G, 2).
        scores: goal scores b_g >= 0, (..., G).
        config: `default_config()` if None.

    Returns:
        (...) bool, True where the sub-policies disagree (the human should lead).
    """
    config = default_config() if config is None else config
    return is_multimodal(from_subpolicies(actions, scores, config), config)
