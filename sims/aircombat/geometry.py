"""Frames and engagement geometry of the air-combat sim, in SI units and numpy.

The local frame is flat-earth north/east/up (NEU) metres around a fixed origin. Over the 100 km of an
engagement the flat-earth error is well under a metre of the 300 m missile kill radius, so we skip
pymap3d (LAG converts with `pymap3d.geodetic2ned`; see shared notes, aircombat.md Sec. 5.2).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

EARTH_RADIUS_M = 6_371_000.0  # mean Earth radius; JSBSim's own WGS-84 geodesy handles the flight itself
FT = 0.3048  # metres per foot
G = 9.81  # m/s^2, LAG's missile constant (aircombat.md Sec. 6)


@dataclass(frozen=True)
class Origin:
    """The geodetic point at which the local NEU frame has north = east = 0 (LAG's battle-field centre)."""

    lat_deg: float = 60.0
    lon_deg: float = 120.0


def neu_to_geodetic(position_m: np.ndarray, origin: Origin = Origin()) -> tuple[float, float, float]:
    """(north, east, up) metres -> (latitude deg, longitude deg, altitude m MSL), flat earth."""
    north, east, up = (float(v) for v in position_m)
    lat = origin.lat_deg + np.degrees(north / EARTH_RADIUS_M)
    lon = origin.lon_deg + np.degrees(east / (EARTH_RADIUS_M * np.cos(np.radians(origin.lat_deg))))
    return float(lat), float(lon), up


def geodetic_to_neu(lat_deg: float, lon_deg: float, alt_m: float, origin: Origin = Origin()) -> np.ndarray:
    """Inverse of `neu_to_geodetic`: (3,) north/east/up metres."""
    north = np.radians(lat_deg - origin.lat_deg) * EARTH_RADIUS_M
    east = np.radians(lon_deg - origin.lon_deg) * EARTH_RADIUS_M * np.cos(np.radians(origin.lat_deg))
    return np.array([north, east, alt_m], dtype=np.float64)


def body_to_neu(roll: float, pitch: float, heading: float) -> np.ndarray:
    """(3, 3) rotation taking body (x nose, y right wing, z down) vectors to NEU.

    Built from the aerospace 3-2-1 Euler angles (heading psi, pitch theta, roll phi), which map body axes
    to NED; the last row is negated for up instead of down.
    """
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    ch, sh = np.cos(heading), np.sin(heading)
    body_to_ned = np.array(
        [
            [cp * ch, sr * sp * ch - cr * sh, cr * sp * ch + sr * sh],
            [cp * sh, sr * sp * sh + cr * ch, cr * sp * sh - sr * ch],
            [-sp, sr * cp, cr * cp],
        ]
    )
    return body_to_ned * np.array([[1.0], [1.0], [-1.0]])


def angle_between(a, b) -> float:
    """Angle in radians between two 3-vectors (0 if either is zero). Scalar math: this runs several times per
    agent step, where numpy's per-call overhead on 3-vectors costs more than the arithmetic."""
    ax, ay, az = a
    bx, by, bz = b
    na = math.sqrt(ax * ax + ay * ay + az * az)
    nb = math.sqrt(bx * bx + by * by + bz * bz)
    if na < 1e-9 or nb < 1e-9:
        return 0.0
    c = (ax * bx + ay * by + az * bz) / (na * nb)
    return math.acos(-1.0 if c < -1.0 else 1.0 if c > 1.0 else c)


@dataclass(frozen=True)
class Relative:
    """Geometry of a target seen from an ownship (LAG's `get_AO_TA_R`, aircombat.md Sec. 5.6).

    `ao` (aspect off): angle between own velocity and the line of sight; 0 = flying straight at it.
    `ta` (target aspect): angle between the target's velocity and the line of sight; 0 = we sit on its tail.
    `ata_nose`: angle between own body x-axis (the nose, where the gun points) and the line of sight.
    `closure_mps`: rate at which the range shrinks. `side`: +1 if the target is to the right, -1 left.
    """

    range_m: float
    ao: float
    ta: float
    ata_nose: float
    closure_mps: float
    side: float
    dz_m: float


def relative(own_pos, own_vel, own_nose, tgt_pos, tgt_vel) -> Relative:
    """Relative geometry from own position/velocity/nose unit vector (NEU) to a target's position/velocity."""
    px, py, pz = own_pos
    qx, qy, qz = tgt_pos
    lx, ly, lz = qx - px, qy - py, qz - pz
    rng = math.sqrt(lx * lx + ly * ly + lz * lz)
    ux, uy, uz = own_vel
    vx, vy, vz = tgt_vel
    closure = -(lx * (vx - ux) + ly * (vy - uy) + lz * (vz - uz)) / max(rng, 1e-9)
    los = (lx, ly, lz)
    # target to the right of the ground track: the (north, east) cross product velocity x LOS is positive
    # (east lies 90 deg clockwise of north seen from above)
    cross = ux * ly - uy * lx
    return Relative(
        range_m=rng,
        ao=angle_between(own_vel, los),
        ta=angle_between(tgt_vel, los),
        ata_nose=angle_between(own_nose, los),
        closure_mps=closure,
        side=1.0 if cross >= 0 else -1.0,
        dz_m=lz,
    )


def wrap_angle(angle: float) -> float:
    """Wrap to [-pi, pi)."""
    return (angle + math.pi) % (2 * math.pi) - math.pi


def neu_to_body(roll: float, pitch: float, heading: float, vector) -> tuple[float, float, float]:
    """A NEU vector in body axes (x nose, y right wing, z down): the transpose of `body_to_neu`, in scalars."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    ch, sh = math.cos(heading), math.sin(heading)
    n, e, d = vector[0], vector[1], -vector[2]
    x = cp * ch * n + cp * sh * e - sp * d
    y = (sr * sp * ch - cr * sh) * n + (sr * sp * sh + cr * ch) * e + sr * cp * d
    z = (cr * sp * ch + sr * sh) * n + (cr * sp * sh - sr * ch) * e + cr * cp * d
    return x, y, z


def nose_vector(roll: float, pitch: float, heading: float) -> tuple[float, float, float]:
    """The body x-axis (nose) in NEU: the first column of `body_to_neu`, which does not depend on roll."""
    cp = math.cos(pitch)
    return (cp * math.cos(heading), cp * math.sin(heading), math.sin(pitch))
