"""The GRU torso (`--train.torso gru`, Bae et al.'s GRU-MLP policy): the loss reruns it to the rollout's numbers,
its state restarts with each episode, its gradients arrive, bad settings are named, and it learns a probe."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from train_helpers import (
    WIDE_MARGIN_PASSES,
    WIDE_MARGIN_SEEDS,
    passing,
    rollout_batch,
    train_seeds,
)

from envs_jax import probes
from tart_jax import ppo, tart
from tart_jax.config import config_for

pytestmark = [pytest.mark.timeout(300), pytest.mark.background(seconds=92)]

# 2-step episodes: the GRU restarts every other step, inside chunks and at chunk starts alike
GRU = dict(
    num_envs=8,
    rollout_steps=12,
    updates_per_chunk=2,
    num_epochs=1,
    num_minibatches=2,
    warmup_updates=1,
    torso="gru",
    gru_hidden=16,
    gru_chunk_len=4,
    history_len=2,
)


@pytest.fixture(scope="module", params=["tart", "hppo"])
def probe_rollouts(request):
    env, params = probes.make_two_step_probe(horizon=3)  # episodes of 2 steps over 12-step rollouts
    config = config_for(request.param, **GRU)
    return (config, *rollout_batch(config, env, params, rollouts=2))


def test_the_loss_reruns_the_gru_to_the_rollout_policy_and_values(probe_rollouts):
    # with the rollout's params every PPO ratio is exactly 1 and the values are the stored ones: the chunked rerun
    # from the stored states reproduces what the rollout's step-by-step GRU computed
    config, parts, runner, data = probe_rollouts
    transition = data["transition"]
    assert transition.torso_state.shape == (config.rollout_steps, config.num_envs, config.gru_hidden)
    assert 0 < int(transition.episode_start.sum()) < transition.episode_start.size
    agent = parts.agent

    @jax.jit  # one program: op by op the check compiled some 300 small ones
    def rerun(params, data):
        transition = data["transition"]
        z = agent.apply(params, transition.obs, method=tart.Agent.encode)
        values = lambda starts: agent.apply(  # noqa: E731
            params,
            tart.torso_sequence(agent, params, z, transition.torso_state, starts),
            transition.option,
            transition.code,
            method=tart.Agent.values,
        )
        batch = jax.tree.map(lambda a: a[:, : config.envs_per_minibatch], data)
        _, (metrics, _) = parts.loss_fn(params, batch, jnp.float32(1.0), jax.random.PRNGKey(0))
        # without the restarts the same rerun gives other values (the check is not vacuous)
        return values(transition.episode_start), values(jnp.zeros_like(transition.episode_start))[0], metrics

    (value_d, value_c), stale, metrics = rerun(runner.params, data)
    np.testing.assert_allclose(value_d, transition.value_d, atol=1e-5)
    np.testing.assert_allclose(value_c, transition.value_c, atol=1e-5)
    assert float(np.max(np.abs(stale - transition.value_d))) > 1e-3
    assert abs(float(metrics["approx_kl_discrete"])) < 1e-6 and abs(float(metrics["approx_kl_continuous"])) < 1e-5


def test_the_gru_state_restarts_where_an_episode_starts(probe_rollouts):
    config, parts, runner, data = probe_rollouts
    transition = data["transition"]
    agent = parts.agent
    z = jax.jit(lambda p, obs: agent.apply(p, obs, method=tart.Agent.encode))(runner.params, transition.obs)
    features = jax.jit(lambda p, z, state, start: agent.apply(p, z, state, start, method=tart.Agent.features)[1])
    # feeding any state at an episode's first step gives the state a fresh episode gets
    noise = jax.random.normal(jax.random.PRNGKey(1), transition.torso_state[0].shape)
    start = jnp.ones(z.shape[1], bool)
    fresh = features(runner.params, z[0], jnp.zeros_like(noise), start)
    reset = features(runner.params, z[0], noise, start)
    np.testing.assert_array_equal(fresh, reset)
    kept = features(runner.params, z[0], noise, ~start)
    assert float(jnp.max(jnp.abs(kept - fresh))) > 1e-3


def test_gradients_reach_the_gru(probe_rollouts):
    # (training end to end with the GRU: the air-combat tiny run in tests/experiments/test_experiment_aircombat.py)
    config, parts, runner, data = probe_rollouts
    batch = jax.tree.map(lambda a: a[:, : config.envs_per_minibatch], data)
    grads = jax.jit(jax.grad(lambda p: parts.loss_fn(p, batch, jnp.float32(1.0), jax.random.PRNGKey(0))[0]))(
        runner.params
    )  # jitted: op by op it compiled some 300 small programs
    torso = grads["params"]["torso"]
    assert set(torso) == {"GRUCell_0"}
    assert all(float(np.sum(np.abs(g))) > 0 for g in jax.tree.leaves(torso))


def test_without_a_gru_the_carried_state_is_empty():
    env, params = probes.make_two_step_probe()
    config = config_for("tart", num_envs=4, rollout_steps=8, num_minibatches=2, nce_envs=2, history_len=2)
    runner = jax.eval_shape(ppo.make_parts(config, env, params).init, jax.random.PRNGKey(0))  # shapes: no compile
    assert config.torso_width == 0 and runner.carry.torso_state.shape == (4, 0)
    assert "torso" not in runner.params["params"]


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"torso": "lstm"}, "torso must be one of ['mlp', 'gru'], got 'lstm'"),
        (
            {"torso": "gru", "rollout_steps": 12, "gru_chunk_len": 8},
            "rollout_steps = 12 is not divisible by gru_chunk_len = 8",
        ),
        ({"torso": "gru", "gru_hidden": 0}, "gru_hidden must be >= 1"),
    ],
)
def test_bad_torso_settings_are_named(overrides, message):
    with pytest.raises(ValueError, match=message.replace("[", r"\[").replace("]", r"\]")):
        config_for("tart", **overrides)


@pytest.mark.learning
def test_tart_with_the_gru_solves_the_two_step_probe():
    """As test_tart.py's two-step probe (step 2 must take the heading of step 1's option; ignoring it caps the
    return at 1/3), with the GRU between phi and the heads (chunks of 8 steps over 16-step rollouts). Mean return
    of the last 5 of 20 updates (20,480 env steps), seeds 0-5, one per host device, 2-core AMD EPYC: 0.947 0.934
    0.949 0.923 0.943 0.910 (threshold 0.8; at 30 updates, the earlier budget, 0.955 0.962 0.937 0.936 0.979
    0.968).
    CI trains seeds 0-3 and asks 3 of them (train_helpers.WIDE_MARGIN_SEEDS: every seed clears it by >= 0.05)."""
    env, params = probes.make_two_step_probe()
    config = config_for(
        "tart",
        num_envs=64,
        rollout_steps=16,
        updates_per_chunk=10,
        learning_rate=1e-3,
        history_len=2,
        torso="gru",
        gru_chunk_len=8,
    )
    _, metrics = train_seeds(env, params, config, WIDE_MARGIN_SEEDS, chunks=2)
    count, message = passing(metrics["episode_return"][:, -5:].mean(1), 0.8)
    assert count >= WIDE_MARGIN_PASSES, message
