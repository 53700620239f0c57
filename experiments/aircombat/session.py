"""The library half of the air-combat experiment, below its command line: a run's host trainer and greedy policy on
a host env (`make_session`), the evaluation of every seed on an evaluation pool (`evaluate_seeds`), the scenario
evaluation plays (`target_scenario`), and a saved run loaded back (`load_run`).

experiments.aircombat.training trains with these; experiments.modes and experiments.opponent read saved runs
through them, so neither imports the command line.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import jax
import numpy as np

from experiments.aircombat.config import AirCombatConfig, resolve
from experiments.harness import config_layers
from experiments.harness.progress import restore_best_params
from sims.aircombat import scenarios
from sims.aircombat.env import END_CAUSES
from sims.aircombat.host_env import make_evaluation_env
from tart_jax import baselines, host_driver, ppo
from tart_jax import evaluate as evaluation
from tart_jax.baselines import offpolicy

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


def load_run(run_dir: Path, saved: dict):
    """(resolved AirCombatConfig, best params per seed, Agent) of an experiments.aircombat run directory."""
    config = config_layers.config_from_saved(AirCombatConfig, saved, Path(run_dir) / "config.json")
    config = resolve(dataclasses.replace(config, num_workers=0, layered=True))
    # the trainer's template needs its host env's size (every seed's envs); in-process, only the spec is read
    num_envs = config.seeds * config.train.num_envs
    with make_evaluation_env(target_scenario(config), num_envs, TEST_POOL, num_workers=0) as host_env:
        session = make_session(config, host_env)
        best_params = restore_best_params(Path(run_dir) / "checkpoints", session.template())
        return config, best_params, ppo.make_agent(config.train, host_env)
