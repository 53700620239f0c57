"""experiments.modes and tart_jax.branching: a branch that forces nothing continues the original episode, a forced
code changes only what pi_c (and V_c) read, a forced option obeys the mask, the numbers on hand-made branches, and
the command end to end on a tiny trained run (its pictures, its numbers, the same numbers twice, bad runs refused)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from paths import REPOSITORY

import envs_jax.maze as maze
from experiments import modes
from experiments.harness.config_layers import ConfigError
from experiments.maze.config import preset_config, resolve
from experiments.modes import metrics as modes_metrics
from tart_jax import branching, ppo, tart


@pytest.fixture(scope="module")
def untrained():
    """(train config, env, test params, params) of a freshly initialized tiny TART on Easy's test layouts."""
    train = resolve(preset_config("tiny", layered=False)).train
    env, params = maze.make("easy", split="test")
    init, _ = ppo.make_train(train, env, params)
    return train, env, params, jax.jit(init)(jax.random.PRNGKey(3)).params  # jitted: op by op, 200 programs


@pytest.mark.timeout(300)
def test_a_branch_that_forces_nothing_continues_the_original_episode(untrained):
    """With the sampled policy: every draw of the branch must be the one the original episode made."""
    train, env, params, agent_params = untrained
    num, start, steps = 4, 5, 6
    reset_keys, streams = branching.episode_keys(jax.random.PRNGKey(0), num)
    collect = jax.jit(branching.make_collect(train, env, params, num, start + steps, deterministic=False))
    rollout = jax.jit(
        branching.make_rollout(train, env, params, steps, modes.record, deterministic=False), static_argnums=(3, 4)
    )
    point = collect(agent_params, reset_keys, streams, jnp.full(num, start))
    branch = rollout(agent_params, point, branching.no_intervention(num), 0, 0)
    moved = 0
    for offset in range(steps + 1):
        later = collect(agent_params, reset_keys, streams, jnp.full(num, start + offset))
        np.testing.assert_array_equal(branch["frames"]["agent"][offset], later.env_state.agent_pos)
        np.testing.assert_array_equal(branch["frames"]["options_used"][offset], later.env_state.options_used)
        np.testing.assert_array_equal(branch["alive"][offset], later.alive)
        moved += int(np.any(later.env_state.agent_pos != point.env_state.agent_pos))
    assert moved >= 3  # the episodes went somewhere: the comparison is not of standing agents


ACT = jax.jit(tart.act, static_argnums=(0, 7))


def test_forcing_a_code_changes_only_what_pi_c_and_v_c_receive(untrained):
    train, env, params, agent_params = untrained
    agent = ppo.make_agent(train, env)
    obs, _ = jax.jit(jax.vmap(env.reset, (0, None)))(jax.random.split(jax.random.PRNGKey(1), 5), params)
    z_past, torso = jnp.zeros((5, train.history_len - 1, train.state_dim)), tart.initial_torso_state(train, 5)
    starts, key = jnp.ones(5, bool), jax.random.PRNGKey(2)
    own = ACT(agent, agent_params, obs, z_past, torso, starts, key, True)
    codes = jnp.array([3, 0, 7, 15, -1], jnp.int32)
    forced = ACT(
        agent, agent_params, obs, z_past, torso, starts, key, True, tart.Intervention(jnp.full(5, -1, jnp.int32), codes)
    )
    for name in ("option", "log_prob_d", "z_window", "torso_state", "value_d"):
        np.testing.assert_array_equal(forced[name], own[name], err_msg=name)
    codebook = agent.apply(agent_params, method=tart.Agent.codes)
    expected_code = jnp.where((codes >= 0)[:, None], codebook[jnp.maximum(codes, 0)], own["code"])
    np.testing.assert_array_equal(forced["code"], expected_code)
    np.testing.assert_array_equal(forced["code_index"], jnp.where(codes >= 0, codes, own["code_index"]))

    @jax.jit  # one program: op by op the encoder and pi_c compiled some 150 small ones
    def mean_action(agent_params, obs, option, code):
        z = agent.apply(agent_params, obs, method=tart.Agent.encode)
        pi_c = tart.continuous_policy(agent, agent_params, z, option, code)
        return pi_c.squash(pi_c.mean)

    mean = mean_action(agent_params, obs, own["option"], expected_code)
    np.testing.assert_allclose(forced["continuous"], mean, rtol=1e-6, atol=1e-7)
    np.testing.assert_array_equal(forced["continuous"][4], own["continuous"][4])  # -1 forces nothing


def test_forcing_an_option_obeys_the_mask(untrained):
    train, env, params, agent_params = untrained
    agent = ppo.make_agent(train, env)
    obs, _ = jax.jit(jax.vmap(env.reset, (0, None)))(jax.random.split(jax.random.PRNGKey(1), 3), params)
    obs = {**obs, "action_mask": jnp.array([[True, False, True]] * 3)}  # Penetration spent, Boost left
    z_past, torso = jnp.zeros((3, train.history_len - 1, train.state_dim)), tart.initial_torso_state(train, 3)
    args = (agent, agent_params, obs, z_past, torso, jnp.ones(3, bool), jax.random.PRNGKey(0), True)
    own = ACT(*args)
    forced = ACT(*args, tart.Intervention(jnp.array([1, 2, 0], jnp.int32), jnp.full(3, -1, jnp.int32)))
    np.testing.assert_array_equal(forced["option"], [own["option"][0], 2, 0])


def test_the_numbers_on_hand_made_branches():
    actions = np.array([[[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]])  # (N=1, R=3, D=2)
    chosen = np.array([[True, True, False]])
    # variance over rows 0, 1: dimension 0 var 0.25, dimension 1 var 0 -> sqrt(0.125)
    np.testing.assert_allclose(modes_metrics.spread(actions, chosen), [np.sqrt(0.125)])
    assert np.isnan(modes_metrics.spread(actions, np.array([[True, False, False]]))[0])
    ends = np.array([[[1, 1], [1, 1], [2, 1]]])
    assert modes_metrics.distinct_outcomes(ends, chosen)[0] == 1
    assert modes_metrics.distinct_outcomes(ends, np.ones((1, 3), bool))[0] == 2
    sequences = np.zeros((1, 2, 3, 2))
    sequences[0, 1, :, 0] = [3.0, 4.0, 100.0]
    alive = np.array([[[True, True, False], [True, True, True]]])
    # the third step is past branch 0's end, so only |3| and |4| count
    np.testing.assert_allclose(modes_metrics.pairwise_action_distance(sequences, alive, np.ones((1, 2), bool)), [3.5])


# the subprocesses inherit the session's persistent XLA compilation cache (conftest.py): a rerun compiles nothing
CPU = {"JAX_PLATFORMS": "cpu"}


def python_m(module: str, args: list[str], environment: dict, timeout: float) -> subprocess.CompletedProcess:
    done = subprocess.run(
        [sys.executable, "-m", module, *args],
        cwd=REPOSITORY,
        capture_output=True,
        text=True,
        timeout=timeout,
        env=os.environ | environment,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    return done


@pytest.fixture(scope="module")
def tiny_run(maze_tart_run):
    """The session's trained tiny TART run directory (two seeds, the tiny preset; read only: the commands below
    write into directories of their own)."""
    return maze_tart_run.run_dir


ARGS = ["--states", "8", "--steps", "6", "--samples", "8", "--pictures", "1", "--max-branch-time", "10"]


@pytest.mark.e2e
@pytest.mark.timeout(900)
def test_the_command_writes_its_pictures_and_numbers_and_repeats_them(tiny_run, tmp_path):
    run = shutil.copytree(tiny_run, tmp_path / "tiny-tart")  # the default output goes into the run: a copy of it
    done = python_m("experiments.modes", ["--run", str(run), *ARGS], CPU, timeout=400)
    assert "multimodality_index" in done.stdout
    out = run / "modes"
    summary = json.loads((out / "modes.json").read_text())
    assert summary["algo"] == "tart" and summary["seeds"] == 2 and len(summary["per_seed"]) == 2
    for name in ("multimodality_index", "outcome_share_codes", "causal_gap_options", "outcome_share_floor"):
        assert np.isfinite(summary["mean"][name]), name
    for name in ("outcome_share_codes", "outcome_share_options", "outcome_share_floor"):
        assert 0.0 <= summary["mean"][name] <= 1.0
    assert summary["mean"]["states"] > 0 and 1 <= summary["mean"]["codes_used"] <= 16
    assert {Path(p).name for p in summary["pictures"]} == {"branches_codes_0.png", "branches_options_0.png"}
    assert all((out / Path(p).name).stat().st_size > 10_000 for p in summary["pictures"])
    arrays = np.load(out / "modes.npz")
    assert arrays["seed0_code_path"].shape == (8, 16, 7, 2)  # states, codes, steps + 1, (row, col)
    # the same run and settings again (from the cache: nothing compiles): the same numbers
    python_m("experiments.modes", ["--run", str(run), *ARGS, "--out-dir", str(tmp_path / "again")], CPU, timeout=400)
    again = json.loads((tmp_path / "again" / "tiny-tart" / "modes.json").read_text())
    assert again["per_seed"] == summary["per_seed"]


@pytest.mark.e2e
def test_runs_it_cannot_branch_are_refused_naming_the_problem(tmp_path, tiny_run):
    with pytest.raises(ConfigError, match="does not exist"):
        modes.read_saved(tmp_path)
    (tmp_path / "config.json").write_text(json.dumps({"algo": "pdqn"}))
    with pytest.raises(ConfigError, match="PPO-family"):
        modes.read_saved(tmp_path)
    saved = json.loads((tiny_run / "config.json").read_text())
    (tmp_path / "config.json").write_text(json.dumps(saved))
    with pytest.raises(ConfigError, match="holds no checkpoint"):
        modes.read_saved(tmp_path)
    with pytest.raises(ConfigError, match="code_steps"):
        modes.check(modes.ModesConfig(run=(tmp_path,), steps=2, code_steps=3))
    with pytest.raises(ConfigError, match="code_steps"):  # against the domain's default steps
        modes.for_domain(modes.ModesConfig(run=(tmp_path,), code_steps=17), "maze")
