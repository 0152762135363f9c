"""Tests of arbjax.vonmises: scipy parity, hand-worked decision points, edge cases, shapes."""

import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import special, stats

from arbjax import vonmises

PEAK = vonmises.default_config()
PROMINENCE = dataclasses.replace(PEAK, method="prominence")
CONFIGS = pytest.mark.parametrize("config", [PEAK, PROMINENCE], ids=["peak", "prominence"])

# How far each default threshold may move, as a factor either way, without changing any golden
# verdict: the golden cases sit 1.2x (peak) and 3x (prominence) away from the defaults.
MARGIN = {"peak": 1.15, "prominence": 2.0}

# Jitted once here: op-by-op dispatch would make the file several times slower.
decision_point = jax.jit(vonmises.is_decision_point)
from_subpolicies = jax.jit(vonmises.from_subpolicies)
mixture_log_prob = jax.jit(vonmises.mixture_log_prob)
grid_density = jax.jit(vonmises.grid_density, static_argnums=1)


def directions(*degrees: float) -> np.ndarray:
    """Unit sub-policy actions pointing at the given angles, (G, 2) float32."""
    radians = np.deg2rad(np.asarray(degrees, dtype=np.float64))
    return np.stack([np.cos(radians), np.sin(radians)], axis=-1).astype(np.float32)


def scaled(config: vonmises.VonMisesConfig, factor: float) -> vonmises.VonMisesConfig:
    """`config` with the threshold of its method multiplied by `factor`."""
    field = f"{config.method}_threshold"
    return dataclasses.replace(config, **{field: getattr(config, field) * factor})


# ---------------------------------------------------------------- log-densities against scipy


def test_log_prob_matches_scipy():
    rng = np.random.default_rng(0)
    n = 4000
    x = rng.uniform(-np.pi, np.pi, n).astype(np.float32)
    loc = rng.uniform(-np.pi, np.pi, n).astype(np.float32)
    kappa = np.exp(rng.uniform(np.log(1e-3), np.log(1e3), n)).astype(np.float32)
    # The reference sees the same float32-rounded inputs, in float64.
    expected = stats.vonmises.logpdf(
        x.astype(np.float64), kappa.astype(np.float64), loc=loc.astype(np.float64)
    )
    actual = np.asarray(jax.jit(vonmises.log_prob)(x, loc, kappa))
    np.testing.assert_allclose(actual, expected, rtol=1e-5, atol=1e-5)


def test_log_prob_stable_at_zero_and_large_concentration():
    x = np.array([0.0, 1e-3, 0.3, 1.5, np.pi, -2.0], np.float32)
    # kappa = 0 is the uniform density, exactly -log(2 pi) everywhere.
    np.testing.assert_allclose(
        vonmises.log_prob(x, 0.0, 0.0), np.full(x.shape, -np.log(2 * np.pi)), rtol=1e-7
    )
    for kappa in (1e3, 5e3, 1e4):
        actual = np.asarray(vonmises.log_prob(x, 0.0, np.float32(kappa)))
        chex.assert_tree_all_finite(actual)
        # At the mode, log f = -log(2 pi i0e(kappa)) ~ 0.5 log(kappa / (2 pi)) = 3.67 at 1e4;
        # a log(i0(kappa)) form would be inf from kappa = 89 in float32.
        np.testing.assert_allclose(actual, stats.vonmises.logpdf(x, kappa), rtol=1e-5, atol=1e-4)


def test_log_prob_gradients_are_finite_and_right():
    grad = jax.jit(jax.grad(vonmises.log_prob, argnums=(0, 1, 2)))
    for kappa in (0.0, 1e-3, 1.0, 100.0, 1e4):
        for x, loc in ((0.0, 0.0), (0.4, 0.1), (np.pi, -np.pi), (-2.0, 1.5)):
            d_x, d_loc, d_kappa = grad(np.float32(x), np.float32(loc), np.float32(kappa))
            chex.assert_tree_all_finite((d_x, d_loc, d_kappa))
            x, loc = float(np.float32(x)), float(np.float32(loc))  # what the float32 code saw
            # d/dx log f = -kappa sin(x - mu);  d/dkappa log f = cos(x - mu) - I_1 / I_0.
            np.testing.assert_allclose(d_x, -kappa * np.sin(x - loc), rtol=1e-4, atol=1e-4)
            np.testing.assert_allclose(d_loc, kappa * np.sin(x - loc), rtol=1e-4, atol=1e-4)
            ratio = special.i1e(kappa) / special.i0e(kappa)
            np.testing.assert_allclose(d_kappa, np.cos(x - loc) - ratio, rtol=1e-4, atol=1e-5)
    # At kappa = 0 the derivative is cos(x - mu) (I_1(0) = 0), the one-sided finite difference.
    h = 1e-3
    finite_difference = (vonmises.log_prob(0.4, 0.1, h) - vonmises.log_prob(0.4, 0.1, 0.0)) / h
    np.testing.assert_allclose(grad(0.4, 0.1, 0.0)[2], finite_difference, atol=1e-3)


def test_mixture_integrates_to_one_and_matches_scipy():
    rng = np.random.default_rng(1)
    batch, goals, num_points = 16, 4, 4096
    locs = rng.uniform(-np.pi, np.pi, (batch, goals)).astype(np.float32)
    kappas = np.exp(rng.uniform(np.log(1e-2), np.log(100.0), (batch, goals))).astype(np.float32)
    kappas[:, 0] = 0.0  # a uniform component
    weights = rng.dirichlet(np.ones(goals), batch).astype(np.float32)
    weights[:4, 1] = 0.0  # a dropped component
    weights /= weights.sum(-1, keepdims=True)
    grid = np.linspace(-np.pi, np.pi, num_points, endpoint=False, dtype=np.float32)
    log_density = mixture_log_prob(grid[:, None], locs, kappas, weights)  # (points, batch)
    chex.assert_shape(log_density, (num_points, batch))
    # A rectangle rule over one period of a smooth periodic function is spectrally accurate.
    integral = np.exp(np.asarray(log_density, np.float64)).sum(0) * (2 * np.pi / num_points)
    np.testing.assert_allclose(integral, 1.0, atol=1e-4)
    components = stats.vonmises.pdf(grid[:, None, None], np.maximum(kappas, 1e-12), loc=locs)
    expected = np.log((weights * components).sum(-1))
    np.testing.assert_allclose(log_density, expected, rtol=1e-5, atol=1e-5)


def test_grid_density_matches_mixture_log_prob():
    rng = np.random.default_rng(2)
    mixture = vonmises.FVMM(
        locs=jnp.asarray(rng.uniform(-np.pi, np.pi, (6, 3)), jnp.float32),
        concentrations=jnp.asarray(rng.uniform(0.0, 40.0, (6, 3)), jnp.float32),
        weights=jnp.asarray(rng.dirichlet(np.ones(3), 6), jnp.float32),
    )
    angles = vonmises.grid_angles(32)
    expected = jnp.exp(mixture_log_prob(angles, mixture.locs[:, None], *[f[:, None] for f in mixture[1:]]))
    np.testing.assert_allclose(grid_density(mixture, 32), expected, rtol=1e-5, atol=1e-7)


# ------------------------------------------------------------- golden cases, worked by hand
#
# With kappa_g = 8 + 24 w_g and I_0(k) ~ e^k / sqrt(2 pi k), a component's peak density is about
# w_g sqrt(kappa_g / (2 pi)), so its height relative to a fully confident sub-policy
# (kappa = 32), the "peak" statistic, is about w_g sqrt(kappa_g / 32); at an angle delta from its
# mean it falls by exp(-kappa_g (1 - cos delta)). Defaults: peak significant above 0.52;
# prominence significant above 0.2 of the global maximum.

GOLDEN = {
    # Three co-directed sub-policies of equal score 1/3, kappa = 8 + 8 = 16 each: the middle one
    # is 1/3 sqrt(16/32) = 0.236 tall, and the two 8 degrees off add 2 * 0.236 *
    # exp(-16 (1 - cos 8)) = 2 * 0.236 * 0.856 = 0.404: 0.64 > 0.52, one peak (the spread,
    # 16 degrees, is under the width, about 14 degrees each side). Unimodal.
    "co-directed": (directions(0, 8, -8), [1 / 3, 1 / 3, 1 / 3], False),
    # Opposite, 0.5 each, kappa = 20: each peak 0.5 sqrt(20/32) = 0.395 < 0.52: no significant
    # peak. The valleys at +-90 degrees are exp(-20) ~ 2e-9 of a peak, so the second peak's
    # prominence is its full height, 1.0 of the maximum > 0.2. Multimodal.
    "opposite": (directions(0, 180), [0.5, 0.5], True),
    # Dominant 0.97, kappa = 8 + 23.3 = 31.3: 0.97 sqrt(31.3/32) = 0.96 > 0.52. The others,
    # kappa ~ 8.4, are at most 0.02 sqrt(8.4/32) = 0.010 tall: prominence <= 0.010 / 0.96 = 0.011
    # < 0.2. Unimodal (any directions of the others: see the sweep below).
    "dominant": (directions(0, 180, 90), [0.97, 0.02, 0.01], False),
    # Fig. 2c, clear intention: like "dominant", 0.973 sqrt(31.35/32) = 0.963; the others point
    # at their own objects, 110 and 130 degrees away, 0.021 sqrt(8.5/32) = 0.011 tall. Unimodal.
    "fig2c clear intention": (directions(0, 110, -130), [0.973, 0.021, 0.006], False),
    # Fig. 2d, similar sub-policies within 45 degrees: kappa = 9.3, 26.3, 12.4 at -25, 0, 20
    # degrees. At 0: 0.761 sqrt(26.3/32) = 0.689, plus 0.185 sqrt(12.4/32) exp(-12.4 (1 -
    # cos 20)) = 0.185 * 0.623 * 0.47 = 0.054, plus 0.054 * 0.539 * exp(-9.3 (1 - cos 25)) =
    # 0.012: 0.756 > 0.52. The small ones lie within 1.5 of their widths of the main mode, so
    # they make shoulders, not peaks: one local maximum. Unimodal.
    "fig2d similar sub-policies": (directions(-25, 0, 20), [0.054, 0.761, 0.185], False),
    # Fig. 2e, around an obstacle: 0.445 and 0.524 to either side, 80 degrees apart (kappa =
    # 18.7, 20.6), 0.031 straight at it (kappa 8.7). Tallest: 0.524 sqrt(20.6/32) = 0.420 < 0.52,
    # no significant peak. Second: 0.445 sqrt(18.7/32) = 0.340 over a valley of about 0.024 at
    # 0 degrees (0.031 sqrt(8.7/32) = 0.016 plus the two tails, 40 degrees out): prominence
    # (0.340 - 0.024) / 0.420 = 0.75 > 0.2. Multimodal.
    "fig2e around an obstacle": (directions(0, 40, -40), [0.031, 0.445, 0.524], True),
    # Fig. 2f, between two goals at +-70 degrees (kappa 20.1, 16.7), the third goal's 0.135
    # straight ahead (kappa 11.2). Tallest: 0.503 sqrt(20.1/32) = 0.398 < 0.52. Second: 0.362
    # sqrt(16.7/32) = 0.261; the best way from it to the taller peak passes the small bump at 0
    # (0.135 sqrt(11.2/32) = 0.080) but dips to about 0.02 at +-35 degrees: prominence
    # (0.261 - 0.02) / 0.398 = 0.61 > 0.2. Multimodal.
    "fig2f between two goals": (directions(0, 70, -70), [0.135, 0.503, 0.362], True),
}


@CONFIGS
@pytest.mark.parametrize("name", list(GOLDEN))
def test_golden_verdicts_with_margin(name, config):
    actions, scores, expected = GOLDEN[name]
    scores = np.asarray(scores, np.float32)
    for factor in (1.0, 1 / MARGIN[config.method], MARGIN[config.method]):
        verdict = decision_point(actions, scores, scaled(config, factor))
        assert bool(verdict) == expected, (name, config.method, factor)


@CONFIGS
@pytest.mark.parametrize("half_angle", [30.0, 40.0, 45.0])
def test_obstacle_sides_60_to_90_degrees_apart_are_multimodal(half_angle, config):
    # The Fig. 2e geometry with the two sides 60, 80 and 90 degrees apart: at 60 (kappa ~ 20,
    # width ~ 13 degrees each side) the valley is still 2.3 widths from either mode.
    actions = directions(0.0, half_angle, -half_angle)
    scores = np.array([0.031, 0.445, 0.524], np.float32)
    assert bool(decision_point(actions, scores, config))


@CONFIGS
def test_dominant_score_is_unimodal_whatever_the_others_point_at(config):
    rng = np.random.default_rng(3)
    others = rng.uniform(-180.0, 180.0, (512, 2))
    actions = np.stack([directions(0.0, a, b) for a, b in others])
    # Lengths do not matter, only directions; vary them too.
    actions = actions * rng.uniform(0.1, 3.0, actions.shape[:-1] + (1,)).astype(np.float32)
    scores = np.broadcast_to(np.array([0.97, 0.02, 0.01], np.float32), (512, 3))
    assert not np.any(decision_point(actions, scores, config))


@CONFIGS
@pytest.mark.parametrize("goals", [2, 5, 10])
def test_any_number_of_goals(goals, config):
    # G co-directed sub-policies of equal score, spread over 10 degrees: each kappa = 8 + 24 / G,
    # together about sqrt(kappa / 32) tall, >= sqrt(10.4 / 32) = 0.57 > 0.52 for G <= 10 (the
    # spread costs at most exp(-10.4 (1 - cos 5)) = 0.96). Unimodal.
    spread = np.linspace(-5.0, 5.0, goals)
    equal = np.full(goals, 1.0 / goals, np.float32)
    assert not bool(decision_point(directions(*spread), equal, config))
    # The same goals split into two groups 120 degrees apart: two modes. Multimodal.
    split = np.where(np.arange(goals) % 2 == 0, spread - 60.0, spread + 60.0)
    assert bool(decision_point(directions(*split), equal, config))


def _brute_force_unimodal(density: np.ndarray, threshold: float) -> bool:
    """Topographic prominence by walking from each circular local maximum, O(K^2)."""
    k = len(density)
    top = density.max()
    significant = 0
    for i in range(k):
        if not (density[i] > density[i - 1] and density[i] >= density[(i + 1) % k]):
            continue
        cols = []
        for step in (1, -1):
            lowest, j = density[i], i
            for _ in range(k - 1):
                j = (j + step) % k
                if density[j] > density[i]:
                    cols.append(lowest)
                    break
                lowest = min(lowest, density[j])
        prominence = density[i] - (max(cols) if cols else density.min())
        significant += prominence > threshold * top
    return significant == 1


def test_prominence_matches_brute_force():
    rng = np.random.default_rng(4)
    batch, goals, k = 300, 4, 48
    actions = rng.normal(size=(batch, goals, 2)).astype(np.float32)
    scores = rng.dirichlet(np.full(goals, 0.7), batch).astype(np.float32)
    for threshold in (0.05, 0.2, 0.5):
        config = dataclasses.replace(PROMINENCE, num_angles=k, prominence_threshold=threshold)
        mixture = from_subpolicies(actions, scores, config)
        density = np.asarray(grid_density(mixture, k))
        expected = np.array([not _brute_force_unimodal(d, threshold) for d in density])
        actual = np.asarray(jax.jit(vonmises.is_multimodal)(mixture, config))
        np.testing.assert_array_equal(actual, expected)
        assert 0.05 < expected.mean() < 0.95  # both verdicts occur


def test_methods_agree_on_most_random_states():
    # Not an identity (peak looks at height, prominence at shape), but on random states the two
    # should mostly agree (about 80% of Dirichlet(1) states; they part where a confident mode has
    # a real rival): a bug in either shows up as a coin flip, 50%.
    rng = np.random.default_rng(5)
    actions = rng.normal(size=(4096, 3, 2)).astype(np.float32)
    scores = rng.dirichlet(np.ones(3), 4096).astype(np.float32)
    agree = np.mean(decision_point(actions, scores, PEAK) == decision_point(actions, scores, PROMINENCE))
    assert agree > 0.7


# ------------------------------------------------------------------------------ edge cases


@CONFIGS
def test_zero_length_actions_are_uniform_components(config):
    actions = np.concatenate([directions(0, 8), np.zeros((1, 2), np.float32)])
    scores = np.array([0.45, 0.45, 0.1], np.float32)
    mixture = from_subpolicies(actions, scores, config)
    chex.assert_tree_all_finite(mixture)
    np.testing.assert_array_equal(mixture.concentrations[2], 0.0)
    np.testing.assert_array_equal(mixture.locs[2], 0.0)
    np.testing.assert_allclose(mixture.weights, scores, rtol=1e-6)
    # Two co-directed sub-policies, kappa 18.8: at either mean 0.45 sqrt(18.8/32) (1 + exp(-18.8
    # (1 - cos 8))) = 0.345 * 1.83 = 0.63 > 0.52 (the one peak, between them, is taller still),
    # over a 0.1 uniform floor (0.1 / (2 pi) / 2.26 = 0.007 of the reference). Unimodal.
    assert not bool(decision_point(actions, scores, config))
    # No sub-policy with a direction: a flat density, no significant peak. Multimodal.
    assert bool(decision_point(np.zeros((3, 2), np.float32), scores, config))


def test_zero_length_actions_have_finite_gradients():
    def log_density(actions, scores, x):
        mixture = vonmises.from_subpolicies(actions, scores)
        return vonmises.mixture_log_prob(x, *mixture)

    actions = np.concatenate([directions(30), np.zeros((2, 2), np.float32)])
    scores = np.array([0.0, 1.0, 0.0], np.float32)  # all the weight on a zero-length action
    value, grads = jax.jit(jax.value_and_grad(log_density, argnums=(0, 1, 2)))(actions, scores, 0.5)
    np.testing.assert_allclose(value, -np.log(2 * np.pi), rtol=1e-6)
    chex.assert_tree_all_finite(grads)


@CONFIGS
def test_scores_of_exactly_zero_and_one(config):
    actions = directions(0, 120, -120)
    # One-hot scores: a single component, 1 * sqrt(32/32) = 1 tall, nothing else. Unimodal.
    one_hot = np.array([0.0, 1.0, 0.0], np.float32)
    mixture = from_subpolicies(actions, one_hot, config)
    np.testing.assert_array_equal(mixture.weights, one_hot)
    np.testing.assert_allclose(mixture.concentrations, [8.0, 32.0, 8.0])
    assert not bool(decision_point(actions, one_hot, config))
    chex.assert_tree_all_finite(jax.grad(lambda x: vonmises.mixture_log_prob(x, *mixture))(1.0))
    # All-zero scores: equal weights 1/3, kappa 16 at 120 degrees apart, each 1/3 sqrt(16/32) =
    # 0.24 tall, three separated peaks. Multimodal.
    zeros = np.zeros(3, np.float32)
    mixture = from_subpolicies(actions, zeros, config)
    np.testing.assert_allclose(mixture.weights, np.full(3, 1 / 3), rtol=1e-6)
    assert bool(decision_point(actions, zeros, config))


@pytest.mark.parametrize(
    "field, value",
    [
        ("num_angles", 2),
        ("num_angles", 64.0),
        ("method", "valley"),
        ("kappa_min", -1.0),
        ("kappa_scale", -0.5),
        ("peak_threshold", -0.1),
        ("peak_threshold", 1.5),
        ("peak_threshold", float("nan")),
        ("prominence_threshold", -0.2),
        ("min_action_norm", -1e-6),
    ],
)
def test_config_rejects_bad_values(field, value):
    with pytest.raises(ValueError, match=f"{field}.*{value!r}"):
        vonmises.VonMisesConfig(**{field: value})


# ----------------------------------------------------------------- shapes, jit, vmap, traces


@CONFIGS
@pytest.mark.parametrize("goals", [3, 5])
def test_batched_shapes(goals, config):
    rng = np.random.default_rng(6)
    actions = rng.normal(size=(5, 7, goals, 2)).astype(np.float32)
    scores = rng.dirichlet(np.ones(goals), (5, 7)).astype(np.float32)
    mixture = from_subpolicies(actions, scores, config)
    chex.assert_shape(list(mixture), (5, 7, goals))
    chex.assert_tree_all_finite(mixture)
    chex.assert_shape(grid_density(mixture, config.num_angles), (5, 7, config.num_angles))
    chex.assert_shape(mixture_log_prob(np.zeros((5, 7), np.float32), *mixture), (5, 7))
    verdict = decision_point(actions, scores, config)
    chex.assert_shape(verdict, (5, 7))
    assert verdict.dtype == jnp.bool_
    # vmap over states gives what broadcasting does.
    mapped = jax.jit(jax.vmap(jax.vmap(vonmises.is_decision_point, (0, 0, None)), (0, 0, None)))
    np.testing.assert_array_equal(mapped(actions, scores, config), verdict)


def test_no_retracing_for_new_data_or_thresholds():
    chex.clear_trace_counter()

    @jax.jit
    @chex.assert_max_traces(n=1)
    def test(actions, scores, config):
        return vonmises.is_decision_point(actions, scores, config)

    rng = np.random.default_rng(7)
    for threshold in (0.3, 0.52, 0.7):
        actions = rng.normal(size=(64, 3, 2)).astype(np.float32)
        scores = rng.dirichlet(np.ones(3), 64).astype(np.float32)
        test(actions, scores, dataclasses.replace(PEAK, peak_threshold=threshold, kappa_min=threshold))


def test_threshold_sweep_is_a_vmap():
    actions, scores, _ = GOLDEN["fig2d similar sub-policies"]
    thresholds = jnp.array([0.3, 0.6, 0.7, 0.8])

    def verdict(threshold):
        return vonmises.is_decision_point(
            actions, scores, dataclasses.replace(PEAK, peak_threshold=threshold)
        )

    # The peak statistic of Fig. 2d is 0.756 (worked above): multimodal only above it.
    np.testing.assert_array_equal(jax.jit(jax.vmap(verdict))(thresholds), [False, False, False, True])
    # The same sweep as a vmap over a batched config, with a config-shaped in_axes.
    batched = dataclasses.replace(PEAK, peak_threshold=thresholds)
    axes = dataclasses.replace(
        PEAK,
        kappa_min=None,
        kappa_scale=None,
        peak_threshold=0,
        prominence_threshold=None,
        min_action_norm=None,
    )
    swept = jax.jit(jax.vmap(vonmises.is_decision_point, in_axes=(None, None, axes)))(
        actions, scores, batched
    )
    np.testing.assert_array_equal(swept, [False, False, False, True])
