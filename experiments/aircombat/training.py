"""Train TART (an ablation, H-PPO or an off-policy baseline) on the JSBSim air combat over several seeds, pick
each seed's best checkpoint on the validation episodes, and report it on held-out test episodes.

    python -m experiments.aircombat --seeds 3 --scenario easy
    python -m experiments.aircombat --scenario medium --algo hppo --total-steps 3000000
    python -m experiments.aircombat --name aircombat-easy-tart --resume      # continue the latest checkpoint

The same shape, outputs and guarantees as experiments.maze (the code they share lives in experiments.harness:
config_layers, outputs, progress, reporting, chunk_loop), on the host driver (tart_jax.host_driver): all seeds'
envs in one pool of JSBSim worker processes, the learner vmapped over seeds.

- **Curriculum** (`--curriculum`, on by default): training moves through `scenarios.curriculum_for(scenario)`
  (pursuit without weapons, then neutral with weapons, then the target) by the share of the budget done, at
  chunk boundaries; `--no-curriculum` trains on the target from the start. Evaluation always plays the target
  scenario with every weapon on.
- **Validation and test** play evaluation pools 0 and 1 (`sims.aircombat.host_env.evaluation_seed`): start
  geometries seeded from 2**31 and from 2**31 + 2**20 on, apart from each other and from every training seed;
  every validation replays the same episodes, one episode per env.
- **Episodes end at every checkpoint** (our choice): after each validation the training pool is reset and
  every env's context restarts (the host driver's `resume`), as a resumed run must do, so a run resumed from
  a checkpoint computes the same curves as one that was never interrupted. The episodes in flight there are
  cut as truncations (bootstrapped), like a curriculum stage change.
- **Policy at evaluation** (`--eval-policy`): `sample` (default) plays the trained stochastic policy, `greedy`
  its argmax a_d and mean a_c; the off-policy baselines always play their own greedy policy. Our choice, measured:
  on Easy the greedy TART policy never fired (option_share_1 = 0, success 0) while its sampled rollouts won 50-100 %
  of their episodes: a missile is one step of an engagement, which a per-step argmax never picks.
- **Replays**: `replays_per_seed` of each seed's test episodes (a win and a loss where both occur) are played
  again on a fresh test pool that keeps those envs' step infos (`EnvPool.record`): the same episodes, checked
  against the test's (`matches_test`), written as Tacview ACMI and a 3-D track PNG with the option events
  marked (replays/).

Outputs in `<out_dir>/<name>/`: config.json, curves.npz/csv, eval.npz/csv, final_metrics.npz/csv,
summary.json, learning_curve.png, replays/ and checkpoints/ (orbax, at every validation).
"""

from __future__ import annotations

import time
from collections.abc import Callable

import jax
import numpy as np

from experiments.aircombat import config as aircombat_config
from experiments.aircombat.config import PRESETS, AirCombatConfig, check_run_dir, preset_config, resolve
from experiments.aircombat.replays import write_replays
from experiments.aircombat.session import (
    TEST_POOL,
    VALIDATION_POOL,
    HostSession,
    evaluate_seeds,
    make_session,
    target_scenario,
    with_horizon,
)
from experiments.harness import checkpointing, chunk_loop, config_layers, outputs, seeds
from experiments.harness.config_layers import ConfigError
from experiments.harness.progress import NonFiniteError, Progress
from sims.aircombat import scenarios
from sims.aircombat.host_env import make_evaluation_env, make_host_env
from sims.aircombat.pool import PoolTimeoutError
from sims.aircombat.pool_worker import WorkerError

# first rows of the summary table, in this order (the other metrics follow)
LEADING_METRICS = tuple(
    "success tte spe missiles_fired missiles_hit countermeasures_used countermeasures_effective gun_kills "
    "option_share_0 option_share_1 option_share_2 option_share_3 code_perplexity dead_codes".split()
)


def stages(config: AirCombatConfig, num_chunks: int) -> list[tuple[int, scenarios.ScenarioConfig]]:
    """(first chunk, training scenario) of each curriculum stage, or the target alone without the curriculum."""
    if not config.curriculum:
        return [(0, target_scenario(config))]
    schedule = scenarios.curriculum_for(config.scenario)
    return [(int(np.ceil(start * num_chunks)), with_horizon(stage, config.max_steps)) for start, stage in schedule]


def stage_at(schedule: list[tuple[int, scenarios.ScenarioConfig]], chunk: int) -> scenarios.ScenarioConfig:
    return [scenario for first, scenario in schedule if first <= chunk][-1]


class StagedHostEnv:
    """The training host env through the curriculum: one pool at a time, rebuilt when the stage changes (same
    spec: the 40 features and the 4-option mask do not depend on the scenario)."""

    def __init__(self, make: Callable, scenario: scenarios.ScenarioConfig):
        self.make, self.scenario = make, scenario
        self.env = make(scenario)
        self.spec, self.num_envs = self.env.spec, self.env.num_envs

    def switch(self, scenario: scenarios.ScenarioConfig) -> bool:
        """Fly `scenario` from the next reset on; True if that rebuilt the pool."""
        if scenario == self.scenario:
            return False
        self.env.close()
        self.env, self.scenario = self.make(scenario), scenario
        if self.env.spec != self.spec:
            raise RuntimeError(f"curriculum stage {scenario.name!r} changes the env spec")
        return True

    def reset(self, keys):
        return self.env.reset(keys)

    def step(self, keys, action):
        return self.env.step(keys, action)

    def close(self) -> None:
        self.env.close()


def run(config: AirCombatConfig, scenario: scenarios.ScenarioConfig | None = None, initial_params=None) -> dict:
    """Train, validate, checkpoint, test, replay and write every output; returns the summary (also summary.json).

    For experiments.opponent: `scenario` replaces config.scenario's for training (without a curriculum) and
    evaluation (its max_steps must be the config's horizon); `initial_params` (every seed's params stacked, the
    state's layout) replace a new run's initial params (a warm start; the optimizer starts fresh)."""
    began = time.perf_counter()
    config = resolve(config)
    run_dir = outputs.open_run_dir(config, check_run_dir)
    chunk_steps, num_chunks = outputs.chunking(config)
    if scenario is not None and scenario.max_steps != target_scenario(config).max_steps:
        raise ConfigError(f"run: the scenario's max_steps ({scenario.max_steps}) differs from the config's horizon")
    schedule = stages(config, num_chunks) if scenario is None else [(0, scenario)]
    evaluated = target_scenario(config) if scenario is None else scenario
    plan = ", ".join(f"{scenario.name} from chunk {first}" for first, scenario in schedule)
    print(
        f"{config.name}: {config.algo} on {config.scenario}, {config.seeds} seeds x {config.train.num_envs} envs "
        f"in one pool, {num_chunks} chunks of {chunk_steps:,} env steps per seed; training: {plan}"
    )
    total_envs = config.seeds * config.train.num_envs

    def make_training_env(scenario):
        return make_host_env(scenario, total_envs, config.num_workers, seed=config.seed)

    def make_eval_env(pool: int, episodes: int):
        return make_evaluation_env(evaluated, config.seeds * episodes, pool, config.num_workers)

    identity = config_layers.run_identity(config, aircombat_config.RESUMABLE_FIELDS)
    checkpointer = checkpointing.Checkpointer(run_dir / "checkpoints", identity)
    resuming = checkpointing.resume_step(checkpointer, config.resume, config.restart) is not None
    start_chunk = checkpointer.latest_step() if resuming else 0
    host_env = StagedHostEnv(make_training_env, stage_at(schedule, start_chunk))
    try:
        session = make_session(config, host_env)
        if resuming:
            progress, state = Progress.restore(checkpointer, session.template())
            print(
                f"resumed from checkpoint {progress.chunk} in {checkpointer.directory} "
                f"({progress.chunk} of {num_chunks} chunks done)"
            )
        else:
            if config.resume:
                print(f"no checkpoint in {checkpointer.directory}: starting a new run")
            state = session.init(seeds.seed_keys(config, None))
            if initial_params is not None:
                state = state._replace(learner=state.learner.replace(params=initial_params))
            progress = Progress.start(jax.device_get(state.params))
        with make_eval_env(VALIDATION_POOL, config.eval_episodes) as val_env:
            train_chunks(config, session, host_env, val_env, schedule, checkpointer, progress, state, began, resuming)
    finally:
        host_env.close()
        checkpointer.close()
    with make_eval_env(TEST_POOL, config.test_episodes) as test_env:
        summaries, result = evaluate_seeds(config, session, test_env, progress.best_params, config.test_episodes)
    replays = write_replays(
        config,
        session,
        progress.best_params,
        result,
        lambda: make_eval_env(TEST_POOL, config.test_episodes),
        run_dir / "replays",
    )
    statistics = outputs.write_final_metrics(run_dir, config, summaries, LEADING_METRICS)
    split = f"test episodes (evaluation pool {TEST_POOL}, {config.test_episodes} per seed)"
    return outputs.write_summary(
        run_dir,
        config,
        progress,
        statistics,
        began,
        split,
        scenario=config.scenario,
        curriculum=[[first, scenario.name] for first, scenario in schedule],
        replays=replays,
    )


def train_chunks(
    config: AirCombatConfig,
    session: HostSession,
    host_env: StagedHostEnv,
    val_env,
    schedule,
    checkpointer: checkpointing.Checkpointer,
    progress: Progress,
    state,
    began: float,
    fresh: bool,
) -> None:
    """`chunk_loop.run_chunks` on the host driver: a chunk is `updates_per_chunk` host updates, after the
    curriculum's stage change at its boundary; a validation plays the validation pool.

    The training env is reset (every context restarted) before a chunk that follows a checkpoint or a stage
    change, and before the first chunk of a resumed run (`fresh`): once, so both paths compute the same."""
    reset = [fresh]  # episodes end at every checkpoint (module docstring)

    def run_chunk(state):
        if host_env.switch(stage_at(schedule, progress.chunk)):
            print(f"  curriculum: {host_env.scenario.name} from chunk {progress.chunk}")
            reset[0] = True
        if reset[0]:
            state, reset[0] = session.resume(state), False
        chunk = []
        for _ in range(config.train.updates_per_chunk):
            state, metrics = session.update(state)
            chunk.append(jax.device_get(metrics))
        return state, {name: np.stack([m[name] for m in chunk], axis=1) for name in chunk[0]}  # (S, U)

    def validate(state):
        host_state = jax.device_get(state)
        summaries, _ = evaluate_seeds(config, session, val_env, host_state.params, config.eval_episodes)
        reset[0] = True
        return host_state, summaries

    title = f"{config.name}: {config.algo} on {config.scenario}, {config.seeds} seeds"
    chunk_loop.run_chunks(config, progress, checkpointer, state, run_chunk, validate, title, began, time_metric="tte")


def parse_args(argv: list[str] | None = None) -> AirCombatConfig:
    """--preset is read first and gives tyro the defaults that the other flags then override."""
    return config_layers.parse_with_preset(AirCombatConfig, PRESETS, preset_config, argv, __doc__)


def main(argv: list[str] | None = None) -> dict:
    """The command line (argv: sys.argv[1:] by default); a bad config exits 2, a non-finite loss or a failed
    simulator pool 1 (the checkpoints written so far are kept: --resume continues)."""
    errors = (
        NonFiniteError,
        WorkerError,
        PoolTimeoutError,
        checkpointing.NoRestorableCheckpointError,
        checkpointing.RunMismatchError,
    )
    return config_layers.run_cli("experiments.aircombat", run, lambda: parse_args(argv), errors)


if __name__ == "__main__":
    main()
