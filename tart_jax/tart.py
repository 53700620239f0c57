"""TART's agent: encoders, projectors, codebook, factorized actor and two-head critic (Sec. III, Eqs. (5)-(10)).

`Agent` is one Linen module whose named methods are the pieces the rollout and the losses compose; with
`config.use_representation=False` it is H-PPO's network (phi, pi_d, pi_c(a_c | s), V_d(s), V_c(s)).

Conditioning choices (the paper is silent):
- pi_c and V_c see a_d as a one-hot and the tactical code q (Eq. 8), both as data: q = sg[c_{i_t}] is stored
  at rollout time (Algorithm 1 stores q_t), so L_RL sends no gradient into the codebook or the projectors,
  and the PPO ratio of pi_c is computed against exactly the code the action was sampled with.
- Without VQ (TART w/o L_VQ) the condition is the unquantized sg[h_t].
- phi is shared: L_RL and L_NCE (through H's state history) both shape it.
- `config.torso = "gru"` puts a GRU between z and the actor / critic heads (Bae et al.'s GRU-MLP policy): the
  heads read x_t = GRU(z_t, x_{t-1}) (`Agent.features`), while H's context still reads phi's z_{t-K+1:t}, so
  L_NCE and L_VQ are unchanged; with "mlp" (the default) x_t = z_t and the carried state has width 0.
- The context at an episode's first K - 1 steps repeats the episode's first state (segments.history_windows'
  padding), at inference and in the loss alike.
"""

from __future__ import annotations

from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp

from envs_jax.spec import EnvSpec
from tart_jax import distributions, losses, networks, observations
from tart_jax.config import TrainConfig


class Agent(nn.Module):
    """All trainable modules of TART (or of H-PPO when `config.use_representation` is False)."""

    spec: EnvSpec  # what the env declares (envs_jax/spec.py): phi's inputs, the options, a_c's width and box
    config: TrainConfig

    @property
    def num_actions(self) -> int:
        return self.spec.num_options

    @property
    def continuous_dim(self) -> int:
        return self.spec.continuous_dim

    def setup(self):
        c = self.config
        self.phi = networks.StateEncoder(c.channels, c.num_blocks, state_dim=c.state_dim)
        self.actor = networks.HybridActor(self.num_actions, self.continuous_dim, c.hidden, c.conditions_on_option)
        self.critic = networks.Critic(c.hidden, c.conditions_on_option)
        if c.torso == "gru":
            self.torso = networks.RecurrentTorso(c.gru_hidden)
        if c.use_representation:
            self.psi_d = networks.DiscreteActionEncoder(self.num_actions, c.action_embed_dim)
            self.psi_c = networks.ContinuousActionEncoder(c.action_embed_dim, c.hidden)
            self.context_projector = networks.ContextProjector(c.code_dim, c.hidden)
            self.future_projector = networks.FutureProjector(c.code_dim, c.hidden)
            self.similarity = networks.BilinearSimilarity(c.code_dim)
        if c.use_vq:
            self.codebook = networks.Codebook(c.num_codes, c.code_dim, c.codebook_init_std)
            # h_hat of Eq. (9): the embedding reconstructed from the (straight-through) code
            self.decoder = nn.Dense(c.code_dim)

    def encode(self, obs: dict) -> jax.Array:
        """z = phi(s): obs with leading axes (...) -> (..., state_dim)."""
        return self.phi(*observations.encoder_inputs(self.spec, obs))

    def features(self, z: jax.Array, torso_state: jax.Array, episode_start: jax.Array) -> tuple[jax.Array, jax.Array]:
        """(x, next torso state): what the heads read at one step. z (..., Z), torso_state (..., torso_width),
        episode_start (...) bool (the state restarts there). Without a GRU x = z and the state passes through."""
        if self.config.torso != "gru":
            return z, torso_state
        state = self.torso(torso_state, z, episode_start)
        return state, state

    def discrete_logits(self, z: jax.Array) -> jax.Array:
        """pi_d's logits (..., num_actions) (mask them with the env's action mask)."""
        return self.actor.discrete_logits(z)

    def condition(self, option: jax.Array, code: jax.Array) -> tuple[jax.Array, jax.Array]:
        """(one-hot a_d, q) fed to pi_c and V_c; empty (..., 0) arrays where they are not read (H-PPO both,
        tart-no-rep the code)."""
        empty = jnp.zeros((*option.shape, 0), jnp.float32)
        one_hot = jax.nn.one_hot(option, self.num_actions) if self.config.conditions_on_option else empty
        return one_hot, (code if self.config.conditions_on_code else empty)

    def continuous_params(self, z, option, code) -> tuple[jax.Array, jax.Array]:
        """pi_c(a_c | s, a_d, q) pre-tanh mean and log_std (..., continuous_dim)."""
        return self.actor.continuous_params(z, *self.condition(option, code))

    def values(self, z, option, code) -> tuple[jax.Array, jax.Array]:
        """(V_d(s), V_c(s, a_d, q)), each (...)."""
        return self.critic(z, *self.condition(option, code))

    def context(self, z_history: jax.Array, option: jax.Array) -> jax.Array:
        """h_t = H([z_{t-K+1:t}, psi_d(a_{t,d})]) (Eq. 5): z_history (..., K, Z), option (...) -> (..., code_dim)."""
        return self.context_projector(z_history, self.psi_d(option))

    def future(self, continuous_window: jax.Array) -> jax.Array:
        """p_t = P(psi_c(a_{t:t+K-1,c})) (Eq. 5): (..., K, continuous_dim) -> (..., code_dim)."""
        return self.future_projector(self.psi_c(continuous_window))

    def codes(self) -> jax.Array:
        """The codebook (M, code_dim)."""
        return self.codebook()

    def reconstruct(self, q_straight_through: jax.Array) -> jax.Array:
        """h_hat of Eq. (9) from the straight-through code (..., code_dim)."""
        return self.decoder(q_straight_through)

    def bilinear_w(self) -> jax.Array:
        """W of sim(x, y) = x^T W y / tau (Eq. 6), (code_dim, code_dim)."""
        return self.similarity()

    def __call__(self, obs: dict) -> jax.Array:
        """Touches every parameter once (for `init`); obs with leading axis (B,)."""
        z = self.encode(obs)
        x, _ = self.features(z, jnp.zeros((*z.shape[:-1], self.config.torso_width)), jnp.ones(z.shape[:-1], bool))
        option = jnp.zeros(z.shape[:-1], jnp.int32)
        code = jnp.zeros((*z.shape[:-1], self.config.code_dim), z.dtype)
        outputs = [self.discrete_logits(x), *self.continuous_params(x, option, code), *self.values(x, option, code)]
        if self.config.use_representation:
            k = self.config.history_len
            outputs += [self.context(jnp.repeat(z[..., None, :], k, axis=-2), option)]
            outputs += [self.future(jnp.zeros((*z.shape[:-1], k, self.continuous_dim))), self.bilinear_w()]
        if self.config.use_vq:
            outputs += [self.codes(), self.reconstruct(code)]
        return jnp.concatenate([jnp.ravel(x) for x in outputs])


def select_code(agent: Agent, params, z_window: jax.Array, option: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The condition q_t of pi_c after a_d was chosen (Algorithm 1, lines "u_d = psi_d(a_d) ... q = sg[c_i]").

    Args:
        z_window: (..., K, Z) z_{t-K+1:t}; option: (...) int32 a_{t,d}.

    Returns:
        code: (..., code_dim) sg[c_{i_t}] (TART), sg[h_t] (no VQ) or a zero-width array (H-PPO).
        index: (...) int32 i_t of Eq. (7); 0 when there is no codebook.
    """
    config = agent.config
    if not config.use_representation:
        return jnp.zeros((*option.shape, 0), jnp.float32), jnp.zeros(option.shape, jnp.int32)
    h = agent.apply(params, z_window, option, method=Agent.context)
    if not config.use_vq:
        return jax.lax.stop_gradient(h), jnp.zeros(option.shape, jnp.int32)
    codebook = agent.apply(params, method=Agent.codes)
    flat_h = h.reshape((-1, h.shape[-1]))
    index, _ = losses.vq_assign(flat_h, codebook)  # Eq. (7)
    return jax.lax.stop_gradient(codebook[index]).reshape(h.shape), index.reshape(option.shape)


class Intervention(NamedTuple):
    """What `act` is told to choose instead of the policy (experiments.modes' branches): per env, an option a_d and
    a code index, each -1 where the policy chooses. A forced option the env's mask forbids is not forced (the
    policy's own a_d stands), so an intervention never requests an option the env would refuse."""

    option: jax.Array  # (B,) int32 a_d to take, -1: pi_d's
    code: jax.Array  # (B,) int32 codebook index whose c_i pi_c receives as q, -1: Eq. (7)'s nearest code


def act(
    agent: Agent,
    params,
    obs: dict,
    z_past: jax.Array,
    torso_state: jax.Array,
    episode_start: jax.Array,
    key: jax.Array,
    deterministic: bool = False,
    intervention: Intervention | None = None,
) -> dict:
    """One decision of every env, in the paper's inference order: a_d ~ pi_d(s), then q from h_t, then a_c.

    Args:
        obs: observation dict with leading axis (B,).
        z_past: (B, K - 1, Z) the z's of the episode's previous K - 1 steps (ignored where episode_start).
        torso_state: (B, torso_width) the GRU state after the previous step (restarted where episode_start;
            `initial_torso_state` before the first; width 0 without a GRU).
        episode_start: (B,) bool, obs is an episode's first: the history repeats its z (as in the loss).
        deterministic: argmax a_d and the squashed mean a_c (evaluation) instead of sampling.
        intervention: forced options and codes (`Intervention`); None, the training path, forces nothing. A forced
            code replaces q (and the reported index) only: a_d, pi_d's log-probability, z and the GRU state are the
            policy's; pi_c and V_c read the forced c_i.

    Returns:
        dict with "z_window" (B, K, Z) (the current z last), "option" (B,) int32, "pre_tanh" (B, D) (the env's
        a_c is `continuous_policy(...).squash(pre_tanh)`, "continuous" (B, D) holds it),
        "code" (B, code_dim), "code_index" (B,), "log_prob_d", "log_prob_c", "value_d", "value_c" (B,),
        "torso_state" (B, torso_width) the state after this step (the next step's input).
    """
    z = agent.apply(params, obs, method=Agent.encode)
    z_past = jnp.where(episode_start[:, None, None], z[:, None], z_past)
    z_window = jnp.concatenate([z_past, z[:, None]], axis=1)
    x, torso_state = agent.apply(params, z, torso_state, episode_start, method=Agent.features)
    logits = agent.apply(params, x, method=Agent.discrete_logits)
    discrete = distributions.masked_categorical(logits, observations.action_mask(agent.spec, obs))
    key_d, key_c = jax.random.split(key)
    option = jnp.argmax(discrete.logits, -1) if deterministic else discrete.sample(seed=key_d)
    option = option.astype(jnp.int32)
    if intervention is not None:
        mask = observations.action_mask(agent.spec, obs)
        allowed = jnp.take_along_axis(mask, jnp.maximum(intervention.option, 0)[:, None], axis=-1)[:, 0]
        option = jnp.where((intervention.option >= 0) & allowed, intervention.option, option).astype(jnp.int32)
    code, code_index = select_code(agent, params, z_window, option)
    if intervention is not None and agent.config.use_vq:
        forced = intervention.code >= 0
        code = jnp.where(
            forced[:, None], agent.apply(params, method=Agent.codes)[jnp.maximum(intervention.code, 0)], code
        )
        code_index = jnp.where(forced, intervention.code, code_index)
    continuous = continuous_policy(agent, params, x, option, code)
    pre_tanh = continuous.mean if deterministic else continuous.sample_pre_tanh(key_c)
    value_d, value_c = agent.apply(params, x, option, code, method=Agent.values)
    return {
        "z_window": z_window,
        "option": option,
        "pre_tanh": pre_tanh,
        "continuous": continuous.squash(pre_tanh),
        "code": code,
        "code_index": code_index,
        "log_prob_d": discrete.log_prob(option),
        "log_prob_c": continuous.log_prob_pre_tanh(pre_tanh),
        "value_d": value_d,
        "value_c": value_c,
        "torso_state": torso_state,
    }


def initial_torso_state(config: TrainConfig, num_envs: int) -> jax.Array:
    """The GRU state of `num_envs` envs before any step, (num_envs, torso_width) zeros (width 0 without a GRU)."""
    return jnp.zeros((num_envs, config.torso_width), jnp.float32)


def torso_sequence(agent: Agent, params, z: jax.Array, stored_state: jax.Array, episode_start: jax.Array):
    """The heads' inputs x (T, B, .) of a rollout, rerun from z (T, B, Z) in the loss (gradients reach the GRU).

    stored_state (T, B, torso_width) is the rollout-time state before each step and episode_start (T, B) its
    restarts. The GRU reruns over chunks of `gru_chunk_len` steps, each from its stored (stop-gradient) first
    state: truncated backpropagation through time, as LAG's recurrent PPO (data_chunk_length). Without a GRU,
    x = z.
    """
    config = agent.config
    if config.torso != "gru":
        return z
    steps, length = z.shape[0], config.gru_chunk_len
    chunked = lambda a: jnp.swapaxes(a.reshape((steps // length, length, *a.shape[1:])), 0, 1)  # noqa: E731
    first = jax.lax.stop_gradient(stored_state[::length])  # (T / L, B, H)

    def step(state, inputs):
        z_t, start_t = inputs
        x, state = agent.apply(params, z_t, state, start_t, method=Agent.features)
        return state, x

    _, x = jax.lax.scan(step, first, (chunked(z), chunked(episode_start)))  # (L, T / L, B, H)
    return jnp.swapaxes(x, 0, 1).reshape((steps, *x.shape[2:]))


def continuous_policy(agent: Agent, params, z: jax.Array, option: jax.Array, code: jax.Array):
    """pi_c(. | s, a_d, q) as a TanhNormal onto the env's action box (the spec's continuous bounds)."""
    mean, log_std = agent.apply(params, z, option, code, method=Agent.continuous_params)
    bounds = (agent.spec.continuous_low, agent.spec.continuous_high)
    return distributions.tanh_normal(mean, log_std, bounds=bounds)


def bootstrap_values(agent: Agent, params, obs: dict, torso_state: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Values at a state s' the rollout cannot continue from (an episode's last observation, the rollout end).

    Returns (V_d(s'), V_c-bootstrap(s')), each (B,). V_c(s', a', q') needs the next option and code, which are
    never drawn there; since E_{a' ~ pi_d}[V_c(s', a', q')] and V_d(s') estimate the same return, V_d(s')
    stands in for it (for tart-no-rep's V_c(s', a') too; H-PPO's V_c(s') needs neither and is used as is).
    Inside a rollout the GAE of V_c bootstraps from the V_c of the step actually taken next
    (`ppo.continuous_next_values`). torso_state
    (B, torso_width) is the GRU state after the step that led to s'.
    """
    z = agent.apply(params, obs, method=Agent.encode)
    x, _ = agent.apply(params, z, torso_state, jnp.zeros(z.shape[:-1], bool), method=Agent.features)
    no_option = jnp.zeros(x.shape[:-1], jnp.int32)
    no_code = jnp.zeros((*x.shape[:-1], agent.config.code_dim if agent.config.conditions_on_code else 0))
    value_d, value_c = agent.apply(params, x, no_option, no_code, method=Agent.values)
    return value_d, (value_d if agent.config.conditions_on_option else value_c)
