"""The option oracle: the least number of decision steps from a start to a goal on a static layout.

A breadth-first search over the agent's whole state (cell, uses left of Penetration and Boost, active steps
left of each) with all twelve actions (NoOp / Penetration / Boost x four headings), under the env's exact rules:
budgets and masking, `option_duration`-step activations, Boost's two sub-moves (the second skipped after a
blocked first one or one that reaches the goal), Penetration into wall cells and the relocation to the nearest
free cell when it expires inside one. Background agents are ignored, so on Hard the oracle is a lower bound on
what any policy can reach (agents can only block), and on Easy / Medium it is exact.

The move rules are written here again in numpy, vectorized over every state at once, because the search needs
each state's successors without JAX; `tests/envs/maze/test_maze_oracle.py` checks them against `MazeEnv.transition` on
random states and the whole oracle against an exhaustive search over the env's own steps on hand maps.

The search is goal-free: a transition "hits" a cell when its first sub-move or its final cell is that cell
(the two cells at which the env ends the step on reaching a goal), so one search from a start gives the oracle
time of every goal at once: `scipy.sparse.csgraph` BFS over the state graph plus one sink node per cell.
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import shortest_path  # one search with predecessors, for `oracle_path`

from envs_jax.maze import layouts
from envs_jax.maze.types import BOOST, NOOP, NUM_OPTIONS, PENETRATION

NUM_DIRECTIONS = len(layouts.DIRECTIONS)
NUM_ACTIONS = NUM_OPTIONS * NUM_DIRECTIONS  # action index = option * 4 + direction (up, down, left, right)


@dataclasses.dataclass(frozen=True)
class StateGraph:
    """The static layout's state graph. States are indexed by `state_index`; node S + c is cell c's sink."""

    walls: np.ndarray  # bool[H, W]
    option_budget: int
    option_duration: int
    successor: np.ndarray  # int32[S, 12]: the state after each action (goal-free)
    hits: np.ndarray  # int32[S, 12, 2]: cells a goal there would end the step on (first sub-move, final cell)
    graph: csr_matrix  # [S + C, S + C] edges of `successor` and of `hits` into the sinks

    @property
    def num_states(self) -> int:
        return self.successor.shape[0]

    def state_index(self, cell, penetrations_left, boosts_left, penetration_timer=0, boost_timer=0):
        return _encode(
            cell,
            penetrations_left,
            boosts_left,
            penetration_timer,
            boost_timer,
            self.option_budget,
            self.option_duration,
        )

    def start_state(self, cell):
        """The state an episode starts in at `cell`: every use left, nothing active."""
        return self.state_index(cell, self.option_budget, self.option_budget)


def _encode(cell, penetrations_left, boosts_left, penetration_timer, boost_timer, option_budget, option_duration):
    """The state index of (cell, uses left, active steps left); `_decode` is its inverse over every state."""
    levels, timers = option_budget + 1, max(option_duration, 1)
    return (
        ((np.asarray(cell) * levels + penetrations_left) * levels + boosts_left) * timers + penetration_timer
    ) * timers + boost_timer


def _decode(num_cells: int, option_budget: int, option_duration: int) -> tuple[np.ndarray, ...]:
    levels, timers = option_budget + 1, max(option_duration, 1)
    index = np.arange(num_cells * levels * levels * timers * timers)
    index, boost_timer = np.divmod(index, timers)
    index, pen_timer = np.divmod(index, timers)
    index, boosts = np.divmod(index, levels)
    cell, pens = np.divmod(index, levels)
    return cell, np.stack([pens, boosts], -1), np.stack([pen_timer, boost_timer], -1)


def move_rules(walls, relocation, pos, budget, timer, option, direction, option_duration, goal=None):
    """One env step of a lone agent, vectorized: the numpy twin of `MazeEnv.transition` without agents.

    Args:
      walls: bool[H, W]; relocation: int[C] the nearest free cell of each cell (`layouts.relocation_table`[:, 0]).
      pos int[..., 2], budget / timer int[..., 2] ([Penetration, Boost]), option / direction int[...].
      goal: int[..., 2], or None for the goal-free move (Boost never stops early).
    Returns:
      (first int[..., 2] cell after the first sub-move, final int[..., 2], budget, timer).
    """
    height, width = walls.shape
    available = (timer == 0) & (budget > 0)
    valid = (option == NOOP) | np.take_along_axis(available, np.clip(option - 1, 0, 1)[..., None], -1)[..., 0]
    chosen = np.where(valid, option, NOOP)
    activate = chosen[..., None] == np.array([PENETRATION, BOOST])
    timer = np.where(activate, option_duration, timer)
    penetrating, boosting = timer[..., 0] > 0, timer[..., 1] > 0
    move = layouts.DIRECTIONS[direction]

    def enterable(cell):
        inside = (cell[..., 0] >= 0) & (cell[..., 0] < height) & (cell[..., 1] >= 0) & (cell[..., 1] < width)
        wall = walls[np.clip(cell[..., 0], 0, height - 1), np.clip(cell[..., 1], 0, width - 1)]
        return inside & (~wall | penetrating)

    target = pos + move
    first_ok = enterable(target)
    first = np.where(first_ok[..., None], target, pos)
    attempt = boosting & first_ok
    if goal is not None:
        attempt &= ~np.all(first == goal, axis=-1)
    second_target = first + move
    second_ok = attempt & enterable(second_target)
    second = np.where(second_ok[..., None], second_target, first)
    timer = np.maximum(timer - 1, 0)
    relocate = penetrating & (timer[..., 0] == 0) & walls[second[..., 0], second[..., 1]]
    moved_to = np.stack(np.divmod(relocation[second[..., 0] * width + second[..., 1]], width), -1)
    final = np.where(relocate[..., None], moved_to, second)
    return first, final, budget - activate, timer


def build_graph(walls: np.ndarray, option_budget: int, option_duration: int) -> StateGraph:
    """The state graph of one bool[H, W] layout (every state, every action)."""
    walls = np.asarray(walls, bool)
    height, width = walls.shape
    num_cells = height * width
    relocation = layouts.relocation_table(walls, 1)[:, 0].astype(np.int64)
    cell, budget, timer = _decode(num_cells, option_budget, option_duration)
    num_states = cell.size
    pos = np.stack(np.divmod(cell, width), -1)
    option, direction = np.divmod(np.arange(NUM_ACTIONS), NUM_DIRECTIONS)
    first, final, budget_after, timer_after = move_rules(
        walls, relocation, pos[:, None], budget[:, None], timer[:, None], option[None], direction[None], option_duration
    )
    final_cell = final[..., 0] * width + final[..., 1]
    successor = _encode(
        final_cell,
        budget_after[..., 0],
        budget_after[..., 1],
        timer_after[..., 0],
        timer_after[..., 1],
        option_budget,
        option_duration,
    ).astype(np.int32)
    first_cell = first[..., 0] * width + first[..., 1]
    hits = np.stack([first_cell, final_cell], -1).astype(np.int32)
    free = ~walls.ravel()
    rows = np.repeat(np.arange(num_states), NUM_ACTIONS)
    hit_rows = np.repeat(rows, 2)
    hit_cells = hits.reshape(-1)
    keep = free[hit_cells]  # a goal is a free cell: a wall cell passed under Penetration hits nothing
    sources = np.concatenate([rows, hit_rows[keep]])
    targets = np.concatenate([successor.reshape(-1), num_states + hit_cells[keep]])
    size = num_states + num_cells
    graph = csr_matrix((np.ones(sources.size, np.int8), (sources, targets)), shape=(size, size))
    return StateGraph(walls, option_budget, option_duration, successor, hits, graph)


def oracle_times(graph: StateGraph, starts: np.ndarray | None = None) -> np.ndarray:
    """int16[C (goal), C (start)]: the oracle's decision steps from each start to each goal.

    Goal-major like `layouts.distance_table`; `layouts.UNREACHABLE` where no sequence of actions reaches the goal
    (walls), and 0 on the diagonal. starts: the start cells to search from (default every free cell; other
    columns are UNREACHABLE). The search stops once every goal of a start's own component is found: a goal in
    another component (reachable through a wall by Penetration only) keeps its time if it was found by then and
    is UNREACHABLE otherwise; no episode samples such a pair.

    One breadth-first search per start, all of them at once as bit sets: node n's frontier is a row of
    ceil(starts / 64) uint64 words, bit i set when start i's search reached n at this depth; a depth ORs the
    frontier rows of every edge's source into its target (`np.bitwise_or.reduceat` over the edges sorted by
    target, those out of a node no search is at left out).
    """
    walls = graph.walls
    num_cells, num_states = walls.size, graph.num_states
    free = np.flatnonzero(~walls.ravel())
    starts = free if starts is None else np.asarray(starts, np.int64)
    table = np.full((num_cells, num_cells), layouts.UNREACHABLE, np.int16)
    if starts.size == 0:
        return table
    edges = graph.graph.tocoo()
    order = np.argsort(edges.col, kind="stable")
    sources, targets = edges.row[order], edges.col[order]
    words = (starts.size + 63) // 64
    bit = np.arange(starts.size)
    frontier = np.zeros((num_states + num_cells, words), np.uint64)
    frontier[graph.start_state(starts), bit // 64] = np.uint64(1) << (bit % 64).astype(np.uint64)
    visited = frontier.copy()
    found = np.zeros((num_cells, starts.size), bool)
    labels = layouts.components(walls).ravel()
    needed = (labels[:, None] == labels[starts][None, :]) & (labels[:, None] >= 0)
    needed[starts, np.arange(starts.size)] = False
    depth = 0
    while not found[needed].all():
        depth += 1
        live = np.flatnonzero(frontier.any(axis=1)[sources])  # edges out of a node some search is at
        if live.size == 0 or depth >= layouts.UNREACHABLE:
            break
        live_nodes, first_live = np.unique(targets[live], return_index=True)
        reached = np.bitwise_or.reduceat(frontier[sources[live]], first_live, axis=0)
        new = reached & ~visited[live_nodes]
        visited[live_nodes] |= new
        frontier[:] = 0
        frontier[live_nodes] = new
        sink = live_nodes >= num_states
        sink_cells = live_nodes[sink] - num_states
        new_sinks = np.unpackbits(new[sink].view(np.uint8), axis=1, bitorder="little")[:, : starts.size].astype(bool)
        cells, columns = np.nonzero(new_sinks & ~found[sink_cells])
        table[sink_cells[cells], starts[columns]] = depth
        found[sink_cells] |= new_sinks
    table[starts, starts] = 0
    table[walls.ravel()] = layouts.UNREACHABLE
    return table


@dataclasses.dataclass(frozen=True)
class OraclePath:
    """One optimal episode: the actions (a_d, direction index) and the agent's cell after each step."""

    options: tuple[int, ...]
    directions: tuple[int, ...]
    cells: tuple[tuple[int, int], ...]  # the start, then the final cell of every step (the goal last)

    @property
    def steps(self) -> int:
        return len(self.options)


def oracle_path(graph: StateGraph, start: tuple[int, int], goal: tuple[int, int]) -> OraclePath | None:
    """An optimal action sequence from start to goal (None when the goal cannot be reached).

    Deterministic: the search's predecessor chain fixes the states, and between two consecutive states the
    lowest action index that links them is taken (NoOp before Penetration before Boost, then up, down, left, right).
    """
    width = graph.walls.shape[1]
    start_state = int(graph.start_state(start[0] * width + start[1]))
    goal_cell = goal[0] * width + goal[1]
    steps, predecessors = shortest_path(graph.graph, unweighted=True, indices=start_state, return_predecessors=True)
    sink = graph.num_states + goal_cell
    if not np.isfinite(steps[sink]):
        return None
    chain = [sink]
    while chain[-1] != start_state:
        chain.append(int(predecessors[chain[-1]]))
    states = chain[::-1][:-1]  # the states before each step; the last edge enters the goal's sink
    options, directions, cells = [], [], [(int(start[0]), int(start[1]))]
    for t, state in enumerate(states):
        if t + 1 < len(states):
            action = int(np.flatnonzero(graph.successor[state] == states[t + 1])[0])
            cell = int(graph.successor[state, action] // (graph.num_states // graph.walls.size))
        else:
            action = int(np.flatnonzero(np.any(graph.hits[state] == goal_cell, axis=-1))[0])
            cell = goal_cell
        option, direction = divmod(action, NUM_DIRECTIONS)
        options.append(option)
        directions.append(direction)
        cells.append(divmod(cell, width))
    return OraclePath(tuple(options), tuple(directions), tuple((int(r), int(c)) for r, c in cells))


@functools.lru_cache(maxsize=256)
def _cached_times(walls_bytes: bytes, shape: tuple[int, int], budget: int, duration: int, starts: bytes) -> np.ndarray:
    walls = np.frombuffer(walls_bytes, bool).reshape(shape)
    table = oracle_times(build_graph(walls, budget, duration), np.frombuffer(starts, np.int64))
    table.flags.writeable = False
    return table


def layout_oracle_times(walls: np.ndarray, option_budget: int, option_duration: int, starts=None) -> np.ndarray:
    """`oracle_times` of a bool[H, W] layout, cached per process (the same layout sets are built many times)."""
    walls = np.ascontiguousarray(walls, bool)
    starts = np.flatnonzero(~walls.ravel()) if starts is None else np.asarray(starts, np.int64)
    key = (walls.tobytes(), walls.shape, int(option_budget), int(option_duration), starts.astype(np.int64).tobytes())
    return _cached_times(*key)
