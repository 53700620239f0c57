"""Driver 2: the PPO trainer (TART, its ablations, H-PPO) stepped from the host, for envs that are not JAX.

`make_host_train(config, host_env, num_seeds=None)` returns `init(key) -> (Learner, RolloutCarry)`,
`update(learner, carry) -> (learner, carry, metrics)` and `resume(carry) -> carry`. One update is a Python loop
of `rollout_steps` steps: the jitted `decide` (tart.act on the whole batch), the host env's step on numpy
actions, the jitted `record` (the Transition and the context update), and then the same jitted `learn` as
driver 1 (ppo.make_parts: GAE per head, the fused Eq. (10) epochs, the carry update). Both drivers call the same
three functions, so on the same env and seed they compute the same update (tests/tart/test_host_driver.py).

Seeds: with `num_seeds=S` the host env holds S * B envs (B = config.num_envs), seed s owning envs s*B .. s*B +
B - 1; every array's batch axis is reshaped to (S, B) for the learner, which is vmapped over seeds, and `init`
takes S keys. One pool then steps every seed's envs at once, the policy runs once per step for all of them.

The host env contract (`envs_jax.host.JaxEnvOnHost` keeps it for a JAX env, `sims.aircombat.host_env.
PoolHostEnv` for the air-combat pool): `spec` (an EnvSpec), `num_envs`, `reset(keys) -> obs` and
`step(keys, (a_d, a_c)) -> (obs, reward, terminated, truncated, info)`, numpy with the batch axis first,
auto-reset in the same step, info["final_obs"] the finished episodes' last observations, per-env metrics
("success", "episode_return") where the env reports them, and optionally info["restarted"] (bool (N,)): an env
whose worker was restarted is cut there as a truncation, which also resets its context. `keys` (N, 2) are the
PRNG keys driver 1 would give each env at that step; an env with its own seeding may ignore them.

Resume (checkpoints): the learner and the carry are saved (experiments.harness.checkpointing flattens them); a host env
cannot be saved, so on resume `resume(carry)` resets it and starts every env's context afresh (its first
observation, episode starts, no carried history). Training continues from the saved learner and key chain;
the episodes in flight at the save are lost.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from envs_jax.spec import MASK
from tart_jax import ppo
from tart_jax.config import TrainConfig

INFO_ARRAYS = ("success", "episode_return")  # the per-env metrics `record` reads, besides final_obs


class HostTrainer(NamedTuple):
    init: Callable  # key (or (S,) keys) -> (Learner, RolloutCarry)
    update: Callable  # (Learner, RolloutCarry) -> (Learner, RolloutCarry, metrics)
    resume: Callable  # RolloutCarry -> RolloutCarry with the host env reset (module docstring)
    template: Callable  # () -> the (Learner, RolloutCarry) shapes and dtypes, for restoring a checkpoint


class SeedBatch:
    """The reshapes between the host env's flat batch (S * B, ...) and the learner's (B, ...) or (S, B, ...)."""

    def __init__(self, num_seeds: int | None, num_envs: int):
        self.num_seeds, self.num_envs = num_seeds, num_envs
        self.total = (num_seeds or 1) * num_envs
        self.map = (lambda f, *a, **kw: f) if num_seeds is None else jax.vmap  # vmap over the seed axis when seeded
        # jitted once: split eagerly under vmap dispatches op by op, every env step
        self._split = jax.jit(self.map(lambda key: jax.random.split(key, num_envs)))
        time_axis = 0 if num_seeds is None else 1  # a seed's records are (T, B): (S, T, B) with the seed axis first
        self.stack = jax.jit(lambda records: jax.tree.map(lambda *xs: jnp.stack(xs, axis=time_axis), *records))

    @classmethod
    def checked(cls, host_env, num_seeds: int | None, num_envs: int) -> SeedBatch:
        """The batch of `num_seeds` x `num_envs`, or an error naming the mismatch with `host_env`."""
        if num_seeds is not None and num_seeds < 1:
            raise ValueError(f"num_seeds must be >= 1 or None, got {num_seeds}")
        batch = cls(num_seeds, num_envs)
        if host_env.num_envs != batch.total:
            seeds = "" if num_seeds is None else f" = {num_seeds} seeds x {num_envs}"
            raise ValueError(
                f"the host env has {host_env.num_envs} envs, the learner needs {batch.total}{seeds} "
                f"(config.num_envs is {num_envs})"
            )
        return batch

    def to_learner(self, tree):
        if self.num_seeds is None:
            return tree
        return jax.tree.map(lambda x: np.reshape(x, (self.num_seeds, self.num_envs, *np.shape(x)[1:])), tree)

    def to_env(self, tree):
        if self.num_seeds is None:
            return tree
        return jax.tree.map(lambda x: np.reshape(x, (self.total, *np.shape(x)[2:])), tree)

    def env_keys(self, keys: jax.Array) -> np.ndarray:
        """Per-env keys (S * B, 2) from per-seed keys: env b of seed s gets split(keys[s], B)[b], as in driver 1."""
        return self.to_env(jax.device_get(self._split(keys)))

    def reset(self, host_env, keys: jax.Array, resume: bool = False):
        """host_env reset from per-seed keys (folded into the resume stream on resume), obs shaped for the learner."""
        if resume:
            keys = jax.device_get(self.map(lambda key: jax.random.fold_in(key, RESUME_STREAM))(keys))
        return self.to_learner(host_env.reset(self.env_keys(keys)))

    def template(self, spec, start: Callable, init_from_obs: Callable):
        """The shapes and dtypes init would give, from the env's spec, without touching the env."""
        lead = (self.num_envs,) if self.num_seeds is None else (self.num_seeds, self.num_envs)
        obs = {
            field.name: jax.ShapeDtypeStruct((*lead, *field.shape), bool if field.kind == MASK else jnp.float32)
            for field in spec.observation
        }
        keys = jax.ShapeDtypeStruct((*lead[:-1], 2), jnp.uint32)
        return jax.eval_shape(lambda key: init_from_obs(*start(key)[::2], obs), keys)


def make_host_train(config: TrainConfig, host_env, num_seeds: int | None = None) -> HostTrainer:
    """(init, update, resume) of the host driver on `host_env` (module docstring); validates the config first."""
    batch = SeedBatch.checked(host_env, num_seeds, config.num_envs)
    parts = ppo.make_parts(config, host_env, None)
    seed_map = batch.map
    decide, record = jax.jit(seed_map(parts.decide)), jax.jit(seed_map(parts.record))
    learn = jax.jit(seed_map(parts.learn))
    init_from_obs, start = jax.jit(seed_map(parts.init_from_obs)), jax.jit(seed_map(parts.start))
    fresh = jax.jit(seed_map(lambda carry, obs: fresh_carry(config, carry, obs)))

    def init(key: jax.Array) -> tuple[ppo.Learner, ppo.RolloutCarry]:
        init_key, reset_key, key = start(key)
        return init_from_obs(init_key, key, batch.reset(host_env, reset_key))

    def ppo_decide(state):
        learner, carry = state
        carry, decision, step_key = decide(learner.params, carry)
        return (learner, carry), decision, (decision["option"], decision["continuous"]), step_key

    def ppo_record(state, decision, step):
        learner, carry = state
        carry, transition = record(learner.params, carry, decision, *step)
        return (learner, carry), transition

    def update(learner: ppo.Learner, carry: ppo.RolloutCarry):
        (learner, carry), trajectory = host_rollout(
            host_env, batch, config.rollout_steps, ppo_decide, ppo_record, (learner, carry)
        )
        return learn(learner, carry, trajectory)

    def resume(carry: ppo.RolloutCarry) -> ppo.RolloutCarry:
        return fresh(carry, batch.reset(host_env, carry.key, resume=True))

    return HostTrainer(init, update, resume, lambda: batch.template(host_env.spec, start, init_from_obs))


def host_rollout(host_env, batch: SeedBatch, steps: int, decide: Callable, record: Callable, state):
    """`steps` steps of `host_env` driven by the jitted pieces: decide(state) -> (state, decision, action,
    step_key), the env step on numpy, record(state, decision, (obs, reward, terminated, truncated, info)) ->
    (state, record); returns (state, the records stacked over time). A restarted env arrives as a truncation."""
    records = []
    for _ in range(steps):
        state, decision, action, step_key = decide(state)
        obs, reward, terminated, truncated, info = host_env.step(
            batch.env_keys(step_key), batch.to_env(jax.device_get(action))
        )
        truncated = np.asarray(truncated) | np.asarray(info.get("restarted", False))
        info = {"final_obs": info["final_obs"], **{name: info[name] for name in INFO_ARRAYS if name in info}}
        state, step_record = record(state, decision, batch.to_learner((obs, reward, terminated, truncated, info)))
        records.append(step_record)
    return state, batch.stack(records)


def make_offpolicy_host_train(
    algorithm, train_config: TrainConfig, config, host_env, total_steps: int, num_seeds: int | None = None
) -> HostTrainer:
    """The off-policy loop (tart_jax.baselines.offpolicy: PADDPG, P-DQN, MP-DQN, HyAR) driven from the host:
    (init, update, resume, template) as `make_host_train`, on one `OffPolicyState` per seed (its env_state None).

    The same jitted decide, record and learn as driver 1's `lax.scan`: decide returns the action and the keys
    (not the state, so the replay buffer is never copied out of a per-step call), record and learn take the
    state donated, so the replay is updated in place. resume(state) resets the host env and carries the
    replay, the learner and the counters on (episode returns restart at 0).
    """
    from tart_jax.baselines import offpolicy

    batch = SeedBatch.checked(host_env, num_seeds, train_config.num_envs)
    parts = offpolicy.make_parts(algorithm, train_config, config, host_env, None, total_steps)
    seed_map = batch.map
    decide = jax.jit(seed_map(parts.decide))
    record = jax.jit(seed_map(parts.record), donate_argnums=0)
    learn = jax.jit(seed_map(parts.learn), donate_argnums=0)
    start, init_from_obs = jax.jit(seed_map(parts.start)), jax.jit(seed_map(parts.init_from_obs))

    def offpolicy_decide(state):
        decision, action, key, step_key = decide(state)
        return state.replace(key=key), decision, action, step_key

    def offpolicy_record(state, decision, step):
        return record(state, decision, *step)

    def init(key: jax.Array):
        agent_key, reset_key, key = start(key)
        return init_from_obs(agent_key, key, batch.reset(host_env, reset_key))

    def update(state):
        state, stats = host_rollout(
            host_env, batch, train_config.rollout_steps, offpolicy_decide, offpolicy_record, state
        )
        return learn(state, stats)

    def resume(state):
        obs = batch.reset(host_env, state.key, resume=True)
        return state.replace(obs=jax.tree.map(jnp.asarray, obs), episode_return=jnp.zeros_like(state.episode_return))

    return HostTrainer(init, update, resume, lambda: batch.template(host_env.spec, start, init_from_obs))


RESUME_STREAM = 0x5E5  # fold_in constant of the reset keys on resume: a stream the rollout's splits never draw


def fresh_carry(config: TrainConfig, carry: ppo.RolloutCarry, obs: dict) -> ppo.RolloutCarry:
    """`carry` restarted at `obs` (B, ...): every env at an episode start, no carried history (done_history
    True, so the loss treats the carried slots as belonging to other episodes); the key chain is kept."""
    k = config.history_len
    return carry.replace(
        obs=obs,
        z_past=jnp.zeros_like(carry.z_past),
        episode_start=jnp.ones_like(carry.episode_start),
        torso_state=jnp.zeros_like(carry.torso_state),
        obs_history=jax.tree.map(lambda x: jnp.repeat(x[None], k - 1, axis=0), obs),
        done_history=jnp.ones_like(carry.done_history),
    )
