"""Probe envs: exact rewards, auto-reset under vmap, compile-once, scripted and random returns, masking."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs_jax import probes

pytestmark = pytest.mark.timeout(120)

MAKERS = dict(bandit=probes.make_hybrid_bandit, masked=probes.make_masked_bandit, two_step=probes.make_two_step_probe)
TARGET = np.asarray(probes.DEFAULT_TARGET_OPTION)
HEADING = np.asarray(probes.DEFAULT_TARGET_HEADING, np.float32)


def mean_closeness(heading, tolerance=0.5, n=2000) -> float:
    """E[max(0, 1 - |a - h|^2 / tol)] for a uniform on [-1, 1]^2, by the midpoint rule."""
    x = (np.arange(n) + 0.5) / n * 2 - 1
    dx, dy = np.meshgrid(x - heading[0], x - heading[1])
    return float(np.maximum(0.0, 1.0 - (dx**2 + dy**2) / tolerance).mean())


# a_d uniform picks the paying option w.p. 1/3 whatever c is; target_option is a permutation of the options
RANDOM_RETURN = sum(mean_closeness(h) for h in HEADING) / 9


def one_step(env, params, context, option, heading):
    state = env.reset(jax.random.key(0), params)[1].replace(context=jnp.int32(context))
    return env.step_env(jax.random.key(1), state, (jnp.int32(option), jnp.asarray(heading, jnp.float32)), params)


def random_policy(key, obs):
    (key_option, key_heading), n = jax.random.split(key), obs["vector"].shape[0]
    return jax.random.randint(key_option, (n,), 0, 3), jax.random.uniform(key_heading, (n, 2), minval=-1, maxval=1)


def optimal_policy(key, obs):
    """Scripted from the observation alone: the context's target while c is shown, else the step-1 option's heading."""
    vector = obs["vector"]
    shown = vector[:, :3].sum(-1) > 0
    option = jnp.where(shown, jnp.asarray(TARGET)[jnp.argmax(vector[:, :3], -1)], jnp.argmax(vector[:, 3:6], -1))
    return option, jnp.asarray(HEADING)[option]


def rollout(env, params, policy, key, num_envs=1024, num_steps=10):
    """Stacked (T, B) outputs of a jitted vmapped rollout through `env.step` (auto-reset)."""

    def run(key):
        key_reset, key_scan = jax.random.split(key)
        carry = jax.vmap(env.reset, (0, None))(jax.random.split(key_reset, num_envs), params)

        def body(carry, key):
            key_action, key_step = jax.random.split(key)
            action = policy(key_action, carry[0])
            obs, state, reward, terminated, truncated, info = jax.vmap(env.step, (0, 0, 0, None))(
                jax.random.split(key_step, num_envs), carry[1], action, params
            )
            return (obs, state), dict(obs=obs, reward=reward, terminated=terminated, truncated=truncated, info=info)

        return jax.lax.scan(body, carry, jax.random.split(key_scan, num_steps))[1]

    return jax.jit(run)(key)


def mean_return(out) -> float:
    done = out["terminated"] | out["truncated"]
    return float(jnp.sum(jnp.where(done, out["info"]["episode_return"], 0.0)) / jnp.sum(done))


@pytest.mark.parametrize("name", MAKERS)
def test_observation_matches_the_maze_structure_and_spaces(name):
    env, params = MAKERS[name]()
    obs, _ = env.reset(jax.random.key(0), params)
    assert {k: (v.shape, v.dtype) for k, v in obs.items()} == {
        "local": ((2, 5, 5), jnp.float32),
        "vector": ((len(probes.VECTOR_FEATURES),), jnp.float32),
        "action_mask": ((3,), jnp.bool_),
    }
    assert env.observation_space(params).contains({k: np.asarray(v) for k, v in obs.items()})
    assert env.action_space(params).contains((2, np.zeros(2, np.float32)))


def test_bandit_exact_rewards():
    env, params = probes.make_hybrid_bandit()
    assert TARGET[0] == 2
    _, _, reward, terminated, truncated, info = one_step(env, params, 0, 2, HEADING[2])
    assert float(reward) == 1.0 and bool(terminated) and not bool(truncated)
    assert bool(info["success"]) and int(info["episode_length"]) == 1 and float(info["episode_return"]) == 1.0
    for option in (0, 1):  # the wrong option pays nothing, even at its own heading
        assert float(one_step(env, params, 0, option, HEADING[option])[2]) == 0.0
    _, _, reward, _, _, info = one_step(env, params, 0, 2, HEADING[2] + np.float32([0.5, 0.0]))
    assert float(reward) == pytest.approx(1 - 0.25 / 0.5) and not bool(info["success"])
    # a_c is clipped: (0, -3) -> (0, -1), 0.25 below h_2 = (0, -0.75)
    assert float(one_step(env, params, 0, 2, [0.0, -3.0])[2]) == pytest.approx(1 - 0.0625 / 0.5)
    assert float(one_step(env, params, 0, 2, HEADING[0])[2]) == 0.0  # the right option, another's heading
    _, tied = probes.make_hybrid_bandit(decoy_value=1.0)
    assert float(one_step(env, tied, 0, 0, HEADING[0])[2]) == 1.0
    assert float(one_step(env, tied, 0, 0, HEADING[2])[2]) == 0.0


def test_two_step_exact_rewards_memory_in_the_observation_and_truncation():
    env, params = probes.make_two_step_probe()
    obs, state, reward, terminated, truncated, _ = one_step(env, params, 0, 2, [1.0, 1.0])
    assert float(reward) == 0.0 and not bool(terminated) and not bool(truncated)
    np.testing.assert_array_equal(obs["vector"], [0, 0, 0, 0, 0, 1, 0.5])  # c hidden, d1 = 2 shown
    np.testing.assert_array_equal(obs["local"][1, :3], np.float32([[0] * 5, [0] * 5, [1] * 5]))
    assert bool(jnp.all(obs["action_mask"]))
    for heading, expected in ((HEADING[2], 1.0), (HEADING[1], 0.0), ([0.0, -1.0], 1 - 0.0625 / 0.5)):
        action = (jnp.int32(0), jnp.asarray(heading, jnp.float32))  # the step-2 a_d is unused
        _, _, reward, terminated, _, info = env.step_env(jax.random.key(2), state, action, params)
        assert float(reward) == pytest.approx(expected) and bool(terminated) and int(info["episode_length"]) == 2
    wrong = one_step(env, params, 0, 0, HEADING[0])[1]  # d1 = 0 is not context 0's target
    assert float(env.step_env(jax.random.key(2), wrong, (0, jnp.asarray(HEADING[0])), params)[2]) == 0.0
    _, short = probes.make_two_step_probe(horizon=1)
    _, _, reward, terminated, truncated, info = one_step(env, short, 0, 2, HEADING[2])
    assert bool(truncated) and not bool(terminated) and not bool(info["success"]) and float(reward) == 0.0
    _, markov = probes.make_two_step_probe(show_context=True)
    obs, state, *_ = one_step(env, markov, 0, 2, [1.0, 1.0])
    np.testing.assert_array_equal(obs["vector"], [1, 0, 0, 0, 0, 1, 0.5])  # the Markov variant keeps c = 0 shown
    assert float(env.step_env(jax.random.key(2), state, (0, jnp.asarray(HEADING[2])), markov)[2]) == 1.0


@pytest.mark.parametrize("name", ["bandit", "two_step"])
def test_auto_reset_under_vmap(name):
    env, params = MAKERS[name]()
    out = rollout(env, params, random_policy, jax.random.key(3), num_envs=1024, num_steps=10)
    vector, final = out["obs"]["vector"], out["info"]["final_obs"]["vector"]  # (T, B, V)
    length = 1 if name == "bandit" else 2
    ends = (np.arange(10) % length) == length - 1
    np.testing.assert_array_equal(out["terminated"], np.broadcast_to(ends[:, None], (10, 1024)))
    assert not bool(jnp.any(out["truncated"]))
    done = out["terminated"]
    assert bool(jnp.all(jnp.where(done, out["info"]["episode_length"], length) == length))
    # after an end: a fresh episode (c shown, time 0); the finished one's last observation is in final_obs
    assert bool(jnp.all(jnp.where(done, vector[..., :3].sum(-1), 1) == 1))
    assert bool(jnp.all(jnp.where(done, vector[..., -1], 0) == 0))
    assert bool(jnp.all(jnp.where(done, final[..., -1], 1) == 1))
    contexts = np.bincount(np.asarray(jnp.argmax(vector[-1, :, :3], -1)), minlength=3) / 1024
    assert np.all(contexts > 0.25)


@pytest.mark.parametrize("name", MAKERS)
def test_step_compiles_once(name):
    env, params = MAKERS[name]()
    chex.clear_trace_counter()

    @jax.jit
    @chex.assert_max_traces(n=1)
    def step(key, state, action, params):
        return env.step(key, state, action, params)

    _, state = env.reset(jax.random.key(0), params)
    for i, p in enumerate([params, params.replace(decoy_value=1.0), params.replace(horizon=3)]):
        action = (jnp.int32(i % 3), jnp.full((2,), 0.1 * i, jnp.float32))
        state = step(jax.random.key(i), state, action, p)[1]


@pytest.mark.parametrize("name", MAKERS)
def test_scripted_optimal_and_uniform_random_returns(name):
    env, params = MAKERS[name]()
    assert RANDOM_RETURN == pytest.approx(0.0434, abs=1e-4)
    optimal = rollout(env, params, optimal_policy, jax.random.key(4))
    assert mean_return(optimal) >= 0.99
    assert bool(jnp.all(jnp.where(optimal["terminated"], optimal["info"]["success"], True)))
    random = rollout(env, params, random_policy, jax.random.key(5), num_steps=20)
    assert mean_return(random) == pytest.approx(RANDOM_RETURN, abs=0.01)


@pytest.mark.parametrize("decoy_value, agnostic, conditioned", [(0.0, 1 / 3, 1 / 3), (1.0, 1 / 3, 1.0)])
def test_a_d_agnostic_bound_under_uniform_a_d(decoy_value, agnostic, conditioned):
    """Best a_c on a grid, for a_d uniform: one a_c for every a_d (agnostic) vs one per a_d (conditioned)."""
    env, params = probes.make_hybrid_bandit(decoy_value=decoy_value)
    grid = jnp.stack(jnp.meshgrid(jnp.linspace(-1, 1, 201), jnp.linspace(-1, 1, 201)), -1).reshape(-1, 2)
    headings = jnp.concatenate([grid, jnp.asarray(HEADING)])  # (G, 2)
    reward = jax.vmap(jax.vmap(env.reward, (None, None, 0, None)), (0, 0, None, None))
    for context in range(3):
        table = reward(jnp.full((3,), context), jnp.arange(3), headings, params)  # (3 options, G)
        assert float(table.mean(0).max()) == pytest.approx(agnostic, abs=1e-6)
        assert float(table.max(1).mean()) == pytest.approx(conditioned, abs=1e-6)
    # TwoStepProbe at the optimum: d1 = target_option[c], c uniform; a step-2 a_c blind to d1 gets <= 1/3
    blind = reward(jnp.arange(3), jnp.asarray(TARGET), headings, params)  # (3 contexts, G)
    assert float(blind.mean(0).max()) == pytest.approx(1 / 3, abs=1e-6)


def test_masked_option_is_executed_as_noop_and_never_rewarded():
    env, params = probes.make_masked_bandit()
    obs, state = jax.vmap(env.reset, (0, None))(jax.random.split(jax.random.key(0), 64), params)
    expected = np.bool_([[1, 1, 1], [1, 1, 1], [1, 1, 0]])[np.asarray(state.context)]  # option 2 off in context 2
    np.testing.assert_array_equal(obs["action_mask"], expected)
    for heading in (*HEADING, [0.0, 0.0]):
        _, _, reward, _, _, info = one_step(env, params, 2, 2, heading)
        assert float(reward) == 0.0 and int(info["invalid_options"]) == 1
    # counts as NoOp: with NoOp as context 2's target, the masked choice pays NoOp's reward
    noop_target = params.replace(target_option=jnp.asarray([2, 0, 0], jnp.int32))
    assert float(one_step(env, noop_target, 2, 2, HEADING[0])[2]) == 1.0
    assert float(one_step(env, noop_target, 2, 2, HEADING[2])[2]) == 0.0
    out = rollout(env, params, random_policy, jax.random.key(6), num_steps=10)
    masked = out["info"]["invalid_options"] > 0  # every step ends a bandit episode
    assert 0 < float(masked.mean()) < 1 and float(jnp.max(jnp.where(masked, out["reward"], 0.0))) == 0.0


def test_the_memory_task_pays_only_a_memory_of_the_first_option():
    """Optimal play (the context's target at step 1, its heading at step 3) returns 1 in every context, the steps
    after the first show nothing of c or d1, the episode ends after the 2 unpaid tail steps, and a memoryless
    step-3 heading (one h_d for every context) succeeds in exactly one context: 1/3."""
    env, params = probes.make_memory_probe()
    step = jax.jit(env.step_env)
    assert params.horizon == 5

    def play(context, first_option, paid_heading):
        _, state = env.reset(jax.random.key(0), params)
        state = state.replace(context=jnp.int32(context))
        total, observations, ends = 0.0, [], []
        for t in range(5):
            action = (jnp.int32(first_option if t == 0 else 0), jnp.array(paid_heading if t == 2 else (0.0, 0.0)))
            obs, state, reward, terminated, truncated, info = step(jax.random.key(1), state, action, params)
            total += float(reward)
            observations.append(np.asarray(obs["vector"][:-1]))
            ends.append(bool(terminated) or bool(truncated))
        assert ends == [False] * 4 + [True] and bool(terminated)
        return total, bool(info["success"]), observations

    headings = np.asarray(params.target_heading)
    targets = np.asarray(params.target_option)
    for context in range(3):
        total, success, observations = play(context, targets[context], tuple(headings[targets[context]]))
        assert total == pytest.approx(1.0) and success
        assert all((o == 0).all() for o in observations)  # no trace of c or d1 after step 1
    # memoryless at step 3: one heading for every context, with the step-1 options still optimal
    for d in range(3):
        successes = [play(c, targets[c], tuple(headings[d]))[1] for c in range(3)]
        assert sum(successes) == 1
