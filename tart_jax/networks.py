"""TART's networks (paper Sec. III), in Flax Linen.

Encoders phi (state), psi_d (discrete action), psi_c (continuous action); the context projector H over
[z_{t-K+1:t}, u_{t,d}] and the future projector P over u_{t:t+K-1,c} (Eq. 5); the learnable bilinear
similarity W (Eq. 6); the VQ codebook (Eq. 7, initialized N(0, sigma^2 I) as in Algorithm 1); the
factorized actor pi_d(a_d | s) * pi_c(a_c | s, a_d, q) (Eq. 8) and the critic with a shared backbone and
two value heads V_d(s), V_c(s, a_d, q) (Sec. III-D). Each module is small and returns plain arrays, so
losses compose them functionally.
"""

from __future__ import annotations

from collections.abc import Sequence

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp


class MLP(nn.Module):
    """Dense layers with ReLU between them (none after the last)."""

    features: Sequence[int]

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for i, width in enumerate(self.features):
            x = nn.Dense(width)(x)
            if i < len(self.features) - 1:
                x = nn.relu(x)
        return x


class ResidualBlock(nn.Module):
    """Learn-to-Follow's block: x + Conv(ReLU(Conv(ReLU(x))))."""

    channels: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        y = nn.Conv(self.channels, (3, 3))(nn.relu(x))
        y = nn.Conv(self.channels, (3, 3))(nn.relu(y))
        return x + y


class StateEncoder(nn.Module):
    """phi: s -> z from the observation fields an env spec declares (envs_jax/spec.py).

    Each grid (channels first, float32[..., C, H, W]) goes through Learn-to-Follow's ResNet encoder (Conv 3x3 to
    F channels, `num_blocks` residual blocks, ReLU, flatten); the vector fields (float32[..., F_i]) are
    concatenated and go through one Dense + ReLU; everything is concatenated before the output layer.
    A maze observation (one grid, one vector) gives the same modules, names and parameters as before the spec.
    Output: z float32[..., state_dim], with the fields' leading axes.
    """

    channels: int = 16
    num_blocks: int = 1
    vector_hidden: int = 64
    state_dim: int = 128

    @nn.compact
    def __call__(self, grids: Sequence[jax.Array], vectors: Sequence[jax.Array]) -> jax.Array:
        if not grids and not vectors:
            raise ValueError("StateEncoder needs at least one grid or vector input")
        batch_shape = grids[0].shape[:-3] if grids else vectors[0].shape[:-1]
        parts = []
        for local in grids:
            grid = jnp.moveaxis(local.reshape((-1, *local.shape[-3:])), 1, -1)  # NHWC for flax convs
            x = nn.Conv(self.channels, (3, 3))(grid)
            for _ in range(self.num_blocks):
                x = ResidualBlock(self.channels)(x)
            parts.append(nn.relu(x).reshape((x.shape[0], -1)))
        if vectors:
            vector = jnp.concatenate([v.reshape((-1, v.shape[-1])) for v in vectors], axis=-1)
            parts.append(nn.relu(nn.Dense(self.vector_hidden)(vector)))
        z = nn.relu(nn.Dense(self.state_dim)(jnp.concatenate(parts, axis=-1)))
        return z.reshape((*batch_shape, self.state_dim))


class DiscreteActionEncoder(nn.Module):
    """psi_d: a_d -> u_d, an embedding table. Input int32[...]; output float32[..., action_dim]."""

    num_actions: int
    action_dim: int = 16

    @nn.compact
    def __call__(self, action: jax.Array) -> jax.Array:
        return nn.Embed(self.num_actions, self.action_dim)(action)


class ContinuousActionEncoder(nn.Module):
    """psi_c: a_c -> u_c. Input float32[..., A]; output float32[..., action_dim]."""

    action_dim: int = 16
    hidden: int = 64

    @nn.compact
    def __call__(self, action: jax.Array) -> jax.Array:
        return MLP((self.hidden, self.action_dim))(action)


class ContextProjector(nn.Module):
    """H: [z_{t-K+1:t}, u_{t,d}] -> h_t (Eq. 5). Input z float32[..., K, Z], u_d float32[..., U].

    Each z is first compressed to `step_dim` by one Dense shared across the K steps (our choice: the MLP on the
    raw K * Z concatenation cost about half of phi's FLOPs at Z = 128, K = 4).
    """

    code_dim: int = 32
    hidden: int = 128
    step_dim: int = 32

    @nn.compact
    def __call__(self, z_history: jax.Array, u_discrete: jax.Array) -> jax.Array:
        steps = nn.relu(nn.Dense(self.step_dim)(z_history))  # (..., K, step_dim)
        flat = steps.reshape((*steps.shape[:-2], -1))
        return MLP((self.hidden, self.code_dim))(jnp.concatenate([flat, u_discrete], axis=-1))


class FutureProjector(nn.Module):
    """P: u_{t:t+K-1,c} -> p_t (Eq. 5). Input float32[..., K, U]; output float32[..., code_dim]."""

    code_dim: int = 32
    hidden: int = 128

    @nn.compact
    def __call__(self, u_future: jax.Array) -> jax.Array:
        return MLP((self.hidden, self.code_dim))(u_future.reshape((*u_future.shape[:-2], -1)))


class BilinearSimilarity(nn.Module):
    """The learnable W of sim(x, y) = x^T W y / tau (Eq. 6), initialized to the identity."""

    code_dim: int = 32

    @nn.compact
    def __call__(self) -> jax.Array:
        return self.param("w", lambda key, shape: jnp.eye(shape[0]), (self.code_dim, self.code_dim))


class Codebook(nn.Module):
    """C = {c_1..c_M}, c_i ~ N(0, sigma^2 I) (Algorithm 1). Returns float32[M, code_dim]."""

    num_codes: int = 16
    code_dim: int = 32
    init_std: float = 1.0

    @nn.compact
    def __call__(self) -> jax.Array:
        init = nn.initializers.normal(stddev=self.init_std)
        return self.param("codes", init, (self.num_codes, self.code_dim))


class RecurrentTorso(nn.Module):
    """A GRU between phi and the heads (Bae et al. 2023's GRU-MLP policy and critic; LAG: GRU(128) after the MLP).

    One step: the state (..., H) is zeroed where `episode_start` (...) and updated with z (..., Z); the new state
    is both the output the heads read and the state carried to the next step. Actor and critic share it (LAG
    gives each its own GRU; one torso keeps TART's shared-backbone layout, our choice).
    """

    hidden: int = 128

    @nn.compact
    def __call__(self, state: jax.Array, z: jax.Array, episode_start: jax.Array) -> jax.Array:
        state = jnp.where(episode_start[..., None], jnp.zeros_like(state), state)
        new_state, _ = nn.GRUCell(self.hidden)(state, z)
        return new_state


class HybridActor(nn.Module):
    """pi_d(a_d | s) logits from z, and pi_c(a_c | s, a_d, q) Gaussian parameters from [z, u_d, q] (Eq. 8).

    `conditioned=False` drops u_d and q from pi_c's input (H-PPO: no representation, no conditioning).
    Outputs: logits float32[..., num_actions]; mean, log_std float32[..., continuous_dim] (pre-tanh).
    """

    num_actions: int
    continuous_dim: int
    hidden: int = 128
    conditioned: bool = True

    def setup(self):
        self.discrete_head = MLP((self.hidden, self.num_actions))
        self.continuous_head = MLP((self.hidden, 2 * self.continuous_dim))

    def discrete_logits(self, z: jax.Array) -> jax.Array:
        return self.discrete_head(z)

    def continuous_params(self, z: jax.Array, u_discrete: jax.Array, code: jax.Array) -> tuple[jax.Array, jax.Array]:
        x = jnp.concatenate([z, u_discrete, code], axis=-1) if self.conditioned else z
        mean, log_std = jnp.split(self.continuous_head(x), 2, axis=-1)
        return mean, log_std

    def __call__(self, z, u_discrete, code):
        return self.discrete_logits(z), *self.continuous_params(z, u_discrete, code)


class Critic(nn.Module):
    """A shared backbone on z with two heads: V_d(s) and V_c(s, a_d, q) (Sec. III-D).

    Outputs value_discrete, value_continuous float32[...]. `conditioned=False` gives V_c(s) (H-PPO).
    """

    hidden: int = 128
    conditioned: bool = True

    @nn.compact
    def __call__(self, z: jax.Array, u_discrete: jax.Array, code: jax.Array) -> tuple[jax.Array, jax.Array]:
        shared = nn.relu(nn.Dense(self.hidden)(z))
        value_discrete = MLP((self.hidden, 1))(shared)[..., 0]
        head_input = jnp.concatenate([shared, u_discrete, code], axis=-1) if self.conditioned else shared
        value_continuous = MLP((self.hidden, 1))(head_input)[..., 0]
        chex.assert_equal_shape([value_discrete, value_continuous])
        return value_discrete, value_continuous
