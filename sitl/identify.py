"""System identification on the simulated vehicle: step responses and their time constants.

The controller models the vehicle at its attitude-setpoint interface as a first-order lag,
``d(roll)/dt = (roll_cmd - roll) / tau``. This module measures ``tau`` on the real (nonlinear)
simulated vehicle by a least-squares fit of that model to a roll step, and the same for the
thrust: the lift's response to a thrust step (the rotors spinning up), which the controller's
model takes as instant (docs/decisions.md says why).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize_scalar

from sitl import quat
from sitl.config import VehicleConfig
from sitl.vehicle import Vehicle


@dataclass(frozen=True)
class StepResponse:
    """A step: time (s) after it, the response from its value before (roll in rad, or lift in
    m/s^2), the step's size in the same unit, and figures of merit."""

    t_s: np.ndarray
    response: np.ndarray
    step: float

    @property
    def overshoot(self) -> float:
        """Peak above the step, as a fraction of the step (0 if it never passes the step)."""
        return max(0.0, (float(self.response.max()) - self.step) / self.step)

    def settling_time_s(self, band: float = 0.1) -> float:
        """Time after which the response stays within ``band`` (fraction) of the step."""
        outside = np.nonzero(np.abs(self.response - self.step) > band * self.step)[0]
        return 0.0 if outside.size == 0 else float(self.t_s[min(outside[-1] + 1, self.t_s.size - 1)])

    def first_order_fit(self) -> tuple[float, float]:
        """Least-squares ``tau`` (s) of ``step (1 - exp(-t / tau))``, and the fit's RMS error."""

        def sse(tau: float) -> float:
            model = self.step * (1.0 - np.exp(-self.t_s / tau))
            return float(np.sum((model - self.response) ** 2))

        res = minimize_scalar(sse, bounds=(1e-3, 2.0), method="bounded", options={"xatol": 1e-6})
        return float(res.x), math.sqrt(res.fun / self.t_s.size)


def roll_step(cfg: VehicleConfig, step_deg: float = 10.0, duration_s: float = 1.5) -> StepResponse:
    """Roll step from level hover, with thrust raised by 1/cos(roll) to keep altitude."""
    v = Vehicle(cfg, spawn_ned_m=(0.0, 0.0, -10.0), airborne=True)
    v.set_attitude_target([1.0, 0.0, 0.0, 0.0], cfg.hover_thrust)
    v.step(cfg.simulation.physics_rate_hz // 2)  # settle
    step = math.radians(step_deg)
    v.set_attitude_target(quat.from_euler(step, 0.0, 0.0), cfg.hover_thrust / math.cos(step))
    n = int(round(duration_s * cfg.simulation.physics_rate_hz))
    roll = np.empty(n)
    for i in range(n):
        v.step(1)
        roll[i] = v.euler[0]
    t = np.arange(1, n + 1) * cfg.physics_dt_s
    return StepResponse(t, roll, step)


def thrust_step(cfg: VehicleConfig, step_fraction: float = 0.3, duration_s: float = 0.3) -> StepResponse:
    """Thrust stepped from hover by ``step_fraction`` of it, level: the lift per unit mass (m/s^2
    up, from the vertical velocity: lift = g - dv_d/dt - drag) against its value at hover."""
    v = Vehicle(cfg, spawn_ned_m=(0.0, 0.0, -10.0), airborne=True)
    level = [1.0, 0.0, 0.0, 0.0]
    v.set_attitude_target(level, cfg.hover_thrust)
    v.step(cfg.simulation.physics_rate_hz // 2)  # settle
    v.set_attitude_target(level, cfg.hover_thrust * (1.0 + step_fraction))
    n = int(round(duration_s * cfg.simulation.physics_rate_hz))
    dt, g, k = cfg.physics_dt_s, cfg.simulation.gravity_m_s2, cfg.airframe.linear_drag_kg_s[2] / cfg.airframe.mass_kg
    vel = np.empty(n + 1)
    vel[0] = v.velocity[2]
    for i in range(n):
        v.step(1)
        vel[i + 1] = v.velocity[2]
    # each physics step's mean lift from its velocity change (drag at the step's mean velocity)
    lift = g - np.diff(vel) / dt - k * 0.5 * (vel[1:] + vel[:-1])
    t = (np.arange(n) + 0.5) * dt
    return StepResponse(t, lift - g, g * step_fraction)


def identify_attitude_tau(cfg: VehicleConfig) -> float:
    """The attitude response time constant (s) of the simulated vehicle."""
    return roll_step(cfg).first_order_fit()[0]


def identify_thrust_tau(cfg: VehicleConfig) -> float:
    """The lift's response time constant (s) to a thrust step."""
    return thrust_step(cfg).first_order_fit()[0]
