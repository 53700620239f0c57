"""Pictures, episode recording, visitation counts and optimal paths of envs_jax.maze.render."""

from __future__ import annotations

import struct

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs_jax.maze as maze
from envs_jax.maze import render

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
# S at (0, 0), G at (2, 4); both shortest paths are 6 moves, and the planner's tie rule (up, down, left,
# right) goes down first: (0,0) (1,0) (2,0) (2,1) (2,2) (2,3) (2,4). 12 free cells.
SMALL_MAP = ["S....", ".###.", "....G"]
SMALL_PATH = [[0, 0], [1, 0], [2, 0], [2, 1], [2, 2], [2, 3], [2, 4]]


def waypoint_follower(key, obs, state):
    return jnp.int32(maze.NOOP), obs["vector"][0:2]


def always_boost(key, obs, state):
    return jnp.int32(maze.BOOST), obs["vector"][0:2]


def push_up(key, obs, state):
    return jnp.int32(maze.NOOP), jnp.array([0.0, 1.0])


def random_policy(key, obs, state):
    option_key, heading_key = jax.random.split(key)
    option = jax.random.categorical(option_key, jnp.where(obs["action_mask"], 0.0, -jnp.inf))
    return option.astype(jnp.int32), jax.random.uniform(heading_key, (2,), minval=-1.0, maxval=1.0)


def assert_png(path, min_kilobytes: float = 5.0) -> tuple[int, int]:
    """Check the file is a PNG of some substance; returns its (width, height) from the IHDR chunk."""
    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC
    assert len(data) > min_kilobytes * 1024
    width, height = struct.unpack(">II", data[16:24])
    assert width > 300 and height > 300
    return width, height


def test_render_episode_writes_a_png_with_every_layer(tmp_path):
    walls = np.zeros((6, 6), bool)
    walls[2, 1:5] = True
    path = np.array([[0, 0], [0, 1], [0, 3], [1, 3], [2, 3], [3, 3], [4, 3], [5, 3], [5, 5]])
    options = np.array([0, 2, 1, 0, 0, 0, 0, 2])  # Boost at steps 1 and 7, Penetration at step 2
    waypoints = path[1:]
    background = np.stack([np.array([[5, 0], [4, 5]]) + [[0, 0], [-min(t, 3), 0]] for t in range(len(path))])
    written = render.render_episode(
        walls,
        path,
        goal=path[-1],
        start=path[0],
        options=options,
        waypoints=waypoints,
        background=background,
        path_to_png=tmp_path / "nested" / "episode.png",
        title="every layer",
    )
    assert written == tmp_path / "nested" / "episode.png"
    assert_png(written)
    assert sorted(p.name for p in written.parent.iterdir()) == ["episode.png"]  # no temporary file left over


def test_render_episode_without_optional_layers(tmp_path):
    walls = np.zeros((4, 4), bool)
    path = np.array([[0, 0], [0, 1], [1, 1]])
    written = render.render_episode(walls, path, path[-1], path[0], None, path_to_png=tmp_path / "bare.png")
    assert_png(written)


def test_render_heatmap_writes_a_png(tmp_path):
    walls = np.zeros((8, 8), bool)
    walls[3, :6] = True
    counts = np.arange(64).reshape(8, 8) * ~walls
    optimal = np.array([[0, 7], [1, 7], [2, 7], [3, 7], [4, 7]])
    written = render.render_heatmap(walls, counts, tmp_path / "heat.png", title="heat", optimal_path=optimal)
    assert_png(written)
    assert_png(render.render_heatmap(walls, np.zeros((8, 8)), tmp_path / "empty.png"))


@pytest.mark.timeout(300)
def test_record_episode_of_the_waypoint_follower_takes_the_shortest_path():
    env, params = maze.from_ascii(SMALL_MAP)
    episode = render.record_episode(env, params, waypoint_follower, jax.random.key(0))
    np.testing.assert_array_equal(episode["path"], SMALL_PATH)
    np.testing.assert_array_equal(episode["waypoints"], SMALL_PATH[1:])  # each step's waypoint is the next cell
    np.testing.assert_array_equal(episode["options"], np.zeros(6))
    assert episode["background"].shape == (7, 0, 2)
    assert bool(episode["terminated"]) and not bool(episode["truncated"])
    assert bool(episode["success"])
    assert int(episode["time_to_goal"]) == 6
    assert int(episode["collisions"]) == 0
    assert int(episode["waypoints_reached"]) == 6
    assert float(episode["coverage"]) == pytest.approx(7 / 12)
    np.testing.assert_array_equal(episode["start"], [0, 0])
    np.testing.assert_array_equal(episode["goal"], [2, 4])
    np.testing.assert_array_equal(episode["walls"], np.array([[c == "#" for c in row] for row in SMALL_MAP]))


@pytest.mark.timeout(300)
def test_record_episode_reports_executed_not_requested_options():
    # Boost lasts 2 steps (two sub-moves each): step 0 activates it, step 1's request is masked (active)
    # and runs as NoOp while still boosting, step 2 activates the second use and reaches the goal.
    env, params = maze.from_ascii(SMALL_MAP)
    episode = render.record_episode(env, params, always_boost, jax.random.key(0))
    np.testing.assert_array_equal(episode["path"], [[0, 0], [2, 0], [2, 2], [2, 4]])
    np.testing.assert_array_equal(episode["requested_options"], [2, 2, 2])
    np.testing.assert_array_equal(episode["options"], [2, 0, 2])
    assert int(episode["time_to_goal"]) == 3
    assert int(episode["boosts_used"]) == 2
    assert int(episode["invalid_options"]) == 1


@pytest.mark.timeout(300)
def test_record_episode_stops_at_truncation_with_the_pre_reset_state():
    env, params = maze.from_ascii(SMALL_MAP, horizon=5)
    episode = render.record_episode(env, params, push_up, jax.random.key(0))
    np.testing.assert_array_equal(episode["path"], np.zeros((6, 2)))  # the map edge blocks every move
    assert bool(episode["truncated"]) and not bool(episode["success"])
    assert int(episode["time_to_goal"]) == 5  # TTG is the horizon on failure
    assert int(episode["collisions"]) == 5
    assert len(render.record_episode(env, params, push_up, jax.random.key(0), max_steps=2)["options"]) == 2


@pytest.mark.timeout(300)
def test_visitation_counts_of_the_follower_are_exact():
    # 30 steps = 5 episodes of 6 moves; each move starts on one of the 6 path cells before the goal,
    # and the goal itself is never counted (the env resets within the step that reaches it).
    env, params = maze.from_ascii(SMALL_MAP)
    counts = render.visitation_counts(env, params, waypoint_follower, jax.random.key(1), num_envs=16, num_steps=30)
    expected = np.zeros((1, 3, 5), np.int64)
    for row, col in SMALL_PATH[:-1]:
        expected[0, row, col] = 16 * 5
    np.testing.assert_array_equal(counts, expected)


@pytest.mark.timeout(300)
def test_visitation_counts_of_a_random_policy_sum_to_the_steps_taken():
    env, params = maze.make("easy")
    counts = render.visitation_counts(env, params, random_policy, jax.random.key(2), num_envs=32, num_steps=40)
    assert counts.shape == params.walls.shape
    assert counts.sum() == 32 * 40
    assert np.all(counts >= 0)


def test_optimal_path_follows_next_hop_to_the_goal():
    env, params = maze.from_ascii(SMALL_MAP)
    np.testing.assert_array_equal(render.optimal_path(params, 0, (0, 0), (2, 4)), SMALL_PATH)
    with pytest.raises(ValueError, match="unreachable"):
        render.optimal_path(params, 0, (0, 0), (1, 1))  # a wall goal is reached from nowhere


def test_optimal_path_has_shortest_distance_plus_one_cells_on_every_easy_layout():
    env, params = maze.make("easy")
    walls = np.asarray(params.walls)
    distance = np.asarray(params.distance)
    width = walls.shape[2]
    rng = np.random.default_rng(0)
    for layout in range(walls.shape[0]):
        free = np.argwhere(~walls[layout])
        for start, goal in rng.choice(free, size=(5, 2)):
            cells = render.optimal_path(params, layout, start, goal)
            assert len(cells) == distance[layout, goal[0] * width + goal[1], start[0] * width + start[1]] + 1
            np.testing.assert_array_equal(cells[0], start)
            np.testing.assert_array_equal(cells[-1], goal)
            assert np.all(np.abs(np.diff(cells, axis=0)).sum(axis=1) == 1)  # one grid move per step
            assert not walls[layout][cells[:, 0], cells[:, 1]].any()
