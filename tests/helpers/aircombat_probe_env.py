"""`AirCombatEnv` that reports, at every episode's end, whether its process has imported JAX and its pid
(importable by spawned pool workers: the learned-opponent pool test)."""

from __future__ import annotations

import os
import sys

from sims.aircombat.env import AirCombatEnv


class ProbedAirCombatEnv(AirCombatEnv):
    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        if "episode" in info:
            info["episode"] |= {"jax_imported": "jax" in sys.modules, "pid": os.getpid()}
        return obs, reward, terminated, truncated, info
