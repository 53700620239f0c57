"""Issue 33's findings on data that is lost or silently wrong, each written to fail on the code before it: a corrupt
checkpoint restoring silently, `--resume` of a run without config.json, a run whose every checkpoint fails starting
over from chunk 0, and the analysis commands moving checkpoints aside."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from experiments import maze as experiment
from experiments.harness import checkpointing, reporting
from experiments.harness.config_layers import ConfigError
from experiments.harness.progress import restore_best_params
from experiments.maze import config as maze_config

pytestmark = pytest.mark.timeout(120)


def save_two(directory: Path, size: int = 100_000) -> dict[int, dict]:
    """Checkpoints 1 and 2 of random float32 data (large enough that orbax stores it raw: a flipped byte reads)."""
    rng = np.random.default_rng(0)
    trees = {step: {"chunk": np.asarray(step), "x": rng.normal(size=size).astype(np.float32)} for step in (1, 2)}
    checkpointer = checkpointing.Checkpointer(directory)
    for step, tree in trees.items():
        checkpointer.save(step, tree)
    checkpointer.close()
    return trees


def flip_a_byte(step_dir: Path) -> Path:
    """One byte flipped in the middle of the checkpoint's largest file (what a disk or a copy can do)."""
    largest = max((p for p in step_dir.rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)
    data = bytearray(largest.read_bytes())
    data[len(data) // 2] ^= 0x40
    largest.write_bytes(bytes(data))
    return largest


def test_a_checkpoint_with_a_flipped_byte_fails_its_checksum_and_the_one_before_is_used(tmp_path, capsys):
    directory = tmp_path / "checkpoints"
    trees = save_two(directory)
    checkpointer = checkpointing.Checkpointer(directory)
    np.testing.assert_array_equal(checkpointer.restore(2)["x"], trees[2]["x"])  # intact: bit for bit
    checkpointer.close()
    flip_a_byte(directory / "2")
    checkpointer = checkpointing.Checkpointer(directory)
    with pytest.raises(checkpointing.CorruptCheckpointError, match="checkpoint 2 .* fails its checksum"):
        checkpointer.restore(2)
    assert checkpointer.latest_restorable_step() == 1
    assert "fails its checksum" in capsys.readouterr().err
    restored = checkpointer.restore()
    assert int(restored["chunk"]) == 1 and "integrity" not in restored
    np.testing.assert_array_equal(restored["x"], trees[1]["x"])
    checkpointer.close()


def test_the_integrity_key_is_reserved_and_an_old_checkpoint_without_it_still_restores(tmp_path):
    checkpointer = checkpointing.Checkpointer(tmp_path / "checkpoints")
    with pytest.raises(ValueError, match="reserved key 'integrity'"):
        checkpointer.save(1, {"integrity": np.zeros(3)})
    import orbax.checkpoint as ocp

    checkpointer.manager.save(1, args=ocp.args.StandardSave({"chunk": np.asarray(1)}), force=True)  # pre-checksum
    checkpointer.manager.wait_until_finished()
    assert int(checkpointer.restore(1)["chunk"]) == 1
    checkpointer.close()


def tiny(tmp_path: Path, *extra: str) -> list[str]:
    return ["--preset", "tiny", "--seeds", "1", "--out-dir", str(tmp_path), "--name", "t", *extra]


def test_resume_of_a_run_whose_checkpoints_all_fail_stops_instead_of_starting_over(tmp_path, capsys):
    run_dir = tmp_path / "t"
    save_two(run_dir / "checkpoints")
    # the config.json the command writes for these flags (experiments.harness.outputs.open_run_dir)
    config = experiment.resolve(experiment.preset_config("tiny", seeds=1, out_dir=str(tmp_path), name="t"))
    reporting.write_json(dataclasses.asdict(config), run_dir / "config.json")
    for step in (1, 2):
        flip_a_byte(run_dir / "checkpoints" / str(step))
    with pytest.raises(SystemExit) as stopped:
        experiment.main(tiny(tmp_path, "--resume"))
    error = capsys.readouterr().err
    assert stopped.value.code == 1 and "no checkpoint in" in error and "--restart" in error
    assert not (run_dir / "summary.json").exists() and not (run_dir / "curves.csv").exists()  # nothing rewritten


def test_checkpoints_without_their_config_json_are_neither_resumed_nor_overwritten(tmp_path, capsys):
    save_two(tmp_path / "t" / "checkpoints")
    for extra in (("--resume",), (), ("--resume", "--algo", "tart-no-nce")):
        with pytest.raises(SystemExit) as stopped:
            experiment.main(tiny(tmp_path, *extra))
        error = capsys.readouterr().err
        assert stopped.value.code == 2 and "holds checkpoints but no config.json" in error, extra
    assert not (tmp_path / "t" / "config.json").exists()


def test_an_analysis_command_never_moves_a_checkpoint_aside(tmp_path, capsys):
    directory = tmp_path / "checkpoints"
    save_two(directory)
    flip_a_byte(directory / "2")
    before = sorted(str(p.relative_to(tmp_path)) for p in tmp_path.rglob("*"))
    with pytest.raises(KeyError):  # the stand-in trees hold no "state"; what matters is the disk
        restore_best_params(directory, {"x": np.zeros(3)})
    assert "left in place" in capsys.readouterr().err
    assert sorted(str(p.relative_to(tmp_path)) for p in tmp_path.rglob("*")) == before
    assert not (tmp_path / "checkpoints.unrestorable").exists()


@pytest.mark.jsbsim
def test_ship_refuses_a_tiny_opponent_that_would_replace_the_shipped_one(tmp_path, capsys):
    from experiments.opponent import training as opponent

    shipped = opponent.SHIPPED.read_bytes()
    for argv in (["--preset", "tiny"], ["--max-steps", "24"]):
        with pytest.raises(SystemExit) as stopped:
            opponent.main([*argv, "--generations", "1", "--ship", "--out-dir", str(tmp_path)])
        error = capsys.readouterr().err
        assert stopped.value.code == 2 and "--ship replaces the shipped opponent" in error and "--force" in error
    assert opponent.SHIPPED.read_bytes() == shipped and not any(tmp_path.iterdir())  # nothing trained or written


@pytest.mark.jsbsim
@pytest.mark.parametrize("option", [1.7, 3.99, -0.5, "2", True, np.float32(1.0)])
def test_an_option_that_is_not_an_integer_is_refused_not_truncated(option):
    from sims.aircombat import duels
    from sims.aircombat.env import AirCombatEnv

    env = AirCombatEnv("easy")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="a_d must be an integer option"):
        env.step((option, duels.NEUTRAL))
    assert env.step((np.int64(0), duels.NEUTRAL))[-1]["time_s"] > 0  # numpy integers, as the pool sends, are fine


def test_the_pool_names_a_nan_option_and_refuses_no_envs():
    from pool_toy_env import ToyEnv

    from sims.aircombat.pool import EnvPool

    with pytest.raises(ValueError, match="num_envs >= 1"):
        EnvPool(ToyEnv, 0, num_workers=0)
    with EnvPool(ToyEnv, 2, num_workers=0) as pool:
        pool.reset(seed=0)
        a_c = np.zeros((2, pool.action_dim), np.float32)
        with pytest.raises(ValueError, match="a_d must hold integer options, got float64 values such as nan"):
            pool.step(np.array([0.0, np.nan]), a_c)
        pool.step(np.array([0.0, 1.0]), a_c)  # whole floats are options


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--algo", "pdqn", "--offpolicy.epsilon-start", "5"], "offpolicy.epsilon_start must be a probability"),
        (["--algo", "pdqn", "--offpolicy.epsilon-end", "-3"], "offpolicy.epsilon_end must be a probability"),
        (["--algo", "hyar", "--offpolicy.noise-start", "-1"], "offpolicy.noise_start must be >= 0"),
        (["--algo", "hyar", "--offpolicy.noise-clip", "-0.5"], "offpolicy.noise_clip must be >= 0"),
        (["--algo", "pdqn", "--offpolicy.replay-batch", "100000"], "replay_batch (100000) must be <= replay_size"),
        (["--algo", "pdqn", "--offpolicy.learning-starts", "1000000000"], "the run would never learn"),
        (["--train.warmup-updates", "100000"], "the policy would never train"),
        (["--train.temperature", "1e-30"], "temperature must be >= 1e-4"),
        (["--train.clip-eps", "50"], "clip_eps must be in (0, 1)"),
        (["--seeds", "1000000"], "seeds must be <= 1024"),
        (["--name", ""], "name must be a plain directory name, got ''"),
    ],
)
def test_values_outside_their_domain_are_named_before_anything_is_written(argv, message, tmp_path, capsys):
    """Issue 33, finding 9: each of these was accepted silently (and trained, or wrote to the default name)."""
    with pytest.raises(SystemExit) as stopped:
        experiment.main(["--preset", "tiny", "--out-dir", str(tmp_path), *argv])
    assert stopped.value.code == 2 and message in capsys.readouterr().err
    assert not any(tmp_path.iterdir())


def run_main(main, argv, capsys) -> str:
    with pytest.raises(SystemExit) as stopped:
        main(argv)
    error = capsys.readouterr().err
    assert stopped.value.code == 2, error
    return error


def test_every_command_names_a_bad_output_directory_or_seed_before_it_computes(tmp_path, capsys):
    """Issue 33, finding 8: raw tracebacks (after the work, for the air-combat demo) for these."""
    from experiments.aircombat import demo as aircombat_demo
    from experiments.aircombat import training as aircombat
    from experiments.maze import demo as maze_demo
    from experiments.references.command import main as references_main
    from experiments.sweep.runner import main as sweep_main

    blocker = tmp_path / "a-file"
    blocker.write_text("not a directory")
    out = ["--out-dir", str(blocker)]
    for main, argv in (
        (maze_demo.cli, ["--num-envs", "4"]),
        (aircombat_demo.main, []),
        (references_main, ["--episodes", "1"]),
        (sweep_main, ["--suite", "smoke"]),
    ):
        error = run_main(main, [*argv, *out], capsys)
        assert str(blocker) in error and ("is not a directory" in error or "cannot be written" in error), error
    assert "seed must be in [0, 2**32 - 1]" in run_main(aircombat_demo.main, ["--seed", "-1"], capsys)
    huge = ["--preset", "tiny", "--out-dir", str(tmp_path / "runs"), "--seed", "1180591620717411303424"]
    assert "seed must be in" in run_main(experiment.main, huge, capsys)
    workers = ["--preset", "tiny", "--out-dir", str(tmp_path / "runs"), "--num-workers", "1000"]
    assert "num_workers must be <=" in run_main(aircombat.main, workers, capsys)
    assert not (tmp_path / "runs").exists()  # nothing written by the two refused runs


def test_a_checkpoint_of_another_run_is_refused_and_left_in_place(tmp_path):
    """The run's identity is stored with its checkpoints: config.json rewritten as another algorithm (finding 4's
    consequence) no longer lets one run continue another's checkpoints."""
    directory = tmp_path / "checkpoints"
    tart = {"experiment": "ExperimentConfig", "algo": "tart", "train.gamma": 0.99}
    writer = checkpointing.Checkpointer(directory, tart)
    writer.save(1, {"chunk": np.asarray(1)})
    writer.close()
    reader = checkpointing.Checkpointer(directory, {**tart, "algo": "hppo"})
    with pytest.raises(
        checkpointing.RunMismatchError, match="belongs to another run \\(algo: saved 'tart', now 'hppo'"
    ):
        reader.latest_restorable_step()
    assert (directory / "1").is_dir() and not (tmp_path / "checkpoints.unrestorable").exists()
    assert int(checkpointing.Checkpointer(directory, tart).restore(1)["chunk"]) == 1  # its own run restores it
    assert int(checkpointing.Checkpointer(directory).restore(1)["chunk"]) == 1  # so does a reader that checks nothing


def test_a_run_saved_before_a_config_field_was_added_still_resumes(tmp_path):
    """checkpointing.ADDED_FIELDS: a config.json and a checkpoint identity without a field added since (here the
    trainer's entropy_steps_discrete and advantage_norm) read as the value that run computed with, so --resume
    continues it; a saved value that differs is still named."""
    run_dir = tmp_path / "t"
    save_two(run_dir / "checkpoints")
    config = experiment.resolve(experiment.preset_config("tiny", seeds=1, out_dir=str(tmp_path), name="t"))
    saved = dataclasses.asdict(config)
    for key in checkpointing.ADDED_FIELDS:
        section, field = key.split(".")
        del saved[section][field]
    reporting.write_json(saved, run_dir / "config.json")
    resumed = dataclasses.replace(config, resume=True)
    maze_config.check_run_dir(resumed, run_dir)  # no error: the run computed with the fields' older values
    changed = dataclasses.replace(resumed, train=dataclasses.replace(config.train, advantage_norm="batch"))
    with pytest.raises(ConfigError, match="train.advantage_norm: saved 'minibatch', requested 'batch'"):
        maze_config.check_run_dir(changed, run_dir)
    # the checkpoints' own identity: one stored without the fields restores for the run that has them at those values
    directory = tmp_path / "checkpoints"
    old = {"experiment": "ExperimentConfig", "algo": "tart", "train.gamma": 0.99}
    writer = checkpointing.Checkpointer(directory, old)
    writer.save(1, {"chunk": np.asarray(1)})
    writer.close()
    now = {**old, **checkpointing.ADDED_FIELDS}
    assert int(checkpointing.Checkpointer(directory, now).restore(1)["chunk"]) == 1
    other = checkpointing.Checkpointer(directory, {**now, "train.advantage_norm": "batch"})
    with pytest.raises(checkpointing.RunMismatchError, match="train.advantage_norm: saved 'minibatch', now 'batch'"):
        other.restore(1)
