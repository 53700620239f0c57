"""Issue 30's rules: missile arming, countermeasures that can fail and cover their envelope, the missile's turn drag,
the scripted pilots' break-off and ripple, and the reference ownships of experiments.references."""

import dataclasses

import numpy as np
import pytest

pytest.importorskip("jsbsim")

from test_aircombat_weapons import DT, aircraft, fly, geometry  # noqa: E402

from sims.aircombat import duels  # noqa: E402
from sims.aircombat.env import AirCombatEnv  # noqa: E402
from sims.aircombat.missile import DEFEATED, FLYING, HIT, Missile, MissileConfig  # noqa: E402
from sims.aircombat.opponents import EXPERT, PURSUER, PilotView, ScriptedPilot  # noqa: E402
from sims.aircombat.weapons import (  # noqa: E402
    DEFENSE,
    MISSILE,
    NOOP,
    Arsenal,
    WeaponsConfig,
    execute_option,
    missiles_in_envelope,
)

pytestmark = [pytest.mark.jsbsim, pytest.mark.timeout(120)]


def test_a_missile_inside_the_kill_radius_before_arming_does_not_detonate():
    # head-on at point-blank range, 250 m: inside the 300 m kill radius from the first step
    unarmed = Missile.launch(0, "ownship", [0, 0, 6000], [250, 0, 0], MissileConfig(), arming_s=0.0)
    assert fly(unarmed, [250, 0, 6000], [-250, 0, 0], 5) == (HIT, pytest.approx(DT))
    armed = Missile.launch(0, "ownship", [0, 0, 6000], [250, 0, 0], MissileConfig(), arming_s=1.0)
    result, _ = fly(armed, [250, 0, 6000], [-250, 0, 0], 0.5)
    assert result == FLYING and not armed.armed  # it passes the target unexploded
    # armed at 1 s, 293 m past the target (inside the kill radius) but opening: no detonation on the way out
    result, _ = fly(armed, [250 - 250 * 0.5, 0, 6000], [-250, 0, 0], 1.0)
    assert result == FLYING and armed.armed and armed.range_to([250 - 250 * 1.5, 0, 6000]) < 600
    # a tail chase inside the kill radius stays closing: it detonates once armed, not before
    chase = Missile.launch(0, "ownship", [0, 0, 6000], [250, 0, 0], MissileConfig(), arming_s=1.0)
    assert fly(chase, [250, 0, 6000], [240, 0, 0], 5) == (HIT, pytest.approx(1.0, abs=1.5 * DT))


def test_the_weapons_config_passes_its_arming_time_to_every_launch():
    cfg = WeaponsConfig(missile_arming_s=0.7)
    me, enemy = Arsenal.full(cfg), Arsenal.full(cfg)
    mask = np.array([True, True, False, False])
    outcome = execute_option(MISSILE, mask, me, enemy, "ownship", np.zeros(3), np.array([250.0, 0, 0]), None, 0.0, 0)
    assert outcome.launched.arming_s == 0.7


def crossing_missile(scale):
    """A missile 4 km behind a target that crosses at 250 m/s: PN makes it turn hard."""
    config = MissileConfig(induced_drag_scale=scale)
    missile = Missile.launch(0, "ownship", [0, 0, 6000], [250, 0, 0], config)
    target = np.array([4000.0, 0, 6000])
    for _ in range(int(8 / DT)):
        target = target + np.array([0, 250.0, 0]) * DT
        missile.step(DT, target, [0, 250, 0])
    return missile


def test_turn_drag_bleeds_a_turning_missile_and_leaves_a_straight_one_alone():
    frontal, turning = crossing_missile(0.0), crossing_missile(1.0)
    assert turning.speed_mps < frontal.speed_mps - 20  # the hard turns cost it energy
    # straight at a target dead ahead: no turn rate, so the same flight bit for bit
    straight = [
        Missile.launch(0, "ownship", [0, 0, 6000], [250, 0, 0], MissileConfig(induced_drag_scale=s)) for s in (0, 1)
    ]
    for missile in straight:
        fly(missile, [20_000, 0, 6000], [250, 0, 0], 5)
    assert straight[0].speed_mps == straight[1].speed_mps and straight[0].time_s == straight[1].time_s


@pytest.mark.parametrize(
    "make, field",
    [
        (lambda: WeaponsConfig(countermeasure_success=1.5), "countermeasure_success"),
        (lambda: WeaponsConfig(missile_arming_s=-1.0), "missile_arming_s"),
        (lambda: MissileConfig(induced_drag_scale=-0.1), "induced_drag_scale"),
        (lambda: ScriptedPilot(dataclasses.replace(EXPERT, ripple=0)), "ripple"),
    ],
)
def test_bad_rule_values_are_refused_with_their_names(make, field):
    with pytest.raises(ValueError, match=field):
        make()


def salvo(config):
    """Two opponent missiles 550 and 450 m from the ownship, one of its own: the envelope and a countermeasure."""
    own = aircraft([0, 0, 6000], [250, 0, 0])
    missiles = [
        Missile.launch(0, "opponent", [0, 550, 6000], [0, -500, 0], config.missile),
        Missile.launch(1, "opponent", [0, 450, 6000], [0, -500, 0], config.missile),
        Missile.launch(2, "ownship", [0, 100, 6000], [0, 500, 0], config.missile),
    ]
    envelope = missiles_in_envelope(missiles, "ownship", own.position_m, config.countermeasure_radius_m)
    return own, missiles, envelope


def defend(config, rng):
    own, missiles, envelope = salvo(config)
    me, enemy = Arsenal.full(config), Arsenal.full(config)
    mask = np.array([True, False, False, True])
    outcome = execute_option(
        DEFENSE, mask, me, enemy, "ownship", own.position_m, own.velocity_mps, envelope[0], 0.0, 3, rng, envelope
    )
    return outcome, missiles, me


def test_a_countermeasure_covers_every_missile_in_its_envelope_or_only_the_nearest():
    _, missiles, envelope = salvo(WeaponsConfig())
    assert envelope == [missiles[1], missiles[0]]  # nearest first, never the ownship's own
    sure = WeaponsConfig(countermeasure_success=1.0)
    outcome, missiles, me = defend(sure, None)  # sure countermeasures draw nothing: no generator needed
    assert [m.result for m in missiles] == [DEFEATED, DEFEATED, FLYING] and me.countermeasures_effective == 1
    outcome, missiles, me = defend(dataclasses.replace(sure, countermeasure_covers_envelope=False), None)
    assert [m.result for m in missiles] == [FLYING, DEFEATED, FLYING] and outcome.defeated == (missiles[1],)
    assert me.countermeasures_used == 1 and me.countermeasures_left == sure.countermeasures - 1


def test_a_countermeasure_fails_at_its_rate_from_the_episodes_generator():
    config = WeaponsConfig(countermeasure_success=0.75, countermeasure_covers_envelope=False)
    rng = np.random.default_rng(7)
    outcomes = [defend(config, rng)[0] for _ in range(2000)]
    rate = np.mean([bool(o.defeated) for o in outcomes])
    assert abs(rate - 0.75) < 0.03  # binomial sd 0.0097
    assert all(bool(o.defeated) != bool(o.failed) for o in outcomes)
    again = np.random.default_rng(7)
    assert [bool(defend(config, again)[0].defeated) for _ in range(50)] == [bool(o.defeated) for o in outcomes[:50]]
    failed = next(o for o in outcomes if o.failed)
    assert failed.executed == DEFENSE  # spent (and paid for) even when it fails
    with pytest.raises(ValueError, match="rng"):
        defend(config, None)


def test_a_failed_countermeasure_is_reported_and_costs_the_ownship(monkeypatch):
    env = AirCombatEnv("medium")
    env.reset(seed=3)
    missile = Missile.launch(
        99, "opponent", env._own.state.position_m + np.array([0, 400.0, 0]), [0, -500, 0], MissileConfig()
    )
    env._missiles.append(missile)
    env._refresh_geometry(update_locks=False)

    class Unlucky:  # every draw above 0.75: the countermeasure fails
        def random(self):
            return 0.99

    monkeypatch.setattr(env, "_np_random", Unlucky())
    _, reward, *_, info = env.step((DEFENSE, duels.NEUTRAL))
    assert "ownship failed to defeat missile 99 with a countermeasure" in info["events"]
    assert info["ownship"]["countermeasures_left"] == 4 and missile.result != DEFEATED
    assert reward < -0.1  # the countermeasure's cost (0.2) is paid; shaping is at most 0.0011


def view(own, target, time_s=0.0, mask=(True, True, False, False)):
    return PilotView(own, target, geometry(own, target), np.array(mask), None, time_s, 2500.0)


def test_an_armed_pilot_breaks_off_when_closing_inside_its_break_off_distance():
    pilot = ScriptedPilot(PURSUER)
    pilot.reset(np.random.default_rng(0))
    own = aircraft([0, 0, 6000], [250, 0, 0])
    # head-on at 550 m/s closure: inside 200 m + 2 s x 550 m/s = 1300 m it turns away, outside it pursues
    near = aircraft([1200, 30, 6100], [-300, 0, 0])
    far = aircraft([1500, 30, 6100], [-300, 0, 0])
    (_, breaking), (_, pursuing) = pilot.act(view(own, near)), pilot.act(view(own, far))
    assert breaking[0] < -0.3 and pursuing[0] > 0.0  # rolls left, away from the target on its right; vs. toward it
    assert breaking[1] > pursuing[1]  # pursuit pulls to the target above, the break-off does not
    opening = aircraft([300, 30, 6100], [400, 0, 0])  # close but opening: no reason to break off
    assert np.array_equal(
        pilot.act(view(own, opening))[1],
        ScriptedPilot(dataclasses.replace(PURSUER, break_off_s=0, break_off_range_m=0)).act(view(own, opening))[1],
    )


def test_a_ripple_fires_its_missiles_on_consecutive_valid_steps_then_waits():
    pilot = ScriptedPilot(dataclasses.replace(EXPERT, ripple=2, launch_interval_s=5.0))
    pilot.reset(np.random.default_rng(0))
    own, target = aircraft([0, 0, 6000], [250, 0, 0]), aircraft([4000, 0, 6000], [250, 0, 0])
    options = [pilot.act(view(own, target, 0.1 * k))[0] for k in range(60)]
    fired = [k for k, option in enumerate(options) if option == MISSILE]
    assert fired == [0, 1, 50, 51]
    assert set(options) == {MISSILE, NOOP}


def test_reference_ownships_random_and_missile_when_valid():
    env = AirCombatEnv("easy-close")
    policy = duels.ownship_policy(env, duels.RANDOM_PILOT, 5)
    _, info = env.reset(seed=5)
    chosen = []
    for _ in range(200):
        option, a_c = policy(None, info)
        assert info["action_mask"][option] and a_c.shape == (4,) and 0 <= a_c.min() and a_c.max() <= 1
        chosen.append(option)
        *_, terminated, truncated, info = env.step((option, a_c))
        if terminated or truncated:
            break
    assert MISSILE in chosen and NOOP in chosen
    # the same seed, the same draws: the reference's episodes repeat
    first, second = (duels.ownship_policy(env, duels.RANDOM_PILOT, 5) for _ in range(2))
    every = {"action_mask": np.ones(4, bool)}
    assert all(
        a[0] == b[0] and np.array_equal(a[1], b[1])
        for a, b in ((first(None, every), second(None, every)) for _ in range(20))
    )
    eager = duels.ownship_policy(env, duels.MISSILE_WHEN_VALID, 0)
    assert eager(None, {"action_mask": np.array([True, True, False, False])})[0] == MISSILE
    assert eager(None, {"action_mask": np.array([True, False, True, True])}) == (NOOP, duels.NEUTRAL)
