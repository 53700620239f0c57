"""Maze demo: a random hybrid policy against a scripted waypoint follower, with pictures.

    python -m experiments.maze_demo --difficulty medium --num-envs 256

Evaluates both policies on the difficulty's train, validation and test layouts, prints a metrics table, and writes
`metrics.json`, `config.json`, one episode PNG per policy and one visitation heatmap per policy (train
layout 0, a fixed start and goal: the layout's farthest-apart pair, the shortest path without options and the
option oracle's path marked) to out_dir.
"""

from __future__ import annotations

import dataclasses
import json
import os
import tempfile
import time
from pathlib import Path
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np
import tyro

import envs_jax.maze as maze
from envs_jax.maze import layouts, oracle, render
from experiments.harness import config_layers

SPLITS = ("train", "val", "test")
METRICS = (
    "success",
    "time_to_goal",
    "coverage",
    "penetrations_used",
    "boosts_used",
    "collisions",
    "blocked_moves",
    "invalid_options",
    "oracle_time",
    "optimality_ratio",
)


@dataclasses.dataclass(frozen=True)
class DemoConfig:
    difficulty: Literal["easy", "medium", "hard", "medium-lenient", "hard-lenient"] = "easy"  # paper Sec. IV-A
    num_envs: int = 1024  # parallel envs per evaluation and per heatmap
    num_steps: int = 200  # steps of every env; its first episode is scored (>= the horizon, 100, to end them all)
    seed: int = 0  # root of every random key of the run
    out_dir: Path = Path("runs/maze_demo")  # where metrics, config and PNGs go


def random_policy(key: jax.Array, obs: dict, state: maze.EnvState) -> tuple[jax.Array, jax.Array]:
    """Uniform a_d among the options obs["action_mask"] allows, uniform heading in [-1, 1]^2."""
    option_key, heading_key = jax.random.split(key)
    option = jax.random.categorical(option_key, jnp.where(obs["action_mask"], 0.0, -jnp.inf))
    return option.astype(jnp.int32), jax.random.uniform(heading_key, (2,), minval=-1.0, maxval=1.0)


def waypoint_follower(key: jax.Array, obs: dict, state: maze.EnvState) -> tuple[jax.Array, jax.Array]:
    """Head for the observed waypoint (obs["vector"][0:2] is its offset in heading axes), never an option."""
    return jnp.int32(maze.NOOP), obs["vector"][0:2]


POLICIES = {"random": random_policy, "waypoint_follower": waypoint_follower}


def make_evaluate(env: maze.MazeEnv, policy: render.Policy, num_envs: int, num_steps: int):
    """A jitted evaluate(key, params) -> {metric: float32[] mean, "episodes": int32[], "episodes_finished": int32[]}.

    Only each env's first episode is scored: averaging every episode that ends inside a fixed step window
    over-weights short ones (a quick success frees the env for another), so a policy would be graded on
    its easy start-goal pairs. With num_steps >= horizon every env's first episode ends. The carry holds
    sums and a bool[num_envs] "scored" flag; one compile serves both splits (equal shapes).
    """

    def add_first_episodes(sums, state, done, info):
        first = done & ~sums["scored"]
        totals = {name: sums[name] + jnp.sum(jnp.where(first, info[name], 0)) for name in METRICS}
        return totals | {
            "scored": sums["scored"] | done,
            "episodes_finished": sums["episodes_finished"] + jnp.sum(done),
        }

    initial = {name: jnp.float32(0.0) for name in METRICS}
    initial |= {"scored": jnp.zeros((num_envs,), bool), "episodes_finished": jnp.int32(0)}
    rollout = render.make_rollout(env, policy, num_envs, num_steps, add_first_episodes, initial)

    def evaluate(key: jax.Array, params: maze.EnvParams) -> dict[str, jax.Array]:
        sums = rollout(key, params)
        episodes = jnp.sum(sums["scored"])
        means = {name: sums[name] / jnp.maximum(episodes, 1) for name in METRICS}
        # TTG / oracle time over the successful episodes only (the env reports 0 for a failed one)
        means["optimality_ratio"] = sums["optimality_ratio"] / jnp.maximum(sums["success"], 1)
        return means | {"episodes": episodes, "episodes_finished": sums["episodes_finished"]}

    return evaluate


def farthest_pair(params: maze.EnvParams, layout: int) -> tuple[tuple[int, int], tuple[int, int]]:
    """The (start, goal) cells of a layout with the longest shortest path, as (row, col) pairs."""
    distance = np.asarray(params.distance[layout]).astype(np.int64)  # [C goal, C cell]
    distance[distance >= layouts.UNREACHABLE] = -1
    goal_cell, start_cell = np.unravel_index(np.argmax(distance), distance.shape)
    width = params.walls.shape[2]
    return divmod(int(start_cell), width), divmod(int(goal_cell), width)


def write_json(data: dict, path: Path) -> Path:
    """Atomic JSON write (temporary file beside the target, then rename)."""
    handle, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=".json")
    with os.fdopen(handle, "w") as file:
        json.dump(data, file, indent=2, default=str)
    os.replace(temporary, path)
    return path


# table columns: (heading, metrics key, format)
COLUMNS = (
    ("scored", "episodes", ">6d"),
    ("finished", "episodes_finished", ">8d"),
    ("success", "success", ">8.3f"),
    ("TTG", "time_to_goal", ">7.2f"),
    ("oracle", "oracle_time", ">7.2f"),
    ("TTG/oracle", "optimality_ratio", ">10.3f"),
    ("coverage", "coverage", ">8.3f"),
    ("penetr.", "penetrations_used", ">8.3f"),
    ("boosts", "boosts_used", ">7.3f"),
    ("collisions", "collisions", ">10.3f"),
    ("blocked", "blocked_moves", ">8.3f"),
)


def print_table(metrics: dict[str, dict[str, dict[str, float]]]) -> None:
    """One row per (policy, split): scored (first) and all finished episodes, then per-episode means ("oracle" is
    the option oracle's time of the same episodes' starts and goals, the upper reference: on a static layout it
    reaches every sampled goal within the horizon)."""
    header = f"{'policy':<18} {'split':<6} " + " ".join(f"{h:>{len(format(0, spec))}}" for h, _, spec in COLUMNS)
    print(header)
    print("-" * len(header))
    for policy, splits in metrics.items():
        for split, m in splits.items():
            print(f"{policy:<18} {split:<6} " + " ".join(f"{m[key]:{spec}}" for _, key, spec in COLUMNS))


def episode_title(name: str, episode: dict) -> str:
    """A one-line summary of a recorded episode for its picture."""
    outcome = f"reached goal in {int(episode['time_to_goal'])} steps" if episode["success"] else "did not reach goal"
    return (
        f"{name}, train layout {int(episode['layout'])}: {outcome}, {int(episode['penetrations_used'])} "
        f"penetrations, {int(episode['boosts_used'])} boosts, {int(episode['collisions'])} collisions"
    )


def main(config: DemoConfig) -> dict:
    """Evaluate, print, save metrics and pictures; returns the metrics."""
    began = time.perf_counter()
    out_dir = config_layers.check_output_dir(config.out_dir)
    config_layers.check_at_least(1, num_envs=config.num_envs, num_steps=config.num_steps)
    config_layers.check_seed(config.seed)
    write_json(dataclasses.asdict(config), out_dir / "config.json")
    envs = {split: maze.make(config.difficulty, split=split) for split in SPLITS}
    env = envs["train"][0]
    train_params = envs["train"][1]
    start, goal = farthest_pair(train_params, 0)
    spec = layouts.DIFFICULTIES[config.difficulty]
    heatmap_env, heatmap_params = maze.from_walls(
        np.asarray(train_params.walls[0]), num_background_agents=spec.num_background_agents, start=start, goal=goal
    )
    optimal = render.optimal_path(heatmap_params, 0, start, goal)
    graph = oracle.build_graph(
        np.asarray(train_params.walls[0]), int(train_params.option_budget), int(train_params.option_duration)
    )
    oracle_route = oracle.oracle_path(graph, start, goal)

    key = jax.random.key(config.seed)
    metrics, pictures = {}, []
    for index, (name, policy) in enumerate(POLICIES.items()):
        eval_key, episode_key, heatmap_key = jax.random.split(jax.random.fold_in(key, index), 3)
        evaluate = make_evaluate(env, policy, config.num_envs, config.num_steps)
        metrics[name] = {}
        for split in SPLITS:
            result = jax.device_get(evaluate(eval_key, envs[split][1]))
            metrics[name][split] = {metric: value.item() for metric, value in result.items()}
        episode = render.record_episode(env, train_params, jax.jit(policy), episode_key)
        pictures.append(
            render.render_episode(
                episode["walls"],
                episode["path"],
                episode["goal"],
                episode["start"],
                episode["options"],
                episode["waypoints"],
                episode["background"],
                path_to_png=out_dir / f"episode_{name}.png",
                title=episode_title(name, episode),
            )
        )
        counts = render.visitation_counts(
            heatmap_env, heatmap_params, policy, heatmap_key, config.num_envs, config.num_steps
        )
        pictures.append(
            render.render_heatmap(
                heatmap_params.walls[0],
                counts[0],
                out_dir / f"heatmap_{name}.png",
                title=f"{name}: visits on train layout 0, start {start}, goal {goal}",
                optimal_path=optimal,
                oracle_path=oracle_route,
            )
        )

    print(f"maze {config.difficulty}: {config.num_envs} envs x {config.num_steps} steps per policy and split")
    print_table(metrics)
    if config.num_steps < train_params.horizon:
        print(
            f"note: num_steps < horizon ({train_params.horizon}): envs whose first episode had not ended are left out"
        )
    paths = [write_json(metrics, out_dir / "metrics.json"), out_dir / "config.json", *pictures]
    for path in paths:
        print(f"wrote {path}")
    print(f"done in {time.perf_counter() - began:.1f} s")
    return metrics


def cli(argv: list[str] | None = None) -> dict:
    """The command line (argv: sys.argv[1:] by default)."""
    return config_layers.run_cli("experiments.maze_demo", main, lambda: tyro.cli(DemoConfig, args=argv))


if __name__ == "__main__":
    cli()
