"""The Ray path's overhead against the local path for the same tiny sweep (experiments.sweep).

Three fresh sweeps of the `smoke` suite (2 x 2 maze cells: Easy and Medium x H-PPO and tart-no-rep, tiny preset,
1 seed, 4 test episodes), each in a fresh subprocess, each into its own directory:
- `local`: the cells one after another in the sweep's process;
- `ray-serial`: each cell a Ray task on a local `ray.init(num_cpus=2)` holding both CPUs (`--cell-cpus 2`), so the
  tasks also run one after another: the difference to `local` is Ray's own cost (starting the instance, a worker
  process per task importing JAX and the project, moving the config);
- `ray-parallel`: the tiny preset's 1 CPU per cell, two cells at a time on the 2 CPUs.
Every cell compiles its graphs in both paths (no compilation cache), so the wall times compare like with like.

    python benchmarks/sweep_overhead.py          # about 7 minutes on the 2-core machine

Prints the wall times and the ratios to `local`, and writes them to benchmarks/results/sweep_overhead.json.
"""

from __future__ import annotations

import json
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent
DRIVER = """
import sys
import ray
from experiments import sweep
cpus = {cpus!r}
if cpus is not None:
    ray.init(num_cpus=2, include_dashboard=False, object_store_memory=80 * 2**20, log_to_driver=False)
result = sweep.run(sweep.SweepConfig(suite="smoke", out_dir={out!r}, ray_address=None if cpus is None else "local",
                                     cell_cpus=cpus))
assert set(result["cells"].values()) == {{"finished"}}, result["cells"]
"""


def timed_sweep(out: Path, cpus: float | None) -> float:
    began = time.perf_counter()
    code = DRIVER.format(out=str(out), cpus=cpus)
    subprocess.run([sys.executable, "-c", code], cwd=ROOT.parent, check=True, capture_output=True)
    return time.perf_counter() - began


def main() -> dict:
    with tempfile.TemporaryDirectory() as scratch:
        paths = {"local": None, "ray-serial": 2.0, "ray-parallel": 1.0}
        seconds = {name: timed_sweep(Path(scratch) / name, cpus) for name, cpus in paths.items()}
    figures = {
        "seconds": seconds,
        "ratio_to_local": {name: value / seconds["local"] for name, value in seconds.items()},
        "ray_overhead_per_cell_s": (seconds["ray-serial"] - seconds["local"]) / 4,
        "machine": f"{platform.processor() or platform.machine()}, python {platform.python_version()}",
    }
    for name, value in seconds.items():
        print(f"{name:<13} {value:7.1f} s  {figures['ratio_to_local'][name]:.2f}x local")
    print(f"Ray's cost per cell (serial - local) / 4: {figures['ray_overhead_per_cell_s']:+.1f} s")
    (ROOT / "results").mkdir(exist_ok=True)
    (ROOT / "results" / "sweep_overhead.json").write_text(json.dumps(figures, indent=1) + "\n")
    return figures


if __name__ == "__main__":
    main()
