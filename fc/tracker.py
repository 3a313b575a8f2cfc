"""A Kalman filter per intruder: its state from every report, on the reports' own time stamps (pure).

Each axis of local NED is a constant-velocity model driven by white acceleration of standard
deviation ``accel_sigma_m_s2`` (the discrete white-noise-acceleration model: over dt, the position
and velocity covariance grow by q [[dt^3/3, dt^2/2], [dt^2/2, dt]], q = sigma_a^2). A report measures
position and velocity, with the 1-sigma accuracies it carries (horizontal, vertical, velocity),
never taken below ``min_*`` (a report that claims to be exact is not believed to be); an accuracy
of 0 says it is unknown (ADS-B as our receivers decode it, a Remote ID without one): ``unknown_*``.

* The filter runs on each report's own time stamp, so a report's age (its latency) is part of what
  the filter predicts over, not mistaken for the present.
* A report older than the filter's time (another source's, out of order) does not move it back: it
  is counted and left out (the report table refuses a source's own out-of-order reports already).
* Between reports nothing is updated; a reader asks for the state at its own instant
  (:meth:`KalmanTrack.at`) and gets the prediction, its covariance grown over the gap.

Axes are independent (the model is separable and the reports' errors are per axis), so the state is
three 2x2 problems, kept as arrays: no matrix inversion beyond 2x2.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class TrackerConfig:
    accel_sigma_m_s2: float = 2.0       # the intruder's unmodelled acceleration, 1-sigma
    min_position_sigma_m: float = 0.02  # a report's position accuracy is taken as at least this
    min_velocity_sigma_m_s: float = 0.02
    unknown_position_sigma_m: float = 1.0    # a report's position accuracy when it says none (0)
    unknown_velocity_sigma_m_s: float = 0.5  # ... and its velocity's


class KalmanTrack:
    """One intruder's filter: position and velocity per axis at ``t_us``, with covariance.

    Attributes:
        x: (3, 2) per axis (N, E, D): position m, velocity m/s.
        P: (3, 2, 2) per axis covariance.
    """

    def __init__(self, cfg: TrackerConfig, t_us: int, pos, vel, sigmas):
        self.cfg = cfg
        self.t_us = int(t_us)
        r = self._noise(sigmas)
        self.x = np.stack([np.asarray(pos, float), np.asarray(vel, float)], axis=1)
        self.P = np.zeros((3, 2, 2))
        self.P[:, 0, 0], self.P[:, 1, 1] = r[:, 0], r[:, 1]
        self.late = 0

    def _noise(self, sigmas) -> np.ndarray:
        """(3, 2) variances of a report's position and velocity per axis from its 1-sigma accuracies
        (horizontal, vertical, velocity), with the floors."""
        c = self.cfg
        h, v, vel = (float(x) for x in sigmas)
        h, v = (c.unknown_position_sigma_m if x == 0.0 else x for x in (h, v))
        vel = c.unknown_velocity_sigma_m_s if vel == 0.0 else vel
        p = np.maximum(np.array([h, h, v], float), c.min_position_sigma_m)
        w = max(vel, c.min_velocity_sigma_m_s)
        return np.stack([p * p, np.full(3, w * w)], axis=1)

    def _propagate(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        x, P = self.x, self.P
        q = self.cfg.accel_sigma_m_s2 ** 2
        xp = np.stack([x[:, 0] + dt * x[:, 1], x[:, 1]], axis=1)
        p00 = P[:, 0, 0] + dt * (P[:, 0, 1] + P[:, 1, 0]) + dt * dt * P[:, 1, 1] + q * dt ** 3 / 3.0
        p01 = P[:, 0, 1] + dt * P[:, 1, 1] + q * dt * dt / 2.0
        p11 = P[:, 1, 1] + q * dt
        Pp = np.empty_like(P)
        Pp[:, 0, 0], Pp[:, 0, 1], Pp[:, 1, 0], Pp[:, 1, 1] = p00, p01, p01, p11
        return xp, Pp

    def at(self, t_us: int) -> tuple[np.ndarray, np.ndarray]:
        """(x, P) predicted to ``t_us``; at the filter's own state for an instant before it (a
        report a little ahead of the reader's clock): never moved backwards."""
        return self._propagate(max(0, int(t_us) - self.t_us) * 1e-6)

    def update(self, t_us: int, pos, vel, sigmas) -> bool:
        """Take a report at its time stamp; False (left out, counted) if it is older than the filter."""
        if t_us < self.t_us:
            self.late += 1
            return False
        xp, Pp = self._propagate((int(t_us) - self.t_us) * 1e-6)
        r = self._noise(sigmas)
        z = np.stack([np.asarray(pos, float), np.asarray(vel, float)], axis=1)
        S = Pp.copy()
        S[:, 0, 0] += r[:, 0]
        S[:, 1, 1] += r[:, 1]
        det = S[:, 0, 0] * S[:, 1, 1] - S[:, 0, 1] * S[:, 1, 0]
        S_inv = np.empty_like(S)
        S_inv[:, 0, 0], S_inv[:, 1, 1] = S[:, 1, 1] / det, S[:, 0, 0] / det
        S_inv[:, 0, 1], S_inv[:, 1, 0] = -S[:, 0, 1] / det, -S[:, 1, 0] / det
        K = Pp @ S_inv                                  # (3, 2, 2)
        self.x = xp + np.einsum("aij,aj->ai", K, z - xp)
        I_K = np.eye(2)[None] - K
        # Joseph form: stays symmetric and positive semidefinite whatever the rounding
        R = np.zeros_like(S)
        R[:, 0, 0], R[:, 1, 1] = r[:, 0], r[:, 1]
        self.P = I_K @ Pp @ I_K.transpose(0, 2, 1) + K @ R @ K.transpose(0, 2, 1)
        self.t_us = int(t_us)
        return True

    @staticmethod
    def position_sigma(P: np.ndarray) -> np.ndarray:
        """(3,) 1-sigma of position per axis of a covariance from :meth:`at`."""
        return np.sqrt(P[:, 0, 0])


__all__ = ["TrackerConfig", "KalmanTrack"]
