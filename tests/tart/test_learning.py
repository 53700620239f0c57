"""Learning test: TART reaches a stated success rate on the unseen Easy validation layouts within a CPU budget, in
at least LEARNING_PASSES of the LEARNING_SEEDS (train_helpers.py: why several seeds)."""

from __future__ import annotations

import jax
import numpy as np
import pytest
from train_helpers import LEARNING_PASSES, LEARNING_SEEDS, passing, seed_keys, seed_mesh, train_seeds

import envs_jax.maze as maze
from tart_jax import evaluate, ppo
from tart_jax.config import config_for


@pytest.mark.background(seconds=125)
@pytest.mark.learning
@pytest.mark.timeout(900)
def test_tart_learns_easy_and_generalizes_to_validation_layouts():
    """3 chunks x 10 updates x 64 envs x 32 steps = 61,440 env steps per seed. A uniformly random hybrid policy
    succeeds in about 4 % of greedy-evaluated Easy episodes (the untrained check below) and about 20 % when
    sampling (experiments.maze.demo). Greedy validation success after training, seeds 0-5, one per host device,
    2-core AMD EPYC (re-measured 2026-12-21): 0.996 1.0 0.844 0.98 0.992 0.973 (code perplexity 9.4 9.9 7.6 9.2 8.7
    9.1), threshold 0.9 for 5 of 6; after 2 chunks 0.832 1.0 0.129 0.859 0.934 0.977 (3 of 6), so the budget stays."""
    env, train_params = maze.make("easy")
    _, val_params = maze.make("easy", split="val")
    config = config_for("tart")
    mesh = seed_mesh(LEARNING_SEEDS)
    evaluate_val = mesh.map(evaluate.make_evaluate(config, env, val_params, num_envs=256), num_args=2)
    eval_keys = mesh.pad(np.repeat(np.asarray(jax.random.PRNGKey(1))[None], len(LEARNING_SEEDS), axis=0))
    untrained_state = mesh.map(ppo.make_train(config, env, train_params)[0])(mesh.pad(seed_keys(LEARNING_SEEDS)))
    untrained = per_seed(mesh.unpad(evaluate_val(untrained_state.params, eval_keys)))
    state, _ = train_seeds(env, train_params, config, LEARNING_SEEDS, chunks=3)
    result = mesh.unpad(evaluate_val(mesh.pad(state.params), eval_keys))
    trained = per_seed(result)
    assert max(s["success"] for s in untrained) < 0.3, untrained
    count, message = passing([s["success"] for s in trained], 0.9)
    assert count >= LEARNING_PASSES, message
    faster = [t["time_to_goal"] < 0.5 * u["time_to_goal"] for t, u in zip(trained, untrained, strict=True)]
    assert sum(faster) >= LEARNING_PASSES, (trained, untrained)
    assert result["finished"].all()
    count, message = passing([s["code_perplexity"] for s in trained], 2.0)  # the codebook has not collapsed
    assert count >= LEARNING_PASSES, message


def per_seed(result):
    """evaluate.summarize of each seed of a (seeds, ...) evaluate result."""
    return [evaluate.summarize(jax.tree.map(lambda x, i=i: x[i], result)) for i in range(len(LEARNING_SEEDS))]
