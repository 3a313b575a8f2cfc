"""PX4 parameters that the simulated vehicle really uses: names, units, ranges, meaning.

The values live in ``configs/vehicle.toml`` (section ``[px4]``); this table is what the loader
checks them against and what the MAVLink parameter protocol serves. Ranges follow PX4's
parameter metadata where PX4 documents one.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class ParamSpec:
    """One parameter: unit (its autopilot's), inclusive range, a one-line description, its MAVLink
    type: ``float`` (MAV_PARAM_TYPE_REAL32) or ``int`` (MAV_PARAM_TYPE_INT32), and the default a
    vehicle file may leave it at (None: the file must give it)."""

    unit: str
    min: float
    max: float
    description: str
    type: str = "float"
    default: float | None = None


def _rate_loop(axis: str, prefix: str, lim: str) -> dict[str, ParamSpec]:
    return {
        f"MC_{prefix}RATE_P": ParamSpec("", 0.0, 0.6, f"{axis} rate P gain"),
        f"MC_{prefix}RATE_I": ParamSpec("", 0.0, 10.0, f"{axis} rate I gain"),
        f"MC_{prefix}RATE_D": ParamSpec("", 0.0, 0.1, f"{axis} rate D gain"),
        f"MC_{prefix}RATE_K": ParamSpec("", 0.01, 5.0, f"{axis} rate controller overall gain"),
        f"MC_{lim}_INT_LIM": ParamSpec("", 0.0, 1.0, f"{axis} rate integrator limit"),
    }


PARAMS: dict[str, ParamSpec] = {
    "MC_ROLL_P": ParamSpec("1/s", 0.0, 12.0, "Roll angle P gain"),
    "MC_PITCH_P": ParamSpec("1/s", 0.0, 12.0, "Pitch angle P gain"),
    "MC_YAW_P": ParamSpec("1/s", 0.0, 5.0, "Yaw angle P gain"),
    "MC_YAW_WEIGHT": ParamSpec("", 0.0, 1.0, "Yaw weight against roll and pitch"),
    "MC_ROLLRATE_MAX": ParamSpec("deg/s", 0.0, 1800.0, "Max roll rate"),
    "MC_PITCHRATE_MAX": ParamSpec("deg/s", 0.0, 1800.0, "Max pitch rate"),
    "MC_YAWRATE_MAX": ParamSpec("deg/s", 0.0, 1800.0, "Max yaw rate"),
    **_rate_loop("Roll", "ROLL", "RR"),
    **_rate_loop("Pitch", "PITCH", "PR"),
    **_rate_loop("Yaw", "YAW", "YR"),
    "MPC_XY_P": ParamSpec("1/s", 0.0, 2.0, "Horizontal position P gain"),
    "MPC_Z_P": ParamSpec("1/s", 0.0, 2.0, "Vertical position P gain"),
    "MPC_XY_VEL_P_ACC": ParamSpec("1/s", 1.2, 5.0, "Horizontal velocity P gain"),
    "MPC_XY_VEL_I_ACC": ParamSpec("1/s^2", 0.0, 60.0, "Horizontal velocity I gain"),
    "MPC_XY_VEL_D_ACC": ParamSpec("", 0.0, 2.0, "Horizontal velocity D gain"),
    "MPC_Z_VEL_P_ACC": ParamSpec("1/s", 2.0, 15.0, "Vertical velocity P gain"),
    "MPC_Z_VEL_I_ACC": ParamSpec("1/s^2", 0.2, 3.0, "Vertical velocity I gain"),
    "MPC_Z_VEL_D_ACC": ParamSpec("", 0.0, 2.0, "Vertical velocity D gain"),
    "MPC_XY_VEL_MAX": ParamSpec("m/s", 0.0, 20.0, "Max horizontal velocity"),
    "MPC_Z_VEL_MAX_UP": ParamSpec("m/s", 0.5, 8.0, "Max ascent velocity"),
    "MPC_Z_VEL_MAX_DN": ParamSpec("m/s", 0.5, 4.0, "Max descent velocity"),
    "MPC_TILTMAX_AIR": ParamSpec("deg", 20.0, 89.0, "Max tilt in air"),
    "MPC_THR_HOVER": ParamSpec("norm", 0.1, 0.8, "Hover thrust"),
    "MPC_THR_MIN": ParamSpec("norm", 0.05, 1.0, "Min collective thrust in position modes"),
    "MPC_THR_MAX": ParamSpec("norm", 0.0, 1.0, "Max collective thrust in position modes"),
    "MPC_TKO_SPEED": ParamSpec("m/s", 1.0, 5.0, "Takeoff climb rate"),
    "MPC_LAND_SPEED": ParamSpec("m/s", 0.6, 4.0, "Landing descent rate"),
    "MIS_TAKEOFF_ALT": ParamSpec("m", 0.0, 100.0, "Takeoff altitude above home"),
    "COM_OF_LOSS_T": ParamSpec("s", 0.0, 60.0, "Offboard setpoint loss timeout"),
    "COM_OBL_RC_ACT": ParamSpec("", 0, 7, "Offboard loss failsafe mode (4 Land, 5 Hold; others: Hold)", "int"),
    "COM_DISARM_LAND": ParamSpec("s", -1.0, 20.0, "Auto-disarm delay after landing (-1: never)"),
    "COM_DISARM_PRFLT": ParamSpec("s", -1.0, 20.0, "Auto-disarm if not taking off after arming (-1: never)"),
    "SYS_FAILURE_EN": ParamSpec("", 0, 1, "Failure injection (MAV_CMD_INJECT_FAILURE): 0 denied, 1 enabled", "int",
                                0),
    # Go-to (MAV_CMD_DO_REPOSITION in Hold) and Return: PX4's auto trajectory limits, its defaults
    "MPC_XY_CRUISE": ParamSpec("m/s", 0.5, 20.0, "Horizontal cruise speed of auto modes (go-to, Return); PX4's "
                               "minimum is 3 m/s", default=5.0),
    "MPC_ACC_HOR": ParamSpec("m/s^2", 2.0, 15.0, "Horizontal acceleration of auto modes", default=3.0),
    "MPC_JERK_AUTO": ParamSpec("m/s^3", 1.0, 80.0, "Jerk limit of auto modes (shapes braking)", default=4.0),
    "MPC_Z_V_AUTO_UP": ParamSpec("m/s", 0.5, 8.0, "Ascent speed of auto modes", default=3.0),
    "MPC_Z_V_AUTO_DN": ParamSpec("m/s", 0.5, 4.0, "Descent speed of auto modes", default=1.5),
    "MPC_ACC_UP_MAX": ParamSpec("m/s^2", 2.0, 15.0, "Upward acceleration of auto modes", default=4.0),
    "MPC_ACC_DOWN_MAX": ParamSpec("m/s^2", 2.0, 15.0, "Downward acceleration of auto modes", default=3.0),
    "RTL_RETURN_ALT": ParamSpec("m", 0.0, 1000.0, "Return altitude above home", default=60.0),
    "RTL_DESCEND_ALT": ParamSpec("m", 2.0, 500.0, "Return: altitude above home to descend to before landing",
                                 default=30.0),
    # Mission: when a waypoint counts as reached (a multicopter's item param2, when set, replaces NAV_ACC_RAD)
    "NAV_ACC_RAD": ParamSpec("m", 0.05, 200.0, "Mission: default acceptance radius of a waypoint", default=10.0),
    "NAV_MC_ALT_RAD": ParamSpec("m", 0.05, 200.0, "Mission: acceptance radius in altitude (multicopter)",
                                default=0.8),
    # PX4's traffic avoidance (navigator, DetectAndAvoid): PX4 bounds A_HOR below at 500 m and A_VER at
    # 10 m; the simulator also takes small-UAS distances (docs/decisions.md)
    "NAV_TRAFF_AVOID": ParamSpec("", 0, 4, "Traffic avoidance: 0 off, 1 warn, 2 Return, 3 Land, 4 Hold", "int", 1),
    "NAV_TRAFF_A_HOR": ParamSpec("m", 0.1, 1e5, "Traffic avoidance: crosstrack distance to the traffic's track",
                                 default=500.0),
    "NAV_TRAFF_A_VER": ParamSpec("m", 0.1, 1e4, "Traffic avoidance: vertical separation", default=500.0),
    "NAV_TRAFF_COLL_T": ParamSpec("s", 1, 900_000_000, "Traffic avoidance: estimated time until collision",
                                  "int", 60),
    # ArduPilot's AP_Avoidance (ADS-B avoidance of a copter), under ArduPilot's names, units and
    # defaults, for comparison on the same vehicle: it acts when AVD_ENABLE is 1
    "AVD_ENABLE": ParamSpec("", 0, 1, "ArduPilot avoidance: enable", "int", 0),
    "AVD_F_ACTION": ParamSpec("", 0, 6, "ArduPilot avoidance, fail action: 0 none, 1 report, 2 climb or descend, "
                              "3 move horizontally, 4 move perpendicularly (3D), 5 RTL, 6 hover", "int", 1),
    "AVD_F_RCVRY": ParamSpec("", 0, 3, "ArduPilot avoidance, recovery: 0 stay, 1 resume previous mode, 2 RTL, "
                             "3 resume if in auto", "int", 2),
    "AVD_OBS_MAX": ParamSpec("", 1, 127, "ArduPilot avoidance: obstacles kept", "int", 20),
    "AVD_W_TIME": ParamSpec("s", 0, 127, "ArduPilot avoidance: warning time horizon", "int", 30),
    "AVD_F_TIME": ParamSpec("s", 0, 127, "ArduPilot avoidance: fail time horizon", "int", 30),
    "AVD_W_DIST_XY": ParamSpec("m", 0.0, 1e5, "ArduPilot avoidance: warning horizontal miss distance", default=300.0),
    "AVD_F_DIST_XY": ParamSpec("m", 0, 32767, "ArduPilot avoidance: fail horizontal miss distance", "int", 100),
    "AVD_W_DIST_Z": ParamSpec("m", 0.0, 1e5, "ArduPilot avoidance: warning vertical miss distance", default=300.0),
    "AVD_F_DIST_Z": ParamSpec("m", 0, 32767, "ArduPilot avoidance: fail vertical miss distance", "int", 100),
    "WPNAV_SPEED": ParamSpec("cm/s", 10.0, 2000.0, "ArduPilot: horizontal speed (the avoidance's escape)",
                             default=1000.0),
    "WPNAV_SPEED_UP": ParamSpec("cm/s", 10.0, 1000.0, "ArduPilot: climb speed", default=250.0),
    "WPNAV_SPEED_DN": ParamSpec("cm/s", 10.0, 500.0, "ArduPilot: descent speed", default=150.0),
    "RTL_ALT": ParamSpec("cm", 30.0, 300000.0, "ArduPilot: RTL altitude; the avoidance never descends below it",
                         default=1500.0),
    "GUID_TIMEOUT": ParamSpec("s", 0.1, 5.0, "ArduPilot: guided velocity target timeout", default=3.0),
}

# COM_OBL_RC_ACT value (PX4's enum) for Land; every other value means Hold (PX4's 5) here.
OBL_ACT_LAND = 4
