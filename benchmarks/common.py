"""What the benchmarks share: the machine's facts for the record, atomic JSON, a child process that answers in
JSON, peak-RSS probes, and the timing of blocked calls."""

from __future__ import annotations

import json
import os
import pathlib
import statistics
import subprocess
import time

import jax


def proc_status_kib(field: str) -> int:
    """A `VmRSS` / `VmHWM` line of /proc/self/status, in KiB."""
    for line in pathlib.Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    raise KeyError(field)


def reset_peak_rss() -> bool:
    """Reset VmHWM to the current RSS (Linux >= 4.0 `clear_refs` 5), so a later VmHWM is this phase's peak."""
    try:
        pathlib.Path("/proc/self/clear_refs").write_text("5")
        return True
    except OSError:
        return False


def run_json(command: list[str]) -> dict:
    """Run a child that prints one JSON line last; its stderr is shown when it fails."""
    done = subprocess.run(command, capture_output=True, text=True)  # inherits os.environ, XLA_FLAGS included
    if done.returncode:
        raise RuntimeError(f"{' '.join(command)} failed ({done.returncode}):\n{done.stderr[-4000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def machine_info() -> dict:
    """Cores, CPU model, jax version and devices, for the record."""
    models = [line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo") if line.startswith("model name")]
    return {
        "nproc": len(os.sched_getaffinity(0)),
        "cpu_model": models[0] if models else "unknown",
        "jax_version": jax.__version__,
        "jax_devices": [str(d) for d in jax.devices()],
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
    }


def write_json(path: pathlib.Path, data: dict) -> None:
    """Atomic write: a temporary file in the same directory, then os.replace."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2))
    os.replace(tmp, path)


def timed(call, *args):
    """(seconds, outputs) of one call, blocked until ready."""
    start = time.perf_counter()
    outputs = jax.block_until_ready(call(*args))
    return time.perf_counter() - start, outputs


def summary(values: list[float]) -> dict:
    """Median, min and max of `values`, and the values."""
    return {"median": statistics.median(values), "min": min(values), "max": max(values), "values": values}
