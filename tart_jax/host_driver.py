"""Driver 2: the PPO trainer (TART, its ablations, H-PPO) stepped from the host, for envs that are not JAX.

`make_host_train(config, host_env)` returns `init(key) -> (Learner, RolloutCarry)` and
`update(learner, carry) -> (learner, carry, metrics)`. One update is a Python loop of `rollout_steps` steps:
the jitted `decide` (tart.act on the whole batch), the host env's step on numpy actions, the jitted `record`
(the Transition and the context update), and then the same jitted `learn` as driver 1 (ppo.make_parts: GAE per
head, the fused Eq. (10) epochs, the carry update). Both drivers call the same three functions, so on the same
env and seed they compute the same update (tests/test_host_driver.py).

The host env contract (`envs_jax.host.JaxEnvOnHost` keeps it for a JAX env; the air-combat pool's adapter is the
next step): `spec` (an EnvSpec), `num_envs`, `reset(key) -> obs` and `step(key, (a_d, a_c)) -> (obs, reward,
terminated, truncated, info)`, numpy with the batch axis first, auto-reset, info["final_obs"] the finished
episodes' last observations, per-env metrics ("success", "episode_return") where the env reports them, and
optionally info["restarted"] (bool (B,)): an env whose worker was restarted is cut there as a truncation, which
also resets its context. The key is the one driver 1 would split for that step; an env with its own seeding may
ignore it.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from tart_jax import ppo
from tart_jax.config import TrainConfig

INFO_ARRAYS = ("success", "episode_return")  # the per-env metrics `record` reads, besides final_obs


def make_host_train(config: TrainConfig, host_env):
    """(init, update) of the host driver on `host_env` (module docstring); validates the config first."""
    if host_env.num_envs != config.num_envs:
        raise ValueError(f"the host env has {host_env.num_envs} envs, config.num_envs is {config.num_envs}")
    parts = ppo.make_parts(config, host_env, None)
    decide, record, learn = jax.jit(parts.decide), jax.jit(parts.record), jax.jit(parts.learn)
    init_from_obs = jax.jit(parts.init_from_obs)
    stack = jax.jit(lambda transitions: jax.tree.map(lambda *xs: jnp.stack(xs), *transitions))

    def init(key: jax.Array) -> tuple[ppo.Learner, ppo.RolloutCarry]:
        init_key, reset_key, key = parts.start(key)
        return init_from_obs(init_key, key, host_env.reset(reset_key))

    def update(learner: ppo.Learner, carry: ppo.RolloutCarry):
        transitions = []
        for _ in range(config.rollout_steps):
            carry, decision, step_key = decide(learner.params, carry)
            action = jax.device_get((decision["option"], decision["continuous"]))
            obs, reward, terminated, truncated, info = host_env.step(step_key, action)
            truncated = np.asarray(truncated) | np.asarray(info.get("restarted", False))
            info = {"final_obs": info["final_obs"], **{name: info[name] for name in INFO_ARRAYS if name in info}}
            carry, transition = record(learner.params, carry, decision, obs, reward, terminated, truncated, info)
            transitions.append(transition)
        return learn(learner, carry, stack(transitions))

    return init, update
