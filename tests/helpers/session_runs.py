"""Session fixtures: one tiny run of each kind, trained once per test session and handed to every test that only
reads it (its outputs, checkpoints, summary, replays, report), in whichever module the test lives. Registered by
tests/conftest.py. A test that changes a run (resumes it, branches it) writes into a directory of its own.

- `maze_tart_run`: `python -m experiments.maze --preset tiny --seeds 2` in a subprocess on 2 forced CPU devices;
- `maze_one_device_run`: the same with both seeds on 1 device;
- `maze_offpolicy_runs`: the same command for each off-policy `--algo` (one seed, one device each, side by side);
- `aircombat_algo_runs`: `python -m experiments.aircombat --preset tiny` for every `--algo` but TART and for TART's
  GRU torso (one seed each, three at a time);
- `aircombat_tiny_run`: `experiments.aircombat.main` at its tiny preset, in-process, recording the scenario of
  every pool it built;
- `sweep_smoke`: the smoke sweep run locally three times (a failing cell, an interrupted one, the rerun, the
  rerun with everything finished).

The subprocess runs start in the background when collection ends (below: why and how).
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import subprocess
import sys
import threading
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

import pytest
from paths import REPOSITORY

import experiments

MAZE_TINY = ["--preset", "tiny", "--seeds", "2"]  # 2 chunks of 2 updates of 8 envs x 8 steps, val every chunk
AIRCOMBAT_TINY = ["--preset", "tiny", "--seeds", "2"]  # 3 chunks of 1 update of 2 envs x 8 steps, val every chunk
AIRCOMBAT_ALGOS = ("tart-no-nce", "tart-no-vq", "hppo", "paddpg", "pdqn", "mpdqn", "hyar")  # TART: the tiny run
# the files every experiment run writes into its directory (experiments/harness/outputs.py); each experiment adds
# its own (the maze's visitation heatmap, the air combat's replays)
RUN_OUTPUTS = (
    "config.json",
    "curves.npz",
    "curves.csv",
    "eval.npz",
    "eval.csv",
    "final_metrics.npz",
    "final_metrics.csv",
    "summary.json",
    "learning_curve.png",
)


class ExperimentRun:
    """`python -m experiments.maze` (or another experiment `module`) started in a subprocess on `devices` forced CPU
    devices; `finish()` waits for it. The subprocess inherits the session's compilation cache (conftest.py)."""

    LIVE: set[ExperimentRun] = set()  # started and not yet finished or stopped (the session stops them at its end)

    def __init__(
        self, args: list[str], run_dir: Path, devices: int = 2, module: str = "experiments.maze", niceness: int = 0
    ):
        if STOPPING.is_set():
            raise RuntimeError("the test session is ending: no new run starts")
        environment = os.environ | {
            "XLA_FLAGS": experiments.default_xla_flags({"TART_CPU_DEVICES": str(devices)}),
            "JAX_PLATFORMS": "cpu",
        }
        command = [sys.executable, "-m", module, *args, "--out-dir", str(run_dir.parent)]
        self.run_dir = run_dir
        self.process = subprocess.Popen(
            [*command, "--name", run_dir.name],
            cwd=REPOSITORY,
            env=environment,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        ExperimentRun.LIVE.add(self)
        if niceness:  # a background run yields to the tests in the foreground (its children inherit it)
            with contextlib.suppress(OSError):
                os.setpriority(os.PRIO_PROCESS, self.process.pid, niceness)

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
        ExperimentRun.LIVE.discard(self)


def side_by_side(runs: dict, at_once: int = 3, timeout: float = 540, niceness: int = 0) -> dict:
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
                running[key] = ExperimentRun(args, run_dir, devices, module, niceness)
            key = next(iter(running))  # the oldest: runs of one kind take about as long
            finished[key] = running.pop(key).finish(timeout)
        return finished
    finally:
        for run in running.values():
            run.stop()


# --- the subprocess runs, started in the background when collection ends ----------------------------------------
# A test that compiles keeps about one of the CI machine's two cores busy (the suite's pytest process averaged ~1
# core over a CI run). The runs below are whole commands in subprocesses, so they need not wait for the test that
# reads them: when collection ends, conftest.py starts those the selected tests need, one kind after another in one
# thread, at a lower priority (the tests in the foreground keep their core), in the order the tests read them. A
# fixture then waits for its run's result (a run still queued when its test comes is run at once instead). They are
# the same commands as in the foreground, with the same numbers: only when they run changes.
BACKGROUND_NICENESS = 10
_STARTERS: dict[str, Callable[[Path, int], object]] = {}  # fixture name -> run(out_dir, niceness), in test order
_STARTED: dict[str, Future] = {}
_BACKGROUND: dict[str, ThreadPoolExecutor] = {}  # the one thread that runs them, once made
STOPPING = threading.Event()  # set at the session's end: a background run still going starts no more processes


def background_run(function: Callable[[Path, int], object]) -> Callable[[Path, int], object]:
    """Register `function(out_dir, niceness) -> result` as the run of the fixture of the same name."""
    _STARTERS[function.__name__.removeprefix("_")] = function
    return function


def background_runs() -> tuple[str, ...]:
    """The names of the fixtures whose runs can start in the background, in test order."""
    return tuple(_STARTERS)


def submit(function: Callable, *args) -> Future:
    """Queue `function(*args)` on the one background thread (made on first use): runs go one after another."""
    if not _BACKGROUND:
        _BACKGROUND["pool"] = ThreadPoolExecutor(1, thread_name_prefix="tart-test-runs")
    return _BACKGROUND["pool"].submit(function, *args)


def start_background(fixture_names: set[str], root: Path) -> list[str]:
    """Queue the runs of the `fixture_names` that have one, in test order; returns their names."""
    queued = [name for name in _STARTERS if name in fixture_names and name not in _STARTED]
    for name in queued:
        _STARTED[name] = submit(_STARTERS[name], root / name, BACKGROUND_NICENESS)
    return queued


def stop_background() -> None:
    """End of the session: drop the queued runs and kill the running ones (a failed or interrupted session)."""
    STOPPING.set()
    if pool := _BACKGROUND.get("pool"):
        pool.shutdown(wait=False, cancel_futures=True)
    for run in list(ExperimentRun.LIVE):
        run.stop()


def run_result(name: str, tmp_path_factory) -> object:
    """The result of fixture `name`'s run: the background's, or (not started, or still queued) run here and now."""
    started = _STARTED.get(name)
    if started is not None and (started.running() or started.done() or not started.cancel()):
        return started.result()
    return _STARTERS[name](tmp_path_factory.mktemp(name), 0)


@background_run
def _aircombat_algo_runs(out_dir: Path, niceness: int) -> dict:
    """{algo or "gru": finished run} of `python -m experiments.aircombat --preset tiny`: one seed of every algo other
    than TART (16 steps, a replay each), and TART with the GRU torso (32 steps), three at a time."""
    tiny = ["--preset", "tiny", "--seeds", "1"]
    runs = {
        algo: (
            [*tiny, "--algo", algo, "--total-steps", "16", "--replays-per-seed", "1"],
            out_dir / algo / f"aircombat-easy-{algo}",
        )
        for algo in AIRCOMBAT_ALGOS
    }
    runs["gru"] = (
        [*tiny, "--total-steps", "32", "--train.torso", "gru", "--replays-per-seed", "0"],
        out_dir / "gru" / "aircombat-easy-tart",
    )
    return side_by_side(
        {key: (args, run_dir, 1, "experiments.aircombat") for key, (args, run_dir) in runs.items()},
        timeout=1200,
        niceness=niceness,
    )


@background_run
def _maze_offpolicy_runs(out_dir: Path, niceness: int) -> dict[str, Path]:
    from tart_jax.baselines import OFF_POLICY_ALGORITHMS

    runs = {
        algo: ([*MAZE_TINY[:2], "--seeds", "1", "--algo", algo], out_dir / algo, 1, "experiments.maze")
        for algo in OFF_POLICY_ALGORITHMS
    }
    return {algo: run.run_dir for algo, run in side_by_side(runs, len(runs), 1200, niceness).items()}


@background_run
def _maze_tart_run(out_dir: Path, niceness: int) -> ExperimentRun:
    return ExperimentRun(MAZE_TINY, out_dir / "reference", niceness=niceness).finish(1200)


@background_run
def _maze_one_device_run(out_dir: Path, niceness: int) -> ExperimentRun:
    return ExperimentRun([*MAZE_TINY, "--num-devices", "1"], out_dir / "one-device", niceness=niceness).finish(1200)


@pytest.fixture(scope="session")
def aircombat_algo_runs(tmp_path_factory) -> dict:
    """{algo or "gru": finished run}: the tiny preset, one seed of every algo other than TART and TART's GRU."""
    pytest.importorskip("jsbsim")
    return run_result("aircombat_algo_runs", tmp_path_factory)


@pytest.fixture(scope="session")
def maze_offpolicy_runs(tmp_path_factory) -> dict[str, Path]:
    """{algo: run directory} of the tiny preset for every off-policy algorithm, the four runs side by side."""
    return run_result("maze_offpolicy_runs", tmp_path_factory)


@pytest.fixture(scope="session")
def maze_tart_run(tmp_path_factory) -> ExperimentRun:
    """The finished tiny TART run (2 seeds on 2 devices): run_dir, stdout, stderr."""
    return run_result("maze_tart_run", tmp_path_factory)


@pytest.fixture(scope="session")
def maze_one_device_run(tmp_path_factory) -> ExperimentRun:
    """The same tiny TART run with both seeds on 1 device."""
    return run_result("maze_one_device_run", tmp_path_factory)


@pytest.fixture(scope="session")
def aircombat_tiny_run(tmp_path_factory):
    """(out_dir, summary, {"training": [...], "evaluation": [...]} scenarios of every pool built) of an
    uninterrupted tiny air-combat run named "reference"."""
    pytest.importorskip("jsbsim")
    from experiments.aircombat import training as experiment  # where run looks up the pool makers patched here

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
    from experiments.harness.progress import Progress
    from experiments.sweep import plan as sweep_plan
    from experiments.sweep import runner as sweep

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
