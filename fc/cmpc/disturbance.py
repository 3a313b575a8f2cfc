"""The acceleration the model does not explain, estimated from the telemetry (offset-free MPC).

Wind pushes the vehicle through its drag, ``k (w - v)``: the model holds the ``-k v`` part, and the
rest, ``k w``, is an acceleration it does not know. So are a thrust or trim offset. Each tick the
observer predicts, with the model, the disturbance estimate ``d`` and the inputs flown since,
where the last measurement's velocity should be now; what the new measurement shows beyond that,
``r``, is the estimate's error times the time between them, and ``d`` moves by ``gain * r / dt``
(an integrator: its error shrinks by ``1 - gain`` a tick, and the velocity noise is averaged over
about ``1 / gain`` ticks). The controller plans with ``d`` held over the horizon and tracks the
tilt and thrust that hold the goal against it (:meth:`fc.cmpc.model.LinearModel.reference`).
"""

from __future__ import annotations

import numpy as np

from fc.cmpc.config import CmpcConfig
from fc.cmpc.model import predict

MAX_GAP_S = 0.5  # measurements further apart than this (a telemetry dropout) restart the comparison


class DisturbanceObserver:
    """The disturbance estimate between ticks; pure (times are passed in, in vehicle seconds)."""

    def __init__(self, cfg: CmpcConfig):
        self.cfg = cfg
        self.gain = cfg.disturbance_gain
        self.max_m_s2 = cfg.disturbance_max_m_s2
        self.estimate = np.zeros(3)
        self._last: tuple[np.ndarray, float, np.ndarray, float, np.ndarray] | None = None
        self.updates = 0

    def observe(self, measured: np.ndarray, at_s: float) -> np.ndarray:
        """The estimate after the measurement ``measured`` (pos, vel, roll, pitch) taken at ``at_s``."""
        if self._last is not None:
            x, t, u_before, delay_s, u = self._last
            dt = at_s - t
            if 0.0 < dt <= MAX_GAP_S:
                # the input in force until the last command landed, then that command
                first = min(delay_s, dt)
                x = predict(self.cfg, x, u_before, first, self.estimate)
                x = predict(self.cfg, x, u, dt - first, self.estimate)
                self.estimate = self.estimate + self.gain * (measured[3:6] - x[3:6]) / dt
                norm = float(np.linalg.norm(self.estimate))
                if norm > self.max_m_s2:  # a bound on what the wind can be, so a bad stretch cannot run away
                    self.estimate *= self.max_m_s2 / norm
                self.updates += 1
        return self.estimate

    def commanded(self, measured: np.ndarray, at_s: float, u_before: np.ndarray, delay_s: float,
                  u: np.ndarray) -> None:
        """This tick's command ``u``, planned from ``measured`` (taken at ``at_s``) to land ``delay_s``
        later, ``u_before`` in force until then."""
        self._last = (np.array(measured, float), float(at_s), np.array(u_before, float), float(delay_s),
                      np.array(u, float))

    def forget(self) -> None:
        """Start over (the estimate kept): the next measurement is compared with nothing."""
        self._last = None


__all__ = ["DisturbanceObserver", "MAX_GAP_S"]
