"""`python -m experiments.maze --algo paddpg|pdqn|mpdqn|hyar` end to end at the tiny preset, and the
off-policy config rules (the algorithm's values, the user's fields on top, clear errors)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

import experiments
from experiments.maze_config import ConfigError, preset_config, resolve
from tart_jax.baselines import OFF_POLICY_ALGORITHMS

REPOSITORY = Path(__file__).resolve().parents[1]


@pytest.mark.timeout(600)
def test_every_off_policy_algo_runs_end_to_end(tmp_path):
    """All four CLIs run side by side (two CPU devices each), each writing a full set of outputs."""
    environment = os.environ | {
        "XLA_FLAGS": experiments.default_xla_flags({"TART_CPU_DEVICES": "1"}),
        "JAX_PLATFORMS": "cpu",
    }
    processes = {}
    for algo in OFF_POLICY_ALGORITHMS:
        command = [sys.executable, "-m", "experiments.maze", "--preset", "tiny", "--seeds", "1", "--algo", algo,
                   "--out-dir", str(tmp_path), "--name", algo]  # fmt: skip
        processes[algo] = subprocess.Popen(command, cwd=REPOSITORY, env=environment, stdout=subprocess.PIPE,
                                           stderr=subprocess.PIPE, text=True)  # fmt: skip
    try:
        for algo, process in processes.items():
            stdout, stderr = process.communicate(timeout=540)
            assert process.returncode == 0, f"{algo}:\n{stderr[-4000:]}"
            summary = json.loads((tmp_path / algo / "summary.json").read_text())
            config = json.loads((tmp_path / algo / "config.json").read_text())
            assert config["algo"] == algo and config["offpolicy"]["replay_size"] == 512
            assert summary["algo"] == algo and 0.0 <= summary["test"]["success"]["mean"] <= 1.0
            assert (tmp_path / algo / "learning_curve.png").exists() and (tmp_path / algo / "checkpoints").exists()
    finally:
        for process in processes.values():
            if process.poll() is None:
                process.kill()


def test_off_policy_config_rules():
    resolved = resolve(preset_config("default", algo="pdqn"))
    assert resolved.offpolicy.tau_critic == 0.1 and resolved.offpolicy.critic_lr == 1e-3  # P-DQN's values
    assert resolve(preset_config("default", algo="paddpg")).offpolicy.replay_batch == 32
    assert resolve(preset_config("default", algo="hyar")).offpolicy.tau_actor == 0.005
    mine = resolve(preset_config("default", algo="hyar", offpolicy={"tau_actor": 0.02, "latent_dim": 4}))
    assert mine.offpolicy.tau_actor == 0.02 and mine.offpolicy.latent_dim == 4
    assert not resolve(preset_config("default", algo="pdqn")).train.use_representation
    with pytest.raises(ConfigError, match="replay_size"):
        resolve(preset_config("default", algo="pdqn", offpolicy={"replay_size": 1000}))
    with pytest.raises(ConfigError, match="tau_critic"):
        resolve(preset_config("default", algo="pdqn", offpolicy={"tau_critic": 0.0}))
