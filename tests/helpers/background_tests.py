"""Tests marked `background`: run in other pytest processes beside the session, their reports logged in this one.

Why: the suite's pytest process keeps about one of the CI machine's two cores busy (XLA compiles on one thread,
and most tests compile more than they run), so the other core idles for much of a run. The modules with the long
tests (the learning tests, the trainer's structure tests, the host driver, the sweep) are marked `background`: when
collection ends, conftest.py starts one child pytest per module (its fixtures built once there), CHILDREN at a
time, at niceness NICENESS, so that the foreground tests and the session's background runs (helpers/session_runs.py),
which foreground tests wait for, keep their share. This session runs the background tests last, after every
foreground test: it waits for each one's child and logs the child's reports as its own (pass, fail with the
child's traceback, skip; the durations the child measured). A background test is the same test, run by pytest
with the same fixtures, flags and compilation cache; only where it runs changes. A child scales every timeout by
CHILD_TIMEOUT_FACTOR (it runs on what the foreground leaves, so its wall clock is not its own); a child that dies
fails the tests it had not finished, with its output.

TART_TEST_BACKGROUND=off runs every test in the foreground (as does `--pdb`, or a session with only background
tests selected: there is nothing to run beside).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import threading
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

import pytest

CHILDREN = 2  # at once: a child compiling keeps one core, so two fill the foreground's idle core and, at the end,
# when the foreground waits for them, both cores
NICENESS = 15  # below the foreground (0) and the session's background runs (10), which foreground tests wait for
CHILD_TIMEOUT_FACTOR = 3
REPORTS = "TART_TEST_BACKGROUND_REPORTS"  # set in a child: the file it appends its reports to (JSON lines)
SWITCH = "TART_TEST_BACKGROUND"
MARKER = "background"
_QUEUED: dict[str, Future] = {}  # node id -> its module's child, once queued
_POOL: list[ThreadPoolExecutor] = []  # the children's threads, once made
_LIVE: set[subprocess.Popen] = set()  # children running now (the session kills them at its end)
_STOPPING = threading.Event()


def in_child() -> bool:
    return REPORTS in os.environ


class Plugin:
    """Registered by conftest.py: sorts the background tests last, logs their reports, and in a child records them."""

    @pytest.hookimpl(trylast=True)  # after `-m` / `-k` deselected
    def pytest_collection_modifyitems(self, config, items):
        if in_child():  # a niced child runs on what the foreground leaves: its wall clock is not its own
            for item in items:
                item.add_marker(pytest.mark.timeout(CHILD_TIMEOUT_FACTOR * _timeout(item)), append=False)
        _MARKED[:] = split(config, items)

    @pytest.hookimpl(tryfirst=True)
    def pytest_runtest_protocol(self, item, nextitem):
        if item.nodeid not in _QUEUED:
            return None
        log_reports(item)
        return True

    def pytest_runtest_logreport(self, report):
        if in_child():
            record(report)


_MARKED: list = []  # the selected tests that run in the background, once collected


def marked() -> list:
    return list(_MARKED)


def split(config, items: list) -> list:
    """The items to run in the background (reordered to the end of `items`, in place), or [] where none should."""
    marked = [item for item in items if item.get_closest_marker(MARKER) is not None]
    if in_child() or os.environ.get(SWITCH) == "off" or config.option.usepdb or not marked or len(marked) == len(items):
        return []
    items[:] = [item for item in items if item not in marked] + marked
    return marked


def expected_seconds(item) -> float:
    """The `seconds` of the item's `background` marker: about how long its module's background tests take alone
    (measured on the 2-core machine; 0 where not given)."""
    return float(item.get_closest_marker(MARKER).kwargs.get("seconds", 0))


def start(marked: list, root: Path) -> None:
    """Start one child per module of the `marked` items, CHILDREN at a time, the longest modules first (so that
    the last to finish are short and the session does not wait on one long child with a core idle)."""
    if not _POOL:
        _POOL.append(ThreadPoolExecutor(CHILDREN, thread_name_prefix="tart-test-children"))
    modules: dict[Path, list] = {}
    for item in marked:
        modules.setdefault(item.path, []).append(item)
    longest_first = sorted(modules.items(), key=lambda kv: -max(map(expected_seconds, kv[1])))
    for index, (module, items) in enumerate(longest_first):
        timeout = CHILD_TIMEOUT_FACTOR * sum(_timeout(item) for item in items) + 300
        # the child's arguments: the same ini file, root and plugins; each test by its file's absolute path
        config = items[0].config
        options = ["-c", str(config.inipath), "--rootdir", str(config.rootpath)] if config.inipath else []
        arguments = config.invocation_params.args
        plugins = [arguments[i + 1] for i in range(len(arguments) - 1) if arguments[i] == "-p"]
        options += [part for plugin in plugins if plugin != "no:cacheprovider" for part in ("-p", plugin)]
        tests = [str(module) + item.nodeid[item.nodeid.index("::") :] for item in items]
        reports = root / f"{index:02d}-{module.stem}.jsonl"
        child = _POOL[0].submit(_run_child, options + tests, reports, NICENESS, timeout)
        _QUEUED.update(dict.fromkeys((item.nodeid for item in items), child))
        for item in items:  # here a test only waits for its child, which keeps the test's timeout (scaled)
            item.add_marker(pytest.mark.timeout(0), append=False)


def _timeout(item) -> float:
    marker = item.get_closest_marker("timeout")
    return float(marker.args[0]) if marker and marker.args else float(item.config.getini("timeout") or 600)


def _run_child(arguments: list[str], reports: Path, niceness: int, timeout: float) -> dict:
    """Run pytest on `arguments` in a child; {node id: [report dicts]}, and under "" its exit and output tail."""
    command = [
        sys.executable,
        "-m",
        "pytest",
        "-q",
        "-p",
        "no:cacheprovider",
        "-o",
        "addopts=--strict-markers",
        *arguments,
    ]
    environment = os.environ | {REPORTS: str(reports)}
    if _STOPPING.is_set():
        raise RuntimeError("the test session is ending: no background pytest starts")
    with tempfile.TemporaryFile("w+") as output:
        process = subprocess.Popen(
            command,
            stdout=output,
            stderr=subprocess.STDOUT,
            env=environment,
            text=True,
            preexec_fn=lambda: os.nice(niceness),
        )
        _LIVE.add(process)
        try:
            code = process.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()
            code = f"killed after {timeout:.0f} s"
        finally:
            _LIVE.discard(process)
        output.seek(0)
        tail = output.read()[-6000:]
    result: dict = {"": {"exit": code, "output": tail}}
    if reports.exists():
        for line in reports.read_text().splitlines():
            report = json.loads(line)
            result.setdefault(report["nodeid"], []).append(report)
    return result


def stop() -> None:
    """End of the session: start no more children, kill those running (an interrupted or `-x` session)."""
    _STOPPING.set()
    if _POOL:
        _POOL[0].shutdown(wait=False, cancel_futures=True)
    for process in list(_LIVE):
        process.kill()


def log_reports(item) -> None:
    """Wait for `item`'s child and log its reports here, as if the test had run in this session."""
    ihook = item.ihook
    ihook.pytest_runtest_logstart(nodeid=item.nodeid, location=item.location)
    try:
        result = _QUEUED[item.nodeid].result()
    except Exception as error:  # noqa: BLE001 (named in the test's report instead)
        result = {"": {"exit": f"{type(error).__name__}: {error}", "output": ""}}
    reports = result.get(item.nodeid, [])
    if not any(report["when"] == "teardown" for report in reports):  # the child died in or before the test
        reports = [report for report in reports if report["when"] == "setup"] + [
            {
                "when": "call",
                "outcome": "failed",
                "duration": 0.0,
                "sections": [],
                "longrepr": f"the background pytest process did not finish {item.nodeid} (exit {result['']['exit']}); "
                f"its output ends:\n{result['']['output']}",
            }
        ]
    keywords = {name: 1 for name in item.keywords}
    for report in reports:
        longrepr = report["longrepr"]
        if report["outcome"] == "skipped" and isinstance(longrepr, list):
            longrepr = tuple(longrepr)
        ihook.pytest_runtest_logreport(
            report=pytest.TestReport(
                item.nodeid,
                item.location,
                keywords,
                report["outcome"],
                longrepr,
                report["when"],
                sections=[tuple(section) for section in report["sections"]],
                duration=report["duration"],
            )
        )
    ihook.pytest_runtest_logfinish(nodeid=item.nodeid, location=item.location)


def record(report) -> None:
    """In a child: append `report` to the file the parent reads."""
    longrepr = report.longrepr
    if report.outcome == "skipped" and isinstance(longrepr, tuple):
        longrepr = [str(longrepr[0]), longrepr[1], longrepr[2]]
    elif longrepr is not None:  # the crash line first: the short summary shows a text report's first line
        crash = getattr(getattr(longrepr, "reprcrash", None), "message", None)
        longrepr = (f"{crash.splitlines()[0]} (in the background pytest)\n" if crash else "") + report.longreprtext
    line = {
        "nodeid": report.nodeid,
        "when": report.when,
        "outcome": report.outcome,
        "longrepr": longrepr,
        "duration": report.duration,
        "sections": [list(section) for section in report.sections],
    }
    with open(os.environ[REPORTS], "a") as file:
        file.write(json.dumps(line) + "\n")
