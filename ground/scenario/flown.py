"""What flies a run, by name: the offboard controllers, the oracle, and the autopilots' own avoidance.

The campaign flies each of these on every encounter; `cmpc scenario run --controller NAME` flies the
paper's controllers and the comparators on a scenario. The oracle and the autopilots fly in lockstep
only: over the processes the oracle has no truth to read, and the autopilots' avoidance is `cmpc sitl
--adsb` with its parameters set over MAVLink (docs/usage.md); the robust CMPC's pieces are a
configuration, which `cmpc fc` flies as well.
"""

from __future__ import annotations

from dataclasses import dataclass

from fc.cmpc.config import PRESETS


@dataclass(frozen=True)
class Flown:
    """A named way to fly: the offboard controller and the hypotheses of its contingency horizons
    (None: the run's ``--contingency``), handed the truth instead of its reports (the oracle), or no
    offboard controller at all but the vehicle's own go-to and traffic avoidance (``autopilot``)."""

    name: str
    controller: str
    contingency: str | None
    about: str
    oracle: bool = False
    autopilot: dict | None = None  # no offboard controller: the vehicle's own go-to and traffic avoidance, these
                                   # parameters set (as over MAVLink)
    config: dict | None = None     # keys of configs/cmpc.toml this one flies with, over the run's own


# The autopilots' threat tests scaled to these encounters (docs/decisions.md): their distances by 1/50
# (traffic they were made for is picked up at 0.5 to 1 km, ours at 5 to 15 m), their times by 1/10
# (their horizons, 30 to 60 s, against CPAs 3 to 8 s ahead); the go-to's cruise and ArduPilot's escape
# at 2 m/s, about what the CMPC flies; each autopilot's avoidance off while the other's flies.
GOTO = {"NAV_TRAFF_AVOID": 0, "AVD_ENABLE": 0, "MPC_XY_CRUISE": 2.0}
PX4 = GOTO | {"NAV_TRAFF_A_HOR": 10.0, "NAV_TRAFF_A_VER": 10.0, "NAV_TRAFF_COLL_T": 6}
ARDUPILOT = GOTO | {"AVD_ENABLE": 1, "AVD_F_RCVRY": 1, "AVD_W_TIME": 3, "AVD_F_TIME": 3, "AVD_W_DIST_XY": 6.0,
                    "AVD_F_DIST_XY": 2, "AVD_W_DIST_Z": 6.0, "AVD_F_DIST_Z": 2, "WPNAV_SPEED": 200.0}

# The robust CMPC's pieces (docs/decisions.md), each on its own switch: a tracker, regions that grow
# with its uncertainty and with our own prediction error; and the model it predicts with: the
# disturbance estimate (offset-free MPC) and the thrust delay (`cmpc identify`'s thrust_tau_s).
TRACKED = {"tracker": "kalman", "tracker_accel_sigma_m_s2": 1.0}
ROBUST = TRACKED | {"uncertainty_sigmas": 1.0}
OWN_ERROR = {"ownship_error_sigmas": 1.0}
OFFSET_FREE = {"disturbance_gain": 0.2}
THRUST_DELAY = {"thrust_delay_s": 0.021}
ROBUST_MODEL = PRESETS["robust"]  # = ROBUST | OWN_ERROR | OFFSET_FREE | THRUST_DELAY (tested)

FLOWN = {f.name: f for f in (
    Flown("none", "none", None, "no avoidance: the ownship flies to its goal"),
    Flown("mpc", "mpc", None, "the paper's MPC, one horizon holding the intruders under the campaign's hypothesis"),
    Flown("cmpc", "cmpc", None, "the paper's CMPC: a nominal horizon, a contingency under the campaign's hypothesis"),
    Flown("cmpc-ballistic", "cmpc", "ballistic", "the CMPC whose contingency is the paper's ballistic adversary"),
    Flown("cmpc-3h", "cmpc", "constant-velocity,ballistic",
          "the CMPC with three horizons: nominal, constant velocity and ballistic contingencies"),
    Flown("oracle", "cmpc", "truth", "the CMPC given the truth: every intruder's true state and true future "
          "(a pursuer's by its guidance law against the ownship's plan), no noise, latency or drops", oracle=True),
    Flown("cmpc-tracked", "cmpc", None, "the CMPC seeing each intruder through a Kalman filter on the reports' own "
          "time stamps", config=TRACKED),
    Flown("cmpc-robust", "cmpc", None, "the tracked CMPC whose regions grow by 1 sigma of where each intruder may "
          "be", config=ROBUST),
    Flown("cmpc-own-error", "cmpc", None, "the CMPC whose regions grow by its own prediction error, a tick's "
          "worth per step", config=OWN_ERROR),
    Flown("cmpc-offset-free", "cmpc", None, "the CMPC planning with an estimate of the acceleration its model "
          "does not explain (the wind's push), from its telemetry", config=OFFSET_FREE),
    Flown("cmpc-thrust-delay", "cmpc", None, "the CMPC whose model has the lift lag behind the thrust command",
          config=THRUST_DELAY),
    Flown("mpc-robust", "mpc", None, "the MPC with the same tracker and growing regions", config=ROBUST),
    Flown("cmpc-3h-robust", "cmpc", "constant-velocity,ballistic", "the three-horizon CMPC, tracked, its regions "
          "growing", config=ROBUST),
    Flown("cmpc-robust-model", "cmpc", None, "the robust CMPC (tracked, regions growing) with its own error in "
          "the regions, the disturbance estimate and the thrust delay", config=ROBUST_MODEL),
    Flown("mpc-robust-model", "mpc", None, "the MPC with every piece of the robust CMPC", config=ROBUST_MODEL),
    Flown("cmpc-3h-robust-model", "cmpc", "constant-velocity,ballistic", "the three-horizon CMPC (constant "
          "velocity and ballistic contingencies) with every robust piece", config=ROBUST_MODEL),
    Flown("cmpc-pursuit-robust-model", "cmpc", "constant-velocity,pursuit", "the three-horizon CMPC whose "
          "second contingency is a pursuer flying at us, with every robust piece", config=ROBUST_MODEL),
    Flown("goto", "none", None, "the vehicle's own go-to (MAV_CMD_DO_REPOSITION) with no avoidance: the "
          "unmitigated flight of the autopilots' rows", autopilot=GOTO),
    Flown("px4-land", "none", None, "the go-to with PX4's traffic avoidance, NAV_TRAFF_AVOID 3: land",
          autopilot=PX4 | {"NAV_TRAFF_AVOID": 3}),
    Flown("px4-rtl", "none", None, "the go-to with PX4's traffic avoidance, NAV_TRAFF_AVOID 2: return",
          autopilot=PX4 | {"NAV_TRAFF_AVOID": 2}),
    Flown("ap-vertical", "none", None, "the go-to with ArduPilot's AP_Avoidance, AVD_F_ACTION 2: climb or "
          "descend, then resume (AVD_F_RCVRY 1)", autopilot=ARDUPILOT | {"AVD_F_ACTION": 2}),
    Flown("ap-perpendicular", "none", None, "the go-to with ArduPilot's AP_Avoidance, AVD_F_ACTION 4: move "
          "perpendicularly in 3-D, then resume (AVD_F_RCVRY 1)", autopilot=ARDUPILOT | {"AVD_F_ACTION": 4}),
)}

COMPARATORS = tuple(name for name, f in FLOWN.items()  # what scenario run flies beside the paper's controllers
                    if f.oracle or f.autopilot is not None or f.config is not None)
# PX4 main does not act on NAV_TRAFF_AVOID 4 (Hold) in a go-to: the vehicle flies it in Hold already, and its
# DaaActionPolicy commands only what is more severe; so no px4-hold here (docs/decisions.md).
