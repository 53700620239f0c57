"""Host-side helpers of the experiment entry points: atomic file writes, per-seed tables as CSV, statistics
across seeds (rliable), the printed summary table and the pictures. Pure numpy/matplotlib, no JAX.

Every file is written atomically: to a temporary file in the target's directory, then `os.replace`d onto
the target, so a run killed mid-write leaves the previous version, never a torn file.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import math
import os
import tempfile
import warnings
from collections.abc import Iterator
from pathlib import Path

import numpy as np

CI_SIZE = 0.95  # coverage of the bootstrap confidence intervals
BOOTSTRAP_REPS = 2000  # stratified bootstrap resamples (rliable's default 50,000 takes seconds per metric)


_UMASK = os.umask(0)
os.umask(_UMASK)


@contextlib.contextmanager
def atomic_open(path: Path, mode: str = "w") -> Iterator[io.IOBase]:
    """Open a temporary file beside `path` for writing; on success it replaces `path`."""
    path = Path(path)
    handle, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(handle, mode) as file:
            yield file
        os.chmod(temporary, 0o666 & ~_UMASK)  # mkstemp's 0600 -> what open() would have given
        os.replace(temporary, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.remove(temporary)
        raise


def write_json(data: dict, path: Path) -> Path:
    with atomic_open(path) as file:
        json.dump(data, file, indent=2, default=str)
    return Path(path)


def write_npz(arrays: dict[str, np.ndarray], path: Path) -> Path:
    with atomic_open(path, "wb") as file:
        np.savez(file, **arrays)
    return Path(path)


def write_csv(header: list[str], rows: list[list], path: Path) -> Path:
    with atomic_open(path) as file:
        writer = csv.writer(file)
        writer.writerow(header)
        writer.writerows(rows)
    return Path(path)


def write_per_seed_table(index: dict[str, np.ndarray], values: dict[str, np.ndarray], path: Path) -> Path:
    """CSV in long form, one row per (seed, index position): seed, the index columns, then every value.

    index: name -> (N,) columns shared by all seeds (e.g. update, env_steps); values: name -> (S, N).
    """
    names = list(values)
    num_seeds, length = next(iter(values.values())).shape
    rows = []
    for seed in range(num_seeds):
        for position in range(length):
            row = [seed, *(index[name][position].item() for name in index)]
            rows.append(row + [values[name][seed, position].item() for name in names])
    return write_csv(["seed", *index, *names], rows, path)


def wilson(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """The Wilson score interval of a binomial rate (95 % by default); (nan, nan) for no trials."""
    if n == 0:
        return math.nan, math.nan
    p = successes / n
    centre, half = p + z * z / (2 * n), z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return (centre - half) / (1 + z * z / n), (centre + half) / (1 + z * z / n)


def across_seeds(scores: dict[str, np.ndarray], random_seed: int = 0) -> dict[str, dict]:
    """Per metric of (S,) per-seed scores: mean, std (ddof 1), IQM and the 95 % stratified bootstrap CI of the
    IQM (rliable, percentile method, all metrics in one bootstrap call). With one seed std = 0 and CI = [x, x].
    """
    names = list(scores)
    matrix = np.stack([np.asarray(scores[name], np.float64) for name in names], axis=1)  # (S, metrics)
    partial = [name for j, name in enumerate(names) if not np.isfinite(matrix[:, j]).all()]
    if partial:
        # a metric undefined for some seeds (NaN: e.g. the optimality ratio of a seed without a success) gets its
        # statistics over the seeds where it is defined, and "seeds" says how many
        complete = {name: scores[name] for name in names if name not in partial}
        statistics = across_seeds(complete, random_seed) if complete else {}
        for name in partial:
            values = np.asarray(scores[name], np.float64)
            defined = values[np.isfinite(values)]
            if defined.size:
                statistics[name] = {**across_seeds({name: defined}, random_seed)[name], "per_seed": values.tolist()}
            else:
                nan = float("nan")
                statistics[name] = {
                    "mean": nan,
                    "std": nan,
                    "iqm": nan,
                    "ci_low": nan,
                    "ci_high": nan,
                    "per_seed": values.tolist(),
                }
            statistics[name]["seeds"] = int(defined.size)
        return {name: statistics[name] for name in names}
    iqm = _column_iqm(matrix)
    if matrix.shape[0] >= 2:
        from rliable import library as rly  # imported here: rliable pulls in pandas and arch (~5 s)

        with warnings.catch_warnings():  # arch's notice that RandomState is deprecated
            warnings.simplefilter("ignore", FutureWarning)
            _, intervals = rly.get_interval_estimates(
                {"run": matrix},
                _column_iqm,
                reps=BOOTSTRAP_REPS,
                confidence_interval_size=CI_SIZE,
                random_state=np.random.RandomState(random_seed),
            )
        low, high = intervals["run"]
    else:
        low, high = iqm, iqm
    std = matrix.std(axis=0, ddof=1) if matrix.shape[0] >= 2 else np.zeros(len(names))
    return {
        name: {
            "mean": float(matrix[:, j].mean()),
            "std": float(std[j]),
            "iqm": float(iqm[j]),
            "ci_low": float(low[j]),
            "ci_high": float(high[j]),
            "per_seed": matrix[:, j].tolist(),
        }
        for j, name in enumerate(names)
    }


def _column_iqm(matrix: np.ndarray) -> np.ndarray:
    """The IQM of each column of (runs, metrics): rliable's `metrics.aggregate_iqm` (scipy's 25 % trim_mean)
    of every column, in one vectorized call (the bootstrap calls it 2000 times)."""
    import scipy.stats  # here: 0.7 s of every experiment process's imports, used only by the statistics

    return np.atleast_1d(scipy.stats.trim_mean(matrix, proportiontocut=0.25, axis=0))


def format_table(statistics: dict[str, dict]) -> str:
    """The summary table: one row per metric with mean +- std, IQM and its 95 % CI."""
    width = max([20, *map(len, statistics)])
    header = f"{'metric':<{width}} {'mean':>9} {'std':>8} {'IQM':>9} {'IQM 95% CI':>21}"
    lines = [header, "-" * len(header)]
    for name, stat in statistics.items():
        interval = f"[{stat['ci_low']:.3f}, {stat['ci_high']:.3f}]"
        lines.append(f"{name:<{width}} {stat['mean']:>9.3f} {stat['std']:>8.3f} {stat['iqm']:>9.3f} {interval:>21}")
    return "\n".join(lines)


def plot_learning_curve(
    env_steps: np.ndarray,
    train_success: np.ndarray,
    eval_steps: np.ndarray,
    val_success: np.ndarray,
    path: Path,
    title: str = "",
    policy: str = "greedy",
) -> Path:
    """Training success (rollouts, (S, U) against (U,) env steps) and validation success (`policy`, (S, E) against
    (E,)): thin lines per seed, a thick line for the mean, side by side. Written atomically as PNG."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot, ticker

    figure, axes = pyplot.subplots(1, 2, figsize=(10, 3.8), sharey=True)
    panels = (
        (axes[0], env_steps, train_success, "training success (rollouts)", "tab:blue", None),
        (
            axes[1],
            eval_steps,
            val_success,
            f"validation success ({policy}; picks the best checkpoint)",
            "tab:green",
            "o",
        ),
    )
    for ax, steps, success, label, color, marker in panels:
        for seed_curve in success:
            ax.plot(steps, seed_curve, color=color, alpha=0.3, linewidth=0.8, marker=marker, markersize=2)
        ax.plot(steps, success.mean(axis=0), color=color, linewidth=2.0, marker=marker, label=f"mean of {len(success)}")
        ax.set_title(label, fontsize=9)
        ax.set_xlabel("env steps per seed")
        ax.xaxis.set_major_formatter(ticker.EngFormatter(sep=""))  # 50k, 1.5M
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
        ax.legend(loc="lower right", fontsize=8)
    axes[0].set_ylabel("success rate")
    figure.suptitle(title, fontsize=10)
    figure.tight_layout()
    with atomic_open(Path(path), "wb") as file:
        figure.savefig(file, format="png", dpi=120)
    pyplot.close(figure)
    return Path(path)
