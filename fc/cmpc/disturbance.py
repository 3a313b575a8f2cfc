"""What the model does not explain, from the telemetry: an acceleration (offset-free MPC) and our
own prediction error.

Wind pushes the vehicle through its drag, ``k (w - v)``: the model holds the ``-k v`` part, and the
rest, ``k w``, is an acceleration it does not know. So are a thrust or trim offset. Each tick the
observer predicts, with the model, the disturbance estimate ``d`` and the inputs flown since,
where the last measurement's velocity should be now; what the new measurement shows beyond that,
``r``, is the estimate's error times the time between them, and ``d`` moves by ``gain * r / dt``
(an integrator: its error shrinks by ``1 - gain`` a tick, and the velocity noise is averaged over
about ``1 / gain`` ticks). The controller plans with ``d`` held over the horizon and tracks the
tilt and thrust that hold the goal against it (:meth:`fc.cmpc.model.LinearModel.reference`).

The same prediction's position residual, its L1 norm's RMS over recent ticks (``error_m``), is how
far the vehicle lands from where the model put it a tick ahead; the regions grow by it
(``ownship_error_sigmas``).
"""

from __future__ import annotations

import numpy as np

from fc.cmpc.config import CmpcConfig
from fc.cmpc.model import predict

MAX_GAP_S = 0.5  # measurements further apart than this (a telemetry dropout) restart the comparison
ERROR_AVERAGING = 0.05  # the prediction error's RMS weighs each new tick by this (about 20 ticks)
MAX_MISS_M = 0.1  # a tick's miss counts at most this much: beyond it a position jumped (a reset, a glitch)


class DisturbanceObserver:
    """The disturbance estimate and the prediction error between ticks; pure (times are passed in,
    in vehicle seconds). With ``disturbance_gain`` 0 the estimate stays zero."""

    def __init__(self, cfg: CmpcConfig):
        self.cfg = cfg
        self.gain = cfg.disturbance_gain
        self.max_m_s2 = cfg.disturbance_max_m_s2
        self.estimate = np.zeros(3)
        self._last: tuple[np.ndarray, float, np.ndarray, float, np.ndarray] | None = None
        self._stale = False  # the last measurement was not newer than the one before
        self._error_sq = 0.0
        self.updates = 0  # comparisons made

    @property
    def error_m(self) -> float:
        """RMS over recent ticks of the L1 distance between the measured position and the model's
        prediction of it from the last measurement, per control step (0 before the first comparison;
        measurement noise counts too)."""
        return float(np.sqrt(self._error_sq))

    def observe(self, measured: np.ndarray, at_s: float) -> np.ndarray:
        """The estimate after the measurement ``measured`` (pos, vel, roll, pitch) taken at ``at_s``."""
        if self._last is not None:
            x, t, u_before, delay_s, u = self._last
            dt = at_s - t
            if dt <= 0.0:  # the same measurement again: compared later with the next command's history, it
                self._last, self._stale = None, True  # would mislead; the comparison starts over
            elif dt <= MAX_GAP_S:
                # the input in force until the last command landed, then that command (its thrust
                # after the model's thrust delay)
                first = min(delay_s, dt)
                lagging = min(self.cfg.thrust_delay_s, dt - first)
                x = predict(self.cfg, x, u_before, first, self.estimate)
                x = predict(self.cfg, x, np.array([u[0], u[1], u_before[2]]), lagging, self.estimate)
                x = predict(self.cfg, x, u, dt - first - lagging, self.estimate)
                self.estimate = self.estimate + self.gain * (measured[3:6] - x[3:6]) / dt
                miss = min(float(np.abs(measured[:3] - x[:3]).sum()) * self.cfg.dt_s / dt, MAX_MISS_M)
                weight = 1.0 if self.updates == 0 else ERROR_AVERAGING
                self._error_sq += weight * (miss * miss - self._error_sq)
                norm = float(np.linalg.norm(self.estimate))
                if norm > self.max_m_s2:  # a bound on what the wind can be, so a bad stretch cannot run away
                    self.estimate *= self.max_m_s2 / norm
                self.updates += 1
        return self.estimate

    def commanded(self, measured: np.ndarray, at_s: float, u_before: np.ndarray, delay_s: float,
                  u: np.ndarray) -> None:
        """This tick's command ``u``, planned from ``measured`` (taken at ``at_s``) to land ``delay_s``
        later, ``u_before`` in force until then (not kept after a stale measurement: its input
        history is not this tick's)."""
        if self._stale:
            self._stale = False
            return
        self._last = (np.array(measured, float), float(at_s), np.array(u_before, float), float(delay_s),
                      np.array(u, float))

    def forget(self) -> None:
        """Start over (the estimate kept): the next measurement is compared with nothing."""
        self._last, self._stale = None, False


__all__ = ["DisturbanceObserver", "MAX_GAP_S"]
