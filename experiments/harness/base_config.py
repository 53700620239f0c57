"""`RunConfig`: the fields every experiment config shares (experiments.maze.config.ExperimentConfig,
experiments.aircombat.config.AirCombatConfig inherit it), with their meaning; config_layers relies on them.

A field whose default or meaning differs between the experiments is redeclared by the subclass (`name`'s default
directory name, `eval_episodes`, `eval_policy`'s reasons); a redeclared field keeps its place here, and the fields
only a subclass has follow these (dataclass inheritance: the base's fields come first). The flags stay the field
names (`--seeds`, `--train.learning-rate`), so config.json and the command line do not depend on where a field is
declared, only the order in which `--help` and config.json list them.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import tyro

from experiments.harness.config_layers import Algo
from tart_jax.baselines.config import OffPolicyConfig
from tart_jax.config import TrainConfig


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """One experiment: several seeds of one algorithm (the subclass adds where it runs)."""

    seeds: int = 5  # independent training runs; seed i uses PRNGKey(seed + i)
    algo: Algo = "tart"  # algorithm of Table I (sets train switches; the last four are off-policy baselines)
    total_steps: int | None = None  # env steps per seed (None: the preset's), rounded up to whole chunks
    preset: Literal["default", "paper", "tiny"] = "default"  # the defaults this config started from
    name: str | None = None  # run directory name under out_dir (None: the experiment's, from scenario and algo)
    out_dir: str = "runs"  # parent directory of run directories
    resume: bool = False  # continue the run directory's latest checkpoint (a new run if it has none)
    # with --resume: start over from chunk 0 when no checkpoint restores (else that stops the run, naming them)
    restart: bool = False
    eval_every: int = 5  # chunks between validation evaluations (each one also saves a checkpoint)
    eval_episodes: int = 128  # episodes per seed of every validation
    # the PPO family's evaluation policy: the trained stochastic one, or argmax a_d and the mean a_c; the off-policy
    # baselines always play their own greedy policy
    eval_policy: Literal["sample", "greedy"] = "sample"
    seed: int = 0  # base seed
    # whether train / offpolicy already hold the layered values (config_layers.layer: preset_config, the CLI, a
    # sweep); False for a config built by hand, whose sections resolve() layers by inference. Not a flag
    layered: tyro.conf.Suppress[bool] = False
    # trainer hyperparameters (config_layers' layering rule applies: `--algo` sets the switches not given)
    train: TrainConfig = TrainConfig()
    # the off-policy baselines' hyperparameters (paddpg, pdqn, mpdqn, hyar; the same layering rule applies)
    offpolicy: OffPolicyConfig = OffPolicyConfig()
