"""The command `python -m experiments.references` (and the sweep's references, experiments.sweep.runner): fly every
reference that learns nothing on every scenario's test episodes.

    python -m experiments.references --domain aircombat [--episodes 64] [--scenarios easy medium]
    python -m experiments.references --domain maze

Prints one table per scenario and writes `<out_dir>/references_<domain>.json` (atomically): the config, then
{scenario: {reference: summary}}. A bad value (an unknown scenario or reference, episodes < 1) exits 2 naming it.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Literal

import tyro

from experiments.harness.config_layers import ConfigError, check_output_dir, run_cli
from experiments.harness.reporting import write_json


@dataclasses.dataclass(frozen=True)
class ReferencesConfig:
    domain: Literal["aircombat", "maze"] = "aircombat"
    scenarios: tuple[str, ...] = ()  # the scenarios (difficulties for the maze) to fly; () = every one of the domain
    references: tuple[str, ...] = ()  # the references to fly; () = every one of the domain
    # test episodes per scenario and reference (None: 64 in the air, the calibration count; 1024 in the maze,
    # where a whole batch of episodes costs about what one does)
    episodes: int | None = None
    workers: int | None = None  # air combat: spawned processes (None: one per core, 0: in-process)
    out_dir: Path = Path("runs/references")


def run(config: ReferencesConfig) -> dict:
    if config.episodes is not None and config.episodes < 1:
        raise ConfigError(f"episodes must be >= 1, got {config.episodes}")
    episodes = config.episodes or (64 if config.domain == "aircombat" else 1024)
    began = time.perf_counter()
    if config.domain == "aircombat":
        from experiments.references import aircombat as domain

        names, known_references = domain.AIRCOMBAT_SCENARIOS, domain.AIRCOMBAT_REFERENCES
    else:
        from experiments.references import maze as domain

        names, known_references = domain.MAZE_DIFFICULTIES, domain.MAZE_REFERENCES
    scenarios = config.scenarios or names
    references = config.references or known_references
    checks = (("scenario", scenarios, domain.known_scenarios()), ("reference", references, known_references))
    for kind, given, known in checks:
        unknown = [name for name in given if name not in known]
        if unknown:
            raise ConfigError(f"unknown {config.domain} {kind} {unknown[0]!r}: use some of {sorted(known)}")
    check_output_dir(config.out_dir)  # before the episodes are flown
    if config.domain == "aircombat":
        table = domain.measure_aircombat(scenarios, references, episodes, config.workers)
    else:
        table = domain.measure_maze(scenarios, references, episodes)
    print(domain.format_table(table))
    saved = {"config": dataclasses.asdict(config) | {"episodes": episodes}, "table": table}
    path = write_json(saved, config.out_dir / f"references_{config.domain}.json")
    print(f"wrote {path} in {time.perf_counter() - began:.0f} s")
    return table


def main(argv: list[str] | None = None) -> dict:
    return run_cli("experiments.references", run, lambda: tyro.cli(ReferencesConfig, args=argv, description=__doc__))
