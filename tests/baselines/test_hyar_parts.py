"""HyAR's pieces (tart_jax/baselines/hyar.py, hyar_vae.py) against numpy on hand or tiny inputs: the ELBO terms and
dynamics target, the latent space constraint, masked nearest-embedding decoding, TD3's target and twin loss, and the
relabelling rule. The learner itself is in test_baseline_hyar.py."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tart_jax.baselines import hyar
from tart_jax.baselines import hyar_vae as rep

pytestmark = pytest.mark.timeout(120)

TOLERANCE = {"rtol": 1e-5, "atol": 1e-6}


def test_gaussian_kl_on_hand_numbers():
    mean = jnp.array([[0.0, 1.0], [0.5, -1.0]])
    log_std = jnp.log(jnp.array([[1.0, 2.0], [0.5, 1.0]]))
    # per element -1/2 (1 + log s^2 - m^2 - s^2): 0, 2 - ln 2, ln 2 - 1/4, 1/2; their mean is 2.25 / 4
    assert float(rep.gaussian_kl(mean, log_std)) == pytest.approx(0.5625, rel=1e-6)


def test_elbo_terms_and_weighted_sum_match_numpy():
    rng = np.random.default_rng(0)
    reconstruction, continuous = rng.uniform(-1, 1, (2, 5, 2))
    predicted, delta = rng.uniform(-1, 1, (2, 5, 7))
    mean, log_std = rng.normal(size=(2, 5, 3))
    weights = (1.0, 2.0, 0.5)
    total, terms = rep.vae_loss_terms(
        *map(jnp.asarray, (reconstruction, predicted, mean, log_std, continuous, delta)), weights
    )
    kl = np.mean(-0.5 * (1 + 2 * log_std - mean**2 - np.exp(2 * log_std)))
    dynamics, parameter = np.mean((predicted - delta) ** 2), np.mean((reconstruction - continuous) ** 2)
    np.testing.assert_allclose(float(terms["loss_dynamics"]), dynamics, **TOLERANCE)
    np.testing.assert_allclose(float(terms["loss_parameter"]), parameter, **TOLERANCE)
    np.testing.assert_allclose(float(terms["loss_kl"]), kl, **TOLERANCE)
    np.testing.assert_allclose(float(total), dynamics + 2 * parameter + 0.5 * kl, **TOLERANCE)


def test_dynamics_target_halves_the_change_of_the_vector_features():
    vector = jnp.array([[1.0, -1.0, 0.25], [0.0, 0.0, 0.0]])
    next_vector = jnp.array([[-1.0, 1.0, 0.25], [0.5, -0.5, 1.0]])
    np.testing.assert_allclose(
        np.asarray(rep.dynamics_target(vector, next_vector)), [[-1.0, 1.0, 0.0], [0.25, -0.25, 0.5]]
    )  # features in [-1, 1] -> the change in [-1, 1], the tanh head's range


def test_lsc_box_is_the_reference_percentile_border_and_maps_both_ways():
    latents = np.random.default_rng(2).normal(size=(250, 3)).astype(np.float32)
    low, high = rep.lsc_box(jnp.asarray(latents), 2.0)
    ordered = np.sort(latents, axis=0)
    border = int(2.0 * 250 / 100)  # 5: the reference's int(range_rate * N / 100)
    np.testing.assert_array_equal(np.asarray(low), ordered[border])
    np.testing.assert_array_equal(np.asarray(high), ordered[250 - border - 1])
    np.testing.assert_allclose(np.asarray(low), np.percentile(latents, 2, axis=0), atol=0.05)
    low, high = jnp.array([-2.0, 0.0, 1.0]), jnp.array([2.0, 4.0, 3.0])
    np.testing.assert_allclose(np.asarray(rep.to_latent(jnp.array([-1.0, 0.0, 1.0]), low, high)), [-2.0, 2.0, 3.0])
    np.testing.assert_allclose(np.asarray(rep.to_latent(jnp.array([0.5, -0.5, 0.0]), low, high)), [1.0, 1.0, 2.0])
    policy = rep.to_policy(jnp.array([1.0, 5.0, 0.0]), low, high)  # out of the box: clipped to [-1, 1]
    np.testing.assert_allclose(np.asarray(policy), [0.5, 1.0, -1.0])


def test_nearest_embedding_decoding_respects_the_mask():
    table = jnp.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]])
    embedding = jnp.array([[0.9, 0.1], [-0.8, 0.3], [-0.8, 0.3], [0.1, -0.9]])
    mask = jnp.array([[True, True, True], [True, True, True], [True, True, False], [False, False, True]])
    distance = ((np.asarray(embedding)[:, None] - np.asarray(table)[None]) ** 2).sum(-1)
    expected = np.argmin(np.where(np.asarray(mask), distance, np.inf), axis=1)
    np.testing.assert_array_equal(np.asarray(rep.nearest_option(embedding, table, mask)), expected)
    np.testing.assert_array_equal(expected, [0, 2, 1, 2])  # row 2: option 2 is nearest but masked


def test_td3_target_takes_the_min_of_twin_targets_at_the_smoothed_action():
    key = jax.random.PRNGKey(3)
    next_action = jnp.array([[0.95, -0.2, 0.0], [-0.99, 0.5, 0.3], [0.1, 0.1, -1.0]])
    w1, w2 = np.array([1.0, -2.0, 0.5]), np.array([-1.0, 0.5, 2.0])
    reward, terminated = jnp.array([1.0, -0.5, 0.2]), jnp.array([0.0, 1.0, 0.0])
    target = hyar.td3_target(
        key, next_action, lambda a: (a @ w1, a @ w2), reward, terminated, gamma=0.9, policy_noise=0.3, noise_clip=0.2
    )
    noise = np.clip(0.3 * np.asarray(jax.random.normal(key, next_action.shape)), -0.2, 0.2)
    smoothed = np.clip(np.asarray(next_action) + noise, -1.0, 1.0)
    expected = np.asarray(reward) + 0.9 * (1 - np.asarray(terminated)) * np.minimum(smoothed @ w1, smoothed @ w2)
    np.testing.assert_allclose(np.asarray(target), expected, **TOLERANCE)


class LinearTwin:
    """Stand-in critic: Q1 = a @ w1, Q2 = a @ w2."""

    def apply(self, params, obs, action):
        return action @ params["w1"], action @ params["w2"]


def test_twin_critic_loss_sums_both_mse():
    rng = np.random.default_rng(4)
    params = {"w1": jnp.asarray(rng.normal(size=3)), "w2": jnp.asarray(rng.normal(size=3))}
    action, target = rng.uniform(-1, 1, (6, 3)), rng.normal(size=6)
    loss, q1 = hyar.twin_critic_loss(params, LinearTwin(), None, jnp.asarray(action), jnp.asarray(target))
    w1, w2 = np.asarray(params["w1"]), np.asarray(params["w2"])
    expected = np.mean((action @ w1 - target) ** 2) + np.mean((action @ w2 - target) ** 2)
    np.testing.assert_allclose(float(loss), expected, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(q1), action @ w1, rtol=1e-5)


def test_relabelling_rule_on_hand_cases():
    table = jnp.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]])
    embedding = np.array([[0.9, 0.1], [0.9, 0.1], [-0.9, 0.0], [0.2, 0.9]])
    latent = np.array([[0.1], [0.2], [0.3], [0.4]])
    option = np.array([0, 1, 1, 1])
    mask = np.array([[True] * 3, [True] * 3, [True, True, False], [True] * 3])
    error = np.array([0.1, 0.5, 0.6, 0.49])  # against 5 x 0.1: kept, >= (relabelled), relabelled, kept
    reencoded = np.array([[-0.5], [0.7], [1.5], [0.0]])
    noise = np.full((4, 2), 0.3)
    record, stale_embedding, stale_latent = hyar.relabel_records(
        jnp.asarray(np.concatenate([embedding, latent], -1)),
        jnp.asarray(option),
        jnp.asarray(mask),
        table,
        jnp.asarray(error),
        jnp.float32(0.1),
        jnp.asarray(reencoded),
        jnp.asarray(noise),
    )
    # row 0 decodes to 0 (kept); row 1 to 0, not 1 (relabelled to e_1 + noise, clipped); row 2 decodes to 2 without
    # the mask but to 1 with it (kept); row 3 to 1 (kept)
    np.testing.assert_array_equal(np.asarray(stale_embedding), [False, True, False, False])
    np.testing.assert_array_equal(np.asarray(stale_latent), [False, True, True, False])
    expected = np.array([[0.9, 0.1, 0.1], [0.3, 1.0, 0.7], [-0.9, 0.0, 1.0], [0.2, 0.9, 0.4]])
    np.testing.assert_allclose(np.asarray(record), expected, **TOLERANCE)
