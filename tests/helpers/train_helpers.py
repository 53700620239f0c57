"""Shared helpers of the trainer tests: run jitted update chunks for one seed, or for several seeds at once.

The learning tests train several seeds and assert that at least LEARNING_PASSES of the LEARNING_SEEDS clear
their threshold: XLA:CPU rounds differently on Intel and AMD CPUs, so one fixed seed is in effect another seed
on another machine, and a single-seed threshold fails on some CPUs. The seeds are spread over the host devices
(conftest.py forces the entry points' TART_CPU_DEVICES host devices; one seed per device, as experiments.maze
runs them) and vmapped within each.
"""

from __future__ import annotations

import jax
import numpy as np

from experiments.harness.seeds import SeedMesh, available_devices
from tart_jax import ppo

LEARNING_SEEDS = (0, 1, 2, 3, 4, 5)
LEARNING_PASSES = 5  # of the 6 seeds; each test's docstring lists the per-seed results that set its margin
# Where every one of the 6 measured seeds clears the threshold by 0.05 or more (each such test's docstring lists
# them), CI trains the first 4 and asks 3 of them: still one seed of slack for another CPU's rounding, a third
# less training. The 4 seeds' numbers are the 6-seed run's first 4 (one seed per device either way, the same
# programs per device).
WIDE_MARGIN_SEEDS = (0, 1, 2, 3)
WIDE_MARGIN_PASSES = 3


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


def seed_mesh(seeds) -> SeedMesh:
    """One host device per seed, as many as there are."""
    return SeedMesh(len(seeds), min(len(seeds), available_devices()))


def seed_keys(seeds) -> np.ndarray:
    """(len(seeds), 2) PRNG keys, PRNGKey(s) for each seed s."""
    return np.asarray(jax.vmap(jax.random.PRNGKey)(np.asarray(seeds, np.uint32)))


def train_seeds(env, env_params, config, seeds, chunks=1):
    """`train` for every seed of `seeds` at once: (RunnerStates with a leading seed axis, as numpy,
    {metric: (len(seeds), chunks * updates_per_chunk) numpy}). Seed s starts from PRNGKey(s), as in `train`."""
    mesh = seed_mesh(seeds)
    init, update_chunk = ppo.make_train(config, env, env_params)
    init, update_chunk = mesh.map(init), mesh.map(update_chunk)
    state = init(mesh.pad(seed_keys(seeds)))
    history = []
    for _ in range(chunks):
        state, metrics = update_chunk(state)
        history.append(mesh.unpad(metrics))
    return mesh.unpad(state), {k: np.concatenate([h[k] for h in history], axis=1) for k in history[0]}


def passing(values, threshold):
    """How many of the per-seed `values` reach `threshold`, and a message listing them all (for the assert; also
    printed, so `pytest -rP` shows the margins of passing tests)."""
    values = np.asarray(values, np.float64)
    message = f"per seed: {np.round(values, 3).tolist()} (threshold {threshold})"
    print(message)
    return int(np.sum(values >= threshold)), message


def rollout_batch(config, env, env_params, seed=0, rollouts=2):
    """`rollouts` rollouts with fixed initial params (no update in between); returns parts, runner, data
    (the runner before the last rollout and that rollout's data)."""
    parts = ppo.make_parts(config, env, env_params)
    runner = jax.jit(parts.init)(jax.random.PRNGKey(seed))
    collect = jax.jit(lambda r: jax.lax.scan(parts.env_step, r, None, length=config.rollout_steps))
    finish = jax.jit(lambda r, t: ppo.RunnerState(*parts.finish_update(r.learner, r.carry, t), r.env_state))
    for _ in range(rollouts):
        before = runner
        runner, trajectory = collect(runner)
        data = jax.jit(parts.advantages)(runner.carry, trajectory)
        runner = finish(runner, trajectory)
    return parts, before, data
