"""Learning test: TART reaches a stated success rate on the unseen Easy validation layouts within a CPU budget."""

from __future__ import annotations

import jax
import numpy as np
import pytest

import envs_jax.maze as maze
from tart_jax import evaluate, ppo
from tart_jax.config import config_for


@pytest.mark.timeout(400)
def test_tart_learns_easy_and_generalizes_to_validation_layouts():
    # 3 chunks x 10 updates x 64 envs x 32 steps = 61,440 env steps (about 30 s on 2 cores after compiling).
    # A uniformly random hybrid policy succeeds in about 4 % of greedy-evaluated Easy episodes (see the untrained
    # check below) and about 20 % when sampling (experiments.maze_demo).
    env, train_params = maze.make("easy")
    _, val_params = maze.make("easy", split="val")
    config = config_for("tart")
    init, update_chunk = ppo.make_train(config, env, train_params)
    update_chunk = jax.jit(update_chunk)
    evaluate_val = jax.jit(evaluate.make_evaluate(config, env, val_params, num_envs=256))
    state = jax.jit(init)(jax.random.PRNGKey(0))
    untrained = evaluate.summarize(jax.tree.map(np.asarray, evaluate_val(state.params, jax.random.PRNGKey(1))))
    for _ in range(3):
        state, metrics = update_chunk(state)
    result = jax.tree.map(np.asarray, evaluate_val(state.params, jax.random.PRNGKey(1)))
    trained = evaluate.summarize(result)
    assert untrained["success"] < 0.3, untrained
    assert trained["success"] >= 0.9, trained
    assert trained["time_to_goal"] < 0.5 * untrained["time_to_goal"], (trained, untrained)
    assert result["finished"].all()
    assert trained["code_perplexity"] > 2.0, trained  # the codebook has not collapsed to one mode
