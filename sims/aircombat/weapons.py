"""Weapons and countermeasures: missile lock, launches, the gun envelope, countermeasures, budgets, masks.

The discrete option a_d is one of NOOP, MISSILE, GUN, DEFENSE (paper Sec. IV-B). A request whose rule
does not hold is masked (`action_mask`) and, if sent anyway, treated as NoOp without consuming budget.
Both aircraft use the same rules and budgets.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from sims.aircombat.geometry import Relative
from sims.aircombat.missile import DEFEATED, Missile, MissileConfig

NOOP, MISSILE, GUN, DEFENSE = 0, 1, 2, 3
NUM_OPTIONS = 4
OPTION_NAMES = ("noop", "missile", "gun", "defense")


@dataclass(frozen=True)
class WeaponsConfig:
    """Budgets and firing rules of one aircraft. Angles in radians, ranges in metres, times in seconds."""

    missiles_enabled: bool = True
    gun_enabled: bool = True
    countermeasures_enabled: bool = True
    missiles: int = 5  # per episode (paper Sec. IV-B)
    countermeasures: int = 5
    # LAG's launch rule (aircombat.md Sec. 7): AO < 45 deg and R <= 14 km, held for 1 s
    lock_angle_rad: float = math.radians(45.0)
    lock_range_m: float = 14_000.0
    lock_time_s: float = 1.0
    min_launch_interval_s: float = 0.0  # our choice for the ownship: the budget and the per-shot cost ration shots
    missile: MissileConfig = field(default_factory=MissileConfig)
    # AlphaDogfight gun envelope (Pope et al. 2022; aircombat.md Sec. 13): 500-3000 ft, within 1 deg of the NOSE
    gun_min_range_m: float = 500 * 0.3048
    gun_max_range_m: float = 3000 * 0.3048
    gun_max_angle_rad: float = math.radians(1.0)
    # our choice (ADT's rate is not public): 5 in-envelope agent steps (0.5 s of tracking at 10 Hz) kill
    gun_damage_per_step: float = 0.2
    # a countermeasure neutralizes a missile only within twice its kill radius of the defender (paper Sec. IV-B)
    countermeasure_radius_m: float = 600.0
    # paper Sec. IV-B: countermeasures "can neutralize an incoming missile within their effective envelope": our
    # reading is a chance, drawn from the episode's seeded generator (a sure one defeated every missile, so no
    # missile could ever win against a pilot that defends; issue 30)
    countermeasure_success: float = 0.75
    # our reading of "effective only within a circular envelope": one countermeasure acts on every missile inside
    # the envelope, each defeated with `countermeasure_success` (a chaff or flare cloud); False: the nearest only.
    # With the nearest only, a salvo's missiles (~25-150 m apart) outran one defence per step: a uniformly random
    # ownship dumping its five missiles at the merge won 78 % of the Hard geometry (issue 30)
    countermeasure_covers_envelope: bool = True
    # our rule (a fuze's arming time): a missile cannot detonate in its first `missile_arming_s` of flight, so a
    # launch at point-blank range is not a sure kill before any defence (missile.py)
    missile_arming_s: float = 1.0

    def __post_init__(self):
        for name in ("missiles", "countermeasures"):
            if getattr(self, name) < 0:
                raise ValueError(f"WeaponsConfig.{name} must be >= 0, got {getattr(self, name)}")
        if not 0 < self.gun_damage_per_step <= 1:
            raise ValueError(f"WeaponsConfig.gun_damage_per_step must be in (0, 1], got {self.gun_damage_per_step}")
        if not 0.0 <= self.countermeasure_success <= 1.0:
            raise ValueError(
                f"WeaponsConfig.countermeasure_success must be in [0, 1], got {self.countermeasure_success}"
            )
        if self.missile_arming_s < 0:
            raise ValueError(f"WeaponsConfig.missile_arming_s must be >= 0, got {self.missile_arming_s}")
        if self.gun_min_range_m >= self.gun_max_range_m:
            raise ValueError("WeaponsConfig.gun_min_range_m must be below gun_max_range_m")


@dataclass
class Arsenal:
    """One aircraft's weapon state during an episode (mutable host state) and its bookkeeping."""

    config: WeaponsConfig
    missiles_left: int = 0
    countermeasures_left: int = 0
    health: float = 1.0
    lock_held_s: float = 0.0
    last_launch_s: float = -math.inf
    missile_requests: int = 0
    missiles_fired: int = 0
    missiles_hit: int = 0
    countermeasures_used: int = 0
    countermeasures_effective: int = 0
    gun_hits: int = 0
    gun_kills: int = 0

    @classmethod
    def full(cls, config: WeaponsConfig) -> Arsenal:
        return cls(config, missiles_left=config.missiles, countermeasures_left=config.countermeasures)

    @property
    def locked(self) -> bool:
        """A valid lock: the lock geometry has held for `lock_time_s` (small tolerance for float sums)."""
        return self.lock_held_s >= self.config.lock_time_s - 1e-6


def lock_geometry(rel: Relative, config: WeaponsConfig) -> bool:
    """LAG's lock cone: velocity-based AO below the lock angle and range within the lock range."""
    return rel.ao < config.lock_angle_rad and rel.range_m <= config.lock_range_m


def update_lock(arsenal: Arsenal, rel: Relative, dt: float) -> bool:
    """Accumulate (or break) the lock over one agent step of `dt` s; returns whether the geometry holds now."""
    holds = lock_geometry(rel, arsenal.config)
    arsenal.lock_held_s = arsenal.lock_held_s + dt if holds else 0.0
    return holds


def gun_in_envelope(rel: Relative, config: WeaponsConfig) -> bool:
    """The AlphaDogfight WEZ, with the angle measured from the body x-axis (nose), not the velocity vector."""
    return config.gun_min_range_m <= rel.range_m <= config.gun_max_range_m and rel.ata_nose <= config.gun_max_angle_rad


def missiles_in_envelope(missiles: list[Missile], defender: str, position_m: np.ndarray, radius_m: float) -> list:
    """Every active missile aimed at `defender` within `radius_m`, nearest first (ties: the older missile)."""
    inside = [
        (missile.range_to(position_m), missile.id, missile)
        for missile in missiles
        if missile.active and missile.launcher != defender
    ]
    return [missile for distance, _, missile in sorted(inside) if distance <= radius_m]


def threatening_missile(missiles: list[Missile], defender: str, position_m: np.ndarray, radius_m: float):
    """The nearest active missile aimed at `defender` within `radius_m`, or None."""
    inside = missiles_in_envelope(missiles, defender, position_m, radius_m)
    return inside[0] if inside else None


def action_mask(arsenal: Arsenal, rel: Relative, threat: Missile | None, time_s: float) -> np.ndarray:
    """(4,) bool: which options are valid now (NoOp always is)."""
    cfg = arsenal.config
    can_launch = (
        cfg.missiles_enabled
        and arsenal.missiles_left > 0
        and arsenal.locked
        and time_s - arsenal.last_launch_s >= cfg.min_launch_interval_s
    )
    can_shoot = cfg.gun_enabled and gun_in_envelope(rel, cfg)
    can_defend = cfg.countermeasures_enabled and arsenal.countermeasures_left > 0 and threat is not None
    return np.array([True, can_launch, can_shoot, can_defend])


@dataclass(frozen=True)
class OptionOutcome:
    """What executing an option did: the option actually executed (NoOp if the request was invalid),
    a launched missile, whether the gun killed the target, the missiles a countermeasure defeated and those it
    acted on in vain."""

    executed: int
    launched: Missile | None = None
    gun_kill: bool = False
    defeated: tuple[Missile, ...] = ()
    failed: tuple[Missile, ...] = ()


def execute_option(
    option: int,
    mask: np.ndarray,
    arsenal: Arsenal,
    target: Arsenal,
    name: str,
    position_m: np.ndarray,
    velocity_mps: np.ndarray,
    threat: Missile | None,
    time_s: float,
    next_missile_id: int,
    rng: np.random.Generator | None = None,
    envelope: tuple[Missile, ...] | list[Missile] = (),
) -> OptionOutcome:
    """Carry out `option` for the aircraft called `name` if `mask` allows it, updating both arsenals.

    A countermeasure acts on `threat` (the nearest missile in the envelope) and, if `countermeasure_covers_envelope`,
    on the other missiles of `envelope` too. `rng` (the episode's generator) draws, per missile in that order,
    whether it is defeated when `countermeasure_success` < 1; it is drawn only then, so sure countermeasures draw
    nothing."""
    option = int(option)
    if not 0 <= option < NUM_OPTIONS:
        raise ValueError(f"discrete option must be in [0, {NUM_OPTIONS}), got {option}")
    if option == MISSILE:
        arsenal.missile_requests += 1
    if not mask[option] or option == NOOP:
        return OptionOutcome(NOOP)
    if option == MISSILE:
        arsenal.missiles_left -= 1
        arsenal.missiles_fired += 1
        arsenal.last_launch_s = time_s
        cfg = arsenal.config
        missile = Missile.launch(next_missile_id, name, position_m, velocity_mps, cfg.missile, cfg.missile_arming_s)
        return OptionOutcome(MISSILE, launched=missile)
    if option == GUN:
        arsenal.gun_hits += 1
        target.health = max(target.health - arsenal.config.gun_damage_per_step, 0.0)
        killed = target.health <= 1e-9
        arsenal.gun_kills += int(killed)
        return OptionOutcome(GUN, gun_kill=killed)
    arsenal.countermeasures_left -= 1
    arsenal.countermeasures_used += 1
    cfg = arsenal.config
    targets = [threat, *(m for m in envelope if m is not threat)] if cfg.countermeasure_covers_envelope else [threat]
    if cfg.countermeasure_success < 1.0 and rng is None:
        raise ValueError("execute_option: a countermeasure that can fail needs the episode's rng")
    defeated, failed = [], []
    for missile in targets:
        works = cfg.countermeasure_success >= 1.0 or rng.random() < cfg.countermeasure_success
        (defeated if works else failed).append(missile)
    for missile in defeated:
        missile.result = DEFEATED
    arsenal.countermeasures_effective += bool(defeated)
    return OptionOutcome(DEFENSE, defeated=tuple(defeated), failed=tuple(failed))


def shots_per_elimination(arsenal: Arsenal, success: bool, killed_by: str) -> float:
    """SPE (paper Sec. IV-B.4): missiles fired per elimination.

    Our bookkeeping where the paper is terse: a defeat counts the whole budget (`missiles`); a missile kill
    counts the missiles fired up to it; a gun kill after every missile request was invalidated (requests > 0,
    none fired) also counts the budget; any other gun kill counts the missiles fired (0 if none was tried).
    """
    budget = float(arsenal.config.missiles)
    if not success:
        return budget
    if killed_by == "gun" and arsenal.missile_requests > 0 and arsenal.missiles_fired == 0:
        return budget
    return float(arsenal.missiles_fired)
