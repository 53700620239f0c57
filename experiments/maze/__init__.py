"""The maze experiment (`python -m experiments.maze`): its config and presets (config.py), the training run and its
command line (training.py, whose docstring is the `--help` text) and the environment demo (demo.py).

The names below are the experiment's API (the sweep resolves `experiments.maze` and calls its `run`). They are
re-exported: to replace a function that `run` calls (a test's monkeypatch), patch `experiments.maze.training`,
where it is looked up.
"""

from experiments.maze.config import (
    PRESETS,
    RESUMABLE_FIELDS,
    ExperimentConfig,
    check_run_dir,
    preset_config,
    resolve,
    resolve_offpolicy,
    resolve_train,
)
from experiments.maze.training import (
    EXCLUDED_METRICS,
    LEADING_METRICS,
    Trainer,
    build_trainer,
    evaluate_seeds,
    main,
    parse_args,
    render_resolved_blockage,
    run,
    train_chunks,
    write_final_outputs,
)

__all__ = [
    "EXCLUDED_METRICS",
    "LEADING_METRICS",
    "PRESETS",
    "RESUMABLE_FIELDS",
    "ExperimentConfig",
    "Trainer",
    "build_trainer",
    "check_run_dir",
    "evaluate_seeds",
    "main",
    "parse_args",
    "preset_config",
    "render_resolved_blockage",
    "resolve",
    "resolve_offpolicy",
    "resolve_train",
    "run",
    "train_chunks",
    "write_final_outputs",
]
