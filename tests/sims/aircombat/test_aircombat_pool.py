"""The host env pool: same results as single envs for the same seeds, errors, restarts, timeouts, cleanup."""

from __future__ import annotations

import functools
import os
import signal
import sys
import time
import types
from multiprocessing.shared_memory import SharedMemory

import numpy as np
import pytest
from pool_toy_env import DIE, FAIL, SLEEP, ToyEnv

from sims.aircombat.pool import EnvPool, PoolTimeoutError, WorkerError
from sims.aircombat.pools import make_pool

NUM_ENVS, SEED, NUM_STEPS = 4, 7, 30


def pool_rollout(pool: EnvPool, num_steps: int, seed: int = 0) -> tuple[dict, np.ndarray, np.ndarray]:
    """Step the pool with random mask-respecting actions. -> (outputs stacked over steps, a_d (T, N), a_c (T, N, C))."""
    rng = np.random.default_rng(seed)
    obs, info = pool.reset()
    outputs = {"first_obs": obs, "obs": [], "reward": [], "terminated": [], "truncated": [], "final_obs": []}
    outputs.update(action_mask=[info["action_mask"]], episodes=[])
    actions_d, actions_c = [], []
    for t in range(num_steps):
        a_d = np.array([rng.choice(np.flatnonzero(mask)) for mask in outputs["action_mask"][-1]])
        a_c = rng.uniform(0, 1, (pool.num_envs, pool.action_dim)).astype(np.float32)
        obs, reward, terminated, truncated, info = pool.step(a_d, a_c)
        for name, value in zip(
            ("obs", "reward", "terminated", "truncated"), (obs, reward, terminated, truncated), strict=True
        ):
            outputs[name].append(value)
        outputs["final_obs"].append(info["final_obs"])
        outputs["action_mask"].append(info["action_mask"])
        outputs["episodes"] += [(t, i, episode) for i, episode in info["episodes"]]
        actions_d.append(a_d)
        actions_c.append(a_c)
    return outputs, np.array(actions_d), np.array(actions_c)


def single_rollout(env_fn, seed: int, actions_d: np.ndarray, actions_c: np.ndarray) -> dict:
    """The same run with one env per index reset with seed + i and auto-reset by hand (the pool's contract)."""
    num_steps, num_envs = actions_d.shape
    envs = [env_fn() for _ in range(num_envs)]
    firsts = [env.reset(seed=seed + i) for i, env in enumerate(envs)]
    outputs = {
        "first_obs": np.array([obs for obs, _ in firsts]),
        "action_mask": [[i["action_mask"] for _, i in firsts]],
    }
    outputs.update(obs=[], reward=[], terminated=[], truncated=[], final_obs=[], episodes=[])
    for t in range(num_steps):
        step = {name: [] for name in ("obs", "reward", "terminated", "truncated", "final_obs", "action_mask")}
        for i, env in enumerate(envs):
            obs, reward, terminated, truncated, info = env.step((int(actions_d[t, i]), actions_c[t, i]))
            step["final_obs"].append(obs)
            if terminated or truncated:
                outputs["episodes"].append((t, i, info["episode"]))
                obs, info = env.reset()
            for name, value in zip(
                ("obs", "reward", "terminated", "truncated"), (obs, reward, terminated, truncated), strict=True
            ):
                step[name].append(value)
            step["action_mask"].append(info["action_mask"])
        for name, values in step.items():
            outputs[name].append(values)
    return outputs


def assert_same_run(pooled: dict, single: dict, episode_keys: tuple[str, ...]) -> None:
    np.testing.assert_array_equal(pooled["first_obs"], single["first_obs"])
    for name in ("obs", "final_obs", "terminated", "truncated", "action_mask"):
        np.testing.assert_array_equal(np.array(pooled[name]), np.array(single[name]), err_msg=name)
    # the pool carries rewards as float32, the learner's dtype
    np.testing.assert_array_equal(np.array(pooled["reward"]), np.array(single["reward"], np.float32))
    pick = lambda episodes: [(t, i, [episode[key] for key in episode_keys]) for t, i, episode in episodes]  # noqa: E731
    assert pick(pooled["episodes"]) == pick(single["episodes"])


@pytest.mark.timeout(60)
@pytest.mark.parametrize("num_workers", [0, 2])
def test_pool_matches_single_envs_and_closes_cleanly(num_workers):
    with EnvPool(ToyEnv, NUM_ENVS, num_workers=num_workers, seed=SEED, timeout_s=10.0) as pool:
        pids, shm = pool.worker_pids, pool._shm
        pooled, actions_d, actions_c = pool_rollout(pool, NUM_STEPS)
    assert len(pooled["episodes"]) >= NUM_ENVS  # episodes of 3-8 steps: every env auto-reset at least once
    assert_same_run(pooled, single_rollout(ToyEnv, SEED, actions_d, actions_c), ("return", "length"))
    if num_workers:  # workers never import JAX (in-process envs live in whatever the parent imported)
        assert not any(episode["jax_imported"] for _, _, episode in pooled["episodes"])
    assert {episode["pid"] for _, _, episode in pooled["episodes"]} == set(pids or [os.getpid()])
    for pid in pids:  # close() joined (and so reaped) every worker
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)
    if shm is not None:
        with pytest.raises(FileNotFoundError):
            SharedMemory(name=shm.name)


@pytest.mark.timeout(60)
@pytest.mark.parametrize("num_workers", [0, 2])
def test_env_exception_names_the_env_index(num_workers):
    with EnvPool(functools.partial(ToyEnv, fail=True), NUM_ENVS, num_workers=num_workers, timeout_s=10.0) as pool:
        pool.reset()
        a_d = np.zeros(NUM_ENVS, np.int64)
        a_d[2] = FAIL
        with pytest.raises(WorkerError, match="env 2 of the pool raised") as error:
            pool.step(a_d, np.zeros((NUM_ENVS, 4), np.float32))
        assert error.value.env_index == 2
        assert "Traceback" in str(error.value) and "toy env asked to fail" in str(error.value)
        with pytest.raises(RuntimeError, match="cannot be used"):
            pool.step(np.zeros(NUM_ENVS, np.int64), np.zeros((NUM_ENVS, 4), np.float32))


@pytest.mark.timeout(60)
def test_dead_workers_are_restarted_and_reported():
    env_fn = functools.partial(ToyEnv, die=True)
    zeros_c = np.zeros((NUM_ENVS, 4), np.float32)
    with EnvPool(env_fn, NUM_ENVS, num_workers=2, seed=SEED, timeout_s=10.0) as pool:
        pool.reset()
        pool.step(np.zeros(NUM_ENVS, np.int64), zeros_c)
        # a signal: SIGKILL worker 0 (envs 0, 1) between steps
        last_obs, old_pids = pool.step(np.zeros(NUM_ENVS, np.int64), zeros_c)[0], pool.worker_pids
        os.kill(old_pids[0], signal.SIGKILL)
        obs, reward, terminated, truncated, info = pool.step(np.zeros(NUM_ENVS, np.int64), zeros_c)
        assert info["restarted"] == [0, 1] and pool.worker_pids[1] == old_pids[1] != pool.worker_pids[0]
        for i in (0, 1):  # fresh envs reset with seed + i + num_envs * (restart count)
            np.testing.assert_array_equal(obs[i], ToyEnv().reset(seed=SEED + i + NUM_ENVS)[0])
        np.testing.assert_array_equal(info["final_obs"][:2], last_obs[:2])
        assert truncated[:2].all() and not terminated[:2].any() and (reward[:2] == 0).all()
        last_obs = obs
        # a crash inside a step: os._exit in env 3 (worker 1)
        a_d = np.zeros(NUM_ENVS, np.int64)
        a_d[3] = DIE
        obs, _, _, _, info = pool.step(a_d, zeros_c)
        assert info["restarted"] == [2, 3]
        # env 2 had stepped (and written its row) before env 3 took the worker down: the rows are reset
        np.testing.assert_array_equal(info["final_obs"][2:], last_obs[2:])
        np.testing.assert_array_equal(obs[2], ToyEnv().reset(seed=SEED + 2 + NUM_ENVS)[0])
        obs, _, _, truncated, info = pool.step(np.zeros(NUM_ENVS, np.int64), zeros_c)
        assert info["restarted"] == [] and np.isfinite(obs).all()


@pytest.mark.timeout(60)
def test_step_timeout_raises_and_close_stops_the_stuck_worker():
    env_fn = functools.partial(ToyEnv, sleep_s=60.0)
    pool = EnvPool(env_fn, NUM_ENVS, num_workers=2, timeout_s=0.5)
    pool.reset()
    pids = pool.worker_pids
    a_d = np.zeros(NUM_ENVS, np.int64)
    a_d[3] = SLEEP
    start = time.monotonic()
    with pytest.raises(PoolTimeoutError, match=r"within 0.5 s from worker 1 \(pid \d+, envs 2..3\)"):
        pool.step(a_d, np.zeros((NUM_ENVS, 4), np.float32))
    pool.close()
    assert time.monotonic() - start < 10.0
    for pid in pids:
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)


@pytest.mark.timeout(60)
def test_workers_do_not_run_the_parents_main_script(tmp_path, monkeypatch):
    # spawn would re-run an entry point's top level in each worker, loading JAX there (1.2 s, 120 MB)
    script = tmp_path / "entry_point.py"
    script.write_text("import jax\n")
    main = types.ModuleType("__main__")
    main.__file__, main.__spec__ = str(script), None
    monkeypatch.setitem(sys.modules, "__main__", main)
    with EnvPool(ToyEnv, 2, num_workers=1, timeout_s=10.0) as pool:
        pooled = pool_rollout(pool, 12)[0]
    assert pooled["episodes"] and not any(episode["jax_imported"] for _, _, episode in pooled["episodes"])


def _air_combat_env_or_skip():
    try:
        from sims.aircombat.env import AirCombatEnv
    except ImportError as error:
        pytest.skip(f"sims.aircombat.env does not provide AirCombatEnv yet ({error})")
    return AirCombatEnv


@pytest.mark.jsbsim
@pytest.mark.timeout(120)
@pytest.mark.parametrize("num_workers", [0, 2])
def test_air_combat_pool_matches_single_envs(num_workers):
    air_combat_env = _air_combat_env_or_skip()
    with make_pool("easy", num_envs=2, num_workers=num_workers, seed=SEED, timeout_s=60.0) as pool:
        pooled, actions_d, actions_c = pool_rollout(pool, 40)
    single = single_rollout(functools.partial(air_combat_env, scenario="easy"), SEED, actions_d, actions_c)
    assert_same_run(pooled, single, ())


@pytest.mark.jsbsim
@pytest.mark.timeout(60)
@pytest.mark.parametrize("num_workers", [0, 2])
def test_recorded_envs_return_every_info_in_order(num_workers):
    """EnvPool.record: the picked envs' reset and step infos, as a single env gives them (auto-resets included)."""
    picked, rng = [1, 3], np.random.default_rng(0)
    actions = [
        (rng.integers(0, 2, NUM_ENVS), rng.uniform(0, 1, (NUM_ENVS, 4)).astype(np.float32)) for _ in range(NUM_STEPS)
    ]
    with EnvPool(ToyEnv, NUM_ENVS, num_workers=num_workers, seed=SEED, timeout_s=10.0) as pool:
        with pytest.raises(ValueError, match="record: env indices"):
            pool.record([NUM_ENVS])
        pool.record(picked)
        _, info = pool.reset()
        recorded = list(info["recorded"])
        for a_d, a_c in actions:
            recorded += pool.step(a_d, a_c)[4]["recorded"]
        pool.record([])
        assert "recorded" not in pool.step(*actions[0])[4]
    expected = []
    for index in picked:
        env = ToyEnv()
        infos = [env.reset(seed=SEED + index)[1]]
        for a_d, a_c in actions:
            _, _, terminated, truncated, info = env.step((int(a_d[index]), a_c[index]))
            infos.append(info)
            if terminated or truncated:
                infos.append(env.reset()[1])
        expected.append(infos)
    for index, infos in zip(picked, expected, strict=True):
        got = [info for i, info in recorded if i == index]
        assert len(got) == len(infos) > NUM_STEPS  # at least one auto-reset's info
        for mine, theirs in zip(got, infos, strict=True):
            assert mine.keys() == theirs.keys()
            np.testing.assert_array_equal(mine["action_mask"], theirs["action_mask"])
            same = ("return", "length")  # not the process facts (pid, whether JAX is loaded)
            assert [mine.get("episode", {}).get(k) for k in same] == [theirs.get("episode", {}).get(k) for k in same]
