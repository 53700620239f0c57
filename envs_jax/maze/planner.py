"""The heuristic path decider that supplies waypoints (Learn-to-Follow's planner, paper Sec. IV-A).

One planner serves every difficulty. It works in the agent's (m + 2) x (m + 2) window (the m x m
observation window plus a ring), over a distance-to-goal field:
  * the field starts from the precomputed static BFS distances (exact without background agents);
  * on Hard, entering a cell held by a background agent the agent can see costs `agent_path_cost`
    extra, and `sweeps` rounds of Bellman-Ford relaxation raise the field inside the window from that
    lower bound towards the cost-aware distances. The ring keeps static values, so beyond the window
    the plan follows the static shortest path.
This is Learn-to-Follow's "static cost + cost of observed agents, replanned every step" with two
documented simplifications: the agent cost is what is seen now (not accumulated since the goal was
set), and no static centrality penalty. The path is the greedy descent of that field from the agent,
ties broken in direction order up, down, left, right.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from envs_jax.maze.dynamics import DIRECTIONS

INFINITE_COST = 1.0e6


def plan_path(
    params,
    layout: jax.Array,
    pos: jax.Array,
    goal: jax.Array,
    background_pos: jax.Array,
    radius: int,
    path_length: int,
    sweeps: int,
) -> jax.Array:
    """The planned path from pos: int32[path_length + 1, 2], path[0] = pos, then the next cells.

    The path stops (repeats its last cell) at the goal, where no path exists, and one cell after it
    leaves the window. Waypoints are path[1] (and path[2] for a Boost's second sub-move).

    Args:
      params: EnvParams. layout: int32. pos, goal: int32[2]. background_pos: int32[N, 2].
      radius: r of the observation window; path_length, sweeps: static ints.
    """
    height, width = params.walls.shape[1:]
    size = 2 * radius + 3  # observation window plus one ring
    offsets = jnp.arange(size) - (radius + 1)
    rows, cols = pos[0] + offsets[:, None], pos[1] + offsets[None, :]
    inside = (rows >= 0) & (rows < height) & (cols >= 0) & (cols < width)
    rows_c, cols_c = jnp.clip(rows, 0, height - 1), jnp.clip(cols, 0, width - 1)
    cell = rows_c * width + cols_c
    goal_index = goal[0] * width + goal[1]
    static = params.distance[layout, goal_index][cell].astype(jnp.float32)
    free = inside & ~params.walls[layout][rows_c, cols_c]
    field = jnp.where(free & (static < 10_000), static, INFINITE_COST)

    cost = jnp.ones((size, size), dtype=jnp.float32)
    if background_pos.shape[0] > 0 and sweeps > 0:
        rel = background_pos - pos + radius + 1
        visible = jnp.all(jnp.abs(background_pos - pos) <= radius, axis=-1)
        seen = jnp.zeros((size, size), jnp.float32).at[rel[:, 0], rel[:, 1]].add(
            jnp.where(visible, params.agent_path_cost, 0.0), mode="drop"
        )
        cost = cost + seen
        is_goal = (rows == goal[0]) & (cols == goal[1])
        interior = jnp.zeros((size, size), dtype=bool).at[1:-1, 1:-1].set(True)
        update = interior & free & ~is_goal

        def relax(_, field):
            enter = jnp.where(free, cost + field, INFINITE_COST)
            padded = jnp.pad(enter, 1, constant_values=INFINITE_COST)
            best = jnp.minimum(
                jnp.minimum(padded[:-2, 1:-1], padded[2:, 1:-1]), jnp.minimum(padded[1:-1, :-2], padded[1:-1, 2:])
            )
            return jnp.where(update, jnp.minimum(best, INFINITE_COST), field)

        field = jax.lax.fori_loop(0, sweeps, relax, field)

    enter = jnp.where(free, cost + field, INFINITE_COST)
    enter = jnp.pad(enter, 1, constant_values=INFINITE_COST)  # window index (i, j) -> enter[i + 1, j + 1]
    centre = jnp.array([radius + 1, radius + 1], dtype=jnp.int32)
    goal_window = goal - pos + centre

    def descend(at, _):
        options = enter[at[0] + 1 + DIRECTIONS[:, 0], at[1] + 1 + DIRECTIONS[:, 1]]
        best = jnp.argmin(options)  # first minimum: direction order breaks ties
        in_interior = jnp.all((at >= 1) & (at <= size - 2))
        stop = jnp.all(at == goal_window) | (options[best] >= INFINITE_COST) | ~in_interior
        nxt = jnp.where(stop, at, at + DIRECTIONS[best])
        return nxt, nxt

    _, steps = jax.lax.scan(descend, centre, None, length=path_length)
    window_path = jnp.concatenate([centre[None], steps], axis=0)
    return window_path - centre + pos
