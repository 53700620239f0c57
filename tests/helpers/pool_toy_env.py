"""A tiny gymnasium env with the air-combat spaces, for the pool tests (importable by spawned workers)."""

from __future__ import annotations

import os
import sys
import time

import gymnasium
import numpy as np
from gymnasium import spaces

FAIL, SLEEP, DIE = 3, 2, 1  # a_d values that trigger the failure modes enabled in the constructor


class ToyEnv(gymnasium.Env):
    """A 2-d point pushed by a_c and a_d plus noise from the env's RNG; episodes of random length.

    obs (3,) float32: position and time / max_steps. Terminates when |position| > 3, truncates at a
    length drawn from np_random at reset, so seeding decides both the dynamics and the episode ends.
    """

    def __init__(self, fail: bool = False, sleep_s: float = 0.0, die: bool = False):
        self.observation_space = spaces.Box(-np.inf, np.inf, (3,), np.float32)
        self.action_space = spaces.Tuple((spaces.Discrete(4), spaces.Box(0.0, 1.0, (4,), np.float32)))
        self.fail, self.sleep_s, self.die = fail, sleep_s, die

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.position = self.np_random.normal(size=2)
        self.max_steps = int(self.np_random.integers(3, 9))
        self.t, self.episode_return = 0, 0.0
        return self._obs(), {"action_mask": self._mask()}

    def step(self, action):
        a_d, a_c = action
        if self.fail and a_d == FAIL:
            raise ValueError("toy env asked to fail")
        if self.sleep_s and a_d == SLEEP:
            time.sleep(self.sleep_s)
        if self.die and a_d == DIE:
            os._exit(3)
        self.position = self.position + 0.5 * (a_c[:2] - a_c[2:]) + 0.1 * a_d + self.np_random.normal(0, 0.1, 2)
        self.t += 1
        reward = float(-np.sum(self.position**2))
        self.episode_return += reward
        terminated = bool(np.linalg.norm(self.position) > 3.0)
        truncated = not terminated and self.t >= self.max_steps
        info = {"action_mask": self._mask()}
        if terminated or truncated:
            info["episode"] = {
                "return": self.episode_return,
                "length": self.t,
                "pid": os.getpid(),
                "jax_imported": "jax" in sys.modules,
            }
        return self._obs(), reward, terminated, truncated, info

    def _obs(self) -> np.ndarray:
        return np.array([*self.position, self.t / self.max_steps], np.float32)

    def _mask(self) -> np.ndarray:
        return np.array([True, self.t % 2 == 0, self.position[0] > 0, True])
