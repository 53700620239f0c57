"""The hybrid-action baselines of Table I that are not PPO: PADDPG, P-DQN, MP-DQN and HyAR (H-PPO is a switch of
the on-policy trainer, `tart_jax.config.config_for("hppo")`).

`make_algorithm(algo, train_config, offpolicy_config, env)` builds one as an `Algorithm` (common.py) that
`offpolicy.make_train` runs; each lives in its own module and shares the pieces of common.py and replay.py.
"""

from __future__ import annotations

import importlib

from envs_jax.spec import spec_of
from tart_jax.baselines.common import Algorithm
from tart_jax.baselines.config import OFF_POLICY_ALGORITHMS, OffPolicyConfig, offpolicy_config_for
from tart_jax.config import TrainConfig

# algo -> (module, extra keyword arguments of its make)
_MODULES = {
    "paddpg": ("tart_jax.baselines.paddpg", {}),
    "pdqn": ("tart_jax.baselines.pdqn", {"multipass": False}),
    "mpdqn": ("tart_jax.baselines.pdqn", {"multipass": True}),
    "hyar": ("tart_jax.baselines.hyar", {}),
}


def make_algorithm(algo: str, train_config: TrainConfig, config: OffPolicyConfig, env) -> Algorithm:
    """The `Algorithm` of `algo` for `env`, built from its spec (envs_jax/spec.py)."""
    if algo not in _MODULES:
        raise ValueError(f"unknown off-policy algo {algo!r}; choose one of {list(OFF_POLICY_ALGORITHMS)}")
    module, kwargs = _MODULES[algo]
    make = importlib.import_module(module).make
    return make(train_config, config, spec_of(env), **kwargs)


__all__ = ["OFF_POLICY_ALGORITHMS", "Algorithm", "OffPolicyConfig", "make_algorithm", "offpolicy_config_for"]
