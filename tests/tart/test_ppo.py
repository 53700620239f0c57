"""The shared trainer as H-PPO (and its config checks): learning thresholds at fixed seeds, determinism, vmap."""

from __future__ import annotations

import chex
import jax
import numpy as np
import pytest
from train_helpers import WIDE_MARGIN_PASSES, WIDE_MARGIN_SEEDS, passing, train_seeds

import envs_jax.maze as maze
from envs_jax import probes
from tart_jax import ppo
from tart_jax.config import TrainConfig, config_for

pytestmark = [pytest.mark.timeout(300), pytest.mark.background(seconds=123)]


@pytest.mark.parametrize(
    "field, value, message",
    [
        ("num_minibatches", 3, "num_envs = 8 is not divisible by num_minibatches = 3"),
        ("num_envs", 0, "num_envs must be >= 1"),
        ("learning_rate", -1e-3, "learning_rate must be > 0"),
        ("gamma", 1.5, "0 < gamma <= 1"),
    ],
)
def test_bad_config_fails_before_compiling_naming_the_field(field, value, message):
    env, params = probes.make_hybrid_bandit()
    config = TrainConfig(**{"num_envs": 8, "rollout_steps": 4, field: value})
    with pytest.raises(ValueError, match=message):
        ppo.make_train(config, env, params)


def test_unknown_algo_and_field_are_named():
    with pytest.raises(ValueError, match="unknown algo 'ppo2'"):
        config_for("ppo2")
    with pytest.raises(ValueError, match="num_env"):
        config_for("tart", num_env=3)
    with pytest.raises(ValueError, match="use_nce and use_vq need use_representation"):
        TrainConfig(use_representation=False).validate()


# H-PPO's hybrid bandit: test_tart.py's test_solves_the_hybrid_bandit_that_needs_a_c_given_a_d[hppo], on the tied
# variant (an a_c that ignores a_d is capped at 1/3); the plain bandit's test here was merged into it (#28)


@pytest.mark.learning
def test_hppo_learns_the_easy_maze():
    """A uniformly random hybrid policy succeeds in about 20 % of Easy episodes (experiments.maze.demo); a
    shortest-path follower returns about 0.9, random play about -1.5. Training success / return of the last 5 of 30
    updates (61,440 env steps), seeds 0-5, one per host device, 2-core AMD EPYC: success 1.0 1.0 0.999 1.0 1.0 1.0,
    return 0.865 0.875 0.775 0.839 0.831 0.870 (thresholds 0.9 and 0.6; at 25 updates seed 2's return was 0.538,
    so the budget stays).
    CI trains seeds 0-3 and asks 3 of them (train_helpers.WIDE_MARGIN_SEEDS: every seed clears it by >= 0.05)."""
    env, params = maze.make("easy")
    config = config_for("hppo", num_envs=64, rollout_steps=32, updates_per_chunk=10)
    _, metrics = train_seeds(env, params, config, WIDE_MARGIN_SEEDS, chunks=3)
    count, message = passing(metrics["success_rate"][:, -5:].mean(1), 0.9)
    assert count >= WIDE_MARGIN_PASSES, message
    count, message = passing(metrics["episode_return"][:, -5:].mean(1), 0.6)
    assert count >= WIDE_MARGIN_PASSES, message


def test_same_seed_same_metrics_and_seeds_vmap():
    """make_train's functions vmap over seeds (two keys here), and two trainers built separately give the same
    numbers bit for bit from the same keys (the second is served by the session's compilation cache); the two
    seeds train apart. The settings of test_tart.py's SMALL."""
    env, params = maze.make("easy")
    config = config_for(
        "hppo", num_envs=16, rollout_steps=8, updates_per_chunk=2, num_epochs=1, num_minibatches=2, warmup_updates=1
    )
    keys = jax.random.split(jax.random.PRNGKey(3), 2)

    def train_vmapped():
        init, update_chunk = ppo.make_train(config, env, params)
        return jax.jit(jax.vmap(update_chunk))(jax.jit(jax.vmap(init))(keys))

    states, metrics = train_vmapped()
    states_again, metrics_again = train_vmapped()
    chex.assert_trees_all_equal(metrics, metrics_again)
    chex.assert_trees_all_equal(states.params, states_again.params)
    assert metrics["loss_value"].shape == (2, 2)
    assert np.isfinite(np.asarray(metrics["loss_value"])).all()
    leaves = jax.tree.leaves(states.params)
    assert any(not np.array_equal(np.asarray(leaf[0]), np.asarray(leaf[1])) for leaf in leaves)
