"""The hybrid action distribution of Eq. (8): pi_d(a_d | s) * pi_c(a_c | s, a_d, q).

The discrete actor is a categorical over the valid options (`masked_categorical`); the continuous actor
is a tanh-squashed diagonal Gaussian on [-1, 1]^D, affinely mapped onto the env's action box where the env
declares another one (`TanhNormal`, e.g. the air combat's [0, 1]^4). TART trains the two with separate PPO
ratios, so `hybrid_log_prob` returns the two log-probabilities apart, never their sum.

Rollouts should store the pre-tanh sample u (`HybridAction.pre_tanh`): `log_prob_pre_tanh(u)` is exact,
while `log_prob(a)` has to invert the tanh, which float32 cannot do near the bounds.
"""

from __future__ import annotations

import math

import chex
import distrax
import jax
import jax.numpy as jnp
from flax import struct

# The logit given to masked actions: finite, so no inf - inf = nan, and exp(MASKED_LOGIT - max) is exactly
# 0 in float32, so masked actions have probability 0, are never sampled and add 0 to the entropy.
# Not finfo.min: a later scaling or difference of two such logits would overflow to -inf.
MASKED_LOGIT = -1e9

# log_prob(a) clips a to [-1 + ARCTANH_EPSILON, 1 - ARCTANH_EPSILON] before arctanh, i.e. |u| <= ~7.25.
# float32 tanh(u) rounds to exactly +-1 for |u| > ~9, where arctanh is infinite; 1e-6 is about 17 float32
# steps below 1. The density of actions closer to the bound than this is that of the clip point.
ARCTANH_EPSILON = 1e-6

_HALF_LOG_TWO_PI = 0.5 * math.log(2.0 * math.pi)


def masked_categorical(logits: jax.Array, mask: jax.Array) -> distrax.Categorical:
    """A categorical over the valid actions only.

    Args:
        logits: (..., K) float, unnormalised log-probabilities.
        mask: (..., K) bool, True where the action is valid.

    Returns:
        A `distrax.Categorical` with batch shape (...) whose masked actions have probability exactly 0:
        `sample` never draws them, `entropy` sums over valid actions only, and `log_prob` of a valid
        action is its log-softmax over the valid logits. `log_prob` of a masked action is about
        MASKED_LOGIT (finite, not -inf). No gradient reaches the masked logits.
        If every action in a row is masked (it should not happen: NoOp is always valid in our envs), all
        logits are equal, so the row is uniform over all K actions: finite, entropy log K.
    """
    chex.assert_equal_shape([logits, mask])
    return distrax.Categorical(logits=jnp.where(mask, logits, jnp.asarray(MASKED_LOGIT, logits.dtype)))


def _log_one_minus_tanh_squared(pre_tanh: jax.Array) -> jax.Array:
    """log(1 - tanh(u)^2) = 2 * (log 2 - u - softplus(-2u)), finite for every finite u; same shape."""
    return 2.0 * (math.log(2.0) - pre_tanh - jax.nn.softplus(-2.0 * pre_tanh))


@struct.dataclass
class TanhNormal:
    """a = tanh(u), u ~ N(mean, diag(exp(log_std)^2)); event shape (D,), batch shape (...).

    Own frozen dataclass rather than `distrax.Transformed(MultivariateNormalDiag, Tanh)`: distrax's
    `log_prob(a)` inverts with an unclipped arctanh (inf/nan at +-1), and it has neither a pre-tanh
    log-prob nor an entropy, so a wrapper would be longer than the few formulas below.

    Attributes:
        mean: (..., D) mean of u.
        log_std: (..., D) log standard deviation of u (clipped by `tanh_normal`).
    """

    mean: jax.Array
    log_std: jax.Array
    # the action box [center - half_width, center + half_width] that a = center + half_width * tanh(u) lands in,
    # as static tuples of D floats; None is [-1, 1]^D (and computes exactly the unscaled formulas)
    center: tuple[float, ...] | None = struct.field(pytree_node=False, default=None)
    half_width: tuple[float, ...] | None = struct.field(pytree_node=False, default=None)

    def squash(self, pre_tanh: jax.Array) -> jax.Array:
        """a = center + half_width * tanh(u), in the action box; (..., D)."""
        if self.center is None:
            return jnp.tanh(pre_tanh)
        center, half_width = (jnp.asarray(bound, pre_tanh.dtype) for bound in (self.center, self.half_width))
        return center + half_width * jnp.tanh(pre_tanh)

    def _log_scale(self) -> jax.Array | float:
        """sum_D log(half_width): the log-Jacobian of the affine map from [-1, 1]^D onto the box."""
        return 0.0 if self.center is None else float(sum(math.log(width) for width in self.half_width))

    def sample_pre_tanh(self, key: jax.Array) -> jax.Array:
        """u ~ N(mean, std^2), reparameterised; (..., D). The same key gives the u under `sample(key)`."""
        noise = jax.random.normal(key, self.mean.shape, self.mean.dtype)
        return self.mean + jnp.exp(self.log_std) * noise

    def sample(self, key: jax.Array) -> jax.Array:
        """a = squash(u) in the action box; (..., D)."""
        return self.squash(self.sample_pre_tanh(key))

    def sample_and_log_prob(self, key: jax.Array) -> tuple[jax.Array, jax.Array]:
        """(a (..., D), log p(a) (...)), the log-density computed from u, not by inverting a."""
        pre_tanh = self.sample_pre_tanh(key)
        return self.squash(pre_tanh), self.log_prob_pre_tanh(pre_tanh)

    def log_prob_pre_tanh(self, pre_tanh: jax.Array) -> jax.Array:
        """log p(a = squash(u)) = sum_D [log N(u; mean, std) - log(1 - tanh(u)^2) - log half_width];
        u (..., D) -> (...). The last term is 0 on [-1, 1]^D."""
        standardised = (pre_tanh - self.mean) * jnp.exp(-self.log_std)
        log_normal = -0.5 * jnp.square(standardised) - self.log_std - _HALF_LOG_TWO_PI
        log_density = jnp.sum(log_normal - _log_one_minus_tanh_squared(pre_tanh), axis=-1)
        return log_density if self.center is None else log_density - self._log_scale()

    def log_prob(self, action: jax.Array) -> jax.Array:
        """log p(a) for a stored action a (..., D) in the box -> (...), via u = arctanh(clip(y, +-(1 -
        ARCTANH_EPSILON))) of y = (a - center) / half_width."""
        if self.center is not None:
            action = (action - jnp.asarray(self.center, action.dtype)) / jnp.asarray(self.half_width, action.dtype)
        clipped = jnp.clip(action, -1.0 + ARCTANH_EPSILON, 1.0 - ARCTANH_EPSILON)
        return self.log_prob_pre_tanh(jnp.arctanh(clipped))

    def base_entropy(self) -> jax.Array:
        """Closed-form entropy of the Gaussian u, sum_D (0.5 log(2 pi e) + log_std); (...).

        The usual PPO entropy bonus for squashed policies; it exceeds the entropy of a by
        -E[sum log(1 - tanh(u)^2)] >= 0.
        """
        return jnp.sum(self.log_std + _HALF_LOG_TWO_PI + 0.5, axis=-1)

    def entropy_estimate(self, key: jax.Array, num_samples: int = 1) -> jax.Array:
        """Unbiased, reparameterised Monte Carlo estimate of the entropy of a; (...).

        By the change of variables H(a) = H(u) + E_u[sum_D log(1 - tanh(u)^2)]: the Gaussian part is
        exact (`base_entropy`) and only the Jacobian term is averaged over `num_samples` (a static int)
        draws. Averaging -log p(a) instead is also unbiased; per draw this estimator has much less variance
        for a narrow Gaussian (at mean 0: 0.0002 against 0.48 for std 0.1, 0.014 against 0.35 for std 0.3)
        and somewhat more for a wide one (0.76 against 0.05 for std 1, 12 against 7.5 for std 3).
        """
        noise = jax.random.normal(key, (num_samples, *self.mean.shape), self.mean.dtype)
        pre_tanh = self.mean + jnp.exp(self.log_std) * noise
        log_jacobian = jnp.sum(_log_one_minus_tanh_squared(pre_tanh), axis=-1)
        return self.base_entropy() + jnp.mean(log_jacobian, axis=0)

    def mode(self) -> jax.Array:
        """squash(mean), the deterministic action for evaluation; (..., D)."""
        return self.squash(self.mean)


def tanh_normal(
    mean: jax.Array,
    log_std: jax.Array,
    min_log_std: float = -5.0,
    max_log_std: float = 2.0,
    bounds: tuple[tuple[float, ...], tuple[float, ...]] | None = None,
) -> TanhNormal:
    """A `TanhNormal` from network outputs mean (..., D) and log_std (..., D), log_std clipped to the range.

    bounds = (low, high), D floats each: a lands in [low, high] (None, or exactly [-1, 1]^D: the plain tanh)."""
    chex.assert_equal_shape([mean, log_std])
    log_std = jnp.clip(log_std, min_log_std, max_log_std)
    if bounds is None or all(low == -1.0 and high == 1.0 for low, high in zip(*bounds, strict=True)):
        return TanhNormal(mean=mean, log_std=log_std)
    low, high = (tuple(float(v) for v in bound) for bound in bounds)
    center = tuple((a + b) / 2 for a, b in zip(low, high, strict=True))
    half_width = tuple((b - a) / 2 for a, b in zip(low, high, strict=True))
    return TanhNormal(mean=mean, log_std=log_std, center=center, half_width=half_width)


@struct.dataclass
class HybridAction:
    """One hybrid action as a rollout stores it.

    Attributes:
        discrete: (...) int32, the option a_d.
        pre_tanh: (..., D) the pre-tanh sample u; the env gets a_c = tanh(u) (`continuous`).
    """

    discrete: jax.Array
    pre_tanh: jax.Array

    @property
    def continuous(self) -> jax.Array:
        """a_c = tanh(u) in [-1, 1]^D; (..., D)."""
        return jnp.tanh(self.pre_tanh)


def hybrid_log_prob(
    discrete_dist: distrax.Categorical, continuous_dist: TanhNormal, discrete: jax.Array, pre_tanh: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """The two factors of Eq. (8) in log space, kept apart for TART's separate PPO ratios.

    Args:
        discrete_dist: pi_d(. | s), batch shape (...).
        continuous_dist: pi_c(. | s, a_d, q), batch shape (...), event shape (D,).
        discrete: (...) int, the stored a_d.
        pre_tanh: (..., D), the stored pre-tanh u_c (a_c = tanh(u_c)).

    Returns:
        (log pi_d(a_d | s), log pi_c(a_c | s, a_d, q)), each (...).
    """
    return discrete_dist.log_prob(discrete), continuous_dist.log_prob_pre_tanh(pre_tanh)
