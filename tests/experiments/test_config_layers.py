"""The config layers (defaults, preset, algorithm's switches, what the user gave) with "given" taken from the command
line, the keyword arguments or the sweep file, and the faults a long run meets: a truncated checkpoint, a
checkpoints/ that cannot be written, a cut config.json, a non-finite hyperparameter."""

from __future__ import annotations

import os

import numpy as np
import pytest

from experiments import maze as experiment
from experiments.harness import checkpointing, config_layers
from experiments.harness.config_layers import ConfigError
from tart_jax.config import TrainConfig


@pytest.mark.timeout(60)
def test_a_value_given_equal_to_the_presets_still_beats_the_algorithm():
    default_warmup = TrainConfig().warmup_updates
    parsed = experiment.parse_args(["--algo", "hppo", "--train.warmup-updates", str(default_warmup)])
    assert parsed.train.warmup_updates == default_warmup and not parsed.train.use_representation
    assert experiment.resolve(parsed).train.warmup_updates == default_warmup  # resolve keeps the layered sections
    assert experiment.parse_args(["--algo", "hppo"]).train.warmup_updates == 0  # not given: the algorithm's switch
    kwargs = experiment.preset_config("default", algo="hppo", train={"warmup_updates": default_warmup})
    assert experiment.resolve(kwargs).train.warmup_updates == default_warmup
    # a boolean's --no- form and --flag=value count as given
    no_nce = experiment.parse_args(["--preset=tiny", "--train.no-use-nce", "--train.num-envs=16"])
    assert not no_nce.train.use_nce and no_nce.train.use_vq and no_nce.train.num_envs == 16
    assert config_layers.explicit_fields(
        experiment.ExperimentConfig, ["--seeds", "3", "--train.no-use-vq", "--resume", "--name=x"]
    ) == {"seeds", "train.use_vq", "resume", "name"}


@pytest.mark.timeout(60)
def test_each_layer_beats_the_one_before():
    base = TrainConfig()
    assert experiment.preset_config("default").train == base  # defaults (the default preset sets no train field)
    tiny = experiment.preset_config("tiny", algo="tart").train
    assert tiny.num_envs == 8 and tiny.warmup_updates == 1  # the preset beats the defaults
    tiny_hppo = experiment.preset_config("tiny", algo="hppo").train
    assert tiny_hppo.num_envs == 8 and tiny_hppo.warmup_updates == 0  # the algorithm beats the preset
    mine = experiment.preset_config("tiny", algo="hppo", train={"warmup_updates": 1, "num_envs": 16}).train
    assert mine.warmup_updates == 1 and mine.num_envs == 16  # the user beats the algorithm and the preset
    assert experiment.preset_config("tiny").eval_episodes == 8  # top-level fields: the preset beats the default
    assert experiment.preset_config("tiny", eval_episodes=3).eval_episodes == 3
    pdqn = experiment.preset_config("tiny", algo="pdqn")
    assert pdqn.offpolicy.replay_size == 512 and pdqn.offpolicy.critic_lr == 1e-3  # preset and algorithm values
    # a config built by hand keeps the old inference (documented): the preset's value counts as not set
    by_hand = experiment.ExperimentConfig(algo="hppo", train=TrainConfig(num_envs=16))
    assert not by_hand.layered and experiment.resolve(by_hand).train.warmup_updates == 0
    assert experiment.resolve(by_hand).train.num_envs == 16 and experiment.resolve(by_hand).layered is False
    with pytest.raises(ConfigError, match=r"unknown train field\(s\) \['num_env'\]"):
        experiment.preset_config("tiny", train={"num_env": 4})
    with pytest.raises(ConfigError, match="preset must be one of"):
        experiment.preset_config("huge")


@pytest.mark.timeout(60)
@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--train.learning-rate", "inf"], "train: learning_rate must be finite, got inf"),
        (["--train.gamma", "nan"], "train: gamma must be finite, got nan"),
        (["--algo", "pdqn", "--offpolicy.critic-lr", "inf"], "offpolicy.critic_lr must be finite, got inf"),
    ],
)
def test_non_finite_hyperparameters_are_refused_before_compiling(args, message, capsys):
    with pytest.raises(SystemExit) as exit_code:
        experiment.main(["--preset", "tiny", *args])
    assert exit_code.value.code == 2 and message in capsys.readouterr().err


def save_two(directory):
    checkpointer = checkpointing.Checkpointer(directory)
    for step in (1, 2):
        checkpointer.save(step, {"chunk": np.asarray(step), "x": np.arange(100.0) * step})
    checkpointer.close()


@pytest.mark.timeout(120)
@pytest.mark.parametrize("victim", ["default/manifest.ocdbt", "default/_METADATA"])
def test_a_truncated_checkpoint_falls_back_to_the_one_before(victim, tmp_path, capsys):
    directory = tmp_path / "checkpoints"
    save_two(directory)
    path = directory / "2" / victim
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    checkpointer = checkpointing.Checkpointer(directory)
    assert checkpointer.latest_restorable_step() == 1
    assert int(checkpointer.restore()["chunk"]) == 1 and checkpointer.latest_step() == 1
    assert "checkpoint 2 in" in capsys.readouterr().err
    assert [p.name.split("-")[0] for p in (tmp_path / "checkpoints.unrestorable").iterdir()] == ["2"]
    checkpointer.save(2, {"chunk": np.asarray(2), "x": np.zeros(100)})  # the run saves step 2 again
    assert int(checkpointer.restore(2)["chunk"]) == 2
    checkpointer.close()


@pytest.mark.timeout(60)
def test_unwritable_checkpoints_and_a_cut_config_are_named_before_training(tmp_path, capsys):
    args = ["--preset", "tiny", "--out-dir", str(tmp_path)]
    (tmp_path / "blocked").mkdir()
    (tmp_path / "blocked" / "checkpoints").write_text("not a directory")
    with pytest.raises(SystemExit) as exit_code:
        experiment.main([*args, "--name", "blocked"])
    assert exit_code.value.code == 2 and "blocked/checkpoints is not a directory" in capsys.readouterr().err

    save_two(tmp_path / "cut" / "checkpoints")
    (tmp_path / "cut" / "config.json").write_text('{"seeds": 5, "difficulty": "ea')
    with pytest.raises(SystemExit) as exit_code:
        experiment.main([*args, "--name", "cut", "--resume"])
    error = capsys.readouterr().err
    assert exit_code.value.code == 2 and "cut/config.json is not valid JSON" in error and "line 1" in error


@pytest.mark.timeout(60)
@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into a read-only directory")
def test_a_read_only_checkpoints_directory_is_named_before_training(tmp_path, capsys):
    (tmp_path / "ro" / "checkpoints").mkdir(parents=True)
    (tmp_path / "ro" / "checkpoints").chmod(0o555)
    with pytest.raises(SystemExit) as exit_code:
        experiment.main(["--preset", "tiny", "--out-dir", str(tmp_path), "--name", "ro"])
    assert exit_code.value.code == 2 and "checkpoints is not writable" in capsys.readouterr().err
