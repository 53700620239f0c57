"""The on-device TART-PPO trainer (Algorithm 1), shared by TART, its ablations and H-PPO.

`make_train(config, env, env_params)` returns `init(key) -> RunnerState` and
`update_chunk(state) -> (state, metrics)`, a `lax.scan` over `updates_per_chunk` updates. Each update is a
rollout of `rollout_steps` vmapped env steps (in the paper's inference order, `tart.act`), GAE per value head,
and `num_epochs` x `num_minibatches` steps of ONE jitted loss, Eq. (10):

    L_total = w_RL * L_RL + lambda_NCE * L_NCE + lambda_VQ * L_VQ,

where w_RL = 0 during the `warmup_updates` of stage 1 (only the representation is fit, on the rollouts of the
initial, near-uniform policy) and 1 afterwards (stage 2). Both functions are pure: callers `jit` them and
`vmap` them over seeds.

A minibatch is a set of whole env columns (num_envs / num_minibatches envs, all T steps), so InfoNCE sees
contiguous segments with in-batch negatives from other steps and envs. The runner carries the last K - 1
observations of the previous rollout, so contexts at the rollout start are rebuilt from real states.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp
import optax
from flax import struct

from envs_jax.spec import spec_of
from tart_jax import distributions, losses, observations, tart
from tart_jax.config import TrainConfig


@struct.dataclass
class Transition:
    """One env step of every env; leading axes (T, B) once stacked by the rollout scan."""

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
    rollout and the epochs draw from one chain (decide splits it per step, learn per update): both drivers then
    draw the same keys, and the on-device numbers are those of the trainer before the split."""

    obs: dict  # (B, ...)
    z_past: jax.Array  # (B, K - 1, Z)
    episode_start: jax.Array  # (B,) bool
    obs_history: dict  # (K - 1, B, ...)
    done_history: jax.Array  # (K - 1, B) bool
    key: jax.Array
    # (B, torso_width) the GRU state after the last step (width 0 without a GRU). Last, so that a checkpoint's
    # leaf positions (experiments.checkpointing) are those of runs made before the GRU existed
    torso_state: jax.Array


@struct.dataclass
class RunnerState:
    """Driver 1's state: a `Learner`, a `RolloutCarry` and the env state, flat (the `learner` and `carry` views)."""

    params: dict
    opt_state: optax.OptState
    env_state: object
    obs: dict  # (B, ...) the current observation
    z_past: jax.Array  # (B, K - 1, Z) rollout-time z of the episode's previous K - 1 steps
    episode_start: jax.Array  # (B,) bool: obs starts an episode
    obs_history: dict  # (K - 1, B, ...) the last K - 1 observations of the previous rollout
    done_history: jax.Array  # (K - 1, B) bool their episode ends (True before the first rollout)
    key: jax.Array
    update: jax.Array  # int32: updates done (warm-up included)
    torso_state: jax.Array  # (B, torso_width) the GRU state after the last step (last: see RolloutCarry)

    @property
    def learner(self) -> Learner:
        return Learner(self.params, self.opt_state, self.update)

    @property
    def carry(self) -> RolloutCarry:
        return RolloutCarry(
            self.obs, self.z_past, self.episode_start, self.obs_history, self.done_history, self.key, self.torso_state
        )

    @classmethod
    def of(cls, learner: Learner, carry: RolloutCarry, env_state) -> RunnerState:
        return cls(
            params=learner.params, opt_state=learner.opt_state, env_state=env_state, obs=carry.obs,
            z_past=carry.z_past, episode_start=carry.episode_start, torso_state=carry.torso_state,
            obs_history=carry.obs_history,
            done_history=carry.done_history, key=carry.key, update=learner.update,
        )  # fmt: skip


def continuous_next_values(trajectory: Transition) -> jax.Array:
    """The V_c(s_{t+1}, a_{t+1,d}, q_{t+1}) that GAE bootstraps pi_c's advantage from, (T, B).

    Within an episode it is the V_c of the option and code actually taken at t + 1 (so the GAE sum of V_c
    telescopes as usual); where the episode ended, and at the rollout's last step, it is the final-observation
    bootstrap of `tart.bootstrap_values`.
    """
    taken_next = jnp.concatenate([trajectory.value_c[1:], trajectory.next_value_c[-1:]])
    return jnp.where(trajectory.done, trajectory.next_value_c, taken_next)


def _normalize(advantages: jax.Array) -> jax.Array:
    return (advantages - advantages.mean()) / (advantages.std() + 1e-8)


def make_loss_fn(config: TrainConfig, agent: tart.Agent, terms: tuple[str, ...] = ("rl", "nce", "vq")):
    """loss_fn(params, batch, rl_weight, key) -> (loss, (metrics, restart)): Eq. (10) on one minibatch.

    `terms` (static) picks the parts computed: the trainer uses all three in ONE step; the benchmark builds
    three single-term steps from the same function to compare. batch holds "transition" (T, Bm, ...),
    "advantages_d/c", "returns_d/c" (T, Bm) and, with a representation, "obs_ext" (K - 1 + T, Bm, ...) and
    "done_ext" (K - 1 + T, Bm). rl_weight () scales L_RL (0 in the warm-up stage).
    """
    k = config.history_len

    def rl_loss(params, z: jax.Array, batch: dict):
        """L_RL: the two clipped PPO terms, the two value losses and the entropy bonuses (Sec. III-D)."""
        transition: Transition = batch["transition"]
        z = tart.torso_sequence(agent, params, z, transition.torso_state, transition.episode_start)
        logits = agent.apply(params, z, method=tart.Agent.discrete_logits)
        discrete = distributions.masked_categorical(logits, observations.action_mask(agent.spec, transition.obs))
        continuous = tart.continuous_policy(agent, params, z, transition.option, transition.code)
        value_d, value_c = agent.apply(params, z, transition.option, transition.code, method=tart.Agent.values)
        loss_d, aux_d = losses.ppo_policy_loss(
            discrete.log_prob(transition.option), transition.log_prob_d, _normalize(batch["advantages_d"]),
            config.clip_eps,
        )  # fmt: skip
        loss_c, aux_c = losses.ppo_policy_loss(
            continuous.log_prob_pre_tanh(transition.pre_tanh), transition.log_prob_c,
            _normalize(batch["advantages_c"]), config.clip_eps,
        )  # fmt: skip
        loss_v = losses.value_loss(value_d, transition.value_d, batch["returns_d"], config.clip_eps)
        loss_v = loss_v + losses.value_loss(value_c, transition.value_c, batch["returns_c"], config.clip_eps)
        entropy_d, entropy_c = discrete.entropy().mean(), continuous.base_entropy().mean()
        loss_rl = (
            loss_d + loss_c + config.value_coef * loss_v
            - config.entropy_coef_discrete * entropy_d - config.entropy_coef_continuous * entropy_c
        )  # fmt: skip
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
            loss_rep, (rep_metrics, restart) = tart.representation_loss(
                agent, params, z_ext, batch["done_ext"], transition.option, transition.pre_tanh, key, terms
            )
            total = total + loss_rep
            metrics |= rep_metrics
        metrics["loss_total"] = total
        return total, (metrics, restart)

    return loss_fn


class TrainerParts(NamedTuple):
    """The pieces `make_train` composes, for benchmarks and tests that drive them separately."""

    agent: tart.Agent
    optimizer: optax.GradientTransformation
    loss_fn: Callable  # (params, batch, rl_weight, key) -> (loss, (metrics, restart)), all terms
    init: Callable  # key -> RunnerState
    env_step: Callable  # (RunnerState, None) -> (RunnerState, Transition): one vmapped decision and env step
    prepare_data: Callable  # (RunnerState, Transition (T, B)) -> data dict (GAE, extended histories)
    optimize: Callable  # (RunnerState, data) -> (params, opt_state, metrics, key): the epochs of fused steps
    finish_update: Callable  # (RunnerState, Transition, params, opt_state, key) -> RunnerState
    update_chunk: Callable  # RunnerState -> (RunnerState, metrics (updates_per_chunk,))
    # the pieces both drivers share (driver 1 composes them inside update_chunk, tart_jax.host_driver on the host)
    start: Callable  # key -> (init_key, reset_key, key): the keys of init, in driver 1's order
    init_from_obs: Callable  # (init_key, key, obs (B, ...)) -> (Learner, RolloutCarry)
    decide: Callable  # (params, RolloutCarry) -> (RolloutCarry, decision dict, step_key)
    record: (
        Callable  # (params, RolloutCarry, decision, obs, reward, terminated, truncated, info) -> (carry, Transition)
    )
    learn: Callable  # (Learner, RolloutCarry, Transition (T, B)) -> (Learner, RolloutCarry, metrics)


def make_parts(config: TrainConfig, env, env_params) -> TrainerParts:
    """All pieces of the trainer for `config` on `env` (validated before anything is built)."""
    config.validate()
    k = config.history_len
    agent = make_agent(config, env)
    optimizer = optax.chain(optax.clip_by_global_norm(config.max_grad_norm), optax.adam(config.learning_rate))
    reset = jax.vmap(env.reset, (0, None))
    step = jax.vmap(env.step, (0, 0, 0, None))
    loss_fn = make_loss_fn(config, agent)

    def start(key: jax.Array):
        key, init_key, reset_key = jax.random.split(key, 3)
        return init_key, reset_key, key

    def init_from_obs(init_key: jax.Array, key: jax.Array, obs: dict) -> tuple[Learner, RolloutCarry]:
        params = agent.init(init_key, obs)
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

    def init(key: jax.Array) -> RunnerState:
        init_key, reset_key, key = start(key)
        obs, env_state = reset(jax.random.split(reset_key, config.num_envs), env_params)
        return RunnerState.of(*init_from_obs(init_key, key, obs), env_state)

    def decide(params, carry: RolloutCarry):
        """One decision of every env (`tart.act`): the carry with its key advanced, the decision (its
        "continuous" is the env's a_c, in the spec's box) and the key of the env step."""
        key, act_key, step_key = jax.random.split(carry.key, 3)
        decision = tart.act(agent, params, carry.obs, carry.z_past, carry.torso_state, carry.episode_start, act_key)
        return carry.replace(key=key), decision, step_key

    def record(params, carry: RolloutCarry, decision: dict, obs, reward, terminated, truncated, info: dict):
        """The step's Transition and the context update: obs, the K - 1 z's and the episode starts move on.
        info["final_obs"] is the finished episode's last observation (auto-reset contract of envs_jax.core)."""
        # bootstrap from the finished episode's last observation (only termination zeroes it, in gae)
        next_value_d, next_value_c = tart.bootstrap_values(agent, params, info["final_obs"], decision["torso_state"])
        done = terminated | truncated
        transition = Transition(
            carry.obs, decision["option"], decision["pre_tanh"], decision["code"], decision["code_index"],
            decision["log_prob_d"], decision["log_prob_c"], decision["value_d"], decision["value_c"],
            next_value_d, next_value_c, reward, terminated, done, episode_metric(info, "success"),
            episode_metric(info, "episode_return"), carry.torso_state, carry.episode_start,
        )  # fmt: skip
        carry = carry.replace(
            obs=obs, z_past=decision["z_window"][:, 1:], episode_start=done, torso_state=decision["torso_state"]
        )
        return carry, transition

    def env_step(runner: RunnerState, _):
        carry, decision, step_key = decide(runner.params, runner.carry)
        action = (decision["option"], decision["continuous"])
        obs, env_state, reward, terminated, truncated, info = step(
            jax.random.split(step_key, config.num_envs), runner.env_state, action, env_params
        )
        carry, transition = record(runner.params, carry, decision, obs, reward, terminated, truncated, info)
        return RunnerState.of(runner.learner, carry, env_state), transition

    def minibatch_step(carry, inputs):
        params, opt_state, rl_weight = carry
        batch, key = inputs
        grads, (metrics, restart) = jax.grad(loss_fn, has_aux=True)(params, batch, rl_weight, key)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        metrics["grad_norm"] = optax.tree.norm(grads)
        return (optax.apply_updates(params, updates), opt_state, rl_weight), (metrics, restart)

    def prepare_data(runner: RunnerState, trajectory: Transition) -> dict:
        """GAE per value head and the arrays the loss reads, env axis at 1 (T or K - 1 + T first)."""
        gae = lambda value, next_value: losses.gae(  # noqa: E731
            trajectory.reward, value, next_value, trajectory.terminated, trajectory.done, config.gamma,
            config.gae_lambda,
        )  # fmt: skip
        advantages_d, returns_d = gae(trajectory.value_d, trajectory.next_value_d)
        advantages_c, returns_c = gae(trajectory.value_c, continuous_next_values(trajectory))
        data = {
            "transition": trajectory, "advantages_d": advantages_d, "advantages_c": advantages_c,
            "returns_d": returns_d, "returns_c": returns_c,
        }  # fmt: skip
        if config.use_representation:  # only the representation loss reads the K - 1 steps before the rollout
            data["done_ext"] = jnp.concatenate([runner.done_history, trajectory.done])
            data["obs_ext"] = jax.tree.map(lambda p, x: jnp.concatenate([p, x]), runner.obs_history, trajectory.obs)
        return data

    def optimize(runner: RunnerState, data: dict):
        """num_epochs x num_minibatches fused steps -> (params, opt_state, mean metrics, next key)."""
        rl_weight = (runner.update >= config.warmup_updates).astype(jnp.float32)
        key, epoch_key = jax.random.split(runner.key)

        def epoch(carry, key):
            # `data` is a loop invariant of the epoch scan (closed over, not carried), so it is never copied
            order_key, nce_key = jax.random.split(key)
            params, opt_state = carry
            order = jax.random.permutation(order_key, config.num_envs).reshape((config.num_minibatches, -1))
            # every array has the env axis at 1: gather columns -> (num_minibatches, T', Bm, ...)
            minibatches = jax.tree.map(lambda x: jnp.moveaxis(x[:, order], 1, 0), data)
            keys = jax.random.split(nce_key, config.num_minibatches)
            (params, opt_state, _), (metrics, restart) = jax.lax.scan(
                minibatch_step, (params, opt_state, rl_weight), (minibatches, keys)
            )
            if config.use_vq and config.codebook_restart:
                params = tart.restart_dead_codes(params, restart["usage"].sum(0), restart["candidates"][-1])
            return (params, opt_state), metrics

        (params, opt_state), metrics = jax.lax.scan(
            epoch, (runner.params, runner.opt_state), jax.random.split(epoch_key, config.num_epochs)
        )
        metrics = jax.tree.map(jnp.mean, metrics)
        metrics["warmup"] = 1.0 - rl_weight
        return params, opt_state, metrics, key

    def finish_update(runner: RunnerState, trajectory: Transition, params, opt_state, key) -> RunnerState:
        """Carry the last K - 1 observations into the next rollout and count the update."""
        tail = config.rollout_steps - (k - 1)  # validate() ensures K <= T, so the tail lies inside the rollout
        return runner.replace(
            params=params,
            opt_state=opt_state,
            obs_history=jax.tree.map(lambda x: x[tail:], trajectory.obs),
            done_history=trajectory.done[tail:],
            key=key,
            update=runner.update + 1,
        )

    def learn(learner: Learner, carry: RolloutCarry, trajectory: Transition):
        """After a rollout of T steps: GAE per head, the fused Eq. (10) epochs, the carry of the last K - 1
        observations into the next rollout; metrics of the update and of the rollout's episodes."""
        runner = RunnerState.of(learner, carry, None)
        params, opt_state, metrics, key = optimize(runner, prepare_data(runner, trajectory))
        metrics |= rollout_metrics(trajectory)
        runner = finish_update(runner, trajectory, params, opt_state, key)
        return runner.learner, runner.carry, metrics

    def update(runner: RunnerState, _):
        runner, trajectory = jax.lax.scan(env_step, runner, None, length=config.rollout_steps)  # (T, B, ...)
        learner, carry, metrics = learn(runner.learner, runner.carry, trajectory)
        return RunnerState.of(learner, carry, runner.env_state), metrics

    def rollout_metrics(trajectory: Transition) -> dict:
        ended = trajectory.done.astype(jnp.float32)
        episodes = jnp.maximum(ended.sum(), 1.0)
        metrics = {
            "episodes": ended.sum(),
            "success_rate": (trajectory.success * ended).sum() / episodes,
            "episode_return": (trajectory.episode_return * ended).sum() / episodes,
            "option_rate": jnp.mean(trajectory.option != 0),
            # where an option other than NoOp could be chosen: tells "pi_d stopped choosing options" apart from
            # "the policy stopped reaching states where options are allowed" (the air combat masks them)
            "option_allowed_rate": jnp.mean(
                jnp.any(observations.action_mask(agent.spec, trajectory.obs)[..., 1:], axis=-1)
            ),
        }
        if config.use_vq:
            usage = losses.code_usage(jnp.ravel(trajectory.code_index), config.num_codes)
            metrics |= {"code_perplexity": usage["perplexity"], "dead_codes": usage["dead_codes"].astype(jnp.float32)}
        chex.assert_rank(metrics["success_rate"], 0)
        return metrics

    def update_chunk(runner: RunnerState) -> tuple[RunnerState, dict]:
        """`updates_per_chunk` updates; metrics stacked (updates_per_chunk,)."""
        return jax.lax.scan(update, runner, None, length=config.updates_per_chunk)

    return TrainerParts(
        agent, optimizer, loss_fn, init, env_step, prepare_data, optimize, finish_update, update_chunk, start,
        init_from_obs, decide, record, learn,
    )  # fmt: skip


def make_train(config: TrainConfig, env, env_params):
    """(init, update_chunk) for `config` on `env`; see the module docstring. Validates before building."""
    parts = make_parts(config, env, env_params)
    return parts.init, parts.update_chunk


def episode_metric(info: dict, name: str) -> jax.Array:
    """info[name] (B,) as float32 where the env reports it; else NaN (the training curves then say "not reported"
    instead of a made-up 0)."""
    if name in info:
        return info[name]
    return jnp.full(info["final_obs"][next(iter(info["final_obs"]))].shape[:1], jnp.nan)


def make_agent(config: TrainConfig, env) -> tart.Agent:
    """The Agent module `make_train` builds for `env` (for evaluation and checkpoint restore)."""
    return tart.Agent(spec_of(env), config)
