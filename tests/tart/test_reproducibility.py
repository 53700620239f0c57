"""Reproducibility check in CI: a short TART run must match the committed golden metrics.

The golden file `tests/tart/golden/tart_easy_short.json` holds the per-update training metrics of a 4-update TART
run on the Easy maze at seed 0 (single device, this project's XLA flags). The test reruns it and fails listing
every metric that differs by more than the tolerance, which another x86-64 CPU can meet (XLA:CPU picks
different vector instructions per CPU, so float sums may differ in the last bits and grow over a few updates).

The numbers depend on the installed jax / jaxlib / numpy / flax / optax, so the golden file records the versions it
was made with (`versions`) and they must be the ones `constraints.txt` pins (the versions CI installs): a new jax
release cannot fail CI unannounced, and a refresh cannot hide a change of ours behind a version bump.

Refresh it deliberately, after a change that is meant to alter the numbers (or with a new constraints.txt,
docs/development.md "Pinned versions"), in a venv installed with `-c constraints.txt`, and commit it with that change:

    python tests/tart/test_reproducibility.py --refresh
"""

from __future__ import annotations

import importlib.metadata
import json
import re
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

GOLDEN = Path(__file__).parent / "golden" / "tart_easy_short.json"
CONSTRAINTS = Path(__file__).resolve().parents[2] / "constraints.txt"
VERSIONED = ("jax", "jaxlib", "numpy", "flax", "optax", "chex", "distrax")  # what the short run's numbers depend on
RTOL, ATOL = 2e-3, 2e-3
CONFIG = dict(num_envs=16, rollout_steps=16, updates_per_chunk=4, num_epochs=2, num_minibatches=2, warmup_updates=1)
METRICS = (
    "loss_total",
    "loss_nce",
    "loss_vq",
    "loss_value",
    "entropy_discrete",
    "entropy_continuous",
    "episode_return",
    "success_rate",
    "code_perplexity",
    "nce_accuracy",
)


def short_run() -> dict[str, list[float]]:
    import envs_jax.maze as maze
    from tart_jax import ppo
    from tart_jax.config import config_for

    env, params = maze.make("easy")
    init, update_chunk = ppo.make_train(config_for("tart", **CONFIG), env, params)
    # jitted apart, as train_helpers.train does: test_host_driver's device run is then these same two programs
    _, metrics = jax.jit(update_chunk)(jax.jit(init)(jax.random.PRNGKey(0)))
    return {name: np.asarray(metrics[name], np.float64).tolist() for name in METRICS}


def installed_versions() -> dict[str, str]:
    return {name: importlib.metadata.version(name) for name in VERSIONED}


def pinned_versions(text: str) -> dict[str, str]:
    """{name: version} of the `name==version` lines of a constraints file (names lower-cased, `_` as `-`)."""
    pins = {}
    for line in text.splitlines():
        match = re.fullmatch(r"\s*([A-Za-z0-9_.-]+)==([^\s;#]+).*", line)
        if match:
            pins[match[1].lower().replace("_", "-")] = match[2]
    return pins


def differences(golden: dict, fresh: dict) -> list[str]:
    """One line per metric outside the tolerance (or missing), with both series."""
    lines = []
    for name in sorted(set(golden) | set(fresh)):
        if name not in golden or name not in fresh:
            lines.append(f"{name}: only in {'golden' if name in golden else 'this run'}")
            continue
        expected, actual = np.asarray(golden[name]), np.asarray(fresh[name])
        if expected.shape != actual.shape or not np.allclose(actual, expected, rtol=RTOL, atol=ATOL):
            lines.append(f"{name}: golden {expected.tolist()} != this run {actual.tolist()}")
    return lines


@pytest.mark.timeout(300)
def test_short_run_matches_the_golden_metrics():
    record = json.loads(GOLDEN.read_text())
    problems = differences(record["metrics"], short_run())
    installed = installed_versions()
    moved = [
        f"{name} {record['versions'].get(name)} -> {installed[name]}"
        for name in VERSIONED
        if record["versions"].get(name) != installed[name]
    ]
    assert not problems, (
        "the short TART run no longer reproduces tests/tart/golden/tart_easy_short.json "
        f"(rtol={RTOL}, atol={ATOL}):\n"
        + "\n".join(problems)
        + (
            f"\nInstalled versions differ from the golden file's: {', '.join(moved)} (install with -c constraints.txt)"
            if moved
            else "\nSame versions as the golden file: the change is ours."
        )
        + "\nIf the change is intended, refresh it: python tests/tart/test_reproducibility.py --refresh"
    )


def test_the_golden_file_records_the_versions_constraints_txt_pins():
    pins = pinned_versions(CONSTRAINTS.read_text())
    recorded = json.loads(GOLDEN.read_text())["versions"]
    assert set(recorded) == set(VERSIONED)
    stale = {name: (recorded[name], pins.get(name)) for name in VERSIONED if recorded[name] != pins.get(name)}
    assert not stale, f"golden (recorded, pinned) versions differ: {stale}; refresh the golden file with the pins"
    assert pinned_versions("jax==0.10.2\n# c\nTyping_Extensions==4.1 ; python_version>'3'\nfoo>=1\n") == {
        "jax": "0.10.2",
        "typing-extensions": "4.1",
    }


def test_the_comparison_reports_each_differing_metric():
    golden = {"a": [1.0, 2.0], "b": [3.0], "c": [1.0]}
    fresh = {"a": [1.0, 2.0 + 1e-5], "b": [3.5], "d": [0.0]}
    problems = differences(golden, fresh)
    assert len(problems) == 3 and problems[0].startswith("b: golden [3.0]")
    assert any(line.startswith("c: only in golden") for line in problems)


if __name__ == "__main__":
    if sys.argv[1:] != ["--refresh"]:
        sys.exit("usage: python tests/tart/test_reproducibility.py --refresh")
    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
    import tests.conftest  # noqa: F401  (the XLA flags the tests use, set before jax compiles anything)

    GOLDEN.parent.mkdir(exist_ok=True)
    record = {"config": CONFIG, "seed": 0, "versions": installed_versions(), "metrics": short_run()}
    GOLDEN.write_text(json.dumps(record, indent=1) + "\n")
    print(f"wrote {GOLDEN}")
