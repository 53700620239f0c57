"""Test-wide settings: the XLA:CPU flags the entry points use (a user's XLA_FLAGS wins)."""

import os

if "XLA_FLAGS" not in os.environ:
    os.environ["XLA_FLAGS"] = "--xla_cpu_enable_concurrency_optimized_scheduler=false"
