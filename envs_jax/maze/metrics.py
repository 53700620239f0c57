"""The maze's per-episode metrics (docs/experiments.md's glossary), read from the state on the step where an
episode ends."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from envs_jax.maze.types import EnvParams, EnvState


def episode_metrics(state: EnvState, terminated: jax.Array, params: EnvParams) -> dict[str, jax.Array]:
    """Per-episode metrics, valid on the step where the episode ends (terminated | truncated)."""
    free = ~params.walls[state.layout]
    return {
        "success": terminated,
        "time_to_goal": jnp.where(terminated, state.time, params.horizon),  # TTG, = horizon on failure
        # the option oracle's time of the episode's start and goal (static layout: a lower bound on Hard)
        "oracle_time": state.oracle_time,
        # TTG / oracle time of a successful episode (>= 1 on static layouts), 0 for a failed one; summaries
        # average it over the successful episodes only (`tart_jax.evaluate.summarize`)
        # (NaN where the oracle was not computed: maps over tables.ORACLE_MAX_CELLS with sampled starts)
        "optimality_ratio": jnp.where(
            state.oracle_time < 0,
            jnp.nan,
            jnp.where(terminated, state.time / jnp.maximum(state.oracle_time, 1), 0.0),
        ),
        "coverage": jnp.sum(state.visited & free) / params.free_count[state.layout],
        "penetrations_used": state.options_used[0],
        "boosts_used": state.options_used[1],
        "useful_penetrations": state.useful_options[0],
        "useful_boosts": state.useful_options[1],
        "blockage_penetrations": state.blockage_penetrations,
        "resolved_blockages": state.resolved_blockages,
        "collisions": state.collisions,
        "blocked_moves": state.blocked_moves,  # the collisions that only a background agent caused
        "invalid_options": state.invalid_options,
        "waypoints_reached": state.waypoints_reached,
        "episode_return": state.episode_return,
        "episode_length": state.time,
        "layout": state.layout,
    }
