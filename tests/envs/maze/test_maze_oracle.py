"""The option oracle: its move rules equal the env's, it equals an exhaustive search over the env's own steps on
hand maps, and its optimal paths replayed through the env reach the goal in exactly the oracle's time."""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from maze_helpers import scripted

import envs_jax.maze as maze
from envs_jax.maze import layouts, oracle, tables

pytestmark = pytest.mark.timeout(300)

HEADINGS = np.array([[0.0, 1.0], [0.0, -1.0], [-1.0, 0.0], [1.0, 0.0]], np.float32)  # up, down, left, right


def exhaustive_time(ascii_rows, depth):
    """The fewest steps to the goal of `from_ascii(ascii_rows)` over every sequence of the 12 actions of up to
    `depth` steps, each stepped by the env itself (vmapped over all 12^depth sequences); None if none reaches."""
    env, params = maze.from_ascii(ascii_rows)
    _, state = env.reset(jax.random.key(0), params)
    sequences = np.array(list(itertools.product(range(oracle.NUM_ACTIONS), repeat=depth)), np.int32)
    states = jax.tree.map(lambda x: jnp.broadcast_to(x, (len(sequences), *x.shape)), state)
    done = jnp.zeros(len(sequences), bool)
    step = jax.jit(jax.vmap(env.step_env, in_axes=(None, 0, 0, None)))
    for t in range(depth):
        option, direction = np.divmod(sequences[:, t], oracle.NUM_DIRECTIONS)
        _, states, _, terminated, _, _ = step(jax.random.key(t), states, (option, HEADINGS[direction]), params)
        done = done | terminated
        if bool(done.any()):
            return t + 1
    return None


def oracle_time_of(ascii_rows):
    parsed = layouts.parse_ascii(ascii_rows)
    width = parsed.walls.shape[1]
    graph = oracle.build_graph(parsed.walls, option_budget=2, option_duration=2)
    table = oracle.oracle_times(graph)
    return int(table[parsed.goal[0] * width + parsed.goal[1], parsed.start[0] * width + parsed.start[1]])


HAND_MAPS = {
    # Penetration through the single wall: 2 steps (in, out) against 6 around it
    "penetration": (["S#G", ".#.", "..."], 2, 6),
    # Boost along the corridor: three double moves for six cells
    "boost": (["S.....G"], 3, 6),
    # a wall three cells thick: Penetration then a Boost inside it ends in the wall at (0, 3), whose expiry
    # relocation puts the agent on the goal next to it: 2 steps, which no path without the relocation matches
    "relocation": (["S###G", ".###.", "....."], 2, 8),
    # nothing to gain: a plain turn
    "plain": (["S.", ".G"], 2, 2),
}


@pytest.mark.parametrize("name", sorted(HAND_MAPS))
def test_oracle_equals_an_exhaustive_search_over_the_env_steps(name):
    rows, expected, without_options = HAND_MAPS[name]
    parsed = layouts.parse_ascii(rows)
    width = parsed.walls.shape[1]
    distance = layouts.distance_table(parsed.walls)
    goal, start = parsed.goal[0] * width + parsed.goal[1], parsed.start[0] * width + parsed.start[1]
    assert distance[goal, start] == without_options
    assert oracle_time_of(rows) == expected
    assert exhaustive_time(rows, expected) == expected
    assert exhaustive_time(rows, expected - 1) is None  # nothing shorter exists


def test_the_relocation_maps_optimal_path_lands_on_the_goal_by_the_expiry_relocation():
    """Penetration, then a Boost whose second sub-move ends in the wall (0, 3) as Penetration expires: the
    relocation to the nearest free cell puts the agent on the goal, three columns on in a two-sub-move step."""
    walls = layouts.parse_ascii(HAND_MAPS["relocation"][0]).walls
    path = oracle.oracle_path(oracle.build_graph(walls, 2, 2), (0, 0), (0, 4))
    assert path.options == (maze.PENETRATION, maze.BOOST)
    assert path.cells == ((0, 0), (0, 1), (0, 4))


def test_move_rules_equal_the_env_transition_on_random_states():
    env, params = maze.make("medium", split="test")
    rng = np.random.default_rng(0)
    num = 4096
    layout = rng.integers(0, 10, num)
    walls = np.asarray(params.walls)
    free_cells = [np.argwhere(~w) for w in walls]
    pos = np.stack([free_cells[lay][rng.integers(len(free_cells[lay]))] for lay in layout]).astype(np.int32)
    # a quarter of the states inside a wall under an active Penetration (the cells the relocation acts on)
    in_wall = rng.random(num) < 0.25
    wall_cells = [np.argwhere(w) for w in walls]
    pos[in_wall] = np.stack([wall_cells[lay][rng.integers(len(wall_cells[lay]))] for lay in layout[in_wall]])
    budget = rng.integers(0, 3, (num, 2)).astype(np.int32)
    timer = rng.integers(0, 2, (num, 2)).astype(np.int32)
    timer[in_wall, 0] = 1
    goal = np.stack([free_cells[lay][rng.integers(len(free_cells[lay]))] for lay in layout]).astype(np.int32)
    # half of the goals one or two cells ahead, so the Boost's stop on the goal is exercised
    option = rng.integers(0, 3, num).astype(np.int32)
    direction = rng.integers(0, 4, num).astype(np.int32)
    near = rng.random(num) < 0.5
    ahead = pos + layouts.DIRECTIONS[direction] * rng.integers(1, 3, num)[:, None]
    inside = (ahead >= 0).all(1) & (ahead < 20).all(1)
    ahead_free = inside & ~walls[layout, np.clip(ahead[:, 0], 0, 19), np.clip(ahead[:, 1], 0, 19)]
    goal = np.where((near & ahead_free)[:, None], ahead, goal)

    _, template = env.reset(jax.random.key(0), params)
    states = jax.tree.map(lambda x: jnp.broadcast_to(x, (num, *x.shape)), template).replace(
        layout=jnp.asarray(layout, jnp.int32),
        agent_pos=jnp.asarray(pos),
        goal=jnp.asarray(goal),
        option_budget=jnp.asarray(budget),
        option_timer=jnp.asarray(timer),
    )
    step = jax.jit(jax.vmap(env.transition, in_axes=(None, 0, 0, None, None)))
    _, after, _, terminated, _, _ = step(
        jax.random.key(1), states, (option, HEADINGS[direction]), jnp.zeros((0, 2), jnp.int32), params
    )
    relocation = np.asarray(params.relocation_cells)[:, :, 0].astype(np.int64)
    for lay in range(10):
        rows = layout == lay
        first, final, new_budget, new_timer = oracle.move_rules(
            walls[lay],
            relocation[lay],
            pos[rows],
            budget[rows],
            timer[rows],
            option[rows],
            direction[rows],
            2,
            goal=goal[rows],
        )
        np.testing.assert_array_equal(final, np.asarray(after.agent_pos)[rows])
        np.testing.assert_array_equal(new_budget, np.asarray(after.option_budget)[rows])
        np.testing.assert_array_equal(new_timer, np.asarray(after.option_timer)[rows])
        np.testing.assert_array_equal(np.all(final == goal[rows], -1), np.asarray(terminated)[rows])
    assert in_wall.sum() > 500 and near.sum() > 1000


@pytest.mark.parametrize("difficulty", ["medium", "hard"])
def test_oracle_paths_replayed_through_the_env_reach_the_goal_in_the_oracle_time(difficulty):
    walls = layouts.layout_splits(difficulty)["test"][:3]
    env, params = maze.from_walls(walls)  # static: no background agents
    _, template = env.reset(jax.random.key(0), params)
    rng = np.random.default_rng(1)
    checked = 0
    for lay in range(3):
        graph = oracle.build_graph(walls[lay], 2, 2)
        table = oracle.oracle_times(graph)
        free = np.argwhere(~walls[lay])
        for _ in range(8):
            start, goal = (tuple(int(v) for v in free[i]) for i in rng.choice(len(free), 2, replace=False))
            path = oracle.oracle_path(graph, start, goal)
            assert path.steps == table[goal[0] * 20 + goal[1], start[0] * 20 + start[1]]
            state = template.replace(
                layout=jnp.int32(lay), agent_pos=jnp.array(start, jnp.int32), goal=jnp.array(goal, jnp.int32)
            )
            actions = [(o, HEADINGS[d]) for o, d in zip(path.options, path.directions, strict=True)]
            out = scripted(env, params, actions, state=state)
            assert [tuple(int(v) for v in o[1].agent_pos) for o in out[:-1]] == list(path.cells[1:-1])
            assert bool(out[-1][3]) and not any(bool(o[3]) for o in out[:-1])
            assert int(out[-1][5]["time_to_goal"]) == path.steps
            checked += 1
    assert checked == 24


def test_oracle_never_exceeds_the_shortest_path_and_is_zero_on_the_diagonal():
    walls = layouts.layout_splits("medium")["test"][0]
    table = oracle.oracle_times(oracle.build_graph(walls, 2, 2))
    distance = layouts.distance_table(walls)
    free = ~walls.ravel()
    assert (table[np.ix_(free, free)] <= distance[np.ix_(free, free)]).all()
    assert (np.diag(table)[free] == 0).all()
    assert (table[~free] == layouts.UNREACHABLE).all()
    # with no budget the oracle is the shortest path
    plain = oracle.oracle_times(oracle.build_graph(walls, 0, 2))
    np.testing.assert_array_equal(plain[np.ix_(free, free)], distance[np.ix_(free, free)])


# ---------------------------------------------------------------------------------------------------------------
# The calibrated sampler
# ---------------------------------------------------------------------------------------------------------------


def reset_many(difficulty, split, key, count=4000):
    env, params = maze.make(difficulty, split=split)
    _, states = jax.jit(jax.vmap(env.reset, (0, None)))(jax.random.split(jax.random.key(key), count), params)
    width = env.width
    start = np.asarray(states.agent_pos[:, 0] * width + states.agent_pos[:, 1])
    goal = np.asarray(states.goal[:, 0] * width + states.goal[:, 1])
    layout = np.asarray(states.layout)
    distance = np.asarray(params.distance)[layout, goal, start]
    return env, params, states, distance, np.asarray(params.oracle_time)[layout, goal, start]


@pytest.mark.parametrize("difficulty", ["medium", "hard"])
def test_the_bands_sampler_draws_half_near_and_half_far_pairs_all_solvable_within_the_horizon(difficulty):
    env, params, states, distance, oracle_time = reset_many(difficulty, "test", key=3)
    horizon = int(params.horizon)
    assert params.start_cells.shape[1] == 2  # two bands
    spec = layouts.DIFFICULTIES[difficulty]
    assert (distance >= spec.min_start_goal_distance).all() and (distance < layouts.UNREACHABLE).all()
    assert (oracle_time <= horizon).all()  # every sampled pair is solvable within T with options
    np.testing.assert_array_equal(np.asarray(states.oracle_time), oracle_time)  # the state holds the table's value
    far = distance > horizon
    assert 0.46 < far.mean() < 0.54  # a band is drawn uniformly: the follower's success is ~ 1 - far share
    assert len(np.unique(np.asarray(states.layout)[far])) == 10  # every layout has far pairs
    # the same key gives the same pairs
    *_, distance_again, _ = reset_many(difficulty, "test", key=3)
    np.testing.assert_array_equal(distance, distance_again)


def test_the_distance_sampler_stays_available_and_keeps_the_lenient_benchmark():
    _, params, _, distance, oracle_time = reset_many("medium-lenient", "test", key=4, count=2000)
    assert params.start_cells.shape[1] == 1
    assert (distance >= 12).all() and (distance <= int(params.horizon)).all()  # every pair walkable within T
    _, params = maze.make("medium", split="test", sampling="distance")
    assert params.start_cells.shape[1] == 1
    with pytest.raises(ValueError, match="unknown start-goal sampling 'nearby'"):
        maze.make("medium", split="test", sampling="nearby")
    # a map whose pairs are all short has no far band
    with pytest.raises(ValueError, match="no start/goal pair in the 'far' band"):
        maze.from_ascii(["......", "......"], sampling="bands")


def test_calibrated_layouts_are_loop_free_mazes_with_long_pairs():
    for difficulty in ("medium", "hard"):
        for walls in layouts.layout_splits(difficulty)["train"]:
            assert layouts.long_pair_share(walls, 100) >= 0.05
            assert walls[-1].all() and walls[:, -1].all()  # closed by a wall row and column
            free = int((~walls).sum())
            # a tree: edges between free neighbours = free cells - 1 (one path between any two cells)
            edges = int((~walls[:, :-1] & ~walls[:, 1:]).sum() + (~walls[:-1] & ~walls[1:]).sum())
            assert edges == free - 1


# ---------------------------------------------------------------------------------------------------------------
# Optimality ratio and option timing on scripted episodes
# ---------------------------------------------------------------------------------------------------------------

UP, DOWN, LEFT, RIGHT = HEADINGS


def test_optimality_ratio_of_a_walk_down_the_boost_corridor_is_two():
    env, params = maze.from_ascii(["S.....G"])
    out = scripted(env, params, [(maze.NOOP, RIGHT)] * 6)
    info = out[-1][5]
    assert bool(out[-1][3]) and int(info["oracle_time"]) == 3 and int(info["time_to_goal"]) == 6
    assert float(info["optimality_ratio"]) == pytest.approx(2.0)
    out = scripted(env, params, [(maze.BOOST, RIGHT), (maze.NOOP, RIGHT), (maze.BOOST, RIGHT)])
    info = out[-1][5]
    assert bool(out[-1][3]) and float(info["optimality_ratio"]) == pytest.approx(1.0)
    assert int(info["useful_boosts"]) == 2 and int(info["boosts_used"]) == 2  # 4 cells in 2 steps, then 2 in 1
    out = scripted(env, params, [(maze.NOOP, LEFT)] * 3)
    assert float(out[-1][5]["optimality_ratio"]) == 0.0  # not a success (yet): 0, left out of the summary


def test_option_timing_counts_the_activations_that_beat_walking():
    # Penetration through the single wall: 2 steps for 6 cells of path -> useful
    env, params = maze.from_ascii(["S#G", ".#.", "..."])
    out = scripted(env, params, [(maze.PENETRATION, RIGHT), (maze.NOOP, RIGHT)])
    assert bool(out[-1][3]) and int(out[-1][5]["useful_penetrations"]) == 1
    # a Penetration in the open, and a Boost into the map edge: no gain over walking
    env, params = maze.from_ascii(["S....", ".....", "....G"])
    out = scripted(env, params, [(maze.PENETRATION, RIGHT), (maze.NOOP, RIGHT), (maze.BOOST, UP), (maze.NOOP, UP)])
    state = out[-1][1]
    assert state.options_used.tolist() == [1, 1] and state.useful_options.tolist() == [0, 0]


def test_a_penetration_after_a_blockage_is_counted_and_resolves_it():
    # the background agent on (1, 0) holds the only path (down, then along row 1); the agent bumps into it three
    # times, then penetrates the wall (0, 1) and comes out on (0, 2), 2 steps from the goal instead of 6
    env, params = maze.from_ascii(["S#..G", "B...."])
    hold = [[[1, 0]]] * 5
    actions = [(maze.NOOP, DOWN)] * 3 + [(maze.PENETRATION, RIGHT), (maze.NOOP, RIGHT)]
    out = scripted(env, params, actions, background_targets=hold)
    assert [int(o[1].blocked_streak) for o in out] == [1, 2, 3, 0, 0]
    assert [tuple(int(v) for v in o[1].agent_pos) for o in out[3:]] == [(0, 1), (0, 2)]
    info = out[-1][5]
    assert int(info["blockage_penetrations"]) == 1 and int(info["resolved_blockages"]) == 1
    assert int(info["useful_penetrations"]) == 1  # 4 steps of path in 2
    # after two blocked steps only, the same Penetration is no blockage's
    out = scripted(env, params, actions[1:], background_targets=hold[1:])
    info = out[-1][5]
    assert int(info["blockage_penetrations"]) == 0 and int(info["resolved_blockages"]) == 0
    assert int(info["useful_penetrations"]) == 1


# ---------------------------------------------------------------------------------------------------------------
# Bring-your-own maps of real size
# ---------------------------------------------------------------------------------------------------------------


def test_a_map_too_large_for_the_tables_is_refused_up_front_with_the_estimate():
    rows = ["." * 200] * 200
    with pytest.raises(ValueError, match=r"1 layout\(s\) of 200x200 cells need about \d+ MB of lookup tables"):
        maze.from_ascii(rows)
    estimate = tables.table_bytes(1, 60, 60, 5, 1, False)
    assert estimate < tables.MAX_TABLE_BYTES < tables.table_bytes(1, 80, 80, 5, 1, False)
    with pytest.raises(ValueError, match="over the limit of 1 MB"):
        maze.from_ascii(["." * 20] * 20, max_table_bytes=1 << 20)


def test_a_map_over_the_oracle_limit_reports_no_oracle_time_unless_its_start_is_fixed():
    rows = ["." * 32] * 32  # 1024 cells > tables.ORACLE_MAX_CELLS
    env, params = maze.from_ascii(rows, min_start_goal_distance=10)
    out = scripted(env, params, [(maze.NOOP, (1.0, 0.0))])
    assert int(out[0][1].oracle_time) == -1 and np.isnan(float(out[0][5]["optimality_ratio"]))
    with pytest.raises(ValueError, match="sampling='bands' needs the option oracle"):
        maze.from_ascii(rows, sampling="bands")
    fixed = ["S" + "." * 30 + "G"] + rows[1:]
    env, params = maze.from_ascii(fixed)
    out = scripted(env, params, [(maze.NOOP, (1.0, 0.0))])
    assert int(out[0][1].oracle_time) == 27  # 31 cells: two Boosts (4 steps, 8 cells), then 23 steps walking
