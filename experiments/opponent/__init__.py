"""Hard's learned opponent (`python -m experiments.opponent`): trained, frozen, measured and shipped by
training.py (whose docstring is the `--help` text); the names below are re-exported from it."""

from experiments.opponent.training import (
    OWNSHIPS,
    SCRIPTED_OPPONENT,
    SHIPPED,
    OpponentConfig,
    check,
    export_policy,
    generation_config,
    main,
    run,
    seat_scenario,
    write_policy,
)

__all__ = [
    "OWNSHIPS",
    "SCRIPTED_OPPONENT",
    "SHIPPED",
    "OpponentConfig",
    "check",
    "export_policy",
    "generation_config",
    "main",
    "run",
    "seat_scenario",
    "write_policy",
]
