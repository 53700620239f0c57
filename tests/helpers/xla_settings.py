"""The XLA:CPU flags of the test session: the entry points' own (experiments.default_xla_flags), plus one that
only shortens compiling.

Why: most of the suite's time is XLA compiling small programs that then run for seconds. LLVM's expensive passes
(`--xla_llvm_disable_expensive_passes=true` turns them off) bought nothing measurable in the tests' run times and
cost a quarter of their compile: TART's and H-PPO's tied-bandit learning tests compiled in 37 s instead of 49 s and
finished in 64 s instead of 81 s (2-core AMD EPYC, 2026-12-21), with the same per-seed returns to the digit and the
golden reproducibility run matching its file. The entry points keep LLVM's full optimisation: a long run's
compile is paid once, its run time every step.
"""

from __future__ import annotations

import os

import experiments

FAST_COMPILE = "--xla_llvm_disable_expensive_passes=true"


def session_xla_flags(devices: int | None = None) -> str:
    """The tests' XLA_FLAGS: the entry points' flags (`devices` forced host devices, None: TART_CPU_DEVICES or the
    default) and FAST_COMPILE."""
    environ = os.environ if devices is None else {"TART_CPU_DEVICES": str(devices)}
    return f"{experiments.default_xla_flags(environ)} {FAST_COMPILE}"
