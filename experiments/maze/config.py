"""The experiment's config: `ExperimentConfig`, its presets, and their resolution and checks.

`resolve(config)` fills what a preset left open, applies the algorithm's switches to the train fields the
user did not set (see experiments/maze/training.py's docstring for the rule) and checks every field before anything
is compiled; `check_run_dir` guards an existing run directory and a `--resume` against a changed config.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Literal

from experiments.harness import config_layers, seeds
from experiments.harness.base_config import RunConfig
from experiments.harness.config_layers import Algo, ConfigError, flat_config  # noqa: F401 (this module's API)
from tart_jax.baselines.config import OffPolicyConfig
from tart_jax.config import TrainConfig


@dataclasses.dataclass(frozen=True)
class ExperimentConfig(RunConfig):
    """One maze experiment: several seeds of one algorithm on one difficulty."""

    name: str | None = None  # run directory name under out_dir (None: "<difficulty>-<algo>")
    eval_episodes: int = 128  # episodes per seed of every validation and of the final test evaluation
    # the PPO family's evaluation policy: the trained stochastic one, or argmax a_d and the mean a_c. Sampling by
    # default, measured: on Hard a greedy policy that once heads into a wall sees the same observation again and
    # repeats the move to the horizon (docs/results/maze-medium-hard.md); the off-policy
    # baselines always play their own greedy policy
    eval_policy: Literal["sample", "greedy"] = "sample"
    # maze difficulty (paper Sec. IV-A; "-lenient": the first, uncalibrated Medium and Hard, docs/maze.md "Calibration")
    difficulty: Literal["easy", "medium", "hard", "medium-lenient", "hard-lenient"] = "easy"
    num_devices: int | None = None  # devices the seeds are spread over (None: min(local devices, seeds))


# Preset -> ExperimentConfig fields and TrainConfig overrides (the rest: the dataclasses' defaults).
PRESETS: dict[str, dict] = {
    # 5 Easy seeds in a few minutes on a 2-core laptop CPU (README quick start); the seeds solve Easy's validation
    # layouts after 3-4 chunks
    "default": {"total_steps": 10 * 20_480, "eval_every": 2, "eval_episodes": 128, "train": {}},
    # the paper's scale (Sec. IV-A: Learn-to-Follow's ResNet, ~5M parameters; 20M steps), for GPUs
    "paper": {
        "total_steps": 20_000_000,
        "eval_every": 3,
        "eval_episodes": 1024,
        "train": {
            "num_envs": 1024,
            "rollout_steps": 64,
            "channels": 64,
            "num_blocks": 8,
            "state_dim": 512,
            "hidden": 256,  # 5.1M params for H-PPO, 5.7M for TART (its projectors, codebook, decoder)
        },
    },
    # a smoke run of seconds (plus compiling), for tests
    "tiny": {
        "total_steps": 4 * 64,
        "eval_every": 1,
        "eval_episodes": 8,
        "train": {
            "num_envs": 8,
            "rollout_steps": 8,
            "updates_per_chunk": 2,
            "num_epochs": 1,
            "num_minibatches": 2,
            "warmup_updates": 1,
        },
        "offpolicy": {
            "replay_size": 512,
            "replay_batch": 16,
            "learning_starts": 64,
            "gradient_steps": 2,
            "hidden": 32,
            "vae_pretrain_steps": 2,
            "lsc_samples": 64,
        },
    },
}
# fields that do not change what a run computes: they may differ between a run and its --resume
RESUMABLE_FIELDS = ("resume", "restart", "layered", "total_steps", "out_dir", "num_devices")


def preset_config(preset: str = "default", **fields) -> ExperimentConfig:
    """The ExperimentConfig of `preset` with `fields` on top (`train` may be a TrainConfig or a dict of fields)."""
    return config_layers.preset_config(ExperimentConfig, PRESETS, preset, **fields)


def resolve_train(algo: str, train: TrainConfig, preset: str) -> TrainConfig:
    """The train config `algo` runs under `preset` (config_layers.resolve_train)."""
    return config_layers.resolve_train(algo, train, preset_config(preset).train)


def resolve_offpolicy(algo: str, offpolicy: OffPolicyConfig, preset: str) -> OffPolicyConfig:
    """The off-policy config `algo` runs under `preset` (config_layers.resolve_offpolicy)."""
    return config_layers.resolve_offpolicy(algo, offpolicy, preset_config(preset).offpolicy)


def resolve(config: ExperimentConfig) -> ExperimentConfig:
    """Fill the None fields, apply the algo rule and validate everything (ConfigError naming the field)."""
    preset = preset_config(config.preset)
    total_steps = preset.total_steps if config.total_steps is None else config.total_steps
    config_layers.check_at_least(
        1, seeds=config.seeds, eval_every=config.eval_every, eval_episodes=config.eval_episodes, total_steps=total_steps
    )
    # an empty --name is a mistake, not a request for the default name
    name = config_layers.check_name(config.name if config.name is not None else f"{config.difficulty}-{config.algo}")
    # one seed per device where there are enough (see experiments/__init__.py for why)
    default_devices = min(seeds.available_devices(), config.seeds)
    num_devices = default_devices if config.num_devices is None else config.num_devices
    if not 1 <= num_devices <= seeds.available_devices():
        raise ConfigError(f"num_devices must be in [1, {seeds.available_devices()}] (local devices), got {num_devices}")
    train, offpolicy = config_layers.resolve_sections(config, preset)
    config_layers.check_budget(config.algo, train, offpolicy, total_steps, config.seeds)
    config_layers.check_seed(config.seed, config.seeds)
    return dataclasses.replace(
        config, total_steps=total_steps, name=name, num_devices=num_devices, train=train, offpolicy=offpolicy
    )


def check_run_dir(config: ExperimentConfig, run_dir: Path) -> None:
    """Refuse to overwrite a run with checkpoints unless resuming; on resume, the config must match."""
    config_layers.check_run_dir(config, run_dir, RESUMABLE_FIELDS)
