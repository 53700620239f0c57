"""Pieces the off-policy baselines share, written once: the algorithm interface, the replay transition, target
networks, inverting gradients, exploration schedules, masked epsilon-greedy choice, TD3's clipped double-Q
target, per-option parameters, and the state torso (the same `StateEncoder` TART uses).

An algorithm is four pure functions (`Algorithm`); `offpolicy.make_train` runs any of them on any env of the
functional contract. Inside every baseline the hybrid action is (a_d in {0, .., A-1}, a_c in [-1, 1]^C); the loop
maps a_c onto the env's declared box (EnvSpec.continuous_low / high) when it steps the env;
the parameterized-action methods (P-DQN, MP-DQN, PADDPG) give every option its own parameter vector
x_k in [-1, 1]^C and execute x_{a_d} (the maze shares one heading slot, so "the executed option's parameters"
are a_c itself).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax

from envs_jax.spec import EnvSpec
from tart_jax import observations
from tart_jax.networks import MLP, StateEncoder

Obs = Any  # the env's observation dict, read through its EnvSpec (tart_jax.observations)


class Decision(NamedTuple):
    """An algorithm's action for a batch of B envs."""

    option: jax.Array  # (B,) int32, the executed a_d
    continuous: jax.Array  # (B, C) float32 in [-1, 1], the executed a_c
    record: jax.Array  # (B, R) float32, what the replay stores as the action the learner trains on
    # (P-DQN: all K parameter vectors; PADDPG: K scores + K parameter vectors; HyAR: its latent action)


class Transition(NamedTuple):
    """One replay row (leaves gain a leading batch axis when sampled)."""

    obs: Obs
    option: jax.Array  # () int32
    continuous: jax.Array  # (C,)
    record: jax.Array  # (R,)
    reward: jax.Array  # ()
    next_obs: Obs  # the episode's last observation where it ended (info["final_obs"])
    terminated: jax.Array  # () float32: 1 zeroes the bootstrap (a truncation bootstraps from next_obs)


class Algorithm(NamedTuple):
    """An off-policy learner as pure functions over its own state pytree (params, targets, optimizer states).

    init(key, obs_example) -> state           obs_example: one unbatched observation
    act(state, obs, key, progress) -> Decision   obs batched (B, ...); progress = env steps since the policy
                                                 first acts / exploration steps (exploration schedules read
                                                 it; >= 1 means fully annealed)
    greedy(state, obs) -> (option (B,), continuous (B, C))   the deterministic policy of evaluation
    update(state, buffer, key) -> (state, metrics)  one learning step; samples its own batch(es) from the
                                                 replay buffer; metrics: float32 scalars incl. "loss_total"
    record_dim: R, the width of Decision.record
    warmup_steps: learning steps during which `act` does not use the learner's policy (HyAR's representation
                  warm-up collects with a random policy); the exploration clock starts after them
    """

    init: Callable
    act: Callable
    greedy: Callable
    update: Callable
    record_dim: int
    warmup_steps: int = 0


class Torso(nn.Module):
    """The state torso every baseline shares with TART: `StateEncoder` over the fields the env's spec declares
    (a conv torso per grid, an MLP over the vectors -> z), then ReLU."""

    spec: EnvSpec
    channels: int
    num_blocks: int
    state_dim: int

    @nn.compact
    def __call__(self, obs: Obs) -> jax.Array:
        encoder = StateEncoder(channels=self.channels, num_blocks=self.num_blocks, state_dim=self.state_dim)
        return nn.relu(encoder(*observations.encoder_inputs(self.spec, obs)))


class TorsoMLP(nn.Module):
    """Torso -> concat(extra inputs) -> MLP: the body of every actor and critic of the baselines."""

    spec: EnvSpec
    channels: int
    num_blocks: int
    state_dim: int
    features: tuple[int, ...]

    @nn.compact
    def __call__(self, obs: Obs, *extra: jax.Array) -> jax.Array:
        z = Torso(self.spec, self.channels, self.num_blocks, self.state_dim)(obs)
        return MLP(self.features)(jnp.concatenate([z, *extra], axis=-1))


def masked_argmax(values: jax.Array, mask: jax.Array) -> jax.Array:
    """argmax over the last axis among allowed entries (NoOp, always allowed in our envs, wins an all-masked row)."""
    return jnp.argmax(jnp.where(mask, values, -jnp.inf), axis=-1).astype(jnp.int32)


def masked_max(values: jax.Array, mask: jax.Array) -> jax.Array:
    """max over the last axis among allowed entries."""
    return jnp.max(jnp.where(mask, values, -jnp.inf), axis=-1)


def linear_schedule(start: float, end: float, progress: jax.Array) -> jax.Array:
    """start -> end linearly over progress in [0, 1], then end."""
    return start + (end - start) * jnp.clip(progress, 0.0, 1.0)


def epsilon_greedy(key: jax.Array, greedy_option: jax.Array, mask: jax.Array, epsilon: jax.Array) -> jax.Array:
    """(B,) int32: the greedy option, or with probability epsilon a uniform choice among the allowed options."""
    explore_key, choice_key = jax.random.split(key)
    random_option = jax.random.categorical(choice_key, jnp.where(mask, 0.0, -jnp.inf), axis=-1).astype(jnp.int32)
    explore = jax.random.uniform(explore_key, greedy_option.shape) < epsilon
    return jnp.where(explore, random_option, greedy_option)


def select_parameters(parameters: jax.Array, option: jax.Array) -> jax.Array:
    """(B, K, C) per-option parameters, (B,) option -> (B, C) the executed option's parameters."""
    return jnp.take_along_axis(parameters, option[:, None, None], axis=1)[:, 0]


def inverting_gradients(grad: jax.Array, value: jax.Array, low: float = -1.0, high: float = 1.0) -> jax.Array:
    """Hausknecht & Stone 2016's inverting gradients for a bounded output, on the ASCENT direction `grad`.

    grad * (high - value) / (high - low) where the gradient pushes the value up, grad * (value - low) /
    (high - low) where it pushes down: the step shrinks as the value nears the bound it heads for and flips
    sign beyond it, so unsquashed outputs stay in [low, high] without a tanh.
    """
    width = high - low
    return jnp.where(grad > 0, grad * (high - value) / width, grad * (value - low) / width)


def inverted_actor_loss(critic_of: Callable[[jax.Array], jax.Array], outputs: jax.Array, low=-1.0, high=1.0):
    """The actor loss whose gradient w.r.t. the (unsquashed) actor `outputs` is minus the inverted dQ/doutputs.

    critic_of(outputs) -> Q summed over the batch (and options); the actor's parameters then follow
    loss = -sum(sg(inverted dQ/doutputs) * outputs), as P-DQN's and PADDPG's reference code does.
    """
    grad = jax.grad(lambda x: jnp.sum(critic_of(x)))(jax.lax.stop_gradient(outputs))
    inverted = inverting_gradients(grad, jax.lax.stop_gradient(outputs), low, high)
    return -jnp.sum(jax.lax.stop_gradient(inverted) * outputs) / outputs.shape[0]


def soft_update(target, online, tau: float):
    """Polyak averaging target <- tau * online + (1 - tau) * target."""
    return optax.incremental_update(online, target, tau)


def td_target(reward: jax.Array, terminated: jax.Array, next_value: jax.Array, gamma: float) -> jax.Array:
    """r + gamma (1 - terminated) V(s'), under stop-gradient."""
    return jax.lax.stop_gradient(reward + gamma * (1.0 - terminated) * next_value)


def clipped_double_q_target(reward, terminated, q1_next, q2_next, gamma: float) -> jax.Array:
    """TD3's target (Fujimoto et al. 2018): r + gamma (1 - terminated) min(Q1'(s', a~), Q2'(s', a~))."""
    return td_target(reward, terminated, jnp.minimum(q1_next, q2_next), gamma)


def smoothed_target_action(key: jax.Array, action: jax.Array, noise: float, noise_clip: float) -> jax.Array:
    """TD3's target policy smoothing: a' + clip(N(0, noise^2), +-noise_clip), clipped to [-1, 1]."""
    eps = jnp.clip(noise * jax.random.normal(key, action.shape), -noise_clip, noise_clip)
    return jnp.clip(action + eps, -1.0, 1.0)


def adam(learning_rate: float, max_grad_norm: float, b1: float = 0.9) -> optax.GradientTransformation:
    """Global-norm clipping then Adam: every baseline's optimizer (one per network, created once)."""
    return optax.chain(optax.clip_by_global_norm(max_grad_norm), optax.adam(learning_rate, b1=b1))
