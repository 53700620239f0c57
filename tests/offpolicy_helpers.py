"""Train an off-policy baseline on a small env and evaluate it greedily (shared by the baseline tests)."""

from __future__ import annotations

import jax
import numpy as np

from tart_jax.baselines import make_algorithm, offpolicy, offpolicy_config_for
from tart_jax.config import config_for

# tiny networks: the tests check the algorithms, not the torso's capacity
TINY_TRAIN = {"num_envs": 16, "rollout_steps": 4, "updates_per_chunk": 25, "channels": 4, "state_dim": 32}
# probe budgets are 8k-16k env steps: explore over 30 % of them (5 % would end before learning starts) and take
# 16 learning steps per 64 env steps (the references take one per env step)
TINY_OFFPOLICY = {"hidden": 64, "replay_size": 4096, "learning_starts": 256, "gradient_steps": 16,
                  "exploration_fraction": 0.3}  # fmt: skip


def train_and_evaluate(algo, env, env_params, total_steps, seed=0, train_overrides=None, offpolicy_overrides=None,
                       eval_envs=256):  # fmt: skip
    """Train `algo` for about `total_steps` env steps at `seed`, then evaluate the greedy policy.

    Returns {"mean_return": mean greedy episode return (from info["episode_return"] where the env reports it,
    else the mean success), "success": mean greedy success, "metrics": training metrics (updates,), "state"}.
    """
    train = config_for("hppo", **{**TINY_TRAIN, **(train_overrides or {})})
    config = offpolicy_config_for(algo, **{**TINY_OFFPOLICY, **(offpolicy_overrides or {})})
    algorithm = make_algorithm(algo, train, config, env)
    init, update_chunk = offpolicy.make_train(algorithm, train, config, env, env_params, total_steps)
    state = jax.jit(init)(jax.random.PRNGKey(seed))
    chunk = jax.jit(update_chunk)
    steps_per_chunk = train.num_envs * train.rollout_steps * train.updates_per_chunk
    metrics = []
    for _ in range(max(1, -(-total_steps // steps_per_chunk))):
        state, chunk_metrics = chunk(state)
        metrics.append(jax.device_get(chunk_metrics))
    stacked = {k: np.concatenate([m[k] for m in metrics]) for k in metrics[0]}
    evaluate = jax.jit(offpolicy.make_evaluate(algorithm, env, env_params, eval_envs))
    result = jax.device_get(evaluate(state.params, jax.random.PRNGKey(seed + 1000)))
    episode = result["episode"]
    mean_return = float(np.mean(episode["episode_return"])) if "episode_return" in episode else float("nan")
    success = float(np.mean(episode["success"])) if "success" in episode else float("nan")
    return {"mean_return": mean_return, "success": success, "metrics": stacked, "state": state}
