"""The maze experiment entry point: the CLI end to end with the tiny preset, --resume, bad input, the NaN
guard, and the seeds' curves on one and on two (forced host) devices.

The uninterrupted reference is the session's `maze_tart_run` (helpers/session_runs.py); the subprocesses share the
session's persistent XLA compilation cache (conftest.py), so only the first run of each graph compiles; the runs
still execute every step.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from paths import REPOSITORY
from session_runs import MAZE_TINY as TINY
from session_runs import RUN_OUTPUTS, ExperimentRun

import envs_jax.maze as maze
from experiments import maze as experiment
from experiments.harness import checkpointing, config_layers, progress, reporting
from experiments.maze import training  # where run looks build_trainer up (the patch goes there)
from tart_jax import evaluate as evaluation
from tart_jax import ppo

OUTPUTS = (*RUN_OUTPUTS, "heatmap.png")


@pytest.fixture(scope="module")
def start(tmp_path_factory):
    """start(args, name) -> ExperimentRun, this module's own runs under one out_dir."""
    out_dir = tmp_path_factory.mktemp("runs")
    return lambda args, name: ExperimentRun(args, out_dir / name)


def load(run_dir: Path, name: str) -> dict[str, np.ndarray]:
    with np.load(run_dir / name) as arrays:
        return dict(arrays)


@pytest.mark.e2e
@pytest.mark.timeout(400)
def test_cli_writes_every_output(maze_tart_run):
    run_dir = maze_tart_run.run_dir
    for name in OUTPUTS:
        assert (run_dir / name).is_file(), name
    for name in ("learning_curve.png", "heatmap.png"):
        assert (run_dir / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert checkpointing.has_checkpoints(run_dir / "checkpoints")
    config = json.loads((run_dir / "config.json").read_text())
    assert config["total_steps"] == 256 and config["num_devices"] == 2 and config["train"]["num_envs"] == 8

    curves = load(run_dir, "curves.npz")
    assert curves["update"].tolist() == [1, 2, 3, 4] and curves["env_steps"].tolist() == [64, 128, 192, 256]
    for name in ("success_rate", "loss_total", "loss_nce", "loss_vq", "code_perplexity", "warmup"):
        assert curves[name].shape == (2, 4), name
    assert curves["warmup"][:, 0].tolist() == [1.0, 1.0] and curves["warmup"][:, 1:].max() == 0.0  # warmup_updates 1
    evals = load(run_dir, "eval.npz")
    assert evals["chunk"].tolist() == [1, 2] and evals["success"].shape == (2, 2)
    final = load(run_dir, "final_metrics.npz")
    assert final["seed"].tolist() == [0, 1] and final["success"].shape == (2,)
    assert len((run_dir / "curves.csv").read_text().splitlines()) == 1 + 2 * 4

    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["seeds"] == 2 and summary["env_steps_per_seed"] == 256
    for metric in ("success", "time_to_goal", "coverage", "option_share_0", "option_share_2", "code_perplexity"):
        statistics = summary["test"][metric]
        assert set(statistics) == {"mean", "std", "iqm", "ci_low", "ci_high", "per_seed"}
        assert statistics["ci_low"] <= statistics["iqm"] <= statistics["ci_high"]
        assert np.isclose(statistics["mean"], final[metric].mean())
    assert "IQM 95% CI" in maze_tart_run.stdout and "chunk 2/2" in maze_tart_run.stdout


@pytest.mark.e2e
@pytest.mark.timeout(400)
def test_resume_continues_to_the_uninterrupted_curves(start, maze_tart_run, monkeypatch, capsys):
    first = start([*TINY, "--total-steps", "128"], "resumed").finish()  # stops after chunk 1 (a checkpoint)
    assert load(first.run_dir, "curves.npz")["success_rate"].shape == (2, 2)
    out_dir = ["--out-dir", str(first.run_dir.parent), "--name", "resumed"]
    stderr = run_main([*TINY, *out_dir], monkeypatch, capsys)
    assert "already holds checkpoints: pass --resume to continue it or --name for a new run" in stderr
    stderr = run_main([*TINY, *out_dir, "--resume", "--train.num-envs", "16", "--eval-every", "2"], monkeypatch, capsys)
    assert "train.num_envs: saved 8, requested 16" in stderr and "eval_every: saved 1, requested 2" in stderr

    second = start([*TINY, "--resume"], "resumed").finish()
    assert "resumed from" in second.stdout and "(1 of 2 chunks done)" in second.stdout
    for name in ("curves.npz", "eval.npz", "final_metrics.npz"):
        expected, resumed = load(maze_tart_run.run_dir, name), load(second.run_dir, name)
        assert expected.keys() == resumed.keys()
        for key in expected:
            np.testing.assert_array_equal(resumed[key], expected[key], err_msg=f"{name}: {key}")  # bitwise


@pytest.mark.e2e
@pytest.mark.timeout(400)
def test_one_and_two_devices_give_the_same_curves(maze_tart_run, maze_one_device_run):
    one = maze_one_device_run
    assert "2 seeds on 1 cpu device(s)" in one.stdout and "2 seeds on 2 cpu device(s)" in maze_tart_run.stdout
    expected, curves = load(maze_tart_run.run_dir, "curves.npz"), load(one.run_dir, "curves.npz")
    # counts and rates of the rollouts agree exactly; losses to float rounding (2 seeds vmapped on one device
    # against 1 seed per device: XLA:CPU's batched matmuls round differently, ~1e-7)
    for key in ("success_rate", "episodes", "episode_return", "option_rate", "code_perplexity", "dead_codes"):
        np.testing.assert_array_equal(curves[key], expected[key], err_msg=key)
    for key in expected:
        np.testing.assert_allclose(curves[key], expected[key], rtol=1e-4, atol=1e-5, err_msg=key)


def run_main(args: list[str], monkeypatch, capsys) -> str:
    """main(args) in-process, expected to exit 2 before anything is compiled; returns stderr."""
    with monkeypatch.context() as patch:
        patch.setattr(training, "build_trainer", lambda *_: pytest.fail("compiled despite bad input"))
        with pytest.raises(SystemExit) as exit_info:
            experiment.main(args)
    assert exit_info.value.code == 2
    return capsys.readouterr().err


@pytest.mark.timeout(60)
@pytest.mark.parametrize(
    "args, message",
    [
        (["--total-steps", "-5"], "total_steps must be >= 1, got -5"),
        (["--train.num-minibatches", "3"], "num_envs = 8 is not divisible by num_minibatches = 3"),
        (["--seeds", "0"], "seeds must be >= 1"),
        (["--eval-episodes", "0"], "eval_episodes must be >= 1"),
        (["--eval-every", "0"], "eval_every must be >= 1"),
        (["--num-devices", "99"], "num_devices must be in [1, "),
    ],
)
def test_bad_input_fails_before_compiling_naming_the_field(args, message, tmp_path, monkeypatch, capsys):
    stderr = run_main(["--preset", "tiny", "--out-dir", str(tmp_path), *args], monkeypatch, capsys)
    assert message in stderr


@pytest.mark.e2e
@pytest.mark.timeout(60)
def test_unknown_algo_is_a_cli_error():
    command = [sys.executable, "-m", "experiments.maze", "--algo", "nope"]
    result = subprocess.run(command, cwd=REPOSITORY, capture_output=True, text=True, timeout=50)
    assert result.returncode != 0 and "nope" in result.stderr


@pytest.mark.timeout(60)
def test_algo_rule_presets_and_overrides():
    hppo = experiment.resolve(experiment.preset_config("tiny", algo="hppo"))
    assert not hppo.train.use_representation and hppo.train.warmup_updates == 0  # the algo beats the preset
    assert hppo.train.num_envs == 8 and hppo.name == "easy-hppo" and hppo.total_steps == 256
    custom = experiment.preset_config("tiny", algo="hppo", train={"warmup_updates": 3, "num_envs": 16})
    assert experiment.resolve(custom).train.warmup_updates == 3  # the user beats the algo
    no_nce = experiment.resolve(experiment.preset_config(algo="tart", train={"use_nce": False})).train
    assert not no_nce.use_nce and no_nce.use_vq
    assert experiment.resolve(experiment.ExperimentConfig()).total_steps == experiment.PRESETS["default"]["total_steps"]
    parsed = experiment.parse_args(["--preset", "tiny", "--train.num-envs", "32", "--seeds", "3"])
    assert parsed.preset == "tiny" and parsed.train.num_envs == 32 and parsed.train.rollout_steps == 8
    assert parsed.seeds == 3 and parsed.eval_episodes == experiment.PRESETS["tiny"]["eval_episodes"]


@pytest.mark.timeout(60)
def test_check_finite_names_seeds_update_and_metric():
    metrics = {"loss_total": np.array([[0.1, 0.2], [0.3, np.nan]]), "loss_nce": np.full((2, 2), np.inf)}
    progress.check_finite({"loss_total": np.zeros((2, 2))}, first_update=0)
    with pytest.raises(progress.NonFiniteError, match=r"loss_total is not finite for seed\(s\) \[1\] at update 12"):
        progress.check_finite(metrics, first_update=10)


@pytest.mark.e2e
@pytest.mark.timeout(300)
def test_nan_loss_stops_and_keeps_the_last_good_checkpoint(tmp_path, capsys):
    def poisoned_make_train(config, env, env_params):
        """The real trainer, whose loss_total reads NaN from update 5 on (chunk 3 of 2-update chunks)."""
        init, update_chunk = ppo.make_train(config, env, env_params)

        def update_chunk_with_nan(state):
            new_state, metrics = update_chunk(state)
            update = state.learner.update + 1 + jnp.arange(config.updates_per_chunk)
            return new_state, metrics | {"loss_total": jnp.where(update >= 5, jnp.nan, metrics["loss_total"])}

        return init, update_chunk_with_nan

    config = experiment.preset_config("tiny", seeds=1, total_steps=4 * 128, out_dir=str(tmp_path), name="nan")
    with pytest.raises(progress.NonFiniteError, match=r"loss_total is not finite for seed\(s\) \[0\] at update 5"):
        experiment.run(config, make_train=poisoned_make_train)
    run_dir = tmp_path / "nan"
    assert checkpointing.Checkpointer(run_dir / "checkpoints").latest_step() == 2
    assert load(run_dir, "curves.npz")["loss_total"].shape == (1, 4)  # the outputs of the last good chunk
    assert np.isfinite(load(run_dir, "curves.npz")["loss_total"]).all()
    assert "chunk 3/4" not in capsys.readouterr().out


@pytest.mark.timeout(60)
def test_statistics_across_seeds():
    scores = {"success": np.array([1.0, 0.5, 0.75, 1.0, 0.25]), "time_to_goal": np.full(5, 7.0)}
    statistics = reporting.across_seeds(scores)
    success = statistics["success"]
    assert np.isclose(success["mean"], 0.7) and np.isclose(success["std"], np.std(scores["success"], ddof=1))
    assert np.isclose(success["iqm"], np.mean([0.5, 0.75, 1.0]))  # the middle 50 % of 5 runs (rliable's trimming)
    assert success["ci_low"] < success["iqm"] < success["ci_high"]
    assert statistics["time_to_goal"]["ci_low"] == statistics["time_to_goal"]["ci_high"] == 7.0
    single = reporting.across_seeds({"success": np.array([0.8])})["success"]
    assert single["std"] == 0.0 and single["ci_low"] == single["ci_high"] == single["iqm"] == 0.8


@pytest.mark.timeout(60)
def test_statistics_across_seeds_skip_the_seeds_where_a_metric_is_undefined():
    """A NaN per-seed value (the optimality ratio of a seed without a success) leaves that seed out of that
    metric's statistics only, and "seeds" counts the ones used; the other metrics keep every seed."""
    scores = {
        "success": np.array([0.0, 0.5, 1.0]),
        "optimality_ratio": np.array([np.nan, 2.0, 4.0]),
        "blockage_resolution": np.full(3, np.nan),
    }
    statistics = reporting.across_seeds(scores)
    assert list(statistics) == list(scores)
    assert np.isclose(statistics["success"]["mean"], 0.5) and "seeds" not in statistics["success"]
    ratio = statistics["optimality_ratio"]
    assert ratio["seeds"] == 2 and np.isclose(ratio["mean"], 3.0) and np.isnan(ratio["per_seed"][0])
    assert statistics["blockage_resolution"]["seeds"] == 0 and np.isnan(statistics["blockage_resolution"]["mean"])


@pytest.mark.timeout(60)
def test_summaries_average_the_ratio_metrics_over_their_denominators():
    episode = {
        "success": np.array([1, 0, 1, 1]),
        "optimality_ratio": np.array([1.0, 0.0, 2.0, 3.0]),
        "penetrations_used": np.array([2, 0, 1, 1]),
        "useful_penetrations": np.array([1, 0, 0, 1]),
        "boosts_used": np.zeros(4),
        "useful_boosts": np.zeros(4),
    }
    summary = evaluation.summarize({"episode": episode, "option_counts": np.ones(3)})
    assert np.isclose(summary["optimality_ratio"], 2.0)  # over the 3 successes, not the 4 episodes
    assert np.isclose(summary["penetration_timing"], 0.5)  # 2 of 4 activations paid
    assert np.isnan(summary["boost_timing"]) and "blockage_resolution" not in summary


def random_policy(params, obs, carry, episode_start, key):
    """Uniform options (masked ones run as NoOp) and headings: every layer of a recorded path gets used."""
    option_key, heading_key = jax.random.split(key)
    num_envs = obs["vector"].shape[0]
    option = jax.random.randint(option_key, (num_envs,), 0, 3)
    return option, jax.random.uniform(heading_key, (num_envs, 2), minval=-1.0, maxval=1.0), None, carry


@pytest.mark.timeout(300)
def test_recorded_paths_keep_the_metrics_and_end_where_each_episode_ended():
    """record_paths steps without the auto-reset but with env.step's keys: every metric equals the unrecorded
    evaluation's; the activations of each path add up to the episode's option counts, a success ends on the
    goal, and the frames after the episode's end stay put. Medium: one background-free compile is cheaper than
    Hard's, and the recording does not depend on the agents (their frames are the same `where`)."""
    env, params = maze.make("medium", split="test")
    plain, recorded = (
        jax.jit(evaluation.make_policy_evaluate(random_policy, (), env, params, 32, record_paths=record))(
            None, jax.random.key(3)
        )
        for record in (False, True)
    )
    for name, values in plain["episode"].items():
        np.testing.assert_array_equal(np.asarray(values), np.asarray(recorded["episode"][name]), err_msg=name)
    np.testing.assert_array_equal(plain["visits"], recorded["visits"])
    episode, paths = jax.tree.map(np.asarray, (recorded["episode"], recorded["paths"]))
    assert paths["agent"].shape == (int(params.horizon) + 1, 32, 2)
    assert paths["background"].shape == (int(params.horizon) + 1, 32, env.num_background_agents, 2)
    assert (np.abs(np.diff(paths["agent"], axis=0)).sum(-1) > 0).any()
    for index in range(32):
        length = int(episode["episode_length"][index])
        used = paths["options_used"][:, index]
        assert used[length].tolist() == [episode["penetrations_used"][index], episode["boosts_used"][index]]
        assert (paths["agent"][length:, index] == paths["agent"][length, index]).all()
        if episode["success"][index]:
            assert paths["agent"][length, index].tolist() == paths["goal"][index].tolist()
    assert episode["penetrations_used"].sum() > 0 and episode["success"].sum() > 0


@pytest.mark.timeout(60)
def test_the_blockage_picture_draws_the_first_resolved_episode_or_nothing(tmp_path):
    walls = np.zeros((2, 6, 6), bool)
    walls[1, 2, 1:5] = True
    agent = np.zeros((2, 5, 3, 2), np.int32)  # (seeds, T + 1, envs, 2), as the seed-sharded evaluation returns
    agent[1, :, 2] = [[1, 1], [1, 2], [2, 2], [3, 2], [3, 3]]  # through the wall row 2 at step 2
    result = {
        "episode": {"resolved_blockages": np.zeros((2, 3), np.int32), "episode_length": np.full((2, 3), 4)},
        "paths": {
            "agent": agent,
            "background": np.zeros((2, 5, 3, 1, 2), np.int32),
            "options_used": np.zeros((2, 5, 3, 2), np.int32),
            "goal": np.full((2, 3, 2), 3),
            "layout": np.ones((2, 3), np.int32),
        },
    }
    config = experiment.resolve(experiment.preset_config("tiny", difficulty="hard", name="picture"))
    assert experiment.render_resolved_blockage(tmp_path / "none.png", config, result, walls) is None
    assert not (tmp_path / "none.png").exists()
    result["episode"]["resolved_blockages"][1, 2] = 1
    result["paths"]["options_used"][1, 2:, 2, 0] = 1  # a Penetration at step 2
    written = experiment.render_resolved_blockage(tmp_path / "blockage.png", config, result, walls)
    assert written == tmp_path / "blockage.png" and written.stat().st_size > 0


@pytest.mark.timeout(300)
def test_the_evaluation_policy_samples_by_default_and_greedy_repeats_itself():
    """`--eval-policy` (default sample) reaches the evaluation: the greedy TART policy plays the same episodes
    under any key on a fixed start and goal (why: docs/results/maze-medium-hard.md), the sampled one does not; the
    off-policy baselines play greedy whatever the flag."""
    assert experiment.parse_args([]).eval_policy == "sample"
    assert experiment.parse_args(["--eval-policy", "greedy"]).eval_policy == "greedy"
    assert config_layers.evaluation_policy(experiment.parse_args(["--algo", "pdqn"])) == "greedy"
    config = experiment.resolve(experiment.preset_config("tiny", algo="hppo")).train  # the PPO family's smallest graph
    env, params = maze.from_ascii(["S.#.......", "..#..##...", "......#..G"])
    runner = jax.jit(ppo.make_train(config, env, params)[0])(jax.random.key(0))
    episodes = {}
    for greedy in (True, False):
        evaluate = jax.jit(evaluation.make_evaluate(config, env, params, 16, deterministic=greedy))
        episodes[greedy] = [evaluate(runner.params, jax.random.key(k))["episode"]["episode_return"] for k in (1, 2)]
    np.testing.assert_array_equal(*episodes[True])
    assert np.all(episodes[True][0] == episodes[True][0][0])  # every env the same episode
    assert not np.array_equal(*episodes[False])
