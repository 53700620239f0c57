"""Hybrid-action probe envs with known answers, for testing learners (Rejax-style probe environments).

They emit the maze's observation structure, so the same networks and trainer run on them: "local"
float32[2, 5, 5], "vector" float32[7] (`VECTOR_FEATURES`), "action_mask" bool[3]. The action is the maze's
(a_d int32 in {0, 1, 2}, a_c float32[2] clipped to [-1, 1]^2). A context c in {0, 1, 2} is drawn at reset.
Executing option d with heading a pays

    r = v(c, d) * max(0, 1 - |a - h_d|^2 / tol),   v = 1 if d == target_option[c] else decoy_value,

h_d = target_heading[d]. The default headings are >= 1.5 apart and each reward disc has radius sqrt(0.5), so
the discs are disjoint. A uniformly random policy (a_d uniform over {0, 1, 2}, a_c uniform on the square)
returns 0.0434 in every default probe ((1/9) sum_d mean-over-the-square closeness to h_d, by quadrature).

`HybridBandit` (one step): c is shown; optimal return 1.0 (a_d = target_option[c], a_c = h_{a_d}). A policy
whose a_c ignores a_d (a_d ~ p(.|s), a_c ~ q(.|s) independently) gets E[r | c] <= max_d p(d | c) v(c, d),
as the discs are disjoint. With decoy_value = 0 (default) that is p(target | c), what an a_c conditioned on
a_d gets too: a deterministic optimum always factorizes, so the default bandit checks that a learner finds
target and heading per context. With decoy_value = 1 every option pays 1 at its own heading: a policy with
a_d uniform returns 1.0 if a_c is conditioned on a_d and at most 1/3 if it is not.

`TwoStepProbe`: step 1 shows c and pays 0 (its a_c is unused); step 2 hides c, shows the step-1 option d1 in
the vector and pays v(c, d1) * closeness(a_c, h_{d1}) (its a_d is unused). Optimal return 1.0. target_option
is a permutation, so at the optimum d1 is uniform: a step-2 a_c that ignores the observation gets <= 1/3.

`make_two_step_probe(show_context=True)` keeps c visible at step 2 (a Markov observation; see its docstring).

`MemoryProbe`: like the two-step probe with one more step in between and d1 never shown: step 1 shows c, the
later steps show only the time, step 3 pays v(c, d1) * closeness(a_c, h_{d1}), and `tail_steps` unpaid steps
follow. Optimal return 1.0. A greedy policy without a memory of step 1 (H-PPO, tart-no-rep) plays one heading at
step 3 whatever c was, so it succeeds (return >= SUCCESS_THRESHOLD) in at most one context: 1/3
(`make_memory_probe`, which says why its defaults differ from the other probes').

`make_masked_bandit`: option 2 is masked in context 2; a masked choice is executed as NoOp (as in the maze)
and counted in info["invalid_options"]. target_option[2] = 1, so a masked choice never pays (decoy_value 0).
"""

from __future__ import annotations

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs_jax.core import Environment
from envs_jax.spec import GRID, MASK, VECTOR, EnvSpec, ObsField

NOOP, NUM_OPTIONS, NUM_CONTEXTS, OBS_SIZE = 0, 3, 3, 5
SUCCESS_THRESHOLD = 0.9  # an episode succeeds when it terminates with return >= this
VECTOR_FEATURES = (
    "context_0",  # one-hot of c while it is shown (HybridBandit, step 1 of TwoStepProbe)
    "context_1",
    "context_2",
    "previous_option_0",  # one-hot of the option executed at step 1 (step 2 of TwoStepProbe)
    "previous_option_1",
    "previous_option_2",
    "step_fraction",  # time / horizon
)
DEFAULT_TARGET_OPTION = (2, 0, 1)  # context -> paying option; context 2's is neither NoOp nor the masked 2
DEFAULT_TARGET_HEADING = ((-0.75, 0.75), (0.75, 0.75), (0.0, -0.75))  # option -> best a_c


@struct.dataclass
class ProbeParams:
    """What an episode of either probe depends on."""

    target_option: jax.Array  # int32[3]: the paying option of each context
    target_heading: jax.Array  # float32[3, 2]: h_d, the best a_c of each option
    option_available: jax.Array  # bool[3, 3]: (context, option) valid at the step that shows c
    decoy_value: float = 0.0  # reward scale of a non-target option (1: every option pays at its own heading)
    heading_tolerance: float = 0.5  # tol of the closeness max(0, 1 - |a_c - h|^2 / tol)
    horizon: int = 1  # steps before truncation (the bandit terminates at step 1, the two-step probe at 2)
    # keep c visible after step 1 (TwoStepProbe's Markov variant, for learners that bootstrap one step)
    show_context: bool = struct.field(pytree_node=False, default=False)
    # show the step-1 option in later observations (False: MemoryProbe, where only a memory holds it)
    show_previous: bool = struct.field(pytree_node=False, default=True)


@struct.dataclass
class ProbeState:
    """One episode's state."""

    context: jax.Array  # int32: c, drawn at reset
    previous_option: jax.Array  # int32: the option executed at step 1 of TwoStepProbe, -1 before
    time: jax.Array  # int32: steps taken in this episode
    episode_return: jax.Array  # float32
    invalid_options: jax.Array  # int32: masked options chosen (executed as NoOp)


class ProbeEnv(Environment):
    """Shared pieces: spaces, reset, observation, action handling, reward, episode bookkeeping."""

    obs_size = OBS_SIZE
    num_actions = NUM_OPTIONS
    # the maze's observation structure and heading (envs_jax/spec.py)
    spec = EnvSpec(
        observation=(
            ObsField("local", (2, OBS_SIZE, OBS_SIZE), GRID),
            ObsField("vector", (len(VECTOR_FEATURES),), VECTOR),
            ObsField("action_mask", (NUM_OPTIONS,), MASK),
        ),
        num_options=NUM_OPTIONS,
        continuous_dim=2,
        dynamics_features="vector",
    )

    def observation_space(self, params: ProbeParams) -> gymnasium.spaces.Dict:
        m = self.obs_size
        return gymnasium.spaces.Dict(
            {
                "local": gymnasium.spaces.Box(0.0, 1.0, (2, m, m), np.float32),
                "vector": gymnasium.spaces.Box(0.0, 1.0, (len(VECTOR_FEATURES),), np.float32),
                "action_mask": gymnasium.spaces.MultiBinary(NUM_OPTIONS),
            }
        )

    def action_space(self, params: ProbeParams) -> gymnasium.spaces.Tuple:
        return gymnasium.spaces.Tuple(
            (gymnasium.spaces.Discrete(NUM_OPTIONS), gymnasium.spaces.Box(-1.0, 1.0, (2,), np.float32))
        )

    def reset_env(self, key: jax.Array, params: ProbeParams) -> tuple[dict, ProbeState]:
        state = ProbeState(
            context=jax.random.randint(key, (), 0, NUM_CONTEXTS, jnp.int32),
            previous_option=jnp.int32(-1),
            time=jnp.int32(0),
            episode_return=jnp.float32(0.0),
            invalid_options=jnp.int32(0),
        )
        return self._observe(state, params), state

    def action_mask(self, state: ProbeState, params: ProbeParams) -> jax.Array:
        """bool[3]: the context's available options while c is shown (step 1), every option after."""
        return params.option_available[state.context] | (state.time > 0)

    def _observe(self, state: ProbeState, params: ProbeParams) -> dict:
        """The vector of `VECTOR_FEATURES`; the local grid repeats its one-hots as rows 0-2 of each channel."""
        context = jax.nn.one_hot(state.context, NUM_CONTEXTS) * ((state.time == 0) | params.show_context)
        previous = jax.nn.one_hot(state.previous_option, NUM_OPTIONS) * params.show_previous  # -1: all zeros
        rows = jnp.zeros((2, self.obs_size), jnp.float32).at[:, :NUM_OPTIONS].set(jnp.stack([context, previous]))
        return {
            "local": jnp.broadcast_to(rows[:, :, None], (2, self.obs_size, self.obs_size)).astype(jnp.float32),
            "vector": jnp.concatenate([context, previous, (state.time / params.horizon)[None]]).astype(jnp.float32),
            "action_mask": self.action_mask(state, params),
        }

    def _execute(self, state: ProbeState, action, params: ProbeParams) -> tuple[jax.Array, jax.Array, jax.Array]:
        """(executed option int32 (a masked choice -> NoOp), heading float32[2] clipped, invalid bool)."""
        option, heading = action
        option = jnp.clip(jnp.asarray(option, jnp.int32), 0, NUM_OPTIONS - 1)
        valid = self.action_mask(state, params)[option]
        heading = jnp.clip(jnp.asarray(heading, jnp.float32), -1.0, 1.0)
        return jnp.where(valid, option, NOOP), heading, ~valid

    def reward(self, context: jax.Array, option: jax.Array, heading: jax.Array, params: ProbeParams) -> jax.Array:
        """float32 v(c, d) * max(0, 1 - |a - h_d|^2 / tol) for context c, executed option d, heading a float32[2]."""
        value = jnp.where(option == params.target_option[context], 1.0, params.decoy_value)
        distance = jnp.sum((heading - params.target_heading[option]) ** 2)
        return (value * jnp.maximum(0.0, 1.0 - distance / params.heading_tolerance)).astype(jnp.float32)

    def _finish(self, state, reward, terminated, invalid, previous_option, params: ProbeParams):
        """Advance time, book the episode and observe: the tail of `step_env`."""
        time = state.time + 1
        truncated = (time >= params.horizon) & ~terminated
        state = state.replace(
            previous_option=previous_option,
            time=time,
            episode_return=state.episode_return + reward,
            invalid_options=state.invalid_options + invalid.astype(jnp.int32),
        )
        info = {  # valid on the step where the episode ends (terminated | truncated)
            "success": terminated & (state.episode_return >= SUCCESS_THRESHOLD),
            "episode_return": state.episode_return,
            "episode_length": state.time,
            "invalid_options": state.invalid_options,
        }
        return self._observe(state, params), state, reward, terminated, truncated, info


class HybridBandit(ProbeEnv):
    """One-step episodes: pays v(c, a_d) * closeness(a_c, h_{a_d}) and terminates (module docstring)."""

    def step_env(self, key: jax.Array, state: ProbeState, action, params: ProbeParams):
        option, heading, invalid = self._execute(state, action, params)
        reward = self.reward(state.context, option, heading, params)
        return self._finish(state, reward, jnp.bool_(True), invalid, state.previous_option, params)


class TwoStepProbe(ProbeEnv):
    """Two-step episodes: the step-1 option sets the step-2 heading and is shown at step 2 (module docstring)."""

    def step_env(self, key: jax.Array, state: ProbeState, action, params: ProbeParams):
        option, heading, invalid = self._execute(state, action, params)
        second = state.time >= 1
        first_option = jnp.maximum(state.previous_option, 0)
        reward = jnp.where(second, self.reward(state.context, first_option, heading, params), 0.0)
        previous = jnp.where(second, state.previous_option, option)
        return self._finish(state, reward, second, invalid, previous, params)  # no mask at step 2


class MemoryProbe(ProbeEnv):
    """3 + tail-step episodes: step 1 shows c and its option d1 sets the step-3 heading; the later steps show
    nothing but the time, step 3 pays v(c, d1) * closeness(a_c, h_{d1}), the episode ends at the horizon
    (module docstring)."""

    def step_env(self, key: jax.Array, state: ProbeState, action, params: ProbeParams):
        option, heading, invalid = self._execute(state, action, params)
        paid = state.time == 2
        first_option = jnp.maximum(state.previous_option, 0)
        reward = jnp.where(paid, self.reward(state.context, first_option, heading, params), 0.0)
        previous = jnp.where(state.time == 0, option, state.previous_option)
        last = state.time >= params.horizon - 1
        return self._finish(state, reward, last, invalid, previous, params)


def make_params(
    horizon: int, decoy_value: float = 0.0, masked: bool = False, show_context: bool = False, show_previous: bool = True
) -> ProbeParams:
    """The default targets; `masked` makes option 2 unavailable in context 2; `show_context` keeps c visible."""
    if horizon < 1:
        raise ValueError(f"horizon must be >= 1, got {horizon}")
    available = np.ones((NUM_CONTEXTS, NUM_OPTIONS), bool)
    if masked:
        available[2, 2] = False
    return ProbeParams(
        target_option=jnp.asarray(DEFAULT_TARGET_OPTION, jnp.int32),
        target_heading=jnp.asarray(DEFAULT_TARGET_HEADING, jnp.float32),
        option_available=jnp.asarray(available),
        decoy_value=decoy_value,
        horizon=horizon,
        show_context=show_context,
        show_previous=show_previous,
    )


def make_hybrid_bandit(decoy_value: float = 0.0, masked: bool = False) -> tuple[HybridBandit, ProbeParams]:
    """(env, params) of the one-step bandit; decoy_value = 1 for the tied variant."""
    return HybridBandit(), make_params(1, decoy_value, masked)


def make_masked_bandit() -> tuple[HybridBandit, ProbeParams]:
    """(env, params) of the bandit with option 2 masked in context 2."""
    return make_hybrid_bandit(masked=True)


def make_two_step_probe(
    decoy_value: float = 0.0, horizon: int = 2, show_context: bool = False
) -> tuple[TwoStepProbe, ProbeParams]:
    """(env, params) of the two-step probe; horizon = 1 truncates every episode after step 1.

    show_context=True keeps c in the step-2 observation: the Markov variant. Without it, step 2 hides c, so a
    learner that bootstraps one step (Q(s1, d1) <- gamma max Q(s2)) sees the same target for every context
    and cannot learn the step-1 choice (the off-policy baselines: P-DQN, MP-DQN, PADDPG, HyAR); returns over
    the whole episode (PPO's GAE) can. The step-2 a_c must still depend on the step-1 a_d in both variants.
    """
    return TwoStepProbe(), make_params(horizon, decoy_value, show_context=show_context)


def make_memory_probe(tail_steps: int = 2, heading_tolerance: float = 4.0) -> tuple[MemoryProbe, ProbeParams]:
    """(env, params) of the memory probe: the step-3 a_c must match the option taken two steps before, which no
    observation after step 1 shows; TART's context h_3 = H([z_1, z_2, z_3], u_d) with K >= 3 still sees step 1.

    The defaults keep the probe about memory rather than about other limits of a learner:
    - `tail_steps` unpaid steps after the paid one: L_NCE counts a context only when its future window of K
      actions lies inside the episode (`segments.future_windows`), so with K = 3 the paid step's context is
      trained by L_NCE only if 2 steps follow it. Without them (tail_steps=0) h_3 is never an anchor;
    - `heading_tolerance` 4: the closeness max(0, 1 - |a - h|^2 / tol) is then positive over nearly all of the
      square, so a policy whose step-3 heading is wrong for one context still has a gradient towards the right
      one (with the other probes' 0.5 it has none outside a disc of radius 0.71, and a heading learned before
      the memory was stays there). Success (return >= 0.9) still needs |a - h_d| <= 0.63, and the headings are
      >= 1.5 apart, so the success discs are disjoint and a memoryless greedy policy succeeds in at most one of
      the three contexts: 1/3. Returns, unlike successes, are not capped at 1/3 with this tolerance.
    """
    if tail_steps < 0:
        raise ValueError(f"tail_steps must be >= 0, got {tail_steps}")
    params = make_params(3 + tail_steps, show_previous=False)
    return MemoryProbe(), params.replace(heading_tolerance=heading_tolerance)


# --------------------------------------------------------------------------------------------------- box bandit

BOX_NUM_OPTIONS = BOX_NUM_CONTEXTS = BOX_CONTINUOUS_DIM = 4
# option -> its best a_c in [0, 1]^4: pairwise >= 0.84 apart, each disc of radius sqrt(BOX_TOLERANCE) = 0.39
BOX_TARGET = ((0.2, 0.2, 0.8, 0.5), (0.8, 0.2, 0.2, 0.5), (0.2, 0.8, 0.2, 0.5), (0.8, 0.8, 0.8, 0.5))
BOX_TOLERANCE = 0.15


@struct.dataclass
class BoxParams:
    """What a `BoxBandit` episode depends on."""

    target: jax.Array  # float32[4, 4]: h_d, the best a_c of each option
    target_option: jax.Array  # int32[4]: the option that pays 1 in each context
    decoy_value: float = 1.0  # reward scale of the other options (1: every option pays at its own a_c)
    tolerance: float = BOX_TOLERANCE
    horizon: int = 1


class BoxBandit(Environment):
    """A one-step hybrid bandit shaped like the air combat's action and not like the maze's observation: a
    single vector field "features" (the one-hot of a context c in {0..3}; no grid, no action mask) and
    a_c in [0, 1]^4 (the air combat's stick and throttle box). Executing option d with a_c pays

        r = v(c, d) * max(0, 1 - |a_c - h_d|^2 / tol),   v = 1 if d == target_option[c] else decoy_value,

    and terminates. With decoy_value = 1 (default) every option pays 1 at its own h_d: the discs are disjoint,
    so an a_c that ignores a_d returns at most 1/4, and a learner must build its encoder and its squashing
    onto [0, 1]^4 from `spec` alone. A uniformly random policy (a_d and a_c uniform) returns 0.029 (a Monte
    Carlo estimate over 2M draws)."""

    num_actions = BOX_NUM_OPTIONS
    spec = EnvSpec(
        observation=(ObsField("features", (BOX_NUM_CONTEXTS,), VECTOR),),
        num_options=BOX_NUM_OPTIONS,
        continuous_dim=BOX_CONTINUOUS_DIM,
        continuous_low=0.0,
        continuous_high=1.0,
    )

    def reset_env(self, key: jax.Array, params: BoxParams) -> tuple[dict, ProbeState]:
        state = ProbeState(
            context=jax.random.randint(key, (), 0, BOX_NUM_CONTEXTS, jnp.int32),
            previous_option=jnp.int32(-1),
            time=jnp.int32(0),
            episode_return=jnp.float32(0.0),
            invalid_options=jnp.int32(0),
        )
        return self._observe(state), state

    def _observe(self, state: ProbeState) -> dict:
        return {"features": jax.nn.one_hot(state.context, BOX_NUM_CONTEXTS, dtype=jnp.float32)}

    def reward(self, context: jax.Array, option: jax.Array, continuous: jax.Array, params: BoxParams) -> jax.Array:
        value = jnp.where(option == params.target_option[context], 1.0, params.decoy_value)
        distance = jnp.sum((continuous - params.target[option]) ** 2)
        return (value * jnp.maximum(0.0, 1.0 - distance / params.tolerance)).astype(jnp.float32)

    def step_env(self, key: jax.Array, state: ProbeState, action, params: BoxParams):
        option, continuous = action
        option = jnp.clip(jnp.asarray(option, jnp.int32), 0, BOX_NUM_OPTIONS - 1)
        continuous = jnp.clip(jnp.asarray(continuous, jnp.float32), 0.0, 1.0)
        reward = self.reward(state.context, option, continuous, params)
        state = state.replace(time=state.time + 1, episode_return=state.episode_return + reward)
        info = {
            "success": state.episode_return >= SUCCESS_THRESHOLD,
            "episode_return": state.episode_return,
            "episode_length": state.time,
        }
        return self._observe(state), state, reward, jnp.bool_(True), jnp.bool_(False), info


def make_box_bandit(decoy_value: float = 1.0) -> tuple[BoxBandit, BoxParams]:
    """(env, params) of the [0, 1]^4 vector-only bandit (decoy_value = 1: the tied variant)."""
    return BoxBandit(), BoxParams(
        target=jnp.asarray(BOX_TARGET, jnp.float32),
        target_option=jnp.arange(BOX_NUM_OPTIONS, dtype=jnp.int32),
        decoy_value=decoy_value,
    )
