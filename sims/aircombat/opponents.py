"""Scripted opponents: one pilot whose behaviour is data (`PilotConfig`), three presets for the scenarios.

Everything flies on our own autopilot (`autopilot.py`); weapons obey the same rules and budgets as the
ownship's, because the env masks the pilot's option exactly like the agent's.
- EVADER (Easy): no weapons. Weaves away from an attacker in its rear hemisphere, pursues otherwise.
- REACTIVE (Medium): lead pursuit; fires from a valid lock inside 9 km at most every 20 s, guns in the
  envelope, defends against a missile inside 600 m and beams missiles inside 6 km.
- PURSUER (Hard): aggressive lead pursuit at full afterburner, fires from any valid lock (14 km) every 4 s,
  guns, defends with countermeasures and never beams (beaming breaks its own lock). A substitute for the paper's
  learned pursuer (He et al. 2023), whose weights are not public. Hard flies it: our own learned pursuer
  ("hard-learned", `learned_pilot.LearnedPilot`, trained by experiments.opponent) measured weaker (issue 30).
- EXPERT: the strongest ownship we compose from these pieces, a reference that learns nothing
  (experiments.references): lead pursuit that keeps the lock, a missile from a lock inside 14 km every 5 s, the
  gun, countermeasures, ground and collision avoidance (the ripple of two and beaming measured weaker: below).

Every armed pilot breaks off when closing inside `break_off_range_m + closure * break_off_s` (issue 30: collisions
ended 5-8 of 12 scripted Medium episodes, which no rule of the paper rewards).

`make_pilot` builds the pilot a scenario names: a scripted one, a learned one, or a uniform mix of both kinds
drawn per episode (`PilotMix`, experiments.opponent's fictitious self-play).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from sims.aircombat import autopilot as ap
from sims.aircombat.aircraft import AircraftState
from sims.aircombat.geometry import Relative, wrap_angle
from sims.aircombat.learned_pilot import LearnedPilot
from sims.aircombat.missile import Missile
from sims.aircombat.weapons import DEFENSE, GUN, MISSILE, NOOP


@dataclass(frozen=True)
class PilotConfig:
    """A scripted pilot's behaviour. Distances in metres, times in seconds, angles in radians."""

    name: str
    cruise_speed_mps: float = 240.0
    pursuit_speed_mps: float = 260.0  # plus closure on range (see `ScriptedPilot.act`)
    lead_time_s: float = 0.0  # aim at target position + lead * target velocity (0 = pure pursuit)
    lead_time_max_s: float = 0.0  # lead grows with range up to this (s); 0 keeps `lead_time_s`
    evade_when_pursued: bool = False
    evade_range_m: float = 6000.0
    weave_angle_rad: float = math.radians(40.0)
    weave_period_s: float = 12.0
    fire_missiles: bool = False
    max_launch_range_m: float = 14_000.0
    launch_interval_s: float = 20.0
    fire_gun: bool = False
    use_countermeasures: bool = False
    beam_range_m: float = 0.0  # turn the missile onto the beam when it is inside this range (0 = never)
    ripple: int = 1  # missiles per salvo: after the first, one more at every valid step until `ripple` are out
    # closing inside break_off_range_m + closure * break_off_s: turn and climb or dive away (0, 0 = never)
    break_off_range_m: float = 0.0
    break_off_s: float = 0.0


EVADER = PilotConfig("evader", cruise_speed_mps=230.0, evade_when_pursued=True)
REACTIVE = PilotConfig(
    "reactive",
    lead_time_s=1.0,
    fire_missiles=True,
    max_launch_range_m=9000.0,
    launch_interval_s=20.0,
    fire_gun=True,
    use_countermeasures=True,
    beam_range_m=6000.0,
    break_off_range_m=200.0,
    break_off_s=2.0,
)
PURSUER = PilotConfig(
    "pursuer",
    cruise_speed_mps=280.0,
    pursuit_speed_mps=300.0,
    lead_time_s=0.5,
    lead_time_max_s=2.5,
    fire_missiles=True,
    max_launch_range_m=14_000.0,
    launch_interval_s=4.0,
    fire_gun=True,
    use_countermeasures=True,
    break_off_range_m=200.0,
    break_off_s=2.0,
)
# the pursuer's pilot with a shorter lead and one missile every 5 s. Measured on the validation episodes (issue 30):
# beaming a missile breaks the ownship's own lock (its missiles then miss) and a two-missile ripple is wasted on
# countermeasures that cover the envelope, so the expert does neither
EXPERT = replace(PURSUER, name="expert", lead_time_max_s=2.0, launch_interval_s=5.0)
PILOTS = {p.name: p for p in (EVADER, REACTIVE, PURSUER, EXPERT)}


@dataclass(frozen=True)
class PilotView:
    """What a pilot sees at an agent step: itself, its target, their geometry, its valid options, and the
    nearest missile in flight towards it (any range)."""

    own: AircraftState
    target: AircraftState
    rel: Relative  # seen from `own`
    mask: np.ndarray  # (4,) bool
    incoming: Missile | None
    time_s: float
    floor_m: float
    observation: np.ndarray | None = None  # the observation from `own`'s seat, filled for pilots that observe


class ScriptedPilot:
    """Turns a `PilotView` into (option, FCS commands). Holds only the weave phase, reset per episode."""

    observes = False  # reads the view's geometry, never its observation vector

    def __init__(self, config: PilotConfig):
        if config.ripple < 1:
            raise ValueError(f"PilotConfig.ripple must be >= 1, got {config.ripple}")
        self.config = config
        self.weave_sign = 1.0
        self.last_launch_s = -math.inf
        self.salvo_left = 0

    def reset(self, rng: np.random.Generator) -> None:
        self.weave_sign = 1.0 if rng.random() < 0.5 else -1.0
        self.last_launch_s = -math.inf
        self.salvo_left = 0

    def act(self, view: PilotView) -> tuple[int, np.ndarray]:
        """One agent step: the option requested and (4,) FCS commands."""
        return self._option(view), self._controls(view)

    def _option(self, view: PilotView) -> int:
        cfg, mask = self.config, view.mask
        if cfg.use_countermeasures and mask[DEFENSE]:
            return DEFENSE
        if cfg.fire_gun and mask[GUN]:
            return GUN
        if not (cfg.fire_missiles and mask[MISSILE] and view.rel.range_m <= cfg.max_launch_range_m):
            return NOOP
        if self.salvo_left > 0:  # the rest of a ripple: one more at every valid step
            self.salvo_left -= 1
            return MISSILE
        if view.time_s - self.last_launch_s >= cfg.launch_interval_s:
            self.last_launch_s, self.salvo_left = view.time_s, cfg.ripple - 1
            return MISSILE
        return NOOP

    def _controls(self, view: PilotView) -> np.ndarray:
        cfg, own, target = self.config, view.own, view.target
        if ap.near_floor(own, view.floor_m):
            return ap.recover(own)
        rel = view.rel
        if rel.closure_mps > 0 and rel.range_m < cfg.break_off_range_m + rel.closure_mps * cfg.break_off_s:
            # break off: turn the target onto the beam on the far side and leave its altitude
            bearing = math.atan2(target.position_m[1] - own.position_m[1], target.position_m[0] - own.position_m[0])
            climb = -600.0 if rel.dz_m > 0 else 600.0
            return ap.hold(own, bearing - rel.side * math.pi / 2, own.altitude_m + climb, cfg.pursuit_speed_mps)
        incoming = view.incoming
        if cfg.beam_range_m > 0 and incoming is not None and incoming.range_to(own.position_m) < cfg.beam_range_m:
            # beam: fly perpendicular to the missile's line of sight, which maximizes its LOS rate
            mx, my, _ = incoming.position_m.tolist()
            bearing = math.atan2(my - own.position_m[1], mx - own.position_m[0])
            side = 1.0 if wrap_angle(own.heading_rad - bearing) >= 0 else -1.0
            return ap.hold(own, bearing + side * math.pi / 2, own.altitude_m - 300.0, cfg.pursuit_speed_mps)
        if cfg.evade_when_pursued and view.rel.ao > math.pi / 2 and view.rel.range_m < cfg.evade_range_m:
            # the attacker sits in the rear hemisphere: weave away from it
            away = self._away(own, target)
            if int(view.time_s / cfg.weave_period_s) % 2:
                away += self.weave_sign * cfg.weave_angle_rad
            else:
                away -= self.weave_sign * cfg.weave_angle_rad
            return ap.hold(own, away, target.altitude_m, cfg.cruise_speed_mps)
        lead = cfg.lead_time_s
        if cfg.lead_time_max_s > 0:
            lead = min(cfg.lead_time_s + view.rel.range_m / 2000.0, cfg.lead_time_max_s)
        aim = tuple(p + lead * v for p, v in zip(target.position_m, target.velocity_mps, strict=True))
        speed = min(max(cfg.pursuit_speed_mps + 0.05 * (view.rel.range_m - 600.0), 150.0), 400.0)
        return ap.pursue(own, aim, speed)

    @staticmethod
    def _away(own: AircraftState, target: AircraftState) -> float:
        return math.atan2(own.position_m[1] - target.position_m[1], own.position_m[0] - target.position_m[0])


class PilotMix:
    """Several pilots, one drawn uniformly per episode at `reset` (LAG's self-play opponent sampling)."""

    def __init__(self, pilots: list):
        if not pilots:
            raise ValueError("PilotMix needs at least one pilot")
        self.pilots, self.current = list(pilots), pilots[0]
        self.observes = any(getattr(pilot, "observes", False) for pilot in self.pilots)

    def reset(self, rng: np.random.Generator) -> None:
        self.current = self.pilots[int(rng.integers(len(self.pilots)))]
        self.current.reset(rng)

    def act(self, view: PilotView) -> tuple[int, np.ndarray]:
        return self.current.act(view)


def known_opponent(entry: str) -> bool:
    """Whether `entry` names an opponent `pilot_for` can build: a scripted pilot's name or a learned pilot's .npz."""
    return entry in PILOTS or str(entry).endswith(".npz")


def pilot_for(entry: str | PilotConfig):
    """The pilot of one entry: a `PilotConfig` or a scripted pilot's name (`PILOTS`), or a learned pilot's .npz."""
    if isinstance(entry, PilotConfig):
        return ScriptedPilot(entry)
    if not known_opponent(entry):
        raise ValueError(f"unknown opponent {entry!r}: use one of {sorted(PILOTS)} or a learned pilot's .npz file")
    return ScriptedPilot(PILOTS[entry]) if entry in PILOTS else LearnedPilot(entry)


def make_pilot(opponent: PilotConfig, policy: str | None = None, mix: tuple[str, ...] = ()):
    """The opponent of a scenario (`ScenarioConfig.opponent`, `.opponent_policy`, `.opponent_mix`): the mix if
    one is given, else the learned policy if one is given, else the scripted `opponent`."""
    if mix:
        return PilotMix([pilot_for(entry) for entry in mix])
    return pilot_for(policy if policy is not None else opponent)
