"""Reward terms of the air-combat task: small functions, every weight in `RewardConfig`.

r_t = tail_chase_weight * Phi_t / max_steps                         (dense tail-chase shaping, ours)
    + kill_reward * [opponent eliminated this step]
    - shot_down_penalty * [ownship shot down] - crash_penalty * [ownship crashed]
    - missile_cost * [missile fired] - countermeasure_cost * [countermeasure fired]

Tail-chase potential (OUR formula: Bae et al. 2023's exact one is not available here; shared notes,
aircombat.md Sec. 14, McGrew-style): Phi = S_A * S_R with
S_A = ((1 - AO/pi) + (1 - TA/pi)) / 2  (1 with the nose on the target and sitting on its tail, 0 reversed),
S_R = exp(-|R - R_d| / k)              (1 at the desired range R_d, decaying with scale k).
Dividing by `max_steps` bounds the episode's shaping sum by `tail_chase_weight`, far below the kill reward,
so shaping cannot outweigh winning.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from sims.aircombat.geometry import Relative


@dataclass(frozen=True)
class RewardConfig:
    kill_reward: float = 10.0
    shot_down_penalty: float = 10.0
    crash_penalty: float = 10.0  # altitude floor, overload, collision or a non-finite state
    # paper: "penalties ... for each missile or countermeasure used to encourage efficiency". 0.02 (ours, 1/500 of a
    # kill): at 0.5 and at 0.1 TART stopped firing on Easy within ~60k env steps though locks were held on 40-50 %
    # of the steps (test success 0); at 0.02 and at 0 it kept firing (docs/aircombat.md, "The shot cost")
    missile_cost: float = 0.02
    countermeasure_cost: float = 0.2
    tail_chase_weight: float = 2.0
    desired_range_m: float = 900.0  # the gun envelope's outer edge
    range_scale_m: float = 3000.0


def tail_chase_potential(rel: Relative, config: RewardConfig) -> float:
    """Phi in [0, 1]: high when behind the opponent, nose on it, near the desired range."""
    aspect = 0.5 * ((1.0 - rel.ao / math.pi) + (1.0 - rel.ta / math.pi))
    closeness = math.exp(-abs(rel.range_m - config.desired_range_m) / config.range_scale_m)
    return aspect * closeness


def step_reward(
    rel: Relative,
    config: RewardConfig,
    max_steps: int,
    *,
    killed: bool,
    shot_down: bool,
    crashed: bool,
    fired_missile: bool,
    fired_countermeasure: bool,
) -> float:
    """The ownship's reward for one agent step (see the module docstring)."""
    potential = tail_chase_potential(rel, config)
    # a non-finite state (a crash step) has no geometry to shape from
    reward = config.tail_chase_weight * potential / max_steps if math.isfinite(potential) else 0.0
    reward += config.kill_reward * killed
    reward -= config.shot_down_penalty * shot_down + config.crash_penalty * crashed
    reward -= config.missile_cost * fired_missile + config.countermeasure_cost * fired_countermeasure
    return float(reward)
