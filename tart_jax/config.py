"""The one frozen config of the on-policy trainer (TART and H-PPO), and the algorithms it names.

The paper (Sec. III, Algorithm 1) leaves most hyperparameters out; the values chosen here are marked
"(our choice)" with the reason. `config_for(algo, **overrides)` gives the config of one algorithm of
Table I that shares this trainer:

| algo          | representation (phi -> H, P, W, codebook) | L_NCE | L_VQ | pi_c, V_c conditioned on   |
|---------------|--------------------------------------------|-------|------|-----------------------------|
| `tart`        | yes                                        | yes   | yes  | a_d, q = sg[c_i] (Eq. 8)    |
| `tart-no-nce` | yes                                        | no    | yes  | a_d, q = sg[c_i]            |
| `tart-no-vq`  | yes (no codebook)                          | yes   | no   | a_d, sg[h_t] (unquantized)  |
| `hppo`        | no (Fan et al. 2019)                       | no    | no   | nothing: pi_c(a_c \\| s)    |
| `tart-no-rep` | no (a control the paper lacks)             | no    | no   | a_d only (one-hot)          |

`tart-no-rep` is H-PPO whose pi_c and V_c read the one-hot a_d: what TART's code adds over plain a_d
conditioning is TART against it, what a_d conditioning adds is it against H-PPO.
"""

from __future__ import annotations

import dataclasses
import math

ALGORITHMS = ("tart", "tart-no-nce", "tart-no-vq", "hppo", "tart-no-rep")
TORSOS = ("mlp", "gru")
HARD_NEGATIVES = ("none", "reversed")
ENTROPY_STEPS = ("all", "choice")
ADVANTAGE_NORMS = ("minibatch", "batch")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Hyperparameters of one training run (one field, one comment)."""

    # --- rollout and PPO
    num_envs: int = 64  # parallel envs per seed
    rollout_steps: int = 32  # T: env steps per env between updates
    updates_per_chunk: int = 10  # updates per update_chunk call (one lax.scan)
    num_epochs: int = 4  # passes over each rollout
    num_minibatches: int = 4  # minibatches per pass; a minibatch is num_envs / num_minibatches whole env columns
    learning_rate: float = 3e-4  # Adam step size
    max_grad_norm: float = 0.5  # global gradient-norm clip
    gamma: float = 0.99  # discount
    gae_lambda: float = 0.95  # GAE lambda
    clip_eps: float = 0.2  # PPO ratio clip, also used for the value clip
    value_coef: float = 0.5  # weight of the two value losses
    entropy_coef_discrete: float = 0.01  # entropy bonus of pi_d
    entropy_coef_continuous: float = 0.001  # entropy bonus of pi_c (its Gaussian's closed form)
    # the steps pi_d's entropy bonus is averaged over: "all", or "choice", those whose mask allows >= 2 options (our
    # addition: where most steps offer one option, as the air combat's 2-9 %, the mean over all steps dilutes the bonus)
    entropy_steps_discrete: str = "all"
    # where the PPO advantages are standardised: over each "minibatch" (the usual PPO recipe) or the whole "batch"
    # (our addition: a rare large return, a kill, is then not magnified by a minibatch that happens to lack others)
    advantage_norm: str = "minibatch"
    # --- networks
    channels: int = 8  # conv channels of phi (the paper preset uses Learn-to-Follow's 64)
    num_blocks: int = 0  # residual blocks of phi (XLA:CPU runs 16-channel block gradients ~10x slower in scans)
    state_dim: int = 128  # z = phi(s)
    hidden: int = 128  # width of actor, critic and projector MLPs
    torso: str = "mlp"  # between phi and the actor / critic heads: "mlp" (none: the heads read z) or "gru"
    # (Bae et al. 2023's GRU-MLP policy, as LAG's: one GRU(gru_hidden) whose state the rollout carries)
    gru_hidden: int = 128  # the GRU's width (LAG: 128)
    gru_chunk_len: int = 8  # the loss reruns the GRU over chunks of this many steps from the stored states
    # (LAG's data_chunk_length 8: truncated backpropagation through time)
    # --- TART's representation (Sec. III-A..C)
    use_representation: bool = True  # False: H-PPO, no encoders psi/H/P/codebook and no conditioning of pi_c, V_c
    use_nce: bool = True  # L_NCE of Eq. (6) in the loss (False: TART w/o L_NCE)
    use_vq: bool = True  # quantize h_t with the codebook and add L_VQ of Eq. (9) (False: TART w/o L_VQ)
    # pi_c and V_c read the one-hot a_d (TART and its ablations always; without the representation: tart-no-rep)
    condition_on_option: bool = True
    history_len: int = 4  # K: states in the context and continuous actions in the future segment (our choice)
    # extra InfoNCE negatives per anchor (our addition; the paper's in-batch negatives only: "none"):
    # "reversed", the anchor's own future window in reverse time order (same actions, wrong order)
    nce_hard_negatives: str = "none"
    action_embed_dim: int = 16  # width of u_d = psi_d(a_d) and u_c = psi_c(a_c) (our choice)
    code_dim: int = 32  # d: width of h_t, p_t and the codebook entries (our choice)
    num_codes: int = 16  # M: codebook entries, tactical modes (our choice; perplexity and dead codes are logged)
    codebook_init_std: float = 0.1  # sigma of c_i ~ N(0, sigma^2 I) (Algorithm 1); near h's initial scale
    codebook_restart: bool = True  # move codes no context chose in an epoch onto batch contexts (our remedy
    # against codebook collapse; False = the paper's plain VQ, which collapses to 1 code on the Easy maze)
    temperature: float = 0.1  # tau of sim(x, y) = x^T W y / tau (our choice, the usual InfoNCE value)
    nce_envs: int = 16  # env columns per InfoNCE batch (T * nce_envs segments; bounds the N x N similarity)
    positive_window: int = 1  # segments up to this many steps apart in one episode are positives (TACO-style)
    vq_beta: float = 0.25  # beta, the commitment weight of Eq. (9) (van den Oord et al. 2017's value)
    lambda_nce: float = 0.1  # lambda_NCE of Eq. (10) (our choice: NCE's gradient stays below the PPO terms)
    lambda_vq: float = 0.5  # lambda_VQ of Eq. (10) (our choice)
    warmup_updates: int = 5  # stage 1: updates that fit only the representation on exploratory rollouts
    # (Algorithm 1; the initial near-uniform policy explores, its env steps count toward the budget)

    @property
    def batch_size(self) -> int:
        return self.num_envs * self.rollout_steps

    @property
    def envs_per_minibatch(self) -> int:
        if self.num_envs % self.num_minibatches:
            raise ValueError(
                f"num_envs = {self.num_envs} is not divisible by num_minibatches = {self.num_minibatches} "
                "(a minibatch holds whole env columns, so InfoNCE sees contiguous segments)"
            )
        return self.num_envs // self.num_minibatches

    @property
    def torso_width(self) -> int:
        """Width of the recurrent state the rollout carries per env (0 without a GRU)."""
        return self.gru_hidden if self.torso == "gru" else 0

    @property
    def conditions_on_code(self) -> bool:
        """pi_c and V_c see the code q: TART and its ablations."""
        return self.use_representation

    @property
    def conditions_on_option(self) -> bool:
        """pi_c and V_c see a_d: TART, its ablations and tart-no-rep (not H-PPO)."""
        return self.use_representation or self.condition_on_option

    def validate(self) -> TrainConfig:
        """Raise ValueError naming the field of a bad value; returns self."""
        for field in dataclasses.fields(self):  # inf passes the range checks below and NaN would fail them unnamed
            value = getattr(self, field.name)
            if isinstance(value, float) and not math.isfinite(value):
                raise ValueError(f"{field.name} must be finite, got {value}")
        positive = (
            "num_envs",
            "rollout_steps",
            "updates_per_chunk",
            "num_epochs",
            "num_minibatches",
            "channels",
            "state_dim",
            "hidden",
            "gru_hidden",
            "gru_chunk_len",
            "history_len",
            "action_embed_dim",
            "code_dim",
            "num_codes",
            "nce_envs",
        )
        for name in positive:
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("num_blocks", "positive_window", "warmup_updates"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        for name in ("learning_rate", "max_grad_norm", "clip_eps", "temperature", "codebook_init_std", "vq_beta"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        for name in ("value_coef", "entropy_coef_discrete", "entropy_coef_continuous", "lambda_nce", "lambda_vq"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.clip_eps >= 1:  # the ratio clip [1 - eps, 1 + eps]: at eps >= 1 nothing is clipped from below
            raise ValueError(f"clip_eps must be in (0, 1), got {self.clip_eps}")
        if self.temperature < 1e-4:  # sim / tau overflows float32 long before: logits of 1e30 are inf
            raise ValueError(f"temperature must be >= 1e-4, got {self.temperature}")
        if not (0 < self.gamma <= 1):
            raise ValueError(f"gamma must satisfy 0 < gamma <= 1, got {self.gamma}")
        if not (0 <= self.gae_lambda <= 1):
            raise ValueError(f"gae_lambda must satisfy 0 <= gae_lambda <= 1, got {self.gae_lambda}")
        if not self.use_representation and (self.use_nce or self.use_vq):
            raise ValueError("use_nce and use_vq need use_representation=True (H-PPO has no representation)")
        if self.use_representation and not self.condition_on_option:
            raise ValueError("condition_on_option=False needs use_representation=False (TART's pi_c reads a_d)")
        choices = {
            "nce_hard_negatives": HARD_NEGATIVES,
            "entropy_steps_discrete": ENTROPY_STEPS,
            "advantage_norm": ADVANTAGE_NORMS,
            "torso": TORSOS,
        }
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name} must be one of {list(allowed)}, got {getattr(self, name)!r}")
        if self.nce_hard_negatives != "none" and self.history_len < 2:
            raise ValueError(
                "nce_hard_negatives='reversed' needs history_len >= 2 (a window of one action has no order)"
            )
        if self.torso == "gru" and self.rollout_steps % self.gru_chunk_len:
            raise ValueError(
                f"rollout_steps = {self.rollout_steps} is not divisible by gru_chunk_len = {self.gru_chunk_len} "
                "(the loss reruns the GRU over whole chunks of the rollout)"
            )
        if self.history_len > self.rollout_steps:
            raise ValueError(f"history_len = {self.history_len} must be <= rollout_steps = {self.rollout_steps}")
        if self.envs_per_minibatch % min(self.nce_envs, self.envs_per_minibatch):
            raise ValueError(
                f"envs per minibatch = {self.envs_per_minibatch} is not divisible by nce_envs = {self.nce_envs}"
            )
        return self


_ALGORITHM_SWITCHES = {
    "tart": {},
    "tart-no-nce": {"use_nce": False},
    "tart-no-vq": {"use_vq": False},
    "hppo": {
        "use_representation": False,
        "use_nce": False,
        "use_vq": False,
        "condition_on_option": False,
        "warmup_updates": 0,
    },
    "tart-no-rep": {"use_representation": False, "use_nce": False, "use_vq": False, "warmup_updates": 0},
}


def configured(cls, values_by_algo: dict, algo: str, overrides: dict, kind: str = "algo"):
    """`cls(**values_by_algo[algo], **overrides).validate()`, with clear errors for an unknown algo or field."""
    if algo not in values_by_algo:
        raise ValueError(f"unknown {kind} {algo!r}; choose one of {list(values_by_algo)}")
    unknown = set(overrides) - {field.name for field in dataclasses.fields(cls)}
    if unknown:
        raise ValueError(f"unknown {cls.__name__} fields {sorted(unknown)}")
    return cls(**{**values_by_algo[algo], **overrides}).validate()


def config_for(algo: str, **overrides) -> TrainConfig:
    """The validated TrainConfig of `algo` (one of ALGORITHMS), with field overrides on top."""
    return configured(TrainConfig, _ALGORITHM_SWITCHES, algo, overrides)


def algo_of(config: TrainConfig) -> str:
    """The ALGORITHMS name whose switches `config` has (for labels and file names)."""
    switches = (config.use_representation, config.use_nce, config.use_vq)
    names = {(True, True, True): "tart", (True, False, True): "tart-no-nce", (True, True, False): "tart-no-vq"}
    if not config.use_representation:
        return "tart-no-rep" if config.condition_on_option else "hppo"
    return names.get(switches, "tart-custom")
