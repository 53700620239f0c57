"""Shapes, initializations and parameter counts of TART's networks on the maze's observations."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs_jax.maze as maze
from tart_jax import networks

pytestmark = pytest.mark.timeout(120)


def count(params) -> int:
    return sum(int(np.prod(leaf.shape)) for leaf in jax.tree.leaves(params))


def maze_batch(batch: int = 6):
    env, params = maze.make("easy")
    obs, _ = jax.jit(jax.vmap(env.reset, (0, None)))(jax.random.split(jax.random.PRNGKey(0), batch), params)
    return obs


def test_state_encoder_on_maze_observations_keeps_leading_axes():
    obs = maze_batch()
    encoder = networks.StateEncoder(channels=8, num_blocks=1, state_dim=32)
    local = jnp.stack([obs["local"], obs["local"]])  # (2, 6, 2, 11, 11): time x batch
    vector = jnp.stack([obs["vector"], obs["vector"]])
    variables = jax.jit(encoder.init)(jax.random.PRNGKey(0), (local,), (vector,))
    z = jax.jit(encoder.apply)(variables, (local,), (vector,))
    assert z.shape == (2, 6, 32) and bool(jnp.isfinite(z).all())
    np.testing.assert_allclose(z[0], z[1], rtol=1e-6)


def test_state_encoder_from_vectors_alone_and_from_two_grids():
    vectors = (jnp.ones((3, 5, 7)), jnp.zeros((3, 5, 2)))  # two vector fields, concatenated into one MLP input
    encoder = networks.StateEncoder(channels=4, num_blocks=0, state_dim=16)
    variables = encoder.init(jax.random.PRNGKey(0), (), vectors)
    assert encoder.apply(variables, (), vectors).shape == (3, 5, 16)
    assert set(variables["params"]) == {"Dense_0", "Dense_1"}  # no conv torso without a grid
    assert variables["params"]["Dense_0"]["kernel"].shape == (9, encoder.vector_hidden)
    grids = (jnp.ones((6, 2, 5, 5)), jnp.ones((6, 3, 4, 4)))
    variables = encoder.init(jax.random.PRNGKey(0), grids, ())
    assert encoder.apply(variables, grids, ()).shape == (6, 16)
    assert {"Conv_0", "Conv_1", "Dense_0"} == set(variables["params"])  # one conv torso per grid, no vector MLP


def test_the_paper_sized_encoder_has_about_five_million_parameters():
    # Learn-to-Follow's Follower: 64 channels, 8 residual blocks, a 512-wide dense layer (~5M with its GRU)
    obs = maze_batch(1)
    encoder = networks.StateEncoder(channels=64, num_blocks=8, state_dim=512)
    variables = jax.eval_shape(encoder.init, jax.random.PRNGKey(0), (obs["local"],), (obs["vector"],))
    assert 4.5e6 < count(variables) < 5.5e6


def test_projectors_similarity_and_codebook_shapes():
    key = jax.random.PRNGKey(0)
    z_history, u_d, u_future = jnp.ones((5, 4, 32)), jnp.ones((5, 16)), jnp.ones((5, 4, 16))
    context = networks.ContextProjector(code_dim=24)
    h = context.apply(context.init(key, z_history, u_d), z_history, u_d)
    future = networks.FutureProjector(code_dim=24)
    p = future.apply(future.init(key, u_future), u_future)
    assert h.shape == p.shape == (5, 24)
    similarity = networks.BilinearSimilarity(code_dim=24)
    np.testing.assert_array_equal(similarity.apply(similarity.init(key)), np.eye(24))
    codebook = networks.Codebook(num_codes=512, code_dim=24, init_std=0.5)
    codes = codebook.apply(codebook.init(key))
    assert codes.shape == (512, 24)
    assert abs(float(codes.std()) - 0.5) < 0.02 and abs(float(codes.mean())) < 0.02


@pytest.mark.parametrize("conditioned", [True, False])
def test_actor_and_critic_heads(conditioned):
    key = jax.random.PRNGKey(1)
    z, u_d, code = jnp.ones((7, 32)), jnp.ones((7, 16)), jnp.ones((7, 24))
    actor = networks.HybridActor(num_actions=3, continuous_dim=2, conditioned=conditioned)
    logits, mean, log_std = actor.apply(actor.init(key, z, u_d, code), z, u_d, code)
    assert logits.shape == (7, 3) and mean.shape == log_std.shape == (7, 2)
    critic = networks.Critic(conditioned=conditioned)
    variables = critic.init(key, z, u_d, code)
    value_d, value_c = critic.apply(variables, z, u_d, code)
    assert value_d.shape == value_c.shape == (7,)
    # the continuous head sees a_d and q only when conditioned
    _, value_c_other = critic.apply(variables, z, -u_d, 3 * code)
    assert bool(jnp.any(value_c_other != value_c)) == conditioned
