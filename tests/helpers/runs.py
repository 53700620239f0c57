"""Session fixtures: one tiny run of each kind, trained once per test session and handed to every test that only
reads it (its outputs, checkpoints, summary, replays, report), in whichever module the test lives. Registered by
tests/conftest.py. A test that changes a run (resumes it, branches it) writes into a directory of its own.

- `maze_tart_run`: `python -m experiments.maze --preset tiny --seeds 2` in a subprocess on 2 forced CPU devices;
- `maze_offpolicy_runs`: the same command for each off-policy `--algo` (one seed, one device each, side by side);
- `aircombat_tiny_run`: `experiments.aircombat.main` at its tiny preset, in-process, recording the scenario of
  every pool it built;
- `sweep_smoke`: the smoke sweep run locally three times (a failing cell, an interrupted one, the rerun, the
  rerun with everything finished).
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from paths import REPOSITORY

import experiments

MAZE_TINY = ["--preset", "tiny", "--seeds", "2"]  # 2 chunks of 2 updates of 8 envs x 8 steps, val every chunk
AIRCOMBAT_TINY = ["--preset", "tiny", "--seeds", "2"]  # 3 chunks of 1 update of 2 envs x 8 steps, val every chunk


class ExperimentRun:
    """`python -m experiments.maze` (or another experiment `module`) started in a subprocess on `devices` forced CPU
    devices; `finish()` waits for it. The subprocess inherits the session's compilation cache (conftest.py)."""

    def __init__(self, args: list[str], run_dir: Path, devices: int = 2, module: str = "experiments.maze"):
        environment = os.environ | {
            "XLA_FLAGS": experiments.default_xla_flags({"TART_CPU_DEVICES": str(devices)}),
            "JAX_PLATFORMS": "cpu",
        }
        command = [sys.executable, "-m", module, *args, "--out-dir", str(run_dir.parent)]
        self.run_dir = run_dir
        self.process = subprocess.Popen(
            [*command, "--name", run_dir.name], cwd=REPOSITORY, env=environment, stdout=subprocess.PIPE,
            stderr=subprocess.PIPE, text=True,
        )  # fmt: skip

    def finish(self, timeout: float = 300) -> ExperimentRun:
        try:
            self.stdout, self.stderr = self.process.communicate(timeout=timeout)
        finally:
            self.stop()
        assert self.process.returncode == 0, self.stderr[-4000:]
        return self

    def stop(self) -> None:
        """Kill the run if it is still going (a failed or timed-out test leaves no process behind)."""
        if self.process.poll() is None:
            self.process.kill()
            self.process.wait()


def side_by_side(runs: dict, at_once: int = 3, timeout: float = 540) -> dict:
    """{key: finished ExperimentRun} of {key: (args, run_dir, devices, module)}, at most `at_once` at a time. For
    runs on one device that compile distinct programs and step a host simulator in-process (about one core each):
    together they keep both cores busy (the eight tiny air-combat runs: 106 s side by side, ~130 s one after
    another). Runs of the same programs go one after another instead, so that the later ones find them in the
    session's cache; and a 2-device maze run already keeps both cores busy (three side by side gained nothing)."""
    waiting, running, finished = list(runs.items()), {}, {}
    try:
        while waiting or running:
            while waiting and len(running) < at_once:
                key, (args, run_dir, devices, module) = waiting.pop(0)
                running[key] = ExperimentRun(args, run_dir, devices, module)
            key = next(iter(running))  # the oldest: runs of one kind take about as long
            finished[key] = running.pop(key).finish(timeout)
        return finished
    finally:
        for run in running.values():
            run.stop()


@pytest.fixture(scope="session")
def maze_tart_run(tmp_path_factory) -> ExperimentRun:
    """The finished tiny TART run (2 seeds on 2 devices): run_dir, stdout, stderr."""
    return ExperimentRun(MAZE_TINY, tmp_path_factory.mktemp("maze-tart") / "reference").finish()


@pytest.fixture(scope="session")
def maze_offpolicy_runs(tmp_path_factory) -> dict[str, Path]:
    """{algo: run directory} of the tiny preset for every off-policy algorithm, the four runs side by side."""
    from tart_jax.baselines import OFF_POLICY_ALGORITHMS

    out_dir = tmp_path_factory.mktemp("maze-offpolicy")
    runs = {algo: ExperimentRun([*MAZE_TINY[:2], "--seeds", "1", "--algo", algo], out_dir / algo, devices=1)
            for algo in OFF_POLICY_ALGORITHMS}  # fmt: skip
    try:
        return {algo: run.finish(timeout=540).run_dir for algo, run in runs.items()}
    finally:
        for run in runs.values():
            run.stop()


@pytest.fixture(scope="session")
def aircombat_tiny_run(tmp_path_factory):
    """(out_dir, summary, {"training": [...], "evaluation": [...]} scenarios of every pool built) of an
    uninterrupted tiny air-combat run named "reference"."""
    pytest.importorskip("jsbsim")
    from experiments import aircombat as experiment

    out_dir = tmp_path_factory.mktemp("aircombat")
    built = {"training": [], "evaluation": []}
    with pytest.MonkeyPatch.context() as patch:
        for kind, name in (("training", "make_host_env"), ("evaluation", "make_evaluation_env")):
            original = getattr(experiment, name)

            def recording(scenario, *args, _original=original, _kind=kind, **kw):
                built[_kind].append(scenario)
                return _original(scenario, *args, **kw)

            patch.setattr(experiment, name, recording)
        summary = experiment.main([*AIRCOMBAT_TINY, "--out-dir", str(out_dir), "--name", "reference"])
    return out_dir, summary, built


@pytest.fixture(scope="session")
def sweep_smoke(tmp_path_factory):
    """The smoke suite (2 x 2 tiny maze cells) run locally three times: with one cell failing and the third
    interrupted right after its first checkpoint, again without faults, and once more with everything finished;
    what ran and what it printed."""
    from experiments import sweep, sweep_plan
    from experiments.progress import Progress

    tmp_path = tmp_path_factory.mktemp("sweep-local")
    config = sweep.SweepConfig(suite="smoke", out_dir=str(tmp_path / "runs"))
    observed = {"config": config, "directory": tmp_path / "runs" / "smoke", "ran": []}

    def failing_run_cell(cell):
        observed["ran"].append(cell.id)
        if cell.id == "maze-easy-tart-no-rep":
            raise RuntimeError("injected failure")
        return sweep.run_cell(cell)

    save = Progress.save

    def interrupted_save(self, checkpointer, state):
        save(self, checkpointer, state)
        if "maze-medium-hppo" in str(checkpointer.directory):
            raise KeyboardInterrupt

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(Progress, "save", interrupted_save)
        with pytest.raises(KeyboardInterrupt):
            sweep.run(config, run_cell=failing_run_cell)
    observed["failure"] = json.loads((observed["directory"] / "maze-easy-tart-no-rep" / "failure.json").read_text())
    observed["states"] = {cell.id: sweep_plan.cell_state(cell)[0] for cell in sweep.plan(config).cells}
    observed["rerun"] = []
    with contextlib.redirect_stdout(io.StringIO()) as output:
        observed["result"] = sweep.run(config, run_cell=lambda c: observed["rerun"].append(c.id) or sweep.run_cell(c))
    observed["output"] = output.getvalue()
    observed["third"] = []
    sweep.run(config, run_cell=lambda cell: observed["third"].append(cell.id))
    return observed
