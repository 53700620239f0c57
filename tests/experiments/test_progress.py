"""Checkpoints of `experiments.harness.progress`: the runner states of the PPO family round-trip, and checkpoints
written before `RunnerState` was nested (its leaves in the flat order of `trainer_state.FLAT_FIELDS`) still restore."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from envs_jax import probes
from experiments.harness import checkpointing
from experiments.harness.progress import Progress
from tart_jax import ppo, trainer_state
from tart_jax.config import config_for


def filled(template, seed: int = 0):
    """`template`'s structure with distinct values in every leaf (so that a leaf restored into another place
    shows)."""
    rng = np.random.default_rng(seed)
    leaves, treedef = jax.tree.flatten(template)
    values = [
        (
            rng.integers(0, 1000, leaf.shape) if np.dtype(leaf.dtype).kind in "iub" else rng.standard_normal(leaf.shape)
        ).astype(leaf.dtype)
        for leaf in leaves
    ]
    return jax.tree.unflatten(treedef, values)


@pytest.fixture(scope="module")
def states():
    """(template, state): two seeds' runner states of TART on the two-step probe (K = 2, so every part of the
    carry holds arrays), shapes only, then filled."""
    env, params = probes.make_two_step_probe()
    config = config_for("tart", num_envs=4, rollout_steps=8, num_minibatches=2, nce_envs=2, history_len=2)
    init, _ = ppo.make_train(config, env, params)
    template = jax.eval_shape(jax.vmap(init), jax.random.split(jax.random.PRNGKey(0), 2))
    return template, filled(template)


def progress_of(state) -> Progress:
    """One chunk and one validation done (orbax saves no empty array, so a checkpoint needs both)."""
    progress = Progress.start(state.params)
    progress.add_chunk({"loss_total": np.zeros((2, 2), np.float32)})
    progress.add_validation([{"success": 0.5, "time_to_goal": 3.0}] * 2, state.params)
    return progress


def assert_same_tree(actual, expected):
    assert jax.tree.structure(actual) == jax.tree.structure(expected)
    for a, b in zip(jax.tree.leaves(actual), jax.tree.leaves(expected), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.timeout(120)
def test_a_runner_state_round_trips_through_a_checkpoint(states, tmp_path):
    template, state = states
    progress = progress_of(state)
    checkpointer = checkpointing.Checkpointer(tmp_path / "checkpoints")
    progress.save(checkpointer, state)
    restored_progress, restored = Progress.restore(checkpointer, template)
    checkpointer.close()
    assert isinstance(restored, ppo.RunnerState) and restored_progress.chunk == 1
    assert_same_tree(restored, state)
    assert_same_tree(restored_progress.best_params, state.params)


@pytest.mark.timeout(120)
def test_a_checkpoint_of_the_flat_runner_state_restores_into_the_nested_one(states, tmp_path):
    template, state = states
    flat = trainer_state.to_flat(state)
    # the test means something only where the two orders differ
    assert [np.shape(x) for x in jax.tree.leaves(flat)] != [np.shape(x) for x in jax.tree.leaves(state)]
    assert_same_tree(trainer_state.from_flat(flat), state)
    progress = progress_of(state)
    # a checkpoint as Progress.save wrote it before: the state's leaves in the flat order, no "state_layout"
    tree = {
        "chunk": np.asarray(3),
        "state": checkpointing.flatten(flat),
        "curves": progress.curves,
        "evals": progress.evals,
        "eval_chunk": progress.eval_chunk,
        "best_params": checkpointing.flatten(state.params),
        "best_score": progress.best_score,
        "best_chunk": progress.best_chunk,
    }
    checkpointer = checkpointing.Checkpointer(tmp_path / "checkpoints")
    checkpointer.save(3, tree)
    restored_progress, restored = Progress.restore(checkpointer, template)
    checkpointer.close()
    assert restored_progress.chunk == 3
    assert_same_tree(restored, state)
