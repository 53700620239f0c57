"""Pictures of maze episodes and visitation heatmaps (paper Fig. 5a), plus the rollouts that feed them.

Positions are (row, col); in the pictures x is the column and y the row, north up. Drawing uses
matplotlib's object API with the Agg canvas (no pyplot, so no global figure state).
"""

from __future__ import annotations

import functools
import os
import tempfile
from collections.abc import Callable
from pathlib import Path

import jax
import jax.numpy as jnp
import matplotlib
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection
from matplotlib.colors import LinearSegmentedColormap, ListedColormap, Normalize
from matplotlib.figure import Figure

from envs_jax.maze.types import BOOST, NOOP, PENETRATION, EnvParams, EnvState

# policy(key, obs, state) -> (a_d int32[], a_c float32[2]) for one unbatched env.
Policy = Callable[[jax.Array, dict, EnvState], tuple[jax.Array, jax.Array]]

WALL_COLOR = "#2b2b2b"
OPTION_STYLES = {  # executed option -> (legend label, marker, colour)
    PENETRATION: ("Penetration", "D", "tab:orange"),
    BOOST: ("Boost", "^", "tab:purple"),
}
OPTION_NUDGE = {PENETRATION: -0.18, BOOST: 0.18}  # column offsets, so both options in one cell stay visible
# step labels: offset in points and alignment, Penetration to the left of its cell and Boost to the right
OPTION_LABELS = {PENETRATION: {"xytext": (-8, 8), "ha": "right"}, BOOST: {"xytext": (8, 8), "ha": "left"}}
WAYPOINT_OFFSET = 0.3  # waypoint dots sit this far up and left of the cell centre
PATH_COLORMAP = LinearSegmentedColormap.from_list("light_to_dark_blue", ["#9ecae1", "#08306b"])
LABEL_STYLE = {"textcoords": "offset points", "fontweight": "bold", "zorder": 9}
HEAT_COLORMAP = LinearSegmentedColormap.from_list("white_red", ["#ffffff", "#fcae91", "#ef3b2c", "#99000d"])


def _new_axes(walls: np.ndarray, title: str) -> tuple[Figure, object]:
    """A figure sized to the bool[H, W] map, with cell-boundary grid lines and no tick labels."""
    height, width = walls.shape
    scale = 6.0 / max(height, width)  # inches per cell: a 10x10 and a 20x20 map print at the same size
    figure = Figure(figsize=(width * scale + 1.6, height * scale + 1.4), dpi=110)
    FigureCanvasAgg(figure)
    axes = figure.add_subplot()
    axes.set_xticks(np.arange(-0.5, width, 1.0), minor=True)
    axes.set_yticks(np.arange(-0.5, height, 1.0), minor=True)
    axes.grid(which="minor", color="#c8c8c8", linewidth=0.5)
    axes.tick_params(which="both", length=0, labelbottom=False, labelleft=False)
    axes.set_xlim(-0.5, width - 0.5)
    axes.set_ylim(height - 0.5, -0.5)
    if title:
        axes.set_title(title, fontsize=10)
    return figure, axes


def _save_atomically(figure: Figure, path_to_png: str | Path) -> Path:
    """Write the PNG to a temporary file beside the target, then rename, so readers never see half a file."""
    path = Path(path_to_png)
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=".png")
    try:
        with os.fdopen(handle, "wb") as file:
            figure.savefig(file, format="png", bbox_inches="tight")
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise
    return path


def render_episode(
    walls: np.ndarray,
    path: np.ndarray,
    goal: np.ndarray,
    start: np.ndarray,
    options: np.ndarray | None,
    waypoints: np.ndarray | None = None,
    background: np.ndarray | None = None,
    *,
    path_to_png: str | Path,
    title: str = "",
) -> Path:
    """Draw one episode and write it as a PNG; returns the written path.

    walls bool[H, W] (True = wall); path int[T + 1, 2] agent cells (path[t + 1] after step t); goal, start
    int[2]; options int[T] executed a_d per step or None; waypoints int[T, 2] the waypoint shown at each
    step or None; background int[T + 1, N, 2] background agent cells or None. path_to_png is keyword-only
    because it follows the optional arrays.
    """
    walls = np.asarray(walls, bool)
    path = np.asarray(path)
    figure, axes = _new_axes(walls, title)
    axes.imshow(walls, cmap=ListedColormap(["white", WALL_COLOR]), vmin=0, vmax=1, interpolation="nearest")
    if background is not None and np.asarray(background).size:
        background = np.asarray(background)
        for agent in range(background.shape[1]):
            axes.plot(background[:, agent, 1], background[:, agent, 0], color="tab:brown", alpha=0.25, linewidth=1.5)
        _mark(axes, background[-1], "background agents (final)", "o", "tab:brown", 90, zorder=4)
    if waypoints is not None and len(waypoints):
        # in the cell's upper-left corner, since most waypoints lie under the path itself
        corner = np.asarray(waypoints) - WAYPOINT_OFFSET
        axes.scatter(corner[:, 1], corner[:, 0], s=12, color="dimgray", zorder=6, label="waypoints shown")
    _draw_path(figure, axes, path)
    if options is not None:
        _draw_options(axes, path, np.asarray(options))
    _mark(axes, np.asarray(start)[None], "start", "s", "tab:green", 220, zorder=8)
    _mark(axes, np.asarray(goal)[None], "goal", "*", "tab:red", 320, zorder=8)
    axes.legend(loc="upper center", bbox_to_anchor=(0.5, -0.02), ncol=3, fontsize=8, frameon=False)
    return _save_atomically(figure, path_to_png)


def _mark(axes, cells: np.ndarray, label: str, marker: str, color: str, size: float, zorder: int = 6) -> None:
    """Scatter int[K, 2] (row, col) cells with black-edged markers."""
    axes.scatter(
        cells[:, 1], cells[:, 0], s=size, marker=marker, color=color, edgecolor="black", zorder=zorder, label=label
    )


def _draw_path(figure: Figure, axes, path: np.ndarray) -> None:
    """The int[T + 1, 2] path as segments coloured by step (light = early), so revisits keep their order."""
    steps = np.arange(len(path) - 1)
    xy = path[:, ::-1].astype(np.float64)
    norm = Normalize(0, max(len(path) - 2, 1))
    segments = LineCollection(np.stack([xy[:-1], xy[1:]], axis=1), cmap=PATH_COLORMAP, norm=norm, linewidth=2.5)
    segments.set_array(steps)
    segments.set_zorder(5)
    axes.add_collection(segments)
    axes.scatter(xy[1:, 0], xy[1:, 1], c=steps, cmap=PATH_COLORMAP, norm=norm, s=18, zorder=5)
    axes.plot([], [], color=PATH_COLORMAP(0.8), linewidth=2.5, marker="o", label=f"agent path ({len(steps)} steps)")
    figure.colorbar(segments, ax=axes, fraction=0.046, pad=0.03, label="step")


def _draw_options(axes, path: np.ndarray, options: np.ndarray) -> None:
    """Penetration and Boost activations from int[T] executed options, with their step numbers."""
    for option, (label, marker, color) in OPTION_STYLES.items():
        steps = np.flatnonzero(options == option)
        if not len(steps):
            continue
        # at the cell where the step began (where the agent chose the option), nudged apart per option
        cells = path[steps] + np.array([0.0, OPTION_NUDGE[option]])
        _mark(axes, cells, f"{label} activated ({len(steps)})", marker, color, 130, zorder=7)
        # one label per cell, listing every step the option was chosen there
        for row, col in np.unique(cells, axis=0):
            at_cell = steps[np.all(cells == (row, col), axis=1)]
            text = "t=" + ",".join(str(step) for step in at_cell)
            axes.annotate(text, (col, row), fontsize=7, color=color, **OPTION_LABELS[option], **LABEL_STYLE)


def render_heatmap(
    walls: np.ndarray,
    counts: np.ndarray,
    path_to_png: str | Path,
    title: str = "",
    optimal_path: np.ndarray | None = None,
    oracle_path=None,
) -> Path:
    """Draw a visitation heatmap (white = never, red = often) over bool[H, W] walls and write it as a PNG.

    counts: number[H, W] visits per cell; optimal_path: optional int[K, 2] cells of the shortest path without
    options, marked with triangles; oracle_path: an optional `oracle.OraclePath` (the fewest decision steps with
    options), its cells after each step marked with green dots and its activations with the options' markers.
    """
    walls = np.asarray(walls, bool)
    figure, axes = _new_axes(walls, title)
    cmap = HEAT_COLORMAP.with_extremes(bad=WALL_COLOR)
    visits = np.ma.masked_array(np.asarray(counts, np.float64), mask=walls)
    image = axes.imshow(visits, cmap=cmap, vmin=0, vmax=max(float(visits.max() or 0), 1.0), interpolation="nearest")
    figure.colorbar(image, ax=axes, fraction=0.046, pad=0.03, label="visits")
    if optimal_path is not None and len(optimal_path):
        cells = np.asarray(optimal_path)  # the argument shares the name of the function below
        axes.plot(cells[:, 1], cells[:, 0], color="tab:blue", linewidth=1.0, alpha=0.6)
        label = f"optimal path ({len(cells) - 1} steps)"
        axes.scatter(
            cells[:, 1], cells[:, 0], s=45, marker="^", color="tab:blue", edgecolor="white", zorder=5, label=label
        )
        for text, (row, col) in (("S", cells[0]), ("G", cells[-1])):
            axes.annotate(text, (col, row), xytext=(-9, 5), fontsize=10, color="tab:blue", **LABEL_STYLE)
    if oracle_path is not None:
        cells = np.asarray(oracle_path.cells)
        options = np.asarray(oracle_path.options)
        axes.plot(cells[:, 1], cells[:, 0], color="tab:green", linewidth=1.0, alpha=0.7, linestyle="--")
        uses = ", ".join(f"{int((options == o).sum())} {OPTION_STYLES[o][0].lower()}" for o in sorted(OPTION_STYLES))
        label = f"oracle path ({oracle_path.steps} steps: {uses})"
        axes.scatter(
            cells[:, 1], cells[:, 0], s=30, marker="o", color="tab:green", edgecolor="white", zorder=6, label=label
        )
        for option, (name, marker, color) in OPTION_STYLES.items():
            chosen = cells[:-1][options == option]
            if len(chosen):
                _mark(axes, chosen, f"oracle {name.lower()}", marker, color, 90, zorder=7)
    if optimal_path is not None or oracle_path is not None:
        axes.legend(loc="upper center", bbox_to_anchor=(0.5, -0.02), fontsize=8, frameon=False)
    return _save_atomically(figure, path_to_png)


def record_episode(env, params: EnvParams, policy: Policy, key: jax.Array, max_steps: int | None = None) -> dict:
    """Run one episode (jitted step, host loop) until it terminates, truncates or reaches max_steps.

    `step_env` (no auto-reset) is used so the last state is the finished episode's, not a fresh one.
    Returns numpy arrays: path int[T + 1, 2], options int[T] (executed), requested_options int[T],
    waypoints int[T, 2], background int[T + 1, N, 2], rewards float[T], walls bool[H, W], start, goal
    int[2], terminated, truncated, and the env's per-episode metrics (success, time_to_goal, ...).
    """
    max_steps = int(params.horizon) if max_steps is None else max_steps
    # jit the class's functions with env static: jax then reuses the compile across calls (a bound method
    # is a new object every time, so jax.jit(env.step_env) would compile again on every episode)
    step = functools.partial(jax.jit(type(env).step_env, static_argnums=0), env)
    key, reset_key = jax.random.split(key)
    obs, state = jax.jit(type(env).reset, static_argnums=0)(env, reset_key, params)
    positions, backgrounds = [np.asarray(state.agent_pos)], [np.asarray(state.background_pos)]
    used, requested, waypoints, rewards = [np.asarray(state.options_used)], [], [], []
    info, terminated, truncated = {}, False, False
    for _ in range(max_steps):
        key, policy_key, step_key = jax.random.split(key, 3)
        option, heading = policy(policy_key, obs, state)
        waypoints.append(np.asarray(state.waypoints[0]))
        obs, state, reward, terminated, truncated, info = step(step_key, state, (option, heading), params)
        used.append(np.asarray(state.options_used))
        requested.append(int(option))
        rewards.append(float(reward))
        positions.append(np.asarray(state.agent_pos))
        backgrounds.append(np.asarray(state.background_pos))
        if bool(terminated) or bool(truncated):
            break
    return {
        "path": np.stack(positions),
        "options": executed_options(np.stack(used)),
        "requested_options": np.asarray(requested, np.int32),
        "waypoints": np.asarray(waypoints, np.int32).reshape(-1, 2),
        "background": np.stack(backgrounds),
        "rewards": np.asarray(rewards, np.float32),
        "walls": np.asarray(params.walls[int(state.layout)]),
        "start": np.asarray(positions[0]),
        "goal": np.asarray(state.goal),
        "terminated": np.asarray(terminated),
        "truncated": np.asarray(truncated),
        **{name: np.asarray(value) for name, value in info.items()},
    }


def executed_options(options_used: np.ndarray) -> np.ndarray:
    """int32[T] option that ran at each step, from int[T + 1, 2] activation counters (Penetration, Boost) before
    the first step and after each: a masked request runs as NoOp, so what ran is read off the counters."""
    activated = np.diff(np.asarray(options_used), axis=0)
    return np.where(activated[:, 0] > 0, PENETRATION, np.where(activated[:, 1] > 0, BOOST, NOOP)).astype(np.int32)


def make_rollout(env, policy: Policy, num_envs: int, num_steps: int, accumulate: Callable, initial) -> Callable:
    """A jitted run(key, params) -> total: num_envs auto-resetting envs stepped num_steps times under policy.

    Every step folds in `total = accumulate(total, state, done, info)` (state: the batched pre-step
    state, done: bool[num_envs] terminated | truncated, info: the step's batched info), so only the
    running total is carried, never per-step arrays. One compile serves every params of equal shapes.
    """
    reset = jax.vmap(env.reset, in_axes=(0, None))
    step = jax.vmap(env.step, in_axes=(0, 0, 0, None))
    act = jax.vmap(policy)

    def run(key: jax.Array, params: EnvParams):
        reset_key, scan_key = jax.random.split(key)
        obs, state = reset(jax.random.split(reset_key, num_envs), params)

        def body(carry, step_key):
            obs, state, total = carry
            policy_keys, env_keys = jnp.split(jax.random.split(step_key, 2 * num_envs), 2)
            next_obs, next_state, _, terminated, truncated, info = step(
                env_keys, state, act(policy_keys, obs, state), params
            )
            return (next_obs, next_state, accumulate(total, state, terminated | truncated, info)), None

        (_, _, total), _ = jax.lax.scan(body, (obs, state, initial), jax.random.split(scan_key, num_steps))
        return total

    return jax.jit(run)


def visitation_counts(
    env, params: EnvParams, policy: Policy, key: jax.Array, num_envs: int, num_steps: int
) -> np.ndarray:
    """Cells the agent stands on, int32[L, H, W], over num_envs auto-resetting envs for num_steps steps.

    Each step counts the pre-step cell of every env, so the counts sum to num_envs * num_steps (a goal
    cell stays at 0: reaching it resets the env within the same step).
    """

    def count(counts, state, done, info):
        return counts.at[state.layout, state.agent_pos[:, 0], state.agent_pos[:, 1]].add(1)

    initial = jnp.zeros(params.walls.shape, jnp.int32)
    return np.asarray(make_rollout(env, policy, num_envs, num_steps, count, initial)(key, params))


def optimal_path(params: EnvParams, layout: int, start, goal) -> np.ndarray:
    """The planner's static shortest path from start to goal, int[K, 2] (K = distance + 1), from next_hop.

    Raises ValueError when the goal is unreachable from start.
    """
    width = params.walls.shape[2]
    goal_cell = int(goal[0]) * width + int(goal[1])
    next_hop = np.asarray(params.next_hop[layout, goal_cell])  # int16[C]: one goal's row only
    cell = int(start[0]) * width + int(start[1])
    cells = [cell]
    while cell != goal_cell:
        following = int(next_hop[cell])
        if following == cell or len(cells) > next_hop.size:  # next_hop maps a cell with no path to itself
            raise ValueError(f"goal {tuple(goal)} is unreachable from {tuple(start)} in layout {layout}")
        cell = following
        cells.append(cell)
    return np.stack(np.divmod(np.asarray(cells), width), axis=-1)


def render_branches(
    walls: np.ndarray,
    branches: list[tuple[str, np.ndarray, np.ndarray]],
    origin: np.ndarray,
    goal: np.ndarray,
    *,
    path_to_png: str | Path,
    title: str = "",
) -> Path:
    """Paths that leave the same cell under different interventions (experiments.modes), one colour each.

    branches: (legend label, path int[T + 1, 2] cells, options int[T] executed a_d) per branch; origin, goal int[2].
    Each path is nudged by a small offset of its own so that branches sharing cells stay visible side by side.
    """
    walls = np.asarray(walls, bool)
    figure, axes = _new_axes(walls, title)
    axes.imshow(walls, cmap=ListedColormap(["white", WALL_COLOR]), vmin=0, vmax=1, interpolation="nearest")
    for index, (label, path, options) in enumerate(branches):
        nudge = 0.5 * (index / max(len(branches) - 1, 1) - 0.5)
        xy = np.asarray(path)[:, ::-1].astype(np.float64) + nudge
        color = matplotlib.colormaps["tab10" if len(branches) <= 10 else "tab20"](index % 20)
        axes.plot(xy[:, 0], xy[:, 1], color=color, linewidth=1.8, marker="o", markersize=3, label=label, zorder=5)
        for option, (_, marker, _) in OPTION_STYLES.items():
            steps = np.flatnonzero(np.asarray(options) == option)
            axes.scatter(xy[steps, 0], xy[steps, 1], marker=marker, s=60, color=color, edgecolor="black", zorder=7)
    for label, marker, _ in OPTION_STYLES.values():  # legend entries for the activation markers
        axes.scatter([], [], marker=marker, s=60, color="white", edgecolor="black", label=f"{label} activated")
    _mark(axes, np.asarray(origin)[None], "branch point", "s", "tab:green", 220, zorder=8)
    _mark(axes, np.asarray(goal)[None], "goal", "*", "tab:red", 320, zorder=8)
    axes.legend(loc="upper center", bbox_to_anchor=(0.5, -0.02), ncol=4, fontsize=7, frameon=False)
    return _save_atomically(figure, path_to_png)
