"""Differential test of the maze's plain moves against POGEMA 1.4.0 (`soft` collisions).

The reference episodes live in tests/envs/maze/pogema_reference/traces.npz, recorded by
tests/envs/maze/pogema_reference/record_traces.py in a side venv (pogema pins numpy<2); this module never imports
pogema. Each episode is replayed through `MazeEnv.transition` with the NoOp option: agent 0's POGEMA
move becomes a heading, the background agents' POGEMA moves become their requested cells. Every step
must give the same cells for all agents, agent 0's collision increment (a move requested, the cell
unchanged) and termination (agent 0 on its goal), until agent 0 reaches its goal.

Recorded content, over the compared steps (outcome codes of record_traces.OUTCOMES; all agents / agent 0):

  group     eps  steps  goal  moved        followed   wall bump    swap block  vertex block  stayer block  vertex win
  single10   20   1738     5  1307 / 1307      0       431 / 431       0            0             0            0
  single20   20   2000     0  1518 / 1518      0       482 / 482       0            0             0            0
  multi10    30   2605     7  12012 / 1664  577 / 66   5303 / 722   306 / 34    287 / 6       503 / 53     263 / 60
  multi20    30   2915     2  15798 / 2107  198 / 22   5174 / 742   116 / 15     80 / 0       134 / 11      77 / 18
  dense10    20   1050    13  2196 / 297    661 / 92   1896 / 237   674 / 98    756 / 63     1279 / 186    298 / 77
  hand10     10     34     1    51 / 11      64 / 7      46 / 6       4 / 1      20 / 0        58 / 6       10 / 3

"goal": episodes where agent 0 reaches its goal (compared up to and including that step). "followed":
entered a cell another agent left in the same step (trains, rotations). "swap block" counts each agent
of a blocked swap; "vertex block" / "vertex win": blocked / moved where another mover asked for the same
cell. dense10 packs all 9 agents into one room of 12-25 cells. The hand-made cases: swap in a corridor
with pushers, trains in both index orders piling up against walls, three and four agents into one cell,
2x2 rotations (one broken by a lower-index intruder), moving into stayers, wall and border bumps, agent 0
reaching its goal. 90 episodes with 9 agents and 40 with 1 agent; 10342 steps compared.

The negative controls monkeypatch `dynamics.resolve_soft` with plausible wrong rules and run the same
harness on the 60 10x10 nine-agent episodes; each must report mismatches, in a hand-made case too. When
recorded: highest index wins 52/60, everyone in a vertex conflict stays 51/60, no trains 57/60, swaps
pass through 49/60.
"""

from __future__ import annotations

import dataclasses
import functools
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs_jax.maze
from envs_jax.maze import dynamics

TRACES = pathlib.Path(__file__).parent / "pogema_reference" / "traces.npz"

# POGEMA action -> heading a_c = (x, y), +x = col + 1, +y = row - 1. Action 0 (stay) never reaches
# agent 0 in a compared step; its row only fills the padding of the hand-made cases.
HEADINGS = np.array([[1.0, 0.0], [0.0, 1.0], [0.0, -1.0], [-1.0, 0.0], [1.0, 0.0]], dtype=np.float32)

# One compiled rollout per batch: the dense and hand-made cases share the 10x10 nine-agent shape.
BATCHES = {
    "single10": ("single10",),
    "single20": ("single20",),
    "multi10": ("multi10", "dense10", "hand10"),
    "multi20": ("multi20",),
}


@dataclasses.dataclass(frozen=True)
class Traces:
    """One batch of recorded episodes (E episodes, T steps, A agents), see record_traces.py."""

    names: np.ndarray  # str[E]
    walls: np.ndarray  # bool[E, H, W]
    starts: np.ndarray  # int32[E, A, 2]
    targets: np.ndarray  # int32[E, A, 2]; targets[:, 0] is agent 0's goal
    actions: np.ndarray  # int32[E, T, A]
    positions: np.ndarray  # int32[E, T + 1, A, 2]
    outcome: np.ndarray  # int8[E, T, A]
    num_steps: np.ndarray  # int32[E]


@functools.cache
def _npz() -> dict[str, np.ndarray]:
    with np.load(TRACES, allow_pickle=False) as data:
        return dict(data)


def load_batch(batch: str) -> Traces:
    """The recorded groups of a batch, concatenated along episodes (ints widened from int8)."""
    data = _npz()
    fields = {}
    for field in (f.name for f in dataclasses.fields(Traces)):
        parts = [data[f"{group}_{field}"] for group in BATCHES[batch]]
        value = np.concatenate(parts)
        fields[field] = value if field in ("names", "outcome") else value.astype(np.int32)
    fields["walls"] = fields["walls"].astype(bool)
    return Traces(**fields)


def _cell(rc) -> tuple[int, int]:
    # plain ints: the tables multiply row by width, which overflows in int8
    return int(rc[0]), int(rc[1])


def build_env(traces: Traces):
    """The env of the batch's shape and the episodes' params stacked on a leading axis.

    Every episode gets its own params with the fixed start, goal and background starts, so `reset`
    puts every agent where POGEMA did whatever the key.
    """
    num_bg = traces.starts.shape[1] - 1
    per_episode = []
    for walls, starts, targets in zip(traces.walls, traces.starts, traces.targets, strict=True):
        env, params = envs_jax.maze.from_walls(
            walls,
            num_background_agents=num_bg,
            start=_cell(starts[0]),
            goal=_cell(targets[0]),
            background_starts=tuple(_cell(s) for s in starts[1:]),
            min_start_goal_distance=1,
        )
        per_episode.append(params)
    stacked = jax.tree.map(lambda *leaves: jnp.stack([jnp.asarray(x) for x in leaves]), *per_episode)
    return env, stacked


def make_rollout(env):
    """A freshly jitted rollout over a batch of episodes.

    A new jit on every call, so whatever `dynamics.resolve_soft` is at call time gets traced in (the
    negative controls monkeypatch it first).
    """

    def one_episode(params, headings, background_moves):
        _, state = env.reset(jax.random.key(0), params)
        key = jax.random.key(1)  # only draws fresh background goals, which the scripted moves ignore

        def step(state, inputs):
            heading, moves = inputs
            targets = state.background_pos + moves
            _, nxt, _, terminated, _, _ = env.transition(key, state, (envs_jax.maze.NOOP, heading), targets, params)
            cells = jnp.concatenate([nxt.agent_pos[None], nxt.background_pos])
            return nxt, (cells, nxt.collisions - state.collisions, terminated)

        first = jnp.concatenate([state.agent_pos[None], state.background_pos])
        _, (cells, collisions, terminated) = jax.lax.scan(step, state, (headings, background_moves))
        return jnp.concatenate([first[None], cells]), collisions, terminated

    return jax.jit(jax.vmap(one_episode))


def replay(traces: Traces) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """JAX's (positions[E, T + 1, A, 2], agent 0's collision increments[E, T], terminated[E, T])."""
    moves = _npz()["moves"].astype(np.int32)
    env, params = build_env(traces)
    headings = HEADINGS[traces.actions[:, :, 0]]
    background_moves = moves[traces.actions[:, :, 1:]]
    out = make_rollout(env)(params, jnp.asarray(headings), jnp.asarray(background_moves))
    return tuple(np.asarray(x) for x in out)


def compared_steps(traces: Traces) -> np.ndarray:
    """int[E]: steps to compare, up to and including the one where agent 0 first stands on its goal
    in POGEMA (the JAX episode terminates there)."""
    on_goal = np.all(traces.positions[:, 1:, 0] == traces.targets[:, None, 0], axis=-1)
    first_goal = np.where(on_goal.any(axis=1), on_goal.argmax(axis=1) + 1, on_goal.shape[1])
    return np.minimum(traces.num_steps, first_goal)


def mismatches(traces: Traces) -> list[str]:
    """The first mismatch of every episode that has one, as readable lines (empty: full parity)."""
    positions, collisions, terminated = replay(traces)
    ref = traces.positions
    ref_collisions = np.all(ref[:, 1:, 0] == ref[:, :-1, 0], axis=-1).astype(np.int32)  # agent 0 always moves
    ref_terminated = np.all(ref[:, 1:, 0] == traces.targets[:, None, 0], axis=-1)
    steps = compared_steps(traces)
    report = []
    for e, name in enumerate(traces.names):
        if not np.array_equal(positions[e, 0], ref[e, 0]):
            report.append(f"{name}: reset cells {positions[e, 0].tolist()} != POGEMA {ref[e, 0].tolist()}")
            continue
        for t in range(steps[e]):
            problem = _step_difference(positions[e, t + 1], ref[e, t + 1], collisions[e, t], ref_collisions[e, t])
            if terminated[e, t] != ref_terminated[e, t] and problem is None:
                problem = f"terminated {bool(terminated[e, t])} != POGEMA on-goal {bool(ref_terminated[e, t])}"
            if problem:
                before = ref[e, t].tolist()
                report.append(f"{name} step {t}: {problem}; actions {traces.actions[e, t].tolist()}, cells {before}")
                break
    return report


def _step_difference(cells, ref_cells, collision, ref_collision) -> str | None:
    """What differs in one step (None if nothing does)."""
    wrong = np.flatnonzero(np.any(cells != ref_cells, axis=-1))
    if wrong.size:
        return "agents " + ", ".join(
            f"{i}: JAX {cells[i].tolist()} POGEMA {ref_cells[i].tolist()}" for i in wrong.tolist()
        )
    if collision != ref_collision:
        return f"agent 0 collision increment {int(collision)} != POGEMA {int(ref_collision)}"
    return None


@functools.cache
def genuine_mismatches(batch: str) -> tuple[str, ...]:
    return tuple(mismatches(load_batch(batch)))


# ------------------------------------------------------------------------------------------------
# The recordings
# ------------------------------------------------------------------------------------------------


def test_traces_exercise_conflicts():
    """The compared steps contain every kind of conflict, for agent 0 too, and some goal arrivals."""
    data = _npz()
    assert str(data["pogema_version"]) == "1.4.0"
    np.testing.assert_array_equal(data["moves"], [[0, 0], [-1, 0], [1, 0], [0, -1], [0, 1]])
    names = [str(n) for n in data["outcome_names"]]
    counts, agent0 = np.zeros(len(names), int), np.zeros(len(names), int)
    for batch in ("multi10", "multi20"):
        traces = load_batch(batch)
        valid = np.arange(traces.outcome.shape[1])[None, :] < compared_steps(traces)[:, None]
        counts += np.bincount(traces.outcome[valid].ravel(), minlength=len(names))
        agent0 += np.bincount(traces.outcome[..., 0][valid], minlength=len(names))
    counts, agent0 = dict(zip(names, counts, strict=True)), dict(zip(names, agent0, strict=True))
    assert agent0["stay"] == 0, "agent 0 must always request a move"
    for name in names[1:]:
        assert counts[name] >= 50, f"too few {name} steps in the 9-agent recordings: {counts}"
        assert agent0[name] >= 5, f"too few {name} steps of agent 0: {agent0}"
    arrivals = sum(int(np.sum(compared_steps(t) < t.num_steps)) for t in map(load_batch, BATCHES))
    assert arrivals >= 5, f"only {arrivals} episodes where agent 0 reaches its goal"


def test_heading_mapping_matches_pogema_moves():
    """The headings the harness feeds discretize to exactly POGEMA's moves 1..4 (pure function)."""
    moves = _npz()["moves"]
    direction = np.asarray(dynamics.heading_to_direction(jnp.asarray(HEADINGS[1:])))
    np.testing.assert_array_equal(np.asarray(dynamics.DIRECTIONS)[direction], moves[1:])
    np.testing.assert_array_equal(np.asarray(dynamics.POGEMA_MOVES), moves)
    # off-axis and scaled headings keep the dominant axis; values beyond [-1, 1] are clipped first
    near = np.array([[0.2, 0.9], [-0.3, -0.5], [-0.7, 0.69], [3.0, -2.9]], dtype=np.float32)
    direction = np.asarray(dynamics.heading_to_direction(jnp.asarray(near)))
    np.testing.assert_array_equal(np.asarray(dynamics.DIRECTIONS)[direction], moves[[1, 2, 3, 4]])
    # ties (|x| == |y|, including (0, 0)) go to the horizontal axis, x >= 0 to the right
    ties = np.array([[0.0, 0.0], [0.5, 0.5], [-0.5, 0.5], [0.5, -0.5]], dtype=np.float32)
    direction = np.asarray(dynamics.heading_to_direction(jnp.asarray(ties)))
    np.testing.assert_array_equal(np.asarray(dynamics.DIRECTIONS)[direction], moves[[4, 4, 3, 4]])


# ------------------------------------------------------------------------------------------------
# Parity
# ------------------------------------------------------------------------------------------------


@pytest.mark.timeout(300)
@pytest.mark.parametrize("batch", ["single10", "single20"])
def test_single_agent_parity(batch):
    """One agent, no background agents: walls and the map edge."""
    report = genuine_mismatches(batch)
    assert not report, f"{len(report)} episodes differ from POGEMA:\n" + "\n".join(report)


@pytest.mark.timeout(300)
@pytest.mark.parametrize("batch", ["multi10", "multi20"])
def test_background_agents_parity(batch):
    """Agent 0 plus 8 background agents under `soft` (multi10 includes the hand-made cases)."""
    report = genuine_mismatches(batch)
    assert not report, f"{len(report)} episodes differ from POGEMA:\n" + "\n".join(report)


# ------------------------------------------------------------------------------------------------
# Negative controls: the same harness must catch a wrong collision rule
# ------------------------------------------------------------------------------------------------

_GENUINE_RULE = dynamics.resolve_soft


def _highest_index_wins(pos, target, passable):
    """Vertex conflicts go to the highest index instead of the lowest."""
    new, moved = _GENUINE_RULE(pos[::-1], target[::-1], passable[::-1])
    return new[::-1], moved[::-1]


def _vertex_conflict_all_stay(pos, target, passable):
    """Every mover in a vertex conflict stays (POGEMA lets the lowest index through)."""
    moving = passable & jnp.any(target != pos, axis=-1)
    shared = jnp.all(target[:, None, :] == target[None, :, :], axis=-1) & moving[:, None] & moving[None, :]
    return _GENUINE_RULE(pos, target, passable & ~(jnp.sum(shared, axis=1) > 1))


def _no_trains(pos, target, passable):
    """A mover into any occupied cell stays, even if its occupant leaves (`block_both`-like)."""
    occupied = jnp.any(jnp.all(target[:, None, :] == pos[None, :, :], axis=-1), axis=1)
    moving = jnp.any(target != pos, axis=-1)
    return _GENUINE_RULE(pos, target, passable & ~(occupied & moving))


def _swaps_pass_through(pos, target, passable):
    """Two agents swapping cells both move (POGEMA blocks both)."""
    new, moved = _GENUINE_RULE(pos, target, passable)
    moving = passable & jnp.any(target != pos, axis=-1)
    into = jnp.all(target[:, None, :] == pos[None, :, :], axis=-1) & moving[:, None] & moving[None, :]
    swap = jnp.any(into & into.T, axis=1)
    return jnp.where(swap[:, None], target, new), moved | swap


@pytest.mark.timeout(300)
@pytest.mark.parametrize(
    "broken",
    [_highest_index_wins, _vertex_conflict_all_stay, _no_trains, _swaps_pass_through],
    ids=lambda f: f.__name__,
)
def test_harness_catches_a_wrong_rule(broken, monkeypatch):
    """With a wrong `soft` rule patched in, the harness reports mismatching episodes."""
    monkeypatch.setattr(dynamics, "resolve_soft", broken)
    traces = load_batch("multi10")
    report = mismatches(traces)
    assert report, f"the harness missed a wrong collision rule ({broken.__name__})"
    hand = [line for line in report if not line.startswith("multi10_")]
    assert hand, f"no hand-made case caught {broken.__name__}: {report}"
    print(f"{broken.__name__}: {len(report)}/{len(traces.names)} episodes differ, e.g. {report[0]}")
