"""tart_jax/objective.py's switches (TrainConfig.entropy_steps_discrete and advantage_norm) on one Easy-maze rollout
of the initial TART policy."""

from __future__ import annotations

import dataclasses
import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_tart import SMALL
from train_helpers import rollout_batch

import envs_jax.maze as maze
from tart_jax import objective, ppo
from tart_jax.config import config_for

pytestmark = pytest.mark.timeout(300)


@pytest.fixture(scope="module")
def easy_rollouts():
    """One TART rollout on the Easy maze with the initial params (test_tart.py's settings)."""
    env, params = maze.make("easy")
    config = config_for("tart", **SMALL)
    return (config, *rollout_batch(config, env, params, rollouts=1))


def test_the_entropy_over_choice_steps_and_the_batch_wide_advantages(easy_rollouts):
    """TrainConfig.entropy_steps_discrete = "choice" averages pi_d's entropy over the steps whose mask allows two or
    more options (on a one-option step it is 0, so it is the all-steps mean times all / choice steps);
    advantage_norm = "batch" standardises the advantages over the whole rollout in ppo.advantages, which on a
    minibatch of the whole rollout is the per-minibatch recipe's loss."""
    config, parts, runner, data = easy_rollouts
    transition = data["transition"]
    # every other step offers only the option it took
    single = (jnp.arange(transition.option.shape[0]) % 2 == 0)[:, None, None]
    taken = jax.nn.one_hot(transition.option, transition.obs["action_mask"].shape[-1], dtype=bool)
    mask = jnp.where(single, taken, transition.obs["action_mask"])
    doctored = {**data, "transition": transition.replace(obs={**transition.obs, "action_mask": mask})}
    choice = np.asarray(mask.sum(-1) >= 2)
    assert 0 < choice.sum() < choice.size

    def metrics(config, batch):
        loss_fn = jax.jit(objective.make_loss_fn(config, parts.agent))
        return jax.device_get(loss_fn(runner.params, batch, jnp.float32(1.0), jax.random.PRNGKey(0))[1][0])

    everywhere = metrics(config, doctored)["entropy_discrete"]
    over_choices = metrics(dataclasses.replace(config, entropy_steps_discrete="choice"), doctored)
    assert everywhere > 0
    np.testing.assert_allclose(over_choices["entropy_discrete"], everywhere * choice.size / choice.sum(), rtol=1e-5)
    assert over_choices["loss_total"] < metrics(config, doctored)["loss_total"]  # the larger bonus, subtracted

    batch_config = dataclasses.replace(config, advantage_norm="batch")
    standardized = jax.jit(functools.partial(ppo.advantages, batch_config))(runner.carry, transition)
    for head in ("advantages_d", "advantages_c"):
        values = np.asarray(standardized[head])
        np.testing.assert_allclose(values, np.asarray(objective.normalize(data[head])), rtol=1e-5, atol=1e-6)
        assert abs(values.mean()) < 1e-5 and abs(values.std() - 1) < 1e-4
    chex.assert_trees_all_close(
        metrics(batch_config, {**data, **standardized}), metrics(config, data), rtol=1e-5, atol=1e-6
    )
    with pytest.raises(ValueError, match="advantage_norm must be one of"):
        config_for("tart", advantage_norm="episode")
    with pytest.raises(ValueError, match="entropy_steps_discrete must be one of"):
        config_for("tart", entropy_steps_discrete="some")
