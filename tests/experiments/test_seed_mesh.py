"""experiments.harness.seeds.SeedMesh: a restored state is placed as the mapped programs' own outputs are, so that
`--resume` calls the programs the uninterrupted run compiled (with the persistent cache: compiles nothing)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments.harness.seeds import SeedMesh, available_devices


@pytest.mark.timeout(120)
def test_a_restored_state_is_placed_like_the_programs_outputs_and_calls_the_same_program():
    mesh = SeedMesh(3, min(2, available_devices()))

    def init(key):  # an ordinary leaf and a zero-size one (the maze's empty background agents)
        return {"x": jax.random.normal(key, (4,)), "empty": jnp.zeros((5, 0, 2), jnp.int32)}

    def step(state):
        return {"x": state["x"] * 2.0, "empty": state["empty"] + 1}

    keys = np.stack([np.asarray(jax.random.PRNGKey(s)) for s in range(3)])
    fresh = mesh.map(init)(mesh.pad(keys))
    restored = mesh.place(mesh.pad(mesh.unpad(fresh)))  # as a checkpoint gives it back: numpy, unpadded
    assert jax.tree.map(lambda a: a.sharding, restored) == jax.tree.map(lambda a: a.sharding, fresh)
    program = mesh.map(step)
    assert program.lower(restored).as_text() == program.lower(fresh).as_text()
    np.testing.assert_array_equal(program(restored)["x"], program(fresh)["x"])
