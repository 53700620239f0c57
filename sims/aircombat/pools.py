"""`make_pool`: N air-combat envs as one batch, on the backend asked for (worker processes on this machine,
or Ray actors on a cluster).

The factory sits above both pools so that neither imports the other: `ray_pool.RayEnvPool` builds on
`pool.EnvPool`. Importing it loads neither JSBSim (the env builds its FDMs when created) nor Ray (imported by
`ray_pool` when its pool starts).
"""

from __future__ import annotations

import functools
from typing import Any

from sims.aircombat.env import AirCombatEnv
from sims.aircombat.pool import EnvPool, default_num_workers
from sims.aircombat.ray_pool import RayEnvPool, default_num_actors


def make_pool(
    scenario: Any, num_envs: int, num_workers: int | None = None, seed: int = 0, backend: str = "process", **kw: Any
) -> EnvPool:
    """An `EnvPool` of `AirCombatEnv(scenario=scenario)` ("easy" | "medium" | "hard" | a ScenarioConfig).

    backend "process": worker processes on this machine (num_workers None picks `default_num_workers(num_envs)`);
    "ray": Ray actors on the cluster this process joined (sims.aircombat.ray_pool; num_workers None: one per
    cluster CPU, up to num_envs), same API, restarts and timeouts. kw go to the pool (timeout_s, start_timeout_s).
    Shapes as in `EnvPool`.
    """
    env_fn = functools.partial(AirCombatEnv, scenario=scenario)
    if backend == "ray":
        workers = default_num_actors(num_envs) if num_workers is None else num_workers
        return RayEnvPool(env_fn, num_envs, workers, seed, **kw)
    if backend != "process":
        raise ValueError(f"backend must be 'process' or 'ray', got {backend!r}")
    workers = default_num_workers(num_envs) if num_workers is None else num_workers
    return EnvPool(env_fn, num_envs, workers, seed, **kw)
