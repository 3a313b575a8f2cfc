"""System identification on the simulated vehicle: the attitude step response and its time constant.

The controller models the vehicle at its attitude-setpoint interface as a first-order lag,
``d(roll)/dt = (roll_cmd - roll) / tau``. This module measures ``tau`` on the real (nonlinear)
simulated vehicle by a least-squares fit of that model to a roll step.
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
    """A roll step: time (s) after the step, roll (rad), and figures of merit."""

    t_s: np.ndarray
    roll_rad: np.ndarray
    step_rad: float

    @property
    def overshoot(self) -> float:
        """Peak above the step, as a fraction of the step (0 if it never passes the step)."""
        return max(0.0, (float(self.roll_rad.max()) - self.step_rad) / self.step_rad)

    def settling_time_s(self, band: float = 0.1) -> float:
        """Time after which roll stays within ``band`` (fraction) of the step."""
        outside = np.nonzero(np.abs(self.roll_rad - self.step_rad) > band * self.step_rad)[0]
        return 0.0 if outside.size == 0 else float(self.t_s[min(outside[-1] + 1, self.t_s.size - 1)])

    def first_order_fit(self) -> tuple[float, float]:
        """Least-squares ``tau`` (s) of ``step (1 - exp(-t / tau))``, and the fit's RMS error (rad)."""

        def sse(tau: float) -> float:
            model = self.step_rad * (1.0 - np.exp(-self.t_s / tau))
            return float(np.sum((model - self.roll_rad) ** 2))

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


def identify_attitude_tau(cfg: VehicleConfig) -> float:
    """The attitude response time constant (s) of the simulated vehicle."""
    return roll_step(cfg).first_order_fit()[0]
