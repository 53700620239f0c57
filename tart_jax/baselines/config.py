"""The frozen config of the off-policy baselines (PADDPG, P-DQN, MP-DQN, HyAR); one field, one comment.

Shared with TART through `TrainConfig`: num_envs, rollout_steps and updates_per_chunk (one loop update =
rollout_steps vectorized env steps of num_envs envs, then `gradient_steps` learning steps), gamma, and the
torso (channels, num_blocks, state_dim) so every method sees the same observation through the same encoder.
`offpolicy_config_for(algo, **overrides)` gives each algorithm its paper / reference-code values (cited).

Exploration schedules: the papers anneal over EPISODES (P-DQN and PADDPG: epsilon 1 -> 0.01 over 1000 of
20000 training episodes on Platform; HyAR: sigma 1 -> 0.1 over 1000 episodes), i.e. over the first 5 % of
P-DQN's run. We convert by that fraction of the training budget, not by episode count (a maze episode is up
to 100 steps, a Platform one ~10-250): `exploration_fraction` of the env steps per seed (5 %).
"""

from __future__ import annotations

import dataclasses
import math

OFF_POLICY_ALGORITHMS = ("paddpg", "pdqn", "mpdqn", "hyar")


@dataclasses.dataclass(frozen=True)
class OffPolicyConfig:
    """Hyperparameters of the off-policy loop and its learners."""

    # --- replay and the loop
    replay_size: int = 16_384  # transitions per seed, a multiple of num_envs (P-DQN: 10k-20k; HyAR: 1e5). A maze
    # transition (obs and next obs) is ~2 KB, so 16k rows are ~34 MB per seed, in memory and in each checkpoint
    replay_batch: int = 128  # transitions per learning step (P-DQN, HyAR's TD3: 128; PADDPG: 32)
    learning_starts: int = 1024  # env steps per seed before the first learning step (P-DQN: 500, HyAR: 128)
    gradient_steps: int = 64  # learning steps per loop update: one per 32 env steps at 64 envs x 32 steps (our
    # choice for the maze budget; the references take one per env step of a single env, which at 200k env steps
    # per seed on a 2-core CPU would take hours; P-DQN solved Easy at seed 0 with 64: docs/baselines.md)
    exploration_fraction: float = 0.05  # exploration anneals over this share of the env steps (module docstring)
    # --- networks (the torso is TrainConfig's; these are the heads behind it)
    hidden: int = 256  # width of actor / critic / VAE layers (HyAR: 256; P-DQN: 128-256)
    # --- optimization
    critic_lr: float = 1e-3  # Q-network / critic step size (P-DQN, PADDPG: 1e-3; HyAR's TD3: 3e-4)
    actor_lr: float = 1e-4  # parameter network / actor step size (P-DQN, PADDPG: 1e-4; HyAR: 3e-4)
    max_grad_norm: float = 10.0  # global-norm clip of every network (P-DQN, PADDPG, HyAR's actor: 10)
    tau_critic: float = 0.01  # soft target update of the critic (PADDPG, HyAR-repo P-DQN: 0.01)
    tau_actor: float = 0.001  # soft target update of the actor / parameter network (P-DQN Platform: 0.001)
    # --- exploration
    epsilon_start: float = 1.0  # epsilon-greedy over options (P-DQN, PADDPG)
    epsilon_end: float = 0.01
    noise_start: float = 1.0  # Gaussian exploration std on continuous outputs (HyAR: 1 -> 0.1)
    noise_end: float = 0.1
    # --- TD3 (HyAR's latent TD3)
    policy_noise: float = 0.1  # target policy smoothing std (HyAR reference: 0.1)
    noise_clip: float = 0.5  # ... clipped at +-0.5
    policy_delay: int = 2  # actor and targets updated every 2 critic steps
    # --- HyAR's representation (Li et al. 2022; TJU-DRL-LAB reference code)
    embed_dim: int = 6  # discrete-action embedding table K x 6, used as tanh(E)
    latent_dim: int = 6  # continuous latent z
    vae_lr: float = 1e-4  # VAE Adam step size (one optimizer kept across steps: the reference code re-creates
    # Adam every step, a bug we do not reproduce)
    vae_batch: int = 64  # VAE batch (reference: 64)
    vae_pretrain_steps: int = 2000  # VAE steps on the random warm-up data before TD3 starts (reference: 5000;
    # scaled with the maze budget; HyAR's tuned value is 320: _ALGORITHM_VALUES)
    vae_every: int = 10  # after the warm-up, one VAE step per this many learning steps (reference: every 10
    # episodes, converted by fraction like the schedules)
    dynamics_weight: float = 1.0  # L = dynamics * MSE(ds) + parameter * MSE(x) + kl * KL (reference: 1, 2, 0.5)
    parameter_weight: float = 2.0
    kl_weight: float = 0.5
    lsc_samples: int = 4096  # latents encoded to find the 2nd-98th percentile box of the latent constraint
    lsc_percentile: float = 2.0  # the box is [p, 100 - p] per latent dimension (reference: 2)
    relabel: bool = True  # relabel stored latent actions that no longer decode to the executed action (reference)

    def validate(self) -> OffPolicyConfig:
        """Raise ValueError naming the field of a bad value; returns self."""
        for field in dataclasses.fields(self):  # inf passes the range checks below and NaN would fail them unnamed
            value = getattr(self, field.name)
            if isinstance(value, float) and not math.isfinite(value):
                raise ValueError(f"offpolicy.{field.name} must be finite, got {value}")
        for name in (
            "replay_size",
            "replay_batch",
            "gradient_steps",
            "hidden",
            "policy_delay",
            "embed_dim",
            "latent_dim",
            "vae_batch",
            "vae_every",
            "lsc_samples",
        ):
            if getattr(self, name) < 1:
                raise ValueError(f"offpolicy.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("learning_starts", "vae_pretrain_steps"):
            if getattr(self, name) < 0:
                raise ValueError(f"offpolicy.{name} must be >= 0, got {getattr(self, name)}")
        for name in ("critic_lr", "actor_lr", "vae_lr", "max_grad_norm"):
            if not getattr(self, name) > 0:
                raise ValueError(f"offpolicy.{name} must be > 0, got {getattr(self, name)}")
        for name in ("tau_critic", "tau_actor", "exploration_fraction"):
            if not 0 < getattr(self, name) <= 1:
                raise ValueError(f"offpolicy.{name} must be in (0, 1], got {getattr(self, name)}")
        for name in ("epsilon_start", "epsilon_end"):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"offpolicy.{name} must be a probability in [0, 1], got {getattr(self, name)}")
        for name in ("noise_start", "noise_end", "policy_noise", "noise_clip"):
            if getattr(self, name) < 0:
                raise ValueError(
                    f"offpolicy.{name} must be >= 0 (a standard deviation or its clip), got {getattr(self, name)}"
                )
        if not 0 < self.lsc_percentile < 50:
            raise ValueError(f"offpolicy.lsc_percentile must be in (0, 50), got {self.lsc_percentile}")
        return self


# Each algorithm's own values where its paper / reference code states them (the rest: the defaults above).
_ALGORITHM_VALUES = {
    # P-DQN (Xiong et al. 2018; cycraig/MP-DQN Platform): lr 1e-3 / 1e-4, tau 0.1 / 0.001, batch 128
    "pdqn": {"critic_lr": 1e-3, "actor_lr": 1e-4, "tau_critic": 0.1, "tau_actor": 0.001},
    "mpdqn": {"critic_lr": 1e-3, "actor_lr": 1e-4, "tau_critic": 0.1, "tau_actor": 0.001},
    # PADDPG (Hausknecht & Stone 2016; cycraig Platform defaults): batch 32, lr 1e-3 / 1e-4, tau 0.01 / 0.01
    "paddpg": {"replay_batch": 32, "critic_lr": 1e-3, "actor_lr": 1e-4, "tau_critic": 0.01, "tau_actor": 0.01},
    # HyAR (Li et al. 2022; TJU-DRL-LAB): TD3 256-256, lr 3e-4, tau 0.005, noise 0.1 clipped 0.5, delay 2.
    # Tuned on Easy, seed 0 (docs/baselines.md): noise anneals over 25 % of the budget after a 320-step VAE
    # warm-up (5 loop updates); with 5 % after 2000 steps the latent critic never learned which heading pays
    # (its argmax agreed with the waypoint in 35 % of states) and success fell to 0.13
    "hyar": {
        "critic_lr": 3e-4,
        "actor_lr": 3e-4,
        "tau_critic": 0.005,
        "tau_actor": 0.005,
        "vae_pretrain_steps": 320,
        "exploration_fraction": 0.25,
    },
}


def offpolicy_config_for(algo: str, **overrides) -> OffPolicyConfig:
    """The validated OffPolicyConfig of `algo` (one of OFF_POLICY_ALGORITHMS), with field overrides on top."""
    from tart_jax.config import configured

    return configured(OffPolicyConfig, _ALGORITHM_VALUES, algo, overrides, kind="off-policy algo")
