"""The env spec (envs_jax/spec.py): what each env declares, the errors a malformed spec gets, and that tart_jax/
reads observations only through it."""

from __future__ import annotations

import re

import jax
import numpy as np
import pytest
from paths import REPOSITORY

import envs_jax.maze as maze
from envs_jax import probes
from envs_jax.spec import GRID, MASK, VECTOR, EnvSpec, ObsField, spec_of
from tart_jax import observations

pytestmark = pytest.mark.timeout(120)


@pytest.mark.parametrize(
    "make", [lambda: maze.make("easy"), lambda: maze.make("hard"), probes.make_two_step_probe, probes.make_box_bandit]
)
def test_every_env_observation_matches_its_spec(make):
    env, params = make()
    spec = spec_of(env)
    obs, _ = env.reset(jax.random.PRNGKey(0), params)
    assert set(obs) == {field.name for field in spec.observation}
    for field in spec.observation:
        assert obs[field.name].shape == field.shape, field
        assert obs[field.name].dtype == (np.bool_ if field.kind == MASK else np.float32), field
    assert spec.num_options == env.num_actions
    batch = jax.tree.map(lambda x: np.stack([x, x]), obs)
    mask = np.asarray(observations.action_mask(spec, batch))
    assert mask.shape == (2, spec.num_options) and mask.dtype == np.bool_


def test_the_box_bandit_declares_a_vector_only_observation_without_mask_and_a_unit_box():
    spec = probes.BoxBandit.spec
    assert [f.kind for f in spec.observation] == [VECTOR] and spec.mask is None
    assert spec.continuous_low == (0.0,) * 4 and spec.continuous_high == (1.0,) * 4
    assert spec.continuous_center == (0.5,) * 4 and spec.continuous_half_width == (0.5,) * 4
    assert not spec.unit_box and maze.make("easy")[0].spec.unit_box
    assert spec.dynamics_field.name == "features"  # the first vector field when none is named


@pytest.mark.parametrize(
    "build, message",
    [
        (lambda: ObsField("x", (3,), "image"), "kind must be one of"),
        (lambda: ObsField("x", (5, 5), GRID), "rank 3"),
        (lambda: EnvSpec((ObsField("m", (3,), MASK),), 3, 2), "at least one grid or vector"),
        (lambda: EnvSpec((ObsField("v", (4,), VECTOR), ObsField("m", (2,), MASK)), 3, 2), r"must have shape \(3,\)"),
        (lambda: EnvSpec((ObsField("v", (4,), VECTOR),), 3, 2, continuous_low=1.0), "continuous_low must be <"),
        (lambda: EnvSpec((ObsField("v", (4,), VECTOR),), 3, 2, continuous_low=(0.0,) * 3), "2 entries"),
        (lambda: EnvSpec((ObsField("v", (4,), VECTOR),), 3, 2, dynamics_features="w"), "not a vector field"),
        (lambda: EnvSpec((ObsField("v", (4,), VECTOR), ObsField("v", (2,), VECTOR)), 3, 2), "unique"),
    ],
)
def test_a_malformed_spec_fails_naming_the_problem(build, message):
    with pytest.raises(ValueError, match=message):
        build()


def test_an_env_without_spec_is_named():
    class Bare:
        pass

    with pytest.raises(TypeError, match="Bare declares no `spec`"):
        spec_of(Bare())


def test_tart_jax_names_no_maze_observation_field():
    # every observation field the learners read comes from the env's spec (tart_jax/observations.py)
    pattern = re.compile(r"""["'](local|vector|action_mask)["']""")
    offenders = [
        f"{path.relative_to(REPOSITORY)}:{number}"
        for path in sorted((REPOSITORY / "tart_jax").rglob("*.py"))
        for number, line in enumerate(path.read_text().splitlines(), 1)
        if pattern.search(line)
    ]
    assert not offenders, offenders
