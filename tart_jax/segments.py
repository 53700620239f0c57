"""Pure, jittable segment construction for the TART contrastive objective (Sec. III-A/B, Eqs. (5), (6)).

From a rollout laid out (T, B, ...) with `done[t, b]` = the episode of env b ended at step t (so step t + 1 starts a
new one), these build the two sides of Eq. (5) and the masks of the InfoNCE of Eq. (6):

- `history_windows`: x_{t-K+1:t}, the state history fed to the context projector H (h_t);
- `future_windows`: x_{t:t+K-1}, the continuous maneuver segment fed to the future projector P (p_t);
- `episode_ids`, `flatten_time_env`, `segment_positive_mask`: the TACO-style positives (temporally adjacent segments
  of the same episode, Sec. III-B) over the flattened batch;
- `shuffle_negatives`: the temporal shuffle of the batch ("negatives are temporally shuffled within a batch").

Windows that cross an episode boundary or leave the rollout are marked invalid (masked out, not silently padded),
but always hold finite values. `x` may be a single array or a pytree of arrays (e.g. a dict observation) that all
share the leading (T, B) axes. Shapes: T rollout steps, B parallel envs, K horizon, N = T * B segments, D embedding.
"""

from __future__ import annotations

from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp


def _gather_steps(x_ext: jax.Array, step_index: jax.Array) -> jax.Array:
    """x_ext (S, B, ...), step_index (T, B, K) int -> (T, B, K, ...): out[t, b, j] = x_ext[step_index[t, b, j], b]."""
    env_index = jnp.arange(x_ext.shape[1])[None, :, None]  # (1, B, 1)
    return x_ext[step_index, env_index]


def history_windows(
    x: chex.ArrayTree,
    done: jax.Array,
    k: int,
    initial_history: chex.ArrayTree | None = None,
    initial_done: jax.Array | None = None,
) -> tuple[chex.ArrayTree, jax.Array]:
    """Past windows x_{t-K+1:t} of Eq. (5), oldest first and the current step last.

    Padding: a window position outside t's episode (or before the rollout / supplied history) repeats the earliest
    available item of t's episode, i.e. its first item when the episode starts inside the data. That is also what
    a policy can feed at inference during the first K - 1 steps of an episode. Such windows are marked invalid.

    Args:
        x: (T, B, ...) per-step items (z_t, obs, ...), or a pytree of such arrays.
        done: (T, B) bool, the episode ended at step t.
        k: K >= 1, static window length.
        initial_history: (K - 1, B, ...) the last K - 1 items of the previous rollout (same pytree structure as x),
            so windows at the rollout start can be valid. Without it they are invalid.
        initial_done: (K - 1, B) bool, the `done` flags of those K - 1 steps; required with `initial_history`.

    Returns:
        windows: (T, B, K, ...) windows[t, b, j] = x[t - K + 1 + j, b] (negative steps index the history).
        valid: (T, B) bool, True iff steps t - K + 1 .. t all lie in t's episode and in the data: no episode end
            among steps t - K + 1 .. t - 1, and t - K + 1 >= 0 (or >= -(K - 1) with a history).
    """
    if k < 1:
        raise ValueError(f"window length k must be >= 1, got {k}")
    if (initial_history is None) != (initial_done is None):
        raise ValueError("initial_history and initial_done must be given together")
    chex.assert_rank(done, 2)
    num_steps, num_envs = done.shape
    done = done.astype(bool)
    num_prefix = k - 1
    if initial_history is None:
        # Placeholder steps that each end an episode: no window reaching into them is valid, and the episode-start
        # search below never selects them, so their zeros never appear in a window.
        x_ext = jax.tree.map(
            lambda leaf: jnp.concatenate([jnp.zeros((num_prefix,) + leaf.shape[1:], leaf.dtype), leaf]), x
        )
        done_ext = jnp.concatenate([jnp.ones((num_prefix, num_envs), bool), done])
    else:
        chex.assert_shape(initial_done, (num_prefix, num_envs))
        x_ext = jax.tree.map(lambda past, leaf: jnp.concatenate([past, leaf]), initial_history, x)
        done_ext = jnp.concatenate([initial_done.astype(bool), done])
    chex.assert_tree_shape_prefix(x_ext, (num_steps + num_prefix, num_envs))

    # First step of each step's episode (in extended indices): the latest s' <= s with s' == 0 or done_ext[s' - 1].
    ext_steps = jnp.arange(num_steps + num_prefix)[:, None]  # (T + K - 1, 1)
    starts_episode = jnp.concatenate([jnp.ones((1, num_envs), bool), done_ext[:-1]])  # (T + K - 1, B)
    episode_start = jax.lax.cummax(jnp.where(starts_episode, ext_steps, 0), axis=0)  # (T + K - 1, B)
    current_start = episode_start[num_prefix:]  # (T, B) for step t (extended index t + K - 1)

    window_first = jnp.arange(num_steps)[:, None]  # (T, 1) extended index of step t - K + 1
    step_index = window_first[:, :, None] + jnp.arange(k)[None, None, :]  # (T, 1, K)
    step_index = jnp.maximum(step_index, current_start[:, :, None])  # (T, B, K)
    windows = jax.tree.map(lambda leaf: _gather_steps(leaf, step_index), x_ext)
    valid = current_start <= window_first  # (T, B)
    return windows, valid


def future_windows(x: chex.ArrayTree, done: jax.Array, k: int) -> tuple[chex.ArrayTree, jax.Array]:
    """Future segments x_{t:t+K-1} of Eq. (5) (e.g. u_{t:t+K-1,c} for p_t), current step first.

    Padding: a window position past t's episode end, or past the rollout end, repeats the last item of t's episode
    inside the rollout (the rollout's last item when the episode runs past it). Such windows are marked invalid.

    Args:
        x: (T, B, ...) per-step items, or a pytree of such arrays.
        done: (T, B) bool, the episode ended at step t.
        k: K >= 1, static window length.

    Returns:
        windows: (T, B, K, ...) windows[t, b, j] = x[t + j, b].
        valid: (T, B) bool, True iff t + K - 1 <= T - 1 and no episode end among steps t .. t + K - 2 (an episode
            ending exactly at t + K - 1 is fine).
    """
    if k < 1:
        raise ValueError(f"window length k must be >= 1, got {k}")
    chex.assert_rank(done, 2)
    num_steps, _ = done.shape
    chex.assert_tree_shape_prefix(x, done.shape)
    done = done.astype(bool)
    steps = jnp.arange(num_steps)[:, None]  # (T, 1)
    # Last step of each step's episode inside the rollout: the earliest s' >= s with done[s'] or s' == T - 1.
    ends_episode = done.at[-1].set(True)  # (T, B)
    episode_end = jax.lax.cummin(jnp.where(ends_episode, steps, num_steps - 1), axis=0, reverse=True)  # (T, B)
    step_index = steps[:, :, None] + jnp.arange(k)[None, None, :]  # (T, 1, K)
    step_index = jnp.minimum(step_index, episode_end[:, :, None])  # (T, B, K)
    windows = jax.tree.map(lambda leaf: _gather_steps(leaf, step_index), x)
    valid = episode_end >= steps + k - 1  # (T, B)
    return windows, valid


def episode_ids(done: jax.Array) -> jax.Array:
    """Per-env episode index inside the rollout.

    Args:
        done: (T, B) bool, the episode ended at step t.

    Returns:
        ids: (T, B) int32, ids[t, b] = number of episode ends of env b at steps < t (0 for the rollout's first
            episode). Only comparable within one env.
    """
    chex.assert_rank(done, 2)
    done = done.astype(jnp.int32)
    return (jnp.cumsum(done, axis=0) - done).astype(jnp.int32)


def flatten_time_env(x: chex.ArrayTree) -> chex.ArrayTree:
    """(T, B, ...) -> (T * B, ...), row-major: flat index i = t * B + b (so t = i // B, b = i % B). Pytrees too."""
    return jax.tree.map(lambda leaf: leaf.reshape((leaf.shape[0] * leaf.shape[1],) + leaf.shape[2:]), x)


def segment_positive_mask(
    num_steps: int,
    num_envs: int,
    episode_id: jax.Array,
    valid: jax.Array,
    adjacent: int = 1,
) -> jax.Array:
    """Positives for the multi-positive InfoNCE (Sec. III-B): each segment and its temporally adjacent neighbours.

    Segments are ordered as `flatten_time_env` orders them: i = t * B + b.

    Args:
        num_steps: T, static.
        num_envs: B, static.
        episode_id: (T, B) or (T * B,) int, from `episode_ids(done)`.
        valid: (T, B) or (T * B,) bool, the segments usable as pairs (typically history and future windows both
            valid).
        adjacent: static, how many steps apart a positive may be; 0 keeps only the diagonal (Eq. (6) exactly).

    Returns:
        positive_mask: (N, N) bool with N = T * B; [i, j] True iff i and j share the env and the episode,
            |t_i - t_j| <= adjacent, and both are valid. The diagonal is True exactly for valid i.
    """
    num = num_steps * num_envs
    flat = jnp.arange(num)
    return positive_mask_from_ids(flat // num_envs, flat % num_envs, episode_id, valid, adjacent)


def positive_mask_from_ids(
    step: jax.Array, env: jax.Array, episode_id: jax.Array, valid: jax.Array, adjacent: int = 1
) -> jax.Array:
    """`segment_positive_mask` for segments in any order, given each one's step, env, episode id and validity.

    Args:
        step, env, episode_id: (N,) int; valid: (N,) bool.
        adjacent: static, how many steps apart a positive may be.

    Returns:
        (N, N) bool, [i, j] True iff same env and episode, |step_i - step_j| <= adjacent, both valid. Building it
        from permuted ids equals permuting the rows and columns of the mask (`shuffle_negatives`) without the
        (N, N) gather.
    """
    num = step.shape[0]
    episode_id = jnp.reshape(episode_id, (num,))
    valid = jnp.reshape(valid, (num,)).astype(bool)
    same_env = env[:, None] == env[None, :]
    same_episode = episode_id[:, None] == episode_id[None, :]
    close = jnp.abs(step[:, None] - step[None, :]) <= adjacent
    return same_env & same_episode & close & valid[:, None] & valid[None, :]


class ShuffledBatch(NamedTuple):
    """A batch of segments reordered by one permutation; new index k holds original segment permutation[k]."""

    anchors: jax.Array  # (N, D)
    candidates: jax.Array  # (N, D)
    valid: jax.Array  # (N,) bool
    positive_mask: jax.Array  # (N, N) bool
    permutation: jax.Array  # (N,) int32


def shuffle_negatives(
    key: jax.Array,
    candidates: jax.Array,
    valid: jax.Array,
    positive_mask: jax.Array,
    anchors: jax.Array,
) -> ShuffledBatch:
    """Temporally shuffle the batch of segments ("negatives are temporally shuffled within a batch", Sec. III-B).

    One random permutation reorders the segments: rows of `anchors` and `candidates`, entries of `valid`, and both
    rows and columns of `positive_mask`. Afterwards neither the time order nor the position of the positives
    relative to the diagonal carries information, which removes positional shortcuts once the similarity matrix is
    computed in chunks. The anchors move with the candidates because `losses.info_nce` takes one validity mask for
    both sides; permuting the candidates alone would attach the candidates' validity to the wrong anchors.

    The full-batch `losses.info_nce` (loss and aux) is invariant to this shuffle: it is a mean over anchors of
    sums over candidates, all reindexed consistently.

    Args:
        key: PRNG key.
        candidates: (N, D) future embeddings p_t.
        valid: (N,) bool segment validity.
        positive_mask: (N, N) bool, [i, j] candidate j is a positive for anchor i.
        anchors: (N, D) context embeddings h_t, row i belonging to candidate i.

    Returns:
        ShuffledBatch with anchors[permutation], candidates[permutation], valid[permutation],
        positive_mask[permutation][:, permutation] and the permutation itself.
    """
    num = candidates.shape[0]
    chex.assert_rank([candidates, anchors], 2)
    chex.assert_shape(anchors, (num, anchors.shape[1]))
    chex.assert_shape(valid, (num,))
    chex.assert_shape(positive_mask, (num, num))
    permutation = jax.random.permutation(key, num).astype(jnp.int32)
    return ShuffledBatch(
        anchors=anchors[permutation],
        candidates=candidates[permutation],
        valid=valid[permutation],
        positive_mask=positive_mask[permutation][:, permutation],
        permutation=permutation,
    )
