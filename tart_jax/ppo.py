"""The on-device TART-PPO trainer (Algorithm 1), shared by TART, its ablations and H-PPO.

`make_train(config, env, env_params)` returns `init(key) -> RunnerState` and
`update_chunk(state) -> (state, metrics)`, a `lax.scan` over `updates_per_chunk` updates. Both are pure: callers
`jit` them and `vmap` them over seeds. This module reads top to bottom in the order one update runs:

| Algorithm 1 | here |
|---|---|
| Init actor, critic, encoders, projectors, codebook | `start`, `init_from_obs` |
| observe s_t; a_d ~ pi_d; z_t, u_d, h_t; i_t, q_t = sg[c_i]; a_c ~ pi_c | `decide` (`tart.act`) |
| execute a_d, a_c; observe r_t, s_{t+1}; store {s, a_d, a_c, r, s', q_t, log pi_d, log pi_c} | `env_step`, `record` |
| (the returns PPO's objective needs) | `advantages`: GAE per value head |
| update pi_d, pi_c, V with PPO; update phi, psi, H, P with Eqs. (6), (9) | `epochs`: ONE fused loss, Eq. (10) |
| stage 1 (warm-up): only the representation | `epochs`: w_RL = 0 for `warmup_updates` |
| (the next rollout's first contexts) | `finish_update` |

The fused loss of one minibatch (`objective.make_loss_fn`), Eq. (10):

    L_total = w_RL * L_RL + lambda_NCE * L_NCE + lambda_VQ * L_VQ,

where w_RL = 0 during the `warmup_updates` of stage 1 (only the representation is fit, on the rollouts of the
initial, near-uniform policy) and 1 afterwards (stage 2): one gradient step fits the policy, the critic and the
representation at once, where Algorithm 1 interleaves them.

A minibatch is a set of whole env columns (num_envs / num_minibatches envs, all T steps), so InfoNCE sees
contiguous segments with in-batch negatives from other steps and envs. The carry holds the last K - 1
observations of the previous rollout, so contexts at the rollout start are rebuilt from real states.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp
import optax

from envs_jax.spec import spec_of
from tart_jax import losses, objective, observations, representation, tart
from tart_jax.batched_init import batched_draws
from tart_jax.config import TrainConfig
from tart_jax.trainer_state import Learner, RolloutCarry, RunnerState, Transition

__all__ = ["Learner", "RolloutCarry", "RunnerState", "Transition", "TrainerParts", "make_parts", "make_train"]


# --- Init ---------------------------------------------------------------------------------------------------------


def start(key: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(init_key, reset_key, key): the keys of init, in driver 1's order."""
    key, init_key, reset_key = jax.random.split(key, 3)
    return init_key, reset_key, key


def init_from_obs(config: TrainConfig, agent: tart.Agent, optimizer, init_key, key, obs: dict):
    """(Learner, RolloutCarry) for the first observations obs (B, ...) of a fresh run."""
    k = config.history_len
    params = batched_draws(agent.init)(init_key, obs)  # the same values as agent.init, a third the compile
    carry = RolloutCarry(
        obs=obs,
        z_past=jnp.zeros((config.num_envs, k - 1, config.state_dim)),
        episode_start=jnp.ones((config.num_envs,), bool),
        torso_state=tart.initial_torso_state(config, config.num_envs),
        obs_history=jax.tree.map(lambda x: jnp.repeat(x[None], k - 1, axis=0), obs),
        done_history=jnp.ones((k - 1, config.num_envs), bool),
        key=key,
    )
    return Learner(params, optimizer.init(params), jnp.int32(0)), carry


# --- The rollout --------------------------------------------------------------------------------------------------


def decide(agent: tart.Agent, params, carry: RolloutCarry):
    """One decision of every env (`tart.act`): the carry with its key advanced, the decision (its "continuous" is
    the env's a_c, in the spec's box) and the key of the env step."""
    key, act_key, step_key = jax.random.split(carry.key, 3)
    decision = tart.act(agent, params, carry.obs, carry.z_past, carry.torso_state, carry.episode_start, act_key)
    return carry.replace(key=key), decision, step_key


def record(
    agent: tart.Agent, params, carry: RolloutCarry, decision: dict, obs, reward, terminated, truncated, info: dict
) -> tuple[RolloutCarry, Transition]:
    """The step's Transition and the context update: obs, the K - 1 z's and the episode starts move on.
    info["final_obs"] is the finished episode's last observation (auto-reset contract of envs_jax.core)."""
    # bootstrap from the finished episode's last observation (only termination zeroes it, in gae)
    next_value_d, next_value_c = tart.bootstrap_values(agent, params, info["final_obs"], decision["torso_state"])
    done = terminated | truncated
    transition = Transition(
        obs=carry.obs,
        option=decision["option"],
        pre_tanh=decision["pre_tanh"],
        code=decision["code"],
        code_index=decision["code_index"],
        log_prob_d=decision["log_prob_d"],
        log_prob_c=decision["log_prob_c"],
        value_d=decision["value_d"],
        value_c=decision["value_c"],
        next_value_d=next_value_d,
        next_value_c=next_value_c,
        reward=reward,
        terminated=terminated,
        done=done,
        success=episode_metric(info, "success"),
        episode_return=episode_metric(info, "episode_return"),
        torso_state=carry.torso_state,
        episode_start=carry.episode_start,
    )
    carry = carry.replace(
        obs=obs, z_past=decision["z_window"][:, 1:], episode_start=done, torso_state=decision["torso_state"]
    )
    return carry, transition


def env_step(config: TrainConfig, agent: tart.Agent, env, env_params, runner: RunnerState, _):
    """`decide`, one vmapped env step, `record`: driver 1's step of every env."""
    carry, decision, step_key = decide(agent, runner.params, runner.carry)
    action = (decision["option"], decision["continuous"])
    obs, env_state, reward, terminated, truncated, info = jax.vmap(env.step, (0, 0, 0, None))(
        jax.random.split(step_key, config.num_envs), runner.env_state, action, env_params
    )
    carry, transition = record(agent, runner.params, carry, decision, obs, reward, terminated, truncated, info)
    return RunnerState(runner.learner, carry, env_state), transition


def episode_metric(info: dict, name: str) -> jax.Array:
    """info[name] (B,) as float32 where the env reports it; else NaN (the training curves then say "not reported"
    instead of a made-up 0)."""
    if name in info:
        return info[name]
    return jnp.full(info["final_obs"][next(iter(info["final_obs"]))].shape[:1], jnp.nan)


# --- The update ---------------------------------------------------------------------------------------------------


def continuous_next_values(trajectory: Transition) -> jax.Array:
    """The V_c(s_{t+1}, a_{t+1,d}, q_{t+1}) that GAE bootstraps pi_c's advantage from, (T, B).

    Within an episode it is the V_c of the option and code actually taken at t + 1 (so the GAE sum of V_c
    telescopes as usual); where the episode ended, and at the rollout's last step, it is the final-observation
    bootstrap of `tart.bootstrap_values`.
    """
    taken_next = jnp.concatenate([trajectory.value_c[1:], trajectory.next_value_c[-1:]])
    return jnp.where(trajectory.done, trajectory.next_value_c, taken_next)


def advantages(config: TrainConfig, carry: RolloutCarry, trajectory: Transition) -> dict:
    """GAE per value head and the arrays the loss reads, env axis at 1 (T or K - 1 + T first)."""

    def gae(value, next_value):
        return losses.gae(
            trajectory.reward,
            value,
            next_value,
            trajectory.terminated,
            trajectory.done,
            config.gamma,
            config.gae_lambda,
        )

    advantages_d, returns_d = gae(trajectory.value_d, trajectory.next_value_d)
    advantages_c, returns_c = gae(trajectory.value_c, continuous_next_values(trajectory))
    if config.advantage_norm == "batch":  # else each minibatch's own (objective.make_loss_fn)
        advantages_d, advantages_c = objective.normalize(advantages_d), objective.normalize(advantages_c)
    data = {
        "transition": trajectory,
        "advantages_d": advantages_d,
        "advantages_c": advantages_c,
        "returns_d": returns_d,
        "returns_c": returns_c,
    }
    if config.use_representation:  # only the representation loss reads the K - 1 steps before the rollout
        data["done_ext"] = jnp.concatenate([carry.done_history, trajectory.done])
        data["obs_ext"] = jax.tree.map(lambda p, x: jnp.concatenate([p, x]), carry.obs_history, trajectory.obs)
    return data


def epochs(config: TrainConfig, loss_fn: Callable, optimizer, learner: Learner, carry: RolloutCarry, data: dict):
    """num_epochs x num_minibatches fused steps of `loss_fn` -> (Learner with the new params and optimizer state,
    RolloutCarry with its key advanced, mean metrics). The update count moves on in `finish_update`."""
    rl_weight = (learner.update >= config.warmup_updates).astype(jnp.float32)  # 0 in stage 1, the warm-up
    key, epoch_key = jax.random.split(carry.key)

    def minibatch_step(state, inputs):
        params, opt_state = state
        batch, key = inputs
        grads, (metrics, restart) = jax.grad(loss_fn, has_aux=True)(params, batch, rl_weight, key)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        metrics["grad_norm"] = optax.tree.norm(grads)
        return (optax.apply_updates(params, updates), opt_state), (metrics, restart)

    def epoch(state, key):
        # `data` is a loop invariant of the epoch scan (closed over, not carried), so it is never copied
        order_key, nce_key = jax.random.split(key)
        order = jax.random.permutation(order_key, config.num_envs).reshape((config.num_minibatches, -1))
        # every array has the env axis at 1: gather columns -> (num_minibatches, T', Bm, ...)
        minibatches = jax.tree.map(lambda x: jnp.moveaxis(x[:, order], 1, 0), data)
        keys = jax.random.split(nce_key, config.num_minibatches)
        (params, opt_state), (metrics, restart) = jax.lax.scan(minibatch_step, state, (minibatches, keys))
        if config.use_vq and config.codebook_restart:
            params = representation.restart_dead_codes(params, restart["usage"].sum(0), restart["candidates"][-1])
        return (params, opt_state), metrics

    (params, opt_state), metrics = jax.lax.scan(
        epoch, (learner.params, learner.opt_state), jax.random.split(epoch_key, config.num_epochs)
    )
    metrics = jax.tree.map(jnp.mean, metrics)
    metrics["warmup"] = 1.0 - rl_weight
    return learner.replace(params=params, opt_state=opt_state), carry.replace(key=key), metrics


def finish_update(config: TrainConfig, learner: Learner, carry: RolloutCarry, trajectory: Transition):
    """Carry the last K - 1 observations into the next rollout and count the update: (Learner, RolloutCarry)."""
    tail = config.rollout_steps - (config.history_len - 1)  # validate() ensures K <= T: the tail is in the rollout
    carry = carry.replace(
        obs_history=jax.tree.map(lambda x: x[tail:], trajectory.obs), done_history=trajectory.done[tail:]
    )
    return learner.replace(update=learner.update + 1), carry


def rollout_metrics(config: TrainConfig, agent: tart.Agent, trajectory: Transition) -> dict:
    """The rollout's episodes (success, return) and its use of options and codes."""
    ended = trajectory.done.astype(jnp.float32)
    episodes = jnp.maximum(ended.sum(), 1.0)
    metrics = {
        "episodes": ended.sum(),
        "success_rate": (trajectory.success * ended).sum() / episodes,
        "episode_return": (trajectory.episode_return * ended).sum() / episodes,
        "option_rate": jnp.mean(trajectory.option != 0),
        # where an option other than NoOp could be chosen: tells "pi_d stopped choosing options" apart from "the
        # policy stopped reaching states where options are allowed" (the air combat masks them)
        "option_allowed_rate": jnp.mean(
            jnp.any(observations.action_mask(agent.spec, trajectory.obs)[..., 1:], axis=-1)
        ),
    }
    if config.use_vq:
        usage = losses.code_usage(jnp.ravel(trajectory.code_index), config.num_codes)
        metrics |= {"code_perplexity": usage["perplexity"], "dead_codes": usage["dead_codes"].astype(jnp.float32)}
    chex.assert_rank(metrics["success_rate"], 0)
    return metrics


def learn(
    config: TrainConfig,
    agent: tart.Agent,
    loss_fn: Callable,
    optimizer,
    learner: Learner,
    carry: RolloutCarry,
    trajectory: Transition,
):
    """After a rollout of T steps: `advantages`, `epochs`, `finish_update`; (Learner, RolloutCarry, metrics of the
    update and of the rollout's episodes). Both drivers call this."""
    data = advantages(config, carry, trajectory)
    learner, next_carry, metrics = epochs(config, loss_fn, optimizer, learner, carry, data)
    learner, next_carry = finish_update(config, learner, next_carry, trajectory)
    return learner, next_carry, metrics | rollout_metrics(config, agent, trajectory)


# --- The trainer: the pieces above, bound to one config and env ---------------------------------------------------


class TrainerParts(NamedTuple):
    """The pieces `make_train` composes, bound to its config and env, for the host driver, benchmarks and tests
    that drive them separately. Built by keyword."""

    agent: tart.Agent
    optimizer: optax.GradientTransformation
    loss_fn: Callable  # (params, batch, rl_weight, key) -> (loss, (metrics, restart)), all terms
    init: Callable  # key -> RunnerState
    update_chunk: Callable  # RunnerState -> (RunnerState, metrics (updates_per_chunk,))
    env_step: Callable  # (RunnerState, None) -> (RunnerState, Transition): one vmapped decision and env step
    # the pieces of one update, and those both drivers share (driver 1 composes them in update_chunk,
    # tart_jax.host_driver on the host)
    start: Callable  # key -> (init_key, reset_key, key): the keys of init, in driver 1's order
    init_from_obs: Callable  # (init_key, key, obs (B, ...)) -> (Learner, RolloutCarry)
    decide: Callable  # (params, RolloutCarry) -> (RolloutCarry, decision dict, step_key)
    record: Callable  # (params, RolloutCarry, decision, obs, reward, terminated, truncated, info) -> (carry, T'n)
    advantages: Callable  # (RolloutCarry, Transition (T, B)) -> data dict (GAE, extended histories)
    epochs: Callable  # (Learner, RolloutCarry, data) -> (Learner, RolloutCarry, metrics): the fused steps
    finish_update: Callable  # (Learner, RolloutCarry, Transition) -> (Learner, RolloutCarry)
    learn: Callable  # (Learner, RolloutCarry, Transition (T, B)) -> (Learner, RolloutCarry, metrics)


def make_parts(config: TrainConfig, env, env_params) -> TrainerParts:
    """All pieces of the trainer for `config` on `env` (validated before anything is built)."""
    config.validate()
    agent = make_agent(config, env)
    optimizer = optax.chain(optax.clip_by_global_norm(config.max_grad_norm), optax.adam(config.learning_rate))
    loss_fn = objective.make_loss_fn(config, agent)
    bind = functools.partial
    step = bind(env_step, config, agent, env, env_params)
    learn_ = bind(learn, config, agent, loss_fn, optimizer)

    def init(key: jax.Array) -> RunnerState:
        init_key, reset_key, key = start(key)
        obs, env_state = jax.vmap(env.reset, (0, None))(jax.random.split(reset_key, config.num_envs), env_params)
        return RunnerState(*init_from_obs(config, agent, optimizer, init_key, key, obs), env_state)

    def update(runner: RunnerState, _):
        runner, trajectory = jax.lax.scan(step, runner, None, length=config.rollout_steps)  # (T, B, ...)
        learner, carry, metrics = learn_(runner.learner, runner.carry, trajectory)
        return RunnerState(learner, carry, runner.env_state), metrics

    def update_chunk(runner: RunnerState) -> tuple[RunnerState, dict]:
        """`updates_per_chunk` updates; metrics stacked (updates_per_chunk,)."""
        return jax.lax.scan(update, runner, None, length=config.updates_per_chunk)

    return TrainerParts(
        agent=agent,
        optimizer=optimizer,
        loss_fn=loss_fn,
        init=init,
        update_chunk=update_chunk,
        env_step=step,
        start=start,
        init_from_obs=bind(init_from_obs, config, agent, optimizer),
        decide=bind(decide, agent),
        record=bind(record, agent),
        advantages=bind(advantages, config),
        epochs=bind(epochs, config, loss_fn, optimizer),
        finish_update=bind(finish_update, config),
        learn=learn_,
    )


def make_train(config: TrainConfig, env, env_params):
    """(init, update_chunk) for `config` on `env`; see the module docstring. Validates before building."""
    parts = make_parts(config, env, env_params)
    return parts.init, parts.update_chunk


def make_agent(config: TrainConfig, env) -> tart.Agent:
    """The Agent module `make_train` builds for `env` (for evaluation and checkpoint restore)."""
    return tart.Agent(spec_of(env), config)
