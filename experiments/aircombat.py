"""Train TART (an ablation, H-PPO or an off-policy baseline) on the JSBSim air combat over several seeds, pick
each seed's best checkpoint on the validation episodes, and report it on held-out test episodes.

    python -m experiments.aircombat --seeds 3 --scenario easy
    python -m experiments.aircombat --scenario medium --algo hppo --total-steps 3000000
    python -m experiments.aircombat --name aircombat-easy-tart --resume      # continue the latest checkpoint

The same shape, outputs and guarantees as experiments.maze (the code they share lives in experiments.
config_layers, experiments.outputs, experiments.progress, experiments.reporting), on the host driver
(tart_jax.host_driver): all seeds' envs in one pool of JSBSim worker processes, the learner vmapped over seeds.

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

import dataclasses
import time
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import jax
import numpy as np

from experiments import checkpointing, chunk_loop, config_layers, outputs, reporting, seeds
from experiments.aircombat_config import PRESETS, AirCombatConfig, check_run_dir, preset_config, resolve
from experiments.config_layers import ConfigError
from experiments.progress import NonFiniteError, Progress
from sims.aircombat import scenarios
from sims.aircombat.env import END_CAUSES
from sims.aircombat.host_env import make_evaluation_env, make_host_env
from sims.aircombat.pool import PoolTimeoutError
from sims.aircombat.pool_worker import WorkerError
from tart_jax import baselines, host_driver, ppo
from tart_jax import evaluate as evaluation
from tart_jax.baselines import offpolicy

# first rows of the summary table, in this order (the other metrics follow)
LEADING_METRICS = tuple(
    "success tte spe missiles_fired missiles_hit countermeasures_used countermeasures_effective gun_kills "
    "option_share_0 option_share_1 option_share_2 option_share_3 code_perplexity dead_codes".split()
)
VALIDATION_POOL, TEST_POOL = 0, 1  # evaluation_seed indices


class PPOState(NamedTuple):
    """The host PPO trainer's state as one pytree (checkpointed whole); `params` as the experiment reads them."""

    learner: ppo.Learner
    carry: ppo.RolloutCarry

    @property
    def params(self):
        return self.learner.params


class HostSession(NamedTuple):
    """The functions of one run on its training host env (every state with the seed axis first)."""

    init: Callable  # keys (S, 2) -> state
    update: Callable  # state -> (state, metrics {name: (S,)})
    resume: Callable  # state -> state with the host env reset and every context restarted
    template: Callable  # () -> the state's shapes and dtypes (checkpoint restore)
    policy: Callable  # the per-seed greedy policy (evaluate.make_policy_evaluate's form)
    num_codes: int  # codes counted at evaluation (0: none)


def target_scenario(config: AirCombatConfig) -> scenarios.ScenarioConfig:
    """The scenario evaluation plays: the target with every weapon on, the horizon `max_steps` if set."""
    return with_horizon(scenarios.get_scenario(config.scenario), config.max_steps)


def with_horizon(scenario: scenarios.ScenarioConfig, max_steps: int | None) -> scenarios.ScenarioConfig:
    return scenario if max_steps is None else dataclasses.replace(scenario, max_steps=max_steps)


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


def make_session(config: AirCombatConfig, host_env) -> HostSession:
    """The host trainer of `config.algo` on `host_env` (all seeds' envs) and its greedy policy."""
    train, num_seeds = config.train, config.seeds
    if config.algo in baselines.OFF_POLICY_ALGORITHMS:
        algorithm = baselines.make_algorithm(config.algo, train, config.offpolicy, host_env)
        trainer = host_driver.make_offpolicy_host_train(
            algorithm, train, config.offpolicy, host_env, config.total_steps, num_seeds
        )
        policy, _ = offpolicy.greedy_policy(algorithm, host_env, 1)
        return HostSession(trainer.init, trainer.update, trainer.resume, trainer.template, policy, 0)
    trainer = host_driver.make_host_train(train, host_env, num_seeds)

    def update(state: PPOState):
        learner, carry, metrics = trainer.update(state.learner, state.carry)
        return PPOState(learner, carry), metrics

    policy, _ = evaluation.tart_policy(train, host_env, 1, deterministic=config.eval_policy == "greedy")
    return HostSession(
        lambda keys: PPOState(*trainer.init(keys)),
        update,
        lambda state: PPOState(state.learner, trainer.resume(state.carry)),
        lambda: PPOState(*trainer.template()),
        policy,
        train.num_codes if train.conditions_on_code and train.use_vq else 0,
    )


def initial_memory(config: AirCombatConfig, num_envs: int):
    """The evaluation policy's initial carry for `num_envs` envs (TART: the last K - 1 z's and the GRU state;
    baselines: none)."""
    if config.algo in baselines.OFF_POLICY_ALGORITHMS:
        return np.zeros((num_envs, 0), np.float32)
    return jax.device_get(evaluation.tart_memory(config.train, num_envs))


def evaluate_seeds(config: AirCombatConfig, session: HostSession, eval_env, params, episodes: int):
    """Per-seed summaries of one greedy episode per env of `eval_env` (S * episodes envs, seed s owning envs
    s * episodes ...), and the raw `evaluate_on_host` result."""
    policy = evaluation.seed_batched_policy(session.policy, config.seeds)
    memory = initial_memory(config, eval_env.num_envs)
    horizon = target_scenario(config).max_steps + 1
    result = evaluation.evaluate_on_host(
        policy,
        memory,
        eval_env,
        params,
        jax.random.PRNGKey(config.seed),
        max_steps=horizon,
        num_codes=session.num_codes,
    )
    summaries = []
    for seed in range(config.seeds):
        rows = slice(seed * episodes, (seed + 1) * episodes)
        part = {
            "episode": {name: values[rows] for name, values in result["episode"].items()},
            "option_counts": result["env_option_counts"][rows].sum(axis=0),
        }
        if session.num_codes:
            part["code_counts"] = result["env_code_counts"][rows].sum(axis=0)
        summary = evaluation.summarize(part)
        causes = [episode["end_cause"] for episode in result["episodes"][rows]]
        summary |= {f"end_{cause}": causes.count(cause) / len(causes) for cause in END_CAUSES}
        summaries.append(summary)
    return summaries, result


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

    checkpointer = checkpointing.Checkpointer(run_dir / "checkpoints")
    resuming = config.resume and checkpointer.latest_restorable_step() is not None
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


def pick_replays(episodes: list[dict], count: int) -> list[int]:
    """Indices of up to `count` episodes: the first win and the first loss where both occur, then in order."""
    wins = [i for i, episode in enumerate(episodes) if episode["success"]]
    losses = [i for i, episode in enumerate(episodes) if not episode["success"]]
    picked = [group[0] for group in (wins, losses) if group][:count]
    return picked + [i for i in range(len(episodes)) if i not in picked][: count - len(picked)]


def same_episode(replayed: dict, tested: dict, rtol: float = 1e-5) -> bool:
    """The replay's episode dict equals the test episode's: every count and cause exactly, floats (the return)
    to `rtol` (its sum of 1800 step rewards rounds by batch size)."""
    if replayed.keys() != tested.keys():
        return False
    return all(
        np.isclose(a, b, rtol=rtol, atol=0.0) if isinstance(a, float) else a == b
        for a, b in ((replayed[k], tested[k]) for k in replayed)
    )


def write_replays(
    config: AirCombatConfig, session: HostSession, params, result: dict, make_test_env: Callable, directory: Path
) -> list:
    """Replays of the picked test episodes of every seed's best checkpoint (module docstring) -> their records."""
    from sims.aircombat.replay import EpisodeRecorder, plot_tracks, write_acmi

    if config.replays_per_seed == 0:
        return []
    episodes = config.test_episodes
    picks = {}  # env index of the test pool -> (seed, test episode)
    for seed in range(config.seeds):
        for index in pick_replays(result["episodes"][seed * episodes : (seed + 1) * episodes], config.replays_per_seed):
            picks[seed * episodes + index] = (seed, index)
    with make_test_env() as test_env:  # the test again, the picked envs' infos kept
        test_env.record(sorted(picks))
        evaluate_seeds(config, session, test_env, params, episodes)
        recordings = test_env.recordings
    directory.mkdir(parents=True, exist_ok=True)
    records = []
    for env_index, (seed, index) in sorted(picks.items()):
        recorder = EpisodeRecorder()
        for info in recordings[env_index]:  # the reset's info, then every step's up to the episode's end
            recorder.add(info)
            if "episode" in info:
                break
        episode, tested = recorder.episode, result["episodes"][env_index]
        outcome = "win" if episode["success"] else "loss"
        stem = f"seed{config.seed + seed}-test{index:03d}-{outcome}"
        title = f"{config.name} seed {config.seed + seed}, test episode {index}: {outcome} ({episode['end_cause']})"
        write_acmi(directory / f"{stem}.acmi", recorder.frames, title=title)
        plot_tracks(directory / f"{stem}.png", recorder.frames, title=title)
        records.append(
            {
                "seed": config.seed + seed,
                "test_episode": index,
                "file": stem,
                "episode": episode,
                "matches_test": same_episode(episode, tested),
            }
        )
    reporting.write_json({"replays": records}, directory / "replays.json")
    return [{key: record[key] for key in ("seed", "test_episode", "file", "matches_test")} for record in records]


def parse_args(argv: list[str] | None = None) -> AirCombatConfig:
    """--preset is read first and gives tyro the defaults that the other flags then override."""
    return config_layers.parse_with_preset(AirCombatConfig, PRESETS, preset_config, argv, __doc__)


def main(argv: list[str] | None = None) -> dict:
    """The command line (argv: sys.argv[1:] by default); a bad config exits 2, a non-finite loss or a failed
    simulator pool 1 (the checkpoints written so far are kept: --resume continues)."""
    errors = (NonFiniteError, WorkerError, PoolTimeoutError)
    return config_layers.run_cli("experiments.aircombat", run, lambda: parse_args(argv), errors)


if __name__ == "__main__":
    main()
