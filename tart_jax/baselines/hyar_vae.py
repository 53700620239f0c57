"""HyAR's hybrid action representation (Li et al., ICLR 2022, "HyAR: Addressing Discrete-Continuous Action
Reinforcement Learning via Hybrid Action Representation", Sec. 4.1-4.2; reference code TJU-DRL-LAB
`embedding/ActionRepresentation_vae.py`): the discrete-action embedding table, the conditional VAE with its
dynamics-predictive decoder, the ELBO, the latent space constraint (LSC) and the decoding of a latent action.

    e_k = tanh(E[k])                                    E (K, embed_dim), U(-1, 1) init (Sec. 4.1)
    q(z | x_k, s, e_k):   h = ReLU(W(s + e_k)) * ReLU(W x_k) -> 2 x ReLU(W) -> mu, log sigma in [-4, 15]
    p(x_k, ds | z, s, e_k): v = ReLU(W(s + e_k)) * ReLU(W z) -> 2 x ReLU(W) -> x^ = tanh(W v),
                          ds^ = tanh(W ReLU(W v))      ("+" is concatenation, "*" the elementwise product)
    L = dynamics * MSE(ds^, ds) + parameter * MSE(x^, x_k) + kl * KL(q || N(0, I))   (Eq. 3; 1, 2, 0.5)

The state s the VAE's fusion layers read is the shared `Torso` (the `StateEncoder` every baseline uses) with the
VAE's own parameters, trained by L only: the reference feeds the raw state into Lin(s + e) itself, so a Torso (not
a TorsoMLP, which would put an MLP before the fusion) is the closest stand-in for a grid observation; a torso of
its own keeps TD3's gradients from moving the decoder's input, which would change how stored latents decode.

The dynamics target ds is the change of the vector field the env's spec names `dynamics_features` (the maze's
and the probes' vector features), halved: those features lie in [-1, 1] in every env here (the maze's Box(-1, 1), the
probes' [0, 1]), so (s' - s) / 2 lies in the tanh head's [-1, 1] (the reference wraps its envs in
ScaledStateWrapper for the same reason).
"""

from __future__ import annotations

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp

from envs_jax.spec import EnvSpec
from tart_jax import observations
from tart_jax.baselines import common
from tart_jax.networks import MLP

LOG_STD_MIN, LOG_STD_MAX = -4.0, 15.0  # reference: log_std.clamp(-4, 15)
DELTA_SCALE = 0.5  # ds = (s' - s) * 0.5 keeps the change of [-1, 1] features in [-1, 1] (module docstring)


class ConditionalVAE(nn.Module):
    """The embedding table E and the conditional VAE; methods share one Torso pass (`state_features`).

    Shapes: obs batched (B, ...); features (B, state_dim); embedding (B, embed_dim); continuous x_k (B, C);
    latent z (B, latent_dim); ds (B, vector_dim).
    """

    num_options: int
    embed_dim: int
    latent_dim: int
    continuous_dim: int
    vector_dim: int  # V, the width of the spec's dynamics_features field: the dynamics head predicts its change
    hidden: int
    spec: EnvSpec
    channels: int
    num_blocks: int
    state_dim: int

    def setup(self):
        self.torso = common.Torso(self.spec, self.channels, self.num_blocks, self.state_dim)
        # reference: torch.rand(K, d1) * 2 - 1, "don't initialize near the extremes" of tanh
        uniform = nn.initializers.uniform(scale=2.0)
        self.embeddings = self.param("embeddings", lambda *a: uniform(*a) - 1.0, (self.num_options, self.embed_dim))
        self.encoder_state = nn.Dense(self.hidden)
        self.encoder_action = nn.Dense(self.hidden)
        self.encoder_body = MLP((self.hidden, self.hidden))
        self.encoder_head = nn.Dense(2 * self.latent_dim)  # mu and log sigma
        self.decoder_state = nn.Dense(self.hidden)
        self.decoder_latent = nn.Dense(self.hidden)
        self.decoder_body = MLP((self.hidden, self.hidden))
        self.parameter_head = nn.Dense(self.continuous_dim)
        self.dynamics_head = MLP((self.hidden, self.vector_dim))  # the extra 256-unit layer of the reference

    def state_features(self, obs: common.Obs) -> jax.Array:
        """(B, state_dim): the torso's view of s."""
        return self.torso(obs)

    def table(self) -> jax.Array:
        """(K, embed_dim): the squashed embeddings tanh(E)."""
        return jnp.tanh(self.embeddings)

    def encode(self, features: jax.Array, embedding: jax.Array, continuous: jax.Array):
        """q(z | x_k, s, e_k) -> (mu, log sigma), each (B, latent_dim), log sigma clamped to [-4, 15]."""
        fused = nn.relu(self.encoder_state(jnp.concatenate([features, embedding], -1)))
        fused = fused * nn.relu(self.encoder_action(continuous))  # the reference's product fusion
        mean, log_std = jnp.split(self.encoder_head(nn.relu(self.encoder_body(fused))), 2, axis=-1)
        return mean, jnp.clip(log_std, LOG_STD_MIN, LOG_STD_MAX)

    def decode(self, features: jax.Array, embedding: jax.Array, latent: jax.Array):
        """p(x_k, ds | z, s, e_k) -> (x^ (B, C), ds^ (B, vector_dim)), both tanh-squashed."""
        fused = nn.relu(self.decoder_state(jnp.concatenate([features, embedding], -1)))
        body = nn.relu(self.decoder_body(fused * nn.relu(self.decoder_latent(latent))))
        return jnp.tanh(self.parameter_head(body)), jnp.tanh(self.dynamics_head(body))

    def __call__(self, obs: common.Obs, option: jax.Array, continuous: jax.Array):
        """Encode then decode at the mean (used to create the parameters): (x^, ds^, mu, log sigma)."""
        features = self.state_features(obs)
        embedding = self.table()[option]
        mean, log_std = self.encode(features, embedding, continuous)
        return *self.decode(features, embedding, mean), mean, log_std


def gaussian_kl(mean: jax.Array, log_std: jax.Array) -> jax.Array:
    """KL(N(mu, sigma^2) || N(0, I)) as the reference averages it: -1/2 mean(1 + log sigma^2 - mu^2 - sigma^2)
    over batch and dimensions; inputs (B, latent_dim), output ()."""
    return -0.5 * jnp.mean(1.0 + 2.0 * log_std - mean**2 - jnp.exp(2.0 * log_std))


def dynamics_target(vector: jax.Array, next_vector: jax.Array) -> jax.Array:
    """ds = (s' - s) * DELTA_SCALE of the dynamics features (EnvSpec.dynamics_features) (B, V) -> (B, V) in [-1, 1]."""
    return (next_vector - vector) * DELTA_SCALE


def vae_loss_terms(reconstruction, predicted_delta, mean, log_std, continuous, delta, weights):
    """Eq. (3) from its pieces: x^ and x_k (B, C), ds^ and ds (B, V), mu and log sigma (B, latent_dim);
    weights = (dynamics, parameter, kl). Returns (L (), {"loss_dynamics", "loss_parameter", "loss_kl"}) with
    the unweighted terms."""
    chex.assert_equal_shape([reconstruction, continuous])
    chex.assert_equal_shape([predicted_delta, delta])
    terms = {
        "loss_dynamics": jnp.mean((predicted_delta - delta) ** 2),
        "loss_parameter": jnp.mean((reconstruction - continuous) ** 2),
        "loss_kl": gaussian_kl(mean, log_std),
    }
    dynamics, parameter, kl = weights
    total = dynamics * terms["loss_dynamics"] + parameter * terms["loss_parameter"] + kl * terms["loss_kl"]
    return total, terms


def sample_latent(key: jax.Array, mean: jax.Array, log_std: jax.Array) -> jax.Array:
    """z = mu + sigma * eps, eps ~ N(0, I): the reparameterised sample (B, latent_dim)."""
    return mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape)


def reconstruct(params, vae: ConditionalVAE, batch: common.Transition, key: jax.Array) -> dict:
    """Encode a replay batch's executed actions (x_k = a_c, e_k = tanh(E[option])), sample z and decode it:
    {"reconstruction" x^ (B, C), "predicted" ds^ (B, V), "mean", "log_std", "latent" z (B, latent_dim),
    "delta" the dynamics target ds (B, V)}."""
    features = vae.apply(params, batch.obs, method=vae.state_features)
    embedding = vae.apply(params, method=vae.table)[batch.option]
    mean, log_std = vae.apply(params, features, embedding, batch.continuous, method=vae.encode)
    latent = sample_latent(key, mean, log_std)
    reconstruction, predicted = vae.apply(params, features, embedding, latent, method=vae.decode)
    delta = dynamics_target(
        observations.dynamics_features(vae.spec, batch.obs), observations.dynamics_features(vae.spec, batch.next_obs)
    )
    return {
        "reconstruction": reconstruction,
        "predicted": predicted,
        "mean": mean,
        "log_std": log_std,
        "latent": latent,
        "delta": delta,
    }


def vae_loss(params, vae: ConditionalVAE, batch: common.Transition, key: jax.Array, weights):
    """Eq. (3) on a replay batch, z sampled; returns (L (), terms)."""
    out = reconstruct(params, vae, batch, key)
    return vae_loss_terms(
        out["reconstruction"], out["predicted"], out["mean"], out["log_std"], batch.continuous, out["delta"], weights
    )


def lsc_box(latents: jax.Array, percentile: float) -> tuple[jax.Array, jax.Array]:
    """The latent space constraint's box from N latents (N, latent_dim): per dimension the sorted values at
    border = int(percentile * N / 100) from either end, as the reference's `z_range` indexes them (percentile 2,
    N = 5000: the 100th and the 4899th). Returns (low, high), each (latent_dim,)."""
    count = latents.shape[0]
    border = int(percentile * count / 100)
    ordered = jnp.sort(latents, axis=0)
    return ordered[border], ordered[count - border - 1]


def to_latent(action: jax.Array, low: jax.Array, high: jax.Array) -> jax.Array:
    """The LSC map of a policy output a in [-1, 1]^latent_dim onto the box: z = a (up - lo)/2 + (up + lo)/2."""
    return action * (high - low) / 2 + (high + low) / 2


def to_policy(latent: jax.Array, low: jax.Array, high: jax.Array) -> jax.Array:
    """The inverse of `to_latent` (the reference's `true_parameter_emb`), clipped to the policy's [-1, 1]."""
    return jnp.clip((latent - (high + low) / 2) / ((high - low) / 2), -1.0, 1.0)


def nearest_option(embedding: jax.Array, table: jax.Array, mask: jax.Array) -> jax.Array:
    """The allowed option whose squashed embedding is nearest (L2) to each row of `embedding` (B, embed_dim);
    table (K, embed_dim), mask (B, K) bool -> (B,) int32 (reference `select_discrete_action`, plus the mask)."""
    distance = jnp.sum((embedding[:, None, :] - table[None]) ** 2, axis=-1)  # (B, K)
    return common.masked_argmax(-distance, mask)
