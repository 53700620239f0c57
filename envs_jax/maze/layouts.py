"""Maze layouts: the deterministic generators, ASCII parsing with validation, shortest-path and relocation tables.

Everything here runs once on the host in numpy; the env only gathers from the arrays it produces.

Layout sets (paper Sec. IV-A "Each difficulty includes ten distinct maze layouts"): per difficulty three
disjoint splits of ten layouts, generated from fixed seeds so every machine builds the same maps:
train (seeds from 0), validation (from 10_000, checkpoint selection) and test (from 20_000, reported
numbers). A generated layout that equals one already produced in any split is skipped, so the splits
are disjoint by construction (and a test checks it).
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np

# Unreachable distance. int16 keeps the all-pairs table at 2 bytes an entry (20x20: 320 KB per layout).
UNREACHABLE = np.int16(10_000)

# Direction order used everywhere (matches POGEMA's MOVES without "stay"): up, down, left, right.
# Rows grow downward, so "up" is row - 1 (north up, as on a printed map).
DIRECTIONS = np.array([[-1, 0], [1, 0], [0, -1], [0, 1]], dtype=np.int32)

SPLIT_SEED_OFFSETS = {"train": 0, "val": 10_000, "test": 20_000}
LAYOUTS_PER_SPLIT = 10


@dataclasses.dataclass(frozen=True)
class AsciiMap:
    """A parsed user map. `walls` is bool[H, W]; positions are (row, col)."""

    walls: np.ndarray
    start: tuple[int, int] | None
    goal: tuple[int, int] | None
    background_starts: tuple[tuple[int, int], ...]


def parse_ascii(rows: str | list[str] | tuple[str, ...]) -> AsciiMap:
    """Parse '#' wall, '.' free, 'S' start, 'G' goal, 'B' background agent; raise ValueError on bad input."""
    if isinstance(rows, str):
        rows = [line.strip() for line in rows.strip().splitlines()]
    rows = [str(row) for row in rows]
    if not rows or not rows[0]:
        raise ValueError("map is empty: give at least one non-empty row")
    width = len(rows[0])
    for r, row in enumerate(rows):
        if len(row) != width:
            raise ValueError(f"map rows are ragged: row {r} has {len(row)} characters, row 0 has {width}")
    walls = np.zeros((len(rows), width), dtype=bool)
    marks: dict[str, list[tuple[int, int]]] = {"S": [], "G": [], "B": []}
    for r, row in enumerate(rows):
        for c, ch in enumerate(row):
            if ch == "#":
                walls[r, c] = True
            elif ch in marks:
                marks[ch].append((r, c))
            elif ch != ".":
                raise ValueError(
                    f"unknown map character {ch!r} at row {r}, column {c}; use '#' wall, '.' free, "
                    "'S' start, 'G' goal, 'B' background agent"
                )
    for ch in ("S", "G"):
        if len(marks[ch]) > 1:
            raise ValueError(f"map has {len(marks[ch])} '{ch}' cells at {marks[ch]}; at most one is allowed")
    if bool(marks["S"]) != bool(marks["G"]):
        have, missing = ("S", "G") if marks["S"] else ("G", "S")
        raise ValueError(f"map has '{have}' at {marks[have][0]} but no '{missing}': give both or neither")
    start = marks["S"][0] if marks["S"] else None
    goal = marks["G"][0] if marks["G"] else None
    if start is not None and start == goal:
        raise ValueError(f"start and goal are the same cell {start}")
    return AsciiMap(walls, start, goal, tuple(marks["B"]))


def to_ascii(walls: np.ndarray) -> list[str]:
    """Inverse of `parse_ascii` for wall arrays (used by docs/maze.md and the tests)."""
    return ["".join("#" if w else "." for w in row) for row in np.asarray(walls)]


# ---------------------------------------------------------------------------------------------------
# Shortest paths
# ---------------------------------------------------------------------------------------------------


def _neighbour_min(dist: np.ndarray) -> np.ndarray:
    """Min over the 4 neighbours of dist[..., H, W], with UNREACHABLE beyond the map edge."""
    padded = np.pad(dist, [(0, 0)] * (dist.ndim - 2) + [(1, 1), (1, 1)], constant_values=UNREACHABLE)
    return np.minimum.reduce(
        [padded[..., :-2, 1:-1], padded[..., 2:, 1:-1], padded[..., 1:-1, :-2], padded[..., 1:-1, 2:]]
    )


def _free_cell_distances(walls: np.ndarray) -> np.ndarray:
    """float64[F, F]: 4-connected shortest-path lengths between the F free cells (row-major), inf where none."""
    from scipy.sparse import coo_matrix  # noqa: PLC0415
    from scipy.sparse.csgraph import shortest_path  # noqa: PLC0415  (a BFS in C)

    free = ~walls
    index = np.full(walls.shape, -1)
    index[free] = np.arange(free.sum())
    right = free[:, :-1] & free[:, 1:]
    down = free[:-1, :] & free[1:, :]
    sources = np.concatenate([index[:, :-1][right], index[:-1, :][down]])
    targets = np.concatenate([index[:, 1:][right], index[1:, :][down]])
    count = int(free.sum())
    graph = coo_matrix((np.ones(sources.size), (sources, targets)), shape=(count, count)).tocsr()
    return shortest_path(graph, directed=False, unweighted=True)


def distance_table(walls: np.ndarray) -> np.ndarray:
    """All-pairs BFS distances of one layout: int16[H*W (goal), H*W (cell)].

    Free cells hold the 4-connected shortest-path length to the goal cell (UNREACHABLE where none
    exists). A wall cell holds 1 + the smallest value among its free neighbours, so the planner still
    has a next cell while Penetration has put the agent inside a wall. A wall goal reaches nothing.
    """
    height, width = walls.shape
    n = height * width
    free = ~walls
    between = _free_cell_distances(walls)
    between = np.where(np.isfinite(between), np.minimum(between, UNREACHABLE), UNREACHABLE).astype(np.int16)
    dist = np.full((n, n), UNREACHABLE, dtype=np.int16)
    cells = np.flatnonzero(free.ravel())
    dist[np.ix_(cells, cells)] = between
    dist = dist.reshape(n, height, width)
    into_wall = np.minimum(_neighbour_min(dist) + 1, UNREACHABLE).astype(np.int16)
    dist = np.where(walls, into_wall, dist)
    dist[walls.ravel()] = UNREACHABLE
    return dist.reshape(n, n)


def next_hop_table(walls: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """int16[H*W (goal), H*W (cell)]: the next cell on the planner's path from cell to goal.

    Ties go to the first direction in DIRECTIONS order (up, down, left, right). The goal maps to
    itself, and so does a cell with no path (the planner then has no waypoint to offer).
    """
    height, width = walls.shape
    n = height * width
    rows, cols = np.divmod(np.arange(n), width)
    best = np.arange(n)[None, :].repeat(n, axis=0)
    best_dist = dist.copy()
    for dr, dc in DIRECTIONS:
        nr, nc = rows + dr, cols + dc
        inside = (nr >= 0) & (nr < height) & (nc >= 0) & (nc < width)
        neighbour = np.where(inside, nr * width + nc, 0)
        enterable = inside & ~walls.ravel()[neighbour]
        cand = np.where(enterable[None, :], dist[:, neighbour], UNREACHABLE)
        improve = cand < best_dist  # strictly downhill, so the first direction wins a tie
        best = np.where(improve, neighbour[None, :], best)
        best_dist = np.where(improve, cand, best_dist)
    return best.astype(np.int16)


def relocation_table(walls: np.ndarray, count: int) -> np.ndarray:
    """int16[C, count]: for every cell, the `count` free cells nearest to it in grid steps (Manhattan),
    ties to the lowest row, then column. The env takes the first one no background agent holds, so
    `count` = N + 1 always leaves one."""
    height, width = walls.shape
    rows, cols = np.divmod(np.arange(height * width), width)
    steps = np.abs(rows[:, None] - rows[None, :]) + np.abs(cols[:, None] - cols[None, :])
    order_key = np.where(walls.ravel()[None, :], np.iinfo(np.int64).max, steps * height * width + np.arange(rows.size))
    count = min(count, int((~walls).sum()))
    return np.argsort(order_key, axis=1, kind="stable")[:, :count].astype(np.int16)


def components(walls: np.ndarray) -> np.ndarray:
    """Label the 4-connected free components: int32[H, W], -1 on walls."""
    height, width = walls.shape
    labels = np.full((height, width), -1, dtype=np.int32)
    label = 0
    for r0, c0 in zip(*np.nonzero(~walls), strict=True):
        if labels[r0, c0] >= 0:
            continue
        stack = [(r0, c0)]
        labels[r0, c0] = label
        while stack:
            r, c = stack.pop()
            for dr, dc in DIRECTIONS:
                nr, nc = r + dr, c + dc
                if 0 <= nr < height and 0 <= nc < width and not walls[nr, nc] and labels[nr, nc] < 0:
                    labels[nr, nc] = label
                    stack.append((nr, nc))
        label += 1
    return labels


def keep_largest_component(walls: np.ndarray) -> np.ndarray:
    """Fill every free cell outside the largest component with wall, so every cell reaches every other."""
    labels = components(walls)
    if labels.max() < 0:
        return walls.copy()
    sizes = np.bincount(labels[labels >= 0])
    return walls | (labels != np.argmax(sizes))


# ---------------------------------------------------------------------------------------------------
# Generators (our own; POGEMA ships none). Both are plain numpy and deterministic in their seed.
# ---------------------------------------------------------------------------------------------------


def generate_corridor_maze(size: int, rng: np.random.Generator, braid: float) -> np.ndarray:
    """A recursive-backtracker maze on a size x size grid, braided to add loops.

    Cells sit at even (row, col); walls between them are one cell thick, so a Penetration through one
    wall cell is a real shortcut between parallel corridors. With an even size the last row and column
    have no cell of their own: they become a free corridor along the edge, joined to the cell grid
    wherever a cell touches it (a long straight run where Boost pays). `braid` is the fraction of the
    remaining interior walls between two cells that are knocked out afterwards (loops and choices).
    """
    cells = (size + 1) // 2
    walls = np.ones((size, size), dtype=bool)
    visited = np.zeros((cells, cells), dtype=bool)
    stack = [(int(rng.integers(cells)), int(rng.integers(cells)))]
    visited[stack[0]] = True
    walls[2 * stack[0][0], 2 * stack[0][1]] = False
    while stack:
        r, c = stack[-1]
        options = [
            (r + dr, c + dc)
            for dr, dc in DIRECTIONS
            if 0 <= r + dr < cells and 0 <= c + dc < cells and not visited[r + dr, c + dc]
        ]
        if not options:
            stack.pop()
            continue
        nr, nc = options[int(rng.integers(len(options)))]
        walls[r + nr, c + nc] = False  # the wall cell between (2r, 2c) and (2nr, 2nc)
        walls[2 * nr, 2 * nc] = False
        visited[nr, nc] = True
        stack.append((nr, nc))
    if size % 2 == 0:
        walls[-1, :] = False
        walls[:, -1] = False
        # keep the edge corridor from being one big open band: close it off in a few places
        for _ in range(size // 5):
            k = int(rng.integers(1, size - 1))
            if rng.random() < 0.5:
                walls[-1, k] = True
            else:
                walls[k, -1] = True
    between = [
        (r, c)
        for r in range(size)
        for c in range(size)
        if walls[r, c]
        and (r % 2) != (c % 2)
        and ((r % 2 == 1 and 0 < r < size - 1) or (c % 2 == 1 and 0 < c < size - 1))
    ]
    for idx in rng.permutation(len(between))[: int(round(braid * len(between)))]:
        walls[between[idx]] = False
    return keep_largest_component(walls)


def generate_open_room(size: int, rng: np.random.Generator, num_segments: int) -> np.ndarray:
    """A few straight wall segments in an open room: shortest paths are near-Manhattan (the "Easy" kind)."""
    walls = np.zeros((size, size), dtype=bool)
    for _ in range(num_segments):
        length = int(rng.integers(2, size // 2 + 1))
        if rng.random() < 0.5:
            r, c = int(rng.integers(1, size - 1)), int(rng.integers(0, size - length + 1))
            walls[r, c : c + length] = True
        else:
            r, c = int(rng.integers(0, size - length + 1)), int(rng.integers(1, size - 1))
            walls[r : r + length, c] = True
    return keep_largest_component(walls)


def generate_long_maze(size: int, rng: np.random.Generator) -> np.ndarray:
    """A recursive-backtracker maze without loops and without the edge corridor: long winding shortest paths.

    `generate_corridor_maze` on size - 1 cells with braid 0, closed by a wall row and column to size x size.
    Every pair of cells has one path, so a start far along it is more than T steps away without options,
    while Penetration through the one-cell walls between neighbouring corridors cuts it short.
    """
    inner = generate_corridor_maze(size - 1, rng, braid=0.0)
    return np.pad(inner, ((0, 1), (0, 1)), constant_values=True)


# Start-goal samplers (`tables.sampling_tables`):
#   "distance": a start uniform among cells with a goal at >= min_start_goal_distance, then such a goal uniformly;
#   "bands": a band uniformly, then a pair of it as above. Band "near": min distance <= shortest path <= T;
#            band "far": shortest path > T while the option oracle reaches the goal within T. A policy that never
#            uses an option (the waypoint follower) solves the near half and none of the far half on a static
#            layout; the oracle solves all of them (docs/maze.md "Calibration").
SAMPLINGS = ("distance", "bands")


@dataclasses.dataclass(frozen=True)
class DifficultySpec:
    """Static settings of one difficulty (paper Sec. IV-A scenarios)."""

    size: int
    num_background_agents: int
    min_start_goal_distance: int
    kind: str  # "open", "maze" (braided, with an edge corridor) or "long-maze" (`generate_long_maze`)
    min_free_cells: int  # generated layouts with fewer free cells are skipped
    sampling: str = "distance"  # the start-goal sampler (SAMPLINGS)
    # generated layouts where fewer of the free-cell pairs lie beyond `long_path_steps` are skipped (so the
    # "far" band of every layout has pairs to sample)
    min_long_pair_share: float = 0.0
    long_path_steps: int = 100  # the paper's horizon T


DIFFICULTIES = {
    # Easy: 10x10 simple mazes with a trivial shortest path.
    "easy": DifficultySpec(size=10, num_background_agents=0, min_start_goal_distance=6, kind="open", min_free_cells=75),
    # Medium: 20x20 mazes with complex layouts, calibrated (docs/maze.md "Calibration"): loop-free corridor mazes and
    # the "bands" sampler, so half of the episodes need options to finish within T.
    "medium": DifficultySpec(
        size=20,
        num_background_agents=0,
        min_start_goal_distance=12,
        kind="long-maze",
        min_free_cells=190,
        sampling="bands",
        min_long_pair_share=0.05,
    ),
    # Hard: the Medium kind with 8 background agents (congestion in narrow passages).
    "hard": DifficultySpec(
        size=20,
        num_background_agents=8,
        min_start_goal_distance=12,
        kind="long-maze",
        min_free_cells=190,
        sampling="bands",
        min_long_pair_share=0.05,
    ),
    # The first benchmark's Medium and Hard, kept under their own names: braided mazes whose shortest paths all
    # fit in T, pairs by distance only. A waypoint follower that never uses an option solves every static episode.
    "medium-lenient": DifficultySpec(
        size=20, num_background_agents=0, min_start_goal_distance=12, kind="maze", min_free_cells=220
    ),
    "hard-lenient": DifficultySpec(
        size=20, num_background_agents=8, min_start_goal_distance=12, kind="maze", min_free_cells=220
    ),
}

# the seed base of each difficulty's layouts: Hard's maps are not Medium's with agents added, and the lenient
# sets keep the layouts they had
SEED_BASES = {"easy": 0, "medium": 2_000_000, "hard": 3_000_000, "medium-lenient": 0, "hard-lenient": 1_000_000}


def _generate(spec: DifficultySpec, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    if spec.kind == "open":
        return generate_open_room(spec.size, rng, num_segments=int(rng.integers(3, 6)))
    if spec.kind == "long-maze":
        return generate_long_maze(spec.size, rng)
    return generate_corridor_maze(spec.size, rng, braid=float(rng.uniform(0.08, 0.2)))


def long_pair_share(walls: np.ndarray, steps: int) -> float:
    """The share of ordered pairs of distinct free cells whose shortest path is longer than `steps`."""
    distance = _free_cell_distances(walls)
    count = distance.shape[0]
    return float(((distance > steps) & np.isfinite(distance)).sum() / max(count * (count - 1), 1))


@functools.cache
def layout_splits(difficulty: str) -> dict[str, np.ndarray]:
    """The train / val / test layouts of a difficulty: {split: bool[10, H, W]}, disjoint, deterministic.

    Each difficulty has its own seed base (SEED_BASES): Hard uses the same kind of maze as Medium but its own
    seeds, so its maps are not Medium's maps with agents added.
    """
    if difficulty not in DIFFICULTIES:
        raise ValueError(f"unknown maze difficulty {difficulty!r}; choose one of {sorted(DIFFICULTIES)}")
    spec = DIFFICULTIES[difficulty]
    base = SEED_BASES[difficulty]
    seen: set[bytes] = set()
    splits = {}
    for split, offset in SPLIT_SEED_OFFSETS.items():
        layouts, seed = [], base + offset
        while len(layouts) < LAYOUTS_PER_SPLIT:
            walls = _generate(spec, seed)
            seed += 1
            key = walls.tobytes()
            if key in seen or (~walls).sum() < spec.min_free_cells:
                continue
            if spec.min_long_pair_share and long_pair_share(walls, spec.long_path_steps) < spec.min_long_pair_share:
                continue
            seen.add(key)
            layouts.append(walls)
        splits[split] = np.stack(layouts)
    return splits
