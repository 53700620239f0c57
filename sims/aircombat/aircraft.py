"""One F-16 in JSBSim: built once, reset through `reset_to_initial_conditions`, stepped with FCS commands.

Start-up follows shared notes, aircombat.md Sec. 2.2: every `ic/*` is written before the reset, the
engines are started, and the jet gets a level-flight throttle and pitch trim (or, optionally, JSBSim's trim).
Rebuilding the FDM costs ~4 ms against ~0.05 ms for the reset (Sec. 15.D), so
an `Aircraft` owns its FDM for its whole life.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sims.aircombat import properties as props
from sims.aircombat.geometry import FT, Origin, geodetic_to_neu, neu_to_body, neu_to_geodetic, nose_vector

Vector = tuple[float, float, float]

DEFAULT_ORIGIN = Origin()

# Level-flight start without a trim (aircombat.md Sec. 2.2: trimmed at 20 kft / 800 ft/s the throttle is 0.426
# and the pitch trim -0.053; measured here, 0.85 deg of alpha holds ~1 g at 6 km / 250 m/s). The FBW holds 1 g
# at zero elevator command, so the start settles within a second without JSBSim's trim.
LEVEL_THROTTLE = 0.45
LEVEL_PITCH_TRIM = -0.05
LEVEL_ALPHA_DEG = 0.85


@dataclass(frozen=True)
class InitialState:
    """Where and how an aircraft starts: NEU position (m), true heading (rad), true airspeed (m/s), level."""

    north_m: float
    east_m: float
    altitude_m: float
    heading_rad: float
    speed_mps: float


@dataclass(frozen=True)
class AircraftState:
    """A snapshot of one aircraft in SI units and the local NEU frame.

    Vectors are 3-tuples of floats, not numpy arrays: the env reads two states and does a few dozen small
    vector operations per agent step, where numpy's per-call cost exceeded the arithmetic several times.
    `load_g` is the pilot load factor (nx, ny, nz) in g, body axes; nz is -1 in level flight (JSBSim).
    """

    position_m: Vector  # north, east, up
    velocity_mps: Vector  # north, east, up
    roll_rad: float
    pitch_rad: float
    heading_rad: float
    airspeed_mps: float  # calibrated
    true_airspeed_mps: float
    mach: float
    rates_rps: Vector  # body p, q, r
    alpha_rad: float
    load_g: Vector
    time_s: float

    @property
    def altitude_m(self) -> float:
        return float(self.position_m[2])

    @property
    def nose(self) -> tuple[float, float, float]:
        """Unit body x-axis in NEU: where the nose (and the gun) points."""
        return nose_vector(self.roll_rad, self.pitch_rad, self.heading_rad)

    def to_body(self, vector) -> Vector:
        """A NEU vector in body axes (x nose, y right wing, z down)."""
        return neu_to_body(self.roll_rad, self.pitch_rad, self.heading_rad, vector)

    @property
    def speed_mps(self) -> float:
        """Inertial speed (m/s)."""
        vx, vy, vz = self.velocity_mps
        return math.sqrt(vx * vx + vy * vy + vz * vz)

    def is_finite(self) -> bool:
        # one sum is non-finite iff some term is (or terms overflow to inf, which is a crash just the same)
        total = sum(self.position_m) + sum(self.velocity_mps) + sum(self.rates_rps) + sum(self.load_g)
        return math.isfinite(total + self.roll_rad + self.pitch_rad + self.heading_rad + self.airspeed_mps)


class Aircraft:
    """A JSBSim F-16 flight model with cached property nodes.

    Args:
      sim_hz: the FDM rate (60 Hz as in LAG and the paper).
      origin: the geodetic point of the local frame's origin.
      trim: run JSBSim's trim at every reset (~5 ms per aircraft). Off by default: the FBW holds 1 g at zero
        command, so the level-flight start settles within a second. When on and the trim fails, the
        level-flight throttle is used.
    """

    MODEL = "f16"  # JSBSim's bundled F-16, found by FGFDMExec(None) in the wheel's data

    def __init__(self, sim_hz: int = 60, origin: Origin = DEFAULT_ORIGIN, trim: bool = False):
        import jsbsim  # lazily: the rest of the project never needs the simulator

        self._jsbsim = jsbsim
        self.origin = origin
        self.trim = trim
        self.sim_hz = sim_hz
        north, east, _ = geodetic_to_neu(origin.lat_deg + 1.0, origin.lon_deg + 1.0, 0.0, origin)
        self._m_per_deg_lat, self._m_per_deg_lon = float(north), float(east)  # flat earth: geometry.py
        self.rebuild()

    def rebuild(self) -> None:
        """Build a fresh FDM (~4 ms). JSBSim's initial-condition setters convert through the previous IC's
        angles and speeds, so a reused FDM lands ~1e-13 away from a fresh one; the env rebuilds on a seeded
        reset so that the same seed gives the same trajectory bit for bit, and reuses the FDM otherwise."""
        jsbsim = self._jsbsim
        self.fdm = jsbsim.FGFDMExec(None)
        self.fdm.set_debug_level(0)
        if not self.fdm.load_model(self.MODEL):
            raise RuntimeError(f"JSBSim could not load the '{self.MODEL}' model from its bundled data")
        self.fdm.set_dt(1.0 / self.sim_hz)
        manager = self.fdm.get_property_manager()
        self._state_nodes = [manager.get_node(p.name, False) for p in props.STATE]
        self._control_nodes = [manager.get_node(p.name, False) for p in props.CONTROLS]
        missing = [
            p.name
            for p, n in zip(props.STATE + props.CONTROLS, self._state_nodes + self._control_nodes, strict=True)
            if n is None
        ]
        if missing:
            raise RuntimeError(f"JSBSim model '{self.MODEL}' lacks properties {missing}")
        self.trimmed = False

    def reset(self, initial: InitialState) -> AircraftState:
        """Put the aircraft at `initial` in wings-level flight with running engines; returns its state."""
        lat, lon, _ = neu_to_geodetic(np.array([initial.north_m, initial.east_m, 0.0]), self.origin)
        fdm = self.fdm
        for prop, value in (
            (props.IC_LAT, lat),
            (props.IC_LON, lon),
            (props.IC_TERRAIN, 0.0),
            (props.IC_ALTITUDE, initial.altitude_m / FT),
            (props.IC_HEADING, math.degrees(initial.heading_rad) % 360),
            (props.IC_TRUE_AIRSPEED, initial.speed_mps / FT),
            (props.IC_ALPHA, LEVEL_ALPHA_DEG),
            (props.IC_BETA, 0.0),
            (props.IC_GAMMA, 0.0),
            (props.IC_P, 0.0),
            (props.IC_Q, 0.0),
            (props.IC_R, 0.0),
            (props.IC_ROLL, 0.0),
        ):
            fdm[prop.name] = value
        # zero the previous episode's commands and trim: the trim (if on) starts its search from them
        for node in self._control_nodes:
            node.set_double_value(0.0)
        fdm[props.PITCH_TRIM.name] = 0.0
        fdm.reset_to_initial_conditions(0)
        fdm[props.SET_RUNNING.name] = -1
        self.trimmed = False
        if self.trim:
            try:
                fdm["simulation/do_simple_trim"] = 1
                self.trimmed = True
            except self._jsbsim.TrimFailureError:
                self.trimmed = False
        if not self.trimmed:
            fdm[props.THROTTLE.name] = LEVEL_THROTTLE
            fdm[props.PITCH_TRIM.name] = LEVEL_PITCH_TRIM
        state = self.read()
        if not state.is_finite():
            raise RuntimeError(f"JSBSim produced a non-finite state at reset from {initial}")
        return state

    def step(self, controls: np.ndarray, substeps: int) -> AircraftState:
        """Hold FCS commands (aileron, elevator, rudder, throttle) for `substeps` FDM steps; returns the state."""
        for node, value in zip(self._control_nodes, controls, strict=True):
            node.set_double_value(float(value))
        run = self.fdm.run
        for _ in range(substeps):
            run()
        return self.read()

    def read(self) -> AircraftState:
        """The current state in SI units and the local frame."""
        (lat, lon, h_ft, roll, pitch, heading, vn, ve, vd, vc, vt, mach, p, q, r, alpha, nx, ny, nz, t) = [
            n.get_double_value() for n in self._state_nodes
        ]
        return AircraftState(
            position_m=(
                (lat - self.origin.lat_deg) * self._m_per_deg_lat,
                (lon - self.origin.lon_deg) * self._m_per_deg_lon,
                h_ft * FT,
            ),
            velocity_mps=(vn * FT, ve * FT, -vd * FT),
            roll_rad=roll,
            pitch_rad=pitch,
            heading_rad=heading,
            airspeed_mps=vc * FT,
            true_airspeed_mps=vt * FT,
            mach=mach,
            rates_rps=(p, q, r),
            alpha_rad=alpha,
            load_g=(nx, ny, nz),
            time_s=t,
        )
