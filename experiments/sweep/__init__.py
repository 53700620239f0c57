"""Sweeps (`python -m experiments.sweep`): the runner and its command line (runner.py, whose docstring is the
`--help` text), the plan of cells from a suite or a grid file (plan.py), the report across cells (report.py) and
the Ray path (on_ray.py, imported only with `--ray-address`).

`SweepConfig`, `run`, `run_cell` and `main` are re-exported from the runner. The runner's `plan(config)` is not:
`experiments.sweep.plan` is the plan module (a function of that name on the package would be shadowed by it).
"""

from experiments.sweep.runner import SweepConfig, main, run, run_cell

__all__ = ["SweepConfig", "main", "run", "run_cell"]
