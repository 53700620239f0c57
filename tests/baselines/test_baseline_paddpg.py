"""PADDPG (tart_jax/baselines/paddpg.py): its losses against numpy on tiny linear stand-in networks, inverting
gradients on hand values, masked execution, exploration, one real update (soft targets, determinism), and the
learning probe."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from offpolicy_helpers import train_and_evaluate_seeds
from train_helpers import WIDE_MARGIN_PASSES, WIDE_MARGIN_SEEDS, passing

from envs_jax import probes
from tart_jax.baselines import common, offpolicy_config_for, paddpg
from tart_jax.config import config_for

pytestmark = pytest.mark.timeout(120)

NUM_OPTIONS, CONTINUOUS_DIM = 3, 2
RECORD_DIM = NUM_OPTIONS * (1 + CONTINUOUS_DIM)
TOLERANCE = {"rtol": 1e-5, "atol": 1e-6}


class LinearActor(NamedTuple):
    """Stand-in mu(s) = vector @ w, so the actor gradient has a closed form."""

    def apply(self, params, obs):
        return obs["vector"] @ params["w"]


class LinearCritic(NamedTuple):
    """Stand-in Q(s, a) = vector @ w_s + a @ w_a: dQ/da = w_a on every row."""

    def apply(self, params, obs, action):
        return obs["vector"] @ params["w_s"] + action @ params["w_a"]


def random_batch(rng: np.random.Generator, batch: int = 5, features: int = 4) -> common.Transition:
    obs = {"vector": jnp.asarray(rng.normal(size=(batch, features)), jnp.float32)}
    next_obs = {"vector": jnp.asarray(rng.normal(size=(batch, features)), jnp.float32)}
    return common.Transition(
        obs=obs,
        option=jnp.zeros(batch, jnp.int32),
        continuous=jnp.zeros((batch, CONTINUOUS_DIM)),
        record=jnp.asarray(rng.uniform(-1, 1, size=(batch, RECORD_DIM)), jnp.float32),
        reward=jnp.asarray(rng.normal(size=batch), jnp.float32),
        next_obs=next_obs,
        terminated=jnp.asarray([0.0, 1.0, 0.0, 0.0, 1.0][:batch], jnp.float32),
    )


def linear_params(rng: np.random.Generator, features: int = 4):
    actor = {"w": jnp.asarray(rng.normal(size=(features, RECORD_DIM)), jnp.float32)}
    critic = {
        "w_s": jnp.asarray(rng.normal(size=features), jnp.float32),
        "w_a": jnp.asarray(rng.normal(size=RECORD_DIM), jnp.float32),
    }
    return actor, critic


def test_critic_target_and_loss_match_numpy():
    rng = np.random.default_rng(0)
    batch = random_batch(rng)
    actor_params, critic_params = linear_params(rng)
    target_actor, target_critic = linear_params(rng)
    gamma = 0.9
    target = paddpg.critic_target(target_actor, target_critic, LinearActor(), LinearCritic(), batch, gamma)
    (loss, q), grad = jax.value_and_grad(paddpg.critic_loss, has_aux=True)(critic_params, LinearCritic(), batch, target)

    s, s_next, a = (np.asarray(x, np.float64) for x in (batch.obs["vector"], batch.next_obs["vector"], batch.record))
    r, done = np.asarray(batch.reward, np.float64), np.asarray(batch.terminated, np.float64)
    w_s, w_a = np.asarray(target_critic["w_s"], np.float64), np.asarray(target_critic["w_a"], np.float64)
    expected_target = np.empty(len(r))
    for b in range(len(r)):
        next_action = s_next[b] @ np.asarray(target_actor["w"], np.float64)  # mu'(s'), unclipped
        expected_target[b] = r[b] + gamma * (1.0 - done[b]) * (s_next[b] @ w_s + next_action @ w_a)
    online_q = s @ np.asarray(critic_params["w_s"]) + a @ np.asarray(critic_params["w_a"])
    error = online_q - expected_target
    np.testing.assert_allclose(np.asarray(target), expected_target, **TOLERANCE)
    np.testing.assert_allclose(np.asarray(q), online_q, **TOLERANCE)
    assert float(loss) == pytest.approx(np.mean(error**2), rel=1e-5)
    # d mean(err^2) / dw = 2 mean(err * input): the critic trains on the STORED record, the target is a constant
    np.testing.assert_allclose(np.asarray(grad["w_a"]), 2 * (error[:, None] * a).mean(0), **TOLERANCE)
    np.testing.assert_allclose(np.asarray(grad["w_s"]), 2 * (error[:, None] * s).mean(0), **TOLERANCE)
    target_grad = jax.grad(
        lambda p: paddpg.critic_target(target_actor, p, LinearActor(), LinearCritic(), batch, gamma).sum()
    )(target_critic)
    assert all(float(jnp.abs(g).max()) == 0.0 for g in jax.tree.leaves(target_grad))


def test_actor_gradient_is_the_inverted_critic_gradient_and_leaves_the_critic_alone():
    rng = np.random.default_rng(1)
    batch = random_batch(rng)
    actor_params, critic_params = linear_params(rng)
    actor_params = {"w": actor_params["w"] * 0.5}  # outputs both inside and beyond [-1, 1]
    grads = jax.grad(paddpg.actor_loss, argnums=(0, 3), has_aux=True)(
        actor_params, LinearActor(), LinearCritic(), critic_params, batch.obs
    )[0]
    actor_grad, critic_grad = grads

    s = np.asarray(batch.obs["vector"], np.float64)
    outputs = s @ np.asarray(actor_params["w"], np.float64)
    assert (np.abs(outputs) > 1).any() and (np.abs(outputs) < 1).any()
    dq = np.asarray(critic_params["w_a"], np.float64)
    expected = np.zeros_like(np.asarray(actor_params["w"], np.float64))
    for b in range(len(s)):
        for j in range(RECORD_DIM):  # scores and parameters alike, bounds [-1, 1]
            up = dq[j] > 0
            inverted = dq[j] * ((1 - outputs[b, j]) / 2 if up else (outputs[b, j] + 1) / 2)
            expected[:, j] -= s[b] * inverted / len(s)  # descent on the loss = ascent on inverted Q, batch mean
    np.testing.assert_allclose(np.asarray(actor_grad["w"]), expected, **TOLERANCE)
    assert all(float(jnp.abs(g).max()) == 0.0 for g in jax.tree.leaves(critic_grad))


def test_outputs_pushed_past_a_bound_have_their_gradient_flipped():
    class Identity(NamedTuple):
        def apply(self, params, obs):
            return params["a"]

    # dQ/da = +2 on every output; outputs 0.5 (inside), 1.5 (past +1), -1.5 (past -1 but pushed up)
    critic = {"w_s": jnp.zeros(1), "w_a": jnp.full(RECORD_DIM, 2.0)}
    values = jnp.array([[0.5, 1.5, -1.5, 1.0, -1.0, 0.0, 0.9, -0.9, 3.0]])
    obs = {"vector": jnp.zeros((1, 1))}
    grad, outputs = jax.grad(paddpg.actor_loss, has_aux=True)({"a": values}, Identity(), LinearCritic(), critic, obs)
    # ascent direction 2 * (1 - a) / 2 = 1 - a; the loss gradient is its negative
    expected = -(1.0 - np.asarray(values))
    np.testing.assert_allclose(np.asarray(grad["a"]), expected, **TOLERANCE)
    np.testing.assert_allclose(np.asarray(outputs), np.asarray(values))
    beyond = np.asarray(values) > 1
    assert (np.asarray(grad["a"])[beyond] > 0).all()  # a gradient step now lowers an output above +1
    down = {"w_s": jnp.zeros(1), "w_a": jnp.full(RECORD_DIM, -2.0)}
    grad = jax.grad(paddpg.actor_loss, has_aux=True)({"a": values}, Identity(), LinearCritic(), down, obs)[0]
    np.testing.assert_allclose(np.asarray(grad["a"]), np.asarray(values) + 1.0, **TOLERANCE)  # -(-2 (a + 1) / 2)


def test_execute_takes_the_best_allowed_score_and_its_clipped_parameters():
    parameters = np.array([[[0.1, 0.2], [1.7, -0.3], [-0.4, -2.0]]] * 3)  # (B, K, C)
    scores = np.array([[0.2, 0.9, 0.5], [0.2, 0.9, 0.5], [3.0, 2.0, 1.0]])
    record = jnp.asarray(np.concatenate([scores, parameters.reshape(3, -1)], axis=1), jnp.float32)
    mask = jnp.array([[True, True, True], [True, False, True], [True, True, True]])
    option, continuous = paddpg.execute(record, mask)
    np.testing.assert_array_equal(np.asarray(option), [1, 2, 0])  # row 1: the best (1) is masked; row 2: ties at 1
    np.testing.assert_allclose(np.asarray(continuous), [[1.0, -0.3], [-0.4, -1.0], [0.1, 0.2]], **TOLERANCE)
    scores, split = paddpg.split_action(record, NUM_OPTIONS)
    np.testing.assert_allclose(np.asarray(split), parameters, **TOLERANCE)


def test_explore_redraws_scores_with_epsilon_and_adds_parameter_noise():
    batch = 4000
    action = jnp.concatenate([jnp.full((batch, NUM_OPTIONS), -0.5), jnp.full((batch, 6), 0.2)], axis=1)
    key = jax.random.PRNGKey(0)
    same = paddpg.explore(key, action, NUM_OPTIONS, jnp.float32(0.0), jnp.float32(0.0))
    np.testing.assert_allclose(np.asarray(same), np.asarray(action))
    record = np.asarray(paddpg.explore(key, action, NUM_OPTIONS, jnp.float32(0.5), jnp.float32(0.1)))
    redrawn = (record[:, :NUM_OPTIONS] != -0.5).all(axis=1)
    assert abs(redrawn.mean() - 0.5) < 0.03 and (record[:, :NUM_OPTIONS] >= -0.5).all()
    assert ((record[redrawn, :NUM_OPTIONS] >= 0) & (record[redrawn, :NUM_OPTIONS] < 1)).all()  # U(0, 1), reference
    noise = record[:, NUM_OPTIONS:] - 0.2
    assert abs(noise.std() - 0.1) < 0.005 and abs(noise.mean()) < 0.005
    wide = np.asarray(paddpg.explore(key, action, NUM_OPTIONS, jnp.float32(1.0), jnp.float32(5.0)))
    assert wide.min() == -1.0 and wide.max() == 1.0  # the record the critic sees is what was sent, clipped


def test_acting_respects_the_mask_and_records_the_full_vector():
    train = config_for("hppo", channels=4, state_dim=16)
    algorithm = paddpg.make(train, offpolicy_config_for("paddpg", hidden=16), probes.HybridBandit.spec)
    assert algorithm.record_dim == RECORD_DIM
    env, env_params = probes.make_masked_bandit()
    big, _ = jax.jit(jax.vmap(env.reset, (0, None)))(jax.random.split(jax.random.PRNGKey(3), 1024), env_params)
    init = jax.jit(algorithm.init)
    state = init(jax.random.PRNGKey(0), jax.tree.map(lambda x: x[0], big))
    again = init(jax.random.PRNGKey(0), jax.tree.map(lambda x: x[0], big))
    for a, b in zip(jax.tree.leaves(state), jax.tree.leaves(again), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))  # same seed, same networks
    act = jax.jit(algorithm.act)
    explored = act(state, big, jax.random.PRNGKey(1), jnp.float32(0.0))  # epsilon 1: uniform among allowed
    mask = np.asarray(big["action_mask"])
    option = np.asarray(explored.option)
    assert mask[np.arange(len(option)), option].all() and not mask.all()
    assert set(option[mask.all(axis=1)].tolist()) == {0, 1, 2}
    assert explored.record.shape == (1024, RECORD_DIM) and float(jnp.abs(explored.record).max()) <= 1.0
    recorded = paddpg.execute(explored.record, big["action_mask"])
    np.testing.assert_array_equal(np.asarray(recorded[0]), option)
    np.testing.assert_allclose(np.asarray(recorded[1]), np.asarray(explored.continuous))
    again = act(state, big, jax.random.PRNGKey(1), jnp.float32(0.0))
    np.testing.assert_array_equal(np.asarray(again.record), np.asarray(explored.record))  # same key, same action
    greedy_option, greedy_continuous = jax.jit(algorithm.greedy)(state, big)
    assert mask[np.arange(len(option)), np.asarray(greedy_option)].all()
    assert greedy_continuous.shape == (1024, CONTINUOUS_DIM)


def test_an_update_steps_critic_then_actor_on_the_new_critic_then_soft_targets_vmapped():
    rng = np.random.default_rng(3)
    batch = random_batch(rng)
    actor_params, critic_params = linear_params(rng)
    target_actor, target_critic = linear_params(rng)
    # dQ/da of the critic so small that its own step (lr 1e-3) sets the signs the actor's gradient then has
    critic_params = {"w_s": critic_params["w_s"], "w_a": critic_params["w_a"] * 1e-5}
    config = offpolicy_config_for("paddpg", tau_actor=0.05)  # two different taus (critic 0.01)
    networks = paddpg.Networks(
        LinearActor(), LinearCritic(), common.adam(config.actor_lr, 1e6), common.adam(config.critic_lr, 1e6)
    )
    state = paddpg.PADDPGState(
        actor_params,
        critic_params,
        target_actor,
        target_critic,
        networks.actor_optimizer.init(actor_params),
        networks.critic_optimizer.init(critic_params),
        jnp.int32(0),
    )
    learn = jax.jit(jax.vmap(lambda st, b: paddpg.learn(st, b, networks, config, gamma=0.9)))
    two = jax.tree.map(lambda x: jnp.stack([x, x]), (state, batch))  # two seeds with the same inputs
    both, metrics = learn(*two)
    for leaf in jax.tree.leaves(both):
        np.testing.assert_array_equal(np.asarray(leaf[0]), np.asarray(leaf[1]))  # same inputs, same outputs
    new = jax.tree.map(lambda x: x[0], both)
    assert int(new.steps) == 1 and {"loss_total", "loss_critic", "loss_actor"} <= set(metrics)
    assert all(np.isfinite(np.asarray(v)).all() and v.dtype == jnp.float32 for v in metrics.values())

    # Adam's first step is -lr * sign(gradient): the critic's follows the numpy MSE gradient ...
    s, a = np.asarray(batch.obs["vector"], np.float64), np.asarray(batch.record, np.float64)
    target = np.asarray(paddpg.critic_target(target_actor, target_critic, LinearActor(), LinearCritic(), batch, 0.9))
    error = s @ np.asarray(critic_params["w_s"]) + a @ np.asarray(critic_params["w_a"]) - target
    critic_step = np.asarray(new.critic["w_a"]) - np.asarray(critic_params["w_a"])
    np.testing.assert_allclose(critic_step, -config.critic_lr * np.sign((error[:, None] * a).mean(0)), atol=1e-6)
    # ... and the actor's the inverted gradient of the UPDATED critic (reference order)
    outputs = s @ np.asarray(actor_params["w"], np.float64)
    assert (np.sign(new.critic["w_a"]) != np.sign(critic_params["w_a"])).any()  # old and new critic disagree
    dq = np.broadcast_to(np.asarray(new.critic["w_a"], np.float64), outputs.shape)
    inverted = np.where(dq > 0, dq * (1 - outputs) / 2, dq * (outputs + 1) / 2)
    actor_step = np.asarray(new.actor["w"]) - np.asarray(actor_params["w"])
    np.testing.assert_allclose(actor_step, -config.actor_lr * np.sign(-(s.T @ inverted)), atol=1e-6)
    # target <- tau * online_new + (1 - tau) * target_old, per network with its own tau
    for target_new, online, old, tau in (
        (new.target_critic, new.critic, target_critic, config.tau_critic),
        (new.target_actor, new.actor, target_actor, config.tau_actor),
    ):
        for key in old:
            expected = tau * np.asarray(online[key]) + (1 - tau) * np.asarray(old[key])
            np.testing.assert_allclose(np.asarray(target_new[key]), expected, **TOLERANCE)


# 8000 env steps leave no room for the 5 % exploration phase (400 steps, over before learning starts at 256) or
# the helper's 4 learning steps per 64 env steps; the reference takes one learning step per env step.
LEARNING = {"gradient_steps": 16, "exploration_fraction": 0.3}
# The two-step probe in its Markov variant (show_context=True): with c hidden at step 2, PADDPG's one-step
# target r + gamma Q'(s2, mu'(s2)) is the same for every context at step 1 and cannot prefer the context's
# option (greedy return ~1/3 at 8k-32k steps; PPO's GAE returns carry the reward back instead).


@pytest.mark.background(seconds=56)
@pytest.mark.learning
@pytest.mark.timeout(600)
def test_solves_the_hybrid_bandit():
    """The tied bandit of the TART tests: every option pays at its own heading, so an a_c that ignored a_d would
    be capped at 1/3; random play returns 0.043. Greedy return after 8000 env steps, seeds 0-5, 2-core
    AMD EPYC, one seed per host device: 0.997 0.996 0.994 0.985 0.972 0.989 (threshold 0.8; at 4000 steps,
    2026-12-21, 0.997 0.924 0.791 0.945 0.897 0.908: seed 2 below it, so the budget stays).
    CI trains seeds 0-3 and asks 3 of them (train_helpers.WIDE_MARGIN_SEEDS: every seed clears it by >= 0.05)."""
    env, env_params = probes.make_hybrid_bandit(decoy_value=1.0)
    result = train_and_evaluate_seeds("paddpg", env, env_params, 8000, WIDE_MARGIN_SEEDS, offpolicy_overrides=LEARNING)
    count, message = passing(result["mean_return"], 0.8)
    assert count >= WIDE_MARGIN_PASSES, message


@pytest.mark.background(seconds=56)
@pytest.mark.learning
@pytest.mark.timeout(600)
def test_solves_the_two_step_probe_whose_a_c_depends_on_the_earlier_a_d():
    """A step-2 a_c ignoring d1 returns <= 1/3. At 16,000 env steps 2 of 8 seeds stalled near 0.65 on a 2-core
    AMD EPYC (0.974 0.983 0.971 0.638 0.986 0.988 0.689 0.997, vmapped), so the budget is 32,000. Greedy return,
    seeds 0-5, one per host device, same machine: 0.996 0.997 0.993 0.988 0.980 0.993.
    CI trains seeds 0-3 and asks 3 of them (train_helpers.WIDE_MARGIN_SEEDS: every seed clears it by >= 0.05)."""
    env, env_params = probes.make_two_step_probe(show_context=True)
    result = train_and_evaluate_seeds(
        "paddpg", env, env_params, 32_000, WIDE_MARGIN_SEEDS, offpolicy_overrides=LEARNING
    )
    count, message = passing(result["mean_return"], 0.8)
    assert count >= WIDE_MARGIN_PASSES, message
