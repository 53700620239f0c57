"""POGEMA 1.4.0 throughput peer of `benchmarks/maze_throughput.py`; prints one JSON object on stdout.

Runs INSIDE the pogema venv (pogema 1.4.0 pins numpy<2, which JAX cannot use), so it imports neither
JAX nor the project:

    pogema_venv/bin/python benchmarks/pogema_peer.py --layouts layouts.npz [--background 8]

--layouts is an .npz the JAX side dumped from its own layouts, so both sides run on the same maps and
task distribution: `walls` bool[L, H, W] (True = wall) and `pairs` bool[L, C, C] (start cell, goal
cell) the JAX reset may draw for agent 0 (shortest path >= the difficulty's minimum). Every episode
builds a fresh `GridConfig` + `pogema_v0` on a random layout with explicit agents_xy / targets_xy drawn
with numpy (POGEMA's own placement runs a pure-Python BFS per reset and would dominate), so the reset
cost counts like the JAX side's auto-reset. Background agents start on distinct free cells off agent
0's start and goal, with any other free cell as target. An episode ends when agent 0 reaches its
target or at the horizon, as in the JAX env. With --background N, agents 1..N are POGEMA's
`BatchAStarAgent` on POMAPF observations and the A* time counts; agent 0 takes uniform random actions
(of POGEMA's 5).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time

import numpy as np
import pogema
from pogema import GridConfig, pogema_v0
from pogema.a_star_policy import BatchAStarAgent


def parse_args() -> argparse.Namespace:
    """Command line; the defaults are the benchmark's (horizon 100, obs_radius 5)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--layouts", required=True, help=".npz with walls bool[L, H, W] and pairs bool[L, C, C]")
    parser.add_argument("--background", type=int, default=0, help="A* background agents (0 = single agent)")
    parser.add_argument("--reps", type=int, default=5)
    parser.add_argument("--min-seconds", type=float, default=1.0, help="least wall time of one repetition")
    parser.add_argument("--horizon", type=int, default=100)
    parser.add_argument("--obs-radius", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    return parser.parse_args()


def map_strings(walls: np.ndarray) -> list[str]:
    """POGEMA map strings ('#' wall, '.' free) of each layout, built once outside the timed loop."""
    return ["\n".join("".join("#" if w else "." for w in row) for row in layout) for layout in walls]


class Tasks:
    """Per-layout map strings, free cells and agent-0 (start, goal) choices, built once outside the timing."""

    def __init__(self, walls: np.ndarray, pairs: np.ndarray):
        width = walls.shape[2]
        self.maps = map_strings(walls)
        self.free = [np.argwhere(~layout) for layout in walls]
        self.starts = [np.flatnonzero(p.any(axis=1)) for p in pairs]
        self.goals = [[np.flatnonzero(p[s]) for s in range(p.shape[0])] for p in pairs]
        self.width = width

    def sample(self, rng: np.random.Generator, num_agents: int) -> tuple[int, list, list]:
        """(layout, starts, targets) as [row, col] lists: agent 0 like the JAX reset, the others at random."""
        layout = int(rng.integers(len(self.maps)))
        start = int(rng.choice(self.starts[layout]))
        goal = int(rng.choice(self.goals[layout][start]))
        starts = [divmod(start, self.width)]
        targets = [divmod(goal, self.width)]
        cells = self.free[layout]
        taken = {starts[0], targets[0]}
        for index in rng.permutation(len(cells)):
            if len(starts) == num_agents:
                break
            cell = tuple(int(v) for v in cells[index])
            if cell in taken:
                continue
            taken.add(cell)
            target = cell
            while target == cell:  # a target on its own start would finish the agent at once
                target = tuple(int(v) for v in cells[rng.integers(len(cells))])
            starts.append(cell)
            targets.append(target)
        return layout, [list(p) for p in starts], [list(p) for p in targets]


def make_env(rng: np.random.Generator, tasks: Tasks, num_agents: int, args):
    """A fresh `pogema_v0` env (the full wrapper stack) on a freshly sampled task."""
    layout, starts, targets = tasks.sample(rng, num_agents)
    config = GridConfig(
        map=tasks.maps[layout],
        agents_xy=starts,
        targets_xy=targets,
        num_agents=num_agents,
        obs_radius=args.obs_radius,
        max_episode_steps=args.horizon,
        on_target="finish",
        collision_system="soft",
        observation_type="POMAPF" if args.background else "default",
        seed=int(rng.integers(2**31)),
    )
    return pogema_v0(config)


def run_repetition(rng: np.random.Generator, tasks: Tasks, args) -> tuple[int, int, float]:
    """Whole episodes (env build + reset + steps + A*) until min_seconds passed: (steps, episodes, seconds)."""
    num_agents = 1 + args.background
    steps = episodes = 0
    start = time.perf_counter()
    while time.perf_counter() - start < args.min_seconds:
        env = make_env(rng, tasks, num_agents, args)
        observations, _ = env.reset()
        policy = BatchAStarAgent() if args.background else None
        for _ in range(args.horizon):
            actions = [int(rng.integers(5))]
            if policy is not None:
                actions += [int(a) for a in policy.act(observations[1:])]
            observations, _, terminated, truncated, _ = env.step(actions)
            steps += 1
            if terminated[0] or truncated[0]:
                break
        episodes += 1
    return steps, episodes, time.perf_counter() - start


def main() -> None:
    """Time --reps repetitions after one warm-up episode batch and print the JSON summary."""
    args = parse_args()
    data = np.load(args.layouts)
    walls = data["walls"].astype(bool)
    tasks = Tasks(walls, data["pairs"].astype(bool))
    rng = np.random.default_rng(args.seed)
    warmup = argparse.Namespace(**{**vars(args), "min_seconds": 0.1})
    run_repetition(rng, tasks, warmup)  # imports, caches and first-call costs stay out of the timing
    reps = [run_repetition(rng, tasks, args) for _ in range(args.reps)]
    rates = [steps / seconds for steps, _, seconds in reps]
    result = {
        "steps_per_s": statistics.median(rates),
        "steps_per_s_min": min(rates),
        "steps_per_s_max": max(rates),
        "steps_per_s_reps": rates,
        "steps": [r[0] for r in reps],
        "episodes": [r[1] for r in reps],
        "seconds": [r[2] for r in reps],
        "num_agents": 1 + args.background,
        "map_shape": list(walls.shape[1:]),
        "pogema_version": pogema.__version__,
        "numpy_version": np.__version__,
        "python": sys.version.split()[0],
    }
    print(json.dumps(result))


if __name__ == "__main__":
    main()
