"""Replays of the air-combat env: the frame recorder, the Tacview ACMI file, the track picture, record_episode."""

from __future__ import annotations

import math
import re

import gymnasium
import numpy as np
import pytest
from matplotlib import image

from sims.aircombat import replay
from sims.aircombat.geometry import Origin, geodetic_to_neu

NUM_FRAMES = 21  # t = 0, 1, ..., 20 s
LAUNCH_FRAME, IMPACT_FRAME = 5, 15  # the ownship's missile flies from t = 5 s and hits at t = 15 s
OWN_START, OWN_VELOCITY = np.array([0.0, 0.0, 6000.0]), np.array([250.0, 0.0, 10.0])  # north, climbing
OPP_START, OPP_VELOCITY = np.array([40000.0, 5000.0, 7000.0]), np.array([-240.0, 0.0, 0.0])  # south
OWN_ATTITUDE = (math.radians(10.0), math.radians(2.0), 0.0)  # roll, pitch, heading
OPP_ATTITUDE = (math.radians(-20.0), math.radians(-1.0), math.pi)


def aircraft_info(position, attitude, airspeed, alive) -> dict:
    roll, pitch, heading = attitude
    return {
        "altitude_m": float(position[2]),
        "roll_rad": roll,
        "pitch_rad": pitch,
        "heading_rad": heading,
        "airspeed_mps": airspeed,
        "position_m": np.array(position, dtype=np.float64),
        "missiles_left": 2,
        "countermeasures_left": 10,
        "alive": alive,
    }


def synthetic_info(step: int) -> dict:
    """The info of frame `step`: two straight lines, one missile from LAUNCH_FRAME that hits at IMPACT_FRAME."""
    time_s = float(step)
    own = OWN_START + OWN_VELOCITY * time_s
    opp = OPP_START + OPP_VELOCITY * min(step, IMPACT_FRAME)  # the wreck stays where it was hit
    info = {
        "time_s": time_s,
        "ownship": aircraft_info(own, OWN_ATTITUDE, 250.2, True),
        "opponent": aircraft_info(opp, OPP_ATTITUDE, 240.0, step < IMPACT_FRAME),
        "missiles": [],
    }
    if step >= LAUNCH_FRAME:
        launch = OWN_START + OWN_VELOCITY * LAUNCH_FRAME
        impact = OPP_START + OPP_VELOCITY * IMPACT_FRAME
        velocity = (impact - launch) / (IMPACT_FRAME - LAUNCH_FRAME)
        fraction = min(step - LAUNCH_FRAME, IMPACT_FRAME - LAUNCH_FRAME)
        info["missiles"].append(
            {
                "id": 0,
                "launcher": "ownship",
                "position_m": launch + velocity * fraction,
                "velocity_mps": velocity,
                "active": step < IMPACT_FRAME,
                "result": "flying" if step < IMPACT_FRAME else "hit",
            }
        )
    return info


@pytest.fixture
def frames() -> list[dict]:
    recorder = replay.EpisodeRecorder()
    for step in range(NUM_FRAMES):
        recorder.add(synthetic_info(step))
    return recorder.frames


def parse_acmi(text: str) -> dict:
    """A small ACMI 2.1 reader: header, global properties, per frame the object lines, removals and events."""
    lines = text.splitlines()
    parsed = {"header": lines[:2], "globals": {}, "frames": []}
    for line in lines[2:]:
        if line.startswith("#"):
            parsed["frames"].append({"time": float(line[1:]), "objects": {}, "removed": [], "events": []})
        elif line.startswith("-"):
            parsed["frames"][-1]["removed"].append(int(line[1:], 16))
        elif line.startswith("0,"):
            key, value = line[2:].split("=", 1)
            if key == "Event":
                parsed["frames"][-1]["events"].append(value.split("|"))
            else:
                parsed["globals"][key] = value.replace("\\,", ",")
        else:
            object_id, *properties = re.split(r"(?<!\\),", line)  # a comma escaped as \, stays in its value
            parsed["frames"][-1]["objects"][int(object_id, 16)] = dict(item.split("=", 1) for item in properties)
    return parsed


def decode_transform(value: str, globals_: dict, origin: Origin) -> tuple[np.ndarray, tuple[float, ...]]:
    """`T=` offsets -> (NEU metres (3,), (roll, pitch, yaw) degrees)."""
    lon, lat, alt, roll, pitch, yaw = (float(field) for field in value.split("|"))
    lon += float(globals_["ReferenceLongitude"])
    lat += float(globals_["ReferenceLatitude"])
    return geodetic_to_neu(lat, lon, alt, origin), (roll, pitch, yaw)


def test_recorder_copies_the_contract_fields():
    info = synthetic_info(LAUNCH_FRAME)
    recorder = replay.EpisodeRecorder()
    frame = recorder.add(info)
    info["ownship"]["position_m"][0] = -1.0  # the env may reuse its arrays; the frame must not change
    info["missiles"][0]["position_m"][0] = -1.0
    assert frame["ownship"]["position_m"][0] == pytest.approx(OWN_VELOCITY[0] * LAUNCH_FRAME)
    assert frame["missiles"][0]["position_m"][0] == pytest.approx(OWN_START[0] + OWN_VELOCITY[0] * LAUNCH_FRAME)
    assert set(frame) == {"time_s", "ownship", "opponent", "missiles", "options"}
    assert "missiles_left" not in frame["ownship"]
    assert recorder.episode is None and len(recorder.frames) == 1


def test_acmi_file_parses_back_to_the_frames(tmp_path, frames):
    origin = Origin()
    path = replay.write_acmi(tmp_path / "episode.acmi", frames, origin=origin, title="test, with comma")
    parsed = parse_acmi(path.read_text(encoding="utf-8"))

    assert parsed["header"] == ["FileType=text/acmi/tacview", "FileVersion=2.1"]
    assert parsed["globals"]["ReferenceTime"].endswith("Z")
    assert parsed["globals"]["Title"] == "test, with comma"
    times = [frame["time"] for frame in parsed["frames"]]
    assert times == pytest.approx([frame["time_s"] for frame in frames]) and np.all(np.diff(times) > 0)

    own_id, opp_id = replay.ACMI_IDS["ownship"], replay.ACMI_IDS["opponent"]
    missile_id = replay.MISSILE_ID_BASE
    first = parsed["frames"][0]["objects"]
    assert first[own_id]["Color"] == "Blue" and first[opp_id]["Color"] == "Red"
    assert first[own_id]["Type"] == "Air+FixedWing" and first[own_id]["Name"] == "F-16"
    assert "Color" not in parsed["frames"][1]["objects"][own_id]  # static properties only on first appearance
    launch = parsed["frames"][LAUNCH_FRAME]["objects"][missile_id]
    assert launch["Type"] == "Weapon+Missile" and launch["Parent"] == f"{own_id:x}" and launch["Color"] == "Blue"

    for index, (frame, parsed_frame) in enumerate(zip(frames, parsed["frames"], strict=True)):
        objects = parsed_frame["objects"]
        assert own_id in objects
        assert (opp_id in objects) == (index <= IMPACT_FRAME)
        assert (missile_id in objects) == (LAUNCH_FRAME <= index <= IMPACT_FRAME)
        for name, object_id in replay.ACMI_IDS.items():
            if object_id not in objects:
                continue
            position, (roll, pitch, yaw) = decode_transform(objects[object_id]["T"], parsed["globals"], origin)
            np.testing.assert_allclose(position, frame[name]["position_m"], atol=1.0)
            assert roll == pytest.approx(math.degrees(frame[name]["roll_rad"]), abs=0.01)
            assert pitch == pytest.approx(math.degrees(frame[name]["pitch_rad"]), abs=0.01)
            assert yaw == pytest.approx(math.degrees(frame[name]["heading_rad"]) % 360.0, abs=0.01)
        if missile_id in objects:
            position, (_, _, yaw) = decode_transform(objects[missile_id]["T"], parsed["globals"], origin)
            np.testing.assert_allclose(position, frame["missiles"][0]["position_m"], atol=1.0)
            north, east, _ = frame["missiles"][0]["velocity_mps"]
            assert yaw == pytest.approx(math.degrees(math.atan2(east, north)) % 360.0, abs=0.01)

    removals = [(index, removed) for index, frame in enumerate(parsed["frames"]) for removed in frame["removed"]]
    assert sorted(removals) == [(IMPACT_FRAME, opp_id), (IMPACT_FRAME, missile_id)]
    events = parsed["frames"][IMPACT_FRAME]["events"]
    assert ["Destroyed", f"{opp_id:x}", "opponent lost"] in events and ["Message", f"{missile_id:x}", "hit"] in events


def test_acmi_removes_a_missile_that_drops_out_of_the_list(tmp_path, frames):
    frames[LAUNCH_FRAME + 2]["missiles"] = []  # an env that forgets ended missiles instead of flagging them
    parsed = parse_acmi(replay.write_acmi(tmp_path / "episode.acmi", frames[: LAUNCH_FRAME + 3]).read_text())
    assert parsed["frames"][LAUNCH_FRAME + 2]["removed"] == [replay.MISSILE_ID_BASE]


def test_track_plot_is_a_nonblank_png(tmp_path, frames):
    path = replay.plot_tracks(tmp_path / "tracks.png", frames, title="synthetic", figsize=(6.0, 4.5), dpi=80)
    pixels = image.imread(path)
    assert pixels.shape[:2] == (360, 480)
    assert float(pixels[..., :3].var()) > 0.0
    assert sorted(item.name for item in tmp_path.iterdir()) == ["tracks.png"]  # no temporary left behind


class StraightLineEnv(gymnasium.Env):
    """Ownship flies north at the commanded speed; the opponent is lost at step `horizon` (terminated)."""

    observation_space = gymnasium.spaces.Box(-np.inf, np.inf, (1,), np.float64)
    action_space = gymnasium.spaces.Box(0.0, 400.0, (1,), np.float64)

    def __init__(self, horizon: int = 4):
        self.horizon = horizon

    def _info(self) -> dict:
        alive = self.step_count < self.horizon
        info = {
            "time_s": 0.2 * self.step_count,
            "ownship": aircraft_info(self.position, (0.0, 0.0, 0.0), 250.0, True),
            "opponent": aircraft_info(OPP_START, OPP_ATTITUDE, 240.0, alive),
            "missiles": [],
        }
        if not alive:
            info["episode"] = {"end_cause": "opponent_lost", "success": True}
        return info

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.step_count, self.position = 0, OWN_START + np.array([self.np_random.uniform(-100.0, 100.0), 0.0, 0.0])
        return self.position[:1].copy(), self._info()

    def step(self, action):
        self.step_count += 1
        self.position = self.position + np.array([0.2 * float(action[0]), 0.0, 0.0])
        return self.position[:1].copy(), 0.0, self.step_count >= self.horizon, False, self._info()


def test_record_episode_stops_at_the_end_and_at_max_steps():
    env = StraightLineEnv(horizon=4)
    policy_calls = []

    def policy(obs, info):
        policy_calls.append(info["time_s"])
        return np.array([300.0])

    frames, episode = replay.record_episode(env, policy, seed=3)
    assert len(frames) == 5 and policy_calls == pytest.approx([0.0, 0.2, 0.4, 0.6])
    assert episode == {"end_cause": "opponent_lost", "success": True}
    assert not frames[-1]["opponent"]["alive"] and frames[-2]["opponent"]["alive"]
    np.testing.assert_allclose(np.diff([frame["ownship"]["position_m"][0] for frame in frames]), 60.0)
    again, _ = replay.record_episode(env, policy, seed=3)
    assert again[0]["ownship"]["position_m"][0] == frames[0]["ownship"]["position_m"][0]  # same seed, same start

    frames, episode = replay.record_episode(env, policy, seed=3, max_steps=2)
    assert len(frames) == 3 and episode is None


def test_option_events_are_read_from_the_env_texts_and_marked_in_the_acmi(tmp_path):
    events = [
        "ownship fired missile 3",
        "opponent defeated missile 3 with a countermeasure",
        "missile 3 of ownship missed",
        "ownship shot down opponent with the gun",
        "mid-air collision",
    ]
    assert replay.option_events(events) == [("ownship", "missile"), ("opponent", "countermeasure"), ("ownship", "gun")]
    infos = [synthetic_info(step) for step in range(3)]
    infos[1]["events"] = events[:2]
    frames = [replay.frame_from_info(info) for info in infos]
    assert [frame["options"] for frame in frames] == [[], [("ownship", "missile"), ("opponent", "countermeasure")], []]
    lines = replay.acmi_lines(frames)
    own, opp = (f"{replay.ACMI_IDS[name]:x}" for name in ("ownship", "opponent"))
    assert f"0,Event=Message|{own}|missile" in lines and f"0,Event=Message|{opp}|countermeasure" in lines
    assert replay.plot_tracks(tmp_path / "tracks.png", frames).stat().st_size > 0
