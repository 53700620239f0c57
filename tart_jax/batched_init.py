"""Parameter init with the random bits of every parameter drawn in one batch: the same values, a third the compile.

Why: XLA:CPU compiles each `jax.random` draw of a flax `init` into its own Threefry loop, and a trainer's init draws
one per parameter. For TART's agent (43 parameters) that is ~8 of the ~11 CPU-s its init takes to compile, paid by
every new config (every test, every sweep cell, every run's first chunk), while the draws themselves take
milliseconds. `batched_draws(init)` returns an init that gives bit-for-bit the same parameters with one Threefry call
for all of them (compile ~3.5 CPU-s on the 2-core machine).

How: Threefry is counter-based (jax's default `jax_threefry_partitionable` layout), so element i of a draw of shape S
from key k is hash(k, i) whatever S is: the bits of every parameter can be computed in one hash over the
concatenated counters, each element with its parameter's key. `init` is traced twice. The first trace records each
draw the initializers make (`jax.random.truncated_normal`, `normal`, `uniform`, as jax's and flax's initializers
call them through `jax._src.random`) and returns zeros, which XLA drops with the rest of that trace; then the
recorded keys' bits are hashed in one batch; the second trace hands each draw its value, computed by jax's own
function of the same name and shape on those bits (a key of an identity PRNG whose "random bits" are the bits), so
the floating-point steps are jax's, in the same shapes as before. Draws this module cannot batch bit-for-bit (typed
keys of another PRNG, traced bounds, another dtype, the non-partitionable layout) are made as before.

The swap of those three functions lasts only while `init` is traced, under a lock; `tests/tart/test_batched_init.py`
checks the values against the plain init of every trainer, vmapped too.
"""

from __future__ import annotations

import contextlib
import functools
import math
import threading
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax._src.random as jax_random  # the module jax's and flax's initializers call their draws through
import jax.numpy as jnp
import numpy as np
from jax.extend.random import define_prng_impl, threefry2x32_p

__all__ = ["batched_draws"]

DRAWS = ("truncated_normal", "normal", "uniform")
_ORIGINAL = {name: getattr(jax_random, name) for name in DRAWS}
_SWAP = threading.RLock()  # one swap at a time; a draw from any other thread goes to jax's own function


class Draw(NamedTuple):
    """One recorded draw: which function, its arguments but the key, the key's (2,) uint32 data."""

    name: str
    args: tuple
    shape: tuple
    key: jax.Array


def _arguments(name: str, args: tuple, kwargs: dict):
    """(args after the key as positional, shape) of a draw this module batches, or None for one it does not."""
    if kwargs.pop("out_sharding", None) is not None:
        return None
    if name == "truncated_normal":
        names, defaults = ("lower", "upper", "shape", "dtype"), (None, None, None, None)
    elif name == "normal":
        names, defaults = ("shape", "dtype"), ((), None)
    else:
        names, defaults = ("shape", "dtype", "minval", "maxval"), ((), None, 0.0, 1.0)
    if len(args) > len(names) or set(kwargs) - set(names):
        return None
    values = dict(zip(names, defaults, strict=True)) | dict(zip(names, args, strict=False)) | kwargs
    bounds = [values[n] for n in ("lower", "upper", "minval", "maxval") if n in values]
    if values["shape"] is None or not all(isinstance(b, (int, float)) and not isinstance(b, bool) for b in bounds):
        return None  # a shape from the bounds' broadcast, or bounds that are arrays: drawn as before
    dtype = jnp.dtype(float if values["dtype"] is None else values["dtype"])
    if dtype != jnp.float32:
        return None
    values["dtype"] = dtype
    return tuple(values[n] for n in names), tuple(values["shape"])


def _key_data(key) -> jax.Array | None:
    """The (2,) uint32 Threefry key data of `key`, or None where the counter layout is not the one batched here."""
    if not jax.config.jax_threefry_partitionable:
        return None
    if jax.dtypes.issubdtype(jnp.asarray(key).dtype, jax.dtypes.prng_key):
        if "threefry2x32" not in str(jax.random.key_impl(key)):
            return None
        key = jax.random.key_data(key)
    elif jax.config.jax_default_prng_impl != "threefry2x32":
        return None
    key = jnp.asarray(key)
    return key if key.shape == (2,) and key.dtype == jnp.uint32 else None


@functools.cache
def _bits_impl(size: int):
    """A PRNG whose key is `size` uint32 random bits and whose draw of `size` bits returns them."""

    def unsupported(*_):
        raise NotImplementedError("a key of precomputed bits is only drawn from, once")

    return define_prng_impl(
        key_shape=(size,),
        seed=unsupported,
        split=unsupported,
        fold_in=unsupported,
        random_bits=lambda bits, bit_width, shape: bits.reshape(shape),
        name=f"precomputed_bits_{size}",
    )


def _values(draws: list[Draw]) -> list[jax.Array]:
    """Each draw's value: one Threefry hash over all draws' counters, then jax's function on each draw's bits."""
    sizes = [math.prod(draw.shape) for draw in draws]
    keys = [jnp.broadcast_to(draw.key, (n, 2)) for draw, n in zip(draws, sizes, strict=True)]
    k1, k2 = jnp.concatenate(keys).T  # each element's key
    counts = np.concatenate([np.arange(n, dtype=np.uint32) for n in sizes])  # element i of a draw: counter (0, i)
    high, low = threefry2x32_p.bind(k1, k2, jnp.zeros_like(counts), jnp.asarray(counts))
    bits = high ^ low  # the 32-bit draw of the partitionable layout
    offsets = np.cumsum([0, *sizes])
    return [
        _ORIGINAL[d.name](jax.random.wrap_key_data(bits[start:stop], impl=_bits_impl(stop - start)), *d.args)
        for d, start, stop in zip(draws, offsets[:-1], offsets[1:], strict=True)
    ]


@contextlib.contextmanager
def _draws_replaced(make: Callable[[str], Callable]):
    with _SWAP:
        owner = threading.get_ident()
        for name in DRAWS:
            swapped, original = make(name), _ORIGINAL[name]
            setattr(
                jax_random,
                name,
                lambda *a, _s=swapped, _o=original, **k: (_s if threading.get_ident() == owner else _o)(*a, **k),
            )
        try:
            yield
        finally:
            for name in DRAWS:
                setattr(jax_random, name, _ORIGINAL[name])


def batched_draws(init: Callable) -> Callable:
    """`init` (a flax `Module.init`, or any function whose random draws are initializers') with the random bits of all
    its parameters drawn in one batch: the same values, bit for bit, a much smaller program. Trace it (jit, vmap)."""

    @functools.wraps(init)
    def batched(*args, **kwargs):
        recorded: list[Draw | None] = []  # None: a draw made as before

        def record(name):
            def draw(key, *draw_args, **draw_kwargs):
                parsed, data = _arguments(name, draw_args, dict(draw_kwargs)), _key_data(key)
                if parsed is None or data is None:
                    recorded.append(None)
                    return _ORIGINAL[name](key, *draw_args, **draw_kwargs)
                recorded.append(Draw(name, *parsed, data))
                return jnp.zeros(parsed[1], jnp.float32)

            return draw

        with _draws_replaced(record):
            init(*args, **kwargs)
        batch = [draw for draw in recorded if draw is not None]
        values = iter(_values(batch) if batch else ())
        plan = iter(recorded)

        def replay(name):
            def draw(key, *draw_args, **draw_kwargs):
                expected = next(plan, "none")
                if expected is None:
                    return _ORIGINAL[name](key, *draw_args, **draw_kwargs)
                parsed = _arguments(name, draw_args, dict(draw_kwargs))
                if expected == "none" or parsed is None or (expected.name, expected.shape) != (name, parsed[1]):
                    raise RuntimeError(f"batched_draws: {init} drew differently on its second trace ({name})")
                return next(values)

            return draw

        with _draws_replaced(replay):
            return init(*args, **kwargs)

    return batched
