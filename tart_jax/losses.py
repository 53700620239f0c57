"""Pure, jittable losses: GAE, PPO clipping, the bilinear InfoNCE of Eq. (6) and the VQ objective of Eqs. (7), (9).

Every function takes and returns float32 arrays with the shapes written in its docstring; none holds state.
Shapes: T rollout steps, B parallel envs, N anchors / segments, D embedding size, M codebook entries.
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp

# A finite stand-in for -inf in masked logits: logsumexp over a fully masked row stays finite and so do its grads.
_MASKED_LOGIT = -1e30


def masked_mean(x: jax.Array, mask: jax.Array) -> jax.Array:
    """Mean of `x` over entries where `mask` is nonzero; 0 when the mask is empty. Same shapes, scalar out."""
    mask = mask.astype(jnp.float32)
    return jnp.sum(x * mask) / jnp.maximum(jnp.sum(mask), 1.0)


def gae(
    rewards: jax.Array,
    values: jax.Array,
    next_values: jax.Array,
    terminated: jax.Array,
    done: jax.Array,
    gamma: float,
    gae_lambda: float,
) -> tuple[jax.Array, jax.Array]:
    """Generalised advantage estimation over a rollout, computed backwards with `lax.scan`.

    Args:
        rewards: (T, B) r_t.
        values: (T, B) V(s_t).
        next_values: (T, B) V(s_{t+1}); for a step truncated by the time limit, V(info["final_obs"]).
        terminated: (T, B) bool or float; zeroes the bootstrap V(s_{t+1}) (only termination does).
        done: (T, B) terminated | truncated; cuts the recursion so no advantage leaks across episodes.
        gamma: discount factor.
        gae_lambda: GAE lambda.

    Returns:
        advantages: (T, B) A_t = delta_t + gamma * lambda * (1 - done_t) * A_{t+1},
            with delta_t = r_t + gamma * (1 - terminated_t) * V(s_{t+1}) - V(s_t).
        returns: (T, B) advantages + values, the critic's regression target.
    """
    chex.assert_rank(rewards, 2)
    chex.assert_equal_shape([rewards, values, next_values, terminated, done])
    not_terminated = 1.0 - terminated.astype(jnp.float32)
    not_done = 1.0 - done.astype(jnp.float32)
    deltas = rewards + gamma * not_terminated * next_values - values  # (T, B)

    def backward_step(next_advantage: jax.Array, step: tuple[jax.Array, jax.Array]) -> tuple[jax.Array, jax.Array]:
        delta, step_not_done = step  # (B,), (B,)
        advantage = delta + gamma * gae_lambda * step_not_done * next_advantage
        return advantage, advantage

    _, advantages = jax.lax.scan(backward_step, jnp.zeros_like(deltas[0]), (deltas, not_done), reverse=True)
    return advantages, advantages + values


def ppo_policy_loss(
    log_prob: jax.Array,
    old_log_prob: jax.Array,
    advantages: jax.Array,
    clip_eps: float,
    mask: jax.Array | None = None,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """PPO's clipped surrogate (Schulman et al. 2017, Eq. (7)), negated to be minimised.

    Args:
        log_prob: (...) log pi_theta(a|s) under the current parameters.
        old_log_prob: (...) log pi_old(a|s) stored at collection time.
        advantages: (...) advantage estimates (normalise them beforehand if wanted).
        clip_eps: the clipping radius epsilon.
        mask: (...) bool or float, which entries count; all of them when None.

    Returns:
        loss: () -mean(min(ratio * A, clip(ratio, 1 - eps, 1 + eps) * A)) over masked entries.
        aux: "clip_fraction" () share of masked entries with |ratio - 1| > eps;
            "approx_kl" () mean((ratio - 1) - log ratio), the low-variance KL(old || new) estimator.
    """
    chex.assert_equal_shape([log_prob, old_log_prob, advantages])
    mask = jnp.ones_like(log_prob) if mask is None else mask
    chex.assert_equal_shape([log_prob, mask])
    log_ratio = log_prob - old_log_prob
    ratio = jnp.exp(log_ratio)
    surrogate = jnp.minimum(ratio * advantages, jnp.clip(ratio, 1.0 - clip_eps, 1.0 + clip_eps) * advantages)
    loss = -masked_mean(surrogate, mask)
    aux = {
        "clip_fraction": masked_mean((jnp.abs(ratio - 1.0) > clip_eps).astype(jnp.float32), mask),
        "approx_kl": masked_mean((ratio - 1.0) - log_ratio, mask),
    }
    return loss, aux


def value_loss(
    values: jax.Array,
    old_values: jax.Array,
    returns: jax.Array,
    clip_eps: float | None = None,
    mask: jax.Array | None = None,
) -> jax.Array:
    """Critic regression 0.5 * mean((V - R)^2), with PPO's optional value clipping.

    Args:
        values: (...) V(s) under the current parameters.
        old_values: (...) V(s) stored at collection time (only used when clipping).
        returns: (...) regression targets R (GAE returns).
        clip_eps: when given, V is also clipped to old_values +- clip_eps and the larger squared error is kept.
        mask: (...) bool or float, which entries count; all of them when None.

    Returns:
        loss: () the masked mean of 0.5 * max((V - R)^2, (V_clipped - R)^2), or of 0.5 * (V - R)^2 unclipped.
    """
    chex.assert_equal_shape([values, old_values, returns])
    mask = jnp.ones_like(values) if mask is None else mask
    chex.assert_equal_shape([values, mask])
    squared_error = jnp.square(values - returns)
    if clip_eps is not None:
        clipped_values = old_values + jnp.clip(values - old_values, -clip_eps, clip_eps)
        squared_error = jnp.maximum(squared_error, jnp.square(clipped_values - returns))
    return 0.5 * masked_mean(squared_error, mask)


def bilinear_similarity(x: jax.Array, y: jax.Array, w: jax.Array, temperature: float | jax.Array) -> jax.Array:
    """The learnable similarity sim(x, y) = x^T W y / tau of Eq. (6), for every pair.

    Args:
        x: (N, D) anchors.
        y: (M, D) candidates.
        w: (D, D) bilinear weight W.
        temperature: () tau > 0.

    Returns:
        logits: (N, M) logits[i, j] = x_i^T W y_j / tau.
    """
    chex.assert_rank([x, y, w], 2)
    chex.assert_shape(w, (x.shape[1], y.shape[1]))
    return (x @ w @ y.T) / temperature


def info_nce(
    anchors: jax.Array,
    candidates: jax.Array,
    w: jax.Array,
    temperature: float | jax.Array,
    positive_mask: jax.Array,
    valid_mask: jax.Array,
    hard_negatives: jax.Array | None = None,
    hard_valid: jax.Array | None = None,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Multi-positive InfoNCE (Eq. (6) with TACO-style adjacent-segment positives, Sec. III-B).

    Per valid anchor i: -log(sum_{j in P(i)} exp(s_ij) / sum_{j valid} exp(s_ij)), with s = sim(h, p); with only
    the diagonal as positive this is Eq. (6) exactly. Invalid candidates are left out of both sums (masked, not
    padded); invalid anchors, and anchors with no valid positive, add no loss.

    Args:
        anchors: (N, D) context embeddings h_t.
        candidates: (N, D) future embeddings p_t, candidate j belonging to segment j.
        w: (D, D) bilinear weight W.
        temperature: () tau > 0.
        positive_mask: (N, N) bool, [i, j] True when candidate j is a positive for anchor i.
        valid_mask: (N,) bool, False for segments crossing an episode boundary or the rollout end.
        hard_negatives: optional (N, E, D) extra candidates of each anchor, negatives only (added to its
            denominator); hard_valid (N, E) bool says which of them count.

    Returns:
        loss: () mean over counted anchors (valid, with a valid positive); 0 when none is counted.
        aux: "nce_accuracy" () share of counted anchors whose best-scoring valid candidate is a positive;
            "num_valid" () number of counted anchors.
    """
    num = anchors.shape[0]
    chex.assert_shape(candidates, (num, anchors.shape[1]))
    chex.assert_shape(positive_mask, (num, num))
    chex.assert_shape(valid_mask, (num,))
    valid_mask = valid_mask.astype(bool)
    logits = bilinear_similarity(anchors, candidates, w, temperature)  # (N, N)
    valid_pairs = valid_mask[:, None] & valid_mask[None, :]  # (N, N)
    positive_pairs = positive_mask.astype(bool) & valid_pairs  # (N, N)
    if hard_negatives is not None:
        chex.assert_shape(hard_negatives, (num, None, anchors.shape[1]))
        # s(h_i, x_ie) = h_i^T W x_ie / tau, the same similarity as the in-batch candidates
        extra = jnp.einsum("nd,de,nke->nk", anchors, w, hard_negatives) / temperature
        extra_valid = hard_valid.astype(bool) & valid_mask[:, None]
        logits = jnp.concatenate([logits, extra], axis=1)  # (N, N + E)
        valid_pairs = jnp.concatenate([valid_pairs, extra_valid], axis=1)
        positive_pairs = jnp.concatenate([positive_pairs, jnp.zeros_like(extra_valid)], axis=1)
    log_denominator = jax.nn.logsumexp(jnp.where(valid_pairs, logits, _MASKED_LOGIT), axis=1)  # (N,)
    log_numerator = jax.nn.logsumexp(jnp.where(positive_pairs, logits, _MASKED_LOGIT), axis=1)  # (N,)
    counted = jnp.any(positive_pairs, axis=1)  # (N,): valid anchor with at least one valid positive
    per_anchor = jnp.where(counted, log_denominator - log_numerator, 0.0)  # (N,)
    best = jnp.argmax(jnp.where(valid_pairs, logits, -jnp.inf), axis=1)  # (N,)
    best_is_positive = jnp.take_along_axis(positive_pairs, best[:, None], axis=1)[:, 0]  # (N,)
    aux = {
        "nce_accuracy": masked_mean(best_is_positive.astype(jnp.float32), counted),
        "num_valid": jnp.sum(counted.astype(jnp.int32)),
    }
    return masked_mean(per_anchor, counted), aux


def vq_assign(h: jax.Array, codebook: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Nearest codebook entry in L2, Eq. (7): i_t = argmin_m ||h_t - c_m||_2.

    Args:
        h: (N, D) embeddings to quantise.
        codebook: (M, D) entries c_m.

    Returns:
        indices: (N,) int32 index of the nearest entry.
        distances: (N, M) squared L2 distances ||h_n - c_m||^2 (same argmin as the L2 norm).
    """
    chex.assert_rank([h, codebook], 2)
    chex.assert_equal_shape_suffix([h, codebook], 1)
    distances = (
        jnp.sum(jnp.square(h), axis=1, keepdims=True)
        - 2.0 * h @ codebook.T
        + jnp.sum(jnp.square(codebook), axis=1)[None, :]
    )
    distances = jnp.maximum(distances, 0.0)  # the expanded form can dip below 0 by rounding
    return jnp.argmin(distances, axis=1).astype(jnp.int32), distances


def vq_quantize(h: jax.Array, codebook: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Quantise with Eq. (7) and pass gradients straight through (van den Oord et al. 2017).

    Args:
        h: (N, D) embeddings.
        codebook: (M, D) entries.

    Returns:
        q_st: (N, D) h + sg[q - h]: equals q forward, its gradient w.r.t. h is the identity and none reaches
            the codebook.
        q: (N, D) codebook[indices], differentiable w.r.t. the codebook only.
        indices: (N,) int32 assigned entries.
    """
    indices, _ = vq_assign(h, codebook)
    q = codebook[indices]
    q_st = h + jax.lax.stop_gradient(q - h)
    return q_st, q, indices


def vq_loss(
    h: jax.Array, h_hat: jax.Array, codebook: jax.Array, indices: jax.Array, beta: float
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """The VQ objective of Eq. (9): ||h - h_hat||^2 + ||sg[h] - c_i||^2 + beta * ||h - sg[c_i]||^2.

    Each squared norm is summed over D and averaged over N.

    Args:
        h: (N, D) embeddings h_t (encoder output).
        h_hat: (N, D) reconstruction of h_t decoded from the code (computed by the caller, e.g. from q_st).
        codebook: (M, D) entries.
        indices: (N,) int assigned entries i_t (from `vq_assign`).
        beta: commitment weight beta > 0.

    Returns:
        loss: () the sum of the three terms (commitment weighted by beta).
        aux: "reconstruction", "codebook", "commitment" () the unweighted terms.
    """
    chex.assert_rank([h, codebook], 2)
    chex.assert_equal_shape([h, h_hat])
    chex.assert_shape(indices, (h.shape[0],))
    assigned = codebook[indices]  # (N, D) c_{i_t}
    reconstruction = jnp.mean(jnp.sum(jnp.square(h - h_hat), axis=1))
    codebook_term = jnp.mean(jnp.sum(jnp.square(jax.lax.stop_gradient(h) - assigned), axis=1))
    commitment = jnp.mean(jnp.sum(jnp.square(h - jax.lax.stop_gradient(assigned)), axis=1))
    loss = reconstruction + codebook_term + beta * commitment
    return loss, {"reconstruction": reconstruction, "codebook": codebook_term, "commitment": commitment}


def code_usage(indices: jax.Array, num_codes: int) -> dict[str, jax.Array]:
    """How evenly the codebook is used by a batch of assignments.

    Args:
        indices: (N,) int assigned entries.
        num_codes: M, static.

    Returns:
        "usage": (M,) int32 count of each entry; "perplexity": () exp(entropy of the usage distribution),
        M for uniform use and 1 for a single entry; "dead_codes": () int32 number of unused entries.
    """
    chex.assert_rank(indices, 1)
    usage = jnp.bincount(indices, length=num_codes).astype(jnp.int32)  # (M,)
    probs = usage / jnp.maximum(jnp.sum(usage), 1)
    entropy = -jnp.sum(jnp.where(usage > 0, probs * jnp.log(jnp.where(usage > 0, probs, 1.0)), 0.0))
    return {
        "usage": usage,
        "perplexity": jnp.exp(entropy).astype(jnp.float32),
        "dead_codes": jnp.sum(usage == 0).astype(jnp.int32),
    }
