"""A sweep's cells as Ray tasks on a Ray cluster (`python -m experiments.sweep --ray-address ADDR`).

Each cell is one task that runs its experiment's `run(config)` on whichever node has the cell's resources free
(`num_cpus` / `num_gpus`, from the preset, `cell_resources`), so the sweep takes the wall time of its slowest cells
rather than their sum. **Storage**: the task writes the cell's run directory itself, at the same path as the local
run would, so `out_dir` must be on storage every node and the driver share (NFS, a mounted bucket; on one machine
any directory is). The driver checks after each task that the cell's summary.json is visible to it, and records
the cell as failed, naming the problem, where it is not. Nothing is copied back.

Ray itself is imported here only (`pip install ray`): a sweep without `--ray-address` never loads it.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable

from experiments.sweep import plan as sweep_plan
from experiments.sweep.plan import Cell

# per cell, by preset: the maze's CPU presets spread seeds over the host devices of the cores they get; the
# paper preset wants an accelerator (and a few cores for the host loop and the air-combat pool)
CELL_RESOURCES = {
    "tiny": {"num_cpus": 1, "num_gpus": 0},
    "default": {"num_cpus": 2, "num_gpus": 0},
    "paper": {"num_cpus": 4, "num_gpus": 1},
}


def cell_resources(cell: Cell, num_cpus: float | None = None, num_gpus: float | None = None) -> dict:
    """The Ray resources of one cell's task: its preset's, or the sweep's --cell-cpus / --cell-gpus."""
    resources = dict(CELL_RESOURCES[cell.config.preset])
    if num_cpus is not None:
        resources["num_cpus"] = num_cpus
    if num_gpus is not None:
        resources["num_gpus"] = num_gpus
    return resources


def run_cell_task(domain: str, config) -> dict:
    """The body of a cell's task, on a cluster node: the experiment's run(config), its summary."""
    return importlib.import_module(sweep_plan.DOMAINS[domain].experiment).run(config)


def connect(address: str) -> None:
    """Join the cluster at `address` ("auto", "ray://head:10001", "local": a fresh instance on this machine),
    unless this process already joined one (a test's ray.init)."""
    import ray

    if not ray.is_initialized():
        ray.init(address=None if address == "local" else address, log_to_driver=True)


def run_cells(
    cells: list[Cell],
    address: str,
    on_done: Callable[[Cell, BaseException | None], None],
    num_cpus: float | None = None,
    num_gpus: float | None = None,
) -> None:
    """Submit every cell as a task and call on_done(cell, error or None) as each ends, in the order they end.
    A task is retried once if its worker dies (it resumes from the cell's checkpoint); an exception of the
    experiment is not retried. Ctrl-C cancels the tasks still running."""
    import ray

    connect(address)
    task = ray.remote(run_cell_task)
    pending = {}
    for cell in cells:
        options = cell_resources(cell, num_cpus, num_gpus) | {"max_retries": 1, "retry_exceptions": False}
        pending[task.options(**options, name=cell.id).remote(cell.domain, cell.config)] = cell
    try:
        while pending:
            (ref,), _ = ray.wait(list(pending), num_returns=1)
            cell = pending.pop(ref)
            try:
                ray.get(ref)
                error = None
                if not (cell.run_dir / "summary.json").exists():
                    error = FileNotFoundError(
                        f"the task finished but {cell.run_dir / 'summary.json'} is not visible here: out_dir must be "
                        "on storage that every node of the cluster and the driver share"
                    )
            except ray.exceptions.RayTaskError as task_error:  # the experiment raised: its own exception
                error = task_error.cause if isinstance(task_error.cause, BaseException) else task_error
            except ray.exceptions.RayError as ray_error:  # a worker or node died twice, an actor was lost, ...
                error = ray_error
            on_done(cell, error)
    except BaseException:
        for ref in pending:
            ray.cancel(ref, force=True)
        raise
