"""A typed catalog of the JSBSim properties the air-combat sim reads and writes.

Each entry names a JSBSim property, its unit and the bounds used to normalize it into the observation
(gym-jsbsim / LAG keep such a catalog; ours is an immutable value, not a global mutable one). Property
names are JSBSim 1.3.3's (`f16.xml`, FGPropagate/FGAuxiliary); meanings from shared notes, aircombat.md
Sec. 3 and 5.3.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Property:
    """One JSBSim property: `name` as JSBSim spells it, its `unit`, and `low`/`high` bounds (in that unit).

    The bounds are the range we normalize to [-1, 1] (or [0, 1] for non-negative quantities); values
    outside them are legal flight states and are clipped only in the observation.
    """

    name: str
    unit: str
    low: float
    high: float
    description: str = ""

    def normalize(self, value: float) -> float:
        """Map [low, high] linearly onto [-1, 1]."""
        return 2.0 * (value - self.low) / (self.high - self.low) - 1.0


# --- state read every agent step -------------------------------------------------------------------------
LAT = Property("position/lat-geod-deg", "deg", -90.0, 90.0, "geodetic latitude")
LON = Property("position/long-gc-deg", "deg", -180.0, 180.0, "longitude")
ALTITUDE = Property("position/h-sl-ft", "ft", 0.0, 50_000.0, "altitude above mean sea level")
ROLL = Property("attitude/phi-rad", "rad", -3.1416, 3.1416, "bank angle, right wing down positive")
PITCH = Property("attitude/theta-rad", "rad", -1.5708, 1.5708, "pitch attitude, nose up positive")
HEADING = Property("attitude/psi-rad", "rad", 0.0, 6.2832, "true heading, clockwise from north")
V_NORTH = Property("velocities/v-north-fps", "ft/s", -2000.0, 2000.0, "inertial velocity, north")
V_EAST = Property("velocities/v-east-fps", "ft/s", -2000.0, 2000.0, "inertial velocity, east")
V_DOWN = Property("velocities/v-down-fps", "ft/s", -1000.0, 1000.0, "inertial velocity, down")
AIRSPEED = Property("velocities/vc-fps", "ft/s", 0.0, 2000.0, "calibrated airspeed")
TRUE_AIRSPEED = Property("velocities/vt-fps", "ft/s", 0.0, 2000.0, "true airspeed")
MACH = Property("velocities/mach", "1", 0.0, 2.0, "Mach number")
P = Property("velocities/p-rad_sec", "rad/s", -6.0, 6.0, "body roll rate")
Q = Property("velocities/q-rad_sec", "rad/s", -3.0, 3.0, "body pitch rate")
R = Property("velocities/r-rad_sec", "rad/s", -3.0, 3.0, "body yaw rate")
ALPHA = Property("aero/alpha-rad", "rad", -0.5, 0.8, "angle of attack")
NX = Property("accelerations/n-pilot-x-norm", "g", -10.0, 10.0, "pilot load factor, body x")
NY = Property("accelerations/n-pilot-y-norm", "g", -10.0, 10.0, "pilot load factor, body y")
NZ = Property("accelerations/n-pilot-z-norm", "g", -10.0, 10.0, "pilot load factor, body z (-1 in level flight)")
SIM_TIME = Property("simulation/sim-time-sec", "s", 0.0, 1e6, "simulated time")

STATE = (
    LAT,
    LON,
    ALTITUDE,
    ROLL,
    PITCH,
    HEADING,
    V_NORTH,
    V_EAST,
    V_DOWN,
    AIRSPEED,
    TRUE_AIRSPEED,
    MACH,
    P,
    Q,
    R,
    ALPHA,
    NX,
    NY,
    NZ,
    SIM_TIME,
)

# --- controls written every agent step (fly-by-wire commands, aircombat.md Sec. 3) -------------------------
AILERON = Property("fcs/aileron-cmd-norm", "1", -1.0, 1.0, "roll-rate command, +1 ~ +155-180 deg/s (roll right)")
ELEVATOR = Property("fcs/elevator-cmd-norm", "1", -1.0, 1.0, "g command, negative pulls; the FCS clips to [-1, 0.44]")
RUDDER = Property("fcs/rudder-cmd-norm", "1", -1.0, 1.0, "yaw damper input; almost no effect on this model")
THROTTLE = Property("fcs/throttle-cmd-norm", "1", 0.0, 1.0, "0.5 = military power, 1.0 = full afterburner")
CONTROLS = (AILERON, ELEVATOR, RUDDER, THROTTLE)

# --- written once per reset --------------------------------------------------------------------------------
PITCH_TRIM = Property("fcs/pitch-trim-cmd-norm", "1", -1.0, 1.0, "pitch trim; about -0.05 holds 1 g")
IC_LAT = Property("ic/lat-geod-deg", "deg", -90.0, 90.0)
IC_LON = Property("ic/long-gc-deg", "deg", -180.0, 180.0)
IC_ALTITUDE = Property("ic/h-sl-ft", "ft", 0.0, 50_000.0)
IC_HEADING = Property("ic/psi-true-deg", "deg", 0.0, 360.0)
IC_TRUE_AIRSPEED = Property("ic/vt-fps", "ft/s", 0.0, 2000.0, "true airspeed")
IC_ALPHA = Property("ic/alpha-deg", "deg", -10.0, 30.0, "angle of attack")
IC_GAMMA = Property("ic/gamma-deg", "deg", -90.0, 90.0, "flight-path angle")
IC_BETA = Property("ic/beta-deg", "deg", -30.0, 30.0, "sideslip")
IC_P = Property("ic/p-rad_sec", "rad/s", -6.0, 6.0)
IC_Q = Property("ic/q-rad_sec", "rad/s", -3.0, 3.0)
IC_R = Property("ic/r-rad_sec", "rad/s", -3.0, 3.0)
IC_ROLL = Property("ic/phi-deg", "deg", -180.0, 180.0)
IC_TERRAIN = Property("ic/terrain-elevation-ft", "ft", 0.0, 10_000.0)
SET_RUNNING = Property("propulsion/set-running", "1", -1.0, 10.0, "-1 starts every engine")
