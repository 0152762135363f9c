"""The unrolled short-axis reductions (arbjax/unrolled.py) against the jnp/jax.nn reductions they
replace: their CUDA forms (run here on the CPU) give the same values, bit for bit for sums,
max/min/argmax and `all`, the same gradients and NaN/inf behaviour; lowered for CUDA they hold
no reduction, and elsewhere they are the reductions themselves."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from arbjax import unrolled


class U:
    """The CUDA forms, called directly."""
    sum = staticmethod(unrolled._sum)
    max = staticmethod(unrolled._max)
    min = staticmethod(unrolled._min)
    all = staticmethod(unrolled._all)
    argmax = staticmethod(unrolled._argmax)
    norm = staticmethod(unrolled._norm)
    logsumexp = staticmethod(unrolled._logsumexp)
    softmax = staticmethod(unrolled._softmax)


PUBLIC = [unrolled.sum_last, unrolled.max_last, unrolled.min_last, unrolled.norm_last, unrolled.logsumexp_last,
          unrolled.softmax_last, unrolled.argmax_last, lambda x: unrolled.all_last(x > 0)]


def _samples(n: int, lead=(5, 4)) -> np.ndarray:
    rng = np.random.default_rng(n)
    x = rng.normal(size=lead + (n,)).astype(np.float32) * np.float32(3.0)
    x[0, 0] = 0.0  # a zero vector
    x[1, 1, 0] = x[1, 1, -1]  # ties
    return x


@pytest.mark.parametrize("n", [1, 2, 3, 7])
def test_values_match_the_jnp_reductions_bit_for_bit(n):
    x = jnp.asarray(_samples(n))
    chex.assert_trees_all_equal(U.sum(x), jnp.sum(x, axis=-1))
    chex.assert_trees_all_equal(U.sum(x, keepdims=True), jnp.sum(x, axis=-1, keepdims=True))
    chex.assert_trees_all_equal(U.max(x), jnp.max(x, axis=-1))
    chex.assert_trees_all_equal(U.min(x, keepdims=True), jnp.min(x, axis=-1, keepdims=True))
    chex.assert_trees_all_equal(U.argmax(x), jnp.argmax(x, axis=-1).astype(jnp.int32))
    chex.assert_trees_all_equal(U.all(x > -1.0), jnp.all(x > -1.0, axis=-1))
    chex.assert_trees_all_close(U.norm(x), jnp.linalg.norm(x, axis=-1), rtol=2e-7, atol=0)
    chex.assert_trees_all_close(U.logsumexp(x), jax.nn.logsumexp(x, axis=-1), rtol=1e-7, atol=1e-7)
    chex.assert_trees_all_close(U.softmax(x), jax.nn.softmax(x, axis=-1), rtol=1e-7, atol=1e-8)


def test_values_inside_jit_match_too():
    x = jnp.asarray(_samples(3))
    f = jax.jit(lambda x: (U.sum(x), U.logsumexp(x), U.softmax(x)))
    g = jax.jit(lambda x: (jnp.sum(x, -1), jax.nn.logsumexp(x, -1), jax.nn.softmax(x, -1)))
    chex.assert_trees_all_close(f(x), g(x), rtol=1e-7, atol=1e-8)


def test_gradients_match():
    x = jnp.asarray(_samples(3))[2:].reshape(-1, 3)  # no zero row: the norm's gradient is defined

    def both(fn_unrolled, fn_ref):
        ga = jax.grad(lambda x: jnp.sum(jnp.sin(fn_unrolled(x))))(x)
        gb = jax.grad(lambda x: jnp.sum(jnp.sin(fn_ref(x))))(x)
        chex.assert_trees_all_close(ga, gb, rtol=1e-6, atol=1e-7)

    both(unrolled.sum_last, lambda x: jnp.sum(x, -1))
    both(unrolled.norm_last, lambda x: jnp.linalg.norm(x, axis=-1))
    both(unrolled.logsumexp_last, lambda x: jax.nn.logsumexp(x, -1))
    both(lambda x: U.softmax(x)[..., 0], lambda x: jax.nn.softmax(x, -1)[..., 0])
    both(unrolled.max_last, lambda x: jnp.max(x, -1))


def test_nan_and_inf_behave_as_the_reductions():
    x = jnp.array([[1.0, jnp.nan, 3.0], [jnp.nan, jnp.nan, 0.0], [-jnp.inf, -jnp.inf, -jnp.inf],
                   [jnp.inf, 1.0, 2.0]], jnp.float32)
    chex.assert_trees_all_equal(U.argmax(x), jnp.argmax(x, axis=-1).astype(jnp.int32))
    chex.assert_trees_all_equal(U.max(x), jnp.max(x, axis=-1))
    chex.assert_trees_all_equal(U.min(x), jnp.min(x, axis=-1))
    chex.assert_trees_all_equal(U.logsumexp(x), jax.nn.logsumexp(x, axis=-1))
    chex.assert_trees_all_equal(U.softmax(x), jax.nn.softmax(x, axis=-1))


def test_no_reduction_is_left_when_lowered_for_cuda_and_the_reduction_elsewhere():
    x = jnp.ones((4, 3), jnp.float32)
    for fn in PUBLIC:
        cuda = jax.jit(fn).trace(x).lower(lowering_platforms=("cuda",)).as_text()
        cpu = jax.jit(fn).trace(x).lower(lowering_platforms=("cpu",)).as_text()
        assert "reduce" not in cuda and "reduce" in cpu, fn
    # On the CPU the functions are the reductions: the same values, bit for bit.
    y = jnp.asarray(_samples(3))
    chex.assert_trees_all_equal(jax.jit(unrolled.logsumexp_last)(y), jax.jit(lambda y: jax.nn.logsumexp(y, -1))(y))
    chex.assert_trees_all_equal(jax.jit(unrolled.softmax_last)(y), jax.jit(lambda y: jax.nn.softmax(y, -1))(y))
    chex.assert_trees_all_equal(jax.jit(unrolled.norm_last)(y), jax.jit(lambda y: jnp.linalg.norm(y, axis=-1))(y))


def test_long_axes_take_the_reduction_and_bad_shapes_are_named():
    # A scene of many goals: the reduction itself, on every platform (no unrolled chain of 20).
    x = jnp.asarray(_samples(20))
    chex.assert_trees_all_equal(unrolled.sum_last(x), jnp.sum(x, axis=-1))
    chex.assert_trees_all_equal(unrolled.argmax_last(x), jnp.argmax(x, axis=-1).astype(jnp.int32))
    cuda = jax.jit(unrolled.sum_last).trace(x).lower(lowering_platforms=("cuda",)).as_text()
    assert "reduce" in cuda
    chex.assert_trees_all_equal(unrolled.sum_last(jnp.ones((2, 0))), jnp.zeros(2))
    for fn in (unrolled.sum_last, U.sum):
        with pytest.raises(ValueError, match="scalar"):
            fn(jnp.float32(1.0))
    with pytest.raises(ValueError, match="got 17"):
        U.sum(jnp.ones((2, 17)))
