"""Our own low-level autopilot on the F-16's fly-by-wire commands (no third-party weights).

Control laws from shared notes, aircombat.md Sec. 17.1, measured there to hold +-30 m under stick noise
for 180 s: heading/altitude/speed hold by bank-to-turn, and lift-vector pursuit of an aim point. Outputs
are FCS commands (aileron, elevator, rudder, throttle): aileron commands roll rate, elevator commands g
(negative pulls; the FCS clips to [-1, 0.44]), throttle 0.5 = military power (Sec. 3).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sims.aircombat.aircraft import AircraftState
from sims.aircombat.geometry import wrap_angle

ELEVATOR_MIN, ELEVATOR_MAX = -1.0, 0.44


@dataclass(frozen=True)
class AutopilotGains:
    """Gains of the hold and pursuit laws (aircombat.md Sec. 17.1)."""

    bank_per_heading: float = 2.0  # bank command per rad of heading error
    max_bank_rad: float = math.radians(80.0)
    roll_p: float = 1.2
    roll_damping: float = 0.25
    climb_per_altitude: float = 0.002  # flight-path command (rad) per metre of altitude error
    max_climb_rad: float = 0.25
    gamma_p: float = 10.0  # g per rad of flight-path error
    g_per_elevator: float = 4.5
    pitch_damping: float = 0.3
    throttle_per_speed: float = 0.02
    pursuit_pull: float = 8.0
    # ground avoidance: level the wings and pull below this altitude or this time to the floor
    floor_margin_m: float = 2000.0
    floor_time_s: float = 8.0


def _clip(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else hi if x > hi else x


def hold(
    state: AircraftState,
    heading_rad: float,
    altitude_m: float,
    speed_mps: float,
    gains: AutopilotGains = AutopilotGains(),
) -> np.ndarray:
    """(4,) FCS commands that turn onto `heading_rad` and hold `altitude_m` and true airspeed `speed_mps`."""
    g = gains
    bank_cmd = _clip(g.bank_per_heading * wrap_angle(heading_rad - state.heading_rad), -g.max_bank_rad, g.max_bank_rad)
    aileron = _clip(g.roll_p * (bank_cmd - state.roll_rad) - g.roll_damping * state.rates_rps[0], -1.0, 1.0)
    speed = max(state.speed_mps, 1.0)
    gamma = math.asin(_clip(state.velocity_mps[2] / speed, -1.0, 1.0))
    gamma_cmd = _clip(g.climb_per_altitude * (altitude_m - state.altitude_m), -g.max_climb_rad, g.max_climb_rad)
    load_cmd = 1.0 / max(math.cos(state.roll_rad), 0.2) + g.gamma_p * (gamma_cmd - gamma)
    elevator = -(load_cmd - 1.0) / g.g_per_elevator - g.pitch_damping * state.rates_rps[1]
    return np.array([aileron, _clip(elevator, ELEVATOR_MIN, ELEVATOR_MAX), 0.0, _throttle(state, speed_mps, g)])


def pursue(
    state: AircraftState, aim_point_m: np.ndarray, speed_mps: float, gains: AutopilotGains = AutopilotGains()
) -> np.ndarray:
    """(4,) FCS commands that put the lift vector on `aim_point_m` and pull the nose onto it (lift-vector pursuit).

    Roll so the aim point lies in the plane of symmetry above the canopy, then pull; the roll correction fades
    within 3 deg of the nose so the jet does not chase tiny errors.
    """
    g = gains
    px, py, pz = state.position_m
    x, y, z = state.to_body((aim_point_m[0] - px, aim_point_m[1] - py, aim_point_m[2] - pz))
    off_nose = math.atan2(math.hypot(y, z), x)
    roll_error = math.atan2(y, -z) * min(off_nose / math.radians(3.0), 1.0)
    aileron = _clip(g.roll_p * roll_error - g.roll_damping * state.rates_rps[0], -1.0, 1.0)
    pull = -g.pursuit_pull * math.atan2(-z, x) if abs(roll_error) < math.radians(70.0) else 0.0
    elevator = _clip(pull - g.pitch_damping * state.rates_rps[1], ELEVATOR_MIN, ELEVATOR_MAX)
    return np.array([aileron, elevator, 0.0, _throttle(state, speed_mps, g)])


def near_floor(state: AircraftState, floor_m: float, gains: AutopilotGains = AutopilotGains()) -> bool:
    """True when the jet is within `floor_margin_m` of the floor or would reach it within `floor_time_s`."""
    height = state.altitude_m - floor_m
    sink = -state.velocity_mps[2]
    return height < gains.floor_margin_m or (sink > 0 and height / sink < gains.floor_time_s)


def recover(state: AircraftState, gains: AutopilotGains = AutopilotGains()) -> np.ndarray:
    """(4,) ground avoidance: roll wings level and pull at full military-plus power."""
    aileron = _clip(-gains.roll_p * state.roll_rad - gains.roll_damping * state.rates_rps[0], -1.0, 1.0)
    upright = abs(state.roll_rad) < math.radians(60.0)
    return np.array([aileron, -0.8 if upright else 0.0, 0.0, 0.8])


def _throttle(state: AircraftState, speed_mps: float, gains: AutopilotGains) -> float:
    return _clip(0.5 + gains.throttle_per_speed * (speed_mps - state.true_airspeed_mps), 0.0, 1.0)


def controls_from_action(a_c: np.ndarray) -> np.ndarray:
    """(4,) a_c in [0, 1] -> (4,) FCS commands (aileron, elevator, rudder in [-1, 1]; throttle in [0, 1])."""
    a0, a1, a2, a3 = (0.0 if v < 0.0 else 1.0 if v > 1.0 else float(v) for v in a_c)
    return np.array([2 * a0 - 1, 2 * a1 - 1, 2 * a2 - 1, a3])


def action_from_controls(controls: np.ndarray) -> np.ndarray:
    """Inverse of `controls_from_action`: (4,) FCS commands -> (4,) float32 a_c in [0, 1]."""
    c = np.asarray(controls, dtype=np.float64)
    return np.clip([(c[0] + 1) / 2, (c[1] + 1) / 2, (c[2] + 1) / 2, c[3]], 0.0, 1.0).astype(np.float32)
