"""The hybrid action distribution against numpy: masked categorical, tanh-Gaussian, the split log-prob."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tart_jax.distributions import (
    ARCTANH_EPSILON,
    HybridAction,
    hybrid_log_prob,
    masked_categorical,
    tanh_normal,
)

pytestmark = pytest.mark.timeout(120)

LOGITS = np.array(
    [[0.3, -1.2, 2.0, 0.0, 5.0, -0.7], [1.0, 1.0, 1.0, 1.0, 1.0, 1.0], [-3.0, 0.5, 0.2, 4.0, -2.0, 1.5]],
    np.float32,
)
MASK = np.array(
    [[True, True, False, True, False, True], [True, False, False, False, False, False], [True] * 5 + [False]]
)


def valid_softmax(logits, mask):
    """The softmax renormalised over the valid entries, in float64; masked entries 0."""
    shifted = np.where(mask, logits.astype(np.float64), -np.inf)
    exp = np.exp(shifted - shifted.max(axis=-1, keepdims=True))
    return exp / exp.sum(axis=-1, keepdims=True)


def test_masked_categorical_samples_never_masked_and_match_valid_softmax():
    num_samples = 100_000
    sample = jax.jit(lambda key: masked_categorical(LOGITS, MASK).sample(seed=key, sample_shape=(num_samples,)))
    draws = np.asarray(sample(jax.random.key(0)))
    assert draws.shape == (num_samples, 3)
    frequencies = np.stack([np.bincount(draws[:, row], minlength=6) / num_samples for row in range(3)])
    assert np.all(frequencies[~MASK] == 0.0)
    np.testing.assert_allclose(frequencies, valid_softmax(LOGITS, MASK), atol=0.01)


def test_masked_categorical_probabilities_entropy_and_log_prob_match_numpy():
    dist = masked_categorical(jnp.asarray(LOGITS), jnp.asarray(MASK))
    expected = valid_softmax(LOGITS, MASK)
    probs = np.asarray(dist.probs)
    assert np.all(probs[~MASK] == 0.0)
    np.testing.assert_allclose(probs, expected, atol=1e-6)
    with np.errstate(divide="ignore", invalid="ignore"):
        expected_entropy = -np.sum(np.where(MASK, expected * np.log(expected), 0.0), axis=-1)
    np.testing.assert_allclose(np.asarray(dist.entropy()), expected_entropy, atol=1e-5)
    assert float(dist.entropy()[1]) == 0.0  # a single valid action
    for action in range(6):
        log_prob = np.asarray(dist.log_prob(jnp.full((3,), action)))
        assert np.all(np.isfinite(log_prob))
        valid = MASK[:, action]
        np.testing.assert_allclose(log_prob[valid], np.log(expected[valid, action]), atol=1e-5)


def test_masked_categorical_gradient_skips_masked_logits_and_all_masked_is_uniform():
    gradient = jax.grad(lambda logits: masked_categorical(logits, MASK).entropy().sum())(jnp.asarray(LOGITS))
    assert np.all(np.isfinite(gradient)) and np.all(np.asarray(gradient)[~MASK] == 0.0)
    dist = masked_categorical(jnp.asarray(LOGITS[0]), jnp.zeros(6, bool))
    np.testing.assert_allclose(np.asarray(dist.probs), np.full(6, 1 / 6), atol=1e-6)
    np.testing.assert_allclose(float(dist.entropy()), math.log(6), atol=1e-6)


# (mean, std) of u, including a large mean that piles the mass of a against +1 and a wide std
TANH_PARAMETERS = [(0.0, 1.0), (0.5, 0.3), (-1.5, 2.0), (3.0, 0.5)]
# A grid on (-1 + 1e-6, 1 - 1e-6), uniform in u = arctanh(a) so that it resolves the density's spikes at the
# bounds (a uniform grid in a overshoots there), rounded to the float32 points log_prob actually sees.
GRID = np.unique(np.tanh(np.linspace(-1.0, 1.0, 200_001) * math.atanh(1.0 - 1e-6)).astype(np.float32))
GRID = GRID.astype(np.float64)


def gaussian_mass_on_grid(mean, std):
    """P(arctanh(GRID[0]) <= u <= arctanh(GRID[-1])) for u ~ N(mean, std^2): the mass the grid can see."""
    cdf = lambda x: 0.5 * (1.0 + math.erf((x - mean) / (std * math.sqrt(2.0))))  # noqa: E731
    return cdf(math.atanh(GRID[-1])) - cdf(math.atanh(GRID[0]))


def density_on_grid(mean, std):
    """p(a) on GRID (float64) for a 1-D tanh-Gaussian."""
    dist = tanh_normal(jnp.full((1,), mean), jnp.full((1,), math.log(std)))
    return np.exp(np.asarray(jax.jit(dist.log_prob)(GRID[:, None].astype(np.float32)), np.float64))


@pytest.mark.parametrize("mean, std", TANH_PARAMETERS)
def test_tanh_normal_density_integrates_to_one(mean, std):
    assert np.trapezoid(density_on_grid(mean, std), GRID) == pytest.approx(gaussian_mass_on_grid(mean, std), abs=1e-4)


@pytest.mark.parametrize("mean, std", TANH_PARAMETERS)
def test_tanh_normal_on_a_box_integrates_to_one_and_lands_in_it(mean, std):
    # a in [0, 1] (the air combat's stick box): a = 0.5 + 0.5 tanh(u), so p(a) = 2 p_tanh(2a - 1)
    dist = tanh_normal(jnp.full((1,), mean), jnp.full((1,), math.log(std)), bounds=((0.0,), (1.0,)))
    box = (GRID + 1.0) / 2.0
    density = np.exp(np.asarray(jax.jit(dist.log_prob)(box[:, None].astype(np.float32)), np.float64))
    assert np.trapezoid(density, box) == pytest.approx(gaussian_mass_on_grid(mean, std), abs=1e-4)
    interior = np.abs(GRID) < 0.9  # away from the bounds, where float32 rounding of a moves the steep density
    np.testing.assert_allclose(density[interior], 2.0 * density_on_grid(mean, std)[interior], rtol=1e-3)
    samples = np.asarray(dist.sample(jax.random.key(3)))
    pre_tanh = dist.sample_pre_tanh(jax.random.key(3))
    np.testing.assert_allclose(samples, 0.5 + 0.5 * np.tanh(np.asarray(pre_tanh)), atol=1e-7)
    assert float(dist.mode()[0]) == pytest.approx(0.5 + 0.5 * math.tanh(mean), abs=1e-6)
    unbounded = tanh_normal(jnp.full((1,), mean), jnp.full((1,), math.log(std)))
    u = jnp.linspace(-3.0, 3.0, 7)[:, None]
    np.testing.assert_allclose(dist.log_prob_pre_tanh(u), unbounded.log_prob_pre_tanh(u) - math.log(0.5), atol=1e-6)


def test_tanh_normal_on_minus_one_one_bounds_is_the_plain_tanh():
    plain = tanh_normal(jnp.array([0.3, -0.2]), jnp.array([-1.0, 0.5]))
    boxed = tanh_normal(jnp.array([0.3, -0.2]), jnp.array([-1.0, 0.5]), bounds=((-1.0, -1.0), (1.0, 1.0)))
    assert boxed.center is None and boxed.half_width is None  # the same formulas, bit for bit
    u = jnp.linspace(-4.0, 4.0, 9)[:, None] * jnp.ones(2)
    np.testing.assert_array_equal(boxed.log_prob_pre_tanh(u), plain.log_prob_pre_tanh(u))


def test_tanh_normal_2d_density_is_product_of_1d_densities():
    mean, log_std = np.array([0.4, -2.0], np.float32), np.array([-0.5, 0.3], np.float32)
    actions = jax.random.uniform(jax.random.key(1), (1000, 2), minval=-0.999, maxval=0.999)
    joint = tanh_normal(mean, log_std).log_prob(actions)
    marginals = [tanh_normal(mean[d : d + 1], log_std[d : d + 1]).log_prob(actions[:, d : d + 1]) for d in (0, 1)]
    np.testing.assert_allclose(joint, marginals[0] + marginals[1], rtol=1e-5, atol=1e-5)


def test_tanh_normal_log_prob_of_sample_matches_sample_and_log_prob():
    dist = tanh_normal(jnp.array([[0.2, -0.8, 1.5]] * 4), jnp.array([[-1.0, 0.0, 0.5]] * 4))
    keys = jax.random.split(jax.random.key(2), 2000)
    actions, log_probs = jax.vmap(dist.sample_and_log_prob)(keys)  # (2000, 4, 3), (2000, 4)
    assert actions.shape == (2000, 4, 3) and log_probs.shape == (2000, 4)
    np.testing.assert_array_equal(actions, jax.vmap(dist.sample)(keys))
    np.testing.assert_array_equal(actions, jnp.tanh(jax.vmap(dist.sample_pre_tanh)(keys)))
    inside = np.all(np.abs(actions) < 0.999, axis=-1)
    assert inside.mean() > 0.5
    np.testing.assert_allclose(np.asarray(dist.log_prob(actions))[inside], np.asarray(log_probs)[inside], atol=1e-3)


def test_tanh_normal_log_prob_pre_tanh_matches_closed_form():
    mean, log_std = np.array([0.3, -1.0], np.float32), np.array([-0.2, 0.4], np.float32)
    pre_tanh = np.array([[0.0, 0.0], [1.7, -3.2], [-6.0, 8.0], [0.5, -0.1]], np.float32)
    u, m, s = pre_tanh.astype(np.float64), mean.astype(np.float64), np.exp(log_std.astype(np.float64))
    expected = np.sum(
        -0.5 * ((u - m) / s) ** 2 - np.log(s) - 0.5 * np.log(2 * np.pi) - np.log(1 - np.tanh(u) ** 2), axis=-1
    )
    actual = tanh_normal(mean, log_std).log_prob_pre_tanh(pre_tanh)
    np.testing.assert_allclose(actual, expected, rtol=1e-5, atol=1e-4)


@pytest.mark.parametrize("mean, std", TANH_PARAMETERS)
def test_tanh_normal_entropy_estimate_matches_numerical_integral(mean, std):
    # -integral of p(a) log p(a) da, substituting a = tanh(u) (float64 numpy over +-12 std, so no mass near
    # the bounds is lost): p(a) da = N(u) du and log p(a) = log N(u) + 2 log cosh(u)
    pre_tanh = np.linspace(mean - 12 * std, mean + 12 * std, 200_001)
    log_normal = -0.5 * ((pre_tanh - mean) / std) ** 2 - math.log(std) - 0.5 * math.log(2 * math.pi)
    integral = -np.trapezoid(np.exp(log_normal) * (log_normal + 2 * np.log(np.cosh(pre_tanh))), pre_tanh)
    dist = tanh_normal(jnp.full((1,), mean), jnp.full((1,), math.log(std)))
    estimate = float(jax.jit(dist.entropy_estimate, static_argnums=1)(jax.random.key(3), 200_000))
    assert estimate == pytest.approx(integral, abs=0.02)
    assert float(dist.base_entropy()) == pytest.approx(0.5 * math.log(2 * math.pi * math.e) + math.log(std), abs=1e-5)
    assert float(dist.base_entropy()) >= estimate


def test_tanh_normal_gradients_are_finite_at_the_bounds():
    actions = jnp.array([[1.0 - 1e-7, -(1.0 - 1e-7)], [1.0, -1.0], [0.0, 0.5]])

    def total_log_prob(mean, log_std):
        return tanh_normal(mean, log_std).log_prob(actions).sum()

    mean, log_std = jnp.array([0.5, -0.5]), jnp.array([0.2, -1.0])
    value, gradients = jax.value_and_grad(total_log_prob, argnums=(0, 1))(mean, log_std)
    assert np.isfinite(value) and all(np.all(np.isfinite(g)) for g in gradients)
    # actions past the clip point get the density of the clip point
    dist = tanh_normal(mean, log_std)
    clip_point = jnp.array([1.0 - ARCTANH_EPSILON, -(1.0 - ARCTANH_EPSILON)])
    np.testing.assert_allclose(dist.log_prob(actions[1]), dist.log_prob(clip_point), rtol=1e-6)
    pre_tanh_gradients = jax.grad(
        lambda mean: tanh_normal(mean, jnp.zeros(2)).log_prob_pre_tanh(jnp.array([30.0, -30.0])), argnums=0
    )(jnp.zeros(2))
    assert np.all(np.isfinite(pre_tanh_gradients))


def test_tanh_normal_clips_log_std():
    dist = tanh_normal(jnp.zeros(3), jnp.array([-20.0, 0.0, 20.0]))
    np.testing.assert_array_equal(dist.log_std, [-5.0, 0.0, 2.0])


def test_hybrid_log_prob_returns_the_two_factors_apart():
    discrete_dist = masked_categorical(jnp.asarray(LOGITS), jnp.asarray(MASK))
    continuous_dist = tanh_normal(jnp.zeros((3, 2)), jnp.full((3, 2), -0.5))
    action = HybridAction(discrete=jnp.array([0, 0, 3]), pre_tanh=jnp.array([[0.1, -0.2], [2.0, 0.0], [-1.0, 4.0]]))
    log_prob_discrete, log_prob_continuous = jax.jit(hybrid_log_prob)(
        discrete_dist, continuous_dist, action.discrete, action.pre_tanh
    )
    np.testing.assert_array_equal(log_prob_discrete, discrete_dist.log_prob(action.discrete))
    np.testing.assert_allclose(log_prob_continuous, continuous_dist.log_prob_pre_tanh(action.pre_tanh), rtol=1e-6)
    np.testing.assert_allclose(log_prob_continuous, continuous_dist.log_prob(action.continuous), atol=1e-3)
