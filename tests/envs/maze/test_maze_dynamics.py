"""Exact scripted dynamics of the maze on tiny hand-written maps: every rule of the env."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from maze_helpers import DOWN, LEFT, RIGHT, UP, positions, scripted

import envs_jax.maze as maze
from envs_jax.maze import dynamics

pytestmark = pytest.mark.timeout(300)

NOOP, PEN, BOOST = maze.NOOP, maze.PENETRATION, maze.BOOST


@pytest.mark.parametrize(
    "heading, expected",
    [
        ((0.0, 1.0), 0),  # up
        ((0.2, -0.9), 1),  # down
        ((-0.7, 0.3), 2),  # left
        ((0.9, 0.1), 3),  # right
        ((0.5, 0.5), 3),  # tie |x| == |y|: horizontal, x >= 0 -> right
        ((-0.5, 0.5), 2),  # tie -> left
        ((0.0, 0.0), 3),  # no heading -> right
        ((0.0, -5.0), 1),  # clipped first
    ],
)
def test_heading_to_direction(heading, expected):
    assert int(dynamics.heading_to_direction(jnp.array(heading))) == expected


def test_plain_moves_walls_and_edges_collide():
    env, params = maze.from_ascii(["S.#", "...", "..G"])
    out = scripted(env, params, [(NOOP, UP), (NOOP, RIGHT), (NOOP, RIGHT), (NOOP, DOWN), (NOOP, LEFT)])
    assert positions(out) == [(0, 0), (0, 1), (0, 1), (1, 1), (1, 0)]
    assert [int(o[1].collisions) for o in out] == [1, 1, 2, 2, 2]  # map edge, then wall
    assert not any(bool(o[3]) for o in out)


def test_boost_moves_twice_for_two_steps_and_spends_budget():
    env, params = maze.from_ascii(["S......G"])
    out = scripted(env, params, [(BOOST, RIGHT), (NOOP, RIGHT), (NOOP, RIGHT)])
    assert positions(out) == [(0, 2), (0, 4), (0, 5)]
    assert [o[1].option_budget.tolist() for o in out] == [[2, 1]] * 3
    assert [o[1].option_timer.tolist() for o in out] == [[0, 1], [0, 0], [0, 0]]
    assert int(out[-1][1].collisions) == 0


def test_boost_checks_collision_after_each_sub_move():
    env, params = maze.from_ascii(["S.#..G", "......"])
    (out,) = scripted(env, params, [(BOOST, RIGHT)])
    assert positions([out]) == [(0, 1)]  # first sub-move done, second hit the wall
    assert int(out[1].collisions) == 1
    env, params = maze.from_ascii(["S#...G", "......"])
    (out,) = scripted(env, params, [(BOOST, RIGHT)])
    assert positions([out]) == [(0, 0)]  # a blocked first sub-move ends the step: one collision only
    assert int(out[1].collisions) == 1


def test_boost_stops_on_the_goal():
    env, params = maze.from_ascii(["SG..."])
    (out,) = scripted(env, params, [(BOOST, RIGHT)])
    assert positions([out]) == [(0, 1)] and bool(out[3])


def test_penetration_enters_and_leaves_a_wall():
    env, params = maze.from_ascii(["S#..G", "....."])
    out = scripted(env, params, [(PEN, RIGHT), (NOOP, RIGHT)])
    assert positions(out) == [(0, 1), (0, 2)]
    assert [int(o[1].collisions) for o in out] == [0, 0]
    assert float(out[0][0]["vector"][maze.VECTOR_FEATURES.index("inside_wall")]) == 1.0
    assert float(out[1][0]["vector"][maze.VECTOR_FEATURES.index("inside_wall")]) == 0.0
    # once expired, walls block again
    env, params = maze.from_ascii(["S#.#G", "....."])
    out = scripted(env, params, [(PEN, RIGHT), (NOOP, RIGHT), (NOOP, RIGHT)])
    assert positions(out) == [(0, 1), (0, 2), (0, 2)]
    assert int(out[-1][1].collisions) == 1


def test_penetration_expiring_inside_a_wall_relocates_to_the_nearest_free_cell():
    # (0, 2) is a wall when Penetration expires; (0, 3) and (1, 2) are both 1 step away: lower row wins
    env, params = maze.from_ascii(["S##.", "....", "...G"])
    out = scripted(env, params, [(PEN, RIGHT), (NOOP, RIGHT)])
    assert positions(out) == [(0, 1), (0, 3)]
    # with (0, 3) held by a background agent, the next nearest free cell is taken
    env, params = maze.from_ascii(["S##B", "....", "...G"])
    hold = [[[0, 3]], [[0, 3]]]
    out = scripted(env, params, [(PEN, RIGHT), (NOOP, RIGHT)], background_targets=hold)
    assert positions(out) == [(0, 1), (1, 2)]


def test_nearest_free_cell_rule():
    blocked = jnp.array([[1, 1, 0], [1, 1, 1], [0, 1, 1]], dtype=bool)
    assert dynamics.nearest_free_cell(jnp.array([1, 1]), blocked).tolist() == [0, 2]  # tie: lower row
    assert dynamics.nearest_free_cell(jnp.array([2, 2]), blocked).tolist() == [0, 2]  # tie: lower row
    assert dynamics.nearest_free_cell(jnp.array([2, 1]), blocked).tolist() == [2, 0]  # 1 step against 3
    assert dynamics.nearest_free_cell(jnp.array([1, 1]), jnp.ones((3, 3), bool)).tolist() == [1, 1]


def test_env_relocation_matches_the_nearest_free_cell_rule():
    walls = np.array([[0, 1, 1, 1, 0], [1, 1, 1, 1, 1], [0, 1, 1, 1, 1], [0, 0, 0, 1, 0]], dtype=bool)
    env, params = maze.from_walls(walls, min_start_goal_distance=1)

    for r in range(walls.shape[0]):
        for c in range(walls.shape[1]):
            got = env._nearest_free_cell(jnp.array([r, c]), jnp.zeros((0, 2), jnp.int32), 0, params)
            want = dynamics.nearest_free_cell(jnp.array([r, c]), jnp.asarray(walls))
            assert got.tolist() == want.tolist(), (r, c)


def test_penetration_never_leaves_the_map_nor_enters_an_agent():
    env, params = maze.from_ascii(["SB..", "#...", "...G"])
    actions = [(PEN, RIGHT), (NOOP, DOWN), (PEN, UP)]
    out = scripted(env, params, actions, background_targets=[[[0, 1]]] * 3)
    assert [int(o[1].collisions) for o in out] == [1, 1, 2]  # the agent blocks; the wall is entered; the edge
    assert bool(out[1][1].visited[1, 0])  # it stood in the wall (1, 0) ...
    # ... and, expiring there, was put back on (0, 0): nearest with (1, 1) and (2, 0), lowest row first
    assert positions(out) == [(0, 0), (0, 0), (0, 0)]


def test_option_masking_by_duration_and_budget_and_invalid_choice_is_noop():
    env, params = maze.from_ascii(["S.........", "..........", ".........G"], option_budget=2, option_duration=2)
    actions = [(BOOST, DOWN), (BOOST, UP), (NOOP, DOWN), (BOOST, UP), (NOOP, RIGHT), (BOOST, RIGHT)]
    out = scripted(env, params, actions)
    masks = [o[0]["action_mask"].tolist() for o in out]
    assert masks == [
        [True, True, False],  # Boost active (its second step comes next)
        [True, True, True],  # the second step of the Boost was spent; the invalid request did nothing
        [True, True, True],
        [True, True, False],
        [True, True, False],  # budget spent
        [True, True, False],
    ]
    assert [o[1].option_budget.tolist() for o in out] == [[2, 1], [2, 1], [2, 1], [2, 0], [2, 0], [2, 0]]
    assert int(out[-1][1].invalid_options) == 2
    assert int(out[-1][1].options_used[1]) == 2
    # the invalid Boost of step 2 ran as NoOp; the active Boost's second step still moves twice
    assert positions(out)[:3] == [(2, 0), (0, 0), (1, 0)]


def test_rewards_of_each_kind():
    defaults = maze.EnvParams.__dataclass_fields__
    step, way, coll = (defaults[k].default for k in ("step_penalty", "waypoint_reward", "collision_penalty"))
    goal, pen_cost, boost_cost = (defaults[k].default for k in ("goal_reward", "penetration_cost", "boost_cost"))
    env, params = maze.from_ascii(["S#..G", "....."])
    out = scripted(env, params, [(NOOP, UP), (NOOP, DOWN), (BOOST, RIGHT), (NOOP, UP), (NOOP, RIGHT), (NOOP, RIGHT)])
    np.testing.assert_allclose(
        [float(o[2]) for o in out],
        [
            -step - coll,  # map edge
            -step + way,  # onto the planned path (0, 0) -> (1, 0)
            -step + 2 * way - boost_cost,  # two sub-moves along the path
            -step + way - coll,  # the Boost's second step: up onto the path, then into the map edge
            -step + way,
            -step + way + goal,  # reaching the goal
        ],
        rtol=1e-6,
    )
    assert positions(out) == [(0, 0), (1, 0), (1, 2), (0, 2), (0, 3), (0, 4)]
    assert bool(out[-1][3]) and int(out[-1][5]["time_to_goal"]) == 6
    # Penetration: its cost, and a waypoint planned out of the wall cell
    env, params = maze.from_ascii(["S#G", "..."])
    out = scripted(env, params, [(PEN, RIGHT), (NOOP, RIGHT)])
    np.testing.assert_allclose([float(o[2]) for o in out], [-step - pen_cost, -step + way + goal], rtol=1e-6)
    assert positions(out) == [(0, 1), (0, 2)] and bool(out[-1][3])


def test_a_background_agent_in_the_way_costs_the_blocked_penalty_a_wall_the_collision_penalty():
    env, params = maze.from_ascii(["SB..", "#...", "...G"], collision_penalty=0.1, blocked_penalty=0.3)
    step = float(params.step_penalty)
    out = scripted(env, params, [(NOOP, RIGHT), (NOOP, DOWN), (BOOST, RIGHT)], background_targets=[[[0, 1]]] * 3)
    # the agent holds (0, 1); the wall (1, 0); the Boost's first sub-move is stopped by the agent, so no second
    assert [int(o[5]["blocked_moves"]) for o in out] == [1, 1, 2] and int(out[-1][5]["collisions"]) == 3
    np.testing.assert_allclose(
        [float(o[2]) for o in out], [-step - 0.3, -step - 0.1, -step - 0.3 - params.boost_cost], rtol=1e-6
    )
    env, params = maze.from_ascii(["S.B.", "....", "...G"], blocked_penalty=0.3)  # Boost's second sub-move blocked
    out = scripted(env, params, [(BOOST, RIGHT)], background_targets=[[[0, 2]]])
    assert positions(out) == [(0, 1)] and int(out[0][1].collisions) == 1 == int(out[0][5]["blocked_moves"])
    paid = params.waypoint_reward * int(out[0][1].waypoints_reached)
    np.testing.assert_allclose(float(out[0][2]), -step + paid - 0.3 - params.boost_cost, rtol=1e-6)


def test_truncation_at_the_horizon_and_auto_reset():
    env, params = maze.from_ascii(["S...", "....", "...G"], horizon=5)
    _, state = env.reset(jax.random.PRNGKey(0), params)
    step = jax.jit(env.step)
    key = jax.random.PRNGKey(1)
    for t in range(5):
        key, sub = jax.random.split(key)
        obs, state, reward, terminated, truncated, info = step(sub, state, (jnp.int32(0), jnp.array(UP)), params)
        assert bool(truncated) == (t == 4) and not bool(terminated)
    assert int(state.time) == 0 and state.agent_pos.tolist() == [0, 0]  # a fresh episode
    assert float(info["final_obs"]["vector"][maze.VECTOR_FEATURES.index("step_fraction")]) == 1.0
    assert float(obs["vector"][maze.VECTOR_FEATURES.index("step_fraction")]) == 0.0
    assert int(info["time_to_goal"]) == 5 and not bool(info["success"])
    assert int(info["collisions"]) == 5


def test_reaching_the_goal_terminates_with_metrics():
    env, params = maze.from_ascii(["S..", "##.", "..G"])
    out = scripted(env, params, [(NOOP, RIGHT), (NOOP, RIGHT), (NOOP, DOWN), (NOOP, DOWN)])
    info = out[-1][5]
    assert bool(out[-1][3]) and not bool(out[-1][4])
    assert int(info["time_to_goal"]) == 4 and bool(info["success"])
    np.testing.assert_allclose(float(info["coverage"]), 5 / 7)
    assert int(info["waypoints_reached"]) == 4


def test_observation_channels():
    env, params = maze.from_ascii(["S.#", "B..", "..G"], obs_radius=2)
    obs, state = env.reset(jax.random.PRNGKey(0), params)
    local = np.asarray(obs["local"])
    assert local.shape == (2, 5, 5)
    # the agent at (0, 0) sits at the window centre (2, 2); rows above the map read "outside"
    assert (local[0, :2] == -2.0).all() and (local[0, :, :2] == -2.0).all()
    assert local[0, 2, 4] == -1.0  # the wall at (0, 2)
    assert local[1, 3, 2] == 1.0 and local[1].sum() == 1.0  # the background agent at (1, 0)
    # planned path from (0,0) to (2,2): (0,1), (1,1), ... is drawn +1 and starts at the centre
    assert local[0, 2, 2] == 1.0 and local[0, 2, 3] == 1.0
    vec = np.asarray(obs["vector"])
    names = maze.VECTOR_FEATURES
    assert (vec[names.index("waypoint_dx")], vec[names.index("waypoint_dy")]) == (1.0, 0.0)
    assert vec[names.index("penetration_budget")] == 1.0 and vec[names.index("step_fraction")] == 0.0


def test_soft_rule_closed_form_cases():
    resolve = jax.jit(dynamics.resolve_soft)
    pos = jnp.array([[0, 0], [0, 1]])
    # swap: both stay
    new, moved = resolve(pos, jnp.array([[0, 1], [0, 0]]), jnp.array([True, True]))
    assert new.tolist() == pos.tolist() and not moved.any()
    # train moving right: both move
    new, moved = resolve(pos, jnp.array([[0, 1], [0, 2]]), jnp.array([True, True]))
    assert new.tolist() == [[0, 1], [0, 2]]
    # leader blocked: the follower stays too (cascade)
    new, moved = resolve(pos, jnp.array([[0, 1], [0, 2]]), jnp.array([True, False]))
    assert new.tolist() == pos.tolist()
    # three into one cell: the lowest index wins
    pos3 = jnp.array([[0, 1], [1, 0], [1, 2]])
    new, _ = resolve(pos3, jnp.array([[1, 1], [1, 1], [1, 1]]), jnp.array([True, True, True]))
    assert new.tolist() == [[1, 1], [1, 0], [1, 2]]
    # 2x2 rotation of four moves
    pos4 = jnp.array([[0, 0], [0, 1], [1, 1], [1, 0]])
    new, moved = resolve(pos4, jnp.roll(pos4, -1, axis=0), jnp.ones(4, bool))
    assert new.tolist() == jnp.roll(pos4, -1, axis=0).tolist() and moved.all()


def _episode_return(env, params, actions, gamma):
    out = scripted(env, params, actions)
    assert bool(out[-1][3]), "the scripted episode must reach the goal"
    return sum(gamma**t * float(o[2]) for t, o in enumerate(out))


@pytest.mark.parametrize("gamma", [1.0, 0.99])
def test_default_rewards_make_boost_pay_on_a_corridor_and_penetration_at_a_chokepoint(gamma):
    env, params = maze.from_ascii(["S" + "." * 14 + "G"])
    follow = [(NOOP, RIGHT)] * 15
    boosted = [(BOOST, RIGHT), (NOOP, RIGHT), (BOOST, RIGHT), (NOOP, RIGHT)] + [(NOOP, RIGHT)] * 7
    assert _episode_return(env, params, boosted, gamma) > _episode_return(env, params, follow, gamma)
    env, params = maze.from_ascii(["S#G", ".#.", ".#.", ".#.", "..."])
    detour = [(NOOP, DOWN)] * 4 + [(NOOP, RIGHT)] * 2 + [(NOOP, UP)] * 4
    through = [(PEN, RIGHT), (NOOP, RIGHT)]
    assert _episode_return(env, params, through, gamma) > _episode_return(env, params, detour, gamma)
    # and an option used where it does not help costs: Penetration on the corridor
    env, params = maze.from_ascii(["S" + "." * 14 + "G"])
    wasted = [(PEN, RIGHT)] + [(NOOP, RIGHT)] * 14
    assert _episode_return(env, params, wasted, gamma) < _episode_return(env, params, follow, gamma)
