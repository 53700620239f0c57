"""The air-combat experiment's config: `AirCombatConfig`, its presets, and their resolution and checks.

The fields both experiments share are experiments.harness.base_config's `RunConfig`; the layering of `train` /
`offpolicy` and the run-directory guard are experiments.harness.config_layers' (shared with the maze). Presets:
- `default`: the 2-core machine. 8 envs per seed (all seeds in one pool of 2 workers), 128-step rollouts, an MLP
  over the 40 features (TART's K-step context carries the history), 1M env steps per seed.
- `paper`: a many-core machine with a GPU: LAG's 1v1 scale (32 envs x 3000 steps per update, 4 epochs, 5
  minibatches: shared/notes/host-training.md) and LAG's 1e8 env steps, the paper giving no air-combat budget.
- `tiny`: seconds, for tests: 2 envs per seed, 8-step rollouts, 24-step episodes, in-process envs.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Literal

from experiments.harness import config_layers
from experiments.harness.base_config import RunConfig
from experiments.harness.config_layers import ConfigError
from sims.aircombat.scenarios import SCENARIOS


@dataclasses.dataclass(frozen=True)
class AirCombatConfig(RunConfig):
    """One air-combat experiment: several seeds of one algorithm on one scenario (paper Sec. IV-B)."""

    name: str | None = None  # run directory name under out_dir (None: "aircombat-<scenario>-<algo>")
    eval_episodes: int = 16  # validation episodes per seed (evaluation pool 0)
    # the PPO family's evaluation policy: the trained stochastic one, or argmax a_d and mean a_c (experiments.aircombat)
    eval_policy: Literal["sample", "greedy"] = "sample"
    # the target scenario (paper Sec. IV-B.3; hard-scripted: the former name of hard; hard-learned: Hard's geometry
    # against our learned pursuer; easy-close: the former Easy, a probe won by chance; sims/aircombat/scenarios.py)
    scenario: Literal["easy", "medium", "hard", "hard-scripted", "hard-learned", "easy-close"] = "easy"
    curriculum: bool = True  # train through scenarios.curriculum_for(scenario) (False: the target from the start)
    max_steps: int | None = None  # episode horizon in agent steps for training and evaluation (None: 1800)
    test_episodes: int = 32  # test episodes per seed of the best checkpoints (evaluation pool 1)
    replays_per_seed: int = 2  # test episodes per seed saved as ACMI + track PNG (a win and a loss where both occur)
    num_workers: int | None = None  # pool worker processes (None: one per core; 0: in-process)


PRESETS: dict[str, dict] = {
    "default": {
        "total_steps": 1_000_000,
        "eval_every": 12,  # 49k env steps per seed between validations: ~20 in the budget
        "eval_episodes": 16,
        "test_episodes": 32,
        "train": {"num_envs": 8, "rollout_steps": 128, "updates_per_chunk": 4, "num_minibatches": 2, "nce_envs": 4},
        "offpolicy": {"replay_size": 200_000, "learning_starts": 4096},
    },
    "paper": {
        "total_steps": 100_000_000,
        "eval_every": 5,
        "eval_episodes": 64,
        "test_episodes": 256,
        "train": {
            "num_envs": 32,
            "rollout_steps": 3000,
            "updates_per_chunk": 1,
            "num_minibatches": 4,
            "nce_envs": 8,
            "entropy_coef_continuous": 0.001,
            "torso": "gru",  # Bae et al.'s GRU-MLP policy and critic (LAG: GRU 128, chunks of 8 steps)
        },
        "offpolicy": {"replay_size": 1_000_000, "learning_starts": 96_000},
    },
    "tiny": {
        "total_steps": 3 * 16,
        "max_steps": 24,
        "eval_every": 1,
        "eval_episodes": 2,
        "test_episodes": 2,
        "num_workers": 0,
        "train": {
            "num_envs": 2,
            "rollout_steps": 8,
            "updates_per_chunk": 1,
            "num_epochs": 1,
            "num_minibatches": 1,
            "nce_envs": 2,
            "warmup_updates": 1,
            "hidden": 32,
            "state_dim": 32,
        },
        "offpolicy": {
            "replay_size": 256,
            "replay_batch": 8,
            "learning_starts": 16,
            "gradient_steps": 1,
            "hidden": 32,
            "vae_pretrain_steps": 2,
            "lsc_samples": 16,
        },
    },
}
# fields that do not change what a run computes: they may differ between a run and its --resume
RESUMABLE_FIELDS = (
    "resume",
    "restart",
    "layered",
    "total_steps",
    "out_dir",
    "num_workers",
    "replays_per_seed",
    "test_episodes",
)


def preset_config(preset: str = "default", **fields) -> AirCombatConfig:
    """The AirCombatConfig of `preset` with `fields` on top (`train` may be a TrainConfig or a dict of fields)."""
    return config_layers.preset_config(AirCombatConfig, PRESETS, preset, **fields)


def resolve(config: AirCombatConfig) -> AirCombatConfig:
    """Fill the None fields, apply the layering rule and validate everything (ConfigError naming the field)."""
    preset = preset_config(config.preset)
    total_steps = preset.total_steps if config.total_steps is None else config.total_steps
    config_layers.check_at_least(
        1,
        seeds=config.seeds,
        eval_every=config.eval_every,
        total_steps=total_steps,
        eval_episodes=config.eval_episodes,
        test_episodes=config.test_episodes,
        max_steps=config.max_steps,
    )
    config_layers.check_at_least(0, replays_per_seed=config.replays_per_seed, num_workers=config.num_workers)
    if config.scenario not in SCENARIOS:
        raise ConfigError(f"scenario must be one of {sorted(SCENARIOS)}, got {config.scenario!r}")
    # an empty --name is a mistake, not a request for the default name
    name = config_layers.check_name(
        config.name if config.name is not None else f"aircombat-{config.scenario}-{config.algo}"
    )
    train, offpolicy = config_layers.resolve_sections(config, preset)
    config_layers.check_budget(config.algo, train, offpolicy, total_steps, config.seeds)
    config_layers.check_seed(config.seed, config.seeds)
    envs = config.seeds * train.num_envs
    if config.num_workers is not None and config.num_workers > envs:
        raise ConfigError(
            f"num_workers must be <= the {envs} training envs (seeds x train.num_envs), got {config.num_workers}"
        )
    return dataclasses.replace(config, total_steps=total_steps, name=name, train=train, offpolicy=offpolicy)


def check_run_dir(config: AirCombatConfig, run_dir: Path) -> None:
    """Refuse to overwrite a run with checkpoints unless resuming; on resume, the config must match."""
    config_layers.check_run_dir(config, run_dir, RESUMABLE_FIELDS)
