"""Missile kinematics and expiry, lock, gun envelope, countermeasures, budgets, masks and SPE bookkeeping."""

import math

import numpy as np
import pytest

pytest.importorskip("jsbsim")

from sims.aircombat.aircraft import AircraftState  # noqa: E402
from sims.aircombat.geometry import relative  # noqa: E402
from sims.aircombat.missile import DEFEATED, FLYING, HIT, MISSED, Missile, MissileConfig  # noqa: E402
from sims.aircombat.weapons import (  # noqa: E402
    DEFENSE,
    GUN,
    MISSILE,
    NOOP,
    Arsenal,
    WeaponsConfig,
    action_mask,
    execute_option,
    gun_in_envelope,
    shots_per_elimination,
    threatening_missile,
    update_lock,
)

pytestmark = pytest.mark.jsbsim

DT = 1 / 60


def fly(missile, target_pos, target_vel, seconds, lock=lambda t: True):
    """Step a missile against a straight-flying target; returns (result, time of the result)."""
    target_pos = np.array(target_pos, float)
    target_vel = np.array(target_vel, float)
    for k in range(int(seconds / DT)):
        target_pos = target_pos + target_vel * DT
        if missile.step(DT, target_pos, target_vel, lock_held=lock(k * DT)) != FLYING:
            break
    return missile.result, missile.time_s


def launch(velocity=(250.0, 0.0, 0.0), config=None):
    return Missile.launch(0, "ownship", [0.0, 0.0, 6000.0], velocity, config or MissileConfig())


@pytest.mark.parametrize("behind_m, hit_s", [(3000, 12.5), (5000, 23.0), (8000, 48.0)])
def test_missile_hits_a_fleeing_target_in_lags_times(behind_m, hit_s):
    # LAG's model against a target flying away at 250 m/s (shared notes, aircombat.md Sec. 6)
    result, t = fly(launch(), [behind_m, 0, 6000], [250, 0, 0], 70)
    assert result == HIT
    assert t == pytest.approx(hit_s, abs=1.0)


def test_missile_fired_out_of_range_expires_at_its_life():
    result, t = fly(launch(), [12_000, 0, 6000], [250, 0, 0], 70)
    assert result == MISSED
    assert t == pytest.approx(60.0, abs=0.05)


def test_missile_peak_speed_matches_the_motor():
    missile = launch()
    peak = 0.0
    for _ in range(int(5 / DT)):
        missile.step(DT, [50_000, 0, 6000], [250, 0, 0])
        peak = max(peak, missile.speed_mps)
    assert 515 < peak < 535  # launch speed + ~273 m/s (aircombat.md Sec. 6)
    assert MissileConfig().thrust_n == pytest.approx(7063, abs=1)


def test_broken_lock_beyond_the_tolerance_loses_the_missile():
    cfg = MissileConfig()
    # lock broken from 2 s on: lost once the break exceeds the tolerance (1 s), long before it could hit
    result, t = fly(launch(config=cfg), [5000, 0, 6000], [250, 0, 0], 70, lock=lambda t: t < 2.0)
    assert result == MISSED
    assert t == pytest.approx(2.0 + cfg.lock_break_tolerance_s, abs=2 * DT)
    # a short break within the tolerance is forgiven
    result, _ = fly(launch(config=cfg), [5000, 0, 6000], [250, 0, 0], 70, lock=lambda t: not 2.0 <= t < 2.5)
    assert result == HIT


def test_missile_below_minimum_speed_is_lost():
    missile = launch(velocity=(160.0, 0.0, 0.0))
    missile.time_s = 4.0  # motor burnt out
    missile.velocity_mps = np.array([149.0, 0.0, 0.0])
    assert missile.step(DT, [20_000, 0, 6000], [0, 0, 0]) == MISSED


def test_missile_is_lost_after_the_range_opens_for_five_seconds():
    missile = launch(velocity=(200.0, 0.0, 0.0))
    missile.time_s = 10.0  # coasting, slower than the target that flees at 450 m/s
    result, t = fly(missile, [3000, 0, 6000], [450, 0, 0], 20)
    assert result == MISSED
    assert t - 10.0 == pytest.approx(5.0, abs=3 * DT)  # the first step has no previous range to compare


def aircraft(position, velocity, roll=0.0, pitch=0.0, heading=0.0):
    return AircraftState(
        position_m=np.array(position, float),
        velocity_mps=np.array(velocity, float),
        roll_rad=roll,
        pitch_rad=pitch,
        heading_rad=heading,
        airspeed_mps=250.0,
        true_airspeed_mps=250.0,
        mach=0.8,
        rates_rps=np.zeros(3),
        alpha_rad=0.0,
        load_g=np.array([0.0, 0.0, -1.0]),
        time_s=0.0,
    )


def geometry(own, target):
    return relative(own.position_m, own.velocity_mps, own.nose, target.position_m, target.velocity_mps)


def test_gun_envelope_is_measured_from_the_nose_not_the_velocity():
    cfg = WeaponsConfig()
    # level flight path, nose 0.2 rad up (a high angle of attack): target straight along the velocity vector
    own = aircraft([0, 0, 6000], [250, 0, 0], pitch=0.2)
    along_velocity = aircraft([600, 0, 6000], [250, 0, 0])
    rel = geometry(own, along_velocity)
    assert rel.ao < 1e-9 and not gun_in_envelope(rel, cfg)
    along_nose = aircraft([600 * math.cos(0.2), 0, 6000 + 600 * math.sin(0.2)], [250, 0, 0])
    rel = geometry(own, along_nose)
    assert rel.ao == pytest.approx(0.2, abs=1e-6) and gun_in_envelope(rel, cfg)


@pytest.mark.parametrize(
    "distance, angle_deg, inside",
    [
        (600, 0.0, True),
        (600, 0.9, True),
        (600, 1.2, False),
        (140, 0.0, False),
        (160, 0.0, True),
        (900, 0.0, True),
        (930, 0.0, False),
    ],
)
def test_gun_envelope_ranges_and_cone(distance, angle_deg, inside):
    own = aircraft([0, 0, 6000], [250, 0, 0])
    a = math.radians(angle_deg)
    target = aircraft([distance * math.cos(a), distance * math.sin(a), 6000], [250, 0, 0])
    assert gun_in_envelope(geometry(own, target), WeaponsConfig()) is inside


def test_lock_needs_one_second_inside_the_cone_and_range():
    arsenal = Arsenal.full(WeaponsConfig())
    own = aircraft([0, 0, 6000], [250, 0, 0])
    ahead = geometry(own, aircraft([10_000, 2000, 6000], [250, 0, 0]))  # 11 deg off, 10.2 km
    for _ in range(9):
        update_lock(arsenal, ahead, 0.1)
    assert not arsenal.locked and not action_mask(arsenal, ahead, None, 1.0)[MISSILE]
    update_lock(arsenal, ahead, 0.1)
    assert arsenal.locked and action_mask(arsenal, ahead, None, 1.0)[MISSILE]
    beyond = geometry(own, aircraft([15_000, 0, 6000], [250, 0, 0]))
    update_lock(arsenal, beyond, 0.1)
    assert not arsenal.locked  # out of range breaks the lock
    off_cone = geometry(own, aircraft([1000, 1100, 6000], [250, 0, 0]))  # 47.7 deg off
    for _ in range(20):
        update_lock(arsenal, off_cone, 0.1)
    assert not arsenal.locked


def test_countermeasure_only_within_600_m_and_budgets_are_not_spent_on_invalid_requests():
    cfg = WeaponsConfig(countermeasure_success=1.0)  # sure: the envelope alone decides (test_aircombat_rules: chance)
    me, enemy = Arsenal.full(cfg), Arsenal.full(cfg)
    own = aircraft([0, 0, 6000], [250, 0, 0])
    rel = geometry(own, aircraft([5000, 0, 6000], [250, 0, 0]))
    far = Missile.launch(0, "opponent", [0, 700, 6000], [0, -500, 0], cfg.missile)
    near = Missile.launch(1, "opponent", [0, 550, 6000], [0, -500, 0], cfg.missile)
    mine = Missile.launch(2, "ownship", [0, 100, 6000], [0, 500, 0], cfg.missile)
    assert threatening_missile([far, mine], "ownship", own.position_m, cfg.countermeasure_radius_m) is None
    mask = action_mask(me, rel, None, 0.0)
    outcome = execute_option(DEFENSE, mask, me, enemy, "ownship", own.position_m, own.velocity_mps, None, 0.0, 3)
    assert outcome.executed == NOOP and me.countermeasures_left == cfg.countermeasures
    threat = threatening_missile([far, near, mine], "ownship", own.position_m, cfg.countermeasure_radius_m)
    assert threat is near
    mask = action_mask(me, rel, threat, 0.0)
    assert mask[DEFENSE]
    outcome = execute_option(DEFENSE, mask, me, enemy, "ownship", own.position_m, own.velocity_mps, threat, 0.0, 3)
    assert outcome.executed == DEFENSE and near.result == DEFEATED and far.result == FLYING
    assert me.countermeasures_left == cfg.countermeasures - 1 and me.countermeasures_effective == 1


def test_missile_budget_and_masked_requests():
    cfg = WeaponsConfig(missiles=2)
    me, enemy = Arsenal.full(cfg), Arsenal.full(cfg)
    me.lock_held_s = 5.0
    own = aircraft([0, 0, 6000], [250, 0, 0])
    rel = geometry(own, aircraft([5000, 0, 6000], [250, 0, 0]))
    fired = []
    for k in range(4):
        mask = action_mask(me, rel, None, float(k))
        outcome = execute_option(MISSILE, mask, me, enemy, "ownship", own.position_m, own.velocity_mps, None, k, k)
        fired.append(outcome.launched is not None)
    assert fired == [True, True, False, False]
    assert me.missiles_left == 0 and me.missiles_fired == 2 and me.missile_requests == 4
    with pytest.raises(ValueError, match="discrete option"):
        execute_option(7, mask, me, enemy, "ownship", own.position_m, own.velocity_mps, None, 0.0, 0)


def test_gun_kills_after_the_configured_number_of_in_envelope_steps():
    cfg = WeaponsConfig(gun_damage_per_step=0.25)
    me, enemy = Arsenal.full(cfg), Arsenal.full(cfg)
    mask = np.array([True, False, True, False])
    outcomes = [
        execute_option(GUN, mask, me, enemy, "ownship", np.zeros(3), np.zeros(3), None, 0.0, 0) for _ in range(4)
    ]
    assert [o.gun_kill for o in outcomes] == [False, False, False, True]
    assert me.gun_kills == 1 and enemy.health == 0.0
    with pytest.raises(ValueError, match="gun_damage_per_step"):
        WeaponsConfig(gun_damage_per_step=0.0)


def test_shots_per_elimination_bookkeeping():
    cfg = WeaponsConfig()
    arsenal = Arsenal.full(cfg)
    assert shots_per_elimination(arsenal, success=False, killed_by="") == 5.0  # defeat: the whole budget
    arsenal.missiles_fired, arsenal.missile_requests = 2, 2
    assert shots_per_elimination(arsenal, success=True, killed_by="missile") == 2.0
    assert shots_per_elimination(arsenal, success=True, killed_by="gun") == 2.0  # missiles fired, then a gun kill
    invalidated = Arsenal.full(cfg)
    invalidated.missile_requests = 3  # every attempt was masked, then a gun kill
    assert shots_per_elimination(invalidated, success=True, killed_by="gun") == 5.0
    assert shots_per_elimination(Arsenal.full(cfg), success=True, killed_by="gun") == 0.0
