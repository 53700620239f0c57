"""The functional env contract shared by every pure-JAX env (gymnax 1.0 style, see STYLE.md).

An env object holds only static things (shapes, sizes); state and params are pytrees passed into every
call. `step` splits the key and auto-resets once here, so each env writes `step_env` and `reset_env`.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp


class Environment:
    """Base class: subclasses implement `reset_env(key, params)` and `step_env(key, state, action, params)`."""

    def reset(self, key: jax.Array, params: Any) -> tuple[Any, Any]:
        """Start an episode: (obs, state)."""
        return self.reset_env(key, params)

    def step(
        self, key: jax.Array, state: Any, action: Any, params: Any
    ) -> tuple[Any, Any, jax.Array, jax.Array, jax.Array, dict[str, Any]]:
        """One step with auto-reset: (obs, state, reward, terminated, truncated, info).

        When the episode ends, the returned obs and state are those of a fresh episode and
        info["final_obs"] holds the last observation of the finished one (bootstrap a truncated
        episode from it; only `terminated` zeroes the bootstrap).
        """
        key_step, key_reset = jax.random.split(key)
        obs, state_next, reward, terminated, truncated, info = self.step_env(key_step, state, action, params)
        obs_reset, state_reset = self.reset_env(key_reset, params)
        done = terminated | truncated
        pick = lambda fresh, old: jnp.where(done, fresh, old)  # noqa: E731
        state_out = jax.tree.map(pick, state_reset, state_next)
        obs_out = jax.tree.map(pick, obs_reset, obs)
        # keep both observations materialized: when a caller leaves final_obs unused, XLA:CPU otherwise
        # fuses the observation into the select and runs slower (measured: Hard env steps/s x1.25)
        obs_out, obs = jax.lax.optimization_barrier((obs_out, obs))
        info = {**info, "final_obs": obs}
        return obs_out, state_out, reward, terminated, truncated, info

    def reset_env(self, key: jax.Array, params: Any) -> tuple[Any, Any]:
        raise NotImplementedError

    def step_env(self, key: jax.Array, state: Any, action: Any, params: Any):
        raise NotImplementedError
