"""Table I in one command: a resumable sweep over (domain, scenario, algorithm) cells, then its report.

    python -m experiments.sweep --dry-run                                  # the table1 plan and its cost
    python -m experiments.sweep --suite table1 --domains maze --seeds 3    # the maze half of Table I
    python -m experiments.sweep --grid my_grid.toml                        # a grid of your own (TOML or YAML)
    python -m experiments.sweep --name table1 --report-only                # rebuild the report of the runs so far

Suites: `table1` (the paper's seven columns and our tart-no-rep control, on the three maze difficulties and the
three air-combat scenarios), `ablations` (TART, its three ablations and H-PPO) and `smoke` (2 x 2 tiny maze cells
of one seed: a machine or a cluster checked end to end in minutes). `--grid FILE` replaces the suite
by a grid file (experiments/sweep/plan.py's docstring gives its keys and the order of the config layers); every
cell of it is built and checked before the first one runs, and a bad field is named with its cell.

**Resumable, safe**: each cell is an ordinary run directory, `<out_dir>/<sweep>/<domain>-<scenario>-<algo>/`, run
by its experiment (`experiments.maze` / `experiments.aircombat`) with `--resume`. On a rerun a finished cell
(summary.json over the whole budget) is skipped, an interrupted one continues from its newest checkpoint that
restores, and a cell that failed is tried again; a cell that fails writes `failure.json` (error and traceback) and
the sweep goes on with the next.

**Where**: without `--ray-address` the cells run one after another in this process, each spreading its seeds over
the local devices as its experiment does. With `--ray-address ADDR` every cell is a Ray task on that cluster
(experiments/sweep/on_ray.py: resources per cell from the preset or `--cell-cpus` / `--cell-gpus`, out_dir on shared
storage), the same run directories and the same numbers as the local path. `sweep.json` records every cell's
state after each cell, and `report.md` / `report.json` (experiments/sweep/report.py) are written from whatever
cells have finished.
"""

from __future__ import annotations

import dataclasses
import importlib
import statistics
import sys
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Literal

import tyro

from experiments.harness import chunk_loop, config_layers, reporting
from experiments.harness.config_layers import ConfigError
from experiments.sweep import plan as sweep_plan
from experiments.sweep import report as sweep_report
from experiments.sweep.plan import Cell, Plan


@dataclasses.dataclass(frozen=True)
class SweepConfig:
    """One sweep: a grid of cells, the fields set for all of them, and where it runs."""

    suite: Literal["table1", "ablations", "smoke"] = "table1"  # the built-in grid (ignored when --grid is given)
    grid: str | None = None  # a grid file (.toml, .yaml, .yml; experiments/sweep/plan.py) instead of the suite
    name: str | None = None  # the sweep directory under out_dir (None: the grid's `name`, its file's stem, the suite)
    out_dir: str = "runs"  # parent of the sweep directory
    preset: Literal["default", "paper", "tiny"] | None = None  # every cell's preset (None: the grid's, else default)
    seeds: int | None = None  # every cell's seeds (None: the grid's, else the experiment's 5)
    total_steps: int | None = None  # every cell's env steps per seed (None: the grid's, else the preset's)
    domains: tuple[str, ...] = ()  # run only these domains of the grid (maze, aircombat; empty: all)
    scenarios: tuple[str, ...] = ()  # only these scenarios / difficulties (empty: all)
    algos: tuple[str, ...] = ()  # only these algorithms (empty: all)
    dry_run: bool = False  # print the plan with each cell's state and estimated cost, run nothing
    # run each cell as a task on this Ray cluster ("auto", "ray://head:10001", "local": a fresh local instance);
    # None: one after another in this process. out_dir must be shared storage (experiments/sweep/on_ray.py)
    ray_address: str | None = None
    cell_cpus: float | None = None  # CPUs per cell's Ray task (None: its preset's, sweep_ray.CELL_RESOURCES)
    cell_gpus: float | None = None  # GPUs per cell's Ray task (None: its preset's; the paper preset takes 1)
    report_only: bool = False  # run nothing, write the report of the cells finished so far
    # fly the references that learn nothing (experiments.references) on the sweep's scenarios into the sweep
    # directory, shown beside Table I; a file already there is kept. auto: on, except for the smoke suite and the
    # tiny preset (their scenarios' references cost more than their cells)
    references: Literal["auto", "on", "off"] = "auto"


def plan(sweep: SweepConfig) -> Plan:
    """The sweep's cells, all built and checked (ConfigError naming the grid, the cell and the field)."""
    config_layers.check_at_least(1, seeds=sweep.seeds, total_steps=sweep.total_steps)
    if sweep.grid is not None:
        grid, where = sweep_plan.load_grid(Path(sweep.grid)), str(sweep.grid)
        default_name = grid.get("name") or Path(sweep.grid).stem
    else:
        grid, where, default_name = sweep_plan.SUITES[sweep.suite], f"suite {sweep.suite}", sweep.suite
    flags = {key: getattr(sweep, key) for key in ("preset", "seeds", "total_steps") if getattr(sweep, key) is not None}
    only = {"domain": sweep.domains, "scenario": sweep.scenarios, "algo": sweep.algos}
    return sweep_plan.make_plan(grid, where, sweep.name or default_name, sweep.out_dir, flags, only)


def run_cell(cell: Cell) -> dict:
    """Train, validate and test one cell in this process with its experiment's run(config); its summary."""
    return importlib.import_module(sweep_plan.DOMAINS[cell.domain].experiment).run(cell.config)


def run(sweep: SweepConfig, run_cell: Callable[[Cell], dict] = run_cell) -> dict:
    """Plan, run every cell not finished (a failure recorded, the others go on), write sweep.json and the report;
    returns {"cells": {id: state}, "report": report.json's content}. `run_cell` runs one cell on the local path."""
    the_plan = plan(sweep)
    print(sweep_plan.format_plan(the_plan))
    if sweep.dry_run:
        return {"cells": {cell.id: sweep_plan.cell_state(cell)[0] for cell in the_plan.cells}, "report": None}
    config_layers.check_output_dir(the_plan.directory)
    if sweep.ray_address is not None:
        try:
            import ray  # noqa: F401 (only checked here: the local path never imports it)
        except ImportError:
            raise ConfigError(
                "--ray-address needs Ray, which is not installed: pip install ray (the project's [ray] extra)"
            ) from None
    todo = []
    for number, cell in enumerate(the_plan.cells, 1):
        state, detail = sweep_plan.cell_state(cell)
        if state == "finished":
            print(f"[{number}/{len(the_plan.cells)}] {cell.id}: finished ({detail}), skipped")
        elif not sweep.report_only:
            todo.append(cell)

    def done(cell: Cell, error: BaseException | None, began: float) -> None:
        record(cell, error, time.perf_counter() - began)
        write_state(the_plan)

    if sweep.ray_address is not None and todo:
        from experiments.sweep import on_ray as sweep_ray  # Ray is imported only on this path

        began = time.perf_counter()
        print(f"{len(todo)} cells as Ray tasks on {sweep.ray_address}")
        sweep_ray.run_cells(
            todo, sweep.ray_address, lambda cell, error: done(cell, error, began), sweep.cell_cpus, sweep.cell_gpus
        )
    local = todo if sweep.ray_address is None else []
    sweep_began, cell_seconds = time.perf_counter(), []
    for number, cell in enumerate(local):
        timing = ""
        if cell_seconds:  # elapsed, and an ETA from the cells this sweep ran so far (each compiles its own)
            left = statistics.median(cell_seconds) * (len(local) - number)
            elapsed = chunk_loop.format_seconds(time.perf_counter() - sweep_began)
            timing = f"  ({elapsed} elapsed, ETA {chunk_loop.format_seconds(left)})"
        print(
            f"[{the_plan.cells.index(cell) + 1}/{len(the_plan.cells)}] {cell.id}: "
            + " ".join(sweep_plan.cell_state(cell)).rstrip()
            + timing
        )
        began = time.perf_counter()
        done(cell, attempt(cell, run_cell), began)
        cell_seconds.append(time.perf_counter() - began)
    states = write_state(the_plan)
    if wants_references(sweep):
        write_references(the_plan)
    report = sweep_report.write_report(the_plan)
    failed = [cell for cell, state in states.items() if state == "failed"]
    print(f"wrote {the_plan.directory}/report.md" + (f"; failed cells: {', '.join(failed)}" if failed else ""))
    return {"cells": states, "report": report}


def wants_references(sweep: SweepConfig) -> bool:
    if sweep.references != "auto":
        return sweep.references == "on"
    return not (sweep.grid is None and sweep.suite == "smoke") and sweep.preset != "tiny"


def write_references(the_plan: Plan) -> None:
    """`references_<domain>.json` in the sweep directory for every domain of the plan that has none yet: the
    references command on the sweep's scenarios, at its default episode counts."""
    from experiments.references import command as references

    for domain in dict.fromkeys(cell.domain for cell in the_plan.cells):
        if (the_plan.directory / f"references_{domain}.json").exists():
            continue
        scenarios = tuple(dict.fromkeys(cell.scenario for cell in the_plan.cells if cell.domain == domain))
        print(f"references that learn nothing, {domain}: {', '.join(scenarios)}")
        references.run(references.ReferencesConfig(domain=domain, scenarios=scenarios, out_dir=the_plan.directory))


def attempt(cell: Cell, run_cell: Callable[[Cell], dict]) -> Exception | None:
    """run_cell(cell), its Exception returned (a KeyboardInterrupt stops the sweep: the cell resumes on the next
    run)."""
    try:
        run_cell(cell)
    except Exception as error:
        error.traceback_text = traceback.format_exc()
        return error
    return None


def record(cell: Cell, error: BaseException | None, seconds: float) -> None:
    """A failed cell's failure.json (error, traceback), or its removal once the cell finished."""
    failure = cell.run_dir / "failure.json"
    if error is None:
        failure.unlink(missing_ok=True)
        return
    cell.run_dir.mkdir(parents=True, exist_ok=True)
    message = f"{type(error).__name__}: {error}".strip()
    trace = getattr(error, "traceback_text", None) or "".join(traceback.format_exception(error))
    reporting.write_json(
        {
            "cell": cell.id,
            "error": message.splitlines()[0][:300],
            "message": message,
            "traceback": trace[-8000:],
            "seconds": seconds,
            "time": time.time(),
        },
        failure,
    )
    print(f"{cell.id}: failed ({message.splitlines()[0][:200]}); see {failure}; going on")


def write_state(the_plan: Plan) -> dict[str, str]:
    """sweep.json: every cell's state and detail, atomically; returns {cell id: state}."""
    cells = {cell.id: sweep_plan.cell_state(cell) for cell in the_plan.cells}
    reporting.write_json(
        {
            "name": the_plan.name,
            "cells": {key: {"state": state, "detail": detail} for key, (state, detail) in cells.items()},
        },
        the_plan.directory / "sweep.json",
    )
    return {key: state for key, (state, _) in cells.items()}


def main(argv: list[str] | None = None) -> dict:
    """The command line; a bad grid or field exits 2 naming it, before any cell runs; a sweep with a failed cell
    exits 1 after the others ran and the report was written."""
    sweep = tyro.cli(SweepConfig, args=argv, description=__doc__)
    result = config_layers.run_cli("experiments.sweep", run, lambda: sweep, (ConfigError,))
    failed = [cell for cell, state in result["cells"].items() if state == "failed"]
    if failed:
        print(f"experiments.sweep: {len(failed)} cell(s) failed: {', '.join(failed)}", file=sys.stderr)
        raise SystemExit(1)
    return result


if __name__ == "__main__":
    main()
