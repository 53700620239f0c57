"""The air-combat experiment (`python -m experiments.aircombat`): its config and presets (config.py), a run's host
trainer, evaluation and a saved run loaded back (session.py, the library part experiments.modes and
experiments.opponent use), the test replays (replays.py), the training run and its command line (training.py,
whose docstring is the `--help` text) and the scripted-episode demo (demo.py).

Its API, re-exported below, is the maze's counterpart (experiments/maze/__init__.py: the sweep calls `run`; a test
patches `experiments.aircombat.training`, where `run` looks its functions up).
"""

from experiments.aircombat.config import (
    PRESETS,
    RESUMABLE_FIELDS,
    AirCombatConfig,
    check_run_dir,
    preset_config,
    resolve,
)
from experiments.aircombat.replays import pick_replays, same_episode, write_replays
from experiments.aircombat.session import (
    TEST_POOL,
    VALIDATION_POOL,
    HostSession,
    PPOState,
    evaluate_seeds,
    initial_memory,
    load_run,
    make_session,
    target_scenario,
    with_horizon,
)
from experiments.aircombat.training import (
    LEADING_METRICS,
    StagedHostEnv,
    main,
    parse_args,
    run,
    stage_at,
    stages,
    train_chunks,
)

__all__ = [
    "LEADING_METRICS",
    "PRESETS",
    "RESUMABLE_FIELDS",
    "TEST_POOL",
    "VALIDATION_POOL",
    "AirCombatConfig",
    "HostSession",
    "PPOState",
    "StagedHostEnv",
    "check_run_dir",
    "evaluate_seeds",
    "initial_memory",
    "load_run",
    "main",
    "make_session",
    "parse_args",
    "pick_replays",
    "preset_config",
    "resolve",
    "run",
    "same_episode",
    "stage_at",
    "stages",
    "target_scenario",
    "train_chunks",
    "with_horizon",
    "write_replays",
]
