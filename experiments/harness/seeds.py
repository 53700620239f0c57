"""Seeds spread over the local devices and vmapped within each: `jax.shard_map` over `jax.vmap`.

Every array of a per-seed pytree has the seed axis first. `SeedMesh(num_seeds, num_devices)` lays the
seeds along a one-axis mesh ("seed") of the first `num_devices` local devices (GPUs, TPU cores, or the
CPU host devices that `experiments/__init__.py` forces), so each device runs its block of seeds with no
communication. When num_seeds is not a multiple of the device count the seed axis is padded by repeating
the first seeds (the extra lanes recompute seeds 0, 1, ...) and `unpad` drops them again.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec


def available_devices() -> int:
    return len(jax.local_devices())


class SeedMesh:
    """The mesh of one experiment's seeds; see the module docstring."""

    def __init__(self, num_seeds: int, num_devices: int):
        if not 1 <= num_devices <= available_devices():
            raise ValueError(f"num_devices must be in [1, {available_devices()}] (local devices), got {num_devices}")
        self.num_seeds = num_seeds
        self.num_devices = num_devices
        self.padded_seeds = -(-num_seeds // num_devices) * num_devices
        self.mesh = Mesh(np.array(jax.local_devices()[:num_devices]), ("seed",))

    def map(self, function: Callable, num_args: int = 1, shared_args: int = 0) -> Callable:
        """jit(shard_map(vmap(function))): the first `num_args` arguments and every output have the (padded) seed
        axis first; the `shared_args` after them are the same for every seed (replicated, not vmapped).

        check_vma=False: the seeds never communicate, and the check trips on the maze's zero-width arrays
        (no background agents: int32[B, 0, 2] loses its varying-axis type in the scan carry).
        """
        spec = PartitionSpec("seed")
        in_specs = (spec,) * num_args + (PartitionSpec(),) * shared_args
        vmapped = jax.vmap(function, in_axes=(0,) * num_args + (None,) * shared_args)
        mapped = jax.shard_map(vmapped, mesh=self.mesh, in_specs=in_specs, out_specs=spec, check_vma=False)
        return jax.jit(mapped)

    def pad(self, tree):
        """(num_seeds, ...) host arrays -> (padded_seeds, ...), the extra rows repeating the first seeds."""
        rows = np.arange(self.padded_seeds) % self.num_seeds
        return jax.tree.map(lambda x: np.asarray(x)[rows], tree)

    def place(self, tree):
        """(padded_seeds, ...) host arrays -> device arrays placed as `map`'s outputs are: a restored state then calls
        the programs a fresh one compiled (host arrays compiled them again: ~18 CPU-s for a tiny TART run's update
        chunk on `--resume`, which the persistent compilation cache could not serve)."""
        split, replicated = NamedSharding(self.mesh, PartitionSpec("seed")), NamedSharding(self.mesh, PartitionSpec())
        # XLA returns a zero-size output (the maze's empty background agents) replicated, not split
        return jax.tree.map(lambda x: jax.device_put(x, split if np.size(x) else replicated), tree)

    def unpad(self, tree):
        """(padded_seeds, ...) device arrays -> (num_seeds, ...) numpy arrays on the host."""
        return jax.tree.map(lambda x: np.asarray(x)[: self.num_seeds], jax.device_get(tree))


def seed_keys(config, stream: int | None) -> np.ndarray:
    """(S, 2) keys of an experiment config: PRNGKey(seed + i) for training (stream None or 0), folded with `stream`
    for evaluations."""
    keys = [jax.random.PRNGKey(config.seed + i) for i in range(config.seeds)]
    if stream:
        keys = [jax.random.fold_in(key, stream) for key in keys]
    return np.stack([np.asarray(key) for key in keys])
