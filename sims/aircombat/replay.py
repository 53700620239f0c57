"""Episode replays of the air-combat env: a frame recorder, Tacview ACMI files and a 3-D track picture.

Everything here reads only the env's documented per-step `info` contract (`time_s`, `ownship`/`opponent`,
`missiles`, `episode` at the end), so it works with any gymnasium env that follows it. Pure numpy/matplotlib;
no jsbsim import.

A frame (one per `add(info)`) is a plain dict:
    time_s: float, simulated seconds since reset.
    ownship, opponent: dicts with position_m (3,) float64 north/east/up metres, roll_rad, pitch_rad,
        heading_rad, airspeed_mps (floats) and alive (bool).
    missiles: list of dicts with id (int), launcher ("ownship" | "opponent"), position_m (3,),
        velocity_mps (3,) (NEU), active (bool) and result (str).
    options: list of (side, option) of the options executed in that step (`option_events` of info["events"]):
        side "ownship" | "opponent", option "missile" | "gun" | "countermeasure".
"""

from __future__ import annotations

import math
import os
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from sims.aircombat.geometry import Origin, neu_to_geodetic

AIRCRAFT = ("ownship", "opponent")
AIRCRAFT_KEYS = ("roll_rad", "pitch_rad", "heading_rad", "airspeed_mps")
COLORS = {"ownship": "Blue", "opponent": "Red"}  # Tacview colour names; the plot uses the same hues
PLOT_COLORS = {"ownship": "tab:blue", "opponent": "tab:red"}
# ACMI object ids are hexadecimal and 0 is the global object; missiles get MISSILE_ID_BASE + their episode id
ACMI_IDS = {"ownship": 0x101, "opponent": 0x102}
MISSILE_ID_BASE = 0x1000
DEFAULT_ORIGIN = Origin()  # LAG's battle-field centre, 60 N 120 E
REFERENCE_TIME = "2024-01-01T00:00:00Z"  # a fixed date keeps files reproducible; Tacview only needs some UTC time


def frame_from_info(info: dict) -> dict:
    """A compact copy of one step's `info` (see the module docstring for the keys); arrays are copied."""
    frame = {"time_s": float(info["time_s"])}
    for name in AIRCRAFT:
        source = info[name]
        aircraft = {key: float(source[key]) for key in AIRCRAFT_KEYS}
        aircraft["position_m"] = np.array(source["position_m"], dtype=np.float64)  # (3,)
        aircraft["alive"] = bool(source["alive"])
        frame[name] = aircraft
    frame["missiles"] = [
        {
            "id": int(missile["id"]),
            "launcher": str(missile["launcher"]),
            "position_m": np.array(missile["position_m"], dtype=np.float64),  # (3,)
            "velocity_mps": np.array(missile["velocity_mps"], dtype=np.float64),  # (3,)
            "active": bool(missile["active"]),
            "result": str(missile["result"]),
        }
        for missile in info.get("missiles", [])
    ]
    frame["options"] = option_events(info.get("events", []))
    return frame


# the env's event texts of an executed option (sims/aircombat/env.py `_execute`) -> the option's name
OPTION_EVENTS = (("fired missile", "missile"), ("with a countermeasure", "countermeasure"), ("with the gun", "gun"))
OPTION_MARKERS = {
    "missile": ("^", "missile launch"),
    "countermeasure": ("*", "countermeasure"),
    "gun": ("P", "gun kill"),
}


def option_events(events: list[str]) -> list[tuple[str, str]]:
    """(side, option) of every executed option among one step's event texts ("ownship fired missile 3", ...)."""
    found = []
    for text in events:
        side = text.split(" ", 1)[0]
        for phrase, option in OPTION_EVENTS:
            if side in AIRCRAFT and phrase in text:
                found.append((side, option))
    return found


class EpisodeRecorder:
    """Keeps one frame per `add(info)`: call it after `reset` and after every `step`."""

    def __init__(self) -> None:
        self._frames: list[dict] = []
        self.episode: dict | None = None  # `info["episode"]` of the last frame that had one

    def add(self, info: dict) -> dict:
        """Record `info` as a frame and return the frame."""
        frame = frame_from_info(info)
        self._frames.append(frame)
        if "episode" in info:
            self.episode = dict(info["episode"])
        return frame

    @property
    def frames(self) -> list[dict]:
        """The frames so far, oldest first (a new list; the frames themselves are shared)."""
        return list(self._frames)


def record_episode(env, policy: Callable, seed: int, max_steps: int | None = None) -> tuple[list[dict], dict | None]:
    """Run one episode of a gymnasium env and record it.

    `policy(obs, info) -> action`. Stops at terminated or truncated, or after `max_steps` steps. Returns
    (frames, episode_info): len(frames) = steps + 1 (the reset frame first); episode_info is the final
    `info["episode"]`, None if the loop stopped at `max_steps` before the env ended the episode.
    """
    recorder = EpisodeRecorder()
    obs, info = env.reset(seed=seed)
    recorder.add(info)
    steps = 0
    while max_steps is None or steps < max_steps:
        obs, _, terminated, truncated, info = env.step(policy(obs, info))
        recorder.add(info)
        steps += 1
        if terminated or truncated:
            break
    return recorder.frames, recorder.episode


def atomic_write(path: str | Path, write: Callable) -> Path:
    """Call `write(binary_file)` on a temporary file beside `path`, then rename it onto `path`.

    Readers never see half a file. (experiments/harness/reporting.py has the same helper, but sims/ must not depend
    on the experiment entry points.)
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(handle, "wb") as file:
            write(file)
        os.chmod(temporary, 0o644)  # mkstemp makes 0600; replays are meant to be shared
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise
    return path


# ---------------------------------------------------------------------------------------------------------
# Tacview ACMI 2.1 text format, after Tacview's published "Technical Reference - ACMI flight recordings 2.1"
# (https://www.tacview.net/documentation/acmi/en/). What we use of it:
#   * the two mandatory header lines, then global properties on object id 0 (`0,ReferenceTime=...`);
#     with ReferenceLongitude/ReferenceLatitude set, every object's longitude/latitude is an offset from them;
#   * `#<seconds>` starts a time frame, seconds after ReferenceTime;
#   * `<hex id>,T=Lon|Lat|Alt|Roll|Pitch|Yaw,Prop=Value,...`: degrees and metres (altitude MSL); roll positive
#     right wing down, pitch positive nose up, yaw clockwise from true north; commas in values escaped `\,`;
#   * `-<hex id>` removes an object; `0,Event=Destroyed|<id>|text` and `0,Event=Message|<id>|text` annotate.
# Static properties (Name, Type, Color, Coalition, Parent) are written once, on an object's first line; the
# transform is written in full (all six fields) and TAS every frame, without the format's empty-field deltas.
# ---------------------------------------------------------------------------------------------------------


def acmi_number(value: float, decimals: int) -> str:
    """Fixed-point text without trailing zeros (the format allows any decimal number; this keeps files small)."""
    text = f"{value:.{decimals}f}".rstrip("0").rstrip(".")
    return "0" if text in ("", "-0") else text


def _escape(text: str) -> str:
    return text.replace("\\", "\\\\").replace(",", "\\,").replace("\n", " ")


def _transform(position_m: np.ndarray, roll_rad: float, pitch_rad: float, yaw_rad: float, origin: Origin) -> str:
    """`T=` value: longitude/latitude as offsets from the origin (ReferenceLongitude/Latitude), angles in degrees."""
    lat, lon, alt = neu_to_geodetic(position_m, origin)
    fields = (
        acmi_number(lon - origin.lon_deg, 7),  # 1e-7 deg is about 1 cm
        acmi_number(lat - origin.lat_deg, 7),
        acmi_number(alt, 2),
        acmi_number(math.degrees(roll_rad), 2),
        acmi_number(math.degrees(pitch_rad), 2),
        acmi_number(math.degrees(yaw_rad) % 360.0, 2),
    )
    return "T=" + "|".join(fields)


def _missile_attitude(velocity_mps: np.ndarray) -> tuple[float, float]:
    """(pitch, yaw) in radians of a missile flying along its NEU velocity (a missile has no roll we track)."""
    north, east, up = (float(v) for v in velocity_mps)
    return math.atan2(up, math.hypot(north, east)), math.atan2(east, north)


def acmi_header(origin: Origin, title: str) -> list[str]:
    return [
        "FileType=text/acmi/tacview",
        "FileVersion=2.1",
        f"0,ReferenceTime={REFERENCE_TIME}",
        f"0,ReferenceLongitude={origin.lon_deg}",
        f"0,ReferenceLatitude={origin.lat_deg}",
        f"0,Title={_escape(title)}",
        "0,DataSource=JSBSim",
        "0,DataRecorder=sims.aircombat.replay",
    ]


class AcmiObjects:
    """One episode's objects in an ACMI file: their ids (shifted by `offset`, so that several episodes share one
    file), the name prefix, and which were introduced (static properties written) or removed for good."""

    def __init__(self, offset: int = 0, label: str = ""):
        self.offset, self.label = offset, label
        self.introduced: set[int] = set()
        self.removed: set[int] = set()

    def frame_lines(self, frame: dict, origin: Origin) -> list[str]:
        """The object lines of one frame (its time line excluded)."""
        lines, prefix = [], f"{self.label} " if self.label else ""
        aircraft_ids = {self.offset + ACMI_IDS[name] for name in AIRCRAFT}
        for name in AIRCRAFT:
            aircraft, object_id = frame[name], self.offset + ACMI_IDS[name]
            if object_id in self.removed:
                continue
            attitude = (aircraft["roll_rad"], aircraft["pitch_rad"], aircraft["heading_rad"])  # heading = yaw
            line = f"{object_id:x},{_transform(aircraft['position_m'], *attitude, origin)}"
            line += f",TAS={acmi_number(aircraft['airspeed_mps'], 1)}"
            if object_id not in self.introduced:
                coalition = "Allies" if name == "ownship" else "Enemies"
                line += (
                    f",Name=F-16,Type=Air+FixedWing,Color={COLORS[name]},Coalition={coalition},"
                    f"Pilot={_escape(prefix + name)}"
                )
                self.introduced.add(object_id)
            lines.append(line)
            for side, option in frame.get("options", []):  # Tacview shows messages on the object's timeline
                if side == name:
                    lines.append(f"0,Event=Message|{object_id:x}|{option}")
            if not aircraft["alive"]:  # last position where it was lost, then off the battlefield
                lines += [f"0,Event=Destroyed|{object_id:x}|{_escape(prefix + name)} lost", f"-{object_id:x}"]
                self.removed.add(object_id)
        for missile in frame["missiles"]:
            object_id = self.offset + MISSILE_ID_BASE + missile["id"]
            if object_id in self.removed:
                continue
            pitch, yaw = _missile_attitude(missile["velocity_mps"])
            line = f"{object_id:x},{_transform(missile['position_m'], 0.0, pitch, yaw, origin)}"
            if object_id not in self.introduced:
                launcher = self.offset + ACMI_IDS[missile["launcher"]]
                line += f",Name=AIM-120,Type=Weapon+Missile,Color={COLORS[missile['launcher']]},Parent={launcher:x}"
                self.introduced.add(object_id)
            lines.append(line)
            if not missile["active"]:
                lines += [f"0,Event=Message|{object_id:x}|{_escape(missile['result'])}", f"-{object_id:x}"]
                self.removed.add(object_id)
        # a missile listed before but absent now has ended without a last report: remove it all the same
        listed = {self.offset + MISSILE_ID_BASE + missile["id"] for missile in frame["missiles"]}
        for object_id in sorted(self.introduced - self.removed - listed - aircraft_ids):
            lines.append(f"-{object_id:x}")
            self.removed.add(object_id)
        return lines


def acmi_lines(frames: list[dict], origin: Origin = DEFAULT_ORIGIN, title: str = "Air-combat episode") -> list[str]:
    """The ACMI 2.1 text lines (no newlines) of an episode's frames; see `write_acmi`."""
    lines, objects = acmi_header(origin, title), AcmiObjects()
    for frame in frames:
        lines.append(f"#{acmi_number(frame['time_s'], 4)}")
        lines += objects.frame_lines(frame, origin)
    return lines


def write_acmi(
    path: str | Path, frames: list[dict], origin: Origin = DEFAULT_ORIGIN, title: str = "Air-combat episode"
) -> Path:
    """Write the frames as a Tacview ACMI 2.1 text file (open it in Tacview), atomically. Returns the path.

    Ownship is object 101 (blue), opponent 102 (red), missile k is 1000 + k in hex, coloured by its launcher.
    Coordinates are offsets from `origin`, which must be the origin the env's NEU frame was built around.
    """
    text = "\n".join(acmi_lines(frames, origin, title)) + "\n"
    return atomic_write(path, lambda file: file.write(text.encode("utf-8")))


def aircraft_track(frames: list[dict], name: str) -> np.ndarray:
    """(T, 3) east/north/up km of one aircraft, up to and including the frame where it was lost."""
    points = []
    for frame in frames:
        aircraft = frame[name]
        points.append(aircraft["position_m"][[1, 0, 2]] / 1000.0)
        if not aircraft["alive"]:
            break
    return np.array(points).reshape(-1, 3)


def missile_tracks(frames: list[dict]) -> dict[int, tuple[str, np.ndarray]]:
    """Missile id -> (launcher, (T, 3) east/north/up km while it flew, its last report included)."""
    tracks: dict[int, tuple[str, list]] = {}
    ended: set[int] = set()
    for frame in frames:
        for missile in frame["missiles"]:
            if missile["id"] in ended:
                continue
            _, points = tracks.setdefault(missile["id"], (missile["launcher"], []))
            points.append(missile["position_m"][[1, 0, 2]] / 1000.0)
            if not missile["active"]:
                ended.add(missile["id"])
    return {key: (launcher, np.array(points)) for key, (launcher, points) in tracks.items()}


def plot_tracks(
    path: str | Path,
    frames: list[dict],
    title: str = "Air-combat episode",
    figsize: tuple[float, float] = (8.0, 6.0),
    dpi: int = 100,
) -> Path:
    """A 3-D picture of the episode as PNG (figsize * dpi pixels), written atomically. Returns the path.

    Aircraft tracks solid (ownship blue, opponent red), missile tracks dashed in their launcher's colour, start
    (circle) and end (square) markers, a cross where an aircraft was lost, and the executed options on the
    track of the side that used them (missile launch triangle, countermeasure star, gun kill plus). Axes in km:
    east, north, altitude. East and north share one scale; altitude is stretched to at least a third of the box
    so that climbs show. Uses matplotlib's object API on the Agg canvas (no pyplot, so no global figure state).
    """
    figure = Figure(figsize=figsize, dpi=dpi)
    FigureCanvasAgg(figure)
    axes = figure.add_subplot(projection="3d")
    everything = []
    for name in AIRCRAFT:
        track, color = aircraft_track(frames, name), PLOT_COLORS[name]
        if len(track) == 0:
            continue
        everything.append(track)
        axes.plot(*track.T, color=color, linewidth=1.6, label=name)
        axes.scatter(*track[0], color=color, marker="o", s=30)
        axes.scatter(*track[-1], color=color, marker="s", s=30)
        if not frames[len(track) - 1][name]["alive"]:
            axes.scatter(*track[-1], color="black", marker="X", s=120, zorder=10, label=f"{name} lost")
    labelled: set[str] = set()
    for launcher, track in missile_tracks(frames).values():
        everything.append(track)
        label = None if launcher in labelled else f"{launcher} missiles"
        labelled.add(launcher)
        axes.plot(*track.T, color=PLOT_COLORS[launcher], linestyle="--", linewidth=1.0, label=label)
    for option, (marker, label) in OPTION_MARKERS.items():
        for name in AIRCRAFT:
            points = [
                frame[name]["position_m"][[1, 0, 2]] / 1000.0
                for frame in frames
                for side, used in frame.get("options", [])
                if side == name and used == option
            ]
            if points:
                axes.scatter(
                    *np.array(points).T,
                    color=PLOT_COLORS[name],
                    marker=marker,
                    s=70,
                    edgecolors="black",
                    linewidths=0.6,
                    zorder=11,
                    label=f"{name} {label}",
                )
    if everything:
        points = np.concatenate(everything)  # (N, 3) km
        low, high = points.min(axis=0), points.max(axis=0)
        centre, span = (low + high) / 2.0, max(float((high - low)[:2].max()), 1.0)
        axes.set_xlim(centre[0] - span / 2, centre[0] + span / 2)
        axes.set_ylim(centre[1] - span / 2, centre[1] + span / 2)
        height = max(float(high[2] - low[2]), 0.1)
        axes.set_zlim(low[2] - 0.05 * height, high[2] + 0.05 * height)
        axes.set_box_aspect((1.0, 1.0, max(min(height / span, 1.0), 1.0 / 3.0)))
    axes.set_xlabel("east (km)")
    axes.set_ylabel("north (km)")
    axes.set_zlabel("altitude (km)")
    axes.set_title(title, fontsize=10)
    handles, labels = axes.get_legend_handles_labels()
    for marker, label in (("o", "start"), ("s", "end")):  # one grey legend entry for both aircraft's markers
        handles.append(Line2D([], [], color="grey", marker=marker, linestyle=""))
        labels.append(label)
    axes.legend(handles, labels, loc="upper left", fontsize=8)
    return atomic_write(path, lambda file: figure.savefig(file, format="png", dpi=dpi))
