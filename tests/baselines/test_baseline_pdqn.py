"""P-DQN / MP-DQN (tart_jax/baselines/pdqn.py): losses against NumPy references, inverting gradients on hand
numbers, MP-DQN's multi-pass masking, masked exploration, gradient routing, determinism, and probe learning."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from offpolicy_helpers import train_and_evaluate_seeds
from train_helpers import LEARNING_PASSES, LEARNING_SEEDS, WIDE_MARGIN_PASSES, WIDE_MARGIN_SEEDS, passing

from envs_jax import probes
from tart_jax.baselines import common, pdqn, replay
from tart_jax.baselines.config import offpolicy_config_for
from tart_jax.config import config_for

pytestmark = pytest.mark.timeout(120)

K, C, B = 3, 2, 5  # options, parameter width, batch
SPEC = probes.HybridBandit.spec  # the probes' observation (random_obs) and action: K options, a_c of width C
TINY_TRAIN = config_for("hppo", channels=2, state_dim=8, num_blocks=0)
TINY_OFFPOLICY = {"hidden": 16, "replay_batch": 8, "replay_size": 64}


ROWS = 64  # observations per act call in the acting and update tests (one compiled shape)


def random_obs(seed, batch=B):
    """Probe-shaped observations; NoOp (option 0) always allowed, the others at random. Drawn with NumPy: every
    jitted jax.random call costs a compile (seconds on this CPU)."""
    rng = np.random.default_rng(seed)
    mask = rng.random((batch, K)) < 0.5
    mask[:, 0] = True
    local, vector = rng.random((batch, 2, 5, 5), np.float32), rng.random((batch, 7), np.float32)
    return {"local": jnp.asarray(local), "vector": jnp.asarray(vector), "action_mask": jnp.asarray(mask)}


@functools.cache
def jitted(multipass):
    """(algorithm, config, jitted act, greedy, update), compiled once for the whole module."""
    config = offpolicy_config_for("mpdqn" if multipass else "pdqn", **TINY_OFFPOLICY)
    algorithm = pdqn.make(TINY_TRAIN, config, SPEC, multipass=multipass)
    return algorithm, config, jax.jit(algorithm.act), jax.jit(algorithm.greedy), jax.jit(algorithm.update)


def obs_example():
    return jax.tree.map(lambda x: x[0], random_obs(1, B))


@functools.cache
def initial_state(seed=0):
    """A learner state of both variants: MP-DQN's networks are P-DQN's (the same parameter tree) and only Q's
    forward differs, so one compiled init serves both (test_multipass_shares_the_state)."""
    return jax.jit(jitted(False)[0].init)(jax.random.PRNGKey(seed), obs_example())


def fill_buffer(act, state, seed):
    """A replay of ROWS transitions acted by `act` (epsilon 1) on random observations."""
    obs, next_obs = random_obs(seed, ROWS), random_obs(seed + 1, ROWS)
    decision = act(state, obs, jax.random.PRNGKey(seed), jnp.float32(0.0))
    reward = jnp.asarray(np.random.default_rng(seed).random(ROWS, np.float32))
    terminated = jnp.asarray(np.arange(ROWS) % 3 == 0, jnp.float32)
    items = common.Transition(obs, decision.option, decision.continuous, decision.record, reward, next_obs, terminated)
    return replay.ReplayBuffer(items, jnp.int32(0), jnp.int32(ROWS))  # full: every row was added


def tree_equal(a, b):
    """Leaf-wise equality in NumPy (eager jnp ops on every leaf shape would each compile)."""
    return all(
        np.array_equal(x, y)
        for x, y in zip(jax.tree.leaves(jax.device_get(a)), jax.tree.leaves(jax.device_get(b)), strict=True)
    )


# ----------------------------------------------------------------------------------------------- losses vs NumPy


@pytest.mark.timeout(60)
def test_q_loss_matches_numpy_with_masked_next_max():
    rng = np.random.default_rng(0)
    record = rng.uniform(-1, 1, (B, K * C)).astype(np.float32)
    weight, bias = rng.normal(size=(K * C, K)).astype(np.float32), rng.normal(size=K).astype(np.float32)
    next_q = rng.normal(size=(B, K)).astype(np.float32)
    next_q[0] = [0.1, 0.2, 5.0]  # the largest value sits on a masked option: the target must ignore it
    mask = np.array([[1, 1, 0], [1, 0, 0], [1, 1, 1], [1, 0, 1], [1, 1, 1]], bool)
    option = np.array([0, 2, 1, 1, 0], np.int32)
    reward = rng.normal(size=B).astype(np.float32)
    terminated = np.array([0, 1, 0, 0, 1], np.float32)
    gamma = 0.9
    batch = common.Transition(
        {},
        jnp.asarray(option),
        jnp.zeros((B, C)),
        jnp.asarray(record),
        jnp.asarray(reward),
        {"action_mask": jnp.asarray(mask)},
        jnp.asarray(terminated),
    )

    def q_of(parameters):  # a linear Q on the flat parameters
        return parameters.reshape(B, -1) @ weight + bias

    loss, predicted = jax.jit(lambda batch, next_q: pdqn.q_loss(q_of, batch, next_q, gamma, SPEC))(batch, next_q)

    expected_loss, expected_predicted = 0.0, []
    for b in range(B):
        q_b = record[b] @ weight + bias
        next_value = max(next_q[b, k] for k in range(K) if mask[b, k])
        target = reward[b] + gamma * (1.0 - terminated[b]) * next_value
        expected_predicted.append(q_b[option[b]])
        expected_loss += (q_b[option[b]] - target) ** 2 / B
    assert max(next_q[0, k] for k in range(K) if mask[0, k]) == np.float32(0.2)
    np.testing.assert_allclose(predicted, expected_predicted, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(loss, expected_loss, rtol=1e-5, atol=1e-5)


def quadratic_q_numpy(x, heading):
    """Q_k(x) = -|x_k - h_k|^2 + 0.5 x_k . x_{k+1}: every Q_k also depends on a neighbour's parameters."""
    return -np.sum((x - heading) ** 2, -1) + 0.5 * np.sum(x * np.roll(x, -1, axis=1), -1)


@pytest.mark.timeout(60)
def test_parameter_loss_gradient_is_inverted_dq_dx():
    rng = np.random.default_rng(1)
    x = rng.uniform(-1, 1, (B, K, C))
    x[0, 0] = [1.2, -1.3]  # beyond the bounds: the inverted gradient must push back inside
    x[1, 1] = [0.999, -0.999]
    heading = rng.uniform(-1, 1, (K, C))

    def q_of(parameters):
        return -jnp.sum((parameters - heading) ** 2, -1) + 0.5 * jnp.sum(parameters * jnp.roll(parameters, -1, 1), -1)

    grad = jax.jit(jax.grad(lambda p: pdqn.parameter_loss(q_of, p)))(jnp.asarray(x, jnp.float32))

    # NumPy: central finite differences of sum_k Q_k, then Hausknecht & Stone's rule by hand
    dq = np.zeros_like(x)
    eps = 1e-6
    for index in np.ndindex(*x.shape):
        up, down = x.copy(), x.copy()
        up[index] += eps
        down[index] -= eps
        dq[index] = (quadratic_q_numpy(up, heading).sum() - quadratic_q_numpy(down, heading).sum()) / (2 * eps)
    inverted = np.where(dq > 0, dq * (1.0 - x) / 2.0, dq * (x + 1.0) / 2.0)
    np.testing.assert_allclose(grad, -inverted / B, rtol=1e-4, atol=1e-5)
    # a descent step on the loss moves both out-of-bound values back towards [-1, 1]
    assert grad[0, 0, 0] > 0 and grad[0, 0, 1] < 0


@pytest.mark.timeout(30)
def test_inverting_gradients_hand_numbers():
    grad = jnp.array([2.0, -2.0, 1.0, -1.0, 4.0])
    value = jnp.array([0.5, 0.5, 1.5, -1.5, -1.0])
    # up: g (1 - p) / 2; down: g (p + 1) / 2
    expected = [2 * 0.5 / 2, -2 * 1.5 / 2, 1 * -0.5 / 2, -1 * -0.5 / 2, 4 * 2.0 / 2]
    np.testing.assert_allclose(common.inverting_gradients(grad, value), expected, rtol=1e-6)


# ----------------------------------------------------------------------------------------------- networks


@pytest.mark.timeout(60)
def test_q_network_is_torso_mlp_and_multipass_is_k_masked_calls():
    obs = random_obs(0, B)
    rng = np.random.default_rng(0)
    x, other = (jnp.asarray(rng.uniform(-1, 1, (B, K, C)), jnp.float32) for _ in range(2))
    torso = {"spec": SPEC, "channels": 2, "num_blocks": 0, "state_dim": 8}
    single = pdqn.QNetwork(**torso, hidden=16, multipass=False)
    multi = pdqn.QNetwork(**torso, hidden=16, multipass=True)
    reference = common.TorsoMLP(**torso, features=(16, K))
    params = initial_state().q_params
    reference_shapes = jax.eval_shape(reference.init, jax.random.PRNGKey(0), obs, x.reshape(B, -1))
    assert jax.tree.map(jnp.shape, params) == jax.tree.map(jnp.shape, reference_shapes)  # the same parameter tree

    @jax.jit
    def forward(params):  # one compiled program for every call below
        only_block = [jnp.zeros_like(x).at[:, k].set(x[:, k]).reshape(B, -1) for k in range(K)]
        changed = [other.at[:, k].set(x[:, k]) for k in range(K)]  # every block but k replaced
        return {
            "single": single.apply(params, obs, x),
            "reference": reference.apply(params, obs, x.reshape(B, -1)),
            "multi": multi.apply(params, obs, x),
            "reference_pass": jnp.stack([reference.apply(params, obs, p)[:, k] for k, p in enumerate(only_block)], 1),
            "multi_changed": jnp.stack([multi.apply(params, obs, p)[:, k] for k, p in enumerate(changed)], 1),
            "single_changed": jnp.stack([single.apply(params, obs, p)[:, k] for k, p in enumerate(changed)], 1),
        }

    q = jax.device_get(forward(params))
    np.testing.assert_allclose(q["single"], q["reference"], atol=1e-6)  # P-DQN's Q is TorsoMLP on s + all x
    assert q["multi"].shape == (B, K)
    # pass k sees only block k of the parameters and Q_k is its head k ...
    np.testing.assert_allclose(q["multi"], q["reference_pass"], atol=1e-6)
    # ... so MP-DQN's Q_k ignores the other options' parameters, while P-DQN's depends on them
    np.testing.assert_allclose(q["multi_changed"], q["multi"], atol=1e-6)
    assert np.all(np.abs(q["single_changed"] - q["single"]).max(0) > 1e-6)


@pytest.mark.timeout(30)
def test_multipass_shares_the_state():
    pdqn_shapes = jax.eval_shape(jitted(False)[0].init, jax.random.PRNGKey(0), obs_example())
    mpdqn_shapes = jax.eval_shape(jitted(True)[0].init, jax.random.PRNGKey(0), obs_example())
    assert jax.tree.map(jnp.shape, pdqn_shapes) == jax.tree.map(jnp.shape, mpdqn_shapes)


@pytest.mark.timeout(60)
def test_parameter_network_shape_and_small_init():
    net = pdqn.ParameterNetwork(SPEC, channels=2, num_blocks=0, state_dim=8, hidden=16, num_options=K, continuous_dim=C)
    x = jax.jit(net.apply)(initial_state().x_params, random_obs(3, B))
    assert x.shape == (B, K, C)
    assert float(np.max(np.abs(x))) < 1e-2  # N(0, 1e-4) output layer, zero bias: parameters start near 0


# ----------------------------------------------------------------------------------------------- acting


@pytest.mark.timeout(60)
@pytest.mark.parametrize("multipass", [False, True])
def test_act_and_greedy_respect_the_mask(multipass):
    algorithm, _, act, greedy, _ = jitted(multipass)
    state = initial_state()
    obs = random_obs(2, ROWS)
    allowed = np.asarray(obs["action_mask"])
    for seed, progress in enumerate((0.0, 0.0, 0.5, 1.0)):  # epsilon 1 (all random), mixed, 0.01 (mostly greedy)
        decision = act(state, obs, jax.random.PRNGKey(seed), jnp.float32(progress))
        assert np.all(np.take_along_axis(allowed, np.asarray(decision.option)[:, None], 1))
        record = np.asarray(decision.record).reshape(-1, K, C)
        executed = record[np.arange(ROWS), np.asarray(decision.option)]
        np.testing.assert_allclose(decision.continuous, np.clip(executed, -1, 1), atol=1e-7)
    everything_random = act(state, obs, jax.random.PRNGKey(7), jnp.float32(0.0))
    assert len(np.unique(everything_random.option)) == K  # uniform among the allowed options
    assert float(np.std(everything_random.record)) > 0.3  # uniform parameters on [-1, 1] in the random branch
    option, continuous = greedy(state, obs)
    assert np.all(np.take_along_axis(allowed, np.asarray(option)[:, None], 1))
    assert continuous.shape == (ROWS, C) and algorithm.record_dim == K * C


@pytest.mark.timeout(60)
@pytest.mark.parametrize("multipass", [False, True])
def test_init_act_update_vmap_over_seeds(multipass):
    algorithm = jitted(multipass)[0]
    keys = jnp.stack([jax.random.PRNGKey(0), jax.random.PRNGKey(1)])
    obs = random_obs(1, ROWS)
    buffer = jax.eval_shape(functools.partial(fill_buffer, algorithm.act, seed=0), initial_state())

    def seed_run(key, buffer):  # traced only (eval_shape): vmapping needs no compile to be checked
        state = algorithm.init(key, obs_example())
        decision = algorithm.act(state, obs, key, jnp.float32(0.5))
        state, metrics = algorithm.update(state, buffer, key)
        return decision, state, metrics

    decisions, states, metrics = jax.eval_shape(jax.vmap(seed_run, (0, None)), keys, buffer)
    assert decisions.option.shape == (2, ROWS) and decisions.record.shape == (2, ROWS, K * C)
    assert states.steps.shape == (2,) and metrics["loss_total"].shape == (2,)


# ----------------------------------------------------------------------------------------------- update


@pytest.mark.timeout(90)
def test_update_routing_targets_and_determinism():
    _, config, act, _, update = jitted(False)
    state = initial_state()
    buffer = fill_buffer(act, state, 2)
    key = jax.random.PRNGKey(3)
    new, metrics = update(state, buffer, key)
    again, metrics_again = update(state, buffer, key)
    assert tree_equal(new, again) and tree_equal(metrics, metrics_again)  # same key -> same state
    assert all(np.isfinite(float(value)) for value in metrics.values()) and int(new.steps) == 1

    # the parameter loss never reaches Q: another parameter network changes that loss but not Q's step
    other, other_metrics = update(state.replace(x_params=initial_state(1).x_params), buffer, key)
    assert float(other_metrics["loss_parameters"]) != float(metrics["loss_parameters"])
    assert tree_equal(other.q_params, new.q_params)
    new, state = jax.device_get(new), jax.device_get(state)
    assert not tree_equal(new.x_params, state.x_params)
    # soft targets: target <- tau * online + (1 - tau) * target, from targets equal to the initial online nets
    for target, online, old, tau in (
        (new.q_target, new.q_params, state.q_params, config.tau_critic),
        (new.x_target, new.x_params, state.x_params, config.tau_actor),
    ):
        expected = jax.tree.map(lambda o, p, tau=tau: tau * o + (1 - tau) * p, online, old)
        jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7), target, expected)


# ----------------------------------------------------------------------------------------------- learning


@pytest.mark.background(seconds=83)
@pytest.mark.learning
@pytest.mark.timeout(600)
@pytest.mark.parametrize("algo, total_steps", [("pdqn", 16_000), ("mpdqn", 4000)])
def test_solves_hybrid_bandit(algo, total_steps):
    """The tied bandit of the TART tests: an a_c ignoring a_d would be capped at 1/3; random 0.043, optimal 1.0.
    Greedy return, seeds 0-5, one per host device, 2-core AMD EPYC, threshold 0.8: P-DQN at 8000 env steps 0.878
    0.936 0.975 0.750 0.997 0.965 (seed 3 short of it, so its budget is 16,000: 0.870 0.887 0.988 0.875 0.967
    0.969); MP-DQN at 4000 (2026-12-21) 0.990 0.995 0.998 0.969 0.987 0.992 (at 8000, the earlier budget, 0.995
    0.996 0.992 0.998 1.000 0.992).
    CI trains seeds 0-3 and asks 3 of them (train_helpers.WIDE_MARGIN_SEEDS: every seed clears it by >= 0.05)."""
    env, env_params = probes.make_hybrid_bandit(decoy_value=1.0)
    result = train_and_evaluate_seeds(algo, env, env_params, total_steps, WIDE_MARGIN_SEEDS)
    count, message = passing(result["mean_return"], 0.8)
    assert count >= WIDE_MARGIN_PASSES, message


@pytest.mark.learning
@pytest.mark.slow  # the bandit test checks learning in CI; this one adds the two-step credit (-m slow)
@pytest.mark.timeout(600)
@pytest.mark.parametrize("algo", ["pdqn", "mpdqn"])
def test_solves_the_markov_two_step_probe(algo):
    """show_context=True: with c hidden at step 2 a one-step target is the same for every context (~1/3 reached);
    a step-2 a_c ignoring d1 returns <= 1/3. Greedy return after 16,000 env steps, seeds 0-5, one per host
    device, 2-core AMD EPYC: pdqn 0.988 0.982 0.990 0.977 0.980 0.930; mpdqn 0.999 0.994 0.999 0.998 0.996 0.992."""
    env, env_params = probes.make_two_step_probe(show_context=True)
    result = train_and_evaluate_seeds(algo, env, env_params, 16_000, LEARNING_SEEDS)
    count, message = passing(result["mean_return"], 0.8)
    assert count >= LEARNING_PASSES, message
