"""What a learner needs to know about an env, declared by the env: `EnvSpec`.

Every env the trainers run (the maze, the probes, an adapter of a host env such as the air-combat pool)
exposes `env.spec`, an `EnvSpec`. The learners build everything from it and from nothing else:

- the state encoder: one conv torso per `GRID` field (channels first, (C, H, W)), one MLP over the
  concatenation of the `VECTOR` fields, their outputs concatenated (tart_jax.networks.StateEncoder);
- the action mask: the `MASK` field, bool (num_options,), True where an option may be chosen (an env with
  no mask field allows every option);
- the continuous action: a_c of width `continuous_dim` in the box [continuous_low, continuous_high];
  the policies squash to it (tart_jax.distributions.tanh_normal's bounds), the off-policy baselines rescale
  their [-1, 1] outputs onto it;
- `dynamics_features`: the VECTOR field whose change HyAR's VAE predicts (features in [-1, 1]).

This module imports no JAX, so a host env adapter can declare its spec in a process that never imports it.
"""

from __future__ import annotations

import dataclasses

GRID, VECTOR, MASK = "grid", "vector", "mask"
KINDS = (GRID, VECTOR, MASK)
_RANKS = {GRID: 3, VECTOR: 1, MASK: 1}


@dataclasses.dataclass(frozen=True)
class ObsField:
    """One named array of the observation dict (shapes without batch axes)."""

    name: str
    shape: tuple[int, ...]
    kind: str  # GRID (C, H, W) float32, VECTOR (F,) float32, MASK (num_options,) bool

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"observation field {self.name!r}: kind must be one of {KINDS}, got {self.kind!r}")
        shape = tuple(int(size) for size in self.shape)
        if len(shape) != _RANKS[self.kind] or min(shape) < 1:
            raise ValueError(
                f"observation field {self.name!r}: a {self.kind} field has shape of rank {_RANKS[self.kind]} with "
                f"sizes >= 1, got {self.shape}"
            )
        object.__setattr__(self, "shape", shape)


@dataclasses.dataclass(frozen=True)
class EnvSpec:
    """The observation fields, the options and the continuous action box of an env (module docstring)."""

    observation: tuple[ObsField, ...]
    num_options: int
    continuous_dim: int
    continuous_low: tuple[float, ...] | float = -1.0  # a scalar applies to every dimension
    continuous_high: tuple[float, ...] | float = 1.0
    dynamics_features: str | None = None  # a VECTOR field (HyAR's dynamics target); None: the first one

    def __post_init__(self):
        object.__setattr__(self, "observation", tuple(self.observation))
        object.__setattr__(self, "continuous_low", self._bound(self.continuous_low, "continuous_low"))
        object.__setattr__(self, "continuous_high", self._bound(self.continuous_high, "continuous_high"))
        names = [field.name for field in self.observation]
        if len(set(names)) != len(names):
            raise ValueError(f"observation field names must be unique, got {names}")
        if self.num_options < 1 or self.continuous_dim < 1:
            raise ValueError(
                f"num_options and continuous_dim must be >= 1, got {self.num_options}, {self.continuous_dim}"
            )
        if not self.grids and not self.vectors:
            raise ValueError("an EnvSpec needs at least one grid or vector observation field to encode")
        masks = self.fields(MASK)
        if len(masks) > 1:
            raise ValueError(f"at most one mask field, got {[field.name for field in masks]}")
        if masks and masks[0].shape != (self.num_options,):
            raise ValueError(
                f"mask field {masks[0].name!r} must have shape ({self.num_options},), got {masks[0].shape}"
            )
        if any(low >= high for low, high in zip(self.continuous_low, self.continuous_high, strict=True)):
            raise ValueError(
                f"continuous_low must be < continuous_high, got {self.continuous_low}, {self.continuous_high}"
            )
        if self.dynamics_features is not None and self.dynamics_features not in [f.name for f in self.vectors]:
            raise ValueError(f"dynamics_features {self.dynamics_features!r} is not a vector field of {names}")

    def _bound(self, value, name: str) -> tuple[float, ...]:
        values = (float(value),) * self.continuous_dim if isinstance(value, int | float) else tuple(map(float, value))
        if len(values) != self.continuous_dim:
            raise ValueError(f"{name} must have continuous_dim = {self.continuous_dim} entries, got {len(values)}")
        return values

    def fields(self, kind: str) -> tuple[ObsField, ...]:
        return tuple(field for field in self.observation if field.kind == kind)

    @property
    def grids(self) -> tuple[ObsField, ...]:
        return self.fields(GRID)

    @property
    def vectors(self) -> tuple[ObsField, ...]:
        return self.fields(VECTOR)

    @property
    def mask(self) -> str | None:
        """The name of the action-mask field, or None (every option allowed)."""
        masks = self.fields(MASK)
        return masks[0].name if masks else None

    @property
    def dynamics_field(self) -> ObsField:
        """The VECTOR field HyAR's dynamics head predicts the change of."""
        name = (self.dynamics_features or self.vectors[0].name) if self.vectors else None
        if name is None:
            raise ValueError("this env has no vector field for HyAR's dynamics target (EnvSpec.dynamics_features)")
        return next(field for field in self.vectors if field.name == name)

    @property
    def unit_box(self) -> bool:
        """a_c's box is [-1, 1]^C, where squashing and rescaling are the identity maps."""
        return set(self.continuous_low) == {-1.0} and set(self.continuous_high) == {1.0}

    @property
    def continuous_center(self) -> tuple[float, ...]:
        return tuple((low + high) / 2 for low, high in zip(self.continuous_low, self.continuous_high, strict=True))

    @property
    def continuous_half_width(self) -> tuple[float, ...]:
        return tuple((high - low) / 2 for low, high in zip(self.continuous_low, self.continuous_high, strict=True))


def spec_of(env) -> EnvSpec:
    """env.spec, or an error naming what is missing."""
    spec = getattr(env, "spec", None)
    if not isinstance(spec, EnvSpec):
        raise TypeError(f"{type(env).__name__} declares no `spec` (an envs_jax.spec.EnvSpec); see envs_jax/spec.py")
    return spec
