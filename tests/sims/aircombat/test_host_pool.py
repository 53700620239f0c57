"""The host driver on the air-combat pool: the adapter's contract, a few TART updates on real JSBSim workers, a
checkpoint resumed into a fresh pool, and greedy evaluation on a held-out evaluation pool."""

from __future__ import annotations

import dataclasses
import functools

import jax
import numpy as np
import pytest
from pool_toy_env import DIE, ToyEnv

from envs_jax.spec import MASK, VECTOR
from experiments.harness.checkpointing import Checkpointer, flatten, unflatten
from sims.aircombat.host_env import (
    EVALUATION_SEED,
    PoolHostEnv,
    evaluation_seed,
    make_evaluation_env,
    make_host_env,
    seed_from_keys,
)
from sims.aircombat.pool import EnvPool
from tart_jax import evaluate, ppo
from tart_jax.config import config_for
from tart_jax.host_driver import make_host_train

TINY = dict(
    num_envs=4,
    rollout_steps=8,
    num_epochs=1,
    num_minibatches=2,
    warmup_updates=1,
    state_dim=16,
    hidden=16,
    code_dim=8,
    num_codes=4,
    action_embed_dim=4,
    nce_envs=2,
)


@pytest.mark.timeout(120)
def test_the_pool_adapter_declares_its_spec_and_moves_the_mask_and_episodes_into_arrays():
    with PoolHostEnv(EnvPool(functools.partial(ToyEnv, die=True), 4, num_workers=2, seed=7, timeout_s=30.0)) as env:
        spec = env.spec
        assert [(f.name, f.shape, f.kind) for f in spec.observation] == [
            ("features", (3,), VECTOR),
            ("action_mask", (4,), MASK),
        ]
        assert (spec.num_options, spec.continuous_dim) == (4, 4)
        assert spec.continuous_low == (0.0,) * 4 and spec.continuous_high == (1.0,) * 4
        obs = env.reset(np.zeros((4, 2), np.uint32))
        assert obs["features"].shape == (4, 3) and obs["action_mask"].dtype == bool
        ended = np.zeros(4, bool)
        for _ in range(12):  # ToyEnv episodes last 3 to 8 steps
            obs, reward, terminated, truncated, info = env.step(None, (np.zeros(4, int), np.full((4, 4), 0.5)))
            done = terminated | truncated
            ended |= done
            assert set(info) == {"final_obs", "success", "episode_return", "restarted", "episodes"}
            assert [i for i, _ in info["episodes"]] == np.flatnonzero(done).tolist()
            for index, episode in info["episodes"]:
                assert info["episode_return"][index] == np.float32(episode["return"])
                assert np.isnan(info["success"][index])  # ToyEnv reports no success: NaN, never a made-up 0
            assert not info["restarted"].any()
        assert ended.all()
        # a worker killed mid-step: its envs (0 and 1) come back restarted and truncated
        obs, reward, terminated, truncated, info = env.step(None, (np.array([DIE, 0, 0, 0]), np.zeros((4, 4))))
        assert info["restarted"].tolist() == [True, True, False, False] and truncated[:2].all()


def test_seeds_from_keys_are_training_seeds_and_evaluation_seeds_are_held_out():
    keys = np.asarray(jax.random.split(jax.random.PRNGKey(0), 64))
    seeds = {seed_from_keys(keys[i : i + 1]) for i in range(64)}
    assert len(seeds) == 64 and max(seeds) + 4096 < EVALUATION_SEED
    assert evaluation_seed(0) == EVALUATION_SEED < evaluation_seed(1)
    with pytest.raises(ValueError, match="evaluation seed must be >= 0"):
        evaluation_seed(-1)


def short_scenario(max_steps: int):
    from sims.aircombat.scenarios import get_scenario

    return dataclasses.replace(get_scenario("easy"), max_steps=max_steps)


@pytest.mark.jsbsim
@pytest.mark.timeout(600)
def test_tart_trains_on_the_air_combat_pool_resumes_from_a_checkpoint_and_evaluates(tmp_path):
    pytest.importorskip("jsbsim")
    config = config_for("tart", **TINY)
    scenario = short_scenario(24)  # episodes end within 3 rollouts, so the episode metrics are exercised
    with make_host_env(scenario, config.num_envs, num_workers=2, timeout_s=60.0) as env:
        assert env.spec.observation[0].shape == (40,) and env.spec.continuous_high == (1.0,) * 4
        init, update, *_ = make_host_train(config, env)
        learner, carry = init(jax.random.PRNGKey(0))
        episodes = 0.0
        for _ in range(3):
            learner, carry, metrics = update(learner, carry)
            metrics = jax.device_get(metrics)
            assert all(np.isfinite(value) for value in metrics.values()), metrics
            episodes += float(metrics["episodes"])
        assert episodes >= config.num_envs  # every env ended an episode (24 steps, 3 rollouts of 8)
        assert 0.0 <= float(metrics["success_rate"]) <= 1.0 and np.isfinite(metrics["episode_return"])
        checkpointer = Checkpointer(tmp_path / "ckpt")
        checkpointer.save(3, {"learner": flatten(learner), "carry": flatten(carry)})
        checkpointer.close()

    # resume in a fresh pool, as a new process would: the learner and the key chain come back, the envs restart
    with make_host_env(scenario, config.num_envs, num_workers=2, timeout_s=60.0) as env:
        _, update, resume, template = make_host_train(config, env)
        template = template()
        checkpointer = Checkpointer(tmp_path / "ckpt")
        saved = checkpointer.restore()
        checkpointer.close()
        restored = unflatten(template[0], saved["learner"]), unflatten(template[1], saved["carry"])
        assert int(restored[0].update) == 3
        jax.tree.map(np.testing.assert_array_equal, restored[0].params, jax.device_get(learner.params))
        resumed_carry = resume(restored[1])
        assert np.asarray(resumed_carry.episode_start).all()
        resumed, _, metrics = update(restored[0], resumed_carry)
        assert int(resumed.update) == 4 and np.isfinite(float(metrics["loss_total"]))

    # greedy evaluation on a separate pool seeded apart from training: one finished episode per env
    with make_evaluation_env(short_scenario(12), 2, num_workers=0) as eval_env:
        policy, memory = evaluate.tart_policy(config, eval_env, eval_env.num_envs)
        result = evaluate.evaluate_on_host(
            policy, memory, eval_env, resumed.params, jax.random.PRNGKey(1), num_codes=config.num_codes
        )
        again = evaluate.evaluate_on_host(
            policy, memory, eval_env, resumed.params, jax.random.PRNGKey(1), num_codes=config.num_codes
        )
    assert eval_env.pool.seed == evaluation_seed(0)
    assert result["episodes"] == again["episodes"]  # the same held-out episodes each time: deterministic
    assert len(result["episodes"]) == 2
    assert {"success", "tte", "spe", "end_cause", "length"} <= set(result["episodes"][0])
    assert ((result["episode"]["length"] >= 1) & (result["episode"]["length"] <= 12)).all()
    assert result["option_counts"].sum() == result["episode"]["length"].sum()
    assert result["code_counts"].sum() == result["option_counts"].sum()
    assert isinstance(resumed, ppo.Learner)
