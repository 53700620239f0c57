"""The ownship's observation: a catalog of named features (unit, bounds) from which the space is built.

Features follow Bae et al. 2023's state (attitude, altitude, speeds, accelerations, range and aspect),
extended with the weapon state TART needs (lock, gun envelope, the nearest incoming missile, budgets).
Each raw feature is normalized with its catalog bounds to [-1, 1] and clipped to [-CLIP, CLIP].
"""

from __future__ import annotations

import math

import numpy as np

from sims.aircombat.aircraft import AircraftState
from sims.aircombat.geometry import Relative
from sims.aircombat.missile import Missile
from sims.aircombat.properties import Property
from sims.aircombat.weapons import Arsenal, gun_in_envelope

CLIP = 10.0
SPEED_OF_SOUND = 340.0  # m/s, LAG's normalizer

OBSERVATION = (
    Property("own/altitude", "m", 0.0, 10_000.0),
    Property("own/sin-roll", "1", -1.0, 1.0),
    Property("own/cos-roll", "1", -1.0, 1.0),
    Property("own/sin-pitch", "1", -1.0, 1.0),
    Property("own/cos-pitch", "1", -1.0, 1.0),
    Property("own/u", "m/s", -SPEED_OF_SOUND, SPEED_OF_SOUND, "body-axis velocity"),
    Property("own/v", "m/s", -SPEED_OF_SOUND, SPEED_OF_SOUND),
    Property("own/w", "m/s", -SPEED_OF_SOUND, SPEED_OF_SOUND),
    Property("own/true-airspeed", "m/s", 0.0, 2 * SPEED_OF_SOUND),
    Property("own/climb-rate", "m/s", -SPEED_OF_SOUND, SPEED_OF_SOUND),
    Property("own/load-x", "g", -10.0, 10.0),
    Property("own/load-y", "g", -10.0, 10.0),
    Property("own/load-z", "g", -10.0, 10.0),
    Property("own/p", "rad/s", -math.pi, math.pi),
    Property("own/q", "rad/s", -math.pi, math.pi),
    Property("own/r", "rad/s", -math.pi, math.pi),
    Property("target/range", "m", 0.0, 20_000.0),
    Property("target/aspect-off", "rad", 0.0, math.pi, "own velocity vs line of sight (AO)"),
    Property("target/target-aspect", "rad", 0.0, math.pi, "target velocity vs line of sight (TA)"),
    Property("target/angle-off-nose", "rad", 0.0, math.pi, "own body x-axis vs line of sight"),
    Property("target/los-body-x", "1", -1.0, 1.0, "line of sight unit vector in body axes"),
    Property("target/los-body-y", "1", -1.0, 1.0),
    Property("target/los-body-z", "1", -1.0, 1.0),
    Property("target/closure", "m/s", -2 * SPEED_OF_SOUND, 2 * SPEED_OF_SOUND),
    Property("target/relative-altitude", "m", -3000.0, 3000.0),
    Property("target/speed-difference", "m/s", -SPEED_OF_SOUND, SPEED_OF_SOUND),
    Property("target/health", "1", 0.0, 1.0, "opponent's remaining gun health"),
    Property("lock/progress", "1", 0.0, 1.0, "time the lock geometry has held / time a lock needs"),
    Property("lock/valid", "1", 0.0, 1.0),
    Property("gun/in-envelope", "1", 0.0, 1.0),
    Property("threat/present", "1", 0.0, 1.0, "a missile is in flight towards the ownship"),
    Property("threat/range", "m", 0.0, 20_000.0, "nearest incoming missile (20 km if none)"),
    Property("threat/los-body-x", "1", -1.0, 1.0, "bearing of the nearest incoming missile in body axes"),
    Property("threat/los-body-y", "1", -1.0, 1.0),
    Property("threat/los-body-z", "1", -1.0, 1.0),
    Property("own/missiles-left", "1", 0.0, 5.0),
    Property("own/countermeasures-left", "1", 0.0, 5.0),
    Property("own/missiles-in-flight", "1", 0.0, 5.0),
    Property("own/health", "1", 0.0, 1.0),
    Property("episode/time-fraction", "1", 0.0, 1.0),
)
OBS_DIM = len(OBSERVATION)
_LOW = np.array([p.low for p in OBSERVATION])
_HALF_WIDTH = np.array([(p.high - p.low) / 2 for p in OBSERVATION])
_CENTER = _LOW + _HALF_WIDTH


def observe(
    own: AircraftState,
    target: AircraftState,
    rel: Relative,
    arsenal: Arsenal,
    target_arsenal: Arsenal,
    threat: Missile | None,
    own_in_flight: int,
    time_fraction: float,
) -> np.ndarray:
    """(OBS_DIM,) float32 normalized observation; non-finite inputs become 0 so a crash step stays usable."""
    u, v, w = own.to_body(own.velocity_mps)
    (px, py, pz), (qx, qy, qz) = own.position_m, target.position_m
    inverse = 1.0 / max(rel.range_m, 1e-6)
    los = own.to_body(((qx - px) * inverse, (qy - py) * inverse, (qz - pz) * inverse))
    if threat is None:
        threat_range, threat_los = 20_000.0, (0.0, 0.0, 0.0)
    else:
        mx, my, mz = threat.position_m.tolist()
        threat_range = math.sqrt((mx - px) ** 2 + (my - py) ** 2 + (mz - pz) ** 2)
        inverse = 1.0 / max(threat_range, 1e-6)
        threat_los = own.to_body(((mx - px) * inverse, (my - py) * inverse, (mz - pz) * inverse))
    cfg = arsenal.config
    raw = np.array(
        [
            own.altitude_m,
            math.sin(own.roll_rad),
            math.cos(own.roll_rad),
            math.sin(own.pitch_rad),
            math.cos(own.pitch_rad),
            u,
            v,
            w,
            own.true_airspeed_mps,
            own.velocity_mps[2],
            *own.load_g,
            *own.rates_rps,
            rel.range_m,
            rel.ao,
            rel.ta,
            rel.ata_nose,
            *los,
            rel.closure_mps,
            rel.dz_m,
            target.true_airspeed_mps - own.true_airspeed_mps,
            target_arsenal.health,
            min(arsenal.lock_held_s / cfg.lock_time_s, 1.0),
            float(arsenal.locked),
            float(gun_in_envelope(rel, cfg)),
            float(threat is not None),
            threat_range,
            *threat_los,
            arsenal.missiles_left,
            arsenal.countermeasures_left,
            own_in_flight,
            arsenal.health,
            time_fraction,
        ]
    )
    obs = (raw - _CENTER) / _HALF_WIDTH
    if not math.isfinite(obs.sum()):  # nan_to_num costs more than the rest of this function: only on a crash
        obs = np.nan_to_num(obs, nan=0.0, posinf=CLIP, neginf=-CLIP)
    return np.clip(obs, -CLIP, CLIP, out=obs).astype(np.float32)
