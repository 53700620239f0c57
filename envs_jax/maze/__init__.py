"""Budgeted hybrid-action maze (paper Sec. IV-A) as a pure-JAX env.

env, params = envs_jax.maze.make("medium")              # the 10 training layouts
env, params = envs_jax.maze.make("medium", split="test") # the 10 unseen test layouts
env, params = envs_jax.maze.from_ascii(["S..#", "...G"])
obs, state = env.reset(key, params)
obs, state, reward, terminated, truncated, info = env.step(key, state, (a_d, a_c), params)
"""

from __future__ import annotations

import numpy as np

from envs_jax.maze import layouts, tables
from envs_jax.maze.env import VECTOR_FEATURES, MazeEnv
from envs_jax.maze.types import BOOST, NOOP, OPTION_NAMES, PENETRATION, EnvParams, EnvState

__all__ = [
    "BOOST",
    "NOOP",
    "OPTION_NAMES",
    "PENETRATION",
    "VECTOR_FEATURES",
    "EnvParams",
    "EnvState",
    "MazeEnv",
    "from_ascii",
    "from_walls",
    "make",
]

SPLITS = tuple(layouts.SPLIT_SEED_OFFSETS)

# Options of the env object (shapes); everything else goes to EnvParams.
_ENV_OPTIONS = ("obs_radius", "path_length", "planner_sweeps")


def _split_options(options: dict) -> tuple[dict, dict]:
    env_options = {k: options.pop(k) for k in _ENV_OPTIONS if k in options}
    known = set(EnvParams.__dataclass_fields__)
    for name in options:
        if name not in known or name in tables.TABLE_FIELDS:
            extra = {"num_background_agents", "sampling", "max_table_bytes"}
            allowed = sorted((known - set(tables.TABLE_FIELDS)) | set(_ENV_OPTIONS) | extra)
            raise ValueError(f"unknown maze option {name!r}; known options: {allowed}")
    return env_options, options


def from_walls(
    walls: np.ndarray,
    num_background_agents: int = 0,
    min_start_goal_distance: int = 1,
    start: tuple[int, int] | None = None,
    goal: tuple[int, int] | None = None,
    background_starts: tuple[tuple[int, int], ...] = (),
    sampling: str = "distance",
    max_table_bytes: int = tables.MAX_TABLE_BYTES,
    **options,
) -> tuple[MazeEnv, EnvParams]:
    """An env over one or more layouts, bool[H, W] or bool[L, H, W] (True = wall).

    sampling: how start-goal pairs are drawn (`layouts.SAMPLINGS`): "distance" (uniform among the pairs at >=
    min_start_goal_distance) or "bands" (half the episodes need an option to finish within the horizon).
    """
    walls = np.asarray(walls, dtype=bool)
    if walls.ndim not in (2, 3):
        raise ValueError(f"walls must be bool[H, W] or bool[L, H, W], got shape {walls.shape}")
    if min_start_goal_distance < 1:
        raise ValueError(f"min_start_goal_distance must be >= 1, got {min_start_goal_distance}")
    env_options, param_options = _split_options(dict(options))
    for name in ("horizon", "option_duration"):  # a zero horizon ends every episode before its first step
        if name in param_options and param_options[name] < 1:
            raise ValueError(f"{name} must be >= 1, got {param_options[name]}")
    if param_options.get("option_budget", 0) < 0:
        raise ValueError(f"option_budget must be >= 0, got {param_options['option_budget']}")
    height, width = walls.shape[-2:]
    env = MazeEnv(height, width, num_background_agents=num_background_agents, **env_options)
    params = tables.build_params(
        walls,
        obs_radius=env.obs_radius,
        path_length=env.path_length,
        planner_sweeps=env.planner_sweeps,
        min_start_goal_distance=min_start_goal_distance,
        num_background_agents=num_background_agents,
        fixed_start=start,
        fixed_goal=goal,
        background_starts=background_starts,
        sampling=sampling,
        max_table_bytes=max_table_bytes,
        **param_options,
    )
    return env, params


def make(difficulty: str, split: str = "train", **options) -> tuple[MazeEnv, EnvParams]:
    """The env of a difficulty ("easy" | "medium" | "hard", or the first benchmark's "medium-lenient" |
    "hard-lenient") over one split's 10 layouts.

    split: "train" (training), "val" (checkpoint selection) or "test" (reported numbers). Options
    override the difficulty's defaults (obs_radius, horizon, option_budget, reward weights, ...).
    """
    if split not in SPLITS:
        raise ValueError(f"unknown layout split {split!r}; choose one of {list(SPLITS)}")
    walls = layouts.layout_splits(difficulty)[split]
    spec = layouts.DIFFICULTIES[difficulty]
    options.setdefault("num_background_agents", spec.num_background_agents)
    options.setdefault("min_start_goal_distance", spec.min_start_goal_distance)
    options.setdefault("sampling", spec.sampling)
    return from_walls(walls, **options)


def from_ascii(rows: str | list[str], **options) -> tuple[MazeEnv, EnvParams]:
    """An env over a user's map: '#' wall, '.' free, 'S' start, 'G' goal, 'B' background agent.

    With 'S' and 'G' every episode starts at S with goal G; otherwise both are sampled from the free
    cells at least `min_start_goal_distance` (default 1) apart. Each 'B' is a background agent starting
    there (more can be asked for with num_background_agents; they start on random free cells).
    Raises ValueError naming the problem for ragged rows, unknown characters, an unreachable goal or
    too few free cells.
    """
    parsed = layouts.parse_ascii(rows)
    num_marked = len(parsed.background_starts)
    num_bg = options.pop("num_background_agents", num_marked)
    if num_bg < num_marked:
        raise ValueError(f"num_background_agents={num_bg} but the map marks {num_marked} 'B' cells")
    return from_walls(
        parsed.walls,
        num_background_agents=num_bg,
        start=parsed.start,
        goal=parsed.goal,
        background_starts=parsed.background_starts,
        **options,
    )
