"""The air the simulated vehicle flies in: a constant mean wind plus Dryden turbulence (pure, seeded).

The turbulence follows the Dryden forms of MIL-F-8785C with the low-altitude scales and
intensities of MIL-HDBK-1797 (altitude h in feet, W20 the wind speed at 20 ft):

    L_w = h,  L_u = L_v = h / (0.177 + 0.000823 h)^1.2
    sigma_w = 0.1 W20,  sigma_u = sigma_v = sigma_w / (0.177 + 0.000823 h)^0.4
    H_u(s) ~ 1 / (1 + T_u s),  H_v(s), H_w(s) ~ (1 + sqrt(3) T s) / (1 + T s)^2,  T = L / V

u is along the mean wind, v across it (horizontal), w down. V, the airspeed that turns the
length scales into time scales, is taken as the mean wind speed (a hovering vehicle's airspeed),
at least 1 m/s, so the filters are stationary, and each starts in its stationary distribution (the
along-wind time scale, 20-70 s, is longer than a short flight: started at rest, the turbulence would
not reach its intensity within it). The first-order filter is discretized exactly; the second-order
one holds the noise over each step (dt / T < 0.01 here), and each is scaled so that its output has
the standard deviation above.
The wind acts on the vehicle through its drag, ``-A (v - wind)``; the controller does not know it.
"""

from __future__ import annotations

import math

import numpy as np

from sitl.config import Wind as WindConfig

FT = 0.3048                 # m
MIN_AIRSPEED_M_S = 1.0
MIN_ALTITUDE_FT = 10.0      # the low-altitude forms hold from 10 ft up
INTENSITY_W20_M_S = {"light": 7.7, "moderate": 15.4, "severe": 23.1}  # MIL-HDBK-1797: 15, 30, 45 kt


def mean_wind_ned(speed_m_s: float, from_deg: float) -> np.ndarray:
    """The air's velocity (NED) of a wind of ``speed_m_s`` blowing from ``from_deg`` (clockwise from north)."""
    a = math.radians(from_deg)
    return -speed_m_s * np.array([math.cos(a), math.sin(a), 0.0])


def dryden_scales(altitude_m: float, w20_m_s: float) -> tuple[float, float, float, float]:
    """(L_u = L_v in m, L_w in m, sigma_u = sigma_v, sigma_w in m/s) at ``altitude_m`` above ground."""
    h = max(altitude_m / FT, MIN_ALTITUDE_FT)
    k = 0.177 + 0.000823 * h
    sigma_w = 0.1 * w20_m_s
    return h / k ** 1.2 * FT, h * FT, sigma_w / k ** 0.4, sigma_w


class Wind:
    """The wind at the vehicle, advanced in fixed steps of ``dt_s``."""

    BLOCK = 256  # steps of noise drawn at once (the same stream as one draw a step)

    def __init__(self, cfg: WindConfig, altitude_m: float, dt_s: float):
        self.cfg, self.dt_s = cfg, dt_s
        self.mean = mean_wind_ned(cfg.speed_m_s, cfg.direction_deg)
        along = self.mean[:2] / cfg.speed_m_s if cfg.speed_m_s > 0 else np.array([1.0, 0.0])
        self._along = (float(along[0]), float(along[1]))
        self._rng = np.random.default_rng(cfg.seed)
        airspeed = max(cfg.speed_m_s, MIN_AIRSPEED_M_S)
        l_uv, l_w, s_uv, s_w = dryden_scales(altitude_m, cfg.turbulence_w20_m_s)
        self._u = _FirstOrder(l_uv / airspeed, s_uv, dt_s, self._rng)
        self._v = _SecondOrder(l_uv / airspeed, s_uv, dt_s, self._rng)
        self._w = _SecondOrder(l_w / airspeed, s_w, dt_s, self._rng)
        self._noise = np.empty((0, 3))
        self._next = 0
        self.turbulence = np.array([self._u.y, self._v.output(), self._w.output()])  # u, v, w
        self._air = self._wind()

    def step(self) -> np.ndarray:
        """Advance one ``dt_s``; the air's velocity (NED, m/s) over the next step."""
        if self.cfg.turbulence_w20_m_s > 0.0:
            if self._next == len(self._noise):
                self._noise, self._next = self._rng.standard_normal((self.BLOCK, 3)).tolist(), 0
            n = self._noise[self._next]
            self._next += 1
            self.turbulence = np.array([self._u.step(n[0]), self._v.step(n[1]), self._w.step(n[2])])
            self._air = self._wind()
        return self._air.copy()

    def _wind(self) -> np.ndarray:
        (an, ae), (u, v, w) = self._along, self.turbulence.tolist()
        m = self.mean
        return np.array([m[0] + an * u - ae * v, m[1] + ae * u + an * v, m[2] + w])


class _FirstOrder:
    """sigma / (1 + T s), sampled every dt: an Ornstein-Uhlenbeck process of standard deviation sigma."""

    def __init__(self, t_s: float, sigma: float, dt_s: float, rng: np.random.Generator):
        self.a = math.exp(-dt_s / t_s)
        self.gain = sigma * math.sqrt(1.0 - self.a * self.a)
        self.y = sigma * float(rng.standard_normal())  # stationary from the start

    def step(self, n: float) -> float:
        self.y = self.a * self.y + self.gain * n
        return self.y


class _SecondOrder:
    """(1 + sqrt(3) T s) / (1 + T s)^2 as two equal lags (z1, z2), y = z2 + sqrt(3) (z1 - z2),
    held-input discretization, scaled to standard deviation sigma by its stationary covariance."""

    def __init__(self, t_s: float, sigma: float, dt_s: float, rng: np.random.Generator):
        a = math.exp(-dt_s / t_s)
        b = dt_s / t_s * a
        A = np.array([[a, 0.0], [b, a]])
        B = np.array([1.0 - a, 1.0 - a - b])
        C = np.array([math.sqrt(3.0), 1.0 - math.sqrt(3.0)])
        # stationary covariance: P = A P A' + B B'
        kron = np.eye(4) - np.kron(A, A)
        P = np.linalg.solve(kron, np.outer(B, B).ravel()).reshape(2, 2)
        self.scale = sigma / math.sqrt(float(C @ P @ C)) if sigma > 0 else 0.0
        self._a, self._b, self._b0, self._b1 = a, b, float(B[0]), float(B[1])
        self._c0, self._c1 = float(C[0]), float(C[1])
        self.x0, self.x1 = (np.linalg.cholesky(P) @ rng.standard_normal(2)).tolist()  # stationary from the start

    def step(self, n: float) -> float:
        self.x0, self.x1 = self._a * self.x0 + self._b0 * n, self._b * self.x0 + self._a * self.x1 + self._b1 * n
        return self.output()

    def output(self) -> float:
        return self.scale * (self._c0 * self.x0 + self._c1 * self.x1)
