"""Pictures and Tacview files of several episodes branched from one state (experiments.modes, paper Fig. 1).

The branches share their time axis (each starts at the branch point); every branch's aircraft and missiles are
objects of their own, named with the branch's label. Pure numpy/matplotlib, no jsbsim import.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from sims.aircombat import replay
from sims.aircombat.geometry import Origin

BRANCH_ID_STRIDE = 0x10000  # branch b's objects are ids + (b + 1) * stride: no two branches share an id


def branch_acmi_lines(
    branches: list[tuple[str, list[dict]]], origin: Origin = replay.DEFAULT_ORIGIN, title: str = "Branches of one state"
) -> list[str]:
    """One ACMI file of several episodes that share their time axis (experiments.modes' branches of one state):
    every (label, frames) pair's aircraft and missiles as objects of their own, named with the label."""
    lines = replay.acmi_header(origin, title)
    objects = [replay.AcmiObjects((index + 1) * BRANCH_ID_STRIDE, label) for index, (label, _) in enumerate(branches)]
    for step in range(max(len(frames) for _, frames in branches)):
        present = [(index, frames[step]) for index, (_, frames) in enumerate(branches) if step < len(frames)]
        lines.append(f"#{replay.acmi_number(present[0][1]['time_s'], 4)}")
        for index, frame in present:
            lines += objects[index].frame_lines(frame, origin)
    return lines


def plot_branches(
    path: str | Path,
    branches: list[tuple[str, list[dict]]],
    title: str = "Branches of one state",
    figsize: tuple[float, float] = (9.0, 7.0),
    dpi: int = 100,
) -> Path:
    """The 3-D tracks of several episodes from one branch point (experiments.modes), one colour per branch.

    Each branch's ownship track is a solid line in its colour, the opponent's a thin dotted one in the same colour,
    its missiles dashed; the ownship's missile launches (triangle) and countermeasures (star) are marked on its
    track and a cross marks a lost aircraft. Axes in km (east, north, altitude), as `plot_tracks`.
    """
    figure = Figure(figsize=figsize, dpi=dpi)
    FigureCanvasAgg(figure)
    axes = figure.add_subplot(projection="3d")
    palette = matplotlib.colormaps["tab10" if len(branches) <= 10 else "tab20"]
    everything = []
    for index, (label, frames) in enumerate(branches):
        color = palette(index % 20)
        for name, style in (
            ("ownship", {"linewidth": 1.6, "label": label}),
            ("opponent", {"linewidth": 0.8, "linestyle": ":"}),
        ):
            track = replay.aircraft_track(frames, name)
            if not len(track):
                continue
            everything.append(track)
            axes.plot(*track.T, color=color, **style)
            if not frames[len(track) - 1][name]["alive"]:
                axes.scatter(*track[-1], color="black", marker="X", s=80, zorder=10)
        for _, track in replay.missile_tracks(frames).values():
            everything.append(track)
            axes.plot(*track.T, color=color, linestyle="--", linewidth=0.8)
        for option in ("missile", "countermeasure"):
            points = [
                frame["ownship"]["position_m"][[1, 0, 2]] / 1000.0
                for frame in frames
                for side, used in frame.get("options", [])
                if side == "ownship" and used == option
            ]
            if points:
                axes.scatter(
                    *np.array(points).T,
                    color=color,
                    marker=replay.OPTION_MARKERS[option][0],
                    s=70,
                    edgecolors="black",
                    linewidths=0.6,
                    zorder=11,
                )
    start = branches[0][1][0]["ownship"]["position_m"][[1, 0, 2]] / 1000.0
    axes.scatter(*start, color="tab:green", marker="s", s=60, edgecolors="black", label="branch point", zorder=12)
    if everything:
        points = np.concatenate(everything)
        low, high = points.min(axis=0), points.max(axis=0)
        centre, span = (low + high) / 2.0, max(float((high - low)[:2].max()), 0.5)
        axes.set_xlim(centre[0] - span / 2, centre[0] + span / 2)
        axes.set_ylim(centre[1] - span / 2, centre[1] + span / 2)
    axes.set_xlabel("east (km)")
    axes.set_ylabel("north (km)")
    axes.set_zlabel("altitude (km)")
    axes.set_title(title, fontsize=9)
    handles, labels = axes.get_legend_handles_labels()
    for option in ("missile", "countermeasure"):
        handles.append(Line2D([], [], color="grey", marker=replay.OPTION_MARKERS[option][0], linestyle=""))
        labels.append(f"ownship {replay.OPTION_MARKERS[option][1]}")
    axes.legend(handles, labels, loc="upper left", fontsize=7, ncol=2)
    return replay.atomic_write(path, lambda file: figure.savefig(file, format="png", dpi=dpi))


def write_branch_acmi(
    path: str | Path,
    branches: list[tuple[str, list[dict]]],
    origin: Origin = replay.DEFAULT_ORIGIN,
    title: str = "Branches of one state",
) -> Path:
    """`branch_acmi_lines` written as a Tacview ACMI 2.1 text file, atomically. Returns the path."""
    text = "\n".join(branch_acmi_lines(branches, origin, title)) + "\n"
    return replay.atomic_write(path, lambda file: file.write(text.encode("utf-8")))
