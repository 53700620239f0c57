"""The waypoint planner: static shortest paths, and the cost of visible background agents on Hard."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs_jax.maze as maze
from envs_jax.maze import planner

pytestmark = pytest.mark.timeout(300)


def first_waypoint(rows, **options):
    env, params = maze.from_ascii(rows, **options)
    obs, state = env.reset(jax.random.PRNGKey(0), params)
    return tuple(int(v) for v in state.waypoints[0]), obs


def test_static_waypoint_breaks_ties_in_direction_order():
    # two shortest routes of length 5; "down" comes before "right"
    assert first_waypoint(["S...", ".##.", "...G"])[0] == (1, 0)


@pytest.mark.parametrize("sweeps", [0, 12])
def test_a_visible_agent_on_the_path_turns_the_plan_to_an_equal_route(sweeps):
    waypoint, obs = first_waypoint(["S...", ".##.", ".B.G"], planner_sweeps=sweeps)
    assert waypoint == (0, 1)
    names = maze.VECTOR_FEATURES
    vector = np.asarray(obs["vector"])
    assert (vector[names.index("waypoint_dx")], vector[names.index("waypoint_dy")]) == (1.0, 0.0)


def test_bellman_ford_planner_weighs_a_long_detour_against_the_agent_cost():
    # through the agent: 4 steps + its cost; around: 8 steps
    rows = ["S.B.G", ".###.", "....."]
    assert first_waypoint(rows, planner_sweeps=12, agent_path_cost=3.0)[0] == (0, 1)
    assert first_waypoint(rows, planner_sweeps=12, agent_path_cost=5.0)[0] == (1, 0)


def test_deviation_planner_goes_through_when_no_equal_route_exists():
    # the one-step-deviation plan only switches among routes that leave at the first step; on a grid
    # every other route is at least 2 longer, which is no better than stepping back, so it goes through
    rows = ["S.B.G", ".###.", "....."]
    assert first_waypoint(rows, agent_path_cost=5.0)[0] == (0, 1)


def test_an_agent_out_of_sight_does_not_change_the_plan():
    rows = ["S" + "." * 9, "." + "#" * 8 + ".", "." * 8 + "BG"]
    # the agent at (2, 8) is 8 columns away: beyond obs_radius 5, so it is not seen
    assert first_waypoint(rows, obs_radius=5)[0] == (1, 0)
    assert first_waypoint(rows, obs_radius=5, num_background_agents=1)[0] == (1, 0)


def test_deviation_plan_equals_the_static_plan_without_visible_agents():
    env, params = maze.make("hard")
    _, static_params = maze.make("hard", num_background_agents=0)  # the same layouts, 20-step drawings
    _, states = jax.jit(jax.vmap(env.reset, (0, None)))(jax.random.split(jax.random.PRNGKey(0), 512), params)
    far = jnp.full((512, 8, 2), -100, jnp.int32)  # background agents out of sight
    deviation = jax.jit(jax.vmap(lambda s, bg: planner.deviation_plan(params, s.layout, s.agent_pos, s.goal, bg, 5)))
    static = jax.jit(jax.vmap(lambda s: planner.static_plan(static_params, s.layout, s.agent_pos, s.goal, 5)))
    (waypoints, drawing), (static_waypoints, static_drawing) = deviation(states, far), static(states)
    np.testing.assert_array_equal(np.asarray(waypoints), np.asarray(static_waypoints))
    np.testing.assert_array_equal(np.asarray(drawing), np.asarray(static_drawing))


def test_window_bellman_ford_matches_a_dijkstra_reference():
    """With enough sweeps the window field equals Dijkstra's cost-aware distances inside the window
    (the ring holds static distances, as the planner documents)."""
    env, params = maze.make("hard", planner_sweeps=121)
    _, states = jax.jit(jax.vmap(env.reset, (0, None)))(jax.random.split(jax.random.PRNGKey(1), 8), params)
    window_field = jax.jit(
        lambda s: planner.window_field(params, s.layout, s.agent_pos, s.goal, s.background_pos, 5, 121)
    )
    for k in range(8):
        state = jax.tree.map(lambda x, k=k: x[k], states)
        field, cost = window_field(state)
        field, cost = np.asarray(field), np.asarray(cost)
        expected = _dijkstra_window(field, cost, state)
        inner = slice(1, -1)
        np.testing.assert_allclose(field[inner, inner], expected[inner, inner], err_msg=f"state {k}")


def _dijkstra_window(field0, cost, state):
    """Reference: sources are the ring's static values and the goal (0); entering a cell adds its cost."""
    import heapq

    size = field0.shape[0]
    big = planner.INFINITE_COST
    dist = np.full((size, size), big)
    heap = []
    goal = np.asarray(state.goal - state.agent_pos) + size // 2
    for i in range(size):
        for j in range(size):
            ring = i in (0, size - 1) or j in (0, size - 1)
            if (ring and field0[i, j] < big) or (tuple(goal) == (i, j) and cost[i, j] < big):
                dist[i, j] = field0[i, j] if ring else 0.0
                heapq.heappush(heap, (dist[i, j], i, j))
    while heap:
        d, i, j = heapq.heappop(heap)
        if d > dist[i, j]:
            continue
        for di, dj in ((-1, 0), (1, 0), (0, -1), (0, 1)):
            ni, nj = i + di, j + dj
            if 0 < ni < size - 1 and 0 < nj < size - 1 and cost[ni, nj] < big and (ni, nj) != tuple(goal):
                # moving from (ni, nj) into (i, j) costs cost[i, j]
                nd = d + cost[i, j]
                if cost[i, j] < big and nd < dist[ni, nj]:
                    dist[ni, nj] = nd
                    heapq.heappush(heap, (nd, ni, nj))
    return dist
