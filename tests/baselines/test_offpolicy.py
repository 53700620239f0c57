"""The shared off-policy machinery: replay buffer, common pieces, and the loop (with a stand-in algorithm)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs_jax import probes
from tart_jax.baselines import common, offpolicy, offpolicy_config_for, replay
from tart_jax.baselines.common import Algorithm, Decision
from tart_jax.config import config_for


def test_replay_adds_in_order_wraps_and_samples_only_filled_rows():
    buffer = replay.init({"x": jnp.zeros(2), "k": jnp.int32(0)}, capacity=6)
    for start in (0, 2, 4, 6):
        items = {"x": jnp.arange(start, start + 2, dtype=jnp.float32)[:, None] * jnp.ones(2), "k": jnp.arange(2)}
        buffer = replay.add(buffer, items)
        if start == 2:
            assert int(buffer.size) == 4 and int(buffer.position) == 4
            drawn = replay.sample(buffer, jax.random.PRNGKey(0), 512)
            assert set(np.asarray(drawn["x"][:, 0]).tolist()) == {0.0, 1.0, 2.0, 3.0}  # rows 4, 5 still empty
    # 8 rows written into 6: rows 0, 1 hold the newest pair (6, 7)
    np.testing.assert_array_equal(np.asarray(buffer.data["x"][:, 0]), [6, 7, 2, 3, 4, 5])
    assert int(buffer.size) == 6 and int(buffer.position) == 2
    with pytest.raises(ValueError, match="multiple"):
        replay.add(buffer, {"x": jnp.zeros((4, 2)), "k": jnp.zeros(4, jnp.int32)})
    with pytest.raises(ValueError, match="capacity"):
        replay.init({"x": jnp.zeros(2)}, capacity=0)


def test_replay_vmaps_over_seeds():
    buffers = jax.vmap(lambda _: replay.init({"x": jnp.zeros(3)}, 4))(jnp.arange(2))
    buffers = jax.vmap(replay.add)(buffers, {"x": jnp.ones((2, 2, 3)) * jnp.array([1.0, 2.0])[:, None, None]})
    drawn = jax.vmap(replay.sample, (0, 0, None))(buffers, jax.random.split(jax.random.PRNGKey(0), 2), 5)
    assert drawn["x"].shape == (2, 5, 3)
    np.testing.assert_array_equal(np.asarray(drawn["x"][:, :, 0]), [[1.0] * 5, [2.0] * 5])


def test_inverting_gradients_shrink_towards_the_bound_and_flip_beyond_it():
    grad = jnp.array([1.0, 1.0, -1.0, -1.0, 1.0, -1.0])
    value = jnp.array([0.0, 0.9, 0.0, -0.9, 1.2, -1.2])
    # up: (1 - p) / 2; down: (p + 1) / 2 (Hausknecht & Stone 2016, bounds [-1, 1])
    expected = [0.5, 0.05, -0.5, -0.05, -0.1, 0.1]
    np.testing.assert_allclose(np.asarray(common.inverting_gradients(grad, value)), expected, atol=1e-6)


def test_inverted_actor_loss_has_the_inverted_critic_gradient():
    outputs = jnp.array([[0.2, -0.5], [0.9, 0.0]])
    weights = jnp.array([1.0, -2.0])  # Q = outputs @ weights: dQ/doutputs = weights on every row
    grad = jax.grad(lambda x: common.inverted_actor_loss(lambda y: y @ weights, x))(outputs)
    dq = np.broadcast_to(np.asarray(weights), (2, 2))
    value = np.asarray(outputs)
    inverted = np.where(dq > 0, dq * (1 - value) / 2, dq * (value + 1) / 2)
    np.testing.assert_allclose(np.asarray(grad), -inverted / 2, atol=1e-6)  # descent = minus ascent, batch mean


def test_schedules_masks_targets_and_soft_updates():
    np.testing.assert_allclose(float(common.linear_schedule(1.0, 0.1, jnp.float32(0.5))), 0.55, rtol=1e-6)
    assert float(common.linear_schedule(1.0, 0.1, jnp.float32(3.0))) == pytest.approx(0.1)
    mask = jnp.array([[True, False, True]] * 4000)
    options = common.epsilon_greedy(jax.random.PRNGKey(0), jnp.zeros(4000, jnp.int32), mask, jnp.float32(1.0))
    assert set(np.asarray(options).tolist()) == {0, 2}
    values = jnp.array([[0.0, 5.0, 1.0]])
    assert int(common.masked_argmax(values, mask[:1])[0]) == 2 and float(common.masked_max(values, mask[:1])[0]) == 1
    target = common.clipped_double_q_target(
        jnp.array([1.0, 1.0]), jnp.array([0.0, 1.0]), jnp.array([3.0, 3.0]), jnp.array([2.0, 9.0]), gamma=0.5
    )
    np.testing.assert_allclose(np.asarray(target), [2.0, 1.0])
    mixed = common.soft_update({"w": jnp.zeros(2)}, {"w": jnp.ones(2)}, 0.1)
    np.testing.assert_allclose(np.asarray(mixed["w"]), [0.1, 0.1])
    parameters = jnp.arange(12.0).reshape(2, 3, 2)
    np.testing.assert_array_equal(
        np.asarray(common.select_parameters(parameters, jnp.array([2, 0]))), [[4.0, 5.0], [6.0, 7.0]]
    )


def counting_algorithm(record_dim=3, warmup_steps=0):
    """A stand-in learner: acts uniformly among allowed options, counts its update calls, samples the buffer."""

    def init(key, obs):
        return {"updates": jnp.int32(0), "reward_seen": jnp.float32(0.0)}

    def act(state, obs, key, progress):
        mask = obs["action_mask"]
        option = common.epsilon_greedy(key, jnp.zeros(mask.shape[0], jnp.int32), mask, jnp.float32(1.0))
        continuous = jax.random.uniform(key, (mask.shape[0], 2), minval=-1, maxval=1)
        return Decision(option, continuous, jnp.full((mask.shape[0], record_dim), progress))

    def greedy(state, obs):
        batch = obs["action_mask"].shape[0]
        return jnp.zeros(batch, jnp.int32), jnp.zeros((batch, 2))

    def update(state, buffer, key):
        batch = replay.sample(buffer, key, 8)
        state = {"updates": state["updates"] + 1, "reward_seen": state["reward_seen"] + batch.reward.mean()}
        return state, {"loss_total": jnp.float32(0.0), "progress": batch.record.max()}

    return Algorithm(init, act, greedy, update, record_dim, warmup_steps)


@pytest.mark.timeout(120)
def test_loop_counts_steps_starts_updates_on_time_and_is_deterministic():
    env, params = probes.make_hybrid_bandit()
    train = config_for("hppo", num_envs=8, rollout_steps=4, updates_per_chunk=5, channels=4, state_dim=16)
    config = offpolicy_config_for("pdqn", replay_size=64, learning_starts=64, gradient_steps=3)
    init, update_chunk = offpolicy.make_train(counting_algorithm(), train, config, env, params, total_steps=800)
    run = jax.jit(lambda key: update_chunk(init(key)))
    state, metrics = run(jax.random.PRNGKey(0))
    # 5 updates of 8 envs x 4 steps: learning from the update whose env steps reach 64 (the 2nd), 3 calls each
    assert int(state.env_steps) == 160 and int(state.updates) == 5
    np.testing.assert_array_equal(np.asarray(metrics["learning"]), [0, 1, 1, 1, 1])
    assert int(state.params["updates"]) == 4 * 3
    assert int(state.buffer.size) == 64  # capacity, wrapped
    assert float(state.params["reward_seen"]) > 0  # the buffer holds the bandit's rewards
    assert np.all(np.asarray(metrics["episodes"]) == 32)  # one-step episodes
    again, metrics_again = run(jax.random.PRNGKey(0))
    for name in metrics:
        np.testing.assert_array_equal(np.asarray(metrics[name]), np.asarray(metrics_again[name]))
    seeds, _ = jax.vmap(run)(jax.random.split(jax.random.PRNGKey(1), 2))
    assert seeds.env_steps.shape == (2,)
    with pytest.raises(ValueError, match="multiple of num_envs"):
        offpolicy.make_train(counting_algorithm(), train, offpolicy_config_for("pdqn", replay_size=60), env, params, 10)


@pytest.mark.timeout(120)
def test_exploration_clock_starts_when_the_policy_first_acts():
    env, params = probes.make_hybrid_bandit()
    train = config_for("hppo", num_envs=8, rollout_steps=4, updates_per_chunk=5, channels=4, state_dim=16)
    config = offpolicy_config_for(
        "pdqn", replay_size=64, learning_starts=64, gradient_steps=3, exploration_fraction=0.05
    )
    # learning from update 2 (64 env steps); a 5-step warm-up takes updates 2 and 3 (3 calls each), so the
    # policy first acts in update 4, from env step 96; 5 % of 800 = 40 exploration steps
    assert offpolicy.exploration_start(5, config, 32) == 96
    assert offpolicy.exploration_start(0, config, 32) == 0
    assert offpolicy.exploration_start(6, dataclasses.replace(config, learning_starts=0), 32) == 64
    for warmup, explore_from, expected in ((5, 96, [0.0, 0.0, 0.0, 0.8, 1.0]), (0, 0, [0.8, 1.0, 1.0, 1.0, 1.0])):
        init, update_chunk = offpolicy.make_train(
            counting_algorithm(warmup_steps=warmup), train, config, env, params, total_steps=800
        )
        state, metrics = jax.jit(lambda key, f=update_chunk, i=init: f(i(key)))(jax.random.PRNGKey(0))
        np.testing.assert_allclose(np.asarray(metrics["exploration_progress"]), expected, rtol=1e-6)
        # the replay keeps the last 64 steps (env steps 96..159, 8 per step); each record is the progress act saw
        seen = np.asarray(state.buffer.data.record)[:, 0]
        assert seen.min() == pytest.approx((96 - explore_from) / 40)
        assert seen.max() == pytest.approx((152 - explore_from) / 40)


@pytest.mark.timeout(120)
def test_evaluation_uses_the_shared_protocol():
    env, params = probes.make_hybrid_bandit()
    evaluate = jax.jit(offpolicy.make_evaluate(counting_algorithm(), env, params, 16))
    result = evaluate({"updates": jnp.int32(0), "reward_seen": jnp.float32(0.0)}, jax.random.PRNGKey(0))
    assert result["episode"]["success"].shape == (16,) and bool(result["finished"].all())
    assert float(result["option_counts"][0]) == 16  # the greedy stand-in always picks NoOp
