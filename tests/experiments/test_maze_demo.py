"""The maze demo entry point, run as a subprocess with a tiny budget."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from paths import REPOSITORY

pytestmark = pytest.mark.e2e


@pytest.mark.timeout(300)
def test_maze_demo_writes_metrics_and_pictures(tmp_path):
    command = [sys.executable, "-m", "experiments.maze_demo", "--num-envs", "16", "--num-steps", "100"]
    result = subprocess.run(
        [*command, "--out-dir", str(tmp_path)], cwd=REPOSITORY, capture_output=True, text=True, timeout=280
    )
    assert result.returncode == 0, result.stderr[-4000:]
    assert "waypoint_follower" in result.stdout and "random" in result.stdout

    config = json.loads((tmp_path / "config.json").read_text())
    assert config["num_envs"] == 16 and config["num_steps"] == 100 and config["difficulty"] == "easy"
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    for split in ("train", "test"):
        follower, random = metrics["waypoint_follower"][split], metrics["random"][split]
        assert follower["episodes"] > 0
        assert follower["success"] > random["success"]
    for name in ("episode_random", "episode_waypoint_follower", "heatmap_random", "heatmap_waypoint_follower"):
        png = tmp_path / f"{name}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert str(png) in result.stdout
