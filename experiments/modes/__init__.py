"""What TART's codes mean (`python -m experiments.modes`): the command line and the maze's branching (maze.py, whose
docstring is the `--help` text), the air combat's branching by replay (aircombat.py) and the numbers both report
(metrics.py).

The names below are re-exported from maze.py; patch `experiments.modes.maze` to replace a function it looks up.
"""

from experiments.modes.maze import (
    DOMAIN_DEFAULTS,
    ROWS,
    ModesConfig,
    analyze,
    check,
    for_domain,
    main,
    read_saved,
    record,
    run,
)

__all__ = [
    "DOMAIN_DEFAULTS",
    "ROWS",
    "ModesConfig",
    "analyze",
    "check",
    "for_domain",
    "main",
    "read_saved",
    "record",
    "run",
]
