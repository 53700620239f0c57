"""The README's worked example (plugging a gymnasium vector env into driver 2) runs as written."""

from __future__ import annotations

import math
import re

import pytest
from paths import REPOSITORY

pytestmark = pytest.mark.e2e

README = REPOSITORY / "README.md"


def worked_example() -> str:
    text = README.read_text()
    match = re.search(r"<!-- worked-example -->\n```python\n(.*?)```", text, re.DOTALL)
    assert match, "README.md lost its worked example (the block after <!-- worked-example -->)"
    return match.group(1)


@pytest.mark.timeout(300)
def test_the_readme_worked_example_trains_through_the_host_driver(capsys):
    namespace: dict = {"__name__": "readme_example"}
    exec(compile(worked_example(), "README.md worked example", "exec"), namespace)
    updates, loss, success_rate = capsys.readouterr().out.split()
    assert int(updates) == 3 and math.isfinite(float(loss))
    assert 0.0 <= float(success_rate) <= 1.0  # read from the env's final_info, not NaN (= not reported)
