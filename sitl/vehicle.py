"""One simulated quadrotor: physics, PX4-like inner loops, a simulated clock; no sockets, no clocks.

The vehicle flies from one of two kinds of setpoint, as PX4's controllers do:

* attitude (or body rates) plus normalized thrust -- what an offboard attitude setpoint carries;
* position and/or velocity -- the hold controller that Hold, takeoff and land modes use.

Setpoints are validated here: NaN/inf, non-unit quaternions or thrust outside [0, 1] raise
:class:`SetpointError` and leave the active command unchanged. Time advances only through
:meth:`Vehicle.step`; the caller decides how simulated time relates to wall time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sitl import dynamics, quat
from sitl.attitude_control import CTRL_SIZE, gain_vector
from sitl.config import VehicleConfig
from sitl.dynamics import POS, QUAT, RATE, ROTOR, VEL
from sitl.inner_loop import run
from sitl.params import PARAMS
from sitl.position_control import PositionControl
from sitl.wind import Wind

POSITION_CONTROL_DIVIDER = 4  # hold controller at physics_rate / 4 (100 Hz at 400 Hz physics)
WIND_DIVIDER = 8              # the wind changes at physics_rate / 8 (50 Hz): turbulence is far slower
QUAT_NORM_TOLERANCE = 1e-2


class SetpointError(ValueError):
    """A setpoint was rejected; the vehicle keeps its previous command."""


@dataclass(frozen=True)
class VehicleState:
    """What the vehicle's sensors report (with noise, if configured). SI units, NED/FRD."""

    t_us: int
    pos_ned_m: np.ndarray
    vel_ned_m_s: np.ndarray
    q_wxyz: np.ndarray
    rate_body_rad_s: np.ndarray
    landed: bool
    armed: bool

    @property
    def euler_rad(self) -> np.ndarray:
        """(roll, pitch, yaw) in radians."""
        return quat.to_euler(self.q_wxyz)


class SimClock:
    """Simulated time as an integer number of physics steps, so it never drifts."""

    def __init__(self, rate_hz: int):
        self.rate_hz = rate_hz
        self.steps = 0

    @property
    def t_us(self) -> int:
        return self.steps * 1_000_000 // self.rate_hz

    @property
    def t_s(self) -> float:
        return self.steps / self.rate_hz


class Vehicle:
    """A simulated quadrotor.

    Args:
        cfg: the vehicle configuration.
        spawn_ned_m: starting position (m, NED about the field origin).
        yaw_rad: starting heading.
        airborne: start armed and hovering in position hold at the spawn point (which must then be
            above the ground); otherwise start disarmed, resting on the ground below the spawn point.
    """

    def __init__(self, cfg: VehicleConfig, spawn_ned_m=(0.0, 0.0, 0.0), yaw_rad: float = 0.0,
                 airborne: bool = False):
        spawn = np.asarray(spawn_ned_m, dtype=float)
        _check_finite("spawn_ned_m", spawn, 3)
        ground = cfg.simulation.ground_down_m
        if airborne and spawn[2] >= ground:
            raise ValueError(f"an airborne spawn must be above the ground (down < {ground} m), "
                             f"got {spawn[2]}")
        self.cfg = cfg
        self.clock = SimClock(cfg.simulation.physics_rate_hz)
        self._p = dynamics.param_vector(cfg)
        self._params = dict(cfg.px4)
        self._gains = gain_vector(self._params)
        self._pos_ctl = PositionControl(self._params, cfg.simulation.gravity_m_s2)
        self._ctrl = np.zeros(CTRL_SIZE)
        self._rng = np.random.default_rng(cfg.noise.seed)
        hover_w = math.sqrt(cfg.hover_thrust) * cfg.rotor_speed_max_rad_s
        if not airborne:
            spawn[2] = ground
        self._x = dynamics.initial_state(spawn, yaw_rad, hover_w if airborne else 0.0)
        self._wind = Wind(cfg.wind, ground - spawn[2], cfg.physics_dt_s * WIND_DIVIDER) if cfg.wind.on else None
        self.landed = not airborne
        self.armed = airborne
        # Active command. "position" runs the hold controller, "attitude"/"rates" the inner loop only.
        self._mode = "position"
        self._q_sp = self._x[QUAT:QUAT + 4].copy()
        self._rate_sp = np.zeros(3)
        self._thrust = cfg.hover_thrust if airborne else 0.0
        self._pos_sp = spawn.copy()
        self._vel_sp = np.zeros(3)
        self._yaw_sp = yaw_rad

    # --- commands -------------------------------------------------------------------------

    def arm(self) -> None:
        self.armed = True

    def disarm(self) -> None:
        self.armed = False

    def set_motors_off(self, motors: set[int]) -> None:
        """Fail the given motors (1..4, PX4 order): they make no thrust until taken out of the set."""
        self._p[dynamics.P_MOTOR_OK:dynamics.P_MOTOR_OK + 4] = [0.0 if i in motors else 1.0 for i in range(1, 5)]

    def set_attitude_target(self, q_wxyz, thrust: float) -> None:
        """Fly attitude ``q_wxyz`` (unit quaternion, body FRD -> NED) at normalized ``thrust``."""
        q, thrust = check_attitude_setpoint(q_wxyz, thrust)
        self._mode, self._q_sp, self._thrust = "attitude", q, thrust

    def set_rate_target(self, rate_body_rad_s, thrust: float) -> None:
        """Fly body rates (rad/s, FRD) at normalized ``thrust``."""
        rates, thrust = check_rate_setpoint(rate_body_rad_s, thrust)
        self._mode, self._rate_sp, self._thrust = "rates", rates, thrust

    def set_position_target(self, pos_ned_m=None, vel_ned_m_s=None, yaw_rad: float | None = None) -> None:
        """Hold a position and/or follow a velocity (NED). ``None`` for position means "here",
        ``None`` for yaw means the current heading.

        An element of ``pos_ned_m`` may be NaN: that axis is then velocity-controlled only.
        """
        pos, vel, yaw = check_position_setpoint(pos_ned_m, vel_ned_m_s, yaw_rad)
        pos = self.position if pos is None else pos
        yaw = self.euler[2] if yaw is None else yaw
        if self._mode != "position":
            self._pos_ctl.reset()
        self._mode, self._pos_sp, self._vel_sp, self._yaw_sp = "position", pos, vel, yaw

    # --- parameters -----------------------------------------------------------------------

    @property
    def params(self) -> dict[str, float]:
        """The live PX4 parameters (a copy)."""
        return dict(self._params)

    def set_param(self, name: str, value: float) -> None:
        """Change one PX4 parameter; raises ``KeyError`` or ``ValueError`` on a bad name or value."""
        spec = PARAMS[name]
        value = float(value)
        if not (math.isfinite(value) and spec.min <= value <= spec.max):
            raise ValueError(f"{name} must be within [{spec.min}, {spec.max}] {spec.unit}, got {value}")
        if spec.type == "int" and not value.is_integer():
            raise ValueError(f"{name} is an integer parameter, got {value}")
        self._params[name] = value
        self._gains = gain_vector(self._params)

    # --- simulation -----------------------------------------------------------------------

    def warm_up(self) -> None:
        """Load (or compile) the physics kernels now, so that the first real step is not slow."""
        run(self._x.copy(), self._ctrl.copy(), self._q_sp, self._rate_sp, True, self._thrust, self._p,
            self._gains, self.cfg.physics_dt_s, 0, self.armed, self.landed)

    def step(self, n: int = 1) -> None:
        """Advance the simulation by ``n`` physics steps (1 / physics_rate_hz each)."""
        dt = self.cfg.physics_dt_s
        position = self._mode == "position"
        done = 0
        while done < n:
            # The hold controller and the wind change on their own fixed periods, aligned to the
            # clock, so the flight is the same however the steps are asked for.
            steps, chunk = self.clock.steps, n - done
            if position:
                chunk = min(chunk, POSITION_CONTROL_DIVIDER - steps % POSITION_CONTROL_DIVIDER)
                if steps % POSITION_CONTROL_DIVIDER == 0:
                    self._q_sp, self._thrust = self._pos_ctl.update(
                        self._x[POS:POS + 3], self._x[VEL:VEL + 3], self._pos_sp, self._vel_sp,
                        self._yaw_sp, dt * POSITION_CONTROL_DIVIDER)
            if self._wind is not None:
                chunk = min(chunk, WIND_DIVIDER - steps % WIND_DIVIDER)
                if steps % WIND_DIVIDER == 0:
                    self._p[dynamics.P_WIND_N:dynamics.P_WIND_D + 1] = self._wind.step()
            self._advance(chunk, dt, self._q_sp, position or self._mode == "attitude", self._thrust)
            done += chunk

    def _advance(self, n: int, dt: float, q_sp, use_attitude: bool, thrust: float) -> None:
        self._x, self.landed = run(self._x, self._ctrl, q_sp, self._rate_sp, use_attitude, thrust,
                                   self._p, self._gains, dt, n, self.armed, self.landed)
        self.clock.steps += n

    # --- truth and measurement ------------------------------------------------------------

    @property
    def position(self) -> np.ndarray:
        return self._x[POS:POS + 3].copy()

    @property
    def velocity(self) -> np.ndarray:
        return self._x[VEL:VEL + 3].copy()

    @property
    def wind(self) -> np.ndarray:
        """The air's velocity (NED) at the vehicle now."""
        return self._p[dynamics.P_WIND_N:dynamics.P_WIND_D + 1].copy()

    @property
    def attitude(self) -> np.ndarray:
        return self._x[QUAT:QUAT + 4].copy()

    @property
    def euler(self) -> np.ndarray:
        return quat.to_euler(self._x[QUAT:QUAT + 4])

    @property
    def rotor_speeds(self) -> np.ndarray:
        return self._x[ROTOR:ROTOR + 4].copy()

    @property
    def command(self) -> tuple[str, np.ndarray, float]:
        """The active setpoint kind, attitude setpoint quaternion and normalized thrust."""
        return self._mode, self._q_sp.copy(), self._thrust

    def measure(self) -> VehicleState:
        """The sensed state: truth plus configured Gaussian noise (seeded by ``[noise] seed``)."""
        n = self.cfg.noise
        x = self._x
        q = x[QUAT:QUAT + 4].copy()
        if n.attitude_rad > 0.0:
            dq = quat.from_euler(*self._rng.normal(0.0, n.attitude_rad, 3))
            q = quat.mul(q, dq)
        return VehicleState(
            t_us=self.clock.t_us,
            pos_ned_m=x[POS:POS + 3] + self._noise(n.position_m),
            vel_ned_m_s=x[VEL:VEL + 3] + self._noise(n.velocity_m_s),
            q_wxyz=q,
            rate_body_rad_s=x[RATE:RATE + 3] + self._noise(n.body_rate_rad_s),
            landed=self.landed,
            armed=self.armed,
        )

    def _noise(self, sigma: float) -> np.ndarray:
        return self._rng.normal(0.0, sigma, 3) if sigma > 0.0 else np.zeros(3)


def check_attitude_setpoint(q_wxyz, thrust) -> tuple[np.ndarray, float]:
    """Validated (normalized quaternion, thrust); raises :class:`SetpointError`."""
    q = np.asarray(q_wxyz, dtype=float)
    _check_finite("attitude quaternion", q, 4)
    norm = float(np.linalg.norm(q))
    if abs(norm - 1.0) > QUAT_NORM_TOLERANCE:
        raise SetpointError(f"attitude quaternion must be unit length, got norm {norm:.6g}")
    return q / norm, _check_thrust(thrust)


def check_rate_setpoint(rate_body_rad_s, thrust) -> tuple[np.ndarray, float]:
    """Validated (body rates, thrust); raises :class:`SetpointError`."""
    rates = np.array(rate_body_rad_s, dtype=float)
    _check_finite("body rates", rates, 3)
    return rates, _check_thrust(thrust)


def check_position_setpoint(pos_ned_m, vel_ned_m_s, yaw_rad):
    """Validated (position or None, velocity, yaw or None); NaN is allowed in the position only."""
    pos = None if pos_ned_m is None else np.array(pos_ned_m, dtype=float)
    if pos is not None and (pos.shape != (3,) or np.isinf(pos).any()):
        raise SetpointError(f"position setpoint must be 3 numbers (NaN allowed), got {pos_ned_m!r}")
    vel = np.zeros(3) if vel_ned_m_s is None else np.array(vel_ned_m_s, dtype=float)
    _check_finite("velocity setpoint", vel, 3)
    if yaw_rad is not None and not math.isfinite(yaw_rad):
        raise SetpointError(f"yaw setpoint must be finite, got {yaw_rad!r}")
    return pos, vel, None if yaw_rad is None else float(yaw_rad)


def _check_finite(what: str, arr: np.ndarray, n: int) -> None:
    if arr.shape != (n,):
        raise SetpointError(f"{what} must have {n} elements, got shape {arr.shape}")
    if not np.isfinite(arr).all():
        raise SetpointError(f"{what} must be finite, got {arr.tolist()}")


def _check_thrust(thrust) -> float:
    try:
        thrust = float(thrust)
    except (TypeError, ValueError):
        raise SetpointError(f"thrust must be a number, got {thrust!r}") from None
    if not (math.isfinite(thrust) and 0.0 <= thrust <= 1.0):
        raise SetpointError(f"thrust must be within [0, 1], got {thrust}")
    return thrust
