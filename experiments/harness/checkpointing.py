"""Orbax checkpoints of an experiment between chunks (never inside jit, never pickle).

A checkpoint is one dict of numpy arrays and nested dicts of them, saved with orbax's StandardSave under
`<directory>/<step>/` (orbax writes to a temporary directory and renames it, so a kill mid-save leaves the
previous checkpoint). Pytrees whose structure orbax does not know (the RunnerState, flax params, optax
states) are stored as their flat list of leaves, `{"leaf_00000": ..., ...}`, and rebuilt with the treedef
of a template (the freshly built trainer's `jax.eval_shape`), checking every leaf's shape and dtype.
A checkpoint that does not restore (a file truncated by a full disk or a kill outside orbax's rename) is moved to
`<directory>.unrestorable/<step>` by `latest_restorable_step`, which falls back to the newest one that restores,
so `--resume` continues from the checkpoint before it instead of failing in orbax.
Orbax refuses zero-size arrays (the maze without background agents has int32[B, 0, 2] positions): those
leaves are left out and rebuilt empty from the template.

**Integrity**: every checkpoint carries the SHA-256 of its arrays (`integrity/sha256`: every array's path, dtype,
shape and bytes, in the tree's order), recomputed on restore. A byte changed on disk after the save (a flipped bit,
a garbled block: orbax itself restores such a file without a word) fails it with `CorruptCheckpointError`, and the
checkpoint is treated as one that does not restore. Checkpoints written before the checksum (no `integrity`)
restore unchecked. Only a failure to restore moves a checkpoint aside (not a passing MemoryError), and only where
the caller allows it (`move_aside=False` for the analysis commands, which never change a run's checkpoints).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import jax
import numpy as np
import orbax.checkpoint as ocp

MAX_TO_KEEP = 2  # the latest checkpoint and the one before it
INTEGRITY, IDENTITY = "integrity", "identity"
# config fields added after runs were saved, each with the value that computes what those runs computed: a saved
# config or checkpoint identity without one is read with it, so a run from before the field still resumes
ADDED_FIELDS = {"train.entropy_steps_discrete": "all", "train.advantage_norm": "minibatch"}


def with_added_fields(saved: dict, wanted: dict) -> dict:
    """`saved` with the ADDED_FIELDS it lacks that `wanted` has, at the values the older runs computed with."""
    return {**{key: value for key, value in ADDED_FIELDS.items() if key in wanted}, **saved}


class CorruptCheckpointError(ValueError):
    """A checkpoint whose arrays differ from what was saved (its checksum fails)."""


class RunMismatchError(ValueError):
    """A checkpoint of another run than the one restoring it (its stored identity differs): never moved aside."""


class NoRestorableCheckpointError(RuntimeError):
    """`--resume` of a run whose every checkpoint failed to restore: it is not started over on its own."""


def resume_step(checkpointer: Checkpointer, resume: bool, restart: bool) -> int | None:
    """The step a run continues from: None for a new run (no `resume`, or `resume` of a run with no checkpoint yet,
    or `restart`). A `resume` whose checkpoints all fail to restore raises NoRestorableCheckpointError naming them,
    unless `restart`: starting over from chunk 0 would rewrite the run's curves and numbers."""
    if not resume:
        return None
    step = checkpointer.latest_restorable_step()
    if step is None and checkpointer.unrestorable and not restart:
        failed = "; ".join(f"{s}: {reason}" for s, reason in checkpointer.unrestorable)
        raise NoRestorableCheckpointError(
            f"no checkpoint in {checkpointer.directory} restores ({failed}); nothing was trained. Pass --restart "
            "to start this run over from chunk 0 (its curves and numbers are rewritten)"
        )
    return step


def digest(tree: dict) -> np.ndarray:
    """uint8[32]: the SHA-256 of every array of `tree` (path, dtype, shape, bytes) in jax's tree order."""
    sha = hashlib.sha256()
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        array = np.ascontiguousarray(np.asarray(leaf))
        sha.update(f"{jax.tree_util.keystr(path)}|{array.dtype.str}|{array.shape}|".encode())
        sha.update(array.tobytes())
    return np.frombuffer(sha.digest(), np.uint8).copy()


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

    def __init__(self, directory: Path, identity: dict | None = None):
        """`identity` (JSON data: what the run computes, e.g. its config without the resumable fields) is stored
        with every checkpoint, and a checkpoint whose stored identity differs is refused on restore
        (RunMismatchError, naming the fields that differ); None stores and checks none (the analysis commands)."""
        self.directory = Path(directory).absolute()
        # the identity as the checkpoint stores it (sorted JSON), and as it reads back for the comparison
        self._identity_json = None if identity is None else json.dumps(identity, sort_keys=True, default=str)
        options = ocp.CheckpointManagerOptions(max_to_keep=MAX_TO_KEEP, enable_async_checkpointing=False, create=True)
        self.manager = ocp.CheckpointManager(self.directory, options=options)
        self._restored = None  # (step, tree) that latest_restorable_step restored, so restore() does not repeat it
        self.unrestorable: list[tuple[int, str]] = []  # (step, error) of the last latest_restorable_step

    def latest_step(self) -> int | None:
        return self.manager.latest_step()

    def latest_restorable_step(self, move_aside: bool = True) -> int | None:
        """The newest step that restores (None: none does); newer ones that do not are named on stderr and, with
        `move_aside`, moved to `<directory>.unrestorable/` (kept for a look, out of orbax's way: the run saves their
        steps again). `self.unrestorable` lists the steps that failed, with their errors."""
        self.unrestorable = []
        for step in sorted(self.manager.all_steps(), reverse=True):
            try:
                self._restored = (step, self.restore(step))
                return step
            except (MemoryError, RunMismatchError):  # not a broken checkpoint: never move a readable one aside
                raise
            except Exception as error:  # orbax / tensorstore raise ValueError, JSONDecodeError, OSError, ...
                first_line = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
                reason = f"{type(error).__name__}: {first_line[:200]}"
                self.unrestorable.append((step, reason))
                where = "left in place"
                if move_aside:
                    aside = self.directory.with_name(self.directory.name + ".unrestorable") / f"{step}-{time.time_ns()}"
                    aside.parent.mkdir(parents=True, exist_ok=True)
                    shutil.move(self.directory / str(step), aside)
                    self.manager.reload()
                    where = f"moved to {aside}"
                print(
                    f"checkpoint {step} in {self.directory} does not restore ({reason}); {where}, trying the one "
                    "before it",
                    file=sys.stderr,
                )
        return None

    def save(self, step: int, tree: dict) -> None:
        """Save `tree` (nested dicts of numpy arrays) as checkpoint `step`, synchronously, with its checksum."""
        for key in (INTEGRITY, IDENTITY):
            if key in tree:
                raise ValueError(f"a checkpoint tree may not have the reserved key {key!r}")
        if self._identity_json is not None:
            text = self._identity_json.encode()
            tree = {**tree, IDENTITY: {"json": np.frombuffer(text, np.uint8).copy()}}
        tree = {**tree, INTEGRITY: {"sha256": digest(tree)}}
        self._restored = None  # a newer checkpoint from now on: restore() defaults to the latest again
        self.manager.save(step, args=ocp.args.StandardSave(tree), force=True)
        self.manager.wait_until_finished()

    def restore(self, step: int | None = None) -> dict:
        """The tree saved as `step` (default: the one `latest_restorable_step` found, else the latest), as nested dicts
        of numpy arrays."""
        if step is None:
            step = self._restored[0] if self._restored is not None else self.latest_step()
        if step is None:
            raise FileNotFoundError(f"no checkpoint in {self.directory}")
        if self._restored is not None and self._restored[0] == step:
            return self._restored[1]
        restored = jax.tree.map(np.asarray, self.manager.restore(step, args=ocp.args.StandardRestore()))
        integrity = restored.pop(INTEGRITY, None)
        if integrity is not None and not np.array_equal(np.asarray(integrity["sha256"]), digest(restored)):
            raise CorruptCheckpointError(
                f"checkpoint {step} in {self.directory} fails its checksum: its data changed on disk after it was saved"
            )
        stored = restored.pop(IDENTITY, None)
        if stored is not None and self._identity_json is not None:
            wanted = json.loads(self._identity_json)
            saved = with_added_fields(json.loads(np.asarray(stored["json"], np.uint8).tobytes().decode()), wanted)
            differing = sorted(key for key in set(saved) | set(wanted) if saved.get(key) != wanted.get(key))
            if differing:
                shown = "; ".join(f"{key}: saved {saved.get(key)!r}, now {wanted.get(key)!r}" for key in differing[:5])
                raise RunMismatchError(
                    f"checkpoint {step} in {self.directory} belongs to another run ({shown}"
                    + (f"; {len(differing) - 5} more" if len(differing) > 5 else "")
                    + "): resume it with its own config, or start a new run with --name"
                )
        return restored

    def close(self) -> None:
        self.manager.close()


def has_checkpoints(directory: Path) -> bool:
    """Whether `directory` holds any finished orbax checkpoint step (without creating it)."""
    directory = Path(directory)
    return directory.is_dir() and any(path.is_dir() and path.name.isdigit() for path in directory.iterdir())


def check_writable(directory: Path) -> None:
    """PermissionError / NotADirectoryError naming `directory` (created if missing) unless a file can be written
    in it: found before training, not at the first save a chunk later."""
    directory = Path(directory)
    if directory.exists() and not directory.is_dir():
        raise NotADirectoryError(f"{directory} is not a directory: checkpoints cannot be saved there")
    try:
        directory.mkdir(parents=True, exist_ok=True)
        handle, probe = tempfile.mkstemp(dir=directory, prefix=".write-probe.")
        os.close(handle)
        os.remove(probe)
    except OSError as error:
        message = f"{directory} is not writable ({error.strerror}): checkpoints cannot be saved there"
        raise PermissionError(message) from None
