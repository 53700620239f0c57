"""The maze references: policies that learn nothing, on each difficulty's test layouts (`maze.make(d, split="test")`,
the layouts a trained run's test evaluation plays).

- `random`: a_d uniform over the valid options, heading uniform on [-1, 1]^2 (experiments.maze_demo's);
- `follower`: head for the observed waypoint, never an option (the option-free waypoint follower);
- `oracle`: the option oracle's time of the same episodes' starts and goals (envs_jax/maze/oracle.py: the shortest
  time with the option budget on the static layout, background agents ignored); its success is the share of
  episodes whose oracle time is within the horizon. It is computed, not flown: the upper reference.

Each env's first episode is scored (`experiments.maze.demo.make_evaluate`'s reason: a fixed step window over-weights
short episodes), over `episodes` envs of one fixed key, the horizon's worth of steps.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

import envs_jax.maze as maze
from envs_jax.maze import layouts, render
from experiments.harness.reporting import wilson
from experiments.maze.demo import random_policy, waypoint_follower

MAZE_REFERENCES = ("random", "follower", "oracle")
MAZE_DIFFICULTIES = ("easy", "medium", "hard")
FLOWN = {"random": random_policy, "follower": waypoint_follower}
PER_EPISODE = ("success", "time_to_goal", "oracle_time", "penetrations_used", "boosts_used", "collisions")
KEY = 0  # the references' episodes: one fixed key per difficulty, the same for every reference


def known_scenarios() -> tuple[str, ...]:
    return tuple(layouts.DIFFICULTIES)


def first_episodes(env, params, policy, episodes: int, key: jax.Array) -> dict[str, np.ndarray]:
    """Per-env values of every env's first episode under `policy` (`PER_EPISODE`, each (episodes,))."""

    def keep_first(carry, state, done, info):
        first = done & ~carry["scored"]
        values = {name: jnp.where(first, info[name].astype(jnp.float32), carry[name]) for name in PER_EPISODE}
        return values | {"scored": carry["scored"] | done}

    initial = {name: jnp.zeros((episodes,), jnp.float32) for name in PER_EPISODE}
    initial |= {"scored": jnp.zeros((episodes,), bool)}
    rollout = render.make_rollout(env, policy, episodes, int(params.horizon), keep_first, initial)
    result = jax.device_get(rollout(key, params))
    if not result["scored"].all():
        raise RuntimeError("a reference's first episode outlasted the horizon")  # the env truncates at it
    return {name: np.asarray(result[name]) for name in PER_EPISODE}


def summarize(success: np.ndarray, values: dict[str, np.ndarray]) -> dict:
    n, wins = len(success), int(success.sum())
    return {
        "episodes": n,
        "success": wins / n,
        "success_ci95": list(wilson(wins, n)),
        **{name: float(np.mean(values[name])) for name in ("time_to_goal", "penetrations_used", "boosts_used")},
        "collisions": float(np.mean(values["collisions"])),
    }


def measure_maze(difficulties=MAZE_DIFFICULTIES, references=MAZE_REFERENCES, episodes: int = 1024) -> dict:
    """{difficulty: {reference: summary}} over `episodes` test episodes per difficulty."""
    table = {}
    for index, difficulty in enumerate(difficulties):
        env, params = maze.make(difficulty, split="test")
        key = jax.random.fold_in(jax.random.key(KEY), index)
        horizon = int(params.horizon)
        rows, oracle_values = {}, None
        for name in references:
            if name == "oracle":
                continue
            values = first_episodes(env, params, FLOWN[name], episodes, key)
            oracle_values = values["oracle_time"]
            rows[name] = summarize(values["success"] > 0, values)
        if "oracle" in references:
            if oracle_values is None:  # the oracle alone: fly the follower for the episodes' starts and goals
                oracle_values = first_episodes(env, params, waypoint_follower, episodes, key)["oracle_time"]
            known = oracle_values >= 0
            in_time = known & (oracle_values <= horizon)
            rows["oracle"] = {
                "episodes": episodes,
                "success": float(in_time.mean()),
                "success_ci95": list(wilson(int(in_time.sum()), episodes)),
                "time_to_goal": float(np.where(in_time, oracle_values, horizon).mean()),
                "oracle_known": float(known.mean()),
            }
        table[difficulty] = {name: rows[name] for name in references}
    return table


def format_table(table: dict) -> str:
    lines = []
    for difficulty, rows in table.items():
        n = next(iter(rows.values()))["episodes"]
        lines.append(f"maze {difficulty} ({n} test episodes)")
        lines.append(f"  {'reference':<10}{'success':>10}{'95% CI':>16}{'TTG':>8}{'penetr.':>9}{'boosts':>8}")
        for name, s in rows.items():
            ci = "[{:.3f}, {:.3f}]".format(*s["success_ci95"])
            options = "".join(f"{s[k]:>9.2f}" if k in s else f"{'-':>9}" for k in ("penetrations_used", "boosts_used"))
            lines.append(f"  {name:<10}{s['success']:>10.3f}{ci:>16}{s['time_to_goal']:>8.1f}{options}")
    return "\n".join(lines)
