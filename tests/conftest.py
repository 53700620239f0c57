"""Test-wide settings: the XLA:CPU flags the entry points use (a user's XLA_FLAGS wins), host devices included:
the learning tests spread their seeds over them (train_helpers.py)."""

import os

if "XLA_FLAGS" not in os.environ:
    from experiments import default_xla_flags

    os.environ["XLA_FLAGS"] = default_xla_flags()
