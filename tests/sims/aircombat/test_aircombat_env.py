"""The air-combat env: gymnasium contract, control mapping, flight, determinism, scenarios and opponents."""

import math
from dataclasses import replace

import numpy as np
import pytest

pytest.importorskip("jsbsim")

import gymnasium as gym  # noqa: E402
from gymnasium.utils.env_checker import check_env  # noqa: E402

import sims.aircombat  # noqa: E402, F401  (registers tart/AirCombat-v0)
from sims.aircombat import autopilot  # noqa: E402
from sims.aircombat.aircraft import Aircraft, InitialState  # noqa: E402
from sims.aircombat.env import AirCombatEnv, action_from_controls, controls_from_action  # noqa: E402
from sims.aircombat.opponents import PURSUER, ScriptedPilot  # noqa: E402
from sims.aircombat.scenarios import CURRICULUM, EASY, Geometry, curriculum_stage, get_scenario  # noqa: E402

pytestmark = pytest.mark.jsbsim

NEUTRAL = np.array([0.5, 0.5, 0.5, 0.5], np.float32)
AIRCRAFT_KEYS = {
    "altitude_m",
    "roll_rad",
    "pitch_rad",
    "heading_rad",
    "airspeed_mps",
    "position_m",
    "missiles_left",
    "countermeasures_left",
    "alive",
}


def episode(env, seed, policy=None):
    """Run one episode; `policy(env) -> action` (default: do nothing). Returns the final info."""
    env.reset(seed=seed)
    while True:
        action = (0, NEUTRAL) if policy is None else policy(env)
        _, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            return info


def scripted(config=PURSUER, seed=0):
    pilot = ScriptedPilot(config)
    pilot.reset(np.random.default_rng(seed))

    def policy(env):
        option, controls = pilot.act(env.pilot_view())
        return option, action_from_controls(controls)

    return policy


@pytest.mark.parametrize("scenario", ["easy", "hard"])
def test_passes_gymnasiums_env_checker(scenario):
    check_env(AirCombatEnv(scenario), skip_render_check=True)


def test_registered_spaces_and_info_fields():
    env = gym.make("tart/AirCombat-v0", scenario="medium")
    assert isinstance(env.action_space, gym.spaces.Tuple)
    assert env.action_space[0] == gym.spaces.Discrete(4)
    box = env.action_space[1]
    assert box.shape == (4,) and box.low.min() == 0 and box.high.max() == 1
    assert env.observation_space.dtype == np.float32 and len(env.observation_space.shape) == 1
    obs, info = env.reset(seed=0)
    assert obs in env.observation_space
    for _ in range(5):
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    assert info["action_mask"].dtype == bool and info["action_mask"].shape == (4,) and info["action_mask"][0]
    for side in ("ownship", "opponent"):
        assert AIRCRAFT_KEYS <= set(info[side])
        assert info[side]["position_m"].shape == (3,)
        assert info[side]["position_m"][2] == pytest.approx(info[side]["altitude_m"])
    assert info["opponent"]["missiles_left"] == 5 and info["ownship"]["countermeasures_left"] == 5


def test_bad_input_gets_clear_errors():
    with pytest.raises(ValueError, match="unknown air-combat scenario 'impossible'"):
        AirCombatEnv("impossible")
    with pytest.raises(ValueError, match="sim_hz"):
        replace(EASY, agent_hz=7)
    with pytest.raises(ValueError, match="floor_m"):
        replace(EASY, floor_m=9000.0)
    env = AirCombatEnv("easy")
    with pytest.raises(RuntimeError, match="before reset"):
        env.step((0, NEUTRAL))
    env.reset(seed=0)
    with pytest.raises(ValueError, match="shape"):
        env.step((0, np.zeros(3)))
    with pytest.raises(ValueError, match="finite"):
        env.step((0, np.array([0.5, np.nan, 0.5, 0.5])))
    with pytest.raises(ValueError, match="a_d"):
        env.step((4, NEUTRAL))


def test_control_mapping_round_trips_and_neutral_is_centred():
    a = np.array([0.0, 0.25, 0.5, 1.0])
    np.testing.assert_allclose(controls_from_action(a), [-1.0, -0.5, 0.0, 1.0])
    np.testing.assert_allclose(action_from_controls(controls_from_action(a)), a, atol=1e-7)
    np.testing.assert_allclose(controls_from_action(NEUTRAL)[:3], 0.0)


def fly_env(action, steps, seed=0):
    env = AirCombatEnv("easy")
    _, info = env.reset(seed=seed)
    start = info["ownship"]
    for _ in range(steps):
        _, _, _, _, info = env.step((0, np.asarray(action, np.float32)))
    return start, info["ownship"]


def test_right_aileron_rolls_right_and_left_rolls_left():
    _, right = fly_env([0.8, 0.5, 0.5, 0.5], 5)
    _, left = fly_env([0.2, 0.5, 0.5, 0.5], 5)
    assert right["roll_rad"] > 0.3 and left["roll_rad"] < -0.3  # ~100 deg/s commanded, after 0.5 s


def test_pulling_climbs_and_pushing_dives():
    start, pulled = fly_env([0.5, 0.2, 0.5, 0.5], 20)
    _, pushed = fly_env([0.5, 0.6, 0.5, 0.5], 20)
    assert pulled["pitch_rad"] > 0.3 and pulled["altitude_m"] > start["altitude_m"] + 20
    assert pushed["pitch_rad"] < -0.1 and pushed["altitude_m"] < start["altitude_m"] - 15


def test_throttle_speeds_up_and_idle_slows_down():
    start, full = fly_env([0.5, 0.5, 0.5, 1.0], 100)
    _, idle = fly_env([0.5, 0.5, 0.5, 0.0], 100)
    assert full["airspeed_mps"] > start["airspeed_mps"] + 20 > idle["airspeed_mps"] + 30


def test_three_minutes_of_level_flight_under_our_autopilot_stay_finite_and_level():
    jet = Aircraft()
    state = jet.reset(InitialState(0.0, 0.0, 6000.0, 0.0, 250.0))
    altitudes = []
    for step in range(1800):  # 180 s at 10 Hz, with a 90 deg turn in the middle
        heading = math.radians(90.0) if step >= 600 else 0.0
        state = jet.step(autopilot.hold(state, heading, 6000.0, 250.0), 6)
        assert state.is_finite()
        altitudes.append(state.altitude_m)
    assert max(abs(a - 6000.0) for a in altitudes) < 60.0
    assert abs(math.degrees(state.heading_rad) - 90.0) < 2.0
    assert abs(state.true_airspeed_mps - 250.0) < 10.0
    assert state.time_s == pytest.approx(180.0, abs=1e-6)


def trajectory(env, seed, steps=200):
    rng = np.random.default_rng(123)
    obs, _ = env.reset(seed=seed)
    out = [obs]
    for _ in range(steps):
        obs, reward, terminated, truncated, _ = env.step((int(rng.integers(4)), rng.uniform(0.3, 0.7, 4)))
        out.append(np.append(obs, reward))
        if terminated or truncated:
            break
    return out


def test_seeded_reset_gives_the_same_trajectory_twice():
    env = AirCombatEnv("medium")
    first = trajectory(env, seed=7)
    trajectory(env, seed=3)  # another episode in between must not leak into the next seeded one
    again = trajectory(env, seed=7)
    fresh = trajectory(AirCombatEnv("medium"), seed=7)
    assert len(first) == len(again) == len(fresh) > 100
    for a, b, c in zip(first, again, fresh, strict=True):
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(a, c)
    other = trajectory(env, seed=8)
    assert not np.array_equal(first[0], other[0])


def rel_geometry(info):
    own, opp = info["ownship"], info["opponent"]
    los = opp["position_m"] - own["position_m"]
    bearing = math.atan2(los[1], los[0])
    off = abs((bearing - own["heading_rad"] + math.pi) % (2 * math.pi) - math.pi)
    heading_gap = abs((opp["heading_rad"] - own["heading_rad"] + math.pi) % (2 * math.pi) - math.pi)
    return float(np.linalg.norm(los)), off, heading_gap


def test_scenario_start_geometries():
    for seed in range(5):
        _, info = AirCombatEnv("easy").reset(seed=seed)
        distance, off, gap = rel_geometry(info)
        assert 3000 <= distance <= 5100 and 0.28 < off < 0.82 and 0.38 < gap < 1.02  # behind, off the nose
        _, info = AirCombatEnv("easy-close").reset(seed=seed)
        distance, off, gap = rel_geometry(info)
        assert 2000 <= distance <= 3100 and off < 0.25 and gap < 0.35  # behind the opponent, same way
        _, info = AirCombatEnv("medium").reset(seed=seed)
        distance, off, gap = rel_geometry(info)
        assert 9000 <= distance <= 12100 and 0.3 < off < 0.65 and gap > math.pi - 0.25  # opposite, offset
        _, info = AirCombatEnv("hard").reset(seed=seed)
        distance, off, gap = rel_geometry(info)
        assert 8000 <= distance <= 11100 and off < 0.1 and gap > math.pi - 0.15  # head-on merge


def test_easy_opponent_never_fires_and_an_armed_script_beats_it():
    env = AirCombatEnv("easy")
    for seed in range(3):
        lazy = episode(env, seed)["episode"]
        assert lazy["opponent_missiles_fired"] == 0 and lazy["end_cause"] != "shot_down_gun"
        won = episode(env, seed, scripted(seed=seed))["episode"]
        assert won["opponent_missiles_fired"] == 0 and won["opponent_countermeasures_used"] == 0
        assert won["success"] and won["tte"] < 1800 and won["spe"] == won["missiles_fired"] >= 1


@pytest.mark.parametrize("scenario", ["medium", "hard-scripted"])
def test_medium_and_hard_opponents_fire_and_defend(scenario):
    env = AirCombatEnv(scenario)
    results = [episode(env, seed, scripted(seed=seed))["episode"] for seed in range(2)]
    assert sum(r["opponent_missiles_fired"] for r in results) > 0
    assert sum(r["opponent_countermeasures_used"] for r in results) > 0


def test_a_do_nothing_ownship_loses_to_the_scripted_pursuer():
    env = AirCombatEnv("hard-scripted")
    results = [episode(env, seed)["episode"] for seed in range(5)]
    lost = [r for r in results if r["end_cause"].startswith("shot_down")]
    assert len(lost) >= 4
    for r in results:
        assert not r["success"] and r["tte"] == 1800 and r["spe"] == 5.0 and r["missiles_fired"] == 0


def test_non_finite_state_and_the_floor_end_the_episode_as_a_crash(monkeypatch):
    env = AirCombatEnv("easy")
    env.reset(seed=0)
    step = env._own.aircraft.step

    def broken(controls, substeps):
        state = step(controls, substeps)
        return replace(state, position_m=np.full(3, np.nan))

    monkeypatch.setattr(env._own.aircraft, "step", broken)
    obs, reward, terminated, truncated, info = env.step((0, NEUTRAL))
    assert terminated and not truncated and info["episode"]["end_cause"] == "crashed_nonfinite"
    assert np.all(np.isfinite(obs)) and reward < -9
    low = replace(EASY, floor_m=5000.0, geometry=Geometry(ownship_altitude_m=(5300.0, 5300.0)))
    info = episode(AirCombatEnv(low), 0, lambda env: (0, np.array([0.5, 0.75, 0.5, 1.0], np.float32)))
    assert info["episode"]["end_cause"] == "crashed_floor" and info["ownship"]["altitude_m"] < 5000.0


def test_curriculum_is_a_schedule_over_scenario_configs():
    assert curriculum_stage(0.0) is CURRICULUM[0][1]
    assert not curriculum_stage(0.1).ownship_weapons.missiles_enabled
    assert curriculum_stage(0.5).opponent.fire_missiles
    assert curriculum_stage(1.0) is get_scenario("hard")
    with pytest.raises(ValueError, match="progress"):
        curriculum_stage(1.5)
