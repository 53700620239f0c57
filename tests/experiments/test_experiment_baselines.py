"""`python -m experiments.maze --algo paddpg|pdqn|mpdqn|hyar` end to end at the tiny preset, and the
off-policy config rules (the algorithm's values, the user's fields on top, clear errors)."""

from __future__ import annotations

import json

import pytest

from experiments.maze.config import ConfigError, preset_config, resolve
from tart_jax.baselines import OFF_POLICY_ALGORITHMS


@pytest.mark.e2e
@pytest.mark.timeout(600)
def test_every_off_policy_algo_runs_end_to_end(maze_offpolicy_runs):
    """All four CLIs run side by side (one CPU device each; the session's `maze_offpolicy_runs`), each writing a full
    set of outputs."""
    assert set(maze_offpolicy_runs) == set(OFF_POLICY_ALGORITHMS)
    for algo, run_dir in maze_offpolicy_runs.items():
        summary = json.loads((run_dir / "summary.json").read_text())
        config = json.loads((run_dir / "config.json").read_text())
        assert config["algo"] == algo and config["offpolicy"]["replay_size"] == 512
        assert summary["algo"] == algo and 0.0 <= summary["test"]["success"]["mean"] <= 1.0
        assert (run_dir / "learning_curve.png").exists() and (run_dir / "checkpoints").exists()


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
