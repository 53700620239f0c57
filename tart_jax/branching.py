"""Branch one state several ways and roll each branch out with the trained policy (experiments.modes; Fig. 1).

A `BranchPoint` is everything a rollout continues from: the env state (copied, since the functional env's state
is a pytree), the observation, the policy's memory (the last K - 1 z's and the GRU state) and the episode's
key stream. Every step's keys are `fold_in(stream, t)` with t the step's index in the episode, so a branch that
forces nothing replays the original episode exactly (tests/experiments/test_modes.py), and branches forced
differently draw the same random numbers at the same steps: what differs between them is caused by the
intervention.

Pure-JAX envs only (the functional contract of envs_jax/core.py); `record(env_state)` says what to keep per step.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from tart_jax import evaluate, ppo, tart
from tart_jax.config import TrainConfig


class BranchPoint(NamedTuple):
    """The states to branch from, leading axis (N,) on every leaf."""

    obs: dict  # the observation of env_state
    env_state: Any  # the env's state pytree
    memory: tuple  # (z_past (N, K - 1, Z), torso_state (N, torso_width)): the policy's carry after the last step
    episode_start: jax.Array  # (N,) bool: env_state is its episode's first (the history repeats its z)
    stream: jax.Array  # (N,) keys: step t of the episode uses fold_in(stream, t)
    time: jax.Array  # (N,) int32: steps taken in the episode before env_state
    alive: jax.Array  # (N,) bool: the episode had not ended before `time` (a dead point is not a state to use)


def episode_keys(key: jax.Array, num: int) -> tuple[jax.Array, jax.Array]:
    """(reset keys, step streams), each (num,): one episode's two key sources per env."""
    keys = jax.vmap(jax.random.split)(jax.random.split(key, num))
    return keys[:, 0], keys[:, 1]


def make_policy_step(config: TrainConfig, env, env_params, deterministic: bool):
    """step(params, point-like carry, intervention) -> (carry, outputs) of N envs: one decision and one env step
    (`step_env`, no auto-reset, so an episode's last state stays). Outputs per env: "option" (the a_d taken),
    "continuous" (a_c), "code_index", "done" (terminated | truncated), "reward"."""
    agent = ppo.make_agent(config, env)
    step_env = jax.vmap(env.step_env, (0, 0, 0, None))

    def step(params, point: BranchPoint, intervention: tart.Intervention | None):
        keys = jax.vmap(jax.random.fold_in)(point.stream, point.time)
        split = jax.vmap(jax.random.split)(keys)
        act_keys, env_keys = split[:, 0], split[:, 1]
        z_past, torso_state = point.memory
        decision = act_each(
            agent, params, point.obs, z_past, torso_state, point.episode_start, act_keys, deterministic, intervention
        )
        action = (decision["option"], decision["continuous"])
        obs, env_state, reward, terminated, truncated, _ = step_env(env_keys, point.env_state, action, env_params)
        done = terminated | truncated
        alive = point.alive & ~done
        # a finished episode's frame stays frozen: later steps of its branch are not part of it
        frozen = evaluate.where_rows(point.alive, env_state, point.env_state)
        carry = BranchPoint(
            obs=obs,
            env_state=frozen,
            memory=(decision["z_window"][:, 1:], decision["torso_state"]),
            episode_start=jnp.zeros_like(point.episode_start),
            stream=point.stream,
            time=point.time + 1,
            alive=alive,
        )
        outputs = {
            "option": decision["option"],
            "continuous": decision["continuous"],
            "code_index": decision["code_index"],
            "done": done & point.alive,
            "reward": jnp.where(point.alive, reward, 0.0),
        }
        return carry, outputs

    return step


def act_each(
    agent,
    params,
    obs,
    z_past,
    torso_state,
    episode_start,
    keys,
    deterministic: bool,
    intervention: tart.Intervention | None = None,
) -> dict:
    """`tart.act` of B envs, each with its own key (keys (B,)): an env's draws do not depend on the batch it is
    computed in, so branches that share a key stream draw the same numbers whatever else is batched with them."""

    def one(obs, z_past, torso_state, episode_start, key, forced):
        batch = lambda x: None if x is None else jax.tree.map(lambda leaf: leaf[None], x)  # noqa: E731
        decision = tart.act(
            agent,
            params,
            batch(obs),
            z_past[None],
            torso_state[None],
            episode_start[None],
            key,
            deterministic,
            batch(forced),
        )
        return jax.tree.map(lambda leaf: leaf[0], decision)

    return jax.vmap(one)(obs, z_past, torso_state, episode_start, keys, intervention)


def no_intervention(num: int) -> tart.Intervention:
    """An `Intervention` of `num` envs that forces nothing."""
    none = jnp.full((num,), -1, jnp.int32)
    return tart.Intervention(option=none, code=none)


def make_collect(config: TrainConfig, env, env_params, num_envs: int, max_time: int, deterministic: bool = True):
    """collect(params, reset_keys (N,), streams (N,), branch_times (N,) int32) -> BranchPoint.

    Plays each env's episode (reset with its key) with the policy until step `branch_times[i]` and keeps the state
    there, with the policy's memory and the key stream, so that `make_rollout` continues it exactly. A point whose
    episode ended before its branch time has alive=False. max_time (static) >= every branch time.
    """
    step = make_policy_step(config, env, env_params, deterministic)
    reset = jax.vmap(env.reset, (0, None))

    def collect(params, reset_keys, streams, branch_times):
        obs, env_state = reset(reset_keys, env_params)
        z_past, torso_state = evaluate.tart_memory(config, num_envs)
        start = BranchPoint(
            obs,
            env_state,
            (z_past, torso_state),
            jnp.ones(num_envs, bool),
            streams,
            jnp.zeros(num_envs, jnp.int32),
            jnp.ones(num_envs, bool),
        )

        def body(point, _):
            advanced, _ = step(params, point, None)
            keep = point.time < branch_times  # envs past their branch time stay where they are
            return evaluate.where_rows(keep, advanced, point), None

        point, _ = jax.lax.scan(body, start, None, length=max_time)
        return point

    return collect


def make_rollout(config: TrainConfig, env, env_params, num_steps: int, record: Callable, deterministic: bool = True):
    """rollout(params, point (B,), intervention (B,), option_steps, code_steps) -> dict of (T, B, ...) arrays.

    Continues every point for `num_steps` steps with the policy, forcing the intervention's option at the first
    `option_steps` steps and its code at the first `code_steps` (static ints), then letting the policy choose.
    Returns "frames": record(env_state) before the first step and after each, stacked (T + 1, B, ...), the
    per-step outputs of `make_policy_step` (T, B, ...) and "alive" (T + 1, B) (frames after an episode's end
    repeat its last state).
    """
    step = make_policy_step(config, env, env_params, deterministic)

    def rollout(params, point: BranchPoint, intervention: tart.Intervention, option_steps: int, code_steps: int):
        def body(point, index):
            forced = tart.Intervention(
                option=jnp.where(index < option_steps, intervention.option, -1),
                code=jnp.where(index < code_steps, intervention.code, -1),
            )
            point, outputs = step(params, point, forced)
            return point, (record(point.env_state), point.alive, outputs)

        _, (frames, alive, outputs) = jax.lax.scan(body, point, jnp.arange(num_steps))
        first = jax.tree.map(lambda x: x[None], record(point.env_state))
        frames = jax.tree.map(lambda x0, xs: jnp.concatenate([x0, xs]), first, frames)
        return {"frames": frames, "alive": jnp.concatenate([point.alive[None], alive]), **outputs}

    return rollout


def repeat_points(point: BranchPoint, times: int) -> BranchPoint:
    """Each of the N points `times` times in a row, (N * times, ...): row n * times + j is point n's branch j."""
    return jax.tree.map(lambda leaf: jnp.repeat(leaf, times, axis=0), point)
