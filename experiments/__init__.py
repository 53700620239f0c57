"""Entry points: config -> train -> save.

Importing this package sets XLA's CPU flags before any entry point imports JAX: on XLA:CPU, vmapped
training graphs were seen to deadlock after compiling with the concurrency-optimized scheduler on, and
ran faster with it off (see the trainer issue). A user's own XLA_FLAGS always wins.
"""

import os

DEFAULT_XLA_FLAGS = "--xla_cpu_enable_concurrency_optimized_scheduler=false"

if "XLA_FLAGS" not in os.environ:
    os.environ["XLA_FLAGS"] = DEFAULT_XLA_FLAGS
