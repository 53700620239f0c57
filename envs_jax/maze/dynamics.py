"""Pure move rules of the maze: heading discretization, POGEMA's `soft` collisions, wall relocation.

Positions are int32 (row, col); "up" is row - 1. Every function here is jittable and shape-static.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

# up, down, left, right: the order of layouts.DIRECTIONS and of POGEMA's moves 1..4.
DIRECTIONS = jnp.array([[-1, 0], [1, 0], [0, -1], [0, 1]], dtype=jnp.int32)
# POGEMA's five actions: stay, up, down, left, right.
POGEMA_MOVES = jnp.array([[0, 0], [-1, 0], [1, 0], [0, -1], [0, 1]], dtype=jnp.int32)


def heading_to_direction(heading: jax.Array) -> jax.Array:
    """Discretize a heading a_c = (x, y) in [-1, 1]^2 to the nearest cardinal direction.

    +x is right (col + 1), +y is up (row - 1). Tie rule: |x| >= |y| picks the horizontal axis, and
    x >= 0 picks right, so (0, 0) and the diagonals (t, t) map to a horizontal move.

    Args:
      heading: float[..., 2], clipped to [-1, 1] first.
    Returns:
      int32[...] index into DIRECTIONS (0 up, 1 down, 2 left, 3 right).
    """
    heading = jnp.clip(heading, -1.0, 1.0)
    x, y = heading[..., 0], heading[..., 1]
    horizontal = jnp.where(x >= 0, 3, 2)
    vertical = jnp.where(y > 0, 0, 1)
    return jnp.where(jnp.abs(x) >= jnp.abs(y), horizontal, vertical).astype(jnp.int32)


def cell_to_pos(cell: jax.Array, width: int) -> jax.Array:
    """int32[..., 2] (row, col) of flat cell indices int[...] (row-major)."""
    cell = jnp.asarray(cell, jnp.int32)
    return jnp.stack([cell // width, cell % width], axis=-1)


def pos_to_cell(pos: jax.Array, width: int) -> jax.Array:
    """Flat row-major cell indices int32[...] of int32[..., 2] positions."""
    return pos[..., 0] * width + pos[..., 1]


def inside_map(pos: jax.Array, height: int, width: int) -> jax.Array:
    """bool[...] for int32[..., 2] positions."""
    return (pos[..., 0] >= 0) & (pos[..., 0] < height) & (pos[..., 1] >= 0) & (pos[..., 1] < width)


def resolve_soft(pos: jax.Array, target: jax.Array, passable: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Simultaneous moves of A agents under POGEMA 1.4.0's `soft` collision system.

    The closed form of POGEMA's rule (checked against its traces in tests/envs/maze/test_pogema_parity.py):
      1. a move into an impassable cell stays;
      2. two agents swapping cells both stay;
      3. among movers with the same target, the lowest index gets it, the others stay;
      4. repeated until nothing changes: a mover whose target holds a staying agent stays.
    So trains of agents and rotations of three or more move together.

    Args:
      pos: int32[A, 2] current cells, pairwise distinct.
      target: int32[A, 2] requested cells (equal to pos for an agent that stays).
      passable: bool[A] whether each target may be entered ignoring other agents (walls, map edge).
    Returns:
      (int32[A, 2] new cells, bool[A] moved).
    """
    num_agents = pos.shape[0]
    moving = passable & jnp.any(target != pos, axis=-1)
    target = jnp.where(moving[:, None], target, pos)
    same = lambda a, b: jnp.all(a[:, None, :] == b[None, :, :], axis=-1)  # noqa: E731  [i, j]
    target_is_pos = same(target, pos)  # target_i == pos_j
    swap = target_is_pos & target_is_pos.T & moving[:, None] & moving[None, :]
    moving &= ~jnp.any(swap, axis=1)
    lower = jnp.tril(jnp.ones((num_agents, num_agents), dtype=bool), k=-1)  # j < i
    shared = same(target, target) & moving[None, :] & lower
    moving &= ~jnp.any(shared, axis=1)
    not_self = ~jnp.eye(num_agents, dtype=bool)

    def cascade(_, moving):
        into_stayer = target_is_pos & ~moving[None, :] & not_self
        return moving & ~jnp.any(into_stayer, axis=1)

    moving = jax.lax.fori_loop(0, num_agents, cascade, moving)
    return jnp.where(moving[:, None], target, pos), moving


def nearest_free_cell(pos: jax.Array, blocked: jax.Array) -> jax.Array:
    """The unblocked cell nearest to pos in grid steps (Manhattan); ties go to the lowest row, then column.

    Args:
      pos: int32[2].
      blocked: bool[H, W] (walls and cells held by other agents).
    Returns:
      int32[2]; pos itself if every cell is blocked.
    """
    height, width = blocked.shape
    rows, cols = jnp.meshgrid(jnp.arange(height), jnp.arange(width), indexing="ij")
    steps = jnp.abs(rows - pos[0]) + jnp.abs(cols - pos[1])
    score = jnp.where(blocked, jnp.iinfo(jnp.int32).max, steps * (height * width) + rows * width + cols)
    flat = jnp.argmin(score.ravel())
    found = jnp.stack([flat // width, flat % width]).astype(jnp.int32)
    return jnp.where(jnp.all(blocked), pos, found)


def occupancy(positions: jax.Array, height: int, width: int) -> jax.Array:
    """bool[H, W] marking int32[K, 2] positions (out-of-map positions are dropped)."""
    # negative indices would wrap around, so send every out-of-map position past the last row
    rows = jnp.where(inside_map(positions, height, width), positions[:, 0], height)
    grid = jnp.zeros((height, width), dtype=bool)
    return grid.at[rows, positions[:, 1]].set(True, mode="drop")


def check_action(action) -> tuple[jax.Array, jax.Array]:
    """(a_d, a_c) as arrays, checked where a jitted step can check: at trace time, on shapes and dtypes. a_d must be
    one integer (a float such as 1.7 was truncated to an option), a_c a float (2,) heading. Values (a_d in range, a
    finite heading) cannot raise inside jit: an out-of-range a_d is clipped and a masked one is a NoOp; to catch a
    NaN heading, step under `jax.experimental.checkify` (docs/maze.md)."""
    try:
        option, heading = action
    except (TypeError, ValueError):
        raise ValueError(f"a maze action must be a pair (a_d, a_c), got {action!r}") from None
    option, heading = jnp.asarray(option), jnp.asarray(heading)
    if option.shape != () or not jnp.issubdtype(option.dtype, jnp.integer):
        raise ValueError(f"the maze's a_d must be one integer option, got {option.dtype}{list(option.shape)}")
    if heading.shape != (2,) or not jnp.issubdtype(heading.dtype, jnp.floating):
        raise ValueError(f"the maze's a_c must be a float (2,) heading, got {heading.dtype}{list(heading.shape)}")
    return option, heading
