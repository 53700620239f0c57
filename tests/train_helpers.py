"""Shared helper of the trainer tests: run `chunks` jitted update chunks and stack their metrics."""

from __future__ import annotations

import jax
import numpy as np

from tart_jax import ppo


def train(env, env_params, config, seed=0, chunks=1):
    """(final RunnerState, {metric: (chunks * updates_per_chunk,) numpy}) of `config` on `env` at `seed`."""
    init, update_chunk = ppo.make_train(config, env, env_params)
    init, update_chunk = jax.jit(init), jax.jit(update_chunk)
    state = init(jax.random.PRNGKey(seed))
    history = []
    for _ in range(chunks):
        state, metrics = update_chunk(state)
        history.append(jax.tree.map(np.asarray, metrics))
    return state, {k: np.concatenate([h[k] for h in history]) for k in history[0]}
