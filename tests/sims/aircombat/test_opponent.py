"""Hard's learned opponent (issue 14): the numpy actor equals the flax one, a pool flies it without JAX and
repeats itself, the training command writes a loadable policy and manifest, and the shipped file agrees with
its manifest."""

from __future__ import annotations

import dataclasses
import functools
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from aircombat_probe_env import ProbedAirCombatEnv

from envs_jax.spec import MASK, VECTOR, EnvSpec, ObsField
from experiments import aircombat, opponent
from experiments.aircombat.config import preset_config, resolve
from experiments.harness.config_layers import ConfigError
from sims.aircombat import learned_pilot, scenarios
from sims.aircombat.env import AirCombatEnv
from sims.aircombat.learned_pilot import LearnedPilot, NumpyPolicy, check_agreement, load_policy
from sims.aircombat.observation import OBS_DIM
from sims.aircombat.opponents import PilotMix, ScriptedPilot
from sims.aircombat.pool import EnvPool
from tart_jax import tart
from tart_jax.batched_init import batched_draws

SPEC = EnvSpec(
    (ObsField("features", (OBS_DIM,), VECTOR), ObsField("action_mask", (4,), MASK)), 4, 4, (0.0,) * 4, (1.0,) * 4
)  # (the air-combat host env's spec)


def hppo_agent(algo: str = "hppo", hidden: int = 64):
    config = resolve(preset_config("default", algo=algo, train={"hidden": hidden, "state_dim": 48}))
    return tart.Agent(SPEC, config.train)


def random_params(agent, seed: int = 0, scale: float = 0.3):
    obs = {"features": jnp.zeros((1, OBS_DIM)), "action_mask": jnp.ones((1, 4), bool)}

    @jax.jit  # one program: op by op the init and the noise compiled some 70 small ones
    def noisy_init():
        params = batched_draws(agent.init)(jax.random.PRNGKey(seed), obs)
        # non-zero biases and larger weights, so that every term of the forward pass shows in the outputs; one draw
        # for all of them (a draw per leaf compiled a Threefry loop per leaf)
        leaves, tree = jax.tree.flatten(params)
        sizes = [leaf.size for leaf in leaves]
        noise = scale * jax.random.normal(jax.random.PRNGKey(seed + 1), (sum(sizes),))
        pieces = jnp.split(noise, np.cumsum(sizes)[:-1])
        return jax.tree.unflatten(tree, [leaf + n.reshape(leaf.shape) for leaf, n in zip(leaves, pieces, strict=True)])

    return noisy_init()


def random_observations(n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    obs = rng.uniform(-2.0, 2.0, (n, OBS_DIM)).astype(np.float32)
    mask = rng.random((n, 4)) < 0.6
    mask[:, 0] = True  # NoOp is always valid
    return obs, mask


def exported_policy(path, agent=None, params=None):
    agent = agent or hppo_agent()
    params = random_params(agent) if params is None else params
    opponent.write_policy(path, opponent.export_policy(params, SPEC), {"name": "test policy"})
    return path


@pytest.mark.timeout(120)
def test_numpy_policy_equals_the_flax_policy():
    agent = hppo_agent()
    params = random_params(agent)
    policy = NumpyPolicy(opponent.export_policy(params, SPEC))
    obs, mask = random_observations(256)
    logits, mean, log_std = policy.heads(obs, mask)
    flax_obs = {"features": jnp.asarray(obs), "action_mask": jnp.asarray(mask)}

    @jax.jit  # one program: op by op the forward pass compiled some 50 small ones
    def heads(params, flax_obs):
        z = agent.apply(params, flax_obs, method=tart.Agent.encode)
        flax_logits = agent.apply(params, z, method=tart.Agent.discrete_logits)
        return flax_logits, *agent.apply(
            params, z, jnp.zeros(256, jnp.int32), jnp.zeros((256, 0)), method=tart.Agent.continuous_params
        )

    flax_logits, flax_mean, flax_log_std = heads(params, flax_obs)
    np.testing.assert_allclose(logits[mask], np.asarray(flax_logits)[mask], rtol=1e-4, atol=1e-4)
    assert np.all(logits[~mask] == learned_pilot.MASKED_LOGIT)
    np.testing.assert_allclose(mean, flax_mean, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(log_std, np.clip(flax_log_std, -5.0, 2.0), rtol=1e-4, atol=1e-4)
    assert np.ptp(log_std) > 0.1 and np.ptp(mean) > 0.1  # the comparison is not between constants
    # the greedy decision equals tart.act's deterministic one (argmax a_d, the squashed mean a_c in [0, 1]^4)
    acted = jax.jit(tart.act, static_argnums=(0, 7))(
        agent,
        params,
        flax_obs,
        jnp.zeros((256, agent.config.history_len - 1, 48)),
        tart.initial_torso_state(agent.config, 256),
        jnp.ones(256, bool),
        jax.random.PRNGKey(0),
        True,
    )
    greedy = [policy.act(o, m, None) for o, m in zip(obs, mask, strict=True)]
    np.testing.assert_array_equal([g[0] for g in greedy], np.asarray(acted["option"]))
    np.testing.assert_allclose(np.stack([g[1] for g in greedy]), acted["continuous"], rtol=1e-4, atol=1e-5)


def test_numpy_sampling_follows_the_policy_and_never_takes_a_masked_option():
    policy = NumpyPolicy(opponent.export_policy(random_params(hppo_agent(), scale=0.02), SPEC))
    obs, mask = random_observations(1, seed=3)
    mask[0] = [True, True, False, True]
    logits, mean, log_std = policy.heads(obs[0], mask[0])
    p = np.exp(logits - logits.max()) / np.exp(logits - logits.max()).sum()
    rng = np.random.default_rng(0)
    draws = [policy.act(obs[0], mask[0], rng) for _ in range(4000)]
    options = np.array([d[0] for d in draws])
    assert not np.any(options == 2)
    np.testing.assert_allclose(np.bincount(options, minlength=4) / len(options), p, atol=0.03)
    a_c = np.stack([d[1] for d in draws])
    assert a_c.min() >= 0.0 and a_c.max() <= 1.0
    pre_tanh = np.arctanh(np.clip(2 * a_c - 1, -1 + 1e-6, 1 - 1e-6))
    invertible = np.abs(mean) < 3.0  # float32 tanh saturates beyond: a_c = 0 or 1 there, no median to compare
    assert invertible.any()
    np.testing.assert_allclose(
        np.median(pre_tanh, axis=0)[invertible], mean[invertible], atol=0.1 + 0.1 * np.exp(log_std).max()
    )


def test_export_refuses_an_actor_that_is_not_h_ppo():
    tart_agent = hppo_agent("tart")  # pi_c reads [z, one-hot a_d, q]: not the numpy forward pass
    with pytest.raises(ValueError, match="continuous_head"):
        NumpyPolicy(opponent.export_policy(random_params(tart_agent), SPEC))


@pytest.mark.jsbsim
@pytest.mark.timeout(240)
def test_a_pool_flies_the_learned_opponent_without_jax_and_repeats_itself(tmp_path):
    path = exported_policy(tmp_path / "policy.npz")
    scenario = dataclasses.replace(scenarios.HARD, opponent_policy=str(path), max_steps=60)

    def rollout():
        env_fn = functools.partial(ProbedAirCombatEnv, scenario=scenario)
        rng = np.random.default_rng(0)
        obs_seen, episodes = [], []
        with EnvPool(env_fn, 2, num_workers=2, seed=7, timeout_s=60.0) as pool:
            obs, _ = pool.reset(seed=7)
            for _ in range(130):
                a_d = rng.integers(0, 4, 2)
                a_c = rng.uniform(0.35, 0.65, (2, 4)).astype(np.float32)
                obs, _, _, _, info = pool.step(a_d, a_c)
                obs_seen.append(obs.copy())
                episodes += [episode for _, episode in info["episodes"]]
        return np.stack(obs_seen), episodes

    first, episodes = rollout()
    again, _ = rollout()
    np.testing.assert_array_equal(first, again)
    assert len(episodes) >= 4 and not any(episode["jax_imported"] for episode in episodes)
    assert len({episode["pid"] for episode in episodes}) == 2  # both workers flew episodes


@pytest.mark.jsbsim
@pytest.mark.timeout(120)
def test_the_learned_pilot_flies_the_opponent_from_its_own_seat(tmp_path):
    path = exported_policy(tmp_path / "policy.npz")
    env = AirCombatEnv(dataclasses.replace(scenarios.HARD, opponent_policy=str(path)))
    assert isinstance(env._pilot, LearnedPilot) and env.scenario.opponent_name == "policy"
    seen = []
    act = env._pilot.act

    def spy(view):  # what the pilot is given, against the opponent's observation and the ownship's at that time
        seen.append((view.observation, env._observe("opponent"), env._observe("ownship")))
        return act(view)

    env._pilot.act = spy
    env.reset(seed=1)
    for _ in range(5):
        env.step((0, np.full(4, 0.5, np.float32)))
    assert len(seen) == 5
    for given, opponents_seat, ownships_seat in seen:
        np.testing.assert_array_equal(given, opponents_seat)
        assert not np.array_equal(given, ownships_seat)
    scripted = AirCombatEnv("hard-scripted")
    assert isinstance(scripted._pilot, ScriptedPilot) and scripted.scenario.opponent_name == "pursuer"


@pytest.mark.jsbsim
def test_a_mix_draws_its_pilots_per_episode_by_the_seed(tmp_path):
    path = exported_policy(tmp_path / "policy.npz")
    mix = PilotMix([ScriptedPilot(scenarios.PURSUER), LearnedPilot(path)])
    drawn = []
    for seed in range(24):
        mix.reset(np.random.default_rng(seed))
        drawn.append(type(mix.current).__name__)
    assert {"ScriptedPilot", "LearnedPilot"} == set(drawn)
    again = []
    for seed in range(24):
        mix.reset(np.random.default_rng(seed))
        again.append(type(mix.current).__name__)
    assert drawn == again


@pytest.mark.jsbsim
def test_bad_opponents_are_refused_with_the_name(tmp_path):
    with pytest.raises(ValueError, match="unknown opponent 'ace'"):
        dataclasses.replace(scenarios.HARD, opponent_mix=("pursuer", "ace"))
    with pytest.raises(FileNotFoundError, match="missing.npz"):
        AirCombatEnv(dataclasses.replace(scenarios.HARD, opponent_policy=str(tmp_path / "missing.npz")))


@pytest.mark.jsbsim
def test_swapped_seats_start_where_the_other_side_would():
    geometry = scenarios.HARD.geometry
    own, opp = geometry.sample(np.random.default_rng(5))
    swapped = dataclasses.replace(geometry, swap_seats=True).sample(np.random.default_rng(5))
    assert swapped == (opp, own)


def test_a_file_that_disagrees_with_its_manifest_is_refused(tmp_path):
    path = exported_policy(tmp_path / "policy.npz")
    check_agreement(path)
    manifest = json.loads(path.with_suffix(".json").read_text())
    with np.load(path) as data:
        arrays = {name: data[name] for name in data.files}
    arrays["phi/Dense_0/bias"] = arrays["phi/Dense_0/bias"] + 1.0
    np.savez(path, **arrays)
    with pytest.raises(ValueError, match="sha256"):
        load_policy(path)
    opponent.write_policy(path, arrays, {"name": "test policy"})
    manifest = json.loads(path.with_suffix(".json").read_text())
    manifest["observation"] = manifest["observation"][:-1]
    path.with_suffix(".json").write_text(json.dumps(manifest))
    with pytest.raises(ValueError, match="observation"):
        check_agreement(path)


@pytest.mark.jsbsim
def test_the_shipped_opponent_agrees_with_its_manifest():
    path = opponent.SHIPPED
    manifest = check_agreement(path)  # sha256, arrays, observation catalog
    assert scenarios.HARD_LEARNED.opponent_policy == path.name
    assert scenarios.HARD.opponent_policy is None and scenarios.HARD_SCRIPTED.opponent_policy is None
    for key in ("command", "config", "generations", "budget_env_steps", "commit", "strength"):
        assert key in manifest, key
    assert manifest["command"].startswith("python -m experiments.opponent")
    assert manifest["budget_env_steps"] == sum(g["env_steps"] for g in manifest["generations"]) > 0
    table = manifest["strength"]["table"]
    assert set(opponent.OWNSHIPS) <= set(table[f"gen{len(manifest['generations'])}"])
    policy = load_policy(path)
    assert 10_000 < policy.num_parameters < 100_000
    assert isinstance(AirCombatEnv("hard-learned")._pilot, LearnedPilot)


@pytest.mark.e2e
@pytest.mark.jsbsim
@pytest.mark.timeout(600)
def test_the_training_command_at_a_tiny_budget_writes_a_loadable_policy(tmp_path):
    manifest = opponent.main(
        [
            "--preset",
            "tiny",
            "--generations",
            "2",
            "--steps-per-generation",
            "48",
            "--num-envs",
            "2",
            "--test-episodes",
            "2",
            "--replays",
            "1",
            "--out-dir",
            str(tmp_path),
            "--num-workers",
            "0",
        ]
    )
    root = tmp_path / "opponent"
    for name in ("gen1", "gen2", "learned_pursuer"):
        assert check_agreement(root / f"{name}.npz")["observation"]
        load_policy(root / f"{name}.npz")
    gen2 = json.loads((root / "gen2.json").read_text())
    assert gen2["trained_against"] == ["pursuer", "reactive", "gen1.npz"] and gen2["warm_start"] == "gen1"
    assert manifest["budget_env_steps"] == 2 * 48
    assert manifest["commit"] is None or len(manifest["commit"]) == 40
    assert set(manifest["strength"]["table"]) == {"gen1", "gen2", opponent.SCRIPTED_OPPONENT}
    assert len(list((root / "replays").glob("*.acmi"))) == 1
    # the last generation flies Hard in a fresh env through the scenario field
    env = AirCombatEnv(dataclasses.replace(scenarios.HARD, opponent_policy=str(root / "learned_pursuer.npz")))
    env.reset(seed=0)
    assert env.step((0, np.full(4, 0.5, np.float32)))[4]["time_s"] > 0


@pytest.mark.jsbsim
def test_a_generation_scenario_must_keep_the_configs_horizon(tmp_path):
    config = opponent.generation_config(
        opponent.OpponentConfig(preset="tiny", out_dir=str(tmp_path), num_envs=2, num_workers=0), 1
    )
    with pytest.raises(ConfigError, match="max_steps"):
        aircombat.run(config, scenario=opponent.seat_scenario(("pursuer",), 100))
    with pytest.raises(ConfigError, match="scripted"):
        opponent.check(opponent.OpponentConfig(scripted=("ace",)))
