"""State and parameter pytrees of the maze (frozen flax dataclasses, passed into every env call)."""

from __future__ import annotations

import jax
from flax import struct

# Discrete options, a_d (paper Sec. IV-A).
NOOP, PENETRATION, BOOST = 0, 1, 2
NUM_OPTIONS = 3
OPTION_NAMES = ("noop", "penetration", "boost")
# steps in a row a background agent must have blocked the agent for a Penetration to count as resolving a blockage
BLOCKAGE_STEPS = 3


@struct.dataclass
class EnvParams:
    """Everything an episode depends on. Layout tables are precomputed on the host (see `tables.py`).

    L layouts of H x W cells, C = H * W cells, N background agents. Arrays are indexed by layout first,
    so one compiled env serves the train, validation and test sets alike.
    """

    walls: jax.Array  # bool[L, H, W]
    local_base: jax.Array  # float32[L, H + 2r, W + 2r]: channel-0 values (free / wall / outside), padded by r
    distance: jax.Array  # int16[L, C (goal), C (cell)]: BFS steps from cell to goal (walls: 1 + best neighbour)
    next_hop: jax.Array  # int16[L, C (goal), C (cell)]: next cell of the planner's static path
    distance_padded: jax.Array  # int16[L, C, H + 2r + 2, W + 2r + 2]: free-cell distances, padded (Bellman-Ford only)
    relocation_cells: jax.Array  # int16[L, C, N + 1]: nearest free cells of each cell, nearest first
    path_bits: jax.Array  # uint32[L, C (goal), C (cell), ceil((m + 2)^2 / 32)]: static path drawings
    # start-goal sampling in K bands (K = 1 for sampling="distance"; `tables.pair_bands`), a band drawn uniformly
    start_cells: jax.Array  # int16[L, K, C]: cells with a goal in the band, padded with the first one
    start_count: jax.Array  # int32[L, K]
    goal_cells: jax.Array  # int16[L, K, C (start), C]: the band's goals of each start, padded
    goal_count: jax.Array  # int32[L, K, C (start)]
    oracle_time: jax.Array  # int16[L, C (goal), C (start)]: the option oracle's steps (`oracle`), static layout
    component_cells: jax.Array  # int16[L, C]: free cells grouped by connected component
    component_offset: jax.Array  # int32[L, C]: where a cell's component starts in component_cells
    component_size: jax.Array  # int32[L, C]: size of a cell's component (0 on walls)
    free_count: jax.Array  # int32[L]: free cells per layout (denominator of occupancy coverage)
    free_permutations: jax.Array  # int16[L, R, C]: R fixed random orders of each layout's free cells, padded
    fixed_start: jax.Array  # int32[2]: the start of every episode, or (-1, -1) to sample one
    fixed_goal: jax.Array  # int32[2]: the goal of every episode, or (-1, -1) to sample one
    background_starts: jax.Array  # int32[N, 2]: fixed background starts, rows of -1 are sampled
    horizon: int = 100  # T: episode length before truncation
    option_budget: int = 2  # uses of each of Penetration and Boost per episode
    option_duration: int = 2  # steps an activation lasts (the step it is chosen and the next)
    goal_reward: float = 1.0  # sparse reward on reaching the goal
    step_penalty: float = 0.02  # subtracted every step (above the waypoint reward: shorter in time pays)
    waypoint_reward: float = 0.01  # per sub-move onto the planner's next cell (Learn-to-Follow's 0.01)
    collision_penalty: float = 0.01  # per failed sub-move into a wall or the map edge
    blocked_penalty: float = 0.01  # per failed sub-move that only a background agent stopped (Hard)
    penetration_cost: float = 0.02  # per Penetration activation
    boost_cost: float = 0.01  # per Boost activation
    agent_path_cost: float = 3.0  # planner's extra cost of entering a cell a visible background agent holds


@struct.dataclass
class EnvState:
    """One episode's state. Positions are (row, col) int32 pairs."""

    layout: jax.Array  # int32: index into the params' layouts
    agent_pos: jax.Array  # int32[2]
    goal: jax.Array  # int32[2]
    time: jax.Array  # int32: steps taken in this episode
    option_budget: jax.Array  # int32[2]: uses left of [Penetration, Boost]
    option_timer: jax.Array  # int32[2]: active steps left of [Penetration, Boost]; 0 = inactive
    waypoints: jax.Array  # int32[2, 2]: path[1], path[2] of the plan shown in the last observation
    visited: jax.Array  # bool[H, W]: cells the agent has stood on (occupancy coverage)
    collisions: jax.Array  # int32: failed sub-moves this episode
    blocked_moves: jax.Array  # int32: of those, the ones only a background agent stopped (Hard's jams)
    options_used: jax.Array  # int32[2]: activations of [Penetration, Boost] this episode
    invalid_options: jax.Array  # int32: masked option requests (executed as NoOp)
    waypoints_reached: jax.Array  # int32: sub-moves that landed on their waypoint
    episode_return: jax.Array  # float32
    background_pos: jax.Array  # int32[N, 2]
    background_goal: jax.Array  # int32[N, 2]
    background_moved: jax.Array  # bool[N]: moved on the last step (POGEMA's A* stuck rule)
    oracle_time: jax.Array  # int32: the option oracle's steps from this episode's start to its goal
    # option timing (`MazeEnv.transition`): each activation's shortest-path distance to the goal and time when
    # it began, the activations that paid, and Hard's blockages (steps in a row a background agent blocked)
    option_start_distance: jax.Array  # int32[2]
    option_start_time: jax.Array  # int32[2]
    useful_options: jax.Array  # int32[2]: activations of [Penetration, Boost] that beat walking
    blocked_streak: jax.Array  # int32: steps in a row whose first sub-move only a background agent stopped
    blockage_penetration: jax.Array  # bool: the active Penetration began after >= BLOCKAGE_STEPS blocked steps
    blockage_penetrations: jax.Array  # int32: Penetrations begun after a blockage
    resolved_blockages: jax.Array  # int32: of those, the ones that brought the agent closer to the goal
