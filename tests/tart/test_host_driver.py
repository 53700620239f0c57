"""Driver 2 (tart_jax.host_driver): the JAX maze presented as a numpy host env and trained from a Python loop gives
the on-device driver's numbers on the same seed."""

from __future__ import annotations

import jax
import numpy as np
import pytest
from test_reproducibility import CONFIG as GOLDEN_RUN
from train_helpers import seed_keys, train, train_seeds

import envs_jax.maze as maze
from envs_jax.host import JaxEnvOnHost
from tart_jax import evaluate, ppo
from tart_jax.baselines import make_algorithm, offpolicy, offpolicy_config_for
from tart_jax.config import config_for
from tart_jax.host_driver import make_host_train, make_offpolicy_host_train

pytestmark = [pytest.mark.timeout(600), pytest.mark.background(seconds=149)]
TWO_SEEDS = dict(num_envs=8, rollout_steps=8, updates_per_chunk=2, num_epochs=2, num_minibatches=2, warmup_updates=1)


def test_host_driver_on_the_maze_gives_the_device_driver_metrics():
    # TART: its carry holds the most (the K - 1 z's, the carried observations, the codes); H-PPO's path is a subset.
    # The golden run's settings and seed: the device run is test_reproducibility's programs (the session's cache)
    env, params = maze.make("easy")
    config = config_for("tart", **GOLDEN_RUN)
    device_state, device_metrics = train(env, params, config, seed=0)
    init, update, *_ = make_host_train(config, JaxEnvOnHost(env, params, config.num_envs))
    learner, carry = init(jax.random.PRNGKey(0))
    history = []
    for _ in range(config.updates_per_chunk):
        learner, carry, metrics = update(learner, carry)
        history.append(jax.device_get(metrics))
    host_metrics = {name: np.stack([m[name] for m in history]) for name in history[0]}
    assert set(host_metrics) == set(device_metrics)
    # the same keys, episodes and losses: on the 2-core AMD EPYC of development every metric was bitwise equal
    # (TART, 4 updates); separately jitted steps are not bound to round like the fused scan on every CPU, hence
    # the tolerance
    for name, values in device_metrics.items():
        np.testing.assert_allclose(host_metrics[name], values, rtol=1e-4, atol=1e-5, err_msg=name)
    np.testing.assert_array_equal(host_metrics["episodes"], device_metrics["episodes"])
    jax.tree.map(
        lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5), learner.params, device_state.params
    )


def test_a_restarted_env_is_cut_as_a_truncation_and_a_wrong_batch_is_named():
    # the next test's settings (2 seeds x 8 envs in one host env of 16): its jitted pieces are the same programs,
    # compiled once for both (the session's cache)
    env, params = maze.make("easy")
    config = config_for("hppo", **TWO_SEEDS)
    with pytest.raises(ValueError, match=r"the host env has 4 envs, the learner needs 8 \(config.num_envs is 8\)"):
        make_host_train(config, JaxEnvOnHost(env, params, 4))
    with pytest.raises(ValueError, match="the learner needs 24 = 3 seeds x 8"):
        make_host_train(config, JaxEnvOnHost(env, params, 16), num_seeds=3)

    class Restarting(JaxEnvOnHost):
        def step(self, key, action):
            obs, reward, terminated, truncated, info = super().step(key, action)
            return obs, reward, terminated, truncated, info | {"restarted": np.arange(16) == 0}

    init, update, *_ = make_host_train(config, Restarting(env, params, 16), num_seeds=2)
    learner, carry = init(seed_keys((3, 5)))
    learner, carry, metrics = update(learner, carry)
    starts = np.asarray(carry.episode_start)  # (seeds, envs): host row 0 is seed 0's env 0
    assert starts[0, 0] and not starts[0, 1:].any() and not starts[1].any()
    assert float(metrics["episodes"][0]) >= config.rollout_steps  # env 0 of seed 0 ended every step
    assert np.asarray(learner.update).tolist() == [1, 1] and np.isfinite(np.asarray(metrics["loss_total"])).all()
    assert isinstance(learner, ppo.Learner)


def test_seeds_share_one_host_env_and_each_gets_its_device_run():
    # S = 2 seeds x B = 8 envs in one host env of 16: seed s's rows are its own device run's (seeds 3 and 5)
    env, params = maze.make("easy")
    config = config_for("hppo", **TWO_SEEDS)
    seeds = (3, 5)
    _, device_metrics = train_seeds(env, params, config, seeds)
    init, update, resume, _ = make_host_train(config, JaxEnvOnHost(env, params, 16), num_seeds=2)
    learner, carry = init(seed_keys(seeds))
    history = []
    for _ in range(config.updates_per_chunk):
        learner, carry, metrics = update(learner, carry)
        history.append(jax.device_get(metrics))
    assert np.asarray(learner.update).tolist() == [2, 2]
    for name, values in device_metrics.items():
        host = np.stack([m[name] for m in history], axis=1)  # (S, updates)
        np.testing.assert_allclose(host, values, rtol=1e-4, atol=1e-5, err_msg=name)
    # resume: a fresh context for every env of both seeds, the learner and the key chain untouched
    resumed = resume(carry)
    assert np.asarray(resumed.episode_start).all() and np.asarray(resumed.done_history).all()
    np.testing.assert_array_equal(resumed.key, carry.key)
    learner, resumed, metrics = update(learner, resumed)
    assert np.isfinite(np.asarray(metrics["loss_total"])).all() and np.asarray(learner.update).tolist() == [3, 3]


def test_offpolicy_host_driver_on_the_maze_gives_the_device_driver_metrics():
    # PADDPG: actor and critic updates from the replay, learning from the second update on
    env, params = maze.make("easy")
    train_config = config_for("hppo", num_envs=8, rollout_steps=4, updates_per_chunk=4, channels=4, state_dim=16)
    config = offpolicy_config_for("paddpg", hidden=32, replay_size=256, learning_starts=32, gradient_steps=2)
    algorithm = make_algorithm("paddpg", train_config, config, env)
    init, update_chunk = offpolicy.make_train(algorithm, train_config, config, env, params, total_steps=1000)
    device_state, device_metrics = jax.jit(update_chunk)(jax.jit(init)(jax.random.PRNGKey(2)))
    host = make_offpolicy_host_train(algorithm, train_config, config, JaxEnvOnHost(env, params, 8), 1000)
    state = host.init(jax.random.PRNGKey(2))
    history = []
    for _ in range(train_config.updates_per_chunk):
        state, metrics = host.update(state)
        history.append(jax.device_get(metrics))
    assert float(history[-1]["learning"]) == 1.0 and int(state.env_steps) == int(device_state.env_steps) == 128
    for name, values in device_metrics.items():
        np.testing.assert_allclose(np.stack([m[name] for m in history]), values, rtol=1e-4, atol=1e-5, err_msg=name)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5), state.params, device_state.params)
    np.testing.assert_array_equal(state.buffer.data.option, device_state.buffer.data.option)
    # resume: the replay, the learner and the counters are carried on, the env restarts
    resumed = host.resume(state)
    assert int(resumed.env_steps) == 128 and not np.asarray(resumed.episode_return).any()
    resumed, metrics = host.update(resumed)
    assert int(resumed.updates) == 5 and np.isfinite(jax.device_get(metrics["loss_critic"]))
    # greedy evaluation on a host env: one finished episode per env, the env's per-env metrics as episode fields
    eval_env = JaxEnvOnHost(env, maze.make("easy", split="val")[1], 4)
    policy, memory = offpolicy.greedy_policy(algorithm, eval_env, 4)
    result = evaluate.evaluate_on_host(policy, memory, eval_env, resumed.params, jax.random.PRNGKey(0))
    assert len(result["episodes"]) == 4 and {"success", "episode_return"} <= set(result["episode"])
    assert result["option_counts"].sum() >= 4
