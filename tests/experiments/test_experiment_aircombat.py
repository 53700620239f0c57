"""The air-combat experiment entry point at the tiny preset (2 envs per seed in-process, 24-step episodes): every
output, the replay files, --resume against an uninterrupted run, every --algo, bad input failing before any
pool starts, the NaN guard, and the curriculum's schedule and the evaluation scenario."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("jsbsim")

from session_runs import AIRCOMBAT_ALGOS, RUN_OUTPUTS  # noqa: E402
from session_runs import AIRCOMBAT_TINY as TINY  # noqa: E402

from experiments import aircombat as experiment  # noqa: E402
from experiments.aircombat import training  # noqa: E402 (where run looks up what the tests patch)
from experiments.aircombat.config import preset_config  # noqa: E402
from experiments.harness import seeds  # noqa: E402
from experiments.harness.config_layers import ConfigError  # noqa: E402
from sims.aircombat import scenarios  # noqa: E402
from sims.aircombat.env import END_CAUSES  # noqa: E402
from sims.aircombat.host_env import make_evaluation_env, make_host_env  # noqa: E402

pytestmark = pytest.mark.jsbsim

OUTPUTS = (*RUN_OUTPUTS, "replays/replays.json")
PAPER_METRICS = (
    "success",
    "tte",
    "spe",
    "missiles_fired",
    "missiles_hit",
    "countermeasures_used",
    "countermeasures_effective",
    "gun_kills",
    "option_share_1",
    "code_perplexity",
    "end_timeout",
)


def run(out_dir, name: str, *args: str) -> dict:
    return experiment.main([*TINY, "--out-dir", str(out_dir), "--name", name, *args])


@pytest.mark.e2e
@pytest.mark.timeout(600)
def test_cli_writes_every_output_and_the_replays_parse(aircombat_tiny_run):
    out_dir, summary, _ = aircombat_tiny_run
    run_dir = out_dir / "reference"
    for name in OUTPUTS:
        assert (run_dir / name).stat().st_size > 0, name
    assert summary == json.loads((run_dir / "summary.json").read_text())
    assert summary["scenario"] == "easy" and summary["chunks"] == 3 and summary["env_steps_per_seed"] == 48
    assert summary["curriculum"] == [[0, "curriculum-pursuit"], [1, "easy"]]
    for metric in PAPER_METRICS:
        assert len(summary["test"][metric]["per_seed"]) == 2, metric
    assert summary["test"]["tte"]["mean"] == 24.0 or summary["test"]["success"]["mean"] > 0  # 1800 -> 24 on failure
    ends = sum(summary["test"][f"end_{cause}"]["mean"] for cause in END_CAUSES)
    assert ends == pytest.approx(1.0)
    final = np.load(run_dir / "final_metrics.npz")
    assert final["seed"].tolist() == [0, 1] and final["success"].shape == (2,)
    curves = np.load(run_dir / "curves.npz")
    assert curves["loss_total"].shape == (2, 3) and np.isfinite(curves["loss_total"]).all()
    assert np.load(run_dir / "eval.npz")["success"].shape == (2, 3)

    replays = json.loads((run_dir / "replays" / "replays.json").read_text())["replays"]
    assert len(replays) == 4 and {record["seed"] for record in replays} == {0, 1}
    assert all(record["matches_test"] for record in replays)  # the replay re-flies the test episode
    for record in replays:
        acmi = (run_dir / "replays" / f"{record['file']}.acmi").read_text().splitlines()
        assert acmi[:2] == ["FileType=text/acmi/tacview", "FileVersion=2.1"]
        frames = [line for line in acmi if line.startswith("#")]
        assert len(frames) == record["episode"]["length"] + 1  # the reset frame, then one per step
        assert any(line.startswith("101,T=") for line in acmi) and any(line.startswith("102,T=") for line in acmi)
        assert (run_dir / "replays" / f"{record['file']}.png").read_bytes()[:4] == b"\x89PNG"


@pytest.mark.e2e
@pytest.mark.timeout(600)
def test_training_follows_the_curriculum_and_evaluation_flies_the_armed_target(aircombat_tiny_run):
    _, _, built = aircombat_tiny_run
    assert [scenario.name for scenario in built["training"]] == ["curriculum-pursuit", "easy"]
    assert not built["training"][0].ownship_weapons.missiles_enabled
    assert len(built["evaluation"]) == 3  # the validation pool, the test pool, the test pool again for the replays
    for scenario in built["evaluation"]:
        assert scenario.name == "easy" and scenario.max_steps == 24
        weapons = scenario.ownship_weapons
        assert weapons.missiles_enabled and weapons.gun_enabled and weapons.countermeasures_enabled


@pytest.mark.timeout(60)
def test_curriculum_stages_by_progress():
    config = preset_config("default", scenario="hard")
    schedule = experiment.stages(config, 10)
    assert [(first, scenario.name) for first, scenario in schedule] == [
        (0, "curriculum-pursuit"),
        (3, "curriculum-neutral"),
        (7, "hard"),
    ]
    names = [experiment.stage_at(schedule, chunk).name for chunk in (0, 2, 3, 6, 7, 9)]
    assert names == ["curriculum-pursuit"] * 2 + ["curriculum-neutral"] * 2 + ["hard"] * 2
    assert scenarios.curriculum_stage(0.5).name == "curriculum-neutral"
    assert [s.name for _, s in experiment.stages(preset_config("default", scenario="medium"), 10)] == [
        "curriculum-pursuit",
        "medium",
    ]
    flat = experiment.stages(preset_config("default", scenario="medium", curriculum=False), 10)
    assert [(first, scenario.name) for first, scenario in flat] == [(0, "medium")]
    short = experiment.stages(preset_config("tiny"), 3)
    assert all(scenario.max_steps == 24 for _, scenario in short)
    with pytest.raises(ValueError, match="no curriculum for scenario"):
        scenarios.curriculum_for(scenarios.ScenarioConfig("custom", scenarios.Geometry(), scenarios.EVADER))


@pytest.mark.e2e
@pytest.mark.timeout(600)
def test_resume_continues_to_the_uninterrupted_curves(aircombat_tiny_run, capsys, tmp_path):
    out_dir, summary, _ = aircombat_tiny_run
    run(tmp_path, "resumed", "--total-steps", "32")  # 2 of the 3 chunks
    resumed = run(tmp_path, "resumed", "--total-steps", "48", "--resume")
    assert "resumed from checkpoint 2" in capsys.readouterr().out
    for name in ("curves.npz", "eval.npz", "final_metrics.npz"):
        expected, got = np.load(out_dir / "reference" / name), np.load(tmp_path / "resumed" / name)
        assert sorted(expected) == sorted(got)
        for key in expected:
            np.testing.assert_array_equal(got[key], expected[key], err_msg=f"{name}: {key}")
    assert resumed["test"] == summary["test"]


@pytest.mark.e2e
@pytest.mark.timeout(900)
@pytest.mark.parametrize("algo", AIRCOMBAT_ALGOS)
def test_every_algo_trains_and_is_tested(algo, aircombat_algo_runs):
    run_dir = aircombat_algo_runs[algo].run_dir
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["algo"] == algo and summary["chunks"] == 1
    assert 0.0 <= summary["test"]["success"]["mean"] <= 1.0
    assert all(np.isfinite(stat["mean"]) for stat in summary["test"].values())
    assert (run_dir / "replays" / "replays.json").exists()


@pytest.mark.e2e
@pytest.mark.timeout(900)
def test_the_air_combat_paper_preset_uses_the_gru_and_tiny_runs_with_it(aircombat_algo_runs):
    assert experiment.resolve(preset_config("paper")).train.torso == "gru"
    run_dir = aircombat_algo_runs["gru"].run_dir
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["chunks"] == 2 and all(np.isfinite(stat["mean"]) for stat in summary["test"].values())
    assert json.loads((run_dir / "config.json").read_text())["train"]["torso"] == "gru"
    assert (run_dir / "checkpoints").is_dir()


@pytest.mark.timeout(60)
@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--seeds", "0"], "seeds must be >= 1"),
        (["--max-steps", "0"], "max_steps must be >= 1"),
        (["--test-episodes", "0"], "test_episodes must be >= 1"),
        (["--replays-per-seed", "-1"], "replays_per_seed must be >= 0"),
        (["--num-workers", "-1"], "num_workers must be >= 0"),
        (["--train.num-minibatches", "3"], "num_envs = 2 is not divisible by num_minibatches = 3"),
        (["--name", ".."], "name must be a plain directory name"),
    ],
)
def test_bad_input_fails_before_any_pool_starts(args, message, tmp_path, monkeypatch, capsys):
    def no_pool(*args, **kw):
        raise AssertionError("a pool was started before the config was checked")

    monkeypatch.setattr(training, "make_host_env", no_pool)
    monkeypatch.setattr(training, "make_evaluation_env", no_pool)
    with pytest.raises(SystemExit) as exit_info:
        experiment.main([*TINY, "--out-dir", str(tmp_path), *args])
    assert exit_info.value.code == 2 and message in capsys.readouterr().err


@pytest.mark.timeout(60)
def test_unknown_scenario_or_algo_is_a_cli_error(capsys):
    for flag, value in (("--scenario", "expert"), ("--algo", "dqn")):
        with pytest.raises(SystemExit) as exit_info:
            experiment.main([*TINY, flag, value])
        assert exit_info.value.code == 2 and value in capsys.readouterr().err


@pytest.mark.e2e
@pytest.mark.timeout(600)
def test_an_existing_run_needs_resume_and_a_nan_loss_stops_keeping_the_checkpoint(
    aircombat_tiny_run, monkeypatch, capsys, tmp_path
):
    out_dir, _, _ = aircombat_tiny_run
    with pytest.raises(SystemExit) as exit_info:
        run(out_dir, "reference")
    assert exit_info.value.code == 2 and "already holds checkpoints" in capsys.readouterr().err

    make_session = experiment.make_session

    def poisoned(config, host_env):
        session = make_session(config, host_env)

        def update(state):
            state, metrics = session.update(state)
            if int(np.asarray(state.learner.update).max()) >= 2:  # the second update's loss becomes NaN
                metrics = dict(metrics) | {"loss_total": metrics["loss_total"] * np.nan}
            return state, metrics

        return session._replace(update=update)

    monkeypatch.setattr(training, "make_session", poisoned)
    with pytest.raises(SystemExit) as exit_info:
        run(tmp_path, "poisoned")
    assert exit_info.value.code == 1 and "loss_total is not finite" in capsys.readouterr().err
    assert (tmp_path / "poisoned" / "checkpoints" / "1").is_dir()  # the good first chunk's checkpoint is kept
    with pytest.raises(ConfigError):
        experiment.resolve(preset_config("tiny", scenario="expert"))


LEARNING_SEEDS = 2
LEARNING_EPISODES = 64
VALIDATION_EPISODES = 32  # picks the best of the two checkpoints; the test episodes measure it


@pytest.mark.e2e
@pytest.mark.background(seconds=151)
@pytest.mark.learning
@pytest.mark.timeout(900)
def test_tart_learns_to_win_faster_than_the_untrained_policy_on_a_short_easy_close(tmp_path):
    """`easy-close` (Easy before issue 30's calibration: the evader starts inside the lock cone, so chance wins
    often) with a 150-step horizon (15 s: a random ownship needs ~108 steps to its kill at the full horizon, so a
    third of the untrained episodes time out), no curriculum, 2 seeds x 8 envs, 24,576 env steps per seed; test
    success (64 sampled episodes per seed, test pool) of each seed's best validation checkpoint against the same
    seeds' untrained policy on the same episodes. Development machine (2-core AMD EPYC), seeds 0 / 1 run alone
    with 64 validation episodes: untrained 0.69 / 0.84 (validation pool), after 12k and 24k steps 0.83, 0.94 /
    0.86, 0.86, test of the best 0.94 / 0.94; this test: untrained 0.719 0.875, trained 0.938 0.938 (mean
    +0.141; with a third seed, the earlier setting, untrained 0.719 0.875 0.922, trained 0.938 0.953 0.875, mean
    +0.083). Under issue 30's rules (arming, turn drag; the rest does not apply to an unarmed evader), 2-core AMD
    EPYC, 2026-12-21: untrained 0.609 0.797, trained 0.859 0.812 (mean +0.133). easy-close is nearly solved by
    chance, so the margin asked is small (0.03); the calibrated Easy needs a longer run than CI has (issue 30).
    Validation on 32 episodes per seed instead of 64 (it only picks the better of the two checkpoints; the test's 64
    measure it; issue 28), 2026-12-21: untrained 0.609 0.797, trained 0.906 0.828 (mean +0.164), 181 s alone. With
    the shot cost 0.02 instead of 0.5 (issue 30), 2026-12-22: untrained 0.609 0.797, trained 0.891 0.859 (mean
    +0.172), 128 s alone."""
    config = preset_config(
        "tiny",
        scenario="easy-close",
        seeds=LEARNING_SEEDS,
        curriculum=False,
        max_steps=150,
        total_steps=24 * 1024,
        eval_every=12,
        eval_episodes=VALIDATION_EPISODES,
        test_episodes=LEARNING_EPISODES,
        replays_per_seed=0,
        out_dir=str(tmp_path),
        name="learning",
        train={
            "num_envs": 8,
            "rollout_steps": 64,
            "updates_per_chunk": 2,
            "num_minibatches": 2,
            "hidden": 64,
            "state_dim": 64,
            "nce_envs": 4,
        },
    )
    summary = experiment.run(config)
    trained = np.array(summary["test"]["success"]["per_seed"])
    resolved = experiment.resolve(config)
    total_envs = LEARNING_SEEDS * resolved.train.num_envs
    host_env = experiment.StagedHostEnv(lambda s: make_host_env(s, total_envs, 0), experiment.target_scenario(resolved))
    try:
        session = experiment.make_session(resolved, host_env)
        initial = session.init(seeds.seed_keys(resolved, None))
    finally:
        host_env.close()
    with make_evaluation_env(
        experiment.target_scenario(resolved), LEARNING_SEEDS * LEARNING_EPISODES, experiment.TEST_POOL, 0
    ) as test_env:  # the test's own pool
        untrained = [
            s["success"]
            for s in experiment.evaluate_seeds(resolved, session, test_env, initial.params, LEARNING_EPISODES)[0]
        ]
    message = f"untrained {np.round(untrained, 3).tolist()}, trained {trained.round(3).tolist()}"
    print(message)
    assert trained.mean() >= np.mean(untrained) + 0.03, message  # 2 of 64 episodes per seed above it


@pytest.mark.e2e
@pytest.mark.timeout(600)
def test_experiments_modes_branches_the_tiny_run_by_replay(aircombat_tiny_run, tmp_path):
    from experiments import modes

    out_dir, _, _ = aircombat_tiny_run
    config = modes.ModesConfig(
        run=(out_dir / "reference",), states=2, max_branch_time=6, steps=4, samples=4, pictures=1, out_dir=tmp_path
    )
    (summary,) = modes.run(config)
    assert summary["domain"] == "aircombat" and summary["scenario"] == "easy" and summary["seeds"] == 2
    assert summary["mean"]["states"] == 2 and summary["settings"]["steps"] == 4
    for name in ("multimodality_index", "outcome_share_codes", "outcome_share_floor", "end_position_spread_codes_m"):
        assert np.isfinite(summary["mean"][name]), name
    written = {path.name for path in (tmp_path / "reference").iterdir()}
    assert {"modes.json", "modes.npz", "branches_codes_0.png", "branches_codes_0.acmi"} <= written
    acmi = (tmp_path / "reference" / "branches_codes_0.acmi").read_text()
    assert acmi.count("Pilot=code ") == 2 * summary["per_seed"][0]["codes_used"]  # each used code: two aircraft
