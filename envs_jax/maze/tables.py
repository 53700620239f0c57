"""Build `EnvParams` from wall arrays: every table the jitted env gathers from, computed once in numpy."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from envs_jax.maze import layouts, oracle
from envs_jax.maze.types import EnvParams

# Channel-0 values of the local observation. Walls and path follow Learn-to-Follow (walls -1, path +1);
# outside the map reads -2 so a policy can tell an impassable edge from a wall Penetration can enter.
FREE_VALUE, WALL_VALUE, OUTSIDE_VALUE, PATH_VALUE = 0.0, -1.0, -2.0, 1.0

NUM_PERMUTATIONS = 64  # random free-cell orders per layout for placing background agents

# The env gathers from all-pairs tables (C = H * W cells: distances, next hops, path drawings, sampling lists,
# oracle times), so their memory grows with C^2: about 34 bytes per (layout, cell, cell) with the default
# observation radius, 1.4 GB for one 80x80 map. Maps whose tables would pass this limit are refused up front with
# the estimate (the `max_table_bytes` option raises it); the default fits a 60x60 map in about 0.5 GB.
MAX_TABLE_BYTES = 1 << 30
# The oracle searches from every start at once (`oracle.oracle_times`); its work grows with C^2 as well. Maps with
# more cells get it for a fixed start only (one search); their sampled episodes report oracle_time -1 ("not
# computed") and cannot use sampling="bands".
ORACLE_MAX_CELLS = 900


def table_bytes(num_layouts: int, height: int, width: int, obs_radius: int, bands: int, window_field: bool) -> int:
    """The bytes of `build_params`' all-pairs tables for these shapes (the estimate checked against the limit)."""
    cells = height * width
    path_words = 0 if window_field else ((2 * obs_radius + 3) ** 2 + 31) // 32
    field = (height + 2 * obs_radius + 2) * (width + 2 * obs_radius + 2) * 2 if window_field else 0
    per_pair = 2 + 2 + 4 * path_words + 2 * bands + 2  # distance, next_hop, path_bits, goal_cells, oracle_time
    return num_layouts * (cells * cells * per_pair + cells * field)


# EnvParams fields built here from the layouts; every other field is a user-settable option.
TABLE_FIELDS = (
    "walls",
    "local_base",
    "distance",
    "next_hop",
    "distance_padded",
    "relocation_cells",
    "path_bits",
    "start_cells",
    "start_count",
    "goal_cells",
    "goal_count",
    "oracle_time",
    "component_cells",
    "component_offset",
    "component_size",
    "free_count",
    "free_permutations",
    "fixed_start",
    "fixed_goal",
    "background_starts",
)


def _padded_lists(masks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For bool[..., C] masks: (int16[..., C] indices of True cells, padded with the first, int32 counts)."""
    counts = masks.sum(-1).astype(np.int32)
    order = np.argsort(~masks, axis=-1, kind="stable").astype(np.int16)
    first = order[..., :1]
    padded = np.where(np.arange(masks.shape[-1]) < counts[..., None], order, first)
    return padded.astype(np.int16), counts


def sampling_tables(bands: np.ndarray) -> dict[str, np.ndarray]:
    """The reset's start-goal tables from bool[L, K (band), C (goal), C (start)] masks of the pairs of each band:
    start_cells [L, K, C] (starts with a goal in the band, padded), start_count [L, K], goal_cells [L, K, C, C]
    (each start's goals in the band, padded) and goal_count [L, K, C]."""
    start_cells, start_count = _padded_lists(bands.any(axis=2))
    goal_cells, goal_count = _padded_lists(np.swapaxes(bands, 2, 3))
    return {"start_cells": start_cells, "start_count": start_count, "goal_cells": goal_cells, "goal_count": goal_count}


def pair_bands(pair_ok: np.ndarray, distance: np.ndarray, oracle_time: np.ndarray, sampling: str, horizon: int):
    """bool[L, K, C (goal), C (start)]: the pairs of each band of a sampler (`layouts.SAMPLINGS`) among the
    allowed pairs bool[L, C, C]. Raises ValueError naming a layout whose band is empty."""
    if sampling == "distance":
        return pair_ok[:, None]
    if sampling != "bands":
        raise ValueError(f"unknown start-goal sampling {sampling!r}; choose one of {list(layouts.SAMPLINGS)}")
    near = pair_ok & (distance <= horizon)
    far = pair_ok & (distance > horizon) & (oracle_time <= horizon)
    for index in range(pair_ok.shape[0]):
        for name, band in (("near", near), ("far", far)):
            if not band[index].any():
                raise ValueError(
                    f"layout {index} has no start/goal pair in the {name!r} band of sampling='bands' (near: shortest "
                    f"path <= horizon {horizon}; far: longer, and the option oracle within it); use sampling='distance'"
                )
    return np.stack([near, far], axis=1)


def _component_tables(walls: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    labels = layouts.components(walls).ravel()
    key = np.where(labels < 0, labels.max() + 1, labels)
    order = np.argsort(key, kind="stable").astype(np.int16)
    sizes = np.bincount(labels[labels >= 0], minlength=max(labels.max() + 1, 1))
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    offset = np.where(labels >= 0, starts[np.maximum(labels, 0)], 0).astype(np.int32)
    size = np.where(labels >= 0, sizes[np.maximum(labels, 0)], 0).astype(np.int32)
    return order, offset, size


def path_window_bits(next_hop: np.ndarray, width: int, radius: int, path_length: int) -> np.ndarray:
    """uint32[C (goal), C (cell), ceil(M^2 / 32)]: the static path's cells around each cell, as bits.

    M = 2r + 3: the observation window plus a ring, so the drawing of a neighbour's path can be
    shifted into the agent's window. Bit i * M + j is set when window cell (i, j) is among the path's
    first path_length + 1 cells (the cell itself, then path_length steps). Precomputed so the
    observation reads the drawing instead of walking the path every step.
    """
    size = 2 * radius + 3
    cells = next_hop.shape[0]
    goal = np.arange(cells)[:, None].repeat(cells, axis=1)
    source = np.arange(cells)[None, :].repeat(cells, axis=0)
    origin_r, origin_c = np.divmod(source, width)
    words = np.zeros((cells, cells, (size * size + 31) // 32), dtype=np.uint32)
    cell = source
    for _ in range(path_length + 1):
        r, c = np.divmod(cell, width)
        wr, wc = r - origin_r + radius + 1, c - origin_c + radius + 1
        inside = (wr >= 0) & (wr < size) & (wc >= 0) & (wc < size)
        goal_index, source_index = np.nonzero(inside)  # one bit per (goal, source): no index repeats
        bit = (wr * size + wc)[inside]
        words[goal_index, source_index, bit // 32] |= np.uint32(1) << (bit % 32).astype(np.uint32)
        cell = next_hop[goal, cell].astype(np.int64)
    return words


def build_params(
    walls: np.ndarray,
    obs_radius: int,
    path_length: int,
    planner_sweeps: int,
    min_start_goal_distance: int,
    num_background_agents: int,
    fixed_start: tuple[int, int] | None = None,
    fixed_goal: tuple[int, int] | None = None,
    background_starts: tuple[tuple[int, int], ...] = (),
    sampling: str = "distance",
    max_table_bytes: int = MAX_TABLE_BYTES,
    **reward_and_options,
) -> EnvParams:
    """Precompute the tables of bool[L, H, W] layouts and validate that episodes can be sampled.

    Raises ValueError when a layout cannot host an episode (too few free cells, no start/goal pair at
    the minimum distance, a fixed goal unreachable from the fixed start).
    """
    walls = np.asarray(walls, dtype=bool)
    if walls.ndim == 2:
        walls = walls[None]
    num_layouts, height, width = walls.shape
    as_cell = lambda cell: None if cell is None else (int(cell[0]), int(cell[1]))  # noqa: E731  (no int8 overflow)
    fixed_start, fixed_goal = as_cell(fixed_start), as_cell(fixed_goal)
    background_starts = tuple(as_cell(cell) for cell in background_starts)
    if (fixed_start is None) != (fixed_goal is None):
        raise ValueError("give both a fixed start and a fixed goal, or neither")
    if len(background_starts) > num_background_agents:
        raise ValueError(f"{len(background_starts)} background starts for {num_background_agents} background agents")
    named = [("start", fixed_start), ("goal", fixed_goal)] + [("background start", c) for c in background_starts]
    for name, cell in named:
        if cell is None:
            continue
        if not (0 <= cell[0] < height and 0 <= cell[1] < width):
            raise ValueError(f"{name} {cell} is outside the {height}x{width} map")
        if walls[:, cell[0], cell[1]].any():
            raise ValueError(f"{name} {cell} is a wall cell")
    cells = height * width
    uses_window_field = num_background_agents > 0 and planner_sweeps > 0
    needed_bytes = table_bytes(
        num_layouts, height, width, obs_radius, 2 if sampling == "bands" else 1, uses_window_field
    )
    if needed_bytes > max_table_bytes:
        raise ValueError(
            f"{num_layouts} layout(s) of {height}x{width} cells need about {needed_bytes / 2**20:.0f} MB of lookup "
            f"tables (all-pairs distances, next hops and path drawings grow with the square of the cell count), "
            f"over the limit of {max_table_bytes / 2**20:.0f} MB; use a smaller map or raise max_table_bytes"
        )
    distance = np.stack([layouts.distance_table(w) for w in walls])
    next_hop = np.stack([layouts.next_hop_table(w, d) for w, d in zip(walls, distance, strict=True)])

    free_count = (~walls).reshape(num_layouts, -1).sum(-1).astype(np.int32)
    needed = 2 + num_background_agents
    for index, count in enumerate(free_count):
        if count < needed:
            raise ValueError(
                f"layout {index} has {count} free cells; it needs at least {needed} "
                f"(start, goal and {num_background_agents} background agents)"
            )
    # distance is goal-major: distance[l, goal, start]; the pair is valid in either direction (BFS is symmetric)
    free = ~walls.reshape(num_layouts, cells)
    pair_ok = (distance >= min_start_goal_distance) & (distance < layouts.UNREACHABLE)
    hosts = free.copy()
    for r, c in background_starts:  # a 'B' cell is taken at reset, so no start or goal there
        hosts[:, r * width + c] = False
    pair_ok &= hosts[:, :, None] & hosts[:, None, :]
    if fixed_start is not None:
        start_index = fixed_start[0] * width + fixed_start[1]
        goal_index = fixed_goal[0] * width + fixed_goal[1]
        for index in range(num_layouts):
            if distance[index, goal_index, start_index] >= layouts.UNREACHABLE:
                raise ValueError(f"goal {tuple(fixed_goal)} is unreachable from start {tuple(fixed_start)}")
        pair_ok = np.zeros_like(pair_ok)
        pair_ok[:, goal_index, start_index] = True
    start_ok = pair_ok.any(axis=1)
    for index in range(num_layouts):
        if not start_ok[index].any():
            raise ValueError(
                f"layout {index} has no start/goal pair at shortest-path distance >= "
                f"{min_start_goal_distance}; lower min_start_goal_distance"
            )
    setting = lambda name: reward_and_options.get(name, EnvParams.__dataclass_fields__[name].default)  # noqa: E731
    budget, duration, horizon = setting("option_budget"), setting("option_duration"), setting("horizon")
    # the oracle searches from the starts an episode can have (every start when they are sampled)
    starts = [np.flatnonzero(start_ok[index]) for index in range(num_layouts)]
    if fixed_start is not None or cells <= ORACLE_MAX_CELLS:
        oracle_time = np.stack(
            [oracle.layout_oracle_times(w, budget, duration, s) for w, s in zip(walls, starts, strict=True)]
        )
    elif sampling == "bands":
        raise ValueError(
            f"sampling='bands' needs the option oracle, computed for maps of at most {ORACLE_MAX_CELLS} cells "
            f"(or a fixed start); this map has {cells}: use sampling='distance'"
        )
    else:
        oracle_time = np.full((num_layouts, cells, cells), -1, np.int16)  # not computed
    if fixed_start is not None and sampling != "distance":
        sampling = "distance"  # one pair: nothing to sample
    sampling_arrays = sampling_tables(pair_bands(pair_ok, distance, oracle_time, sampling, horizon))
    comp = [_component_tables(w) for w in walls]
    # fixed seed: the same params on every machine; 64 orders x any rotation gives varied placements
    rng = np.random.default_rng(20_240_601)
    permutations = np.zeros((num_layouts, NUM_PERMUTATIONS, cells), dtype=np.int16)
    for index in range(num_layouts):
        free_cells = np.flatnonzero(free[index])
        for k in range(NUM_PERMUTATIONS):
            permutations[index, k, : free_cells.size] = rng.permutation(free_cells)

    base = np.where(walls, WALL_VALUE, FREE_VALUE).astype(np.float32)
    r = obs_radius
    local_base = np.pad(base, [(0, 0), (r, r), (r, r)], constant_values=OUTSIDE_VALUE)
    # the padded field is read by the Bellman-Ford planner only (Hard with planner_sweeps > 0)
    if uses_window_field:
        free_distance = np.where(
            walls.reshape(num_layouts, 1, height, width),
            layouts.UNREACHABLE,
            distance.reshape(num_layouts, cells, height, width),
        )
        distance_padded = np.pad(
            free_distance, [(0, 0), (0, 0), (r + 1, r + 1), (r + 1, r + 1)], constant_values=layouts.UNREACHABLE
        ).astype(np.int16)
    else:
        distance_padded = np.zeros((num_layouts, 1, 1, 1), np.int16)
    relocation = np.stack([layouts.relocation_table(w, num_background_agents + 1) for w in walls])
    # Hard's planner reads the drawing from the cell after the agent's, so one step fewer keeps the
    # drawn length at path_length; with the Bellman-Ford planner the table is not read at all
    drawn_steps = path_length - (1 if num_background_agents else 0)
    path_bits = np.stack(
        [np.zeros((1, 1, 1), np.uint32)] * num_layouts
        if uses_window_field
        else [path_window_bits(h, width, r, drawn_steps) for h in next_hop]
    )
    bg_starts = np.full((num_background_agents, 2), -1, dtype=np.int32)
    for i, cell in enumerate(background_starts):
        bg_starts[i] = cell
    as_pos = lambda cell: jnp.asarray(cell if cell is not None else (-1, -1), dtype=jnp.int32)  # noqa: E731
    return EnvParams(
        walls=jnp.asarray(walls),
        local_base=jnp.asarray(local_base),
        distance=jnp.asarray(distance),
        next_hop=jnp.asarray(next_hop),
        distance_padded=jnp.asarray(distance_padded),
        relocation_cells=jnp.asarray(relocation),
        path_bits=jnp.asarray(path_bits),
        **{name: jnp.asarray(array) for name, array in sampling_arrays.items()},
        oracle_time=jnp.asarray(oracle_time),
        component_cells=jnp.asarray(np.stack([c[0] for c in comp])),
        component_offset=jnp.asarray(np.stack([c[1] for c in comp])),
        component_size=jnp.asarray(np.stack([c[2] for c in comp])),
        free_count=jnp.asarray(free_count),
        free_permutations=jnp.asarray(permutations),
        fixed_start=as_pos(fixed_start),
        fixed_goal=as_pos(fixed_goal),
        background_starts=jnp.asarray(bg_starts),
        **reward_and_options,
    )
