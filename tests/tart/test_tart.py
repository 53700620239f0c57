"""TART-PPO: probes with known answers, gradient routing of the fused loss, the stored code, warm-up, ablations."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_reproducibility import CONFIG as GOLDEN_RUN
from train_helpers import (
    WIDE_MARGIN_PASSES,
    WIDE_MARGIN_SEEDS,
    passing,
    rollout_batch,
    seed_mesh,
    train,
    train_seeds,
)

import envs_jax.maze as maze
from envs_jax import probes
from tart_jax import evaluate as evaluation
from tart_jax import objective, ppo, representation, segments, tart
from tart_jax.config import config_for

pytestmark = [pytest.mark.timeout(300), pytest.mark.background(seconds=322)]

SMALL = dict(num_envs=16, rollout_steps=8, updates_per_chunk=2, num_epochs=1, num_minibatches=2, warmup_updates=1)


@pytest.fixture(scope="module")
def easy_rollouts():
    """Three TART rollouts on the Easy maze with the initial params (no update in between)."""
    env, params = maze.make("easy")
    config = config_for("tart", **SMALL)
    return (config, *rollout_batch(config, env, params, rollouts=3))


@pytest.mark.learning
@pytest.mark.parametrize("algo", ["tart", "hppo"])
def test_solves_the_hybrid_bandit_that_needs_a_c_given_a_d(algo):
    """decoy_value=1: every option pays at its own heading, so an a_c that ignores a_d is capped at 1/3
    (probes.py); random play returns 0.043. Mean return of the last 5 of 20 updates (20,480 env steps), seeds 0-5,
    one per host device, 2-core AMD EPYC: tart 0.991 0.994 0.959 0.982 0.988 0.992; hppo 0.994 0.991 0.989 0.983
    0.984 0.996 (threshold 0.8; at 15 updates tart 0.841-0.908, too close to it). The [hppo] case is also H-PPO's
    bandit test (test_ppo.py's test on the untied bandit, at the trainer's default learning rate, was merged into it:
    the tied bandit is the harder of the two).
    CI trains seeds 0-3 and asks 3 of them (train_helpers.WIDE_MARGIN_SEEDS: every seed clears it by >= 0.05)."""
    env, params = probes.make_hybrid_bandit(decoy_value=1.0)
    config = config_for(algo, num_envs=64, rollout_steps=16, updates_per_chunk=10, learning_rate=1e-3, history_len=1)
    _, metrics = train_seeds(env, params, config, WIDE_MARGIN_SEEDS, chunks=2)
    count, message = passing(metrics["episode_return"][:, -5:].mean(1), 0.8)
    assert count >= WIDE_MARGIN_PASSES, message


@pytest.mark.learning
@pytest.mark.parametrize("algo", ["tart", "hppo"])
def test_solves_the_two_step_probe_whose_a_c_depends_on_the_earlier_a_d(algo):
    """Step 2 must pick the heading of the option taken at step 1; ignoring it caps the return at 1/3. Mean return
    of the last 5 of 20 updates (20,480 env steps), seeds 0-5, one per host device, 2-core AMD EPYC: tart 0.981
    0.974 0.982 0.982 0.974 0.973; hppo 0.987 0.949 0.943 0.948 0.969 0.916 (threshold 0.8; at 30 updates, the
    earlier budget: tart 0.986 0.927 0.951 0.979 0.838 0.976, hppo 0.922 0.977 0.983 0.959 0.971 0.864).
    CI trains seeds 0-3 and asks 3 of them (train_helpers.WIDE_MARGIN_SEEDS: every seed clears it by >= 0.05)."""
    env, params = probes.make_two_step_probe()
    config = config_for(algo, num_envs=64, rollout_steps=16, updates_per_chunk=10, learning_rate=1e-3, history_len=2)
    _, metrics = train_seeds(env, params, config, WIDE_MARGIN_SEEDS, chunks=2)
    count, message = passing(metrics["episode_return"][:, -5:].mean(1), 0.8)
    assert count >= WIDE_MARGIN_PASSES, message


MEMORY_SEEDS = (0, 1, 2, 3)


def memory_probe_results(algo: str) -> tuple[np.ndarray, np.ndarray]:
    """(greedy success, greedy return) per seed on `probes.make_memory_probe()` after 100 updates (61,440 env
    steps per seed) with K = 3."""
    env, params = probes.make_memory_probe()
    # 64 codes: the step-3 contexts of the three c's must land on different codes while the contexts of every
    # other (step, c, a_d) take codes too; with the default 16 TART's return stayed at 0.27-0.53 (2 seeds)
    extra = {"num_codes": 64} if algo == "tart" else {}
    config = config_for(
        algo, num_envs=64, rollout_steps=24, updates_per_chunk=10, learning_rate=1e-3, history_len=3, **extra
    )
    final, _ = train_seeds(env, params, config, MEMORY_SEEDS, chunks=10)
    mesh = seed_mesh(MEMORY_SEEDS)
    evaluate = mesh.map(evaluation.make_evaluate(config, env, params, 300), num_args=2)
    keys = mesh.pad(np.stack([np.asarray(jax.random.PRNGKey(99))] * len(MEMORY_SEEDS)))
    episode = mesh.unpad(evaluate(mesh.pad(final.params), keys))["episode"]
    return np.asarray(episode["success"]).mean(axis=1), np.asarray(episode["episode_return"]).mean(axis=1)


def memoryless_return_bound() -> float:
    """The best return of one step-3 heading for all three contexts (step-1 options optimal), over a 0.01 grid:
    0.781 at the headings' centroid, where no context succeeds."""
    _, params = probes.make_memory_probe()
    grid = np.stack(np.meshgrid(np.linspace(-1, 1, 201), np.linspace(-1, 1, 201)), -1).reshape(-1, 2)
    headings = np.asarray(params.target_heading)[np.asarray(params.target_option)]  # (3 contexts, 2)
    distance = np.sum((grid[:, None] - headings[None]) ** 2, axis=-1)
    return float(np.max(np.mean(np.maximum(0.0, 1.0 - distance / params.heading_tolerance), axis=1)))


@pytest.mark.learning
@pytest.mark.slow  # 4 algorithms' worth of training: 250-490 s on 2 cores
@pytest.mark.timeout(1500)
def test_only_tart_remembers_the_option_taken_two_steps_before():
    """The step-3 a_c must head for the option of step 1, which no later observation shows (probes.py). A greedy
    policy without memory plays one step-3 heading whatever c was: success <= 1/3 and return <= 0.781 (the
    headings' centroid, `memoryless_return_bound`). TART's context over the last K = 3 states still holds step
    1. Greedy success per seed (300 episodes), seeds 0-3 one per host device, 2-core AMD EPYC: tart 1.00 0.32
    1.00 0.32 (seeds 1 and 3 succeed in one context); hppo and tart-no-rep success 0 0 0 0, return 0.780-0.782
    (they settle at the centroid)."""
    bound = memoryless_return_bound()
    assert bound == pytest.approx(0.78125, abs=1e-3)
    success, returns = memory_probe_results("tart")
    count, message = passing(success, 0.9)
    assert count >= 2, message
    assert returns.max() > bound + 0.15, returns
    for algo in ("hppo", "tart-no-rep"):
        success, returns = memory_probe_results(algo)
        print(algo, "success", success.round(3), "return", returns.round(3))
        assert success.max() <= 1 / 3 + 1e-6 and returns.max() <= bound + 0.01, (algo, success, returns)


@pytest.mark.learning
@pytest.mark.parametrize("algo", ["tart", "hppo"])
def test_solves_the_vector_only_box_bandit_from_the_spec_alone(algo):
    """One vector field, no grid, no mask, a_c in [0, 1]^4 (probes.BoxBandit): the encoder and the squashing come
    from the env's spec. Every option pays at its own a_c, so an a_c ignoring a_d returns <= 1/4; random play
    0.029. Mean return of the last 5 of 30 updates (30,720 env steps), seeds 0-5, one per host device, 2-core AMD
    EPYC: tart 0.943 0.913 0.983 0.901 0.850 0.919; hppo 0.882 0.958 0.941 0.918 0.905 0.985 (threshold 0.8; at 20
    updates tart 0.869-0.923 but hppo's seed 0 at 0.699; at 80, the earlier budget, tart 0.940-0.987, hppo
    0.933-0.989).
    CI trains seeds 0-3 and asks 3 of them (train_helpers.WIDE_MARGIN_SEEDS: every seed clears it by >= 0.05)."""
    env, params = probes.make_box_bandit()
    config = config_for(algo, num_envs=64, rollout_steps=16, updates_per_chunk=10, learning_rate=1e-3, history_len=1)
    _, metrics = train_seeds(env, params, config, WIDE_MARGIN_SEEDS, chunks=3)
    count, message = passing(metrics["episode_return"][:, -5:].mean(1), 0.8)
    assert count >= WIDE_MARGIN_PASSES, message


def test_the_stored_code_and_log_probs_are_reproduced_by_the_loss(easy_rollouts):
    # with the rollout's params the recomputed contexts pick the stored codes (also across the rollout
    # boundary, from the carried observations) and every PPO ratio is exactly 1 (one jitted program: run op by
    # op, the same check compiled some 300 small programs)
    config, parts, runner, data = easy_rollouts
    agent, k = parts.agent, config.history_len

    @jax.jit
    def recompute(params, data):
        transition = data["transition"]
        z_ext = agent.apply(params, data["obs_ext"], method=tart.Agent.encode)
        windows, _ = segments.history_windows(
            z_ext[k - 1 :], transition.done, k, initial_history=z_ext[: k - 1], initial_done=data["done_ext"][: k - 1]
        )
        code, index = tart.select_code(agent, params, windows, transition.option)
        batch = jax.tree.map(lambda x: x[:, : config.envs_per_minibatch], data)
        _, (metrics, _) = parts.loss_fn(params, batch, jnp.float32(1.0), jax.random.PRNGKey(0))
        return code, index, metrics

    code, index, metrics = recompute(runner.params, data)
    np.testing.assert_array_equal(index, data["transition"].code_index)
    np.testing.assert_allclose(code, data["transition"].code, atol=1e-6)
    assert len(np.unique(np.asarray(index))) > 1  # the check is not vacuous
    assert abs(float(metrics["approx_kl_discrete"])) < 1e-6 and abs(float(metrics["approx_kl_continuous"])) < 1e-5


def test_gradient_routing_of_the_fused_loss(easy_rollouts):
    config, parts, runner, data = easy_rollouts
    batch = jax.tree.map(lambda x: x[:, : config.envs_per_minibatch], data)
    term_sets = (("rl",), ("nce",), ("vq",), ("rl", "nce", "vq"))

    @jax.jit  # the four gradients in one program (op by op they compiled some 300 small ones)
    def all_grads(params):
        def grads(terms):
            loss_fn = objective.make_loss_fn(config, parts.agent, terms)
            return jax.grad(lambda p: loss_fn(p, batch, jnp.float32(1.0), jax.random.PRNGKey(0))[0])(params)

        return [grads(terms) for terms in term_sets]

    def norm(tree, module):
        return float(sum(np.sum(np.square(leaf)) for leaf in jax.tree.leaves(tree["params"][module])))

    rl, nce, vq, fused = jax.tree.map(np.asarray, all_grads(runner.params))
    # L_RL sees the stored code as data: nothing reaches the codebook or the representation modules
    for module in ("codebook", "context_projector", "future_projector", "similarity", "psi_d", "psi_c", "decoder"):
        assert norm(rl, module) == 0.0, module
    assert norm(rl, "actor") > 0 and norm(rl, "critic") > 0 and norm(rl, "phi") > 0
    # L_NCE trains phi (through the state history), H, P, psi and W, never the codebook or the policy
    for module in ("phi", "context_projector", "future_projector", "similarity", "psi_d", "psi_c"):
        assert norm(nce, module) > 0, module
    for module in ("codebook", "actor", "critic", "decoder"):
        assert norm(nce, module) == 0.0, module
    # L_VQ moves the codebook, the decoder and (straight through / commitment) H, but not P or the policy
    for module in ("codebook", "decoder", "context_projector", "phi"):
        assert norm(vq, module) > 0, module
    for module in ("future_projector", "similarity", "actor", "critic"):
        assert norm(vq, module) == 0.0, module
    # the fused loss's gradient is the sum of the three
    chex.assert_trees_all_close(fused, jax.tree.map(lambda a, b, c: a + b + c, rl, nce, vq), atol=1e-5)


def test_reversed_hard_negatives_enter_l_nce_and_keep_its_gradient_routing(easy_rollouts):
    """nce_hard_negatives='reversed' adds each anchor's own future in reverse order as a negative: L_NCE grows
    (a larger denominator, same numerator) and its gradient still reaches exactly the modules of plain L_NCE."""
    import dataclasses  # noqa: PLC0415

    config, parts, runner, data = easy_rollouts
    batch = jax.tree.map(lambda x: x[:, : config.envs_per_minibatch], data)
    hard_config = dataclasses.replace(config, nce_hard_negatives="reversed").validate()

    @jax.jit  # both losses in one program (op by op they compiled some 400 small ones)
    def both(params):
        def nce(config):
            loss_fn = objective.make_loss_fn(config, parts.agent.clone(config=config), ("nce",))
            value = lambda p: loss_fn(p, batch, jnp.float32(1.0), jax.random.PRNGKey(0))  # noqa: E731
            (loss, (metrics, *_)), grads = jax.value_and_grad(value, has_aux=True)(params)
            return metrics["loss_nce"], grads

        return nce(config), nce(hard_config)

    (plain_loss, plain_grads), (hard_loss, hard_grads) = jax.tree.map(np.asarray, both(runner.params))
    assert hard_loss > plain_loss
    for module in plain_grads["params"]:
        plain = float(sum(np.sum(np.square(leaf)) for leaf in jax.tree.leaves(plain_grads["params"][module])))
        hard = float(sum(np.sum(np.square(leaf)) for leaf in jax.tree.leaves(hard_grads["params"][module])))
        assert (plain > 0) == (hard > 0), module
    with pytest.raises(ValueError, match="nce_hard_negatives must be one of"):
        config_for("tart", nce_hard_negatives="shuffled")
    with pytest.raises(ValueError, match="needs history_len >= 2"):
        config_for("tart", nce_hard_negatives="reversed", history_len=1)


def test_warmup_fits_only_the_representation():
    env, params = maze.make("easy")
    config = config_for("tart", **{**SMALL, "updates_per_chunk": 1, "warmup_updates": 1})
    init, update_chunk = ppo.make_train(config, env, params)
    update_chunk = jax.jit(update_chunk)
    state = jax.jit(init)(jax.random.PRNGKey(0))
    after_warmup, metrics = update_chunk(state)
    assert float(metrics["warmup"][0]) == 1.0
    for module in ("actor", "critic"):
        chex.assert_trees_all_equal(state.params["params"][module], after_warmup.params["params"][module])
    for module in ("context_projector", "future_projector", "phi"):
        changed = jax.tree.map(
            lambda a, b: bool(jnp.any(a != b)), state.params["params"][module], after_warmup.params["params"][module]
        )
        assert any(jax.tree.leaves(changed)), module
    after_main, metrics = update_chunk(after_warmup)
    assert float(metrics["warmup"][0]) == 0.0
    changed = jax.tree.map(
        lambda a, b: bool(jnp.any(a != b)), after_warmup.params["params"]["actor"], after_main.params["params"]["actor"]
    )
    assert any(jax.tree.leaves(changed))


@pytest.mark.parametrize(
    "algo, present, absent",
    [
        ("tart", {"codebook", "decoder", "context_projector", "future_projector", "similarity"}, set()),
        ("tart-no-nce", {"codebook", "context_projector"}, set()),
        ("tart-no-vq", {"context_projector", "future_projector", "similarity"}, {"codebook", "decoder"}),
        ("hppo", set(), {"codebook", "decoder", "context_projector", "future_projector", "similarity", "psi_d"}),
        ("tart-no-rep", set(), {"codebook", "decoder", "context_projector", "future_projector", "similarity", "psi_d"}),
    ],
)
def test_ablations_share_the_trainer_and_drop_their_parts(algo, present, absent):
    """Traced, not compiled (`jax.eval_shape`): the modules and the loss terms an ablation has are fixed when the
    update is traced. That every ablation's losses stay finite in training is checked where they train: every
    experiments.* run stops on a non-finite loss (the sweep's and the air-combat runs cover every algo)."""
    env, params = maze.make("easy")
    config = config_for(algo, **SMALL)
    init, update_chunk = ppo.make_train(config, env, params)
    state = jax.eval_shape(init, jax.random.PRNGKey(0))
    _, metrics = jax.eval_shape(update_chunk, state)
    modules = set(state.params["params"])
    assert present <= modules and not (absent & modules), modules
    assert ("loss_nce" in metrics) == config.use_nce and ("loss_vq" in metrics) == config.use_vq
    assert metrics["loss_total"].shape == (config.updates_per_chunk,)


@pytest.mark.parametrize(
    "algo, reads_option, reads_code", [("tart", True, True), ("tart-no-rep", True, False), ("hppo", False, False)]
)
def test_what_pi_c_and_v_c_are_conditioned_on(algo, reads_option, reads_code):
    """tart-no-rep: pi_c and V_c read the one-hot a_d and no code; H-PPO neither; TART both."""
    env, env_params = maze.make("easy")
    config = config_for(algo, **SMALL)
    agent = ppo.make_agent(config, env)
    obs, _ = jax.jit(jax.vmap(env.reset, (0, None)))(jax.random.split(jax.random.key(0), 4), env_params)
    params = jax.jit(agent.init)(jax.random.key(1), obs)
    z = jax.jit(lambda params, obs: agent.apply(params, obs, method=tart.Agent.encode))(params, obs)
    code_width = config.code_dim if reads_code else 0
    code = jax.random.normal(jax.random.key(2), (4, code_width))
    outputs = jax.jit(
        lambda option, code: (  # jitted: op by op the check compiled some 160 small programs
            *agent.apply(params, z, option, code, method=tart.Agent.continuous_params),
            agent.apply(params, z, option, code, method=tart.Agent.values)[1],
        )
    )
    base = outputs(jnp.zeros(4, jnp.int32), code)
    other_option = outputs(jnp.full(4, 2, jnp.int32), code)
    assert any(not np.allclose(a, b) for a, b in zip(base, other_option, strict=True)) == reads_option
    if reads_code:
        other_code = outputs(jnp.zeros(4, jnp.int32), code + 1.0)
        assert any(not np.allclose(a, b) for a, b in zip(base, other_code, strict=True))
    input_width = params["params"]["actor"]["continuous_head"]["Dense_0"]["kernel"].shape[0]
    assert input_width == config.state_dim + 3 * reads_option + code_width


def test_masked_options_are_never_executed_in_training_rollouts(easy_rollouts):
    _, _, _, data = easy_rollouts
    transition = data["transition"]
    chosen_mask = jnp.take_along_axis(transition.obs["action_mask"], transition.option[..., None], axis=-1)
    assert bool(jnp.all(chosen_mask)) and bool(jnp.any(transition.option != 0))


def test_same_seed_gives_bitwise_equal_tart_metrics():
    """Two trainers built separately (the second is served by the session's compilation cache) give the same
    numbers bit for bit from the same seed, and others from another. The golden run's settings: its programs are
    test_reproducibility.py's and test_host_driver.py's device run, compiled once for the three (the session's
    cache)."""
    env, params = maze.make("easy")
    config = config_for("tart", **GOLDEN_RUN)
    init, update_chunk = (jax.jit(part) for part in ppo.make_train(config, env, params))
    state_a, metrics_a = update_chunk(init(jax.random.PRNGKey(0)))
    _, metrics_c = update_chunk(init(jax.random.PRNGKey(1)))  # the first trainer again: traced once for both seeds
    state_b, metrics_b = train(env, params, config, seed=0)
    chex.assert_trees_all_equal(jax.tree.map(np.asarray, metrics_a), metrics_b)
    chex.assert_trees_all_equal(state_a.params, state_b.params)
    assert not np.array_equal(metrics_a["loss_total"], metrics_c["loss_total"])


def test_grouped_info_nce_is_the_count_weighted_mean_of_per_block_info_nce():
    from tart_jax import losses

    num_steps, num_envs, dim = 6, 4, 3
    keys = jax.random.split(jax.random.PRNGKey(0), 4)
    h = jax.random.normal(keys[0], (num_steps, num_envs, dim))
    p = jax.random.normal(keys[1], (num_steps, num_envs, dim))
    done = jax.random.bernoulli(keys[2], 0.2, (num_steps, num_envs))
    valid = jax.random.bernoulli(keys[3], 0.8, (num_steps, num_envs))
    ids, w = segments.episode_ids(done), jnp.eye(dim) * 0.7

    # each side jitted whole: op by op the check compiled some 200 small programs
    def direct(columns):
        @jax.jit
        def loss_of_columns():
            n = len(columns)
            positives = segments.segment_positive_mask(num_steps, n, ids[:, columns], valid[:, columns], 1)
            flat = segments.flatten_time_env
            return losses.info_nce(
                flat(h[:, columns]), flat(p[:, columns]), w, 0.1, positives, jnp.ravel(valid[:, columns])
            )

        loss, aux = loss_of_columns()
        return float(loss), float(aux["num_valid"])

    def grouped(config):
        return jax.jit(lambda: representation.grouped_info_nce(h, p, valid, ids, w, config, jax.random.PRNGKey(1)))()

    whole = config_for("tart", nce_envs=4, temperature=0.1)
    loss, aux = grouped(whole)
    assert float(loss) == pytest.approx(direct([0, 1, 2, 3])[0], rel=1e-5)
    halves = config_for("tart", nce_envs=2, temperature=0.1)
    loss, aux = grouped(halves)
    (first, n_first), (second, n_second) = direct([0, 1]), direct([2, 3])
    assert float(loss) == pytest.approx((first * n_first + second * n_second) / (n_first + n_second), rel=1e-5)
    assert float(aux["num_valid"]) == n_first + n_second
    with pytest.raises(ValueError, match="nce_envs = 3"):
        config_for("tart", num_envs=64, num_minibatches=4, nce_envs=3)


def test_continuous_next_values_follow_the_taken_step_and_bootstrap_at_episode_ends():
    # env 0: an episode ends at t=1; env 1 runs through the rollout end
    value_c = jnp.array([[1.0, 10.0], [2.0, 20.0], [3.0, 30.0]])
    final = jnp.array([[-1.0, -10.0], [-2.0, -20.0], [-3.0, -30.0]])
    done = jnp.array([[False, False], [True, False], [False, False]])
    fields = {name: None for name in ppo.Transition.__dataclass_fields__}
    transition = ppo.Transition(**{**fields, "value_c": value_c, "next_value_c": final, "done": done})
    expected = [[2.0, 20.0], [-2.0, 30.0], [-3.0, -30.0]]
    np.testing.assert_array_equal(ppo.continuous_next_values(transition), expected)
