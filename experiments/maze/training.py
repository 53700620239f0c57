"""Train TART (or an ablation, or H-PPO) on the budgeted maze over several seeds, pick each seed's best
checkpoint on the validation layouts, and report it on the unseen test layouts.

    python -m experiments.maze --seeds 5 --difficulty easy --algo tart
    python -m experiments.maze --preset paper --difficulty hard --algo hppo --total-steps 20000000
    python -m experiments.maze --name easy-tart --resume          # continue the latest checkpoint

Presets give the defaults, the command line overrides them: `default` (Easy learned in minutes on a
laptop CPU), `paper` (Learn-to-Follow's ~5M-parameter ResNet, 1024 envs, 20M steps: for GPUs) and `tiny`
(seconds, for tests). Trainer fields are set with `--train.<field>` (`--train.num-envs 32`).

**Evaluation policy** (`--eval-policy`): `sample` (default) plays the trained stochastic policy at validation and
test, `greedy` its argmax a_d and mean a_c; the off-policy baselines always play their own greedy policy.

**Which train fields follow `--algo`** (experiments/harness/config_layers.py): every field you give on the command line
keeps your value, even one equal to the preset's; every field you did not give comes from `config_for(algo)`, i.e.
the algorithm's switches win over the preset (H-PPO gets `warmup_updates=0` and no representation under every
preset), and your own values win over both (`--algo tart --train.no-use-nce` is TART w/o L_NCE).

Outputs in `<out_dir>/<name>/`: config.json, curves.npz/csv (per seed per update), eval.npz/csv (the
validation evaluations), final_metrics.npz/csv (per-seed test metrics of the best checkpoints),
summary.json (mean, std, IQM, 95 % bootstrap CI across seeds), learning_curve.png, heatmap.png,
blockage.png (Hard: a test episode whose Penetration resolved a blockage, when one did) and
checkpoints/ (orbax, at every validation evaluation).
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import jax
import numpy as np

import envs_jax.maze as maze
from envs_jax.maze import render
from experiments.harness import checkpointing, chunk_loop, config_layers, outputs, seeds
from experiments.harness.progress import NonFiniteError, Progress
from experiments.maze.config import (
    PRESETS,
    RESUMABLE_FIELDS,
    ExperimentConfig,
    check_run_dir,
    preset_config,
    resolve,
)
from tart_jax import baselines, ppo
from tart_jax import evaluate as evaluation
from tart_jax.baselines import offpolicy

EXCLUDED_METRICS = ("layout",)  # evaluate's episode fields that are no metric (the mean layout index)
# first rows of the summary table, in this order (the others follow in evaluate's order)
LEADING_METRICS = tuple(
    "success time_to_goal coverage penetrations_used boosts_used option_share_0 option_share_1 option_share_2 "
    "code_perplexity dead_codes".split()
)


class Trainer(NamedTuple):
    """The compiled, seed-sharded functions of one experiment (padded seed axis first everywhere)."""

    mesh: seeds.SeedMesh
    init: Callable  # keys (P, 2) -> RunnerState
    update_chunk: Callable  # RunnerState -> (RunnerState, metrics (P, updates_per_chunk))
    evaluate: dict[str, Callable]  # split -> (params, keys (P, 2)) -> evaluate's result
    template: ppo.RunnerState  # shapes and dtypes of the real seeds' runner states (S, ...)
    test_walls: np.ndarray  # bool (L, H, W) of the test layouts (for the heatmap)


def build_trainer(config: ExperimentConfig, make_train: Callable = ppo.make_train) -> Trainer:
    """The sharded init / update_chunk on the training layouts and evaluate on "val" and "test" (a resolved
    config); jitted, compiled on first call. The off-policy baselines run `tart_jax.baselines.offpolicy`'s
    loop and its greedy policy under the same evaluation protocol."""
    env, train_params = maze.make(config.difficulty, split="train")
    mesh = seeds.SeedMesh(config.seeds, config.num_devices)
    split_params = {split: maze.make(config.difficulty, split=split)[1] for split in ("val", "test")}

    def record(split):  # the test episodes' paths, for the blockage picture: only where agents can block
        return split == "test" and env.num_background_agents > 0

    if config.algo in baselines.OFF_POLICY_ALGORITHMS:
        algorithm = baselines.make_algorithm(config.algo, config.train, config.offpolicy, env)
        init, update_chunk = offpolicy.make_train(
            algorithm, config.train, config.offpolicy, env, train_params, config.total_steps
        )

        def make_evaluate(split):
            return offpolicy.make_evaluate(algorithm, env, split_params[split], config.eval_episodes, record(split))
    else:
        init, update_chunk = make_train(config.train, env, train_params)

        def make_evaluate(split):
            greedy = config.eval_policy == "greedy"
            return evaluation.make_evaluate(
                config.train, env, split_params[split], config.eval_episodes, greedy, record_paths=record(split)
            )

    # one program for every split that records the same (its layouts are an argument, not constants of the
    # program): the splits have the same shapes, and compiling an evaluation costs ~6 s on 2 cores
    programs = {
        flag: mesh.map(make_evaluate(split), num_args=2, shared_args=1)
        for split in ("val", "test")
        for flag in [record(split)]
    }
    evaluate = {
        split: functools.partial(call_with, programs[record(split)], split_params[split]) for split in ("val", "test")
    }
    template = jax.eval_shape(jax.vmap(init), seeds.seed_keys(config, 0))
    walls = np.asarray(split_params["test"].walls)
    return Trainer(mesh, mesh.map(init), mesh.map(update_chunk), evaluate, template, walls)


def call_with(program: Callable, env_params, params, keys):
    """program(params, keys, env_params): one split's evaluation through the program shared by the splits."""
    return program(params, keys, env_params)


def evaluate_seeds(trainer: Trainer, split: str, params, keys: np.ndarray) -> tuple[list[dict], dict]:
    """Per-seed `evaluation.summarize` dicts of one split, and the raw result (host, real seeds)."""
    mesh = trainer.mesh
    result = mesh.unpad(trainer.evaluate[split](mesh.pad(params), mesh.pad(keys)))
    summaries = [evaluation.summarize(jax.tree.map(lambda x, i=i: x[i], result)) for i in range(mesh.num_seeds)]
    return [{k: v for k, v in s.items() if k not in EXCLUDED_METRICS} for s in summaries], result


def run(config: ExperimentConfig, make_train: Callable = ppo.make_train) -> dict:
    """Train, validate, checkpoint, test and write every output; returns the summary (also summary.json).

    `make_train` (tart_jax.ppo's by default) builds (init, update_chunk) from (train config, env, env params).
    """
    began = time.perf_counter()
    config = resolve(config)
    run_dir = outputs.open_run_dir(config, check_run_dir)
    chunk_steps, num_chunks = outputs.chunking(config)
    platform = jax.devices()[0].platform
    print(
        f"{config.name}: {config.algo} on {config.difficulty}, {config.seeds} seeds on {config.num_devices} "
        f"{platform} device(s), {num_chunks} chunks of {chunk_steps:,} env steps per seed"
    )

    trainer = build_trainer(config, make_train)
    mesh = trainer.mesh
    identity = config_layers.run_identity(config, RESUMABLE_FIELDS)
    checkpointer = checkpointing.Checkpointer(run_dir / "checkpoints", identity)
    test_keys = seeds.seed_keys(config, 2)
    if checkpointing.resume_step(checkpointer, config.resume, config.restart) is not None:
        progress, host_state = Progress.restore(checkpointer, trainer.template)
        state = mesh.place(mesh.pad(host_state))
        done = f"{progress.chunk} of {num_chunks} chunks done"
        print(f"resumed from checkpoint {progress.chunk} in {checkpointer.directory} ({done})")
    else:
        if config.resume:
            print(f"no checkpoint in {checkpointer.directory}: starting a new run")
        state = trainer.init(mesh.pad(seeds.seed_keys(config, None)))
        progress = Progress.start(mesh.unpad(state).params)

    try:
        train_chunks(config, trainer, checkpointer, progress, state, began)
    finally:
        checkpointer.close()
    summaries, result = evaluate_seeds(trainer, "test", progress.best_params, test_keys)
    return write_final_outputs(run_dir, config, progress, summaries, result, trainer.test_walls, began)


def train_chunks(
    config: ExperimentConfig,
    trainer: Trainer,
    checkpointer: checkpointing.Checkpointer,
    progress: Progress,
    state: ppo.RunnerState,
    began: float,
) -> None:
    """`chunk_loop.run_chunks` on the device trainer: a chunk is one `update_chunk` of every seed, a validation
    the "val" layouts. Updates `progress` in place; state has the padded seed axis."""
    mesh = trainer.mesh
    val_keys = seeds.seed_keys(config, 1)

    def run_chunk(state):
        state, metrics = trainer.update_chunk(state)
        return state, mesh.unpad(metrics)

    def validate(state):
        host_state = mesh.unpad(state)
        summaries, _ = evaluate_seeds(trainer, "val", host_state.params, val_keys)
        return host_state, summaries

    title = f"{config.name}: {config.algo} on {config.difficulty}, {config.seeds} seeds"
    chunk_loop.run_chunks(config, progress, checkpointer, state, run_chunk, validate, title, began)


def write_final_outputs(
    run_dir: Path,
    config: ExperimentConfig,
    progress: Progress,
    summaries: list[dict],
    result: dict,
    walls: np.ndarray,
    began: float,
) -> dict:
    """final_metrics.npz/csv, heatmap.png and summary.json; prints the table. Returns the summary."""
    statistics = outputs.write_final_metrics(run_dir, config, summaries, LEADING_METRICS)
    layout = 0
    render.render_heatmap(
        walls[layout],
        result["visits"].sum(axis=0)[layout],
        run_dir / "heatmap.png",
        title=f"{config.name}: visits on test layout {layout} ({config.seeds} seeds x {config.eval_episodes} episodes, "
        "best checkpoints)",
    )
    blockage = render_resolved_blockage(run_dir / "blockage.png", config, result, walls)
    print(
        f"wrote {blockage}: a Penetration that resolved a blockage"
        if blockage
        else "no test episode resolved a blockage by Penetration: no blockage.png"
    )
    split = f"test layouts ({config.eval_episodes} episodes per seed)"
    return outputs.write_summary(run_dir, config, progress, statistics, began, split, difficulty=config.difficulty)


def render_resolved_blockage(path_to_png: Path, config: ExperimentConfig, result: dict, walls: np.ndarray):
    """Fig. 5b: the first test episode (seed-major order) in which a Penetration begun after a background agent
    blocked the agent for `BLOCKAGE_STEPS` steps ended closer to the goal (info "resolved_blockages"), drawn with
    the background agents' tracks; returns the written path, or None when no episode has one (Medium: none
    can, and its paths are not recorded)."""
    resolved = np.asarray(result["episode"]["resolved_blockages"])  # (S, B)
    if not resolved.any():
        return None
    seed, env_index = (int(i) for i in np.argwhere(resolved > 0)[0])
    paths = jax.tree.map(lambda x: np.asarray(x[seed]), result["paths"])
    length = int(result["episode"]["episode_length"][seed, env_index])
    options = render.executed_options(paths["options_used"][: length + 1, env_index])
    agent = paths["agent"][: length + 1, env_index]
    layout = int(paths["layout"][env_index])
    return render.render_episode(
        walls[layout],
        agent,
        paths["goal"][env_index],
        agent[0],
        options,
        background=paths["background"][: length + 1, env_index],
        path_to_png=path_to_png,
        title=f"{config.name}: seed {config.seed + seed}, test layout {layout}: a blockage resolved by Penetration",
    )


def parse_args(argv: list[str] | None = None) -> ExperimentConfig:
    """--preset is read first and gives tyro the defaults that the other flags then override."""
    return config_layers.parse_with_preset(ExperimentConfig, PRESETS, preset_config, argv, __doc__)


def main(argv: list[str] | None = None) -> dict:
    """The command line (argv: sys.argv[1:] by default); a bad config exits 2, a non-finite loss 1."""
    errors = (NonFiniteError, checkpointing.NoRestorableCheckpointError, checkpointing.RunMismatchError)
    return config_layers.run_cli("experiments.maze", run, lambda: parse_args(argv), errors)


if __name__ == "__main__":
    main()
