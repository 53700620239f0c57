"""Hybrid-action PPO on the functional envs: the on-device loop the TART trainer builds on.

`make_train(config, env, env_params)` returns `init(key) -> RunnerState` and
`update_chunk(state) -> (state, metrics)`, a `lax.scan` over `updates_per_chunk` updates, each a rollout
of `rollout_steps` vmapped env steps followed by `num_epochs` x `num_minibatches` PPO steps. Both are
pure, so callers `jit` and `vmap` them over seeds.

The policy is factorized as pi_d(a_d | s) * pi_c(a_c | s) (H-PPO, Fan et al. 2019: one discrete and one
continuous actor head on a shared state encoder) with a critic of two heads V_d(s), V_c(s); each actor
gets the advantages of its own head (TART's Sec. III-D protocol, which TART extends by conditioning
pi_c and V_c on a_d and the code q). The continuous action is stored before its tanh, so the PPO ratio
of pi_c uses the exact log-density of what was sampled.
"""

from __future__ import annotations

import dataclasses

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax import struct

from tart_jax import distributions, losses, networks


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """Hyperparameters of hybrid PPO (one field, one comment)."""

    num_envs: int = 64  # parallel envs per seed
    rollout_steps: int = 32  # env steps per env between updates
    updates_per_chunk: int = 10  # PPO updates per update_chunk call (one lax.scan)
    num_epochs: int = 4  # passes over each rollout
    num_minibatches: int = 4  # minibatches per pass
    learning_rate: float = 3e-4  # Adam step size
    max_grad_norm: float = 0.5  # global gradient-norm clip
    gamma: float = 0.99  # discount
    gae_lambda: float = 0.95  # GAE lambda
    clip_eps: float = 0.2  # PPO ratio clip, also used for the value clip
    value_coef: float = 0.5  # weight of the two value losses
    entropy_coef_discrete: float = 0.01  # entropy bonus of pi_d
    entropy_coef_continuous: float = 0.001  # entropy bonus of pi_c (its Gaussian's closed form)
    channels: int = 8  # conv channels of the state encoder
    num_blocks: int = 0  # residual blocks (XLA:CPU runs 16-channel block gradients ~10x slower inside scans)
    state_dim: int = 128  # z = phi(s)
    hidden: int = 128  # width of actor and critic heads

    @property
    def batch_size(self) -> int:
        return self.num_envs * self.rollout_steps

    @property
    def minibatch_size(self) -> int:
        if self.batch_size % self.num_minibatches:
            raise ValueError(
                f"num_envs * rollout_steps = {self.batch_size} is not divisible by num_minibatches = "
                f"{self.num_minibatches}"
            )
        return self.batch_size // self.num_minibatches

    def validate(self) -> PPOConfig:
        """Raise ValueError naming the field of a bad value; returns self."""
        for name in ("num_envs", "rollout_steps", "updates_per_chunk", "num_epochs", "num_minibatches"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("learning_rate", "max_grad_norm", "clip_eps"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if not (0 < self.gamma <= 1 and 0 <= self.gae_lambda <= 1):
            raise ValueError(f"need 0 < gamma <= 1 and 0 <= gae_lambda <= 1, got {self.gamma}, {self.gae_lambda}")
        _ = self.minibatch_size
        return self


class HybridActorCritic(nn.Module):
    """phi, pi_d, pi_c and the two-head critic (unconditioned: H-PPO)."""

    num_actions: int
    continuous_dim: int
    config: PPOConfig

    def setup(self):
        c = self.config
        self.encoder = networks.StateEncoder(c.channels, c.num_blocks, state_dim=c.state_dim)
        self.actor = networks.HybridActor(self.num_actions, self.continuous_dim, c.hidden, conditioned=False)
        self.critic = networks.Critic(c.hidden, conditioned=False)

    def __call__(self, obs: dict) -> tuple[jax.Array, ...]:
        """obs with leading axes (...): (logits (..., K), mean, log_std (..., D), value_d, value_c (...))."""
        z = self.encoder(obs["local"], obs["vector"])
        empty = jnp.zeros((*z.shape[:-1], 0), z.dtype)
        logits, mean, log_std = self.actor(z, empty, empty)
        value_d, value_c = self.critic(z, empty, empty)
        return logits, mean, log_std, value_d, value_c


@struct.dataclass
class Transition:
    """One env step of every env; leading axes (T, B) once stacked by the rollout scan."""

    obs: dict
    option: jax.Array  # int32: a_d requested
    pre_tanh: jax.Array  # float32[D]: a_c before its tanh
    log_prob_d: jax.Array
    log_prob_c: jax.Array
    value_d: jax.Array
    value_c: jax.Array
    next_value_d: jax.Array  # V_d(s_{t+1}), from info["final_obs"] where the episode ended
    next_value_c: jax.Array
    reward: jax.Array
    terminated: jax.Array
    done: jax.Array
    success: jax.Array  # episode metric, valid where done
    episode_return: jax.Array


@struct.dataclass
class RunnerState:
    params: dict
    opt_state: optax.OptState
    env_state: object
    obs: dict
    key: jax.Array
    update: jax.Array  # int32: updates done


def make_train(config: PPOConfig, env, env_params):
    """(init, update_chunk) for hybrid PPO on `env`; see the module docstring."""
    config.validate()
    num_actions, continuous_dim = env.num_actions, 2
    network = HybridActorCritic(num_actions, continuous_dim, config)
    optimizer = optax.chain(optax.clip_by_global_norm(config.max_grad_norm), optax.adam(config.learning_rate))
    reset = jax.vmap(env.reset, (0, None))
    step = jax.vmap(env.step, (0, 0, 0, None))

    def init(key: jax.Array) -> RunnerState:
        key, init_key, reset_key = jax.random.split(key, 3)
        obs, env_state = reset(jax.random.split(reset_key, config.num_envs), env_params)
        params = network.init(init_key, jax.tree.map(lambda x: x[:1], obs))
        return RunnerState(params, optimizer.init(params), env_state, obs, key, jnp.int32(0))

    def act(params, obs, key):
        logits, mean, log_std, value_d, value_c = network.apply(params, obs)
        discrete = distributions.masked_categorical(logits, obs["action_mask"])
        continuous = distributions.tanh_normal(mean, log_std)
        key_d, key_c = jax.random.split(key)
        option = discrete.sample(seed=key_d).astype(jnp.int32)
        pre_tanh = continuous.sample_pre_tanh(key_c)
        return option, pre_tanh, discrete.log_prob(option), continuous.log_prob_pre_tanh(pre_tanh), value_d, value_c

    def env_step(runner: RunnerState, _):
        key, act_key, step_key = jax.random.split(runner.key, 3)
        option, pre_tanh, log_prob_d, log_prob_c, value_d, value_c = act(runner.params, runner.obs, act_key)
        action = (option, jnp.tanh(pre_tanh))
        obs, env_state, reward, terminated, truncated, info = step(
            jax.random.split(step_key, config.num_envs), runner.env_state, action, env_params
        )
        # bootstrap from the finished episode's last observation (only termination zeroes it, in gae)
        _, _, _, next_value_d, next_value_c = network.apply(runner.params, info["final_obs"])
        transition = Transition(
            runner.obs, option, pre_tanh, log_prob_d, log_prob_c, value_d, value_c, next_value_d, next_value_c,
            reward, terminated, terminated | truncated, info["success"], info["episode_return"],
        )  # fmt: skip
        return runner.replace(env_state=env_state, obs=obs, key=key), transition

    def loss_fn(params, batch: Transition, advantages_d, advantages_c, returns_d, returns_c):
        logits, mean, log_std, value_d, value_c = network.apply(params, batch.obs)
        discrete = distributions.masked_categorical(logits, batch.obs["action_mask"])
        continuous = distributions.tanh_normal(mean, log_std)
        normalize = lambda a: (a - a.mean()) / (a.std() + 1e-8)  # noqa: E731
        loss_d, aux_d = losses.ppo_policy_loss(
            discrete.log_prob(batch.option), batch.log_prob_d, normalize(advantages_d), config.clip_eps
        )
        loss_c, aux_c = losses.ppo_policy_loss(
            continuous.log_prob_pre_tanh(batch.pre_tanh), batch.log_prob_c, normalize(advantages_c), config.clip_eps
        )
        loss_v = losses.value_loss(value_d, batch.value_d, returns_d, config.clip_eps) + losses.value_loss(
            value_c, batch.value_c, returns_c, config.clip_eps
        )
        entropy_d, entropy_c = discrete.entropy().mean(), continuous.base_entropy().mean()
        total = (
            loss_d
            + loss_c
            + config.value_coef * loss_v
            - config.entropy_coef_discrete * entropy_d
            - config.entropy_coef_continuous * entropy_c
        )
        metrics = {
            "loss_policy_discrete": loss_d,
            "loss_policy_continuous": loss_c,
            "loss_value": loss_v,
            "entropy_discrete": entropy_d,
            "entropy_continuous": entropy_c,
            "approx_kl_discrete": aux_d["approx_kl"],
            "approx_kl_continuous": aux_c["approx_kl"],
        }
        return total, metrics

    def update(runner: RunnerState, _):
        runner, trajectory = jax.lax.scan(env_step, runner, None, length=config.rollout_steps)  # (T, B, ...)
        advantages_d, returns_d = losses.gae(
            trajectory.reward, trajectory.value_d, trajectory.next_value_d, trajectory.terminated,
            trajectory.done, config.gamma, config.gae_lambda,
        )  # fmt: skip
        advantages_c, returns_c = losses.gae(
            trajectory.reward, trajectory.value_c, trajectory.next_value_c, trajectory.terminated,
            trajectory.done, config.gamma, config.gae_lambda,
        )  # fmt: skip
        flat = jax.tree.map(
            lambda x: x.reshape((config.batch_size, *x.shape[2:])),
            (trajectory, advantages_d, advantages_c, returns_d, returns_c),
        )

        def epoch(carry, key):
            params, opt_state = carry
            order = jax.random.permutation(key, config.batch_size)
            shuffled = jax.tree.map(lambda x: x[order].reshape((config.num_minibatches, -1, *x.shape[1:])), flat)

            def minibatch(carry, batch):
                params, opt_state = carry
                grads, metrics = jax.grad(loss_fn, has_aux=True)(params, *batch)
                updates, opt_state = optimizer.update(grads, opt_state, params)
                return (optax.apply_updates(params, updates), opt_state), metrics

            return jax.lax.scan(minibatch, (params, opt_state), shuffled)

        key, epoch_key = jax.random.split(runner.key)
        (params, opt_state), metrics = jax.lax.scan(
            epoch, (runner.params, runner.opt_state), jax.random.split(epoch_key, config.num_epochs)
        )
        metrics = jax.tree.map(jnp.mean, metrics)
        ended = trajectory.done.astype(jnp.float32)
        episodes = jnp.maximum(ended.sum(), 1.0)
        metrics["episodes"] = ended.sum()
        metrics["success_rate"] = (trajectory.success * ended).sum() / episodes
        metrics["episode_return"] = (trajectory.episode_return * ended).sum() / episodes
        chex.assert_rank(metrics["success_rate"], 0)
        runner = runner.replace(params=params, opt_state=opt_state, key=key, update=runner.update + 1)
        return runner, metrics

    def update_chunk(runner: RunnerState) -> tuple[RunnerState, dict]:
        """`updates_per_chunk` updates; metrics stacked (updates_per_chunk,)."""
        return jax.lax.scan(update, runner, None, length=config.updates_per_chunk)

    return init, update_chunk
