"""What every experiment's config shares: the algorithm names, the layering of preset / algorithm / user values
for the `train` and `offpolicy` sections, the common checks, the run-directory guard and the preset-first CLI.

An experiment config (experiments.maze_config.ExperimentConfig, experiments.aircombat_config.AirCombatConfig) is a
frozen dataclass with at least `seeds`, `algo`, `preset`, `name`, `resume`, `train` (TrainConfig) and `offpolicy`
(OffPolicyConfig). Layering rule of `train` / `offpolicy` (experiments/maze.py's docstring): a field you set keeps
your value (a value equal to the preset's counts as not set); every other field follows the algorithm's switches
(`config_for(algo)`, `offpolicy_config_for(algo)`), then the preset's value.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Literal

import tyro

from experiments import checkpointing
from tart_jax.baselines.config import OFF_POLICY_ALGORITHMS, OffPolicyConfig, offpolicy_config_for
from tart_jax.config import TrainConfig, config_for

Algo = Literal["tart", "tart-no-nce", "tart-no-vq", "hppo", "tart-no-rep", "paddpg", "pdqn", "mpdqn", "hyar"]
SECTIONS = ("train", "offpolicy")


class ConfigError(ValueError):
    """A bad experiment setting, found before anything is compiled (the CLI prints it and exits 2)."""


def preset_config(cls, presets: dict, preset: str, **fields):
    """cls (an experiment config) of `preset` in `presets` with `fields` on top; `train` / `offpolicy` may be a
    TrainConfig / OffPolicyConfig or a dict of fields, merged over the preset's."""
    spec = presets[preset]
    sections = {}
    for section, section_cls in (("train", TrainConfig), ("offpolicy", OffPolicyConfig)):
        given = fields.pop(section, {})
        if isinstance(given, section_cls):
            given = {f.name: getattr(given, f.name) for f in dataclasses.fields(section_cls)}
        sections[section] = section_cls(**{**spec.get(section, {}), **given})
    values = {key: value for key, value in spec.items() if key not in SECTIONS}
    return cls(preset=preset, **sections, **{**values, **fields})


def layered(cls, for_algo: Callable, algo: str, given, preset_values):
    """`for_algo(algo, **fields)` with the fields of `given` that differ from `preset_values` (the user's), then
    the preset's fields the algorithm does not switch (those equal to `cls()`'s are left to the algorithm)."""
    names = [f.name for f in dataclasses.fields(cls)]
    base, algo_values = cls(), for_algo(algo)
    switches = {name for name in names if getattr(algo_values, name) != getattr(base, name)}
    preset_fields = {name: getattr(preset_values, name) for name in names
                     if name not in switches and getattr(preset_values, name) != getattr(base, name)}  # fmt: skip
    user_fields = {name: getattr(given, name) for name in names
                   if getattr(given, name) != getattr(preset_values, name)}  # fmt: skip
    return for_algo(algo, **{**preset_fields, **user_fields})


def resolve_train(algo: str, train: TrainConfig, preset_train: TrainConfig) -> TrainConfig:
    """The train config `algo` runs (the layering rule). The off-policy baselines take H-PPO's train config (no
    representation): they read only the shared fields (num_envs, rollout_steps, updates_per_chunk, gamma, torso)."""
    algo = "hppo" if algo in OFF_POLICY_ALGORITHMS else algo
    try:
        return layered(TrainConfig, config_for, algo, train, preset_train)
    except ValueError as error:
        raise ConfigError(f"train: {error}") from None


def evaluation_policy(config) -> str:
    """What an experiment's evaluation plays: the off-policy baselines their own greedy policy, the PPO family
    the config's `eval_policy` ("greedy": argmax a_d and the mean a_c; "sample": the trained stochastic policy)."""
    return "greedy" if config.algo in OFF_POLICY_ALGORITHMS else config.eval_policy


def resolve_offpolicy(algo: str, offpolicy: OffPolicyConfig, preset_offpolicy: OffPolicyConfig) -> OffPolicyConfig:
    """The off-policy config `algo` runs, by the same rule (unchanged for the on-policy algorithms)."""
    if algo not in OFF_POLICY_ALGORITHMS:
        return offpolicy
    try:
        return layered(OffPolicyConfig, offpolicy_config_for, algo, offpolicy, preset_offpolicy)
    except ValueError as error:
        raise ConfigError(str(error)) from None


def resolve_sections(config, preset):
    """(train, offpolicy) of `config` layered over `preset` (an experiment config of the same preset), checked."""
    train = resolve_train(config.algo, config.train, preset.train)
    offpolicy = resolve_offpolicy(config.algo, config.offpolicy, preset.offpolicy)
    if config.algo in OFF_POLICY_ALGORITHMS and offpolicy.replay_size % train.num_envs:
        raise ConfigError(f"offpolicy.replay_size ({offpolicy.replay_size}) must be a multiple of train.num_envs "
                          f"({train.num_envs})")  # fmt: skip
    return train, offpolicy


def check_at_least(minimum: int, **values: int | None) -> None:
    """ConfigError naming the first of `values` below `minimum` (None passes: "the preset's" or "automatic")."""
    for name, value in values.items():
        if value is not None and value < minimum:
            raise ConfigError(f"{name} must be >= {minimum}, got {value}")


def check_name(name: str) -> str:
    if name in ("", ".", "..") or Path(name).name != name:
        raise ConfigError(f"name must be a plain directory name, got {name!r}")
    return name


def flat_config(config) -> dict:
    """{"seeds": 5, ..., "train.num_envs": 64, ...} as JSON would store it."""
    values = json.loads(json.dumps(dataclasses.asdict(config), default=str))
    for section in SECTIONS:
        values |= {f"{section}.{key}": value for key, value in values.pop(section, {}).items()}
    return values


def check_run_dir(config, run_dir: Path, resumable_fields: tuple[str, ...]) -> None:
    """Refuse to overwrite a run with checkpoints unless resuming; on resume the config must match the saved one
    except for `resumable_fields` (those that do not change what the run computes)."""
    has_checkpoints = checkpointing.has_checkpoints(run_dir / "checkpoints")
    if has_checkpoints and not config.resume:
        raise ConfigError(f"{run_dir} already holds checkpoints: pass --resume to continue it or --name for a new run")
    if has_checkpoints and (run_dir / "config.json").exists():
        saved = json.loads((run_dir / "config.json").read_text())
        for section in SECTIONS:
            saved |= {f"{section}.{key}": value for key, value in saved.pop(section, {}).items()}
        requested = flat_config(config)
        differing = [
            f"{key}: saved {saved.get(key)!r}, requested {requested.get(key)!r}"
            for key in sorted(set(saved) | set(requested))
            if key not in resumable_fields and saved.get(key) != requested.get(key)
        ]
        if differing:
            raise ConfigError(
                f"--resume: the config differs from {run_dir / 'config.json'}:\n  " + "\n  ".join(differing)
            )


def parse_with_preset(cls, presets: dict, preset_config: Callable, argv: list[str] | None, description: str):
    """--preset is read first and gives tyro the defaults that the other flags then override."""
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = argparse.ArgumentParser(add_help=False)
    parser.add_argument("--preset", choices=tuple(presets), default="default")
    known, _ = parser.parse_known_args(argv)
    return tyro.cli(cls, default=preset_config(known.preset), args=argv, description=description)


def run_cli(program: str, run: Callable, config, errors: tuple[type[BaseException], ...] = ()):
    """run(config), a ConfigError exiting 2 and any of `errors` (a non-finite loss, a failed simulator) 1, each
    with one line naming the problem."""
    try:
        return run(config)
    except ConfigError as error:
        print(f"{program}: error: {error}", file=sys.stderr)
        raise SystemExit(2) from None
    except errors as error:
        print(f"{program}: error: {error}", file=sys.stderr)
        raise SystemExit(1) from None
