"""Scenario configs (paper Sec. IV-B.3) as data: start geometry distributions, opponent, weapons, rewards.

A curriculum such as Bae et al. 2023's (pursuit geometry without weapons, then neutral geometry with
weapons and countermeasures) is a schedule over these configs: `curriculum_stage`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from sims.aircombat.aircraft import InitialState
from sims.aircombat.opponents import EVADER, PILOTS, PURSUER, REACTIVE, PilotConfig, known_opponent
from sims.aircombat.rewards import RewardConfig
from sims.aircombat.weapons import WeaponsConfig

Range = tuple[float, float]  # (low, high), sampled uniformly


@dataclass(frozen=True)
class Geometry:
    """The start geometry distribution, relative to the ownship, which starts at north = east = 0.

    The opponent is placed at `range_m` along the bearing `bearing_rad` from the ownship's nose (0 = dead
    ahead, positive = to the right), `altitude_offset_m` above it, heading `heading_offset_rad` from the
    ownship's heading (0 = same heading, pi = opposite). Speeds are forward speeds.
    """

    ownship_altitude_m: Range = (5500.0, 6500.0)
    ownship_heading_rad: Range = (0.0, 2 * math.pi)
    ownship_speed_mps: Range = (230.0, 260.0)
    range_m: Range = (2000.0, 3000.0)
    bearing_rad: Range = (-0.2, 0.2)
    altitude_offset_m: Range = (-200.0, 200.0)
    heading_offset_rad: Range = (-0.3, 0.3)
    opponent_speed_mps: Range = (220.0, 250.0)
    mirror: bool = False  # also flip the bearing and heading offsets' signs at random (symmetric starts)
    swap_seats: bool = False  # the ownship starts in the opponent's place and vice versa (experiments.opponent)

    def sample(self, rng: np.random.Generator) -> tuple[InitialState, InitialState]:
        """Initial states of (ownship, opponent)."""

        def draw(bounds: Range) -> float:
            return float(rng.uniform(*bounds)) if bounds[1] > bounds[0] else float(bounds[0])

        heading = draw(self.ownship_heading_rad)
        altitude = draw(self.ownship_altitude_m)
        own = InitialState(0.0, 0.0, altitude, heading, draw(self.ownship_speed_mps))
        sign = -1.0 if self.mirror and rng.random() < 0.5 else 1.0
        bearing = heading + sign * draw(self.bearing_rad)
        distance = draw(self.range_m)
        opponent = InitialState(
            north_m=distance * math.cos(bearing),
            east_m=distance * math.sin(bearing),
            altitude_m=altitude + draw(self.altitude_offset_m),
            heading_rad=(heading + sign * draw(self.heading_offset_rad)) % (2 * math.pi),
            speed_mps=draw(self.opponent_speed_mps),
        )
        return (opponent, own) if self.swap_seats else (own, opponent)


@dataclass(frozen=True)
class ScenarioConfig:
    """Everything that defines an air-combat task. Rates: `sim_hz` FDM steps/s, `agent_hz` decisions/s."""

    name: str
    geometry: Geometry
    opponent: PilotConfig
    ownship_weapons: WeaponsConfig = field(default_factory=WeaponsConfig)
    opponent_weapons: WeaponsConfig = field(default_factory=WeaponsConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)
    sim_hz: int = 60
    agent_hz: int = 10
    max_steps: int = 1800  # 3 min at 10 Hz (paper Sec. IV-B)
    floor_m: float = 2500.0  # LAG's altitude floor (aircombat.md Sec. 10); below it counts as a crash
    max_load_g: float = 10.0  # LAG's overload limit, checked after `overload_grace_s`
    overload_grace_s: float = 10.0
    collision_m: float = 30.0  # closer than this is a mid-air collision: both lost, counted as a crash
    trim: bool = False  # JSBSim's trim at reset (see Aircraft: off keeps seeded resets bitwise repeatable)
    # a learned pilot's .npz (learned_pilot; relative paths from sims/aircombat/) flies the opponent instead of
    # the scripted `opponent`
    opponent_policy: str | None = None
    # if given, every episode's opponent is drawn uniformly from these: scripted pilots' names (opponents.PILOTS)
    # or learned pilots' .npz files (experiments.opponent's fictitious self-play); overrides the two above
    opponent_mix: tuple[str, ...] = ()

    def __post_init__(self):
        if self.sim_hz <= 0 or self.agent_hz <= 0 or self.sim_hz % self.agent_hz:
            raise ValueError(
                f"ScenarioConfig: sim_hz ({self.sim_hz}) must be a positive multiple of agent_hz ({self.agent_hz})"
            )
        if self.max_steps <= 0:
            raise ValueError(f"ScenarioConfig.max_steps must be positive, got {self.max_steps}")
        if not 0 <= self.floor_m < self.geometry.ownship_altitude_m[0]:
            raise ValueError(f"ScenarioConfig.floor_m ({self.floor_m}) must lie below the start altitudes")
        if not isinstance(self.opponent, PilotConfig):
            raise ValueError(f"ScenarioConfig.opponent must be a PilotConfig, got {self.opponent!r}")
        for entry in (*self.opponent_mix, *([self.opponent_policy] if self.opponent_policy is not None else [])):
            if not known_opponent(entry):
                raise ValueError(
                    f"ScenarioConfig: unknown opponent {entry!r}; use one of {sorted(PILOTS)} or a "
                    "learned pilot's .npz file"
                )

    @property
    def substeps(self) -> int:
        return self.sim_hz // self.agent_hz

    @property
    def opponent_name(self) -> str:
        """Who flies the opponent: the mix's entries, the learned policy's file name, or the scripted pilot's."""
        if self.opponent_mix:
            return "mix of " + ", ".join(Path(entry).stem for entry in self.opponent_mix)
        return Path(self.opponent_policy).stem if self.opponent_policy is not None else self.opponent.name


NO_WEAPONS = WeaponsConfig(missiles_enabled=False, gun_enabled=False, countermeasures_enabled=False)

# Easy: pursuit geometry, the ownship 3-5 km behind an unarmed evader, the evader 0.3-0.8 rad off its nose and
# heading 0.4-1.0 rad away, mirrored at random: the ownship must turn onto the evader's tail before it can lock.
# Calibrated against references that learn nothing (issue 30): at the former geometry (`EASY_CLOSE`) the start sat
# inside the lock cone and a uniformly random ownship won 12 of 12.
EASY = ScenarioConfig(
    "easy",
    Geometry(range_m=(3000.0, 5000.0), bearing_rad=(0.3, 0.8), heading_offset_rad=(0.4, 1.0), mirror=True),
    opponent=EVADER,
    opponent_weapons=NO_WEAPONS,
)
# the former Easy: 2-3 km behind with the evader inside the lock cone, won by chance more often than not; kept as a
# cheap probe (the CI's air-combat learning test: a policy learns to win it faster than chance)
EASY_CLOSE = replace(
    EASY,
    name="easy-close",
    geometry=Geometry(range_m=(2000.0, 3000.0), bearing_rad=(-0.2, 0.2), heading_offset_rad=(-0.3, 0.3)),
)
# Medium: neutral start with opposite headings, laterally offset so the jets pass and merge after ~one turn.
MEDIUM = ScenarioConfig(
    "medium",
    Geometry(
        range_m=(9000.0, 12000.0),
        bearing_rad=(0.35, 0.6),
        heading_offset_rad=(math.pi - 0.2, math.pi + 0.2),
        opponent_speed_mps=(230.0, 260.0),
        mirror=True,
    ),
    opponent=REACTIVE,
)
# Hard: neutral start with an immediate merge (head-on) against the scripted armed pursuer. The paper's is a learned
# pursuer "pre-trained and fixed"; ours (experiments.opponent, shipped as LEARNED_PURSUER, "hard-learned") never fired
# a missile on the test episodes and the expert ownship beat it more often than the scripted one (issue 30), so Hard
# flies the stronger of the two until a retrained one beats it.
LEARNED_PURSUER = "learned_pursuer.npz"
HARD = ScenarioConfig(
    "hard",
    Geometry(
        range_m=(8000.0, 11000.0),
        bearing_rad=(-0.08, 0.08),
        heading_offset_rad=(math.pi - 0.1, math.pi + 0.1),
        opponent_speed_mps=(240.0, 270.0),
        mirror=True,
    ),
    opponent=PURSUER,
)
# Hard's geometry against our learned pursuer
HARD_LEARNED = replace(HARD, name="hard-learned", opponent_policy=LEARNED_PURSUER)
# the same scenario as HARD under its former name (runs and sweeps written before issue 30 name it)
HARD_SCRIPTED = replace(HARD, name="hard-scripted")
SCENARIOS = {s.name: s for s in (EASY, MEDIUM, HARD, HARD_SCRIPTED, HARD_LEARNED, EASY_CLOSE)}


def get_scenario(scenario: str | ScenarioConfig) -> ScenarioConfig:
    """A scenario by name (`SCENARIOS`: "easy", "medium", "hard", "hard-scripted", "hard-learned", "easy-close") or a
    config passed through; anything else is an error."""
    if isinstance(scenario, ScenarioConfig):
        return scenario
    if isinstance(scenario, str) and scenario.lower() in SCENARIOS:
        return SCENARIOS[scenario.lower()]
    raise ValueError(f"unknown air-combat scenario {scenario!r}: use one of {sorted(SCENARIOS)} or a ScenarioConfig")


# Bae et al. 2023's curriculum as a schedule: (fraction of training at which the stage starts, scenario).
CURRICULUM = (
    (0.0, replace(EASY, name="curriculum-pursuit", ownship_weapons=NO_WEAPONS)),
    (0.3, replace(MEDIUM, name="curriculum-neutral")),
    (0.7, HARD),
)


def curriculum_stage(progress: float, stages=CURRICULUM) -> ScenarioConfig:
    """The scenario of the last stage whose start fraction is <= `progress` (in [0, 1])."""
    if not 0.0 <= progress <= 1.0:
        raise ValueError(f"curriculum progress must be in [0, 1], got {progress}")
    current = stages[0][1]
    for start, scenario in stages:
        if progress >= start:
            current = scenario
    return current


def curriculum_for(target: str | ScenarioConfig, stages=CURRICULUM) -> tuple[tuple[float, ScenarioConfig], ...]:
    """The curriculum that ends in `target` ("easy" | "medium" | "hard" or one of their configs): `stages`'s
    stages below the target's level, then the target from the start fraction of its level's stage.

    Easy and Medium: pursuit without weapons for the first 30 % of training, then the target; Hard: pursuit,
    neutral with weapons from 30 %, Hard from 70 % (`CURRICULUM`). Every algorithm gets the same schedule (our
    reading of paper Sec. IV-B's "Training Details"; Easy, whose own geometry is the pursuit, starts unarmed).
    """
    target = get_scenario(target)
    levels = {"easy": 0, "medium": 1, "hard": 2}
    base = target.name.split("-")[0]
    if base not in levels:
        raise ValueError(
            f"no curriculum for scenario {target.name!r}: its name must start with one of {sorted(levels)}"
        )
    cut = max(levels[base], 1)
    return (*stages[:cut], (stages[cut][0], target))
