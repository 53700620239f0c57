"""The fused loss of one minibatch, Eq. (10): L_total = w_RL * L_RL + lambda_NCE * L_NCE + lambda_VQ * L_VQ.

L_RL (Sec. III-D) is the two clipped PPO terms of the factorized policy (pi_d on its advantage from V_d, pi_c on
its own from V_c), the two value losses and the entropy bonuses; L_NCE and L_VQ are `representation`'s. The
trainer takes ONE gradient step of the sum (`ppo.epochs`); w_RL = 0 in the warm-up stage.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from tart_jax import distributions, losses, observations, representation, tart
from tart_jax.config import TrainConfig
from tart_jax.trainer_state import Transition


def normalize(advantages: jax.Array) -> jax.Array:
    return (advantages - advantages.mean()) / (advantages.std() + 1e-8)


def make_loss_fn(config: TrainConfig, agent: tart.Agent, terms: tuple[str, ...] = ("rl", "nce", "vq")):
    """loss_fn(params, batch, rl_weight, key) -> (loss, (metrics, restart)): Eq. (10) on one minibatch.

    `terms` (static) picks the parts computed: the trainer uses all three in ONE step; the benchmark builds
    three single-term steps from the same function to compare. batch holds "transition" (T, Bm, ...),
    "advantages_d/c", "returns_d/c" (T, Bm) and, with a representation, "obs_ext" (K - 1 + T, Bm, ...) and
    "done_ext" (K - 1 + T, Bm). rl_weight () scales L_RL (0 in the warm-up stage).
    """
    k = config.history_len
    # "batch": ppo.advantages standardised them over the whole rollout already
    standardize = normalize if config.advantage_norm == "minibatch" else (lambda advantages: advantages)

    def rl_loss(params, z: jax.Array, batch: dict):
        """L_RL: the two clipped PPO terms, the two value losses and the entropy bonuses (Sec. III-D)."""
        transition: Transition = batch["transition"]
        z = tart.torso_sequence(agent, params, z, transition.torso_state, transition.episode_start)
        logits = agent.apply(params, z, method=tart.Agent.discrete_logits)
        mask = observations.action_mask(agent.spec, transition.obs)
        discrete = distributions.masked_categorical(logits, mask)
        continuous = tart.continuous_policy(agent, params, z, transition.option, transition.code)
        value_d, value_c = agent.apply(params, z, transition.option, transition.code, method=tart.Agent.values)
        loss_d, aux_d = losses.ppo_policy_loss(
            discrete.log_prob(transition.option),
            transition.log_prob_d,
            standardize(batch["advantages_d"]),
            config.clip_eps,
        )
        loss_c, aux_c = losses.ppo_policy_loss(
            continuous.log_prob_pre_tanh(transition.pre_tanh),
            transition.log_prob_c,
            standardize(batch["advantages_c"]),
            config.clip_eps,
        )
        loss_v = losses.value_loss(value_d, transition.value_d, batch["returns_d"], config.clip_eps)
        loss_v = loss_v + losses.value_loss(value_c, transition.value_c, batch["returns_c"], config.clip_eps)
        if config.entropy_steps_discrete == "choice":  # only where pi_d has a choice to keep open
            entropy_d = losses.masked_mean(discrete.entropy(), mask.sum(-1) >= 2)
        else:
            entropy_d = discrete.entropy().mean()
        entropy_c = continuous.base_entropy().mean()
        loss_rl = loss_d + loss_c + config.value_coef * loss_v
        loss_rl = loss_rl - config.entropy_coef_discrete * entropy_d - config.entropy_coef_continuous * entropy_c
        metrics = {
            "loss_policy_discrete": loss_d,
            "loss_policy_continuous": loss_c,
            "loss_value": loss_v,
            "entropy_discrete": entropy_d,
            "entropy_continuous": entropy_c,
            "approx_kl_discrete": aux_d["approx_kl"],
            "approx_kl_continuous": aux_c["approx_kl"],
        }
        return loss_rl, metrics

    def loss_fn(params, batch: dict, rl_weight: jax.Array, key: jax.Array):
        transition: Transition = batch["transition"]
        if config.use_representation:
            z_ext = agent.apply(params, batch["obs_ext"], method=tart.Agent.encode)  # (K - 1 + T, Bm, Z)
            z = z_ext[k - 1 :]
        else:
            z = agent.apply(params, transition.obs, method=tart.Agent.encode)  # (T, Bm, Z)
        total, metrics, restart = jnp.float32(0.0), {}, {}
        if "rl" in terms:
            loss_rl, metrics = rl_loss(params, z, batch)
            total = total + rl_weight * loss_rl
        if config.use_representation and ("nce" in terms or "vq" in terms):
            loss_rep, (rep_metrics, restart) = representation.representation_loss(
                agent, params, z_ext, batch["done_ext"], transition.option, transition.pre_tanh, key, terms
            )
            total = total + loss_rep
            metrics |= rep_metrics
        metrics["loss_total"] = total
        return total, (metrics, restart)

    return loss_fn
