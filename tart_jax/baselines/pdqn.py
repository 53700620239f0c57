"""P-DQN (Xiong et al. 2018) and MP-DQN (Bester et al. 2019): one module, MP-DQN is the `multipass` flag.

Both learn a parameter network x_theta(s) -> every option's parameter vector x_k in [-1, 1]^C and a Q network
Q(s, x_1..x_K) -> R^K; the agent executes k = argmax_k Q(s, x_theta(s))_k with x_k. They differ only in the
Q forward: P-DQN feeds all K parameter vectors at once, so Q_k depends on the other options' parameters (the
over-parameterisation Bester et al. point out); MP-DQN runs K passes, pass k seeing only block k of the
parameters, and reads Q_k from head k of pass k (the diagonal), in one batched call.

Reference facts (cycraig/MP-DQN `agents/pdqn.py`, `agents/pdqn_multipass.py`, `run_platform_pdqn.py`; see
notes/algorithms.md Sec. 2.1-2.2):
- x_theta: one hidden layer, no squashing, output layer N(0, 1e-4) with zero bias; bounds by inverting gradients.
  Its frozen passthrough layer only encodes Platform's hand-set initial parameters ([3, 10, 400] rescaled);
  our envs have none to encode (it would be a zero layer), so it is left out.
- Q loss: MSE to y = r + (1 - d) gamma max_k Q'(s', x'(s'))_k, target copies of BOTH networks, on the STORED
  parameters of the transition (all K vectors). We take the max over the options allowed at s' only.
- Parameter loss: maximise sum_k Q(s, x_theta(s))_k over all options through inverting gradients, with the Q
  network just updated by its own step (the reference's order); Q's parameters get no gradient from it.
- Separate Adam optimizers with gradient-norm clipping, soft target updates tau_Q / tau_x after every step.
- Exploration: epsilon-greedy, epsilon annealed linearly. In the random branch the option is uniform among the
  allowed ones and the parameters are uniform on [-1, 1]^(K x C): Xiong et al.'s Algorithm 1 and the
  reference's `use_ornstein_noise=False` (its docstring: Hausknecht & Stone's scheme). The Platform script's
  alternative (the network's own parameters plus OU noise of sigma 1e-4) relies on the passthrough's good
  initial parameters; ours start near 0, where no probe option pays (every target heading is > sqrt(tol) from
  the origin), so that noise would never find a reward and dQ/dx would stay 0.
"""

from __future__ import annotations

from functools import partial

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax import struct

from envs_jax.spec import EnvSpec
from tart_jax import observations
from tart_jax.baselines import common, replay
from tart_jax.baselines.config import OffPolicyConfig
from tart_jax.config import TrainConfig
from tart_jax.networks import MLP

OUTPUT_INIT_STD = 1e-4  # x_theta's output-layer init (reference `output_layer_init_std`)


class ParameterNetwork(nn.Module):
    """x_theta(s): obs (B, ...) -> all K parameter vectors (B, K, C), unbounded (inverting gradients bound them)."""

    spec: EnvSpec
    channels: int
    num_blocks: int
    state_dim: int
    hidden: int
    num_options: int
    continuous_dim: int

    @nn.compact
    def __call__(self, obs: common.Obs) -> jax.Array:
        h = nn.relu(common.TorsoMLP(self.spec, self.channels, self.num_blocks, self.state_dim, (self.hidden,))(obs))
        size = self.num_options * self.continuous_dim
        x = nn.Dense(size, kernel_init=nn.initializers.normal(OUTPUT_INIT_STD), bias_init=nn.initializers.zeros)(h)
        return x.reshape((*x.shape[:-1], self.num_options, self.continuous_dim))


class QNetwork(nn.Module):
    """Q(s, x_1..x_K): obs (B, ...), parameters (B, K, C) -> (B, K).

    The modules are `TorsoMLP`'s own (`Torso` then `MLP` on z concatenated with the flat parameters, the same
    parameter tree), written out so that MP-DQN's K passes encode each state once and repeat z, instead of
    running the conv torso K times on copies of the observation.
    """

    spec: EnvSpec
    channels: int
    num_blocks: int
    state_dim: int
    hidden: int
    multipass: bool

    @nn.compact
    def __call__(self, obs: common.Obs, parameters: jax.Array) -> jax.Array:
        batch, num_options, continuous_dim = parameters.shape
        z = common.Torso(self.spec, self.channels, self.num_blocks, self.state_dim)(obs)  # (B, Z)
        mlp = MLP((self.hidden, num_options))
        if not self.multipass:
            return mlp(jnp.concatenate([z, parameters.reshape(batch, -1)], axis=-1))
        # Bester et al. Sec. 4: pass k sees s and [0, .., x_k, .., 0]; Q_k is head k of pass k
        blocks = jnp.eye(num_options, dtype=parameters.dtype)[:, None, :, None]  # (K, 1, K, 1)
        passes = (parameters[None] * blocks).reshape(num_options, batch, num_options * continuous_dim)
        z_passes = jnp.broadcast_to(z[None], (num_options, *z.shape))
        q = mlp(jnp.concatenate([z_passes, passes], axis=-1))  # (K passes, B, K heads)
        q = jnp.diagonal(q, axis1=0, axis2=2)  # (B, K): [b, k] = q[k, b, k]
        chex.assert_shape(q, (batch, num_options))
        return q


@struct.dataclass
class PDQNState:
    """The learner's pytree: both networks, their targets and optimizer states, and a step counter."""

    q_params: dict
    q_target: dict
    x_params: dict
    x_target: dict
    q_opt: object
    x_opt: object
    steps: jax.Array  # int32: learning steps taken


def q_loss(q_of, batch: common.Transition, next_q: jax.Array, gamma: float, spec: EnvSpec):
    """Xiong et al.'s Q loss (Algorithm 1; MSE as the reference's `F.mse_loss`, with target networks): between
    Q(s, x_stored)_k of the executed option k and y = r + gamma (1 - terminated) max_{k' allowed at s'}
    Q'(s', x'(s'))_{k'}.

    q_of(parameters (B, K, C)) -> Q (B, K) of the online network at batch.obs; next_q (B, K): the target
    networks' Q at batch.next_obs; spec: the env's (its options and mask). Returns (loss, (B,) predicted Q of the
    executed option).
    """
    num_options = spec.num_options
    next_mask = observations.action_mask(spec, batch.next_obs)
    # a row with no allowed option (never in our envs, NoOp is always allowed) bootstraps 0 rather than -inf
    next_value = jnp.where(next_mask.any(-1), common.masked_max(next_q, next_mask), 0.0)
    target = common.td_target(batch.reward, batch.terminated, next_value, gamma)
    stored = batch.record.reshape(batch.record.shape[0], num_options, -1)  # the parameters the replay stored
    q = q_of(stored)
    chex.assert_shape(q, (batch.reward.shape[0], num_options))
    predicted = jnp.take_along_axis(q, batch.option[:, None], axis=1)[:, 0]
    return jnp.mean((predicted - target) ** 2), predicted


def parameter_loss(q_of, parameters: jax.Array) -> jax.Array:
    """Xiong et al.'s parameter loss -sum_k Q(s, x_theta(s))_k (Algorithm 1) through Hausknecht & Stone's inverting
    gradients: its gradient w.r.t. the parameter network's outputs (B, K, C) is minus the inverted
    d(sum_k Q_k)/dx, averaged over the batch. q_of(parameters (B, K, C)) -> Q (B, K) with Q's weights frozen."""
    return common.inverted_actor_loss(lambda x: jnp.sum(q_of(x)), parameters)


def make(
    train_config: TrainConfig, offpolicy_config: OffPolicyConfig, spec: EnvSpec, multipass: bool = False
) -> common.Algorithm:
    """P-DQN (multipass False) or MP-DQN (True) as an `Algorithm` for the env's `spec`; record = all K parameter
    vectors (K * C)."""
    config = offpolicy_config
    num_options, continuous_dim = spec.num_options, spec.continuous_dim
    torso = {
        "spec": spec,
        "channels": train_config.channels,
        "num_blocks": train_config.num_blocks,
        "state_dim": train_config.state_dim,
        "hidden": config.hidden,
    }
    parameter_net = ParameterNetwork(**torso, num_options=num_options, continuous_dim=continuous_dim)
    q_net = QNetwork(**torso, multipass=multipass)
    q_optimizer = common.adam(config.critic_lr, config.max_grad_norm)
    x_optimizer = common.adam(config.actor_lr, config.max_grad_norm)
    record_dim = num_options * continuous_dim

    def init(key: jax.Array, obs_example) -> PDQNState:
        obs = jax.tree.map(lambda leaf: jnp.asarray(leaf)[None], obs_example)
        x_key, q_key = jax.random.split(key)
        x_params = parameter_net.init(x_key, obs)
        q_params = q_net.init(q_key, obs, jnp.zeros((1, num_options, continuous_dim)))
        return PDQNState(
            q_params, q_params, x_params, x_params, q_optimizer.init(q_params), x_optimizer.init(x_params), jnp.int32(0)
        )

    def greedy_of(state: PDQNState, obs):
        """(option (B,), all parameters (B, K, C)): argmax over the allowed options of Q(s, x_theta(s))."""
        parameters = parameter_net.apply(state.x_params, obs)
        q = q_net.apply(state.q_params, obs, parameters)
        return common.masked_argmax(q, observations.action_mask(spec, obs)), parameters

    def greedy(state: PDQNState, obs):
        option, parameters = greedy_of(state, obs)
        return option, jnp.clip(common.select_parameters(parameters, option), -1.0, 1.0)

    def act(state: PDQNState, obs, key: jax.Array, progress: jax.Array) -> common.Decision:
        greedy_option, parameters = greedy_of(state, obs)
        option_key, explore_key, uniform_key = jax.random.split(key, 3)
        mask = observations.action_mask(spec, obs)
        # epsilon 1: a uniform choice among the allowed options (common.epsilon_greedy does not say which rows
        # explored, and P-DQN's random branch replaces the parameters too, so the coin is drawn here)
        random_option = common.epsilon_greedy(option_key, greedy_option, mask, jnp.float32(1.0))
        epsilon = common.linear_schedule(config.epsilon_start, config.epsilon_end, progress)
        explore = jax.random.uniform(explore_key, greedy_option.shape) < epsilon
        option = jnp.where(explore, random_option, greedy_option)
        uniform = jax.random.uniform(uniform_key, parameters.shape, minval=-1.0, maxval=1.0)
        parameters = jnp.where(explore[:, None, None], uniform, parameters)
        continuous = jnp.clip(common.select_parameters(parameters, option), -1.0, 1.0)
        return common.Decision(option, continuous, parameters.reshape(parameters.shape[0], record_dim))

    def update(state: PDQNState, buffer: replay.ReplayBuffer, key: jax.Array):
        batch = replay.sample(buffer, key, config.replay_batch)
        next_parameters = parameter_net.apply(state.x_target, batch.next_obs)
        next_q = q_net.apply(state.q_target, batch.next_obs, next_parameters)

        def critic_loss(q_params):
            return q_loss(partial(q_net.apply, q_params, batch.obs), batch, next_q, train_config.gamma, spec)

        (loss_q, predicted), q_grads = jax.value_and_grad(critic_loss, has_aux=True)(state.q_params)
        q_updates, q_opt = q_optimizer.update(q_grads, state.q_opt, state.q_params)
        q_params = optax.apply_updates(state.q_params, q_updates)

        def actor_loss(x_params):
            parameters = parameter_net.apply(x_params, batch.obs)
            return parameter_loss(partial(q_net.apply, jax.lax.stop_gradient(q_params), batch.obs), parameters)

        loss_x, x_grads = jax.value_and_grad(actor_loss)(state.x_params)
        x_updates, x_opt = x_optimizer.update(x_grads, state.x_opt, state.x_params)
        x_params = optax.apply_updates(state.x_params, x_updates)
        state = PDQNState(
            q_params=q_params,
            q_target=common.soft_update(state.q_target, q_params, config.tau_critic),
            x_params=x_params,
            x_target=common.soft_update(state.x_target, x_params, config.tau_actor),
            q_opt=q_opt,
            x_opt=x_opt,
            steps=state.steps + 1,
        )
        # loss_parameters is a surrogate: only its gradient means something (its value is -sg(dQ~) . x)
        metrics = {
            "loss_total": loss_q + loss_x,
            "loss_q": loss_q,
            "loss_parameters": loss_x,
            "q_mean": jnp.mean(predicted),
        }
        return state, metrics

    return common.Algorithm(init=init, act=act, greedy=greedy, update=update, record_dim=record_dim)
