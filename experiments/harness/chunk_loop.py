"""The host loop every experiment runs (experiments.maze on device, experiments.aircombat on the host driver):
chunks until the budget, a progress line each (elapsed time, an ETA, env steps/s), then every `eval_every` chunks
and at the end a validation, a checkpoint and the training outputs. What a chunk and a validation are is the
experiment's; the order, the checks and what is written are here, once.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable
from pathlib import Path

from experiments.harness import config_layers, outputs
from experiments.harness.progress import Progress, check_finite


def format_seconds(seconds: float) -> str:
    """7 s, 3m05s, 1h02m (a progress line's width stays short)."""
    seconds = max(0, round(seconds))
    if seconds < 60:
        return f"{seconds} s"
    if seconds < 3600:
        return f"{seconds // 60}m{seconds % 60:02d}s"
    return f"{seconds // 3600}h{seconds % 3600 // 60:02d}m"


def eta(chunk_seconds: list[float], chunks_left: int) -> float:
    """Seconds until the last chunk ends: the median chunk of this session times the chunks left; the first chunk
    (it compiles) counts only while it is the only one."""
    steady = chunk_seconds[1:] or chunk_seconds
    return statistics.median(steady) * chunks_left


def run_chunks(
    config,
    progress: Progress,
    checkpointer,
    state,
    run_chunk: Callable,
    validate: Callable,
    title: str,
    began: float,
    time_metric: str = "time_to_goal",
):
    """Train from `progress.chunk` to the config's last chunk; returns the last state.

    run_chunk(state) -> (state, metrics {name: (S, updates_per_chunk) numpy}): one chunk of training.
    validate(state) -> (host state (real seeds, numpy), one validation summary per seed): what is checkpointed and
    the validation that picks each seed's best params (ties in success go to the lower `time_metric`).
    A non-finite loss stops the run before anything of its chunk is saved (`progress.check_finite`).
    """
    run_dir = Path(config.out_dir) / config.name
    chunk_steps, num_chunks = outputs.chunking(config)
    policy = f"{config_layers.evaluation_policy(config)} policy"
    chunk_seconds: list[float] = []
    while progress.chunk < num_chunks:
        chunk_began = time.perf_counter()
        state, metrics = run_chunk(state)
        check_finite(metrics, progress.chunk * config.train.updates_per_chunk)
        progress.add_chunk(metrics)
        chunk_seconds.append(time.perf_counter() - chunk_began)
        line = outputs.progress_line(
            progress, metrics, num_chunks, chunk_steps, chunk_seconds[-1], time.perf_counter() - began
        )
        left = num_chunks - progress.chunk
        suffix = f"  ETA {format_seconds(eta(chunk_seconds, left))}" if left else ""
        print(line + suffix + (" (compiling)" if len(chunk_seconds) == 1 else ""))
        if progress.chunk % config.eval_every == 0 or progress.chunk == num_chunks:
            host_state, summaries = validate(state)
            better = progress.add_validation(summaries, host_state.params, time_metric=time_metric)
            progress.save(checkpointer, host_state)
            outputs.write_training_outputs(run_dir, config, progress, title, policy=policy)
            marks = " ".join(f"{s['success']:.2f}{'*' if b else ''}" for s, b in zip(summaries, better, strict=True))
            print(f"  val success per seed {marks} (* new best), checkpoint {progress.chunk}")
    return state
