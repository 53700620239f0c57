"""tart_jax/segments.py against numpy loops and hand-worked cases (T=6, B=2, K=3), plus jit and invariance checks."""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tart_jax import losses, segments

pytestmark = pytest.mark.timeout(120)

NUM_STEPS, NUM_ENVS, HORIZON = 6, 2, 3

# env 0 ends episodes at steps 1 and 4 (episodes 0-1, 2-4, 5); env 1 at step 2 (episodes 0-2, 3-5).
DONE = np.zeros((NUM_STEPS, NUM_ENVS), bool)
DONE[1, 0] = DONE[4, 0] = True
DONE[2, 1] = True


def make_items(num_steps=NUM_STEPS, num_envs=NUM_ENVS, offset=0.0):
    """(T, B, 2) items whose value names the step and env: [10 t + b, -(10 t + b)] (+ offset)."""
    base = 10.0 * np.arange(num_steps)[:, None] + np.arange(num_envs)[None, :] + offset
    return np.stack([base, -base], axis=-1).astype(np.float32)


# ----------------------------------------------------------------------------------------------- numpy references


def history_reference(x, done, k, initial_history=None, initial_done=None):
    """Loop over (t, b) on the history-extended sequence; padding repeats the earliest item of t's episode."""
    num_steps, num_envs = done.shape
    if initial_history is None:
        items, ends, prefix = x, done, 0
    else:
        items = np.concatenate([initial_history, x])
        ends = np.concatenate([initial_done, done])
        prefix = k - 1
    windows = np.zeros((num_steps, num_envs, k) + x.shape[2:], x.dtype)
    valid = np.zeros((num_steps, num_envs), bool)
    for b in range(num_envs):
        for t in range(num_steps):
            current = t + prefix
            start = current
            while start > 0 and not ends[start - 1, b]:
                start -= 1
            first = current - k + 1
            for j in range(k):
                windows[t, b, j] = items[max(first + j, start), b]
            valid[t, b] = first >= 0 and not any(ends[s, b] for s in range(first, current))
    return windows, valid


def future_reference(x, done, k):
    """Loop over (t, b); padding repeats the last item of t's episode inside the rollout."""
    num_steps, num_envs = done.shape
    windows = np.zeros((num_steps, num_envs, k) + x.shape[2:], x.dtype)
    valid = np.zeros((num_steps, num_envs), bool)
    for b in range(num_envs):
        for t in range(num_steps):
            end = t
            while end < num_steps - 1 and not done[end, b]:
                end += 1
            for j in range(k):
                windows[t, b, j] = x[min(t + j, end), b]
            valid[t, b] = t + k - 1 <= num_steps - 1 and not any(done[s, b] for s in range(t, t + k - 1))
    return windows, valid


def positive_mask_reference(episode_id, valid, adjacent):
    num_steps, num_envs = episode_id.shape
    num = num_steps * num_envs
    mask = np.zeros((num, num), bool)
    for i in range(num):
        for j in range(num):
            (ti, bi), (tj, bj) = divmod(i, num_envs), divmod(j, num_envs)
            mask[i, j] = (
                bi == bj
                and episode_id[ti, bi] == episode_id[tj, bj]
                and abs(ti - tj) <= adjacent
                and valid[ti, bi]
                and valid[tj, bj]
            )
    return mask


# ----------------------------------------------------------------------------------------------- history windows


def test_history_windows_hand_case():
    x = make_items()
    windows, valid = segments.history_windows(jnp.asarray(x), jnp.asarray(DONE), HORIZON)
    assert windows.shape == (NUM_STEPS, NUM_ENVS, HORIZON, 2)
    np.testing.assert_array_equal(valid[:, 0], [False, False, False, False, True, False])
    np.testing.assert_array_equal(valid[:, 1], [False, False, True, False, False, True])
    # Episode starts are repeated: env 0 at t=3 (episode starts at 2), env 0 at t=0, env 1 at t=4 (starts at 3).
    np.testing.assert_array_equal(windows[3, 0, :, 0], [20.0, 20.0, 30.0])
    np.testing.assert_array_equal(windows[0, 0, :, 0], [0.0, 0.0, 0.0])
    np.testing.assert_array_equal(windows[4, 1, :, 0], [31.0, 31.0, 41.0])
    np.testing.assert_array_equal(windows[4, 0, :, 0], [20.0, 30.0, 40.0])
    np.testing.assert_array_equal(windows[5, 0, :, 0], [50.0, 50.0, 50.0])
    reference_windows, reference_valid = history_reference(x, DONE, HORIZON)
    np.testing.assert_array_equal(windows, reference_windows)
    np.testing.assert_array_equal(valid, reference_valid)


@pytest.mark.parametrize("k", [1, 2, 3, 6, 7])
@pytest.mark.parametrize("kind", ["history", "future"])
def test_windows_match_reference_random(kind, k):
    window_fn, reference_fn, seed = {
        "history": (segments.history_windows, history_reference, k),
        "future": (segments.future_windows, future_reference, 10 + k),
    }[kind]
    rng = np.random.default_rng(seed)
    done = rng.random((9, 3)) < 0.3
    x = make_items(9, 3)
    windows, valid = window_fn(jnp.asarray(x), jnp.asarray(done), k)
    reference_windows, reference_valid = reference_fn(x, done, k)
    np.testing.assert_array_equal(windows, reference_windows)
    np.testing.assert_array_equal(valid, reference_valid)
    assert np.all(np.isfinite(windows))
    if kind == "future":
        assert not np.any(valid[9 - k + 1 :])  # the last K - 1 steps never have a full future


def test_initial_history_makes_first_windows_valid():
    x = make_items()
    history = make_items(HORIZON - 1, NUM_ENVS, offset=-100.0)  # steps -2, -1 of the previous rollout
    initial_done = np.zeros((HORIZON - 1, NUM_ENVS), bool)
    windows, valid = segments.history_windows(
        jnp.asarray(x), jnp.asarray(DONE), HORIZON, jnp.asarray(history), jnp.asarray(initial_done)
    )
    np.testing.assert_array_equal(valid[:, 0], [True, True, False, False, True, False])
    np.testing.assert_array_equal(valid[:, 1], [True, True, True, False, False, True])
    np.testing.assert_array_equal(windows[0, 0, :, 0], [-100.0, -90.0, 0.0])
    np.testing.assert_array_equal(windows[1, 1, :, 0], [-89.0, 1.0, 11.0])
    reference_windows, reference_valid = history_reference(x, DONE, HORIZON, history, initial_done)
    np.testing.assert_array_equal(windows, reference_windows)
    np.testing.assert_array_equal(valid, reference_valid)


def test_initial_done_cuts_the_history():
    x = make_items()
    history = make_items(HORIZON - 1, NUM_ENVS, offset=-100.0)
    initial_done = np.zeros((HORIZON - 1, NUM_ENVS), bool)
    initial_done[-1, 0] = True  # env 0: step 0 starts a new episode
    initial_done[0, 1] = True  # env 1: an episode ended at step -2, step -1 starts the current one
    windows, valid = segments.history_windows(
        jnp.asarray(x), jnp.asarray(DONE), HORIZON, jnp.asarray(history), jnp.asarray(initial_done)
    )
    np.testing.assert_array_equal(valid[:2], [[False, False], [False, True]])
    np.testing.assert_array_equal(windows[0, 0, :, 0], [0.0, 0.0, 0.0])
    np.testing.assert_array_equal(windows[0, 1, :, 0], [-89.0, -89.0, 1.0])
    reference_windows, reference_valid = history_reference(x, DONE, HORIZON, history, initial_done)
    np.testing.assert_array_equal(windows, reference_windows)
    np.testing.assert_array_equal(valid, reference_valid)


def test_history_windows_pytree_and_argument_checks():
    x = {"z": jnp.asarray(make_items()), "flag": jnp.ones((NUM_STEPS, NUM_ENVS), jnp.int32)}
    windows, _ = segments.history_windows(x, jnp.asarray(DONE), HORIZON)
    assert windows["z"].shape == (NUM_STEPS, NUM_ENVS, HORIZON, 2)
    assert windows["flag"].shape == (NUM_STEPS, NUM_ENVS, HORIZON)
    with pytest.raises(ValueError):
        segments.history_windows(x["z"], jnp.asarray(DONE), HORIZON, initial_history=x["z"][:2])
    with pytest.raises(ValueError):
        segments.history_windows(x["z"], jnp.asarray(DONE), 0)


# ----------------------------------------------------------------------------------------------- future windows


def test_future_windows_hand_case():
    x = make_items()
    windows, valid = segments.future_windows(jnp.asarray(x), jnp.asarray(DONE), HORIZON)
    assert windows.shape == (NUM_STEPS, NUM_ENVS, HORIZON, 2)
    np.testing.assert_array_equal(valid[:, 0], [False, False, True, False, False, False])
    np.testing.assert_array_equal(valid[:, 1], [True, False, False, True, False, False])
    np.testing.assert_array_equal(windows[2, 0, :, 0], [20.0, 30.0, 40.0])  # ends exactly at t + K - 1: valid
    np.testing.assert_array_equal(windows[0, 0, :, 0], [0.0, 10.0, 10.0])  # episode end repeated
    # Near the rollout end: padded with the last item, invalid.
    np.testing.assert_array_equal(windows[4, 1, :, 0], [41.0, 51.0, 51.0])
    np.testing.assert_array_equal(windows[5, 1, :, 0], [51.0, 51.0, 51.0])
    reference_windows, reference_valid = future_reference(x, DONE, HORIZON)
    np.testing.assert_array_equal(windows, reference_windows)
    np.testing.assert_array_equal(valid, reference_valid)


# ----------------------------------------------------------------------------------------------- episodes and positives


def test_episode_ids_hand_case():
    ids = segments.episode_ids(jnp.asarray(DONE))
    assert ids.dtype == jnp.int32
    np.testing.assert_array_equal(ids, [[0, 0], [0, 0], [1, 0], [1, 1], [1, 1], [2, 1]])


def test_flatten_time_env_order():
    flat = segments.flatten_time_env(jnp.asarray(make_items()))
    assert flat.shape == (NUM_STEPS * NUM_ENVS, 2)
    np.testing.assert_array_equal(flat[:, 0], [10.0 * (i // NUM_ENVS) + i % NUM_ENVS for i in range(12)])


def test_segment_positive_mask_hand_case():
    # T=3, B=2; env 0: one episode; env 1: episode ends at step 0. Segment (t=2, b=0) is invalid.
    episode_id = np.array([[0, 0], [0, 1], [0, 1]])
    valid = np.array([[True, True], [True, True], [False, True]])
    mask = np.asarray(segments.segment_positive_mask(3, 2, jnp.asarray(episode_id), jnp.asarray(valid)))
    # flat order i = t * 2 + b: 0=(0,0) 1=(0,1) 2=(1,0) 3=(1,1) 4=(2,0) 5=(2,1)
    expected = np.zeros((6, 6), bool)
    for i, j in [(0, 0), (0, 2), (2, 0), (2, 2), (1, 1), (3, 3), (3, 5), (5, 3), (5, 5)]:
        expected[i, j] = True
    np.testing.assert_array_equal(mask, expected)
    diagonal_only = segments.segment_positive_mask(3, 2, jnp.asarray(episode_id), jnp.asarray(valid), adjacent=0)
    np.testing.assert_array_equal(diagonal_only, np.diag(valid.reshape(-1)))


@pytest.mark.parametrize("adjacent", [0, 1, 2])
def test_segment_positive_mask_matches_reference(adjacent):
    episode_id = np.asarray(segments.episode_ids(jnp.asarray(DONE)))
    _, history_valid = segments.history_windows(jnp.asarray(make_items()), jnp.asarray(DONE), 2)
    _, future_valid = segments.future_windows(jnp.asarray(make_items()), jnp.asarray(DONE), 2)
    valid = np.asarray(history_valid & future_valid)
    mask = segments.segment_positive_mask(
        NUM_STEPS, NUM_ENVS, segments.flatten_time_env(jnp.asarray(episode_id)), jnp.asarray(valid), adjacent
    )
    np.testing.assert_array_equal(mask, positive_mask_reference(episode_id, valid, adjacent))
    np.testing.assert_array_equal(np.diag(mask), valid.reshape(-1))


# ----------------------------------------------------------------------------------------------- shuffle and jit


def test_info_nce_invariant_under_shuffle_negatives():
    num, dim = NUM_STEPS * NUM_ENVS, 4
    keys = jax.random.split(jax.random.PRNGKey(0), 4)
    anchors = jax.random.normal(keys[0], (num, dim))
    candidates = jax.random.normal(keys[1], (num, dim))
    w = jax.random.normal(keys[2], (dim, dim))
    _, history_valid = segments.history_windows(jnp.asarray(make_items()), jnp.asarray(DONE), 2)
    _, future_valid = segments.future_windows(jnp.asarray(make_items()), jnp.asarray(DONE), 2)
    valid = segments.flatten_time_env(history_valid & future_valid)
    assert 0 < int(valid.sum()) < num  # the case has both valid and invalid segments
    positive_mask = segments.segment_positive_mask(
        NUM_STEPS, NUM_ENVS, segments.episode_ids(jnp.asarray(DONE)), valid, adjacent=1
    )
    shuffled = segments.shuffle_negatives(keys[3], candidates, valid, positive_mask, anchors)
    permutation = np.asarray(shuffled.permutation)
    np.testing.assert_array_equal(np.sort(permutation), np.arange(num))
    assert not np.array_equal(permutation, np.arange(num))
    np.testing.assert_array_equal(shuffled.candidates, candidates[permutation])
    np.testing.assert_array_equal(shuffled.positive_mask, np.asarray(positive_mask)[permutation][:, permutation])
    loss, aux = losses.info_nce(anchors, candidates, w, 0.5, positive_mask, valid)
    shuffled_loss, shuffled_aux = losses.info_nce(
        shuffled.anchors, shuffled.candidates, w, 0.5, shuffled.positive_mask, shuffled.valid
    )
    np.testing.assert_allclose(shuffled_loss, loss, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(shuffled_aux["nce_accuracy"], aux["nce_accuracy"], rtol=1e-5, atol=1e-6)
    assert int(shuffled_aux["num_valid"]) == int(aux["num_valid"])


def test_everything_jits():
    x, done = jnp.asarray(make_items()), jnp.asarray(DONE)
    history = jnp.asarray(make_items(HORIZON - 1, NUM_ENVS, offset=-100.0))
    initial_done = jnp.zeros((HORIZON - 1, NUM_ENVS), bool)
    calls = [
        (partial(segments.history_windows, k=HORIZON), (x, done)),
        (lambda *a: segments.history_windows(a[0], a[1], HORIZON, a[2], a[3]), (x, done, history, initial_done)),
        (partial(segments.future_windows, k=HORIZON), (x, done)),
        (segments.episode_ids, (done,)),
        (segments.flatten_time_env, (x,)),
        (partial(segments.segment_positive_mask, NUM_STEPS, NUM_ENVS), (segments.episode_ids(done), done)),
    ]
    for function, args in calls:
        jax.tree.map(np.testing.assert_array_equal, jax.jit(function)(*args), function(*args))
    num = NUM_STEPS * NUM_ENVS
    shuffle_args = (jax.random.PRNGKey(1), jnp.ones((num, 3)), jnp.ones(num, bool), jnp.eye(num, dtype=bool))
    jax.tree.map(
        np.testing.assert_array_equal,
        jax.jit(segments.shuffle_negatives)(*shuffle_args, jnp.zeros((num, 3))),
        segments.shuffle_negatives(*shuffle_args, jnp.zeros((num, 3))),
    )
