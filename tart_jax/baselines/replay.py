"""A circular replay buffer as a pytree: jittable, vmappable over seeds, one `lax.dynamic_update_slice` per add.

Our own small module rather than flashbax: the off-policy learners here need only uniform sampling of
single transitions from a fixed-capacity ring, added a batch of envs at a time inside `lax.scan`, and a
pytree of arrays that `jax.vmap` over seeds and orbax checkpoints handle as they are (flashbax's item buffer
does the same with a dependency and an extra state layer; nothing here needs its trajectory or prioritised
buffers).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class ReplayBuffer:
    """`data`: a pytree whose leaves have a leading capacity axis; `position` the next row written, `size` the
    rows filled (both int32 scalars)."""

    data: dict
    position: jax.Array
    size: jax.Array

    @property
    def capacity(self) -> int:
        return jax.tree.leaves(self.data)[0].shape[0]


def init(example, capacity: int) -> ReplayBuffer:
    """An empty buffer for items shaped like `example` (a pytree of arrays of one transition)."""
    if capacity < 1:
        raise ValueError(f"replay capacity must be >= 1, got {capacity}")
    data = jax.tree.map(lambda x: jnp.zeros((capacity, *jnp.shape(x)), jnp.asarray(x).dtype), example)
    return ReplayBuffer(data, jnp.int32(0), jnp.int32(0))


def add(buffer: ReplayBuffer, items) -> ReplayBuffer:
    """Append a batch of B transitions (leaves (B, ...)), overwriting the oldest rows once full.

    B must divide the capacity (checked at trace time), so a batch never wraps around the end and one
    `dynamic_update_slice` per leaf writes it.
    """
    batch = jax.tree.leaves(items)[0].shape[0]
    if buffer.capacity % batch:
        raise ValueError(f"replay capacity {buffer.capacity} must be a multiple of the add batch {batch}")
    data = jax.tree.map(
        lambda store, new: jax.lax.dynamic_update_slice_in_dim(store, new.astype(store.dtype), buffer.position, 0),
        buffer.data,
        items,
    )
    position = (buffer.position + batch) % buffer.capacity
    return ReplayBuffer(data, position, jnp.minimum(buffer.size + batch, buffer.capacity))


def sample(buffer: ReplayBuffer, key: jax.Array, batch_size: int):
    """`batch_size` transitions drawn uniformly with replacement from the filled rows (leaves (batch_size, ...))."""
    index = jax.random.randint(key, (batch_size,), 0, jnp.maximum(buffer.size, 1))
    return jax.tree.map(lambda x: x[index], buffer.data)
