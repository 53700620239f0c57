"""Reading an observation through the env's spec (envs_jax/spec.py): the encoder's inputs and the action mask.

The only place in tart_jax/ that touches observation fields by name; every name comes from the spec.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from envs_jax.spec import EnvSpec


def encoder_inputs(spec: EnvSpec, obs: dict) -> tuple[tuple[jax.Array, ...], tuple[jax.Array, ...]]:
    """(grid fields, vector fields) of `obs` in the spec's order, for networks.StateEncoder."""
    return tuple(obs[field.name] for field in spec.grids), tuple(obs[field.name] for field in spec.vectors)


def action_mask(spec: EnvSpec, obs: dict) -> jax.Array:
    """(..., num_options) bool: the spec's mask field, or every option allowed when the env declares none."""
    if spec.mask is not None:
        return obs[spec.mask]
    first = spec.observation[0]
    batch_shape = obs[first.name].shape[: obs[first.name].ndim - len(first.shape)]
    return jnp.ones((*batch_shape, spec.num_options), bool)


def dynamics_features(spec: EnvSpec, obs: dict) -> jax.Array:
    """(..., F) the vector field whose change HyAR's VAE predicts (EnvSpec.dynamics_features)."""
    return obs[spec.dynamics_field.name]
