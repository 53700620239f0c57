"""Test-wide settings, set before any test module imports JAX:

- the XLA:CPU flags the entry points use (a user's XLA_FLAGS wins), host devices included: the learning tests
  spread their seeds over them (helpers/train_helpers.py);
- one persistent XLA compilation cache for the whole session, subprocesses included (they inherit the
  environment): the tests build the same tiny programs again and again (each test makes its own trainer, so
  JAX's in-memory cache, keyed by function identity, never hits), and from the second build on XLA's compile is
  replaced by a read from disk. The directory is made by the session and removed at its end, so every run,
  CI's included, starts cold; TART_TEST_COMPILATION_CACHE=DIR keeps a cache across runs instead (a developer's
  inner loop). Every program is cached (no minimum compile time or size): most of the suite's programs are small;
- an account of XLA's work at the end of the run (compiles, their seconds, cache hits and the seconds they saved,
  from jax.monitoring), so a CI log shows whether the cache works; TART_TEST_COMPILE_REPORT=FILE also writes it
  per test as JSON (where a test's time goes: compiling or running, and its CPU seconds), each background child's
  to FILE.<pid>;
- the tiers' honesty: a test whose name says it learns or solves something, or names a probe, must carry the
  `learning` marker, and a test that needs one of the session's end-to-end runs the `e2e` marker, so the inner
  loop `-m "not learning and not e2e"` never trains a learning test or an end-to-end run by accident;
- the session's end-to-end runs as fixtures (helpers/session_runs.py).
"""

import collections
import json
import os
import re
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path

import pytest

# Bytecode is cached even where PYTHONDONTWRITEBYTECODE is set (this development machine sets it): the session starts
# 65 or more Python processes (the background children, the experiment runs, the pool's spawned workers, the Ray
# workers, the commands' --help), and without the .pyc files each one compiled the sources of every module it
# imports anew: an experiment command's imports (jax, flax, optax, matplotlib, ...) took 11.7 s, 4.3-5.2 s once the
# first process had written them (docs/testing.md: why the suite's own wall times cannot size it).
sys.dont_write_bytecode = False
os.environ.pop("PYTHONDONTWRITEBYTECODE", None)

if "XLA_FLAGS" not in os.environ:
    from experiments import default_xla_flags

    os.environ["XLA_FLAGS"] = default_xla_flags()

_KEPT_CACHE = os.environ.get("TART_TEST_COMPILATION_CACHE")
_SESSION_CACHE = None if _KEPT_CACHE else tempfile.mkdtemp(prefix="tart-jax-test-xla-cache-")
if _KEPT_CACHE != "off":  # "off": no persistent cache at all (to measure what it saves)
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _KEPT_CACHE or _SESSION_CACHE
    os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
    os.environ["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"] = "-1"

import background_tests  # noqa: E402
import jax  # noqa: E402 (after the environment above: JAX reads it at import)
import session_runs  # noqa: E402
from session_runs import (  # noqa: E402, F401 (the session's fixtures)
    aircombat_algo_runs,
    aircombat_tiny_run,
    maze_offpolicy_runs,
    maze_one_device_run,
    maze_tart_run,
    sweep_smoke,
)

# the XLA account: per test id, {compiles, compile_s, cache_hits, saved_s, cpu_s, child_cpu_s} (compile_s includes a
# hit's cache read)
_ACCOUNT: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
_CURRENT = ["(collection)"]


def _on_duration(event: str, seconds: float, **_) -> None:
    if event == "/jax/core/compile/backend_compile_duration":
        _ACCOUNT[_CURRENT[0]].update(compiles=1, compile_s=seconds)
    elif event == "/jax/compilation_cache/compile_time_saved_sec":
        _ACCOUNT[_CURRENT[0]].update(cache_hits=1, saved_s=seconds)


jax.monitoring.register_event_duration_secs_listener(_on_duration)


@pytest.hookimpl(wrapper=True)
def pytest_runtest_protocol(item, nextitem):
    _CURRENT[0] = item.nodeid  # fixtures' compiles count to the first test that needs them
    cpu, children = time.process_time(), resource.getrusage(resource.RUSAGE_CHILDREN)
    try:
        return (yield)
    finally:
        # CPU seconds, every thread of this process (XLA compiles on its own threads) and the subprocesses the test
        # waited for (an experiment command, a pool's workers; a background child counts to the test that logs it)
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        child_s = after.ru_utime + after.ru_stime - children.ru_utime - children.ru_stime
        _ACCOUNT[item.nodeid].update(cpu_s=time.process_time() - cpu, child_cpu_s=child_s)
        _CURRENT[0] = "(between tests)"


def pytest_terminal_summary(terminalreporter):
    total = sum(_ACCOUNT.values(), collections.Counter())
    terminalreporter.write_line(
        f"XLA in this process: {total['compiles']} compiles or cache loads, {total['compile_s']:.0f} s; "
        f"{total['cache_hits']} persistent-cache hits saved {total['saved_s']:.0f} s of compiling"
    )
    if path := os.environ.get("TART_TEST_COMPILE_REPORT"):
        if background_tests.in_child():  # each background child its own file beside the session's
            path = f"{path}.{os.getpid()}"
        with open(path, "w") as file:
            json.dump({test: dict(counts) for test, counts in _ACCOUNT.items()}, file, indent=1)


# whole words of a test's name that promise learning ("learned", as in Hard's learned opponent, names a trained
# artifact, not a training run)
LEARNING_WORDS = re.compile(r"(?:^|_)(?:learn|learns|learning|solve|solves|probe|probes)(?:_|$)")


# the session's end-to-end runs (helpers/session_runs.py): a test that needs one, directly or through another fixture,
# is e2e
E2E_FIXTURES = {
    "maze_tart_run",
    "maze_one_device_run",
    "maze_offpolicy_runs",
    "aircombat_tiny_run",
    "aircombat_algo_runs",
    "sweep_smoke",
}


def pytest_configure(config):
    config.pluginmanager.register(background_tests.Plugin(), "tart-background-tests")


def pytest_collection_modifyitems(config, items):
    problems = [
        f"{item.nodeid}: named as a learning test, lacks the `learning` marker"
        for item in items
        if LEARNING_WORDS.search(item.originalname or item.name) and item.get_closest_marker("learning") is None
    ] + [
        f"{item.nodeid}: uses an end-to-end run ({', '.join(sorted(E2E_FIXTURES & set(item.fixturenames)))}), "
        "lacks the `e2e` marker"
        for item in items
        if E2E_FIXTURES & set(getattr(item, "fixturenames", ())) and item.get_closest_marker("e2e") is None
    ]
    if problems:
        raise pytest.UsageError("markers that do not fit the tier (tests/conftest.py):\n  " + "\n  ".join(problems))


_SESSION_RUNS: list[str] = []  # the directory of the runs started in the background, once made


def pytest_collection_finish(session):
    """Start the subprocess runs the selected tests need in the background (helpers/session_runs.py), then queue the
    tests that run beside it (helpers/background_tests.py), longest first."""
    if session.config.option.collectonly or not session.items:
        return
    marked = background_tests.marked()
    foreground = [item for item in session.items if item not in marked]
    needed = set().union(*(getattr(item, "fixturenames", ()) for item in foreground))
    if needed & set(session_runs.background_runs()) or marked:
        _SESSION_RUNS.append(tempfile.mkdtemp(prefix="tart-jax-test-runs-"))
        session_runs.start_background(needed, Path(_SESSION_RUNS[0]))
        background_tests.start(marked, Path(_SESSION_RUNS[0]))


def pytest_unconfigure(config):
    session_runs.stop_background()
    background_tests.stop()
    for directory in [_SESSION_CACHE, *_SESSION_RUNS]:
        if directory is not None:
            shutil.rmtree(directory, ignore_errors=True)
