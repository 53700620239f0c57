"""A 3-DoF point-mass air-to-air missile with proportional navigation.

Constants and equations are LAG's `MissileSimulator` ("AIM-9L-like"; shared notes, aircombat.md Sec. 6):
7063 N of thrust for 3 s (g * Isp * mdot, Isp 120 s, mdot 6 kg/s), 84 kg at launch, c_D 0.4, 30 g limit,
300 m kill radius, 60 s life, lost below 150 m/s or once the range has opened for 5 s. Guidance is PN on
the line-of-sight rates with a gain decaying from 3 to 0 over the life. Stepped at the FDM rate.

TART's extra rule (paper Sec. IV-B): a missile stays effective only while its launcher keeps the lock it
fired with; `lock_break_tolerance_s` says how long a broken lock is forgiven (our choice: 1 s, the same
time the lock needs to form).

Two rules of ours that LAG's model has or implies (issue 30's calibration: without them a missile launched
inside ~330 m hit in its first step, before any defence, and no manoeuvre could bleed a missile):
- **arming** (`arming_s`, set from `WeaponsConfig.missile_arming_s` at launch): a missile cannot detonate before it
  has flown `arming_s`, and once armed it detonates inside the kill radius only while the range is not opening: a
  missile that reached its target before arming (passed it) does not detonate on the way out. It flies on, and is
  lost by the opening rule unless it turns back. Real short-range missiles have a minimum range for the same
  reason (fuze arming). A defender thus has `arming_s` (10 agent steps) to defend even against a point-blank
  shot, which before hit in its first step.
- **turn drag** (LAG's `MissileSimulator.S`): the drag area grows with the missile's turn rates, S = pi (d/2)^2 +
  |(sin theta_dot, sin phi_dot)| d L with the rates in rad/s of the previous step, so a target that makes the
  missile turn hard bleeds its energy (at 30 g and 500 m/s, phi_dot 0.59 rad/s: 17x the frontal area).
  `induced_drag_scale` scales the second term (0: frontal area only, the model before issue 30).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sims.aircombat.geometry import G

FLYING, HIT, MISSED, DEFEATED = "flying", "hit", "miss", "defeated"


@dataclass(frozen=True)
class MissileConfig:
    """LAG's missile constants (aircombat.md Sec. 6) plus TART's lock rule."""

    burn_s: float = 3.0
    isp_s: float = 120.0
    mass_kg: float = 84.0
    mass_flow_kgps: float = 6.0
    length_m: float = 2.87
    diameter_m: float = 0.127
    drag_coefficient: float = 0.4  # LAG's code (its doc says 0.1)
    max_g: float = 30.0
    kill_radius_m: float = 300.0
    life_s: float = 60.0
    min_speed_mps: float = 150.0
    opening_limit_s: float = 5.0  # a miss once the range has grown on every step of this long
    navigation_gain: float = 3.0  # K(t) = gain * (life - t) / life
    lock_break_tolerance_s: float = 1.0  # our choice: a broken lock is forgiven this long
    induced_drag_scale: float = 1.0  # LAG's turn-rate drag area (module docstring); 0 = frontal area only

    def __post_init__(self):
        if self.induced_drag_scale < 0:
            raise ValueError(f"MissileConfig.induced_drag_scale must be >= 0, got {self.induced_drag_scale}")

    @property
    def thrust_n(self) -> float:
        return G * self.isp_s * self.mass_flow_kgps  # 7063 N


class Missile:
    """One missile in flight (mutable host state, stepped in place at the FDM rate).

    Position and velocity are NEU metres (numpy views via `position_m` / `velocity_mps`; kept as floats
    inside, since numpy's per-call cost on 3-vectors dominated the env's step with a few missiles in flight).
    `launcher` is "ownship" or "opponent". The attitude is LAG's (theta = flight-path angle, phi = track
    angle measured clockwise from north).
    """

    def __init__(
        self,
        id: int,
        launcher: str,
        position_m,
        velocity_mps,
        config: MissileConfig | None = None,
        arming_s: float = 0.0,
    ):
        self.id, self.launcher = id, launcher
        self.config = config or MissileConfig()
        self.arming_s = float(arming_s)
        self.rates = (0.0, 0.0)  # (theta_dot, phi_dot) of the last step, rad/s: the turn drag's input
        self._pos = [float(v) for v in position_m]
        self._vel = [float(v) for v in velocity_mps]
        self.time_s = 0.0
        self.result = FLYING
        self.lock_lost_s = 0.0
        self.opening_s = 0.0
        self.last_range_m = math.inf

    @classmethod
    def launch(
        cls, id: int, launcher: str, position_m, velocity_mps, config: MissileConfig, arming_s: float = 0.0
    ) -> Missile:
        """A missile leaving the launcher with its position and velocity (LAG: no launch kick), armed after
        `arming_s` of flight."""
        return cls(id, launcher, position_m, velocity_mps, config, arming_s)

    @property
    def armed(self) -> bool:
        return self.time_s >= self.arming_s - 1e-9

    @property
    def position_m(self) -> np.ndarray:
        return np.array(self._pos)

    @position_m.setter
    def position_m(self, value) -> None:
        self._pos = [float(v) for v in value]

    @property
    def velocity_mps(self) -> np.ndarray:
        return np.array(self._vel)

    @velocity_mps.setter
    def velocity_mps(self, value) -> None:
        self._vel = [float(v) for v in value]

    @property
    def active(self) -> bool:
        return self.result == FLYING

    @property
    def speed_mps(self) -> float:
        vx, vy, vz = self._vel
        return math.sqrt(vx * vx + vy * vy + vz * vz)

    def range_to(self, position_m) -> float:
        x, y, z = position_m
        px, py, pz = self._pos
        return math.sqrt((x - px) ** 2 + (y - py) ** 2 + (z - pz) ** 2)

    def step(self, dt: float, target_position_m, target_velocity_mps, lock_held: bool = True) -> str:
        """Advance one FDM step of `dt` s towards the target; returns the (possibly new) result.

        `lock_held` says whether the launcher still holds its lock this step (TART's rule).
        """
        if self.result != FLYING:
            return self.result
        cfg = self.config
        self.lock_lost_s = 0.0 if lock_held else self.lock_lost_s + dt
        if self.lock_lost_s > cfg.lock_break_tolerance_s:
            self.result = MISSED
            return self.result
        self._integrate(dt, target_position_m, target_velocity_mps)
        self.time_s += dt
        distance = self.range_to(target_position_m)
        if distance < cfg.kill_radius_m and self.armed and distance <= self.last_range_m:
            self.result = HIT
            return self.result
        self.opening_s = self.opening_s + dt if distance > self.last_range_m else 0.0
        self.last_range_m = distance
        if self.time_s > cfg.life_s or self.speed_mps < cfg.min_speed_mps or self.opening_s >= cfg.opening_limit_s:
            self.result = MISSED
        return self.result

    def _integrate(self, dt: float, target_pos, target_vel) -> None:
        cfg = self.config
        px, py, pz = self._pos
        vn, ve, vu = self._vel
        speed = max(math.sqrt(vn * vn + ve * ve + vu * vu), 1e-6)
        theta = math.asin(max(-1.0, min(1.0, vu / speed)))  # flight-path angle
        phi = math.atan2(ve, vn)  # track angle
        # PN on LOS rates (LAG's beta_dot / eps_dot) with x north, y east, z up
        dx, dy, dz = target_pos[0] - px, target_pos[1] - py, target_pos[2] - pz
        dvx, dvy, dvz = target_vel[0] - vn, target_vel[1] - ve, target_vel[2] - vu
        rxy2 = max(dx * dx + dy * dy, 1e-6)
        rxy = math.sqrt(rxy2)
        r2 = rxy2 + dz * dz
        beta_dot = (dvy * dx - dvx * dy) / rxy2
        eps_dot = (dvz * rxy2 - dz * (dx * dvx + dy * dvy)) / (r2 * rxy)
        gain = cfg.navigation_gain * max(cfg.life_s - self.time_s, 0.0) / cfg.life_s
        cos_theta = math.cos(theta)
        ny = max(-cfg.max_g, min(cfg.max_g, gain * speed / G * cos_theta * beta_dot))
        nz = max(-cfg.max_g, min(cfg.max_g, gain * speed / G * eps_dot + cos_theta))
        thrust = cfg.thrust_n if self.time_s < cfg.burn_s else 0.0
        mass = cfg.mass_kg - cfg.mass_flow_kgps * min(self.time_s, cfg.burn_s)
        rho = 1.225 * math.exp(-max(pz, 0.0) / 9300.0)  # LAG's exponential atmosphere
        area = math.pi * (cfg.diameter_m / 2) ** 2
        if cfg.induced_drag_scale:
            theta_rate, phi_rate = self.rates
            turning = math.hypot(math.sin(theta_rate), math.sin(phi_rate))
            area += cfg.induced_drag_scale * turning * cfg.diameter_m * cfg.length_m
        drag = 0.5 * cfg.drag_coefficient * area * rho * speed * speed
        nx = (thrust - drag) / (mass * G)
        speed_dot = G * (nx - math.sin(theta))
        phi_dot = G * ny / (speed * max(cos_theta, 1e-3))
        theta_dot = G * (nz - cos_theta) / speed
        self.rates = (theta_dot, phi_dot)
        speed = max(speed + speed_dot * dt, 0.0)
        phi += phi_dot * dt
        theta = max(-math.pi / 2, min(math.pi / 2, theta + theta_dot * dt))
        ct = math.cos(theta)
        vn, ve, vu = speed * ct * math.cos(phi), speed * ct * math.sin(phi), speed * math.sin(theta)
        self._vel = [vn, ve, vu]
        self._pos = [px + vn * dt, py + ve * dt, pz + vu * dt]
