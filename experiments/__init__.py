"""Entry points: config -> train -> save.

Importing this package sets XLA's CPU flags before any entry point imports JAX, unless the user set
XLA_FLAGS (then it is left untouched entirely):
- `--xla_cpu_enable_concurrency_optimized_scheduler=false`: on XLA:CPU, vmapped training graphs were seen
  to deadlock after compiling with the concurrency-optimized scheduler on, and ran faster with it off
  (see the trainer issue);
- `--xla_force_host_platform_device_count=N`, N from the environment variable TART_CPU_DEVICES (default 8):
  the CPU shows up as N devices, so `experiments.maze` spreads its seeds over them, one seed per device up
  to N. On a 2-core machine 2 host devices ran 2.6x the env steps/s of one, and 5 seeds on 5 devices ran a
  chunk in 16.5 s against 30 s on 2 devices (XLA:CPU runs a vmapped batch of seeds slower than the same
  seeds side by side). It only affects the CPU platform; on GPU/TPU the accelerators are the devices and
  the flag is harmless.
"""

import os
from collections.abc import Mapping

DEFAULT_CPU_DEVICES = 8


def default_xla_flags(environ: Mapping[str, str] = os.environ) -> str:
    """The XLA_FLAGS the entry points use when the user set none (TART_CPU_DEVICES host devices)."""
    devices = environ.get("TART_CPU_DEVICES", str(DEFAULT_CPU_DEVICES))
    if not devices.isdigit() or int(devices) < 1:
        raise ValueError(f"TART_CPU_DEVICES must be a positive integer, got {devices!r}")
    return f"--xla_cpu_enable_concurrency_optimized_scheduler=false --xla_force_host_platform_device_count={devices}"


if "XLA_FLAGS" not in os.environ:
    os.environ["XLA_FLAGS"] = default_xla_flags()
