"""A functional JAX env presented as a batched host env: numpy in, numpy out (the contract of tart_jax.host_driver,
the one the JSBSim pool keeps).

`JaxEnvOnHost(env, params, num_envs)` steps `num_envs` copies of `env` with one jitted vmapped call per step and
hands every array back as numpy, with the same auto-reset and info["final_obs"] contract as `envs_jax.core`. The
keys it gets, one per env, are the ones the on-device driver would give each env at the same step, so a learner
driven through it sees the same episodes as one that scans the env on device (tests/tart/test_host_driver.py).
"""

from __future__ import annotations

import jax
import numpy as np

from envs_jax.spec import EnvSpec, spec_of


class JaxEnvOnHost:
    """`num_envs` copies of a functional JAX env behind a numpy, host-side batch API (module docstring)."""

    def __init__(self, env, params, num_envs: int):
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.spec: EnvSpec = spec_of(env)
        self.num_envs = num_envs
        self._params = params
        self._state = None
        self._reset = jax.jit(jax.vmap(env.reset, (0, None)))
        self._step = jax.jit(jax.vmap(env.step, (0, 0, 0, None)))

    def reset(self, keys: jax.Array) -> dict:
        """Start every env's first episode, env i from keys[i] ((B, 2) PRNG keys); obs as numpy (B, ...)."""
        obs, self._state = self._reset(self._check(keys), self._params)
        return jax.device_get(obs)

    def _check(self, keys: jax.Array) -> jax.Array:
        if len(keys) != self.num_envs:
            raise ValueError(f"JaxEnvOnHost needs one key per env ({self.num_envs}), got {len(keys)}")
        return keys

    def step(self, keys: jax.Array, action: tuple[np.ndarray, np.ndarray]):
        """(obs, reward, terminated, truncated, info), numpy, auto-reset; info holds "final_obs" and the env's
        per-env metrics (B,)."""
        if self._state is None:
            raise RuntimeError("JaxEnvOnHost.step before reset")
        option, continuous = (np.asarray(a) for a in action)
        obs, self._state, reward, terminated, truncated, info = self._step(
            self._check(keys), self._state, (option, continuous), self._params
        )
        return jax.device_get((obs, reward, terminated, truncated, info))
