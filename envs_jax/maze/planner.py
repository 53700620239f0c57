"""The heuristic path decider that supplies waypoints (Learn-to-Follow's planner, paper Sec. IV-A).

Replanned at every observation; ties always go to the first direction of up, down, left, right.
  * No background agents (Easy, Medium): the static shortest path, read off the precomputed next-hop
    table (exact BFS).
  * Background agents (Hard): entering a cell held by a background agent the agent can see costs
    `agent_path_cost` extra, as Learn-to-Follow adds the count of observed agents to a cell's cost.
    Two planners, chosen by the env's `planner_sweeps`:
      - 0 (default), "one-step deviation": for each free neighbour n, the candidate path is n followed
        by n's static shortest path; its cost is its length plus `agent_path_cost` per visible agent on
        it. The cheapest candidate is the plan. Replanning every step lets the agent take a detour when
        it reaches the branching cell. Exact among paths that leave the static route at most at the
        first step; 4 gather chains, cheap enough for thousands of envs. On a grid any other route
        from a neighbour is at least 2 steps longer (parity), so in effect it prefers, among the
        shortest routes, one without visible agents, and otherwise goes through them.
      - k > 0, "window Bellman-Ford": the distance-to-goal field of the (2r + 3)^2 window starts from
        the static BFS distances (a lower bound) and k relaxation sweeps raise it towards the
        cost-aware distances; the plan is the greedy descent of the field. Closer to Learn-to-Follow's
        A*, about 10x slower at k = 2r + 2.
    Documented simplifications against Learn-to-Follow: the agent cost is what is seen now (not
    accumulated since the goal was set), and there is no static centrality penalty.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from envs_jax.maze.dynamics import DIRECTIONS, cell_to_pos, pos_to_cell
from envs_jax.maze.layouts import UNREACHABLE

INFINITE_COST = 1.0e6


def _bits_to_mask(words: jax.Array, size: int) -> jax.Array:
    """uint32[..., K] words of a drawing -> bool[..., size, size] (bit i * size + j is cell (i, j))."""
    bits = (words[..., :, None] >> jnp.arange(32, dtype=jnp.uint32)) & 1
    bits = bits.reshape(*words.shape[:-1], -1)[..., : size * size]
    return bits.reshape(*words.shape[:-1], size, size).astype(bool)


def static_plan(params, layout, pos, goal, radius: int) -> tuple[jax.Array, jax.Array]:
    """The static shortest path: (int32[2, 2] waypoints path[1], path[2]; bool[m, m] drawing).

    The drawing marks every cell of the path's first `path_length` steps that lies in the window,
    read from the precomputed bits (`tables.path_window_bits`).
    """
    width = params.walls.shape[2]
    goal_cell, cell = pos_to_cell(goal, width), pos_to_cell(pos, width)
    first = params.next_hop[layout, goal_cell, cell].astype(jnp.int32)
    second = params.next_hop[layout, goal_cell, first].astype(jnp.int32)
    drawing = _bits_to_mask(params.path_bits[layout, goal_cell, cell], 2 * radius + 3)[1:-1, 1:-1]
    return cell_to_pos(jnp.stack([first, second]), width), drawing


def deviation_plan(params, layout, pos, goal, background_pos, radius: int) -> tuple[jax.Array, jax.Array]:
    """The one-step-deviation plan (module docstring): (int32[2, 2] waypoints, bool[m, m] drawing).

    Each first move n is scored by 1 + its static distance + `agent_path_cost` per visible background
    agent on n's static path (its precomputed drawing around n). The drawing is the agent's cell plus
    the chosen n's drawing shifted into the agent's window; without visible agents it is exactly the
    static plan's.
    """
    height, width = params.walls.shape[1:]
    m = 2 * radius + 1
    goal_cell = pos_to_cell(goal, width)
    first = pos[None, :] + DIRECTIONS  # (4, 2), one candidate per first move
    inside = (first[:, 0] >= 0) & (first[:, 0] < height) & (first[:, 1] >= 0) & (first[:, 1] < width)
    first = jnp.clip(first, 0, jnp.array([height - 1, width - 1]))
    cells = pos_to_cell(first, width)
    drawings = _bits_to_mask(params.path_bits[layout, goal_cell, cells], m + 2)  # (4, m + 2, m + 2) around n
    visible = jnp.all(jnp.abs(background_pos - pos) <= radius, axis=-1)
    rel = background_pos[None, :, :] - first[:, None, :] + radius + 1  # (4, N, 2) in each candidate's window
    rel = jnp.clip(rel, 0, m + 1)  # visible agents are at most r + 1 from n: never clipped
    agents_on = drawings[jnp.arange(4)[:, None], rel[..., 0], rel[..., 1]] & visible[None, :]  # (4, N)
    length = 1 + params.distance[layout, goal_cell, cells].astype(jnp.float32)
    enterable = inside & ~params.walls[layout, first[:, 0], first[:, 1]] & (length < UNREACHABLE)
    score = jnp.where(enterable, length + params.agent_path_cost * jnp.sum(agents_on, axis=1), INFINITE_COST)
    best = jnp.argmin(score)  # first minimum: direction order breaks ties
    stay = jnp.all(pos == goal) | (score[best] >= INFINITE_COST)
    # the agent's window cell (i, j) is cell (i + 1 - d) of the window around n = pos + d
    shifted = jnp.stack([drawings[best, 1 - dr : 1 - dr + m, 1 - dc : 1 - dc + m] for dr, dc in DIRECTIONS.tolist()])
    centre = jnp.zeros((m, m), bool).at[radius, radius].set(True)
    drawing = jnp.where(stay, centre, shifted[best] | centre)
    second = params.next_hop[layout, goal_cell, cells[best]].astype(jnp.int32)
    waypoints = jnp.stack([first[best], cell_to_pos(second, width)])
    return jnp.where(stay, pos[None, :], waypoints), drawing


def window_field(params, layout, pos, goal, background_pos, radius: int, sweeps: int) -> tuple[jax.Array, jax.Array]:
    """The cost-aware distance-to-goal field of the (2r + 3)^2 window around pos.

    Returns (float32[S, S] field, float32[S, S] cost of entering each cell, INFINITE_COST where it
    cannot be entered), S = 2r + 3, window cell (i, j) = map cell pos + (i, j) - (r + 1).
    """
    size = 2 * radius + 3
    goal_cell = pos_to_cell(goal, params.walls.shape[2])
    # padded tables (by r + 1): the window of map cell pos starts at padded index pos
    static = jax.lax.dynamic_slice(params.distance_padded, (layout, goal_cell, pos[0], pos[1]), (1, 1, size, size))[
        0, 0
    ].astype(jnp.float32)
    free = static < UNREACHABLE
    field = jnp.where(free, static, INFINITE_COST)
    offsets = jnp.arange(size) - (radius + 1)
    rel = background_pos - pos + radius + 1
    visible = jnp.all(jnp.abs(background_pos - pos) <= radius, axis=-1)
    seen = (
        jnp.zeros((size, size), jnp.float32)
        .at[jnp.where(visible, rel[:, 0], size), rel[:, 1]]
        .add(params.agent_path_cost, mode="drop")
    )
    cost = jnp.where(free, 1.0 + seen, INFINITE_COST)
    is_goal = ((pos[0] + offsets)[:, None] == goal[0]) & ((pos[1] + offsets)[None, :] == goal[1])
    update = (free & ~is_goal)[1:-1, 1:-1]

    def relax(_, field):
        enter = cost + field  # (S, S); the ring only feeds the interior, it is never updated
        best = jnp.minimum(
            jnp.minimum(enter[:-2, 1:-1], enter[2:, 1:-1]), jnp.minimum(enter[1:-1, :-2], enter[1:-1, 2:])
        )
        inner = jnp.where(update, jnp.minimum(best, INFINITE_COST), field[1:-1, 1:-1])
        return field.at[1:-1, 1:-1].set(inner)

    field = jax.lax.fori_loop(0, sweeps, relax, field)
    return field, cost


def window_path(field, cost, pos, goal, radius: int, path_length: int) -> jax.Array:
    """int32[path_length + 1, 2]: greedy descent of a window field from pos; it stops at the goal, where
    no neighbour can be entered, and one cell after leaving the observation window."""
    size = 2 * radius + 3
    enter = jnp.pad(jnp.minimum(cost + field, INFINITE_COST), 1, constant_values=INFINITE_COST)
    # every cell's best neighbour at once, so the walk below is one gather a step
    options = jnp.stack(
        [enter[1 + dr : size + 1 + dr, 1 + dc : size + 1 + dc] for dr, dc in DIRECTIONS.tolist()], axis=-1
    )
    best = jnp.argmin(options, axis=-1)  # first minimum: direction order breaks ties
    offsets = jnp.arange(size) - (radius + 1)
    at_goal = ((pos[0] + offsets)[:, None] == goal[0]) & ((pos[1] + offsets)[None, :] == goal[1])
    interior = jnp.zeros((size, size), dtype=bool).at[1:-1, 1:-1].set(True)
    stop = at_goal | (jnp.min(options, axis=-1) >= INFINITE_COST) | ~interior
    step = jnp.where(stop[..., None], 0, DIRECTIONS[best])  # (S, S, 2)
    flat_step = step.reshape(size * size, 2)
    at = jnp.array([radius + 1, radius + 1], dtype=jnp.int32)
    cells = [at]
    for _ in range(path_length):
        at = at + flat_step[at[0] * size + at[1]]
        cells.append(at)
    return jnp.stack(cells) - (radius + 1) + pos


def draw_path(path: jax.Array, pos: jax.Array, radius: int) -> jax.Array:
    """bool[m, m]: the cells of int32[P + 1, 2] path that lie in the window of pos."""
    m = 2 * radius + 1
    rel = path - pos + radius
    inside = jnp.all((rel >= 0) & (rel < m), axis=-1)
    return jnp.zeros((m, m), bool).at[jnp.where(inside, rel[:, 0], m), rel[:, 1]].set(True, mode="drop")


def plan(params, layout, pos, goal, background_pos, radius: int, path_length: int, sweeps: int):
    """The planner of the env's shape: (int32[2, 2] waypoints path[1], path[2]; bool[m, m] drawing).

    Without background agents the static plan; with them `sweeps` = 0 the one-step deviation plan and
    k > 0 the window Bellman-Ford plan (module docstring).
    """
    if background_pos.shape[0] == 0:
        return static_plan(params, layout, pos, goal, radius)
    if sweeps == 0:
        return deviation_plan(params, layout, pos, goal, background_pos, radius)
    field, cost = window_field(params, layout, pos, goal, background_pos, radius, sweeps)
    path = window_path(field, cost, pos, goal, radius, path_length)
    return path[1:3], draw_path(path, pos, radius)
