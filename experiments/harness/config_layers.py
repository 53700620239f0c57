"""What every experiment's config shares: the algorithm names, the layering of defaults / preset / algorithm / user
values, the common checks, the run-directory guard and the preset-first CLI.

An experiment config (experiments.maze.config.ExperimentConfig, experiments.aircombat.config.AirCombatConfig) is a
frozen dataclass over experiments.harness.base_config.RunConfig, whose fields (`seeds`, `algo`, `preset`, `name`,
`resume`, `layered`, `train` (TrainConfig), `offpolicy` (OffPolicyConfig), ...) this module reads.

**Layers** (`layer`), applied in this order, each over the one before: the dataclasses' defaults; the preset's
values; the algorithm's switches in `train` / `offpolicy` (`config_for(algo)`, `offpolicy_config_for(algo)`: H-PPO
gets `warmup_updates=0` and no representation under every preset); the values the user *gave*. What was given is
taken from where it was said, never inferred from a value: the flags on the command line (`explicit_fields`), the
keyword arguments of `preset_config`, the fields a sweep file sets. So `--algo hppo --train.warmup-updates 5` runs
5 warm-up updates even where 5 is the preset's value. A config built this way has `layered=True` and `resolve`
keeps its sections as they are; a config built by hand (`ExperimentConfig(algo="hppo", train=TrainConfig(...))`,
`layered=False`) cannot say what was given, and gets the old inference: a field equal to the preset's value counts
as not set.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import types
import typing
from collections.abc import Callable
from pathlib import Path
from typing import Literal

import tyro

from experiments.harness import checkpointing
from tart_jax.baselines.config import OFF_POLICY_ALGORITHMS, OffPolicyConfig, offpolicy_config_for
from tart_jax.config import TrainConfig, config_for

Algo = Literal["tart", "tart-no-nce", "tart-no-vq", "hppo", "tart-no-rep", "paddpg", "pdqn", "mpdqn", "hyar"]
SECTIONS = ("train", "offpolicy")


class ConfigError(ValueError):
    """A bad experiment setting, found before anything is compiled (the CLI prints it and exits 2)."""


def layer(cls, presets: dict, given: dict):
    """The config of the fields in `given` (top-level fields, and `train` / `offpolicy` as dicts of fields or whole
    TrainConfig / OffPolicyConfig, every field of which counts as given), layered as the module docstring says.
    ConfigError naming the field of an unknown preset, field or bad value."""
    given = dict(given)
    preset = given.get("preset", _default(cls, "preset"))
    if preset not in presets:
        raise ConfigError(f"preset must be one of {sorted(presets)}, got {preset!r}")
    spec = presets[preset]
    top = {key: value for key, value in spec.items() if key not in SECTIONS}
    top |= {key: value for key, value in given.items() if key not in SECTIONS}
    unknown = sorted(set(top) - {f.name for f in dataclasses.fields(cls)} - {"preset"})
    if unknown:
        raise ConfigError(f"unknown {cls.__name__} field(s) {unknown}")
    for name, value in given.items():
        if name not in SECTIONS:
            check_type(cls, name, value)
    algo = top.get("algo", _default(cls, "algo"))
    on_policy_algo = "hppo" if algo in OFF_POLICY_ALGORITHMS else algo
    train = _layer_section("train", TrainConfig, config_for, on_policy_algo, spec, given)
    if algo in OFF_POLICY_ALGORITHMS:
        offpolicy = _layer_section("offpolicy", OffPolicyConfig, offpolicy_config_for, algo, spec, given)
    else:  # the on-policy algorithms never read it: the preset's values and the user's, unvalidated as before
        fields = {**spec.get("offpolicy", {}), **_section_fields(given.get("offpolicy", {}), OffPolicyConfig)}
        offpolicy = _build("offpolicy", OffPolicyConfig, fields)
    return cls(**{**top, "preset": preset, "layered": True, "train": train, "offpolicy": offpolicy})


def check_type(cls, name: str, value) -> None:
    """ConfigError naming field `name` of `cls` where `value` is not of its annotated type (a sweep file's
    "seeds = '3'", an unknown difficulty), before the value meets code that would fail on it later."""
    hint = typing.get_type_hints(cls, include_extras=True)[name]
    while typing.get_origin(hint) is typing.Annotated:
        hint = typing.get_args(hint)[0]
    options = typing.get_args(hint) if typing.get_origin(hint) in (typing.Union, types.UnionType) else (hint,)
    for option in options:
        if option is type(None) and value is None:
            return
        if typing.get_origin(option) is Literal and value in typing.get_args(option):
            return
        if option is float and isinstance(value, int | float) and not isinstance(value, bool):
            return
        if isinstance(option, type) and option is not type(None) and isinstance(value, option):
            if not (option is int and isinstance(value, bool)):
                return
    raise ConfigError(f"{name} must be {_describe(options)}, got {value!r}")


def _describe(options) -> str:
    words = []
    for option in options:
        if typing.get_origin(option) is Literal:
            words.append("one of " + ", ".join(repr(v) for v in typing.get_args(option)))
        else:
            words.append("None" if option is type(None) else getattr(option, "__name__", str(option)))
    return " or ".join(words)


def _default(cls, name: str):
    return next(f.default for f in dataclasses.fields(cls) if f.name == name)


def _section_fields(value, section_cls) -> dict:
    if isinstance(value, section_cls):
        return {f.name: getattr(value, f.name) for f in dataclasses.fields(section_cls)}
    if not isinstance(value, dict):
        raise ConfigError(f"{section_cls.__name__} section must be a table of fields, got {value!r}")
    return dict(value)


def _build(section: str, section_cls, fields: dict):
    unknown = sorted(set(fields) - {f.name for f in dataclasses.fields(section_cls)})
    if unknown:
        raise ConfigError(f"unknown {section} field(s) {unknown}")
    for name, value in fields.items():  # a grid file's `num_envs = 8.0`, `use_nce = "false"`, YAML's "1e-4"
        try:
            check_type(section_cls, name, value)
        except ConfigError as error:
            raise ConfigError(f"{section}.{error}") from None
    return section_cls(**fields)


def _layer_section(section: str, section_cls, for_algo: Callable, algo: str, spec: dict, given: dict):
    """One section: the preset's fields the algorithm does not switch, the algorithm's switches, the given fields."""
    fields = _section_fields(given.get(section, {}), section_cls)
    _build(section, section_cls, fields)  # an unknown field named before the algorithm is looked up
    try:
        switched, base = for_algo(algo), section_cls()
        names = [f.name for f in dataclasses.fields(section_cls)]
        switches = {name for name in names if getattr(switched, name) != getattr(base, name)}
        preset_fields = {key: value for key, value in spec.get(section, {}).items() if key not in switches}
        return for_algo(algo, **{**preset_fields, **fields})
    except ValueError as error:
        message = str(error)
        raise ConfigError(message if message.startswith(f"{section}.") else f"{section}: {message}") from None


def preset_config(cls, presets: dict, preset: str, **fields):
    """cls (an experiment config) of `preset` with `fields` given on top (`layer`); `train` / `offpolicy` may be a
    TrainConfig / OffPolicyConfig (all its fields given) or a dict of the given fields."""
    return layer(cls, presets, {"preset": preset, **fields})


def explicit_fields(cls, argv: list[str]) -> set[str]:
    """The dotted names of the fields the flags of `argv` set ({"algo", "train.warmup_updates"}): `--a.b-c`,
    `--a.b_c=1` and a boolean's `--a.no-b-c` all name `a.b_c`. argv is one tyro accepted for `cls`."""
    names = {f.name: f for f in dataclasses.fields(cls)}
    sections = {
        section: {f.name for f in dataclasses.fields(section_cls)}
        for section, section_cls in (("train", TrainConfig), ("offpolicy", OffPolicyConfig))
    }
    given = set()
    for token in argv:
        if not token.startswith("--") or token == "--":
            continue
        path = token[2:].split("=", 1)[0].replace("-", "_")
        section, _, leaf = path.rpartition(".")
        candidates = sections.get(section, set()) if section else set(names)
        for name in (leaf, leaf.removeprefix("no_")):
            if name in candidates:
                given.add(f"{section}.{name}" if section else name)
                break
    return given


def given_values(config, fields: set[str]) -> dict:
    """`layer`'s `given` dict of `fields` (dotted names, `explicit_fields`) read from `config`."""
    given: dict = {}
    for path in sorted(fields):
        section, _, leaf = path.rpartition(".")
        if section:
            given.setdefault(section, {})[leaf] = getattr(getattr(config, section), leaf)
        else:
            given[leaf] = getattr(config, leaf)
    return given


def inferred_layers(cls, for_algo: Callable, algo: str, given, preset_values):
    """`for_algo(algo, **fields)` with the fields of `given` that differ from `preset_values` (the user's), then
    the preset's fields the algorithm does not switch (those equal to `cls()`'s are left to the algorithm)."""
    names = [f.name for f in dataclasses.fields(cls)]
    base, algo_values = cls(), for_algo(algo)
    switches = {name for name in names if getattr(algo_values, name) != getattr(base, name)}
    preset_fields = {
        name: getattr(preset_values, name)
        for name in names
        if name not in switches and getattr(preset_values, name) != getattr(base, name)
    }
    user_fields = {name: getattr(given, name) for name in names if getattr(given, name) != getattr(preset_values, name)}
    return for_algo(algo, **{**preset_fields, **user_fields})


def resolve_train(algo: str, train: TrainConfig, preset_train: TrainConfig) -> TrainConfig:
    """The train config `algo` runs (the layering rule). The off-policy baselines take H-PPO's train config (no
    representation): they read only the shared fields (num_envs, rollout_steps, updates_per_chunk, gamma, torso)."""
    algo = "hppo" if algo in OFF_POLICY_ALGORITHMS else algo
    try:
        return inferred_layers(TrainConfig, config_for, algo, train, preset_train)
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
        return inferred_layers(OffPolicyConfig, offpolicy_config_for, algo, offpolicy, preset_offpolicy)
    except ValueError as error:
        raise ConfigError(str(error)) from None


def resolve_sections(config, preset):
    """(train, offpolicy) of `config`, checked: as they are when `layer` built them (`config.layered`), else layered
    over `preset` (an experiment config of the same preset) by the old inference (the module docstring)."""
    if config.layered:
        try:
            train = config.train.validate()
        except ValueError as error:
            raise ConfigError(f"train: {error}") from None
        try:
            offpolicy = config.offpolicy.validate() if config.algo in OFF_POLICY_ALGORITHMS else config.offpolicy
        except ValueError as error:
            raise ConfigError(str(error)) from None
    else:
        train = resolve_train(config.algo, config.train, preset.train)
        offpolicy = resolve_offpolicy(config.algo, config.offpolicy, preset.offpolicy)
    if config.algo in OFF_POLICY_ALGORITHMS and offpolicy.replay_size % train.num_envs:
        raise ConfigError(
            f"offpolicy.replay_size ({offpolicy.replay_size}) must be a multiple of train.num_envs ({train.num_envs})"
        )
    return train, offpolicy


MAX_SEEDS = 1024  # each seed is a whole training run held in memory at once; more is a typo, not a plan


def check_budget(algo: str, train: TrainConfig, offpolicy: OffPolicyConfig, total_steps: int, num_seeds: int) -> None:
    """ConfigError for settings that are valid alone but leave the run nothing to learn in its budget: a warm-up of
    the representation longer than the run (RL never trains), an off-policy learning start past the last env step,
    and a seed count no machine holds."""
    if num_seeds > MAX_SEEDS:
        raise ConfigError(f"seeds must be <= {MAX_SEEDS} (each is a training run held in memory), got {num_seeds}")
    updates = -(-total_steps // (train.num_envs * train.rollout_steps))
    if algo in OFF_POLICY_ALGORITHMS:
        if offpolicy.replay_batch > offpolicy.replay_size:  # the library samples with replacement; a run is a typo
            raise ConfigError(
                f"offpolicy.replay_batch ({offpolicy.replay_batch}) must be <= replay_size ({offpolicy.replay_size})"
            )
        # a smoke run may end where learning would start (the tests' 16-step runs); past the budget is a typo
        if offpolicy.learning_starts > total_steps:
            raise ConfigError(
                f"offpolicy.learning_starts ({offpolicy.learning_starts}) exceeds the env steps per seed "
                f"({total_steps}): the run would never learn"
            )
    elif train.use_representation and train.warmup_updates > updates:
        raise ConfigError(
            f"train.warmup_updates ({train.warmup_updates}) exceeds the run's {updates} updates: the policy would "
            "never train (the warm-up fits only the representation)"
        )


def check_at_least(minimum: int, **values: int | None) -> None:
    """ConfigError naming the first of `values` below `minimum` (None passes: "the preset's" or "automatic")."""
    for name, value in values.items():
        if value is not None and value < minimum:
            raise ConfigError(f"{name} must be >= {minimum}, got {value}")


def check_output_dir(directory) -> Path:
    """`directory`, created, or a ConfigError naming it where it is a file or cannot be written: found before a
    command computes anything (every command's --out-dir)."""
    try:
        checkpointing.check_writable(Path(directory))
    except OSError as error:
        message = str(error).replace("checkpoints cannot be saved there", "outputs cannot be written there")
        raise ConfigError(message) from None
    return Path(directory)


def check_seed(seed: int, count: int = 1) -> None:
    """ConfigError unless seeds seed .. seed + count - 1 fit a PRNG key's 32-bit seed (a larger integer overflowed in
    JAX after config.json was written)."""
    if not 0 <= seed <= 2**32 - count:
        raise ConfigError(f"seed must be in [0, 2**32 - {count}] ({count} seed(s) from it), got {seed}")


def check_name(name: str) -> str:
    if name in ("", ".", "..") or Path(name).name != name:
        raise ConfigError(f"name must be a plain directory name, got {name!r}")
    return name


def run_identity(config, resumable_fields: tuple[str, ...]) -> dict:
    """What a run computes, stored with its checkpoints (checkpointing.Checkpointer): its experiment and every
    config field but those a --resume may change."""
    fields = {key: value for key, value in flat_config(config).items() if key not in resumable_fields}
    return {"experiment": type(config).__name__, **fields}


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
    if has_checkpoints and not (run_dir / "config.json").exists():
        raise ConfigError(
            f"{run_dir} holds checkpoints but no config.json: the config they were trained with is unknown, so the "
            "run can be neither resumed nor overwritten; restore its config.json, or pick another --name"
        )
    if has_checkpoints and not config.resume:
        raise ConfigError(f"{run_dir} already holds checkpoints: pass --resume to continue it or --name for a new run")
    if has_checkpoints:
        saved = read_json(run_dir / "config.json")
        for section in SECTIONS:
            saved |= {f"{section}.{key}": value for key, value in saved.pop(section, {}).items()}
        requested = flat_config(config)
        saved = checkpointing.with_added_fields(saved, requested)
        differing = [
            f"{key}: saved {saved.get(key)!r}, requested {requested.get(key)!r}"
            for key in sorted(set(saved) | set(requested))
            if key not in resumable_fields and saved.get(key) != requested.get(key)
        ]
        if differing:
            raise ConfigError(
                f"--resume: the config differs from {run_dir / 'config.json'}:\n  " + "\n  ".join(differing)
            )


def read_json(path: Path) -> dict:
    """A JSON object from `path`, a ConfigError naming the file where it is cut or not an object."""
    try:
        value = json.loads(Path(path).read_text())
    except json.JSONDecodeError as error:
        raise ConfigError(
            f"{path} is not valid JSON ({error.msg} at line {error.lineno} column {error.colno}): "
            "a cut file? Restore it, or start a new run with --name"
        ) from None
    if not isinstance(value, dict):
        raise ConfigError(f"{path} holds {type(value).__name__}, not a JSON object")
    return value


def config_from_saved(cls, saved: dict, path: Path):
    """`cls` (an experiment config) from a run's saved config.json dict; a ConfigError naming `path` where this
    version cannot read it (a field added or removed since)."""
    fields = {name: value for name, value in saved.items() if name not in SECTIONS}
    try:
        return cls(**fields, train=TrainConfig(**saved["train"]), offpolicy=OffPolicyConfig(**saved["offpolicy"]))
    except (TypeError, KeyError) as error:
        raise ConfigError(f"{path} is not a {cls.__name__} this version reads: {error}") from None


def parse_with_preset(cls, presets: dict, preset_config: Callable, argv: list[str] | None, description: str):
    """--preset is read first and gives tyro the defaults that the other flags then override."""
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = argparse.ArgumentParser(add_help=False)
    parser.add_argument("--preset", choices=tuple(presets), default="default")
    known, _ = parser.parse_known_args(argv)
    parsed = tyro.cli(cls, default=preset_config(known.preset), args=argv, description=description)
    # the flags' values, layered again: tyro's result has the preset's algorithm switches under the user's values
    return layer(cls, presets, given_values(parsed, explicit_fields(cls, argv)) | {"preset": known.preset})


def run_cli(program: str, run: Callable, parse: Callable, errors: tuple[type[BaseException], ...] = ()):
    """run(parse()), a ConfigError (of the flags too) exiting 2 and any of `errors` (a non-finite loss, a failed
    simulator) 1, each with one line naming the problem."""
    try:
        return run(parse())
    except ConfigError as error:
        print(f"{program}: error: {error}", file=sys.stderr)
        raise SystemExit(2) from None
    except errors as error:
        print(f"{program}: error: {error}", file=sys.stderr)
        raise SystemExit(1) from None
