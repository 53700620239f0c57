"""helpers/background_tests.py: a test marked `background` runs in a child pytest, and this session logs what it
did there: a pass, a failure with the child's traceback, a skip with its reason, and a child that dies as a
failure that says so. Run on a generated test file with this suite's conftest and settings."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
from paths import REPOSITORY

TESTS = """
import os, time, pytest

def test_foreground():
    pass

@pytest.mark.background
@pytest.mark.timeout(4)
def test_background_passes():
    time.sleep(5)  # the child's timeout is 3 x 4 s; this session waits past its 4 s without failing it

@pytest.mark.background
def test_background_fails():
    assert 1 + 1 == 3, "wrong sum"

@pytest.mark.background
def test_background_skips():
    pytest.skip("nothing to do")

@pytest.mark.background
def test_background_child_dies():
    os._exit(3)
"""


@pytest.mark.timeout(600)
def test_background_tests_report_pass_fail_skip_and_a_dead_child(tmp_path):
    (tmp_path / "test_generated.py").write_text(TESTS)
    command = [
        sys.executable,
        "-m",
        "pytest",
        "-c",
        str(REPOSITORY / "pyproject.toml"),
        "--rootdir",
        str(tmp_path),
        "-p",
        "conftest",
        "-p",
        "no:cacheprovider",
        "-o",
        "addopts=",
        "-v",
        "-rA",
        str(tmp_path),
    ]
    environment = os.environ | {"PYTHONPATH": str(REPOSITORY / "tests")}  # conftest.py as the plugin `conftest`
    done = subprocess.run(command, cwd=tmp_path, capture_output=True, text=True, timeout=590, env=environment)
    out = done.stdout
    assert done.returncode == 1, out[-3000:]
    assert "2 failed, 2 passed, 1 skipped" in out, out[-3000:]
    assert "PASSED test_generated.py::test_background_passes" in out
    assert "AssertionError: wrong sum (in the background pytest)" in out
    assert "SKIPPED [1] test_generated.py" in out and "nothing to do" in out
    assert "did not finish test_generated.py::test_background_child_dies (exit 3)" in out
    # the background tests were logged after the foreground one, which this session ran itself
    assert out.index("test_foreground PASSED") < out.index("test_background_passes PASSED")
