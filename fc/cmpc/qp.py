"""The CMPC as a sparse QP over states and inputs: the reference formulation that `cmpc bench`
solves with OSQP beside the condensed QP of the search (:mod:`fc.cmpc.condensed`), which the
controller flies. Built once, data updated in place.

Variables ``z`` = [u_0 | for each horizon h: x_{h,1..N}, u_{h,1..N-1}]: every horizon starts at
the measured x_0 (a constant, never a variable, so never bounded) and shares the first input u_0
(the paper's eq. 6).

Rows, in order:
  dynamics      x_{h,t+1} - A x_{h,t} - B u_{h,t} = c        (x_{h,0} = x_0 moves to the bounds)
  input bounds  u_min <= u <= u_max for u_0 and every u_{h,t>=1}
  state bounds  x_min <= x_{h,t} <= x_max, t = 1..N, for the components with a finite bound
  obstacles     a_f . p_{h,t} >= a_f . o_{j,t} + R_{j,t}  for each obstacle horizon h, intruder
                slot j, step t = 1..N and the facet f of the L1 ball (a_f in {-1,1}^3) it is on

The outside of the L1 ball ``||p - o||_1 >= R`` is the union of the 8 half-spaces; a plan picks one
facet per (h, j, t). Opposite facets share a row: a step has 4 rows ``a . p`` (a = +-1 with a first
component of +1), facet ``a`` their lower bound ``a . o + R``, facet ``-a`` their upper bound
``a . o - R``. Every row exists from the start and facets are switched on and off through the bounds
only, so the matrix -- and OSQP's KKT factorization -- never changes; fewer rows make cheaper OSQP
iterations (docs/decisions.md).

Cost: sum_h w_h [ sum_{t=1..N} |x_{h,t} - x_ref|_Q^2 + sum_{t=0..N-1} |u_{h,t} - u_ref|_R^2 ].
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from fc.cmpc.condensed import FACET_IS_LOWER, FACET_ROW, FACETS, ROWS_PER_STEP
from fc.cmpc.model import NU, NX, LinearModel


class QpLayout:
    """Index bookkeeping and constant matrices for K horizons of N steps and ``n_intruders`` slots.

    Args:
        model: the discrete model.
        n_horizons: K.
        steps: N.
        obstacle_horizons: which horizons (indices) carry obstacle rows.
        n_intruders: intruder slots per obstacle horizon.
        weights: w_h per horizon.
        q_diag, r_diag: state and input weights.
    """

    def __init__(self, model: LinearModel, n_horizons: int, steps: int, obstacle_horizons: tuple[int, ...],
                 n_intruders: int, weights: tuple[float, ...], q_diag, r_diag):
        if model.delayed:
            raise ValueError("QpLayout is the paper's model, without a thrust delay")
        self.model = model
        self.K, self.N = n_horizons, steps
        self.obstacle_horizons = obstacle_horizons
        self.n_intruders = n_intruders if obstacle_horizons else 0
        self.weights = np.asarray(weights, float)
        self.Q = np.diag(q_diag)
        self.R = np.diag(r_diag)
        N, K = steps, n_horizons
        self.per_h = N * NX + (N - 1) * NU
        self.n_var = NU + K * self.per_h
        self._x_bounded = np.nonzero(np.isfinite(model.x_min) | np.isfinite(model.x_max))[0]
        n_dyn = K * N * NX
        n_ub = NU + K * (N - 1) * NU
        n_xb = K * N * len(self._x_bounded)
        self.row_dyn, self.row_ub, self.row_xb = 0, n_dyn, n_dyn + n_ub
        self.row_obs = n_dyn + n_ub + n_xb
        self.n_obs_rows = len(obstacle_horizons) * self.n_intruders * N * ROWS_PER_STEP
        self.n_con = self.row_obs + self.n_obs_rows
        self.P = self._build_p()
        self.A = self._build_a()
        self.l0, self.u0 = self._base_bounds()

    # --- indices ----------------------------------------------------------------------------

    def x_index(self, h: int, t: int) -> int:
        """First variable index of x_{h,t}, t = 1..N."""
        return NU + h * self.per_h + (t - 1) * NX

    def u_index(self, h: int, t: int) -> int:
        """First variable index of u_{h,t}, t = 0..N-1 (t = 0 is shared by all horizons)."""
        return 0 if t == 0 else NU + h * self.per_h + self.N * NX + (t - 1) * NU

    def obs_row(self, k: int, j: int, t: int) -> int:
        """First of the 4 rows of intruder slot j at step t (1..N) in the k-th obstacle horizon."""
        return self.row_obs + (((k * self.n_intruders + j) * self.N + (t - 1)) * ROWS_PER_STEP)

    # --- constant matrices ------------------------------------------------------------------

    def _build_p(self) -> sp.csc_matrix:
        diag = np.zeros(self.n_var)
        diag[0:NU] = 2.0 * self.weights.sum() * np.diag(self.R)
        for h, w in enumerate(self.weights):
            for t in range(1, self.N + 1):
                i = self.x_index(h, t)
                diag[i:i + NX] = 2.0 * w * np.diag(self.Q)
            for t in range(1, self.N):
                i = self.u_index(h, t)
                diag[i:i + NU] = 2.0 * w * np.diag(self.R)
        return sp.diags(diag).tocsc()

    def _build_a(self) -> sp.csc_matrix:
        m = self.model
        rows, cols, vals = [], [], []

        def put(r0: int, c0: int, block: np.ndarray) -> None:
            rr, cc = np.nonzero(block)
            rows.extend(r0 + rr)
            cols.extend(c0 + cc)
            vals.extend(block[rr, cc])

        eye_x = np.eye(NX)
        for h in range(self.K):
            for t in range(self.N):  # x_{t+1} - A x_t - B u_t = c
                r = self.row_dyn + (h * self.N + t) * NX
                put(r, self.x_index(h, t + 1), eye_x)
                if t > 0:
                    put(r, self.x_index(h, t), -m.A)
                put(r, self.u_index(h, t), -m.B)
        put(self.row_ub, 0, np.eye(NU))
        for h in range(self.K):
            for t in range(1, self.N):
                put(self.row_ub + NU + (h * (self.N - 1) + t - 1) * NU, self.u_index(h, t), np.eye(NU))
        nb = len(self._x_bounded)
        sel = np.eye(NX)[self._x_bounded]
        for h in range(self.K):
            for t in range(1, self.N + 1):
                put(self.row_xb + (h * self.N + t - 1) * nb, self.x_index(h, t), sel)
        for k, h in enumerate(self.obstacle_horizons):
            for j in range(self.n_intruders):
                for t in range(1, self.N + 1):
                    put(self.obs_row(k, j, t), self.x_index(h, t),
                        np.hstack([FACETS[:ROWS_PER_STEP], np.zeros((ROWS_PER_STEP, NX - 3))]))
        return sp.csc_matrix((vals, (rows, cols)), shape=(self.n_con, self.n_var))

    def _base_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        m = self.model
        lo = np.full(self.n_con, -np.inf)
        hi = np.full(self.n_con, np.inf)
        n_ub = NU + self.K * (self.N - 1) * NU
        lo[self.row_ub:self.row_ub + n_ub] = np.tile(m.u_min, n_ub // NU)
        hi[self.row_ub:self.row_ub + n_ub] = np.tile(m.u_max, n_ub // NU)
        n_xb = self.row_obs - self.row_xb
        nb = max(len(self._x_bounded), 1)
        lo[self.row_xb:self.row_obs] = np.tile(m.x_min[self._x_bounded], n_xb // nb)
        hi[self.row_xb:self.row_obs] = np.tile(m.x_max[self._x_bounded], n_xb // nb)
        return lo, hi

    def state_upper(self, hi: np.ndarray, i: int, value: float) -> None:
        """Set the upper bound of bounded state component ``i`` at every step of every horizon."""
        nb = len(self._x_bounded)
        j = int(np.flatnonzero(self._x_bounded == i)[0])
        hi[self.row_xb + j:self.row_obs:nb] = value

    def state_bounds_per_step(self, lo: np.ndarray, hi: np.ndarray, i: int, lo_t: np.ndarray,
                              hi_t: np.ndarray) -> None:
        """Set bounded state component ``i`` at steps 1..N (``lo_t``, ``hi_t``: (N,)) in every horizon."""
        nb = len(self._x_bounded)
        j = int(np.flatnonzero(self._x_bounded == i)[0])
        lo[self.row_xb:self.row_obs].reshape(self.K, self.N, nb)[:, :, j] = lo_t
        hi[self.row_xb:self.row_obs].reshape(self.K, self.N, nb)[:, :, j] = hi_t

    # --- per-solve data ---------------------------------------------------------------------

    def linear_cost(self, x_ref: np.ndarray, u_ref: np.ndarray) -> tuple[np.ndarray, float]:
        """q and the constant term such that the QP objective + constant is the true cost."""
        q = np.zeros(self.n_var)
        qx, ru = self.Q @ x_ref, self.R @ u_ref
        q[0:NU] = -2.0 * self.weights.sum() * ru
        for h, w in enumerate(self.weights):  # x_{h,1..N} and u_{h,1..N-1} are contiguous blocks
            i = self.x_index(h, 1)
            q[i:i + self.N * NX] = np.tile(-2.0 * w * qx, self.N)
            if self.N > 1:
                i = self.u_index(h, 1)
                q[i:i + (self.N - 1) * NU] = np.tile(-2.0 * w * ru, self.N - 1)
        const = self.weights.sum() * (self.N * x_ref @ qx + self.N * u_ref @ ru)
        return q, float(const)

    def dynamics_bounds(self, lo: np.ndarray, hi: np.ndarray, x0: np.ndarray) -> None:
        """Write the dynamics right-hand sides for initial state ``x0`` into ``lo``/``hi`` in place."""
        m = self.model
        first = m.A @ x0 + m.c
        for h in range(self.K):
            r = self.row_dyn + h * self.N * NX
            rhs = np.tile(m.c, self.N)
            rhs[0:NX] = first
            lo[r:r + self.N * NX] = rhs
            hi[r:r + self.N * NX] = rhs

    def obstacle_bounds(self, lo: np.ndarray, hi: np.ndarray, facets: np.ndarray, rhs: np.ndarray) -> None:
        """Switch facets on in ``lo``/``hi`` (in place): ``facets`` (K_obs, n, N) holds a facet index
        per (horizon, slot, step) or -1 for none; ``rhs`` (K_obs, n, N, 8) holds a_f . o + R for each."""
        shape = rhs.shape[:3] + (ROWS_PER_STEP,)
        lower = lo[self.row_obs:self.row_obs + self.n_obs_rows].reshape(shape)
        upper = hi[self.row_obs:self.row_obs + self.n_obs_rows].reshape(shape)
        lower[...] = -np.inf
        upper[...] = np.inf
        on = facets >= 0
        k, j, t = np.nonzero(on)
        f = facets[on]
        row, is_lower, value = FACET_ROW[f], FACET_IS_LOWER[f], rhs[k, j, t, f]
        lower[k[is_lower], j[is_lower], t[is_lower], row[is_lower]] = value[is_lower]
        up = ~is_lower
        upper[k[up], j[up], t[up], row[up]] = -value[up]
