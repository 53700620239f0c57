"""Shared helpers of the maze tests: scripted stepping without auto-reset."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

# Headings that discretize to each cardinal move (+x = col + 1, +y = row - 1).
UP, DOWN, LEFT, RIGHT = (0.0, 1.0), (0.0, -1.0), (-1.0, 0.0), (1.0, 0.0)


@functools.cache
def _jitted(env):
    step = jax.jit(env.step_env)
    transition = jax.jit(env.transition)
    return step, transition


def scripted(env, params, actions, key=0, state=None, background_targets=None):
    """Run (a_d, heading) actions with `step_env` (no auto-reset); return the list of step outputs.

    Each output is (obs, state, reward, terminated, truncated, info) after that action. With
    background_targets (a list of int32[N, 2] per step) the background moves are scripted.
    """
    step, transition = _jitted(env)
    key = jax.random.PRNGKey(key)
    if state is None:
        _, state = env.reset(key, params)
    outputs = []
    for t, (option, heading) in enumerate(actions):
        action = (jnp.int32(option), jnp.asarray(heading, jnp.float32))
        key, sub = jax.random.split(key)
        if background_targets is None:
            out = step(sub, state, action, params)
        else:
            out = transition(sub, state, action, jnp.asarray(background_targets[t], jnp.int32), params)
        outputs.append(out)
        state = out[1]
    return outputs


def positions(outputs):
    return [tuple(int(v) for v in out[1].agent_pos) for out in outputs]
