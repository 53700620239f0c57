"""The experiment's config: `ExperimentConfig`, its presets, and their resolution and checks.

`resolve(config)` fills what a preset left open, applies the algorithm's switches to the train fields the
user did not set (see experiments/maze.py's docstring for the rule) and checks every field before anything
is compiled; `check_run_dir` guards an existing run directory and a `--resume` against a changed config.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Literal

from experiments import checkpointing, seeds
from tart_jax.baselines.config import OFF_POLICY_ALGORITHMS, OffPolicyConfig, offpolicy_config_for
from tart_jax.config import TrainConfig, config_for

Algo = Literal["tart", "tart-no-nce", "tart-no-vq", "hppo", "paddpg", "pdqn", "mpdqn", "hyar"]


@dataclasses.dataclass(frozen=True)
class ExperimentConfig:
    """One maze experiment: several seeds of one algorithm on one difficulty."""

    seeds: int = 5  # independent training runs; seed i uses PRNGKey(seed + i)
    difficulty: Literal["easy", "medium", "hard"] = "easy"  # maze difficulty (paper Sec. IV-A)
    algo: Algo = "tart"  # algorithm of Table I (sets train switches; the last four are off-policy baselines)
    total_steps: int | None = None  # env steps per seed (None: the preset's), rounded up to whole chunks
    preset: Literal["default", "paper", "tiny"] = "default"  # the defaults this config started from
    name: str | None = None  # run directory name under out_dir (None: "<difficulty>-<algo>")
    out_dir: str = "runs"  # parent directory of run directories
    resume: bool = False  # continue the run directory's latest checkpoint (a new run if it has none)
    eval_every: int = 5  # chunks between validation evaluations (each one also saves a checkpoint)
    eval_episodes: int = 128  # episodes per seed of every validation and of the final test evaluation
    num_devices: int | None = None  # devices the seeds are spread over (None: min(local devices, seeds))
    seed: int = 0  # base seed
    train: TrainConfig = TrainConfig()  # trainer hyperparameters (the algo rule of the module docstring applies)
    # the off-policy baselines' hyperparameters (paddpg, pdqn, mpdqn, hyar; the same algo rule applies)
    offpolicy: OffPolicyConfig = OffPolicyConfig()


# Preset -> ExperimentConfig fields and TrainConfig overrides (the rest: the dataclasses' defaults).
PRESETS: dict[str, dict] = {
    # 5 Easy seeds in a few minutes on a 2-core laptop CPU (README); the seeds solve Easy's validation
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
        },  # fmt: skip
    },
}
# fields that do not change what a run computes: they may differ between a run and its --resume
RESUMABLE_FIELDS = ("resume", "total_steps", "out_dir", "num_devices")


class ConfigError(ValueError):
    """A bad experiment setting, found before anything is compiled (the CLI prints it and exits 2)."""


def preset_config(preset: str = "default", **fields) -> ExperimentConfig:
    """The ExperimentConfig of `preset` with `fields` on top (`train` may be a TrainConfig or a dict of fields)."""
    spec = PRESETS[preset]
    train = fields.pop("train", {})
    if isinstance(train, TrainConfig):
        train = {f.name: getattr(train, f.name) for f in dataclasses.fields(TrainConfig)}
    offpolicy = fields.pop("offpolicy", {})
    if isinstance(offpolicy, OffPolicyConfig):
        offpolicy = dataclasses.asdict(offpolicy)
    values = {key: value for key, value in spec.items() if key not in ("train", "offpolicy")}
    return ExperimentConfig(
        preset=preset, train=TrainConfig(**{**spec["train"], **train}),
        offpolicy=OffPolicyConfig(**{**spec.get("offpolicy", {}), **offpolicy}), **{**values, **fields},
    )  # fmt: skip


def resolve_train(algo: str, train: TrainConfig, preset: str) -> TrainConfig:
    """The train config `algo` runs: fields equal to the preset's follow config_for(algo); see the docstring.

    The off-policy baselines take H-PPO's train config (no representation): they read only the shared fields
    (num_envs, rollout_steps, updates_per_chunk, gamma and the torso).
    """
    algo = "hppo" if algo in OFF_POLICY_ALGORITHMS else algo
    base, preset_train, algo_train = TrainConfig(), preset_config(preset).train, config_for(algo)
    switches = {f.name for f in dataclasses.fields(TrainConfig) if getattr(algo_train, f.name) != getattr(base, f.name)}
    preset_fields = {
        f.name: getattr(preset_train, f.name)
        for f in dataclasses.fields(TrainConfig)
        if f.name not in switches and getattr(preset_train, f.name) != getattr(base, f.name)
    }
    user_fields = {
        f.name: getattr(train, f.name)
        for f in dataclasses.fields(TrainConfig)
        if getattr(train, f.name) != getattr(preset_train, f.name)
    }
    try:
        return config_for(algo, **{**preset_fields, **user_fields})
    except ValueError as error:
        raise ConfigError(f"train: {error}") from None


def resolve_offpolicy(algo: str, offpolicy: OffPolicyConfig, preset: str) -> OffPolicyConfig:
    """The off-policy config `algo` runs, by the same rule as `resolve_train`: your fields win, then the
    algorithm's values (`offpolicy_config_for`), then the preset's."""
    if algo not in OFF_POLICY_ALGORITHMS:
        return offpolicy
    fields = [f.name for f in dataclasses.fields(OffPolicyConfig)]
    base, preset_values, algo_values = OffPolicyConfig(), preset_config(preset).offpolicy, offpolicy_config_for(algo)
    switches = {name for name in fields if getattr(algo_values, name) != getattr(base, name)}
    preset_fields = {name: getattr(preset_values, name) for name in fields
                     if name not in switches and getattr(preset_values, name) != getattr(base, name)}  # fmt: skip
    user_fields = {name: getattr(offpolicy, name) for name in fields
                   if getattr(offpolicy, name) != getattr(preset_values, name)}  # fmt: skip
    try:
        return offpolicy_config_for(algo, **{**preset_fields, **user_fields})
    except ValueError as error:
        raise ConfigError(str(error)) from None


def resolve(config: ExperimentConfig) -> ExperimentConfig:
    """Fill the None fields, apply the algo rule and validate everything (ConfigError naming the field)."""
    preset = preset_config(config.preset)
    total_steps = preset.total_steps if config.total_steps is None else config.total_steps
    for name, value in (
        ("seeds", config.seeds),
        ("eval_every", config.eval_every),
        ("eval_episodes", config.eval_episodes),
        ("total_steps", total_steps),
    ):
        if value < 1:
            raise ConfigError(f"{name} must be >= 1, got {value}")
    name = config.name or f"{config.difficulty}-{config.algo}"
    if name in ("", ".", "..") or Path(name).name != name:
        raise ConfigError(f"name must be a plain directory name, got {name!r}")
    # one seed per device where there are enough (see experiments/__init__.py for why)
    default_devices = min(seeds.available_devices(), config.seeds)
    num_devices = default_devices if config.num_devices is None else config.num_devices
    if not 1 <= num_devices <= seeds.available_devices():
        raise ConfigError(f"num_devices must be in [1, {seeds.available_devices()}] (local devices), got {num_devices}")
    train = resolve_train(config.algo, config.train, config.preset)
    offpolicy = resolve_offpolicy(config.algo, config.offpolicy, config.preset)
    if config.algo in OFF_POLICY_ALGORITHMS and offpolicy.replay_size % train.num_envs:
        raise ConfigError(f"offpolicy.replay_size ({offpolicy.replay_size}) must be a multiple of train.num_envs "
                          f"({train.num_envs})")  # fmt: skip
    return dataclasses.replace(config, total_steps=total_steps, name=name, num_devices=num_devices, train=train,
                               offpolicy=offpolicy)  # fmt: skip


def flat_config(config: ExperimentConfig) -> dict:
    """{"seeds": 5, ..., "train.num_envs": 64, ...} as JSON would store it."""
    values = json.loads(json.dumps(dataclasses.asdict(config)))
    for section in ("train", "offpolicy"):
        values |= {f"{section}.{key}": value for key, value in values.pop(section).items()}
    return values


def check_run_dir(config: ExperimentConfig, run_dir: Path) -> None:
    """Refuse to overwrite a run with checkpoints unless resuming; on resume, the config must match."""
    has_checkpoints = checkpointing.has_checkpoints(run_dir / "checkpoints")
    if has_checkpoints and not config.resume:
        raise ConfigError(f"{run_dir} already holds checkpoints: pass --resume to continue it or --name for a new run")
    if has_checkpoints and (run_dir / "config.json").exists():
        saved = json.loads((run_dir / "config.json").read_text())
        for section in ("train", "offpolicy"):
            saved |= {f"{section}.{key}": value for key, value in saved.pop(section, {}).items()}
        requested = flat_config(config)
        differing = [
            f"{key}: saved {saved.get(key)!r}, requested {requested.get(key)!r}"
            for key in sorted(set(saved) | set(requested))
            if key not in RESUMABLE_FIELDS and saved.get(key) != requested.get(key)
        ]
        if differing:
            raise ConfigError(
                f"--resume: the config differs from {run_dir / 'config.json'}:\n  " + "\n  ".join(differing)
            )
