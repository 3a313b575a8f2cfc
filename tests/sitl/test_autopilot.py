"""The commander's PX4 rules, on simulated time: no sockets."""

import math

import pytest

from sitl.autopilot import Autopilot, LandedState, Mode, Result
from sitl.vehicle import SetpointError, Vehicle

LEVEL = [1.0, 0.0, 0.0, 0.0]
TICK_US = 20_000


class Sim:
    """An autopilot with its vehicle, stepped like the process does: 50 Hz commander."""

    def __init__(self, cfg, airborne=True):
        self.v = Vehicle(cfg, spawn_ned_m=(0.0, 0.0, -10.0 if airborne else 0.0), airborne=airborne)
        self.ap = Autopilot(self.v)
        self.t = 0

    def run(self, seconds, setpoint=None):
        for _ in range(int(round(seconds * 1e6 / TICK_US))):
            if setpoint is not None:
                setpoint(self.t)
            self.v.step(8)
            self.t += TICK_US
            self.ap.update(self.t)

    def texts(self):
        return [e.text for e in self.ap.events]


def test_mode_numbers_match_px4():
    assert Mode.OFFBOARD.custom_mode == 6 << 16
    assert Mode.HOLD.custom_mode == (4 << 16) | (3 << 24)
    assert Mode.TAKEOFF.custom_mode == (4 << 16) | (2 << 24)
    assert Mode.LAND.custom_mode == (4 << 16) | (6 << 24)
    assert Mode.POSCTL.custom_mode == 3 << 16
    assert Mode.MISSION.custom_mode == (4 << 16) | (4 << 24)
    assert Mode.from_px4(4, 3) is Mode.HOLD and Mode.from_px4(4, 4) is Mode.MISSION is Mode.from_px4(4, 0)
    assert Mode.from_px4(4, 9) is None and Mode.from_px4(1, 0) is None


def test_offboard_needs_a_recent_setpoint(cfg):
    s = Sim(cfg)
    assert s.ap.set_mode(s.t, 6, 0) is Result.TEMPORARILY_REJECTED
    s.ap.offboard_attitude(s.t, LEVEL, 0.25)
    s.run(0.6)
    assert s.ap.set_mode(s.t, 6, 0) is Result.TEMPORARILY_REJECTED  # 0.6 s old
    s.ap.offboard_attitude(s.t, LEVEL, 0.25)
    assert s.ap.set_mode(s.t, 6, 0) is Result.ACCEPTED and s.ap.mode is Mode.OFFBOARD


def test_offboard_loss_enters_hold_after_com_of_loss_t(cfg):
    s = Sim(cfg)
    s.ap.offboard_attitude(s.t, LEVEL, 0.25)
    s.ap.set_mode(s.t, 6, 0)
    s.run(1.0, setpoint=lambda t: s.ap.offboard_attitude(t, LEVEL, 0.25))
    last = s.t - TICK_US
    while s.ap.mode is Mode.OFFBOARD and s.t < last + 3_000_000:
        s.run(TICK_US * 1e-6)
    assert s.ap.mode is Mode.HOLD and s.ap.failsafe
    assert 1.0 < (s.t - last) * 1e-6 <= 1.0 + 2 * TICK_US * 1e-6
    assert any("offboard control lost" in t for t in s.texts())
    # During the failsafe the vehicle holds where it was, and arming-type commands are refused.
    here = s.v.position
    s.run(2.0)
    assert abs(s.v.position - here).max() < 0.2
    # An operator mode change clears the failsafe.
    assert s.ap.set_mode(s.t, 4, 3) is Result.ACCEPTED and not s.ap.failsafe


def test_offboard_loss_can_land_instead(cfg):
    s = Sim(cfg)
    s.v.set_param("COM_OBL_RC_ACT", 4)
    s.ap.offboard_attitude(s.t, LEVEL, 0.25)
    s.ap.set_mode(s.t, 6, 0)
    s.run(1.5)
    assert s.ap.mode is Mode.LAND and s.ap.failsafe


def test_setpoints_outside_offboard_are_stored_not_flown(cfg):
    s = Sim(cfg)
    s.ap.offboard_attitude(s.t, LEVEL, 0.5)  # would climb hard
    s.run(1.0)
    assert abs(s.v.position[2] + 10.0) < 0.05 and s.ap.mode is Mode.HOLD


def test_bad_offboard_setpoints_are_refused_and_not_counted_fresh(cfg):
    s = Sim(cfg)
    with pytest.raises(SetpointError):
        s.ap.offboard_attitude(s.t, [math.nan, 0, 0, 0], 0.25)
    with pytest.raises(SetpointError):
        s.ap.offboard_position(s.t, None, [0, 0, 0], None)
    assert not s.ap.offboard_fresh(s.t)


def test_arming_rules(cfg):
    s = Sim(cfg)  # airborne, armed
    assert s.ap.disarm(s.t) is Result.TEMPORARILY_REJECTED and s.ap.armed
    g = Sim(cfg, airborne=False)
    assert g.ap.landed_state is LandedState.ON_GROUND and not g.ap.armed
    assert g.ap.takeoff(g.t) is Result.TEMPORARILY_REJECTED
    assert g.ap.arm(g.t) is Result.ACCEPTED and g.ap.armed
    assert g.ap.disarm(g.t) is Result.ACCEPTED and not g.ap.armed
    g.ap.failsafe = True
    assert g.ap.arm(g.t) is Result.TEMPORARILY_REJECTED
    assert g.ap.arm(g.t, force=True) is Result.ACCEPTED


def test_takeoff_climbs_to_mis_takeoff_alt_then_holds(cfg):
    g = Sim(cfg, airborne=False)
    g.ap.arm(g.t)
    assert g.ap.takeoff(g.t) is Result.ACCEPTED and g.ap.mode is Mode.TAKEOFF
    g.run(0.5)
    assert g.ap.landed_state is LandedState.TAKEOFF
    g.run(6.0)
    assert g.ap.mode is Mode.HOLD and g.ap.landed_state is LandedState.IN_AIR
    assert g.v.position[2] == pytest.approx(-cfg.px4["MIS_TAKEOFF_ALT"], abs=0.15)


def test_land_detects_touchdown_and_disarms(cfg):
    s = Sim(cfg)
    assert s.ap.land(s.t) is Result.ACCEPTED
    s.run(2.0)
    assert s.ap.landed_state is LandedState.LANDING
    assert s.v.velocity[2] == pytest.approx(cfg.px4["MPC_LAND_SPEED"], abs=0.05)
    s.run(16.0)
    assert s.v.landed and not s.ap.armed
    assert "Landing detected" in s.texts() and any("auto disarm after landing" in t for t in s.texts())


def test_armed_without_takeoff_disarms_after_com_disarm_prflt(cfg):
    g = Sim(cfg, airborne=False)
    g.ap.arm(g.t)
    g.run(cfg.px4["COM_DISARM_PRFLT"] - 0.5)
    assert g.ap.armed
    g.run(1.0)
    assert not g.ap.armed


def test_unsupported_modes_are_refused(cfg):
    s = Sim(cfg)
    assert s.ap.set_mode(s.t, 4, 7) is Result.UNSUPPORTED  # AUTO.FOLLOW_TARGET
    assert s.ap.set_mode(s.t, 1, 0) is Result.UNSUPPORTED  # MANUAL
    assert s.ap.mode is Mode.HOLD
