"""Record POGEMA 1.4.0 reference episodes for tests/envs/maze/test_pogema_parity.py (plain moves, `soft` collisions).

Run it with the side venv, not the project venv: pogema 1.4.0 pins numpy<2, which JAX cannot use.

    pogema_venv/bin/python tests/envs/maze/pogema_reference/record_traces.py   (from the repository root)

It writes tests/envs/maze/pogema_reference/traces.npz (int8/int16 and fixed-width unicode arrays, no pickles) and
prints how often the recorded steps hit each kind of conflict. CI never runs this: the test only reads
the npz, so regenerate and commit it when the recipe changes.

Maps are random, drawn here with numpy (walls i.i.d. with density 0.1 / 0.2 / 0.3 on 10x10 and 20x20,
and "dense" 10x10 maps that are walls but for one room of 12-25 cells holding all 9 agents) rather than
the project's layouts, because `envs_jax` needs numpy>=2 and cannot be imported here.
Hand-made 10x10 cases cover swaps, trains in both index orders, three agents into one cell, 2x2
rotations, moving into a stayer, wall and border bumps, and agent 0 reaching its goal.

POGEMA side:
  * `pogema.envs.PogemaCoopFinish`, the unwrapped env that `pogema_v0` builds for on_target='nothing'.
    The base class `pogema.envs.Pogema` hides every agent that stands on its target whatever
    `on_target` says; the JAX env's background agents never vanish, so they must stay active here.
  * explicit `agents_xy` / `targets_xy` on free cells (POGEMA silently clears walls under them), so
    POGEMA's own RNG plays no part.
  * agent 0 (the learning agent) takes moves 1..4 only: the JAX agent always moves. Agents 1..8
    (background agents) take 0..4.

npz layout: for each group G in GROUPS, arrays `G_<field>` with E episodes, A agents, T steps:
  walls int8[E, H, W] (1 = wall), starts int8[E, A, 2], targets int8[E, A, 2] (row, col),
  actions int8[E, T, A] (POGEMA actions), positions int8[E, T + 1, A, 2] (after reset, then after each
  step; `grid.get_agents_xy(ignore_borders=True)`), outcome int8[E, T, A] (OUTCOMES codes),
  num_steps int16[E] (steps recorded; hand cases are padded to T with action 0), names <U[E].
Plus `moves` int8[5, 2] (POGEMA's action -> (d_row, d_col) table), `outcome_names` (OUTCOMES) and
`pogema_version`.
"""

from __future__ import annotations

import collections
import pathlib

import numpy as np
import pogema
from hand_cases import HAND_CASES  # the script's own folder is on sys.path
from pogema import GridConfig
from pogema.envs import PogemaCoopFinish

OUT = pathlib.Path(__file__).with_name("traces.npz")
NUM_STEPS = 100
NUM_BACKGROUND = 8
DENSITIES = (0.1, 0.2, 0.3)
MOVES = np.array(GridConfig().MOVES, dtype=np.int8)  # stay, up (-row), down (+row), left (-col), right (+col)

# Per agent and step, what the move did (derived from POGEMA's positions, see `classify`).
OUTCOMES = (
    "stay",  # action 0
    "moved",  # into a cell empty at the start of the step
    "followed",  # into a cell another agent left in the same step (trains, rotations)
    "wall_bump",  # target is a wall or outside the map
    "swap_block",  # blocked while swapping cells with another agent
    "vertex_block",  # blocked, another mover asked for the same cell
    "stayer_block",  # blocked, the target's occupant did not leave
    "vertex_win",  # moved, although another mover asked for the same cell
)

# group name -> (map side, number of agents, number of random episodes)
GROUPS = {
    "single10": (10, 1, 20),
    "single20": (20, 1, 20),
    "multi10": (10, 1 + NUM_BACKGROUND, 30),
    "multi20": (20, 1 + NUM_BACKGROUND, 30),
    "dense10": (10, 1 + NUM_BACKGROUND, 20),
    "hand10": (10, 1 + NUM_BACKGROUND, None),
}


def random_map(rng: np.random.Generator, side: int, density: float) -> np.ndarray:
    """bool[side, side] walls, i.i.d. with the given density (True = wall)."""
    return rng.random((side, side)) < density


def room_map(rng: np.random.Generator, side: int) -> np.ndarray:
    """bool[side, side] walls everywhere but one small open room (12-25 cells), so 9 agents are packed
    and most steps chain several conflicts."""
    while True:
        height, width = rng.integers(3, 6, size=2)
        if height * width >= 12:
            break
    top, left = rng.integers(0, side - height + 1), rng.integers(0, side - width + 1)
    walls = np.ones((side, side), dtype=bool)
    walls[top : top + height, left : left + width] = False
    return walls


def reachable(walls: np.ndarray, start: tuple[int, int]) -> np.ndarray:
    """bool[H, W] free cells 4-connected to start (BFS)."""
    seen = np.zeros_like(walls)
    seen[start] = True
    frontier = [start]
    while frontier:
        nxt = []
        for r, c in frontier:
            for dr, dc in MOVES[1:]:
                rr, cc = r + dr, c + dc
                if 0 <= rr < walls.shape[0] and 0 <= cc < walls.shape[1] and not walls[rr, cc] and not seen[rr, cc]:
                    seen[rr, cc] = True
                    nxt.append((rr, cc))
        frontier = nxt
    return seen


def random_task(rng: np.random.Generator, walls: np.ndarray, num_agents: int):
    """Distinct free starts, agent 0's goal in its own component (not on a start), any free targets for
    the others; None when the map is too cramped."""
    free = np.argwhere(~walls)
    if len(free) < num_agents + 2:
        return None
    starts = free[rng.choice(len(free), num_agents, replace=False)]
    taken = {tuple(s) for s in starts}
    component = reachable(walls, tuple(starts[0]))
    goals = [tuple(c) for c in np.argwhere(component) if tuple(c) not in taken]
    if not goals:
        return None
    targets = [goals[rng.integers(len(goals))]]
    for start in starts[1:]:
        options = [tuple(c) for c in free if tuple(c) != tuple(start)]
        targets.append(options[rng.integers(len(options))])
    return starts, np.array(targets)


def random_actions(rng: np.random.Generator, num_agents: int) -> np.ndarray:
    """int8[T, A]: agent 0 always moves (1..4), background agents may stay (0..4)."""
    actions = rng.integers(0, 5, size=(NUM_STEPS, num_agents))
    actions[:, 0] = rng.integers(1, 5, size=NUM_STEPS)
    return actions.astype(np.int8)


def parse_case(rows: list[str], script: list[str]):
    """(walls, starts, targets, actions[T, A], num_steps) of a hand-made case."""
    walls = np.array([[ch == "#" for ch in row] for row in rows])
    assert walls.shape == (10, 10), walls.shape
    starts = np.zeros((1 + NUM_BACKGROUND, 2), dtype=np.int64)
    found = set()
    goal = None
    for r, row in enumerate(rows):
        for c, ch in enumerate(row):
            if ch.isdigit():
                starts[int(ch)] = (r, c)
                found.add(int(ch))
            elif ch == "g":
                goal = (r, c)
    assert found == set(range(1 + NUM_BACKGROUND)) and goal is not None
    assert reachable(walls, tuple(starts[0]))[goal], "agent 0's goal must be reachable"
    taken = {tuple(s) for s in starts}
    spare = [tuple(c) for c in np.argwhere(~walls) if tuple(c) not in taken]
    # background targets play no part with on_target='nothing'; any free cell that is no start will do
    targets = np.array([goal] + [spare[i % len(spare)] for i in range(NUM_BACKGROUND)])
    actions = np.zeros((NUM_STEPS, 1 + NUM_BACKGROUND), dtype=np.int8)
    for t, line in enumerate(script):
        for i, ch in enumerate(line):
            actions[t, i] = int(ch)
        assert actions[t, 0] != 0, "agent 0 always moves"
    actions[len(script) :, 0] = 1  # padding the JAX side needs a move for; never compared
    return walls, starts, targets, actions, len(script)


def run_pogema(walls: np.ndarray, starts: np.ndarray, targets: np.ndarray, actions: np.ndarray, num_steps: int):
    """int8[T + 1, A, 2] positions after reset and after each step (steps past num_steps stay put)."""
    config = GridConfig(
        map="\n".join("".join("#" if w else "." for w in row) for row in walls),
        agents_xy=[list(map(int, s)) for s in starts],
        targets_xy=[list(map(int, t)) for t in targets],
        num_agents=len(starts),
        obs_radius=5,
        max_episode_steps=NUM_STEPS,
        collision_system="soft",
        on_target="nothing",
        observation_type="default",
    )
    env = PogemaCoopFinish(grid_config=config)
    env.reset()
    trace = [env.grid.get_agents_xy(ignore_borders=True)]
    for t in range(NUM_STEPS):
        if t < num_steps:
            env.step([int(a) for a in actions[t]])
            assert all(env.grid.is_active.values()), "every agent must stay active"
        trace.append(env.grid.get_agents_xy(ignore_borders=True))
    positions = np.array(trace)
    assert np.array_equal(positions[0], starts)
    return positions.astype(np.int8)


def classify(walls: np.ndarray, actions: np.ndarray, positions: np.ndarray) -> np.ndarray:
    """int8[T, A] OUTCOMES codes of each agent's step, from POGEMA's positions alone."""
    height, width = walls.shape
    code = {name: i for i, name in enumerate(OUTCOMES)}
    out = np.zeros(actions.shape, dtype=np.int8)
    for t in range(actions.shape[0]):
        before, after = positions[t].astype(int), positions[t + 1].astype(int)
        wanted = before + MOVES[actions[t]]
        inside = (wanted[:, 0] >= 0) & (wanted[:, 0] < height) & (wanted[:, 1] >= 0) & (wanted[:, 1] < width)
        clipped = np.clip(wanted, 0, [height - 1, width - 1])
        open_cell = inside & ~walls[clipped[:, 0], clipped[:, 1]]
        movers = (actions[t] != 0) & open_cell
        contested = movers & (np.sum(movers[None, :] & np.all(wanted[:, None] == wanted[None, :], axis=-1), axis=1) > 1)
        for i in range(actions.shape[1]):
            if actions[t, i] == 0:
                continue
            occupant = np.flatnonzero(np.all(before == wanted[i], axis=1))
            if not open_cell[i]:
                out[t, i] = code["wall_bump"]
            elif not np.array_equal(before[i], after[i]):
                if contested[i]:
                    out[t, i] = code["vertex_win"]
                else:
                    out[t, i] = code["followed"] if len(occupant) else code["moved"]
            elif len(occupant) and movers[occupant[0]] and np.array_equal(wanted[occupant[0]], before[i]):
                out[t, i] = code["swap_block"]
            elif contested[i]:
                out[t, i] = code["vertex_block"]
            else:
                out[t, i] = code["stayer_block"]
    return out


def episodes(group: str, rng: np.random.Generator):
    """Yield (name, walls, starts, targets, actions, num_steps) of one group."""
    side, num_agents, count = GROUPS[group]
    if count is None:
        for name, (rows, script) in HAND_CASES.items():
            yield (name, *parse_case(rows, script))
        return
    made = 0
    while made < count:
        if group.startswith("dense"):
            walls, label = room_map(rng, side), "room"
        else:
            density = DENSITIES[made % len(DENSITIES)]
            walls, label = random_map(rng, side, density), f"d{density}"
        task = random_task(rng, walls, num_agents)
        if task is None:
            continue
        yield (f"{group}_{made}_{label}", walls, *task, random_actions(rng, num_agents), NUM_STEPS)
        made += 1


def record_group(group: str, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """The npz arrays of one group."""
    fields = collections.defaultdict(list)
    for name, walls, starts, targets, actions, num_steps in episodes(group, rng):
        positions = run_pogema(walls, starts, targets, actions, num_steps)
        outcome = classify(walls, actions[:num_steps], positions[: num_steps + 1])
        outcome = np.pad(outcome, [(0, NUM_STEPS - num_steps), (0, 0)])
        for key, value in (
            ("names", name),
            ("walls", walls.astype(np.int8)),
            ("starts", starts.astype(np.int8)),
            ("targets", targets.astype(np.int8)),
            ("actions", actions.astype(np.int8)),
            ("positions", positions),
            ("outcome", outcome),
            ("num_steps", num_steps),
        ):
            fields[key].append(value)
    arrays = {f"{group}_{key}": np.array(values) for key, values in fields.items()}
    arrays[f"{group}_num_steps"] = arrays[f"{group}_num_steps"].astype(np.int16)
    return arrays


def compared_steps(arrays: dict[str, np.ndarray], group: str) -> np.ndarray:
    """int[E]: the steps the parity test compares, up to and including agent 0's first arrival on its
    goal (the JAX episode terminates there)."""
    positions, goal = arrays[f"{group}_positions"][:, 1:, 0], arrays[f"{group}_targets"][:, None, 0]
    on_goal = np.all(positions == goal, axis=-1)
    first = np.where(on_goal.any(axis=1), on_goal.argmax(axis=1) + 1, on_goal.shape[1])
    return np.minimum(arrays[f"{group}_num_steps"], first)


def report(arrays: dict[str, np.ndarray]) -> None:
    """Print the outcome counts per group (all agents and agent 0) over the steps the test compares."""
    for group in GROUPS:
        outcome = arrays[f"{group}_outcome"]
        compared = compared_steps(arrays, group)
        steps = np.arange(NUM_STEPS)[None, :] < compared[:, None]
        every = np.bincount(outcome[steps].ravel(), minlength=len(OUTCOMES))
        agent0 = np.bincount(outcome[..., 0][steps], minlength=len(OUTCOMES))
        arrivals = int(np.sum(compared < arrays[f"{group}_num_steps"]))
        print(f"{group}: {len(outcome)} episodes, {int(steps.sum())} compared steps, agent 0 arrives in {arrivals}")
        print("  all agents: " + ", ".join(f"{n}={c}" for n, c in zip(OUTCOMES, every, strict=True)))
        print("  agent 0:    " + ", ".join(f"{n}={c}" for n, c in zip(OUTCOMES, agent0, strict=True)))
    names, outcome = arrays["hand10_names"], arrays["hand10_outcome"]
    for name, case, steps in zip(names, outcome, arrays["hand10_num_steps"], strict=True):
        print(f"  {name}: " + " | ".join(" ".join(OUTCOMES[c] for c in row) for row in case[:steps]))


def main() -> None:
    rng = np.random.default_rng(20_240_601)
    arrays = {"moves": MOVES, "outcome_names": np.array(OUTCOMES), "pogema_version": np.array(pogema.__version__)}
    for group in GROUPS:
        arrays.update(record_group(group, rng))
    np.savez_compressed(OUT, **arrays)
    report(arrays)
    print(f"wrote {OUT} ({OUT.stat().st_size / 1024:.0f} KiB)")


if __name__ == "__main__":
    main()
