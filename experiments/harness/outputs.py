"""The run directory's files that every experiment writes the same way, from its config and `Progress`.

A config here is an experiment config (seeds, seed, name, algo, total_steps, train with batch_size and
updates_per_chunk); a chunk is `train.updates_per_chunk` updates, the unit of progress lines, validations
and checkpoints.
"""

from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path

import numpy as np

from experiments.harness import checkpointing, reporting
from experiments.harness.config_layers import ConfigError
from experiments.harness.progress import Progress


def open_run_dir(config, check_run_dir) -> Path:
    """`<out_dir>/<name>/` of a resolved config, guarded by `check_run_dir(config, run_dir)` (an existing run needs
    --resume and the same config), created, checked writable with its checkpoints/, with the config written to
    config.json."""
    run_dir = Path(config.out_dir) / config.name
    check_run_dir(config, run_dir)
    try:  # a read-only or misplaced directory found now, not at the first checkpoint after a chunk of training
        checkpointing.check_writable(run_dir)
        checkpointing.check_writable(run_dir / "checkpoints")
    except OSError as error:
        raise ConfigError(str(error)) from None
    reporting.write_json(dataclasses.asdict(config), run_dir / "config.json")
    return run_dir


def chunking(config) -> tuple[int, int]:
    """(env steps per seed per chunk, chunks): total_steps rounded up to whole chunks."""
    chunk_steps = config.train.batch_size * config.train.updates_per_chunk
    return chunk_steps, math.ceil(config.total_steps / chunk_steps)


def progress_line(
    progress: Progress, metrics: dict, num_chunks: int, chunk_steps: int, seconds: float, elapsed: float
) -> str:
    """One chunk's line: env steps per seed, training success (mean and min over seeds), losses, throughput."""
    success = metrics["success_rate"].mean(axis=1)  # (S,) this chunk's mean over its updates
    losses = " ".join(
        f"{name.removeprefix('loss_')} {metrics[name].mean():.3f}"
        for name in ("loss_total", "loss_nce", "loss_vq")
        if name in metrics
    )
    rate = chunk_steps * success.shape[0] / seconds
    return (
        f"chunk {progress.chunk}/{num_chunks}  steps {progress.chunk * chunk_steps:,}  success mean "
        f"{success.mean():.3f} min {success.min():.3f}  loss {losses}  {elapsed:.0f} s  {rate:,.0f} steps/s"
    )


def write_training_outputs(run_dir: Path, config, progress: Progress, title: str, policy: str = "greedy") -> None:
    """curves.npz/csv, eval.npz/csv and learning_curve.png from the progress so far."""
    batch_size = config.train.batch_size
    updates = np.arange(1, next(iter(progress.curves.values())).shape[1] + 1)
    index = {"update": updates, "env_steps": updates * batch_size}
    reporting.write_npz(index | progress.curves, run_dir / "curves.npz")
    reporting.write_per_seed_table(index, progress.curves, run_dir / "curves.csv")
    eval_updates = progress.eval_chunk * config.train.updates_per_chunk
    eval_index = {"chunk": progress.eval_chunk, "update": eval_updates, "env_steps": eval_updates * batch_size}
    reporting.write_npz(eval_index | progress.evals, run_dir / "eval.npz")
    reporting.write_per_seed_table(eval_index, progress.evals, run_dir / "eval.csv")
    reporting.plot_learning_curve(
        index["env_steps"],
        progress.curves["success_rate"],
        eval_index["env_steps"],
        progress.evals["success"],
        run_dir / "learning_curve.png",
        title=title,
        policy=policy,
    )


def write_final_metrics(run_dir: Path, config, summaries: list[dict], leading: tuple[str, ...]) -> dict:
    """final_metrics.npz/csv (one row per seed; the `leading` metrics first, the others in their order) and the
    across-seed statistics of every metric (reporting.across_seeds)."""
    names = [n for n in leading if n in summaries[0]] + [n for n in summaries[0] if n not in leading]
    final = {name: np.array([summary[name] for summary in summaries]) for name in names}
    reporting.write_npz({"seed": np.arange(config.seeds) + config.seed} | final, run_dir / "final_metrics.npz")
    rows = [[config.seed + i, *(final[name][i].item() for name in names)] for i in range(config.seeds)]
    reporting.write_csv(["seed", *names], rows, run_dir / "final_metrics.csv")
    return reporting.across_seeds(final, random_seed=config.seed)


def write_summary(
    run_dir: Path, config, progress: Progress, statistics: dict, began: float, split: str, **fields
) -> dict:
    """summary.json (the run, `fields`, the best checkpoints and the test statistics); prints the table."""
    seconds = time.perf_counter() - began
    summary = {
        "name": config.name,
        "algo": config.algo,
        **fields,
        "seeds": config.seeds,
        "env_steps_per_seed": progress.chunk * config.train.batch_size * config.train.updates_per_chunk,
        "chunks": progress.chunk,
        "wall_seconds": seconds,
        "best_chunk": progress.best_chunk.tolist(),
        "best_val_success": progress.best_score[:, 0].tolist(),
        "test": statistics,
    }
    reporting.write_json(summary, run_dir / "summary.json")
    print(f"{split}, best validation checkpoint per seed:")
    print(reporting.format_table(statistics))
    print(f"wrote {run_dir}/ in {seconds:.1f} s")
    return summary
