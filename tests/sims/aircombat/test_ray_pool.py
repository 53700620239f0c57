"""The air-combat pool's Ray backend (sims.aircombat.ray_pool): the same episodes as the process pool for the same
seeds, actors that import no JAX, a killed actor restarted with the process pool's seeds and truncation, env errors
named and timeouts bounded; on a local Ray instance of 2 CPUs the module starts itself."""

from __future__ import annotations

import functools
import os
import time

import numpy as np
import pytest
from paths import HELPERS
from pool_toy_env import FAIL, SLEEP, ToyEnv
from test_aircombat_pool import NUM_ENVS, SEED, assert_same_run, pool_rollout, single_rollout

from sims.aircombat.pool import EnvPool, PoolTimeoutError, WorkerError
from sims.aircombat.pools import make_pool

ray = pytest.importorskip("ray")


@pytest.fixture(scope="module", autouse=True)
def local_ray():
    # the actors import the toy env from tests/, as the spawned process workers do
    path = os.pathsep.join(p for p in (str(HELPERS), os.environ.get("PYTHONPATH", "")) if p)
    ray.init(
        num_cpus=2,
        include_dashboard=False,
        object_store_memory=80 * 2**20,
        log_to_driver=False,
        runtime_env={"env_vars": {"PYTHONPATH": path}},
    )
    yield
    ray.shutdown()


def ray_pool(env_fn=ToyEnv, **kw):
    from sims.aircombat.ray_pool import RayEnvPool

    return RayEnvPool(env_fn, NUM_ENVS, num_workers=2, seed=SEED, timeout_s=kw.pop("timeout_s", 30.0), **kw)


@pytest.mark.timeout(180)
def test_ray_actors_give_the_process_pools_episodes_and_import_no_jax():
    with ray_pool() as pool:
        pooled, actions_d, actions_c = pool_rollout(pool, 30)
        pids = pool.worker_pids
    with EnvPool(ToyEnv, NUM_ENVS, num_workers=2, seed=SEED, timeout_s=10.0) as process_pool:
        processes, _, _ = pool_rollout(process_pool, 30)
    assert_same_run(pooled, processes, ("return", "length"))
    assert_same_run(pooled, single_rollout(ToyEnv, SEED, actions_d, actions_c), ("return", "length"))
    assert not any(episode["jax_imported"] for _, _, episode in pooled["episodes"])
    assert {episode["pid"] for _, _, episode in pooled["episodes"]} == set(pids) and os.getpid() not in pids


@pytest.mark.jsbsim
@pytest.mark.timeout(300)
def test_the_air_combat_pool_on_ray_equals_the_process_pool():
    with make_pool("easy", num_envs=2, num_workers=2, seed=SEED, backend="ray", timeout_s=60.0) as pool:
        pooled, _, _ = pool_rollout(pool, 40)
    with make_pool("easy", num_envs=2, num_workers=2, seed=SEED, timeout_s=60.0) as pool:
        processes, _, _ = pool_rollout(pool, 40)
    assert_same_run(pooled, processes, ())
    with pytest.raises(ValueError, match="backend must be 'process' or 'ray'"):
        make_pool("easy", num_envs=2, backend="mpi")


def wait_until_dead(actor, timeout_s: float = 60.0) -> None:
    """ray.kill only asks: on a loaded machine the actor can still answer the next step, so the test would see no
    restart. Wait until a call fails the way a dead actor's does."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            ray.get(actor.ready.remote(), timeout=timeout_s)
        except ray.exceptions.RayActorError:
            return
        time.sleep(0.05)
    pytest.fail(f"the killed actor still answered after {timeout_s} s")


@pytest.mark.timeout(180)
def test_a_killed_actor_is_restarted_with_fresh_seeds_and_its_episodes_cut():
    zeros_d, zeros_c = np.zeros(NUM_ENVS, np.int64), np.zeros((NUM_ENVS, 4), np.float32)
    with ray_pool() as pool:
        pool.reset()
        last_obs = pool.step(zeros_d, zeros_c)[0]
        old_pids = pool.worker_pids
        ray.kill(pool._workers[0].process.actor)  # envs 0 and 1
        wait_until_dead(pool._workers[0].process.actor)
        obs, reward, terminated, truncated, info = pool.step(zeros_d, zeros_c)
        assert info["restarted"] == [0, 1] and pool.worker_pids[1] == old_pids[1] != pool.worker_pids[0]
        for i in (0, 1):  # fresh envs reset with seed + i + num_envs * (restart count), as the process pool's
            np.testing.assert_array_equal(obs[i], ToyEnv().reset(seed=SEED + i + NUM_ENVS)[0])
        np.testing.assert_array_equal(info["final_obs"][:2], last_obs[:2])
        assert truncated[:2].all() and not terminated[:2].any() and (reward[:2] == 0).all()
        obs, _, _, _, info = pool.step(zeros_d, zeros_c)
        assert info["restarted"] == [] and np.isfinite(obs).all()


@pytest.mark.timeout(180)
def test_ray_env_errors_are_named_and_a_stuck_actor_times_out():
    with ray_pool(functools.partial(ToyEnv, fail=True)) as pool:
        pool.reset()
        a_d = np.zeros(NUM_ENVS, np.int64)
        a_d[2] = FAIL
        with pytest.raises(WorkerError, match="env 2 of the pool raised") as error:
            pool.step(a_d, np.zeros((NUM_ENVS, 4), np.float32))
        assert "toy env asked to fail" in str(error.value)
    pool = ray_pool(functools.partial(ToyEnv, sleep_s=60.0), timeout_s=1.0)
    pool.reset()
    a_d = np.zeros(NUM_ENVS, np.int64)
    a_d[3] = SLEEP
    with pytest.raises(PoolTimeoutError, match=r"no answer to 'step' within 1 s from actor 1"):
        pool.step(a_d, np.zeros((NUM_ENVS, 4), np.float32))
    pool.close()
