"""What the on-device trainer (`ppo`) carries from step to step and update to update.

`RunnerState` is driver 1's whole state: a `Learner` (what learning changes), a `RolloutCarry` (what one rollout
hands the next) and the env state. The host driver (`host_driver`) keeps the same `Learner` and `RolloutCarry`
and leaves the env state to the host env. `Transition` is one env step of every env, as the rollout stores it.
"""

from __future__ import annotations

import jax
import optax
from flax import struct


@struct.dataclass
class Transition:
    """One env step of every env; leading axes (T, B) once stacked by the rollout scan. Built by keyword
    (`ppo.record`)."""

    obs: dict
    option: jax.Array  # int32: a_d requested
    pre_tanh: jax.Array  # float32[D]: a_c before its tanh
    code: jax.Array  # float32[code_dim]: q_t = sg[c_i] fed to pi_c (Algorithm 1 stores it); width 0 for H-PPO
    code_index: jax.Array  # int32: i_t of Eq. (7)
    log_prob_d: jax.Array
    log_prob_c: jax.Array
    value_d: jax.Array
    value_c: jax.Array
    next_value_d: jax.Array  # V_d(s_{t+1}), from info["final_obs"] where the episode ended
    next_value_c: jax.Array  # V_c's bootstrap at info["final_obs"] (tart.bootstrap_values); used where done
    reward: jax.Array
    terminated: jax.Array
    done: jax.Array
    success: jax.Array  # episode metric, valid where done
    episode_return: jax.Array
    torso_state: jax.Array  # float32[torso_width]: the GRU state before this step (width 0 without a GRU)
    episode_start: jax.Array  # bool: obs starts an episode (the GRU restarts; the loss reruns it from here)


@struct.dataclass
class Learner:
    """What learning changes: the agent's params, the optimizer state and the update count (warm-up included)."""

    params: dict
    opt_state: optax.OptState
    update: jax.Array  # int32


@struct.dataclass
class RolloutCarry:
    """What one rollout hands the next, apart from the env: the current observation, the K - 1 z's of the context,
    the episode-start flags, the last K - 1 observations (and their episode ends) that rebuild the first contexts
    of the next rollout in the loss, and the PRNG key chain. The key lives here, not in `Learner`, because the
    rollout and the epochs draw from one chain (decide splits it per step, the epochs per update): both drivers
    then draw the same keys."""

    obs: dict  # (B, ...)
    z_past: jax.Array  # (B, K - 1, Z) rollout-time z of the episode's previous K - 1 steps
    episode_start: jax.Array  # (B,) bool: obs starts an episode
    obs_history: dict  # (K - 1, B, ...) the last K - 1 observations of the previous rollout
    done_history: jax.Array  # (K - 1, B) bool their episode ends (True before the first rollout)
    key: jax.Array
    # (B, torso_width) the GRU state after the last step (width 0 without a GRU). Last, so that a checkpoint's
    # leaf positions (experiments.harness.checkpointing) are those of runs made before the GRU existed
    torso_state: jax.Array


@struct.dataclass
class RunnerState:
    """Driver 1's state. `params` is the learner's, read by evaluation and checkpoint selection as they read the
    off-policy baselines' states."""

    learner: Learner
    carry: RolloutCarry
    env_state: object

    @property
    def params(self) -> dict:
        return self.learner.params


# Checkpoints written before RunnerState was nested (experiments.harness.progress reads both) hold its leaves in the
# order of the flat dataclass it was: these are its fields, in that order.
FLAT_FIELDS = (
    "params",
    "opt_state",
    "env_state",
    "obs",
    "z_past",
    "episode_start",
    "obs_history",
    "done_history",
    "key",
    "update",
    "torso_state",
)


def to_flat(state: RunnerState) -> tuple:
    """`state`'s parts in the order of `FLAT_FIELDS` (a pytree whose leaves are in the old flat order)."""
    parts = {"env_state": state.env_state}
    for part in (state.learner, state.carry):
        parts |= {name: getattr(part, name) for name in part.__dataclass_fields__}
    return tuple(parts[name] for name in FLAT_FIELDS)


def from_flat(parts: tuple) -> RunnerState:
    """The inverse of `to_flat`."""
    named = dict(zip(FLAT_FIELDS, parts, strict=True))
    learner = Learner(**{name: named[name] for name in ("params", "opt_state", "update")})
    carry = RolloutCarry(**{name: named[name] for name in RolloutCarry.__dataclass_fields__})
    return RunnerState(learner, carry, named["env_state"])
