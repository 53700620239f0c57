"""experiments.modes on air combat: the JSBSim replay to a branch point reproduces the recorded state bit for bit
(and a changed action does not: the check can fail), a branch that forces nothing continues the original
flight, the branches' arrays and pictures, and the branch Tacview file holding every branch's objects."""

from __future__ import annotations

import types

import jax
import numpy as np
import pytest

pytest.importorskip("jsbsim")

from experiments.aircombat import TEST_POOL  # noqa: E402
from experiments.aircombat.config import preset_config, resolve  # noqa: E402
from experiments.modes import aircombat as modes_aircombat  # noqa: E402
from sims.aircombat import branches  # noqa: E402
from sims.aircombat.env import AirCombatEnv  # noqa: E402
from sims.aircombat.host_env import evaluation_seed, make_evaluation_env  # noqa: E402
from tart_jax import ppo  # noqa: E402
from tart_jax.batched_init import batched_draws  # noqa: E402

pytestmark = pytest.mark.jsbsim

SEED = evaluation_seed(TEST_POOL)


def random_actions(count: int, seed: int = 0) -> list:
    rng = np.random.default_rng(seed)
    return [(int(rng.integers(4)), rng.uniform(0, 1, 4)) for _ in range(count)]


@pytest.mark.timeout(120)
def test_the_replay_to_a_branch_point_reproduces_the_recorded_state_bit_for_bit():
    env, actions = AirCombatEnv("medium"), random_actions(40)
    obs, info = env.reset(seed=SEED)
    recorded = [modes_aircombat.fingerprint(info)]
    for action in actions:
        obs, _, terminated, truncated, info = env.step(action)
        recorded.append(modes_aircombat.fingerprint(info))
        assert not (terminated or truncated)
    other = AirCombatEnv("medium")
    for step in (0, 17, 40):
        _, replayed = modes_aircombat.replay_to(other, SEED, actions[:step], recorded[step])
        np.testing.assert_array_equal(modes_aircombat.fingerprint(replayed), recorded[step])
    changed = [*actions[:10], (actions[10][0], actions[10][1] + 0.05), *actions[11:17]]
    with pytest.raises(RuntimeError, match="did not reproduce the recorded state"):
        modes_aircombat.replay_to(other, SEED, changed, recorded[17])
    with pytest.raises(RuntimeError, match="did not reproduce"):  # another seed is another flight
        modes_aircombat.replay_to(other, SEED + 1, actions[:17], recorded[17])


@pytest.fixture(scope="module")
def flight():
    """An untrained tiny TART's Flight on the Easy scenario (its own params, no run directory)."""
    config = resolve(preset_config("tiny", seeds=1, num_workers=0))
    with make_evaluation_env(modes_aircombat.target_scenario(config), 2, TEST_POOL, num_workers=0) as host_env:
        agent = ppo.make_agent(config.train, host_env)
        obs = host_env.reset()
    params = jax.jit(batched_draws(agent.init))(jax.random.PRNGKey(0), obs)  # one program, not op by op
    return modes_aircombat.Flight(agent, params, config)


SETTINGS = types.SimpleNamespace(steps=5, code_steps=1, samples=4, pictures=1, policy="sample")


@pytest.mark.timeout(300)
def test_branches_of_a_flight_state_and_forcing_nothing_continues_the_original(flight, tmp_path):
    scenario = modes_aircombat.target_scenario(flight.config)
    envs = [AirCombatEnv(scenario) for _ in range(1 + 4 + flight.config.train.num_codes + 2)]
    state = modes_aircombat.branch_state(flight, envs, SEED, 6, SETTINGS)
    assert state is not None and state["time"] == 6
    k = flight.config.train.history_len
    assert state["option_actions"].shape == (4, k, 4) and state["code_actions"].shape == (16, k, 4)
    assert state["floor_end"].shape == (2, 4) and state["samples"].shape == (4, 4)
    assert len(state["frames"]) == 1 + 4 + 16 + 2 and all(len(f) == SETTINGS.steps + 1 for f in state["frames"])
    # the policy's own branch (row 0) flies on as the unbranched flight does, drawing its numbers (batched
    # decisions may round differently in the last bits from a single one, hence the tolerance)
    *_, expected, alive = modes_aircombat.fly_to_branch(
        flight, AirCombatEnv(scenario), SEED, 6 + SETTINGS.steps, greedy=False
    )
    assert alive
    np.testing.assert_allclose(state["frames"][0][-1]["ownship"]["position_m"], expected[:3], rtol=1e-6)
    # the sampled a_c at the branch step spread, the greedy code branches share the branch state's first frame
    assert np.std(state["samples"], axis=0).max() > 0
    assert all(
        np.array_equal(f[0]["ownship"]["position_m"], state["frames"][0][0]["ownship"]["position_m"])
        for f in state["frames"]
    )
    again = modes_aircombat.branch_state(flight, envs, SEED, 6, SETTINGS)
    for name in ("option_actions", "code_actions", "code_end", "floor_actions", "samples"):
        np.testing.assert_array_equal(again[name], state[name], err_msg=name)


def test_the_branch_tacview_file_holds_every_branch_as_objects_of_its_own(tmp_path):
    env = AirCombatEnv("easy")
    flights = []
    for index in range(3):
        _, info = env.reset(seed=SEED)
        frames = [modes_aircombat.replay.frame_from_info(info)]
        for action in random_actions(4 + index, seed=index):
            frames.append(modes_aircombat.replay.frame_from_info(env.step(action)[4]))
        flights.append((f"branch {index}", frames))
    lines = branches.branch_acmi_lines(flights)
    assert sum(line.startswith("#") for line in lines) == 7  # the longest branch: its reset frame and 6 steps
    for index in range(3):
        prefix = f"{(index + 1) * branches.BRANCH_ID_STRIDE + 0x101:x},"
        own = [line for line in lines if line.startswith(prefix)]
        assert len(own) == 4 + index + 1 and f"Pilot=branch {index} ownship" in own[0]
    written = branches.write_branch_acmi(tmp_path / "b.acmi", flights)
    assert written.read_text().splitlines() == lines
    assert branches.plot_branches(tmp_path / "b.png", flights).read_bytes()[:4] == b"\x89PNG"
