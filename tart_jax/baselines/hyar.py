"""HyAR: TD3 in a learned hybrid action representation (Li et al., ICLR 2022; reference code TJU-DRL-LAB
`self-supervised-rl`, `agents/P_TD3_relable.py` and `HyAR_RL/main_embedding_*_td3.py`; the representation is in
hyar_vae.py).

The policy acts in the latent space: the actor emits (e^ in [-1, 1]^embed_dim, a in [-1, 1]^latent_dim) by
tanh heads, and the env action is decoded from it:

    option = argmin_{allowed j} |e^ - tanh(E_j)|,   a_c = x^(z, s, tanh(E[option])),   z = LSC(a)

Twin critics Q(s, e^ + a) learn TD3's clipped double-Q target with target policy smoothing (Fujimoto et al.
2018); the actor ascends Q1 along inverting gradients on both parts (bounds +-1, as the reference does on top
of its tanh), its gradient norm clipped at max_grad_norm (reference: 10); the critic and the VAE are unclipped,
as in the reference. Decision.record = the latent action e^ + a the critic trains on.

Schedule of `update` (one call = one learning step):
- the first `vae_pretrain_steps` calls train only the VAE, and `act` is the reference's random collector
  (a uniformly random allowed option, a_c ~ U[-1, 1]^C); the record of such a step is the executed action's
  representation at that time (tanh(E[k]), the encoder's sample mapped through the box of that time), and
  relabelling rewrites those that go stale by its rule (the reference keeps its random data out of TD3's
  buffer; ours has one replay);
- after it, one TD3 step per call, plus one VAE step every `vae_every` calls;
- after every VAE step past the warm-up, and after the last warm-up step, the LSC box is recomputed from
  `lsc_samples` replay rows (exact percentiles, as the reference's `get_c_rate` after each VAE training call),
  together with the mean dynamics loss that relabelling compares against.

Relabelling (reference, on every sampled batch, switch `relabel`): a stored e^ that no longer decodes to the
executed option k becomes tanh(E[k]) + clip(N(0, 0.1^2), +-noise_clip); a stored a whose dynamics prediction
error |ds^(s, LSC(a), e_k) - ds|^2 is >= 5x the mean dynamics loss is re-encoded from (x_k, s, e_k) and mapped
back into policy space. The reference feeds the unmapped policy value a into the decoder there; we map it
through the LSC first, as the decoder is trained on latents.

Masks: decoding (acting, greedy, exploring, and the relabelling check) takes the nearest ALLOWED embedding. The
TD3 target has no max over options (the target actor's e^ is the next action), so the mask enters there only
through the decoding that produced the stored records.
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
from tart_jax.baselines import hyar_vae as rep
from tart_jax.baselines.config import OffPolicyConfig
from tart_jax.config import TrainConfig

RELABEL_NOISE = 0.1  # reference: relabelled embeddings get N(0, 0.1^2) noise, clipped at noise_clip
RELABEL_ERROR_RATIO = 5.0  # reference: re-encode where the dynamics error >= 5x the mean dynamics loss
# the metrics of the VAE and TD3 steps (zeros where a step is skipped)
VAE_METRICS = ("loss_vae", "loss_dynamics", "loss_parameter", "loss_kl")
RELABEL_METRICS = ("relabel_discrete", "relabel_continuous")  # fractions of the batch relabelled
TD3_METRICS = ("loss_critic", "loss_actor", "q_mean", "target_mean", *RELABEL_METRICS)


class Actor(nn.Module):
    """obs -> (e^ + a) (B, embed_dim + latent_dim) in [-1, 1] (tanh heads, reference Actor)."""

    spec: EnvSpec
    channels: int
    num_blocks: int
    state_dim: int
    hidden: int
    action_dim: int

    @nn.compact
    def __call__(self, obs: common.Obs) -> jax.Array:
        body = common.TorsoMLP(
            self.spec, self.channels, self.num_blocks, self.state_dim, (self.hidden, self.hidden, self.action_dim)
        )
        return jnp.tanh(body(obs))


class TwinCritic(nn.Module):
    """(obs, latent action (B, R)) -> (Q1 (B,), Q2 (B,)): two separate networks (reference Critic)."""

    spec: EnvSpec
    channels: int
    num_blocks: int
    state_dim: int
    hidden: int

    def setup(self):
        features = (self.hidden, self.hidden, 1)
        self.first_net = common.TorsoMLP(self.spec, self.channels, self.num_blocks, self.state_dim, features)
        self.second_net = common.TorsoMLP(self.spec, self.channels, self.num_blocks, self.state_dim, features)

    def first(self, obs: common.Obs, action: jax.Array) -> jax.Array:
        return self.first_net(obs, action)[..., 0]

    def __call__(self, obs: common.Obs, action: jax.Array) -> tuple[jax.Array, jax.Array]:
        return self.first(obs, action), self.second_net(obs, action)[..., 0]


class HyARState(NamedTuple):
    """The learner's pytree."""

    actor: dict
    critic: dict
    vae: dict
    target_actor: dict
    target_critic: dict
    actor_optimizer: optax.OptState
    critic_optimizer: optax.OptState
    vae_optimizer: optax.OptState
    lsc_low: jax.Array  # (latent_dim,) the LSC box (identity [-1, 1] until first computed)
    lsc_high: jax.Array  # (latent_dim,)
    dynamics_loss: jax.Array  # () mean dynamics loss on the LSC samples (relabelling's yardstick)
    steps: jax.Array  # () int32: update calls made


def relabel_records(record, option, mask, table, dynamics_error, dynamics_loss, reencoded, embed_noise):
    """The reference's relabelling rule on a batch of stored latent actions.

    record (B, D1 + D2) = e^ + a; option (B,) the executed k; mask (B, K); table (K, D1) = tanh(E);
    dynamics_error (B,) of the stored a; dynamics_loss () the current mean; reencoded (B, D2) the policy-space
    re-encoding of (x_k, s, e_k); embed_noise (B, D1) already clipped. Returns (record (B, D1 + D2) clipped to
    [-1, 1], stale embedding (B,) bool, stale latent (B,) bool).
    """
    embed_dim = table.shape[-1]
    embedding, latent = record[:, :embed_dim], record[:, embed_dim:]
    stale_embedding = rep.nearest_option(embedding, table, mask) != option
    embedding = jnp.where(stale_embedding[:, None], table[option] + embed_noise, embedding)
    stale_latent = dynamics_error >= RELABEL_ERROR_RATIO * dynamics_loss
    latent = jnp.where(stale_latent[:, None], reencoded, latent)
    return jnp.clip(jnp.concatenate([embedding, latent], -1), -1.0, 1.0), stale_embedding, stale_latent


def td3_target(key, next_action, target_q, reward, terminated, gamma: float, policy_noise: float, noise_clip: float):
    """TD3's target r + gamma (1 - terminated) min(Q1', Q2')(s', smoothed mu'(s')): next_action (B, R) is the
    target actor's output, target_q(action) -> (Q1' (B,), Q2' (B,)); returns (B,) under stop-gradient."""
    q1, q2 = target_q(common.smoothed_target_action(key, next_action, policy_noise, noise_clip))
    return common.clipped_double_q_target(reward, terminated, q1, q2, gamma)


def twin_critic_loss(critic_params, critic: TwinCritic, obs, action, target):
    """MSE(Q1, y) + MSE(Q2, y) (reference); action (B, R), target (B,); returns (loss, Q1 (B,))."""
    q1, q2 = critic.apply(critic_params, obs, action)
    chex.assert_equal_shape([q1, q2, target])
    return jnp.mean((q1 - target) ** 2) + jnp.mean((q2 - target) ** 2), q1


def latent_actor_loss(actor_params, actor: Actor, critic: TwinCritic, critic_params, obs) -> jax.Array:
    """The loss whose actor gradient is minus the inverted dQ1(s, mu(s))/dmu on both latent parts, batch-averaged
    (reference: `-delta_a * action_params` backward with bounds +-1)."""
    outputs = actor.apply(actor_params, obs)
    return common.inverted_actor_loss(lambda a: critic.apply(critic_params, obs, a, method=TwinCritic.first), outputs)


def make(train: TrainConfig, offpolicy: OffPolicyConfig, spec: EnvSpec) -> common.Algorithm:
    """HyAR as an `Algorithm` for the env's `spec`: K options, a_c of width C, the dynamics target of its
    `dynamics_features` field."""
    num_options, continuous_dim = spec.num_options, spec.continuous_dim
    torso = {"spec": spec, "channels": train.channels, "num_blocks": train.num_blocks, "state_dim": train.state_dim}
    embed_dim, latent_dim = offpolicy.embed_dim, offpolicy.latent_dim
    record_dim = embed_dim + latent_dim
    actor = Actor(**torso, hidden=offpolicy.hidden, action_dim=record_dim)
    critic = TwinCritic(**torso, hidden=offpolicy.hidden)
    actor_optimizer = common.adam(offpolicy.actor_lr, offpolicy.max_grad_norm)
    critic_optimizer = optax.adam(offpolicy.critic_lr)
    # ONE Adam kept across VAE steps: the reference re-creates torch.optim.Adam inside every train_step, which
    # resets its moments (each step ~ lr * sign(g)); that is a bug we do not reproduce
    vae_optimizer = optax.adam(offpolicy.vae_lr)
    weights = (offpolicy.dynamics_weight, offpolicy.parameter_weight, offpolicy.kl_weight)
    pretrain = offpolicy.vae_pretrain_steps

    vae = rep.ConditionalVAE(
        num_options, embed_dim, latent_dim, continuous_dim, spec.dynamics_field.shape[0], offpolicy.hidden, **torso
    )

    def init(key: jax.Array, obs_example: common.Obs) -> HyARState:
        actor_key, critic_key, vae_key = jax.random.split(key, 3)
        obs = jax.tree.map(lambda x: jnp.asarray(x)[None], obs_example)
        actor_params = actor.init(actor_key, obs)
        critic_params = critic.init(critic_key, obs, jnp.zeros((1, record_dim)))
        vae_params = vae.init(vae_key, obs, jnp.zeros(1, jnp.int32), jnp.zeros((1, continuous_dim)))
        return HyARState(
            actor=actor_params,
            critic=critic_params,
            vae=vae_params,
            target_actor=actor_params,
            target_critic=critic_params,
            actor_optimizer=actor_optimizer.init(actor_params),
            critic_optimizer=critic_optimizer.init(critic_params),
            vae_optimizer=vae_optimizer.init(vae_params),
            lsc_low=-jnp.ones(latent_dim),
            lsc_high=jnp.ones(latent_dim),
            dynamics_loss=jnp.float32(0.0),
            steps=jnp.int32(0),
        )

    def decode(state: HyARState, vae, features, record, mask):
        """The env action of latent actions record (B, R): (option (B,), a_c (B, C))."""
        table = vae.apply(state.vae, method=vae.table)
        option = rep.nearest_option(record[:, :embed_dim], table, mask)
        latent = rep.to_latent(record[:, embed_dim:], state.lsc_low, state.lsc_high)
        continuous, _ = vae.apply(state.vae, features, table[option], latent, method=vae.decode)
        return option, continuous

    def represent(state: HyARState, vae, features, option, continuous, key):
        """Policy-space (B, D2) of an executed (k, x_k): the encoder's sample, mapped back through the LSC."""
        embedding = vae.apply(state.vae, method=vae.table)[option]
        mean, log_std = vae.apply(state.vae, features, embedding, continuous, method=vae.encode)
        return rep.to_policy(rep.sample_latent(key, mean, log_std), state.lsc_low, state.lsc_high)

    def act(state: HyARState, obs: common.Obs, key: jax.Array, progress: jax.Array) -> common.Decision:
        mask = observations.action_mask(spec, obs)
        features = vae.apply(state.vae, obs, method=vae.state_features)

        def explore(key):
            noise = common.linear_schedule(offpolicy.noise_start, offpolicy.noise_end, progress)
            action = actor.apply(state.actor, obs)
            record = jnp.clip(action + noise * jax.random.normal(key, action.shape), -1.0, 1.0)
            return common.Decision(*decode(state, vae, features, record, mask), record)

        def collect(key):  # the reference's random collector (a P-DQN agent at epsilon = 1)
            option_key, continuous_key, latent_key = jax.random.split(key, 3)
            option = jax.random.categorical(option_key, jnp.where(mask, 0.0, -jnp.inf)).astype(jnp.int32)
            continuous = jax.random.uniform(continuous_key, (option.shape[0], continuous_dim), minval=-1.0, maxval=1.0)
            table = vae.apply(state.vae, method=vae.table)
            latent = represent(state, vae, features, option, continuous, latent_key)
            return common.Decision(option, continuous, jnp.concatenate([table[option], latent], -1))

        return jax.lax.cond(state.steps < pretrain, collect, explore, key)

    def greedy(state: HyARState, obs: common.Obs) -> tuple[jax.Array, jax.Array]:
        features = vae.apply(state.vae, obs, method=vae.state_features)
        return decode(state, vae, features, actor.apply(state.actor, obs), observations.action_mask(spec, obs))

    def vae_step(state: HyARState, buffer: replay.ReplayBuffer, key: jax.Array):
        sample_key, latent_key = jax.random.split(key)
        batch = replay.sample(buffer, sample_key, offpolicy.vae_batch)
        grad_fn = jax.value_and_grad(rep.vae_loss, has_aux=True)
        (loss, terms), grads = grad_fn(state.vae, vae, batch, latent_key, weights)
        updates, opt_state = vae_optimizer.update(grads, state.vae_optimizer, state.vae)
        state = state._replace(vae=optax.apply_updates(state.vae, updates), vae_optimizer=opt_state)
        return state, {"loss_vae": loss, **terms}

    def refresh_box(state: HyARState, buffer: replay.ReplayBuffer, key: jax.Array):
        """The LSC box and the mean dynamics loss from `lsc_samples` encoded replay rows (reference get_c_rate)."""
        sample_key, latent_key = jax.random.split(key)
        batch = replay.sample(buffer, sample_key, offpolicy.lsc_samples)
        out = rep.reconstruct(state.vae, vae, batch, latent_key)
        low, high = rep.lsc_box(out["latent"], offpolicy.lsc_percentile)
        dynamics_loss = jnp.mean((out["predicted"] - out["delta"]) ** 2)
        return state._replace(lsc_low=low, lsc_high=high, dynamics_loss=dynamics_loss)

    def relabel(state: HyARState, batch: common.Transition, key: jax.Array):
        """The batch's records after the reference's relabelling, and the fractions relabelled."""
        noise_key, latent_key = jax.random.split(key)
        features = vae.apply(state.vae, batch.obs, method=vae.state_features)
        table = vae.apply(state.vae, method=vae.table)
        latent = rep.to_latent(batch.record[:, embed_dim:], state.lsc_low, state.lsc_high)
        _, predicted = vae.apply(state.vae, features, table[batch.option], latent, method=vae.decode)
        delta = rep.dynamics_target(
            observations.dynamics_features(spec, batch.obs), observations.dynamics_features(spec, batch.next_obs)
        )
        error = jnp.mean((predicted - delta) ** 2, axis=-1)
        reencoded = represent(state, vae, features, batch.option, batch.continuous, latent_key)
        embed_noise = jnp.clip(
            RELABEL_NOISE * jax.random.normal(noise_key, (error.shape[0], embed_dim)),
            -offpolicy.noise_clip,
            offpolicy.noise_clip,
        )
        mask = observations.action_mask(spec, batch.obs)
        record, stale_embedding, stale_latent = relabel_records(
            batch.record, batch.option, mask, table, error, state.dynamics_loss, reencoded, embed_noise
        )
        rates = dict(zip(RELABEL_METRICS, (jnp.mean(stale_embedding * 1.0), jnp.mean(stale_latent * 1.0)), strict=True))
        return jax.lax.stop_gradient(record), rates

    def td3_step(state: HyARState, buffer: replay.ReplayBuffer, key: jax.Array):
        sample_key, relabel_key, target_key = jax.random.split(key, 3)
        batch = replay.sample(buffer, sample_key, offpolicy.replay_batch)
        if offpolicy.relabel:
            record, rates = relabel(state, batch, relabel_key)
        else:
            record, rates = batch.record, dict.fromkeys(RELABEL_METRICS, jnp.float32(0.0))
        next_action = actor.apply(state.target_actor, batch.next_obs)
        target = td3_target(
            target_key,
            next_action,
            lambda a: critic.apply(state.target_critic, batch.next_obs, a),
            batch.reward,
            batch.terminated,
            train.gamma,
            offpolicy.policy_noise,
            offpolicy.noise_clip,
        )
        grad_fn = jax.value_and_grad(twin_critic_loss, has_aux=True)
        (critic_loss, q1), grads = grad_fn(state.critic, critic, batch.obs, record, target)
        updates, critic_opt_state = critic_optimizer.update(grads, state.critic_optimizer, state.critic)
        state = state._replace(critic=optax.apply_updates(state.critic, updates), critic_optimizer=critic_opt_state)

        def delayed(state: HyARState):
            # the reference steps the actor against the critic it has just updated (self.critic after its step)
            loss, grads = jax.value_and_grad(latent_actor_loss)(state.actor, actor, critic, state.critic, batch.obs)
            updates, opt_state = actor_optimizer.update(grads, state.actor_optimizer, state.actor)
            actor_params = optax.apply_updates(state.actor, updates)
            return state._replace(
                actor=actor_params,
                actor_optimizer=opt_state,
                target_actor=common.soft_update(state.target_actor, actor_params, offpolicy.tau_actor),
                target_critic=common.soft_update(state.target_critic, state.critic, offpolicy.tau_critic),
            ), loss

        td3_steps = state.steps - pretrain + 1  # the reference's total_it, counted from 1
        state, actor_loss = jax.lax.cond(
            td3_steps % offpolicy.policy_delay == 0, delayed, lambda s: (s, jnp.float32(0.0)), state
        )
        metrics = {
            "loss_critic": critic_loss,
            "loss_actor": actor_loss,
            "q_mean": jnp.mean(q1),
            "target_mean": jnp.mean(target),
            **rates,
        }
        return state, metrics

    def update(state: HyARState, buffer: replay.ReplayBuffer, key: jax.Array) -> tuple[HyARState, dict]:
        vae_key, box_key, td3_key = jax.random.split(key, 3)
        warm = state.steps < pretrain
        train_vae = warm | ((state.steps - pretrain) % offpolicy.vae_every == 0)
        vae_zeros = dict.fromkeys(VAE_METRICS, jnp.float32(0.0))
        state, vae_metrics = jax.lax.cond(train_vae, vae_step, lambda s, b, k: (s, vae_zeros), state, buffer, vae_key)
        refresh = (state.steps == pretrain - 1) | (~warm & train_vae)
        state = jax.lax.cond(refresh, refresh_box, lambda s, b, k: s, state, buffer, box_key)
        td3_zeros = dict.fromkeys(TD3_METRICS, jnp.float32(0.0))
        state, td3_metrics = jax.lax.cond(warm, lambda s, b, k: (s, td3_zeros), td3_step, state, buffer, td3_key)
        metrics = {
            "loss_total": vae_metrics["loss_vae"] + td3_metrics["loss_critic"] + td3_metrics["loss_actor"],
            **vae_metrics,
            **td3_metrics,
            "vae_trained": train_vae * 1.0,
            "td3_trained": (~warm) * 1.0,
            "lsc_width": jnp.mean(state.lsc_high - state.lsc_low),
            "lsc_dynamics_loss": state.dynamics_loss,
        }
        return state._replace(steps=state.steps + 1), metrics

    return common.Algorithm(
        init=init, act=act, greedy=greedy, update=update, record_dim=record_dim, warmup_steps=pretrain
    )
