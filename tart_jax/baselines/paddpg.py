"""PADDPG: DDPG in a parameterized action space (Hausknecht & Stone 2016, "Deep Reinforcement Learning in
Parameterized Action Space", ICLR; reference code cycraig/MP-DQN `agents/paddpg.py`, `run_platform_paddpg.py`).

One deterministic actor mu(s) emits K option scores and all K parameter vectors, a_full = (scores (K,),
x_1 .. x_K (K*C,)), through unbounded linear heads; one critic Q(s, a_full) -> R sees the whole vector. The
executed option is the argmax of the scores among the allowed options and its parameters are x_{a_d}
clipped to [-1, 1]. Both parts of mu are held in [-1, 1] by the paper's inverting gradients, not tanh.

    critic:  y = r + gamma (1 - terminated) Q'(s', mu'(s')),  L_Q = mean (Q(s, a_full) - y)^2      (DDPG)
    actor:   ascend Q(s, mu(s)) along the inverted dQ/da_full (reference: `-delta_a * a` backward)

Masks: the env's action mask is applied where an option is executed (acting, greedy and exploring). The
critic is trained on the stored score vector, never on a chosen option, and the target feeds mu'(s') to Q' as
a whole vector, so no max over next options exists for a mask to restrict: masking matters only in acting.

Choices where the reference does not transfer (each with its reason):
- Parameter exploration: Gaussian noise on every parameter of a_full, std noise_start -> noise_end over the
  exploration phase. The reference's Platform run uses OU noise of sigma 1e-4 and relies on hand-set initial
  parameters (its frozen passthrough layer, bias = Platform's [3, 10, 400] rescaled); our envs have no such
  prior, and with parameters near 0 the probes' reward discs (radius 0.71, centres >= 0.75 from 0) never pay.
- No passthrough layer: with no initial parameters to inject it would add zeros.
- The torso is the shared `StateEncoder` (every baseline sees the observation through it) and the MLPs use
  ReLU where the reference uses leaky ReLU; the layer widths follow the reference's [256, 128] as
  (hidden, hidden // 2). The actor's output layer is initialised N(0, 1e-4) as in the reference Platform run.
- Adam b1 = 0.95 (`ADAM_B1`): the default of the reference's PADDPGAgent (adam_betas=(0.95, 0.999)); its run
  scripts pass (0.9, 0.999).
"""

from __future__ import annotations

from typing import NamedTuple

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
import optax

from envs_jax.spec import EnvSpec
from tart_jax import observations
from tart_jax.baselines import common, replay
from tart_jax.baselines.config import OffPolicyConfig
from tart_jax.config import TrainConfig

ADAM_B1 = 0.95  # reference PADDPGAgent default adam_betas = (0.95, 0.999)
OUTPUT_INIT_STD = 1e-4  # reference Platform run: actor output layers initialised N(0, 1e-4)


class Actor(nn.Module):
    """mu: obs -> a_full (B, K + K*C), unbounded (inverting gradients keep it in [-1, 1])."""

    body: common.TorsoMLP  # torso + the hidden layers
    width: int  # K + K*C

    @nn.compact
    def __call__(self, obs: common.Obs) -> jax.Array:
        init = nn.initializers.normal(OUTPUT_INIT_STD)
        return nn.Dense(self.width, kernel_init=init, bias_init=nn.initializers.zeros)(nn.relu(self.body(obs)))


class Critic(nn.Module):
    """Q: (obs, a_full (B, K + K*C)) -> (B,)."""

    body: common.TorsoMLP  # torso + an MLP ending in one unit, fed z concatenated with a_full

    @nn.compact
    def __call__(self, obs: common.Obs, action: jax.Array) -> jax.Array:
        return self.body(obs, action)[..., 0]


class PADDPGState(NamedTuple):
    """The learner's pytree: online and target networks, their optimizer states, learning steps taken."""

    actor: dict
    critic: dict
    target_actor: dict
    target_critic: dict
    actor_optimizer: optax.OptState
    critic_optimizer: optax.OptState
    steps: jax.Array  # () int32


def split_action(action: jax.Array, num_options: int) -> tuple[jax.Array, jax.Array]:
    """a_full (B, K + K*C) -> scores (B, K), parameters (B, K, C)."""
    scores, parameters = action[:, :num_options], action[:, num_options:]
    return scores, parameters.reshape(action.shape[0], num_options, -1)


def execute(record: jax.Array, mask: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The env action of a_full: the best ALLOWED score's option (B,) int32 and its parameters (B, C), clipped.

    The argmax reads the clipped record, so the stored vector alone fixes which option ran.
    """
    num_options = mask.shape[-1]
    scores, parameters = split_action(jnp.clip(record, -1.0, 1.0), num_options)
    option = common.masked_argmax(scores, mask)
    return option, common.select_parameters(parameters, option)


def explore(key: jax.Array, action: jax.Array, num_options: int, epsilon: jax.Array, noise: jax.Array) -> jax.Array:
    """The a_full (B, K + K*C) sent and stored: with probability epsilon per env the scores are redrawn U(0, 1)
    (reference `act`: a uniformly random option once masked), and every parameter gets N(0, noise^2); clipped
    to [-1, 1]."""
    choose_key, score_key, noise_key = jax.random.split(key, 3)
    scores, parameters = action[:, :num_options], action[:, num_options:]
    redraw = jax.random.uniform(choose_key, (action.shape[0], 1)) < epsilon
    scores = jnp.where(redraw, jax.random.uniform(score_key, scores.shape), scores)
    parameters = parameters + noise * jax.random.normal(noise_key, parameters.shape)
    return jnp.clip(jnp.concatenate([scores, parameters], axis=-1), -1.0, 1.0)


def critic_target(
    target_actor_params, target_critic_params, actor: Actor, critic: Critic, batch: common.Transition, gamma: float
) -> jax.Array:
    """y (B,) = r + gamma (1 - terminated) Q'(s', mu'(s')) with both target networks, under stop-gradient (DDPG;
    mu'(s') goes to Q' unclipped, as in the reference)."""
    next_q = critic.apply(target_critic_params, batch.next_obs, actor.apply(target_actor_params, batch.next_obs))
    return common.td_target(batch.reward, batch.terminated, next_q, gamma)


def critic_loss(critic_params, critic: Critic, batch: common.Transition, target: jax.Array):
    """DDPG's MSE of Q(s, a_full) (B,) against the fixed target y (B,); returns (loss, Q (B,))."""
    q = critic.apply(critic_params, batch.obs, batch.record)
    chex.assert_equal_shape([q, target])
    return jnp.mean((q - target) ** 2), q


def actor_loss(actor_params, actor: Actor, critic: Critic, critic_params, obs: common.Obs):
    """The loss whose actor gradient is minus the inverted dQ(s, mu(s))/dmu, batch-averaged (inverting gradients) on
    scores and parameters alike; returns (loss, mu(s) (B, K + K*C))."""
    outputs = actor.apply(actor_params, obs)
    return common.inverted_actor_loss(lambda a: critic.apply(critic_params, obs, a), outputs), outputs


class Networks(NamedTuple):
    """The static pieces of one learning step: the two networks and their optimizers (one each, created once)."""

    actor: Actor
    critic: Critic
    actor_optimizer: optax.GradientTransformation
    critic_optimizer: optax.GradientTransformation


def learn(
    state: PADDPGState, batch: common.Transition, networks: Networks, offpolicy: OffPolicyConfig, gamma: float
) -> tuple[PADDPGState, dict]:
    """One PADDPG step on a sampled batch (leaves (B, ...)): critic, then actor, then both soft targets.

    Returns the new state and float32 scalar metrics (loss_total = critic + actor loss).
    """
    actor, critic = networks.actor, networks.critic
    target = critic_target(state.target_actor, state.target_critic, actor, critic, batch, gamma)
    (q_loss, q), grads = jax.value_and_grad(critic_loss, has_aux=True)(state.critic, critic, batch, target)
    updates, critic_opt_state = networks.critic_optimizer.update(grads, state.critic_optimizer, state.critic)
    critic_params = optax.apply_updates(state.critic, updates)
    # the reference steps the actor against the critic it has just updated
    (mu_loss, outputs), grads = jax.value_and_grad(actor_loss, has_aux=True)(
        state.actor, actor, critic, critic_params, batch.obs
    )
    updates, actor_opt_state = networks.actor_optimizer.update(grads, state.actor_optimizer, state.actor)
    actor_params = optax.apply_updates(state.actor, updates)
    new_state = PADDPGState(
        actor=actor_params,
        critic=critic_params,
        target_actor=common.soft_update(state.target_actor, actor_params, offpolicy.tau_actor),
        target_critic=common.soft_update(state.target_critic, critic_params, offpolicy.tau_critic),
        actor_optimizer=actor_opt_state,
        critic_optimizer=critic_opt_state,
        steps=state.steps + 1,
    )
    metrics = {
        "loss_total": q_loss + mu_loss,
        "loss_critic": q_loss,
        "loss_actor": mu_loss,
        "q_mean": jnp.mean(q),
        "target_mean": jnp.mean(target),
        "actor_out_of_bounds": jnp.mean((jnp.abs(outputs) > 1.0).astype(jnp.float32)),
    }
    return new_state, metrics


def make(train: TrainConfig, offpolicy: OffPolicyConfig, spec: EnvSpec) -> common.Algorithm:
    """PADDPG as an `Algorithm` for the env's `spec`: K options, each with C = continuous_dim parameters."""
    num_options, continuous_dim = spec.num_options, spec.continuous_dim
    record_dim = num_options * (1 + continuous_dim)
    widths = (offpolicy.hidden, offpolicy.hidden // 2)  # the reference's [256, 128] at hidden = 256
    torso = (spec, train.channels, train.num_blocks, train.state_dim)
    actor = Actor(common.TorsoMLP(*torso, widths), record_dim)
    critic = Critic(common.TorsoMLP(*torso, (*widths, 1)))
    networks = Networks(
        actor=actor,
        critic=critic,
        actor_optimizer=common.adam(offpolicy.actor_lr, offpolicy.max_grad_norm, b1=ADAM_B1),
        critic_optimizer=common.adam(offpolicy.critic_lr, offpolicy.max_grad_norm, b1=ADAM_B1),
    )

    def init(key: jax.Array, obs_example: common.Obs) -> PADDPGState:
        actor_key, critic_key = jax.random.split(key)
        obs = jax.tree.map(lambda x: jnp.asarray(x)[None], obs_example)
        actor_params = actor.init(actor_key, obs)
        critic_params = critic.init(critic_key, obs, jnp.zeros((1, record_dim)))
        return PADDPGState(
            actor=actor_params,
            critic=critic_params,
            target_actor=actor_params,
            target_critic=critic_params,
            actor_optimizer=networks.actor_optimizer.init(actor_params),
            critic_optimizer=networks.critic_optimizer.init(critic_params),
            steps=jnp.int32(0),
        )

    def act(state: PADDPGState, obs: common.Obs, key: jax.Array, progress: jax.Array) -> common.Decision:
        epsilon = common.linear_schedule(offpolicy.epsilon_start, offpolicy.epsilon_end, progress)
        noise = common.linear_schedule(offpolicy.noise_start, offpolicy.noise_end, progress)
        record = explore(key, actor.apply(state.actor, obs), num_options, epsilon, noise)
        option, continuous = execute(record, observations.action_mask(spec, obs))
        return common.Decision(option, continuous, record)

    def greedy(state: PADDPGState, obs: common.Obs) -> tuple[jax.Array, jax.Array]:
        return execute(actor.apply(state.actor, obs), observations.action_mask(spec, obs))

    def update(state: PADDPGState, buffer: replay.ReplayBuffer, key: jax.Array) -> tuple[PADDPGState, dict]:
        return learn(state, replay.sample(buffer, key, offpolicy.replay_batch), networks, offpolicy, train.gamma)

    return common.Algorithm(init=init, act=act, greedy=greedy, update=update, record_dim=record_dim)
