"""The air-combat demo entry point end to end: one scripted episode, a Tacview replay and a track picture."""

import json
import subprocess
import sys

import pytest

pytestmark = [pytest.mark.jsbsim, pytest.mark.e2e]

pytest.importorskip("jsbsim")


@pytest.mark.timeout(120)
def test_demo_writes_a_replay_a_picture_and_metrics(tmp_path):
    out = tmp_path / "demo"
    cmd = [sys.executable, "-m", "experiments.aircombat_demo", "--scenario", "easy", "--seed", "1"]
    cmd += ["--out-dir", str(out)]
    subprocess.run(cmd, check=True, capture_output=True, text=True, timeout=110)
    summary = json.loads((out / "episode.json").read_text())
    assert summary["episode"]["success"] and summary["episode"]["end_cause"].startswith("opponent_shot_down")
    assert any("fired missile" in event for event in summary["events"])
    acmi = (out / "replay.acmi").read_text().splitlines()
    assert acmi[:2] == ["FileType=text/acmi/tacview", "FileVersion=2.1"]
    assert sum(line.startswith("#") for line in acmi) == summary["episode"]["length"] + 1
    assert (out / "tracks.png").stat().st_size > 10_000
