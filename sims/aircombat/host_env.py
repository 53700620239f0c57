"""An `EnvPool` presented as the batched host env `tart_jax.host_driver` trains on, with its `EnvSpec`.

`PoolHostEnv(pool)` turns the pool's flat observation and `info` into the learner's observation dict:

- "features": the flat observation (N, D) float32, one VECTOR field (the encoder is an MLP over it);
- "action_mask": `info["action_mask"]` (N, A) bool, the MASK field, moved from `info` into the observation
  because the learner masks pi_d with the observation's mask;
- a_c's box is the pool's `Box` (the air combat: [0, 1]^4, squashed onto by TanhNormal's affine map);
- per-env episode metrics (N,) from `info["episodes"]` ("success", "episode_return" = the env's "return"),
  valid where the episode ended; the full episode dicts stay in info["episodes"] for evaluation;
- `info["restarted"]` as a bool mask (N,), which the driver turns into a truncation.

The final observation of an ended episode has no mask of its own (the pool keeps only the features): its
"action_mask" is the step's mask. The learner reads final_obs only for the bootstrap values, which do not
look at the mask (tart.bootstrap_values).

Seeding: the learner hands `reset` one PRNG key per env; the pool is reset with one integer derived from them
(`seed_from_keys`), env i with that integer + i. A resumed run's carry holds another key than the run's start,
so a resume starts new episodes rather than replaying the first ones. An evaluation env
(`make_evaluation_env`, `use_keys=False`) ignores the keys and reseeds every reset with its pool's seed, from
`EVALUATION_SEED` up (`evaluation_seed`), which training seeds never reach: every evaluation of a run plays the
same held-out initial conditions.

This module imports no JAX: it runs in the parent, and the pool's workers never import it.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from envs_jax.spec import MASK, VECTOR, EnvSpec, ObsField
from sims.aircombat.pool import EnvPool
from sims.aircombat.pools import make_pool

FEATURES, ACTION_MASK = "features", "action_mask"
EVALUATION_SEED = 2**31  # evaluation pools are seeded from here up; training seeds stay below
_TRAINING_SEEDS = 2**31 - 2**20  # training base seeds lie in [0, this), leaving room for + i per env


def seed_from_keys(keys: np.ndarray) -> int:
    """A base seed in [0, 2**31 - 2**20) from the first of the learner's per-env PRNG keys (raw uint32 data)."""
    words = np.asarray(keys, np.uint32).reshape(len(keys), -1)[0].astype(np.uint64)
    mixed = 0
    for word in words:
        mixed = (mixed * 0x9E3779B1 + int(word)) % (2**61 - 1)
    return int(mixed % _TRAINING_SEEDS)


def evaluation_seed(seed: int) -> int:
    """The base seed of evaluation pool `seed` (0, 1, ...): held out from every training seed."""
    if seed < 0:
        raise ValueError(f"the evaluation seed must be >= 0, got {seed}")
    return EVALUATION_SEED + seed * 2**20


class PoolHostEnv:
    """`pool` (an EnvPool of Tuple(Discrete, Box)-action envs with a flat Box observation) as a host env."""

    def __init__(self, pool: EnvPool, use_keys: bool = True):
        self.pool, self.use_keys = pool, use_keys
        self.recordings: dict[int, list[dict]] = {}
        self.num_envs = pool.num_envs
        box = pool.single_action_space[1]
        num_options = int(pool.single_action_space[0].n)
        observation = (
            ObsField(FEATURES, (pool.obs_dim,), VECTOR),
            ObsField(ACTION_MASK, (num_options,), MASK),
        )
        self.spec = EnvSpec(
            observation, num_options, pool.action_dim, tuple(map(float, box.low)), tuple(map(float, box.high))
        )

    def record(self, indices) -> None:
        """Keep every info of envs `indices` from now on in `recordings` (env index -> [info, ...], the reset's
        first): for replays of evaluation episodes (`EnvPool.record`)."""
        self.pool.record(indices)
        self.recordings: dict[int, list[dict]] = {int(i): [] for i in indices}

    def _keep(self, pool_info: dict) -> None:
        for index, info in pool_info.get("recorded", ()):
            self.recordings[index].append(info)

    def reset(self, keys: np.ndarray | None = None) -> dict:
        """Start every env's episode, env i from `seed_from_keys(keys)` + i, or from the pool's seed + i where the
        env does not use keys (evaluation) or none are given."""
        seed = seed_from_keys(keys) if self.use_keys and keys is not None else self.pool.seed
        obs, info = self.pool.reset(seed=seed)
        self._keep(info)
        return {FEATURES: obs, ACTION_MASK: info["action_mask"]}

    def step(self, keys: Any, action: tuple[np.ndarray, np.ndarray]):
        """(obs, reward, terminated, truncated, info) of one pool step; `keys` are ignored (the envs seed
        themselves). info: "final_obs", "success", "episode_return", "restarted" (N,), "episodes" (list)."""
        del keys
        option, continuous = action
        features, reward, terminated, truncated, pool_info = self.pool.step(
            np.asarray(option, np.int64), np.asarray(continuous, np.float32)
        )
        self._keep(pool_info)
        mask = pool_info["action_mask"]
        success = np.zeros(self.num_envs, np.float32)
        episode_return = np.zeros(self.num_envs, np.float32)
        for index, episode in pool_info["episodes"]:
            success[index] = float(episode.get("success", np.nan))
            episode_return[index] = float(episode.get("return", np.nan))
        restarted = np.zeros(self.num_envs, bool)
        restarted[pool_info["restarted"]] = True
        info = {
            "final_obs": {FEATURES: pool_info["final_obs"], ACTION_MASK: mask},
            "success": success,
            "episode_return": episode_return,
            "restarted": restarted,
            "episodes": pool_info["episodes"],
        }
        return {FEATURES: features, ACTION_MASK: mask}, reward, terminated, truncated, info

    def close(self) -> None:
        self.pool.close()

    def __enter__(self) -> PoolHostEnv:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()


def make_host_env(scenario: Any, num_envs: int, num_workers: int | None = None, seed: int = 0, **kw) -> PoolHostEnv:
    """A `PoolHostEnv` over `make_pool(scenario, num_envs, num_workers, seed, **kw)` (the air combat)."""
    return PoolHostEnv(make_pool(scenario, num_envs, num_workers, seed, **kw))


def make_evaluation_env(
    scenario: Any, num_envs: int, seed: int = 0, num_workers: int | None = None, **kw
) -> PoolHostEnv:
    """A held-out evaluation env: evaluation pool `seed` (`evaluation_seed`), every reset from the same seeds."""
    return PoolHostEnv(make_pool(scenario, num_envs, num_workers, evaluation_seed(seed), **kw), use_keys=False)
