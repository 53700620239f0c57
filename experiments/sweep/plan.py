"""The plan of a sweep: its cells (domain, scenario, algorithm), each an ordinary run directory with a checked
experiment config, all built before anything runs, and the state each cell is in.

A grid (a built-in suite, or a TOML / YAML file with the same keys) is

    name = "my-grid"                     # optional: the sweep directory's name (else the file's stem)
    preset = "default"                   # optional, for every cell: the experiments' presets
    seeds = 3                            # optional, for every cell
    total_steps = 409600                 # optional, for every cell (env steps per seed)
    [set]                                # optional: any experiment config field, for every cell
    eval_episodes = 64
    train = { learning_rate = 1e-4 }
    [[cells]]                            # one or more; lists expand to every combination
    domain = "maze"                      # "maze" (experiments.maze) or "aircombat" (experiments.aircombat)
    scenario = ["easy", "medium"]        # the maze's difficulty / the air combat's scenario
    algo = ["tart", "hppo"]
    set = { train = { num_envs = 32 } }  # optional: fields of these cells only

**Layers of a cell's config** (config_layers.layer, "given" meaning set by the sweep): the experiment's defaults,
the preset's values, the algorithm's switches, the grid's `seeds` / `total_steps` and `set`, the cell's `set`, then
the sweep's command-line flags (`--seeds`, `--total-steps`, `--preset`). Every cell runs in
`<out_dir>/<sweep>/<domain>-<scenario>-<algo>/` with `resume` on, so an interrupted cell continues its checkpoint.
"""

from __future__ import annotations

import itertools
import json
import tomllib
from pathlib import Path
from typing import NamedTuple

from experiments.aircombat import config as aircombat_config
from experiments.harness import config_layers, outputs
from experiments.harness.config_layers import ConfigError
from experiments.maze import config as maze_config

# paper Table I's columns (TART, PADDPG, P-DQN, H-PPO, HyAR, TART w/o L_NCE, TART w/o L_VQ) and our control
# tart-no-rep (H-PPO whose pi_c reads a_d: what TART's code adds over plain a_d conditioning)
TABLE1_ALGOS = ("tart", "paddpg", "pdqn", "hppo", "hyar", "tart-no-nce", "tart-no-vq", "tart-no-rep")
ABLATION_ALGOS = ("tart", "tart-no-nce", "tart-no-vq", "tart-no-rep", "hppo")
SCENARIOS = ("easy", "medium", "hard")
DOMAIN_NAMES = ("maze", "aircombat")
SUITES: dict[str, dict] = {
    suite: {"cells": [{"domain": domain, "scenario": list(SCENARIOS), "algo": list(algos)} for domain in DOMAIN_NAMES]}
    for suite, algos in (("table1", TABLE1_ALGOS), ("ablations", ABLATION_ALGOS))
}
# a few minutes on a laptop: checks a machine or a cluster end to end (the tests' and the Ray overhead benchmark's)
SUITES["smoke"] = {
    "preset": "tiny",
    "seeds": 1,
    "set": {"eval_episodes": 4},
    "cells": [{"domain": "maze", "scenario": ["easy", "medium"], "algo": ["hppo", "tart-no-rep"]}],
}
GRID_KEYS = {"name", "preset", "seeds", "total_steps", "set", "cells"}
CELL_KEYS = {"domain", "scenario", "algo", "set"}


class Domain(NamedTuple):
    config_module: object  # maze_config / aircombat_config: preset_config, resolve, check_run_dir, PRESETS
    scenario_field: str  # the config field the cell's scenario sets
    experiment: str  # the module whose run(config) trains a cell


DOMAINS = {
    "maze": Domain(maze_config, "difficulty", "experiments.maze"),
    "aircombat": Domain(aircombat_config, "scenario", "experiments.aircombat"),
}
# rough env-steps/s of one cell on the 2-core development machine, all its seeds together (docs/experiments.md: maze's
# default preset ran 6,400 on Easy; the air combat 1,810 over 3 seeds), scaled for the off-policy baselines by
# their measured env-steps/s against H-PPO's (benchmarks/README.md, figure 5): for --dry-run's estimate only
RATES = {"maze": 4000.0, "aircombat": 1800.0}
ALGO_SPEED = {"paddpg": 1.08, "pdqn": 0.53, "mpdqn": 0.44, "hyar": 0.23}


class Cell(NamedTuple):
    domain: str
    scenario: str
    algo: str
    config: object  # the resolved experiment config (resume on, out_dir the sweep directory)

    @property
    def id(self) -> str:
        return f"{self.domain}-{self.scenario}-{self.algo}"

    @property
    def run_dir(self) -> Path:
        return Path(self.config.out_dir) / self.config.name


class Plan(NamedTuple):
    name: str
    directory: Path  # <out_dir>/<name>/
    cells: list[Cell]


def load_grid(path: Path) -> dict:
    """The grid in a .toml, .yaml or .yml file; a ConfigError naming the file where it does not parse."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as error:
        raise ConfigError(f"grid file {path}: {error.strerror}") from None
    try:
        if path.suffix == ".toml":
            grid = tomllib.loads(text)
        elif path.suffix in (".yaml", ".yml"):
            import yaml  # only for YAML grids

            grid = yaml.safe_load(text)
        else:
            raise ConfigError(f"grid file {path}: the name must end in .toml, .yaml or .yml")
    except (tomllib.TOMLDecodeError, ValueError) as error:  # yaml.YAMLError is no ValueError: caught below
        raise ConfigError(f"grid file {path} does not parse: {error}") from None
    except Exception as error:
        if type(error).__module__.startswith("yaml"):
            raise ConfigError(f"grid file {path} does not parse: {error}") from None
        raise
    if not isinstance(grid, dict):
        raise ConfigError(f"grid file {path} must hold a table of keys, not {type(grid).__name__}")
    return grid


def merge(base: dict, top: dict) -> dict:
    """`top` over `base`, the `train` / `offpolicy` tables merged field by field."""
    merged = dict(base)
    for key, value in top.items():
        if key in config_layers.SECTIONS and isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = {**merged[key], **value}
        else:
            merged[key] = value
    return merged


def _as_list(value, what: str) -> list:
    values = value if isinstance(value, list) else [value]
    if not values or not all(isinstance(v, str) for v in values):
        raise ConfigError(f"{what} must be a name or a list of names, got {value!r}")
    return values


RESERVED = ("name", "out_dir", "resume", "restart")  # the sweep sets these per cell: a grid may not


def _set_table(value, what: str) -> dict:
    """A grid's `set` table (None: empty); a ConfigError naming it where it is not a table or sets a field the
    sweep owns (each cell's name, directory and resume)."""
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise ConfigError(f"{what} must be a table of fields, got {value!r}")
    reserved = sorted(set(value) & set(RESERVED))
    if reserved:
        raise ConfigError(f"{what}: {reserved} are set by the sweep for every cell and cannot be set in a grid")
    return value


def expand(grid: dict, where: str, flags: dict, only: dict[str, tuple[str, ...]]) -> list[tuple[str, str, str, dict]]:
    """(domain, scenario, algo, given fields) of every cell of `grid`, filtered by `only` (domain / scenario /
    algo -> allowed names, empty: all), with the layers of the module docstring; ConfigError naming the key, or a
    name of `only` that matches no cell of the grid (a typo would silently drop cells)."""
    unknown = sorted(set(grid) - GRID_KEYS)
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {unknown}; a grid has {sorted(GRID_KEYS)}")
    if not isinstance(grid.get("cells"), list) or not grid["cells"]:
        raise ConfigError(f"{where}: `cells` must be a non-empty list of tables")
    shared = {key: grid[key] for key in ("preset", "seeds", "total_steps") if key in grid}
    shared = merge(shared, _set_table(grid.get("set"), f"{where}: set"))
    cells, seen = [], set()
    in_grid = {key: set() for key in only}  # every name of the grid, filtered or not: a filter's typo is named
    for number, spec in enumerate(grid["cells"]):
        here = f"{where}: cells[{number}]"
        if not isinstance(spec, dict):
            raise ConfigError(f"{here} must be a table, got {spec!r}")
        unknown = sorted(set(spec) - CELL_KEYS)
        missing = sorted({"domain", "scenario", "algo"} - set(spec))
        if unknown or missing:
            raise ConfigError(f"{here}: " + (f"unknown key(s) {unknown}" if unknown else f"missing {missing}"))
        for domain, scenario, algo in itertools.product(
            *(_as_list(spec[k], f"{here}.{k}") for k in ("domain", "scenario", "algo"))
        ):
            if domain not in DOMAINS:
                raise ConfigError(f"{here}.domain must be one of {sorted(DOMAINS)}, got {domain!r}")
            for key, name in zip(only, (domain, scenario, algo), strict=True):
                in_grid[key].add(name)
            names = zip((domain, scenario, algo), only.values(), strict=True)
            if any(allowed and name not in allowed for name, allowed in names):
                continue
            if (domain, scenario, algo) in seen:
                raise ConfigError(f"{here}: cell {domain}-{scenario}-{algo} appears twice in the grid")
            seen.add((domain, scenario, algo))
            given = merge(merge(shared, _set_table(spec.get("set"), f"{here}.set")), flags)
            given |= {DOMAINS[domain].scenario_field: scenario, "algo": algo}
            cells.append((domain, scenario, algo, given))
    for key, allowed in only.items():
        unknown = [name for name in allowed if name not in in_grid[key]]
        if unknown:
            raise ConfigError(f"--{key}s: {unknown} match no cell of the grid (it has {sorted(in_grid[key])})")
    return cells


def build_cell(domain: str, scenario: str, algo: str, given: dict, directory: Path, where: str) -> Cell:
    """The cell's resolved config (every field checked now), its run directory guarded as a resume would be."""
    module = DOMAINS[domain].config_module
    fields = given | {"out_dir": str(directory), "name": f"{domain}-{scenario}-{algo}", "resume": True}
    try:
        config = module.resolve(module.preset_config(fields.pop("preset", "default"), **fields))
        module.check_run_dir(config, Path(config.out_dir) / config.name)
    except (ConfigError, TypeError) as error:
        raise ConfigError(f"{where}: cell {domain}-{scenario}-{algo}: {error}") from None
    return Cell(domain, scenario, algo, config)


def make_plan(grid: dict, where: str, name: str, out_dir: str, flags: dict, only: dict[str, tuple[str, ...]]) -> Plan:
    """Every cell of `grid` built and checked (ConfigError naming the grid, the cell and the field)."""
    config_layers.check_name(name)
    directory = Path(out_dir) / name
    cells = [build_cell(*cell, directory, where) for cell in expand(grid, where, flags, only)]
    if not cells:
        raise ConfigError(f"{where}: no cell is left after the --domains / --scenarios / --algos filters")
    return Plan(name, directory, cells)


def cell_state(cell: Cell) -> tuple[str, str]:
    """("finished" | "resume" | "failed" | "pending", a few words): finished when summary.json reports the whole
    budget; resume when checkpoints are there; failed when the last attempt left failure.json."""
    run_dir = cell.run_dir
    _, num_chunks = outputs.chunking(cell.config)
    summary = read_json_or_none(run_dir / "summary.json")
    if summary is not None and summary.get("chunks", -1) >= num_chunks:
        return "finished", f"{summary['chunks']} chunks, test success {summary['test']['success']['mean']:.3f}"
    failure = read_json_or_none(run_dir / "failure.json")
    steps = sorted(int(p.name) for p in (run_dir / "checkpoints").glob("*") if p.is_dir() and p.name.isdigit())
    resume = f"from checkpoint {steps[-1]} of {num_chunks} chunks" if steps else ""
    if failure is not None:
        return "failed", f"{failure['error']}; retried {resume or 'from the start'}"
    return ("resume", resume) if steps else ("pending", f"{num_chunks} chunks")


def read_json_or_none(path: Path):
    """The JSON in `path`, or None where it is missing or cut (a cell killed while its summary was written is
    simply not finished)."""
    try:
        return json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError):
        return None


def estimate(cell: Cell) -> tuple[int, float]:
    """(env steps of all seeds, rough hours on the 2-core machine) of a whole cell (RATES)."""
    chunk_steps, num_chunks = outputs.chunking(cell.config)
    steps = chunk_steps * num_chunks * cell.config.seeds
    rate = RATES[cell.domain] * ALGO_SPEED.get(cell.algo, 1.0)
    return steps, steps / rate / 3600


def format_plan(plan: Plan) -> str:
    """The --dry-run table: each cell, its state, seeds, budget and estimated cost, with the totals."""
    header = f"{'cell':<28} {'state':<9} {'seeds':>5} {'steps/seed':>11} {'env steps':>12} {'~hours':>7}  detail"
    lines = [f"sweep {plan.name}: {len(plan.cells)} cells in {plan.directory}/", header]
    total_steps = total_hours = 0.0
    for cell in plan.cells:
        state, detail = cell_state(cell)
        steps, hours = estimate(cell)
        todo = state != "finished"
        total_steps, total_hours = total_steps + steps * todo, total_hours + hours * todo
        lines.append(
            f"{cell.id:<28} {state:<9} {cell.config.seeds:>5} {steps // cell.config.seeds:>11,} "
            f"{steps:>12,} {hours:>7.2f}  {detail}"
        )
    lines.append(
        f"left to run: {total_steps:,.0f} env steps, ~{total_hours:.1f} h at the 2-core machine's rates "
        "(experiments.sweep.plan.RATES; a GPU or more cores run faster)"
    )
    return "\n".join(lines)
