"""Each loss in tart_jax/losses.py against a plain numpy loop, hand-computed cases and gradient-routing checks."""

from __future__ import annotations

import math
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tart_jax import losses

pytestmark = pytest.mark.timeout(120)

TOLERANCE = {"rtol": 1e-5, "atol": 1e-5}


# ----------------------------------------------------------------------------------------------- numpy references


def gae_reference(rewards, values, next_values, terminated, done, gamma, gae_lambda):
    """Backward loop over t, one env at a time."""
    num_steps, num_envs = rewards.shape
    advantages = np.zeros((num_steps, num_envs))
    for b in range(num_envs):
        running = 0.0
        for t in reversed(range(num_steps)):
            bootstrap = 0.0 if terminated[t, b] else next_values[t, b]
            delta = rewards[t, b] + gamma * bootstrap - values[t, b]
            if done[t, b]:
                running = 0.0
            running = delta + gamma * gae_lambda * running
            advantages[t, b] = running
    return advantages, advantages + values


def ppo_reference(log_prob, old_log_prob, advantages, clip_eps, mask):
    total, clipped, kl, count = 0.0, 0.0, 0.0, 0
    columns = (log_prob.ravel(), old_log_prob.ravel(), advantages.ravel(), mask.ravel())
    for lp, olp, adv, keep in zip(*columns, strict=True):
        if not keep:
            continue
        ratio = math.exp(lp - olp)
        bounded = min(max(ratio, 1.0 - clip_eps), 1.0 + clip_eps)
        total += min(ratio * adv, bounded * adv)
        clipped += abs(ratio - 1.0) > clip_eps
        kl += (ratio - 1.0) - (lp - olp)
        count += 1
    return -total / count, clipped / count, kl / count


def value_reference(values, old_values, returns, clip_eps):
    total = 0.0
    for v, old, target in zip(values.ravel(), old_values.ravel(), returns.ravel(), strict=True):
        error = (v - target) ** 2
        if clip_eps is not None:
            v_clipped = old + min(max(v - old, -clip_eps), clip_eps)
            error = max(error, (v_clipped - target) ** 2)
        total += 0.5 * error
    return total / values.size


def bilinear_reference(x, y, w, temperature):
    logits = np.zeros((x.shape[0], y.shape[0]))
    for i in range(x.shape[0]):
        for j in range(y.shape[0]):
            logits[i, j] = sum(x[i, a] * w[a, b] * y[j, b] for a in range(w.shape[0]) for b in range(w.shape[1]))
    return logits / temperature


def info_nce_reference(anchors, candidates, w, temperature, positive_mask, valid_mask):
    """Explicit loops over anchors i and candidates j; returns (loss, accuracy, count)."""
    logits = bilinear_reference(anchors, candidates, w, temperature)
    total, correct, count = 0.0, 0, 0
    for i in range(len(anchors)):
        if not valid_mask[i]:
            continue
        numerator, denominator, best_j, best_logit = 0.0, 0.0, None, -np.inf
        has_positive = False
        for j in range(len(candidates)):
            if not valid_mask[j]:
                continue
            denominator += math.exp(logits[i, j])
            if positive_mask[i, j]:
                numerator += math.exp(logits[i, j])
                has_positive = True
            if logits[i, j] > best_logit:
                best_j, best_logit = j, logits[i, j]
        if not has_positive:
            continue
        total += -math.log(numerator / denominator)
        correct += bool(positive_mask[i, best_j])
        count += 1
    if count == 0:
        return 0.0, 0.0, 0
    return total / count, correct / count, count


def random_nce_batch(seed, num=12, dim=5):
    rng = np.random.default_rng(seed)
    anchors = rng.normal(size=(num, dim)).astype(np.float32)
    candidates = rng.normal(size=(num, dim)).astype(np.float32)
    w = (rng.normal(size=(dim, dim)) / np.sqrt(dim)).astype(np.float32)
    positive_mask = rng.random((num, num)) < 0.2
    positive_mask[np.arange(num), np.arange(num)] = rng.random(num) < 0.8  # some anchors lose their diagonal
    valid_mask = rng.random(num) < 0.7
    positive_mask[np.flatnonzero(valid_mask)[0]] = False  # a valid anchor with no positive at all: no loss
    return anchors, candidates, w, positive_mask, valid_mask


# ---------------------------------------------------------------------------------------------------------- GAE


@pytest.mark.parametrize("seed", [0, 1])
def test_gae_matches_numpy_loop(seed):
    rng = np.random.default_rng(seed)
    shape = (9, 4)
    rewards, values, next_values = (rng.normal(size=shape).astype(np.float32) for _ in range(3))
    terminated = rng.random(shape) < 0.15
    truncated = ~terminated & (rng.random(shape) < 0.15)
    done = terminated | truncated
    advantages, returns = jax.jit(losses.gae)(rewards, values, next_values, terminated, done, 0.97, 0.9)
    expected_advantages, expected_returns = gae_reference(rewards, values, next_values, terminated, done, 0.97, 0.9)
    np.testing.assert_allclose(advantages, expected_advantages, **TOLERANCE)
    np.testing.assert_allclose(returns, expected_returns, **TOLERANCE)


def test_gae_hand_computed_truncation_keeps_bootstrap_termination_zeroes_it():
    # t=0 ordinary; t=1 truncated (bootstrap V(final_obs)=4 kept, recursion cut); t=2 terminated (bootstrap 10 dropped)
    rewards = np.array([[1.0], [2.0], [3.0]], np.float32)
    values = np.array([[0.5], [1.0], [2.0]], np.float32)
    next_values = np.array([[1.0], [4.0], [10.0]], np.float32)
    terminated = np.array([[False], [False], [True]])
    done = np.array([[False], [True], [True]])
    advantages, returns = losses.gae(rewards, values, next_values, terminated, done, 0.9, 0.5)
    # A_2 = 3 - 2 = 1;  A_1 = 2 + 0.9 * 4 - 1 = 4.6;  A_0 = (1 + 0.9 * 1 - 0.5) + 0.9 * 0.5 * 4.6 = 3.47
    np.testing.assert_allclose(advantages[:, 0], [3.47, 4.6, 1.0], **TOLERANCE)
    np.testing.assert_allclose(returns[:, 0], [3.97, 5.6, 3.0], **TOLERANCE)


# ---------------------------------------------------------------------------------------------------------- PPO


@pytest.mark.parametrize("seed", [0, 1])
def test_ppo_policy_loss_matches_numpy(seed):
    rng = np.random.default_rng(seed)
    shape = (6, 5)
    old_log_prob = rng.normal(size=shape).astype(np.float32)
    log_prob = (old_log_prob + 0.4 * rng.normal(size=shape)).astype(np.float32)
    advantages = rng.normal(size=shape).astype(np.float32)
    mask = rng.random(shape) < 0.7
    loss, aux = jax.jit(losses.ppo_policy_loss)(log_prob, old_log_prob, advantages, 0.2, mask)
    expected_loss, expected_clip, expected_kl = ppo_reference(log_prob, old_log_prob, advantages, 0.2, mask)
    np.testing.assert_allclose(loss, expected_loss, **TOLERANCE)
    np.testing.assert_allclose(aux["clip_fraction"], expected_clip, **TOLERANCE)
    np.testing.assert_allclose(aux["approx_kl"], expected_kl, **TOLERANCE)
    unmasked_loss, _ = losses.ppo_policy_loss(log_prob, old_log_prob, advantages, 0.2)
    np.testing.assert_allclose(unmasked_loss, ppo_reference(log_prob, old_log_prob, advantages, 0.2, mask | True)[0])


def test_ppo_policy_loss_hand_computed_clipping_both_signs():
    ratios = np.array([1.5, 0.5, 1.5, 0.5, 1.0], np.float32)
    advantages = np.array([1.0, 1.0, -1.0, -1.0, 2.0], np.float32)
    old_log_prob = np.zeros(5, np.float32)
    log_prob = np.log(ratios)
    loss, aux = losses.ppo_policy_loss(log_prob, old_log_prob, advantages, 0.2)
    # surrogates: min(1.5, 1.2)=1.2 (clipped), 0.5, min(-1.5, -1.2)=-1.5, min(-0.5, -0.8)=-0.8 (clipped), 2
    np.testing.assert_allclose(loss, -(1.2 + 0.5 - 1.5 - 0.8 + 2.0) / 5, **TOLERANCE)
    np.testing.assert_allclose(aux["clip_fraction"], 0.8, **TOLERANCE)
    expected_kl = (2 * (0.5 - math.log(1.5)) + 2 * (-0.5 + math.log(2.0))) / 5
    np.testing.assert_allclose(aux["approx_kl"], expected_kl, **TOLERANCE)
    # clipped entries pass no gradient; the rest get -ratio * A / 5
    grad = jax.grad(lambda lp: losses.ppo_policy_loss(lp, old_log_prob, advantages, 0.2)[0])(log_prob)
    np.testing.assert_allclose(grad, [0.0, -0.1, 0.3, 0.0, -0.4], **TOLERANCE)


# -------------------------------------------------------------------------------------------------------- value


@pytest.mark.parametrize("clip_eps", [None, 0.3])
def test_value_loss_matches_numpy(clip_eps):
    rng = np.random.default_rng(3)
    values, old_values, returns = (rng.normal(size=(7, 3)).astype(np.float32) for _ in range(3))
    loss = jax.jit(partial(losses.value_loss, clip_eps=clip_eps))(values, old_values, returns)
    np.testing.assert_allclose(loss, value_reference(values, old_values, returns, clip_eps), **TOLERANCE)


def test_value_loss_hand_computed():
    values = np.array([1.0, 3.0], np.float32)
    old_values = np.array([0.0, 2.0], np.float32)
    returns = np.array([2.0, 2.5], np.float32)
    # unclipped errors 1, 0.25; clipped values 0.5, 2.5 give 2.25, 0; the max keeps 2.25, 0.25
    np.testing.assert_allclose(losses.value_loss(values, old_values, returns), 0.5 * 1.25 / 2, **TOLERANCE)
    np.testing.assert_allclose(losses.value_loss(values, old_values, returns, 0.5), 0.5 * 2.5 / 2, **TOLERANCE)
    masked = losses.value_loss(values, old_values, returns, 0.5, mask=np.array([False, True]))
    np.testing.assert_allclose(masked, 0.5 * 0.25, **TOLERANCE)


# ---------------------------------------------------------------------------------------------------- InfoNCE


def test_bilinear_similarity_matches_numpy():
    rng = np.random.default_rng(4)
    x, y, w = (rng.normal(size=shape).astype(np.float32) for shape in [(3, 4), (5, 4), (4, 4)])
    logits = jax.jit(losses.bilinear_similarity)(x, y, w, 0.5)
    assert logits.shape == (3, 5)
    np.testing.assert_allclose(logits, bilinear_reference(x, y, w, 0.5), rtol=1e-5, atol=1e-4)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_info_nce_matches_numpy_loops(seed):
    anchors, candidates, w, positive_mask, valid_mask = random_nce_batch(seed)
    loss, aux = jax.jit(losses.info_nce)(anchors, candidates, w, 0.5, positive_mask, valid_mask)
    expected_loss, expected_accuracy, expected_count = info_nce_reference(
        anchors, candidates, w, 0.5, positive_mask, valid_mask
    )
    assert 0 < expected_count < valid_mask.sum()
    np.testing.assert_allclose(loss, expected_loss, rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(aux["nce_accuracy"], expected_accuracy, **TOLERANCE)
    assert int(aux["num_valid"]) == expected_count


def test_info_nce_hard_negatives_join_each_anchors_denominator_only():
    """Extra per-anchor negatives (`TrainConfig.nce_hard_negatives`): the numpy loops with anchor i's own extra
    logits added to its denominator, never to its numerator; invalid extras change nothing."""
    anchors, candidates, w, positive_mask, valid_mask = random_nce_batch(6)
    rng = np.random.default_rng(7)
    hard = rng.normal(size=(len(anchors), 2, anchors.shape[1])).astype(np.float32)
    hard_valid = rng.random((len(anchors), 2)) < 0.7
    loss, aux = jax.jit(losses.info_nce)(anchors, candidates, w, 0.5, positive_mask, valid_mask, hard, hard_valid)
    logits = bilinear_reference(anchors, candidates, w, 0.5)
    total, count = 0.0, 0
    for i in range(len(anchors)):
        positives = [j for j in range(len(anchors)) if valid_mask[i] and valid_mask[j] and positive_mask[i, j]]
        if not positives:
            continue
        denominator = sum(math.exp(logits[i, j]) for j in range(len(anchors)) if valid_mask[j])
        denominator += sum(math.exp(float(anchors[i] @ w @ hard[i, e]) / 0.5) for e in range(2) if hard_valid[i, e])
        total += -math.log(sum(math.exp(logits[i, j]) for j in positives) / denominator)
        count += 1
    np.testing.assert_allclose(loss, total / count, rtol=1e-5, atol=1e-4)
    plain, _ = losses.info_nce(anchors, candidates, w, 0.5, positive_mask, valid_mask)
    assert float(loss) > float(plain)
    none_valid, _ = losses.info_nce(anchors, candidates, w, 0.5, positive_mask, valid_mask, hard, hard_valid & False)
    np.testing.assert_allclose(none_valid, plain, **TOLERANCE)


def test_info_nce_invalid_candidates_are_masked_not_padded():
    anchors, candidates, w, positive_mask, valid_mask = random_nce_batch(5)
    loss, _ = losses.info_nce(anchors, candidates, w, 0.5, positive_mask, valid_mask)
    scrambled = candidates.copy()
    scrambled[~valid_mask] = 100.0  # invalid candidates: any value, no effect
    scrambled_anchors = anchors.copy()
    scrambled_anchors[~valid_mask] = -100.0
    loss_scrambled, _ = losses.info_nce(scrambled_anchors, scrambled, w, 0.5, positive_mask, valid_mask)
    np.testing.assert_allclose(loss, loss_scrambled, **TOLERANCE)


def test_info_nce_gradients_finite_and_all_invalid_batch_is_zero():
    anchors, candidates, w, positive_mask, valid_mask = random_nce_batch(6)
    grad_fn = jax.jit(jax.grad(lambda *args: losses.info_nce(*args)[0], argnums=(0, 1, 2)))
    grads = grad_fn(anchors, candidates, w, 0.5, positive_mask, valid_mask)
    assert all(np.all(np.isfinite(g)) for g in grads)
    assert np.any(grads[2] != 0.0)
    none_valid = np.zeros_like(valid_mask)
    loss, aux = losses.info_nce(anchors, candidates, w, 0.5, positive_mask, none_valid)
    assert float(loss) == 0.0 and int(aux["num_valid"]) == 0 and np.isfinite(aux["nce_accuracy"])
    grads = grad_fn(anchors, candidates, w, 0.5, positive_mask, none_valid)
    for grad in grads:
        np.testing.assert_array_equal(grad, 0.0)


def test_info_nce_single_positive_is_textbook_eq6():
    anchors, candidates, w, _, _ = random_nce_batch(7, num=8)
    num = len(anchors)
    loss, _ = losses.info_nce(anchors, candidates, w, 0.2, np.eye(num, dtype=bool), np.ones(num, bool))
    logits = anchors.astype(np.float64) @ w @ candidates.T / 0.2
    # Eq. (6): -log(exp(sim(h_t, p_t)) / (exp(sim(h_t, p_t)) + sum over negatives exp(sim(h_t, v))))
    per_anchor = []
    for t in range(num):
        negatives = sum(math.exp(logits[t, j]) for j in range(num) if j != t)
        per_anchor.append(-math.log(math.exp(logits[t, t]) / (math.exp(logits[t, t]) + negatives)))
    np.testing.assert_allclose(loss, np.mean(per_anchor), rtol=1e-5, atol=1e-4)


def test_info_nce_hand_computed():
    # D = 1, W = 1, tau = 1: logits [[2, -2], [-1, 1]]
    anchors = np.array([[2.0], [-1.0]], np.float32)
    candidates = np.array([[1.0], [-1.0]], np.float32)
    w = np.ones((1, 1), np.float32)
    loss, aux = losses.info_nce(anchors, candidates, w, 1.0, np.eye(2, dtype=bool), np.ones(2, bool))
    np.testing.assert_allclose(loss, (math.log1p(math.exp(-4.0)) + math.log1p(math.exp(-2.0))) / 2, **TOLERANCE)
    assert float(aux["nce_accuracy"]) == 1.0 and int(aux["num_valid"]) == 2
    # every candidate a positive: the ratio is 1 and the loss 0
    loss, _ = losses.info_nce(anchors, candidates, w, 1.0, np.ones((2, 2), bool), np.ones(2, bool))
    np.testing.assert_allclose(loss, 0.0, atol=1e-6)


# ---------------------------------------------------------------------------------------------------------- VQ


def random_vq_batch(seed, num=10, num_codes=6, dim=3):
    rng = np.random.default_rng(seed)
    h = rng.normal(size=(num, dim)).astype(np.float32)
    codebook = rng.normal(size=(num_codes, dim)).astype(np.float32)
    h_hat = rng.normal(size=(num, dim)).astype(np.float32)
    return h, h_hat, codebook


@pytest.mark.parametrize("seed", [0, 1])
def test_vq_assign_matches_numpy_argmin(seed):
    h, _, codebook = random_vq_batch(seed, num=40)
    indices, distances = jax.jit(losses.vq_assign)(h, codebook)
    expected = np.array([[np.sum((h[n] - codebook[m]) ** 2) for m in range(len(codebook))] for n in range(len(h))])
    assert indices.dtype == jnp.int32 and indices.shape == (40,)
    np.testing.assert_array_equal(indices, np.argmin(expected, axis=1))
    np.testing.assert_allclose(distances, expected, rtol=1e-5, atol=1e-5)


def test_vq_loss_matches_numpy():
    h, h_hat, codebook = random_vq_batch(2)
    indices, _ = losses.vq_assign(h, codebook)
    loss, aux = jax.jit(losses.vq_loss)(h, h_hat, codebook, indices, 0.25)
    reconstruction = np.mean([np.sum((h[n] - h_hat[n]) ** 2) for n in range(len(h))])
    commitment = np.mean([np.sum((h[n] - codebook[indices[n]]) ** 2) for n in range(len(h))])
    np.testing.assert_allclose(aux["reconstruction"], reconstruction, **TOLERANCE)
    np.testing.assert_allclose(aux["codebook"], commitment, **TOLERANCE)  # same value forward, different gradients
    np.testing.assert_allclose(aux["commitment"], commitment, **TOLERANCE)
    np.testing.assert_allclose(loss, reconstruction + 1.25 * commitment, **TOLERANCE)


def test_vq_loss_gradient_routing():
    h, h_hat, codebook = random_vq_batch(3)
    indices, _ = losses.vq_assign(h, codebook)
    num = len(h)

    def term_grads(name):
        term = lambda h, codebook: losses.vq_loss(h, h_hat, codebook, indices, 0.25)[1][name]  # noqa: E731
        return jax.grad(term, argnums=(0, 1))(h, codebook)

    expected_codebook_grad = np.zeros_like(codebook)
    for n in range(num):
        expected_codebook_grad[indices[n]] += 2.0 * (codebook[indices[n]] - h[n]) / num
    grad_h, grad_codebook = term_grads("codebook")  # ||sg[h] - c_i||^2 moves the codebook only
    np.testing.assert_array_equal(grad_h, 0.0)
    np.testing.assert_allclose(grad_codebook, expected_codebook_grad, **TOLERANCE)
    grad_h, grad_codebook = term_grads("commitment")  # ||h - sg[c_i]||^2 moves h only
    np.testing.assert_allclose(grad_h, 2.0 * (h - codebook[indices]) / num, **TOLERANCE)
    np.testing.assert_array_equal(grad_codebook, 0.0)


def test_vq_quantize_straight_through():
    h, _, codebook = random_vq_batch(4)
    upstream = np.random.default_rng(4).normal(size=h.shape).astype(np.float32)
    q_st, q, indices = jax.jit(losses.vq_quantize)(h, codebook)
    np.testing.assert_allclose(q, codebook[np.asarray(indices)], **TOLERANCE)
    np.testing.assert_allclose(q_st, q, **TOLERANCE)
    grad_h, grad_codebook = jax.grad(lambda h, c: jnp.sum(losses.vq_quantize(h, c)[0] * upstream), argnums=(0, 1))(
        h, codebook
    )
    np.testing.assert_allclose(grad_h, upstream, **TOLERANCE)
    np.testing.assert_array_equal(grad_codebook, 0.0)
    # q itself is the codebook's path: gradients land on the assigned rows only, none on h
    grad_h, grad_codebook = jax.grad(lambda h, c: jnp.sum(losses.vq_quantize(h, c)[1] * upstream), argnums=(0, 1))(
        h, codebook
    )
    np.testing.assert_array_equal(grad_h, 0.0)
    expected = np.zeros_like(codebook)
    np.add.at(expected, np.asarray(indices), upstream)
    np.testing.assert_allclose(grad_codebook, expected, **TOLERANCE)


def test_code_usage_perplexity_and_dead_codes():
    usage_fn = jax.jit(losses.code_usage, static_argnames="num_codes")
    uniform = usage_fn(jnp.tile(jnp.arange(4, dtype=jnp.int32), 3), num_codes=4)
    np.testing.assert_allclose(uniform["perplexity"], 4.0, **TOLERANCE)
    assert int(uniform["dead_codes"]) == 0
    np.testing.assert_array_equal(uniform["usage"], [3, 3, 3, 3])
    single = usage_fn(jnp.full((7,), 2, jnp.int32), num_codes=5)
    np.testing.assert_allclose(single["perplexity"], 1.0, **TOLERANCE)
    assert int(single["dead_codes"]) == 4
    indices = np.random.default_rng(5).integers(0, 3, size=50).astype(np.int32)  # codes 3..5 never used
    mixed = usage_fn(indices, num_codes=6)
    counts = np.bincount(indices, minlength=6)
    probs = counts[counts > 0] / counts.sum()
    np.testing.assert_array_equal(mixed["usage"], counts)
    np.testing.assert_allclose(mixed["perplexity"], np.exp(-np.sum(probs * np.log(probs))), **TOLERANCE)
    assert int(mixed["dead_codes"]) == 3
