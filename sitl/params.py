"""PX4 parameters that the simulated vehicle really uses: names, units, ranges, meaning.

The values live in ``configs/vehicle.toml`` (section ``[px4]``); this table is what the loader
checks them against and what the MAVLink parameter protocol serves. Ranges follow PX4's
parameter metadata where PX4 documents one.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class ParamSpec:
    """One PX4 parameter: unit (PX4's), inclusive range, a one-line description, and its MAVLink
    type: ``float`` (MAV_PARAM_TYPE_REAL32) or ``int`` (MAV_PARAM_TYPE_INT32)."""

    unit: str
    min: float
    max: float
    description: str
    type: str = "float"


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
    "SYS_FAILURE_EN": ParamSpec("", 0, 1, "Failure injection (MAV_CMD_INJECT_FAILURE): 0 denied, 1 enabled", "int"),
}

# COM_OBL_RC_ACT value (PX4's enum) for Land; every other value means Hold (PX4's 5) here.
OBL_ACT_LAND = 4
