"""Orbax checkpoints of an experiment between chunks (never inside jit, never pickle).

A checkpoint is one dict of numpy arrays and nested dicts of them, saved with orbax's StandardSave under
`<directory>/<step>/` (orbax writes to a temporary directory and renames it, so a kill mid-save leaves the
previous checkpoint). Pytrees whose structure orbax does not know (the RunnerState, flax params, optax
states) are stored as their flat list of leaves, `{"leaf_00000": ..., ...}`, and rebuilt with the treedef
of a template (the freshly built trainer's `jax.eval_shape`), checking every leaf's shape and dtype.
Orbax refuses zero-size arrays (the maze without background agents has int32[B, 0, 2] positions): those
leaves are left out and rebuilt empty from the template.
"""

from __future__ import annotations

from pathlib import Path

import jax
import numpy as np
import orbax.checkpoint as ocp

MAX_TO_KEEP = 2  # the latest checkpoint and the one before it


def flatten(tree) -> dict[str, np.ndarray]:
    """A pytree's non-empty leaves as {"leaf_00000": np.ndarray, ...}, named by their jax.tree position."""
    leaves = [np.asarray(leaf) for leaf in jax.tree.leaves(tree)]
    return {f"leaf_{index:05d}": leaf for index, leaf in enumerate(leaves) if leaf.size}


def unflatten(template, leaves: dict[str, np.ndarray], what: str = "checkpoint"):
    """Rebuild `template`'s structure from `flatten`'s dict; template leaves only give shapes and dtypes."""
    template_leaves, treedef = jax.tree.flatten(template)
    expected_names = {f"leaf_{index:05d}" for index, leaf in enumerate(template_leaves) if np.prod(leaf.shape)}
    if set(leaves) != expected_names:
        raise ValueError(
            f"{what} has {len(leaves)} arrays, the trainer built from the config {len(expected_names)} non-empty ones"
        )
    restored = []
    for index, expected in enumerate(template_leaves):
        name = f"leaf_{index:05d}"
        value = np.asarray(leaves[name]) if name in leaves else np.zeros(expected.shape, expected.dtype)
        if value.shape != tuple(expected.shape) or value.dtype != np.dtype(expected.dtype):
            raise ValueError(
                f"{what} array {index} is {value.dtype}{list(value.shape)}, the trainer expects "
                f"{np.dtype(expected.dtype)}{list(expected.shape)}"
            )
        restored.append(value)
    return jax.tree.unflatten(treedef, restored)


class Checkpointer:
    """Numbered checkpoints (the step is the number of chunks done) in one directory."""

    def __init__(self, directory: Path):
        self.directory = Path(directory).absolute()
        options = ocp.CheckpointManagerOptions(max_to_keep=MAX_TO_KEEP, enable_async_checkpointing=False, create=True)
        self.manager = ocp.CheckpointManager(self.directory, options=options)

    def latest_step(self) -> int | None:
        return self.manager.latest_step()

    def save(self, step: int, tree: dict) -> None:
        """Save `tree` (nested dicts of numpy arrays) as checkpoint `step`, synchronously."""
        self.manager.save(step, args=ocp.args.StandardSave(tree), force=True)
        self.manager.wait_until_finished()

    def restore(self, step: int | None = None) -> dict:
        """The tree saved as `step` (default: the latest), as nested dicts of numpy arrays."""
        step = self.latest_step() if step is None else step
        if step is None:
            raise FileNotFoundError(f"no checkpoint in {self.directory}")
        restored = self.manager.restore(step, args=ocp.args.StandardRestore())
        return jax.tree.map(np.asarray, restored)

    def close(self) -> None:
        self.manager.close()


def has_checkpoints(directory: Path) -> bool:
    """Whether `directory` holds any finished orbax checkpoint step (without creating it)."""
    directory = Path(directory)
    return directory.is_dir() and any(path.is_dir() and path.name.isdigit() for path in directory.iterdir())
