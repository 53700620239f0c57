"""TART's representation losses on the agent's modules: lambda_NCE * L_NCE (Eq. 6, Sec. III-B) and
lambda_VQ * L_VQ (Eq. 9, Sec. III-C) of a minibatch, and the codebook restart between epochs.

InfoNCE runs over blocks of `nce_envs` env columns (`grouped_info_nce`), so the similarity matrix's cost does
not grow with the square of the PPO minibatch. The losses themselves are `losses.info_nce` and `losses.vq_loss`;
this module builds their inputs (contexts h, futures p, the positive mask, the codebook) from the agent.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from tart_jax import losses, segments
from tart_jax.config import TrainConfig
from tart_jax.tart import Agent


def representation_loss(
    agent: Agent, params, z_ext: jax.Array, done_ext: jax.Array, option, pre_tanh, key, terms=("nce", "vq")
) -> tuple[jax.Array, dict]:
    """lambda_NCE * L_NCE (Eq. 6) + lambda_VQ * L_VQ (Eq. 9) on a minibatch of whole env columns.

    Args:
        z_ext: (K - 1 + T, B, Z) phi of the K - 1 observations before the rollout and of the rollout's T.
        done_ext: (K - 1 + T, B) bool episode ends of those steps.
        option: (T, B) stored a_d; pre_tanh: (T, B, D) stored pre-tanh a_c (u_c = psi_c(tanh(.))).
        key: PRNG key of the negatives' shuffle and of the codebook-restart candidates.
        terms: static subset of ("nce", "vq") to compute (each also needs its config switch).

    Returns:
        (weighted loss, (metrics, restart)) where restart = {"usage": (M,) assignments per code in this
        minibatch, "candidates": (M, code_dim) sg[h] of random contexts} (empty without VQ).
        Contexts are always defined (the episode-start padding is what the policy sees); a segment counts for
        L_NCE only when its future a_{t:t+K-1,c} stays inside the episode and the rollout. L_VQ covers every
        context.
    """
    config = agent.config
    k = config.history_len
    z, done = z_ext[k - 1 :], done_ext[k - 1 :]
    num_steps, num_envs = done.shape
    z_windows, _ = segments.history_windows(z, done, k, initial_history=z_ext[: k - 1], initial_done=done_ext[: k - 1])
    h = agent.apply(params, z_windows, option, method=Agent.context)  # (T, B, code_dim)
    flat_h = segments.flatten_time_env(h)
    total, metrics, restart = jnp.float32(0.0), {}, {}
    shuffle_key, restart_key = jax.random.split(key)
    if config.use_nce and "nce" in terms:
        future, future_valid = segments.future_windows(jnp.tanh(pre_tanh), done, k)  # (T, B, K, D), (T, B)
        p = agent.apply(params, future, method=Agent.future)  # (T, B, code_dim)
        w = agent.apply(params, method=Agent.bilinear_w)
        hard = None
        if config.nce_hard_negatives == "reversed":
            # the anchor's own future with its time order reversed: the same actions, the wrong order, so a
            # projector that only sums up the actions cannot tell it from the positive (a window whose reversal
            # equals it, e.g. one heading held K steps, is left out)
            reversed_future = future[:, :, ::-1]
            differs = jnp.any(jnp.abs(reversed_future - future) > 1e-6, axis=(-2, -1))
            hard = (agent.apply(params, reversed_future, method=Agent.future)[:, :, None], differs[:, :, None])
        nce, nce_aux = grouped_info_nce(
            h, p, future_valid, segments.episode_ids(done), w, config, shuffle_key, hard_negatives=hard
        )
        total = total + config.lambda_nce * nce
        metrics |= {"loss_nce": nce, "nce_accuracy": nce_aux["nce_accuracy"]}
    if config.use_vq and "vq" in terms:
        codebook = agent.apply(params, method=Agent.codes)
        q_straight_through, _, index = losses.vq_quantize(flat_h, codebook)
        h_hat = agent.apply(params, q_straight_through, method=Agent.reconstruct)
        vq, vq_aux = losses.vq_loss(flat_h, h_hat, codebook, index, config.vq_beta)
        total = total + config.lambda_vq * vq
        metrics |= {"loss_vq": vq, "vq_commitment": vq_aux["commitment"]}
        rows = jax.random.choice(restart_key, flat_h.shape[0], (config.num_codes,), replace=False)
        restart = {
            "usage": losses.code_usage(index, config.num_codes)["usage"],
            "candidates": jax.lax.stop_gradient(flat_h[rows]),
        }
    return total, (metrics, restart)


def grouped_info_nce(
    h: jax.Array,
    p: jax.Array,
    valid: jax.Array,
    episode_id: jax.Array,
    w: jax.Array,
    config: TrainConfig,
    key,
    hard_negatives: tuple[jax.Array, jax.Array] | None = None,
) -> tuple[jax.Array, dict]:
    """InfoNCE (Eq. 6) over blocks of `nce_envs` env columns: each block's T * nce_envs segments are one batch.

    Negatives come from the other steps and envs of the block; positives add the adjacent segments of the same
    episode; the block is shuffled (Sec. III-B). Blocks bound the (N, N) similarity matrix, whose cost would
    otherwise grow with the square of the PPO minibatch (8192 segments at 1024 envs and 4 minibatches).

    Args:
        h, p: (T, B, D) contexts and futures; valid, episode_id: (T, B); w: (D, D); key: PRNG key.
        hard_negatives: optional ((T, B, E, D) extra negatives of each anchor, (T, B, E) bool which count).

    Returns:
        (loss, aux): the mean over all counted anchors of all blocks, and the pooled "nce_accuracy".
    """
    num_steps, num_envs = valid.shape
    group = min(config.nce_envs, num_envs)
    if num_envs % group:
        raise ValueError(f"a minibatch of {num_envs} envs is not divisible into InfoNCE blocks of nce_envs = {group}")
    num_groups = num_envs // group
    split = lambda x: jnp.moveaxis(x.reshape((num_steps, num_groups, group, *x.shape[2:])), 1, 0)  # noqa: E731

    flat_index = jnp.arange(num_steps * group)
    step, env = flat_index // group, flat_index % group  # flatten_time_env order

    if hard_negatives is None:
        hard, hard_valid = jnp.zeros((num_steps, num_envs, 0, h.shape[-1])), jnp.zeros((num_steps, num_envs, 0), bool)
    else:
        hard, hard_valid = hard_negatives

    def block(h, p, valid, episode_id, hard, hard_valid, key):
        # the temporal shuffle: one permutation of the block's segments, with the positive mask built from the
        # permuted ids (equal to permuting the mask's rows and columns, segments.shuffle_negatives, minus an
        # (N, N) gather); the full-block InfoNCE below is invariant to it (tests/tart/test_segments.py)
        order = jax.random.permutation(key, num_steps * group)
        flat = segments.flatten_time_env
        valid, episode_id = jnp.ravel(valid)[order], jnp.ravel(episode_id)[order]
        positives = segments.positive_mask_from_ids(step[order], env[order], episode_id, valid, config.positive_window)
        extra = (flat(hard)[order], flat(hard_valid)[order]) if hard.shape[-2] else (None, None)
        loss, aux = losses.info_nce(flat(h)[order], flat(p)[order], w, config.temperature, positives, valid, *extra)
        return loss, aux["nce_accuracy"], aux["num_valid"].astype(jnp.float32)

    keys = jax.random.split(key, num_groups)
    loss, accuracy, counted = jax.vmap(block)(
        split(h), split(p), split(valid), split(episode_id), split(hard), split(hard_valid), keys
    )
    weights = counted / jnp.maximum(counted.sum(), 1.0)
    return jnp.sum(weights * loss), {"nce_accuracy": jnp.sum(weights * accuracy), "num_valid": counted.sum()}


def restart_dead_codes(params, usage: jax.Array, candidates: jax.Array):
    """Codebook-collapse remedy (`TrainConfig.codebook_restart`, our addition; off = the paper's plain VQ).

    Entries that no context of the last epoch chose are moved onto contexts h of the batch (the "dead code
    restart" of Dhariwal et al. 2020, Jukebox; Zeghidour et al. 2021). A non-gradient write outside the loss.

    Args:
        params: Agent params holding a codebook; usage: (M,) assignment counts; candidates: (M, code_dim).

    Returns:
        params with codebook[m] = candidates[m] where usage[m] == 0.
    """
    codes = params["params"]["codebook"]["codes"]
    new_codes = jnp.where((usage == 0)[:, None], candidates, codes)
    inner = {**params["params"], "codebook": {**params["params"]["codebook"], "codes": new_codes}}
    return {**params, "params": inner}
