"""The CMPC as a sparse QP over states and inputs, on OSQP: the recovery's QP (:mod:`fc.cmpc.recovery`).

The search solves the condensed QP (:mod:`fc.cmpc.condensed`); this layout keeps the states as
variables, which the recovery's softened obstacle rows need (a slack per step). Built once, data
updated in place, one OSQP workspace.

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

import time
from dataclasses import dataclass

import numpy as np
import osqp
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from fc.cmpc.condensed import FACET_IS_LOWER, FACET_ROW, FACETS, ROWS_PER_STEP
from fc.cmpc.model import NU, NX, LinearModel

ACCEPT_RESIDUAL = 1e-3  # an unconverged iterate is usable if no constraint is off by more than this
NO_TIME_LIMIT_S = 1e10  # OSQP's own default: no time limit (it takes positive values only)
POLISH_DELTA = 1e-9     # the polish's KKT regularization (quasi-definite, as OSQP's) ...
POLISH_REFINE = 3       # ... and its iterative refinement steps on the exact system
POLISH_RESIDUAL = 1e-6  # a polished solution must meet every row within this (else the guess was wrong)


@dataclass(frozen=True)
class QpResult:
    status: str          # OSQP's status string, e.g. "solved"
    x: np.ndarray | None
    y: np.ndarray | None
    obj: float           # OSQP objective (without the constant term)
    iters: int
    solve_s: float

    @property
    def solved(self) -> bool:
        """Converged, or stopped early at an iterate that meets every constraint (checked)."""
        return self.x is not None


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


class QpSolver:
    """One OSQP workspace for one layout: ``setup`` once, then vectors only.

    Every solve starts at the configured ``rho``: OSQP keeps the step size it adapted to in its
    last solve, often a bad start for the next QP (another facet set, another tick; the evidence is
    in docs/decisions.md). Resetting costs one refactorization, done only after a solve that moved it.
    """

    def __init__(self, layout: QpLayout, eps_abs: float, eps_rel: float, max_iter: int, polish: bool,
                 rho: float = 0.1, rho_tolerance: float = 5.0):
        self.layout = layout
        self.rho, self._rho_moved = rho, False
        self.max_iter = self._max_iter_set = max_iter
        self._time_limit_set = NO_TIME_LIMIT_S
        self._osqp = osqp.OSQP()
        self._osqp.setup(layout.P, np.zeros(layout.n_var), layout.A, layout.l0.copy(), layout.u0.copy(),
                         eps_abs=eps_abs, eps_rel=eps_rel, max_iter=max_iter, polishing=polish, verbose=False,
                         warm_starting=True, rho=rho, adaptive_rho_tolerance=rho_tolerance)

    def solve(self, q, lo, hi, max_iter: int | None = None, until: float | None = None) -> QpResult:
        """One solve; ``max_iter`` lowers the workspace's iteration cap for this solve only, ``until``
        (``time.perf_counter()`` time) ends it then (OSQP's time limit; a solve with no time left is
        not started). It starts from the last solve's iterate; when that stops short of a usable
        solution (see :meth:`_usable`), the QP is solved once more from zero, time allowing: the
        last QP's duals can be a start from which ADMM does not converge within the cap (seen on
        recovery QPs of seven intruders). ``iters`` counts both runs."""
        t0 = time.perf_counter()
        cap = self.max_iter if max_iter is None else max(1, min(int(max_iter), self.max_iter))
        if cap != self._max_iter_set:
            self._osqp.update_settings(max_iter=cap)
            self._max_iter_set = cap
        self._osqp.update(q=q, l=lo, u=hi)
        status, x, y, obj, iters = "run time limit reached", None, None, float("inf"), 0
        for first in (True, False):
            if not self._limit_time(until):
                break
            if not first:
                self._osqp.warm_start(x=np.zeros(self.layout.n_var), y=np.zeros(self.layout.n_con))
            res = self._run()
            iters += int(res.info.iter)
            status, x, y, obj = self._usable(res, q, lo, hi, until)
            if x is not None:
                break
        return QpResult(status, x, y, obj, iters, time.perf_counter() - t0)

    def warm_up(self) -> None:
        """Run the workspace once, then start the next solve from zero as a fresh one does: OSQP
        counts its setup time into the first solve's time limit, which would cut a tick's first
        recovery short."""
        lay = self.layout
        self.solve(np.zeros(lay.n_var), lay.l0, lay.u0, max_iter=25)
        self._osqp.warm_start(x=np.zeros(lay.n_var), y=np.zeros(lay.n_con))

    def _limit_time(self, until: float | None) -> bool:
        """Set OSQP's time limit to what is left before ``until``; False when nothing is left."""
        limit = NO_TIME_LIMIT_S if until is None else until - time.perf_counter()
        if limit <= 0.0:
            return False
        if limit != self._time_limit_set:
            self._osqp.update_settings(time_limit=limit)
            self._time_limit_set = limit
        return True

    def _usable(self, res, q, lo, hi, until: float | None = None):
        """(status, x, y, objective) of an OSQP result: converged, or stopped short at an iterate that
        polishes to the optimum (not tried past ``until``: a polish takes a few ms) or meets every row
        within ACCEPT_RESIDUAL; else x = y = None."""
        status = str(res.info.status)
        x, y, obj = res.x, res.y, float(res.info.obj_val)
        ok = status == "solved"
        if not ok and status in ("solved inaccurate", "maximum iterations reached", "run time limit reached") \
                and x is not None and np.all(np.isfinite(x)) and np.all(np.isfinite(y)):
            late = until is not None and time.perf_counter() >= until
            polished = None if late else self.polished(q, lo, hi, x, y)
            if polished is not None:
                x, y = polished
                obj = float(0.5 * x @ (self.layout.P @ x) + q @ x)
            ok = self.residual(x, lo, hi) <= ACCEPT_RESIDUAL
        return (status, x.copy(), y.copy(), obj) if ok else (status, None, None, float("inf"))

    def _run(self):
        if self._rho_moved:
            self._osqp.update_settings(rho=self.rho)
        res = self._osqp.solve(raise_error=False)
        self._rho_moved = res.info.rho_updates > 0
        return res

    def residual(self, x: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> float:
        """The largest violation of ``lo <= A x <= hi`` (0 when every row holds)."""
        az = self.layout.A @ x
        return float(max(np.max(lo - az), np.max(az - hi), 0.0))

    def polished(self, q, lo, hi, x, y) -> tuple[np.ndarray, np.ndarray] | None:
        """What OSQP's polish does, for an iterate it stopped short on (it polishes converged ones
        only): take the rows the iterate says are active (OSQP's rule: closer to the bound than
        the dual is large) as equalities and solve that QP exactly -- one sparse KKT system,
        regularized and refined as OSQP does. Kept only if it is the QP's optimum: every row met,
        every active row's multiplier of the right sign. QPs that stall on a region's boundary
        (~800 iterations where the cap is 600; the iterate 2-3 mm off a row) come out at their
        optimum this way, in a few ms, instead of failing the tick into a recovery."""
        lay = self.layout
        az = lay.A @ x
        equal = lo == hi  # the dynamics
        lower = ~equal & np.isfinite(lo) & (az - lo < -y)
        upper = ~equal & np.isfinite(hi) & (hi - az < y)
        active = equal | lower | upper
        a = lay.A[active]
        n, m = lay.n_var, a.shape[0]
        exact = sp.bmat([[lay.P, a.T], [a, None]], format="csc")
        rhs = np.concatenate([-q, np.where(upper, hi, lo)[active]])
        try:
            lu = spla.splu((exact + sp.diags(np.r_[np.full(n, POLISH_DELTA), np.full(m, -POLISH_DELTA)])).tocsc())
        except RuntimeError:  # singular
            return None
        sol = lu.solve(rhs)
        for _ in range(POLISH_REFINE):
            sol += lu.solve(rhs - exact @ sol)
        x, mult = sol[:n], sol[n:]
        if not np.all(np.isfinite(sol)) or self.residual(x, lo, hi) > POLISH_RESIDUAL:
            return None
        y_out = np.zeros_like(y)
        y_out[active] = mult
        if np.any(y_out[lower] > POLISH_RESIDUAL) or np.any(y_out[upper] < -POLISH_RESIDUAL):
            return None  # feasible, but a guessed row pulls the wrong way: not the optimum
        return x, y_out

class SoftQpLayout(QpLayout):
    """The same QP with every obstacle step softened, for recovery from inside an avoidance region:
    ``a_f . p_{h,t} + |s_{k,j,t}| >= a_f . o + R`` costing ``penalty |s| + quadratic s^2``.
    Nearly an exact penalty: (almost) no slack where the hard rows can be met, otherwise the least
    intrusion over the horizon -- always feasible, so OSQP converges instead of proving infeasibility.

    Variables: the hard layout's, then one slack per (obstacle horizon, intruder slot, step); rows:
    the hard layout's (each obstacle row gains its step's slack, with a coefficient of +1), then the
    slacks. A facet on an upper bound (``-a``, see the module) needs the slack with the other sign:
    there the slack is bounded to ``s <= 0`` and costs ``-penalty s`` -- bounds and cost, never the
    matrix, follow the facets (:meth:`obstacle_bounds`, :meth:`slack_cost`).
    """

    def __init__(self, *args, penalty: float, quadratic: float):
        super().__init__(*args)
        self.penalty = penalty
        self.hard_n_var, self.hard_n_con = self.n_var, self.n_con
        self.n_slack = len(self.obstacle_horizons) * self.n_intruders * self.N
        self.slack0 = self.n_var
        self.n_var += self.n_slack
        self.n_con += self.n_slack
        ns = self.n_slack
        # a little curvature on the slacks: ADMM converges far faster than on a purely linear penalty
        self.P = sp.block_diag([self.P, 2.0 * quadratic * sp.identity(ns)]).tocsc()
        steps = np.repeat(np.arange(ns), ROWS_PER_STEP)  # obstacle row -> its step's slack
        couple = sp.csc_matrix((np.ones(ns * ROWS_PER_STEP), (np.arange(self.n_obs_rows), steps)),
                               shape=(self.n_obs_rows, ns))
        top = sp.hstack([self.A, sp.vstack([sp.csc_matrix((self.row_obs, ns)), couple])])
        bottom = sp.hstack([sp.csc_matrix((ns, self.hard_n_var)), sp.identity(ns)])
        self.A = sp.vstack([top, bottom]).tocsc()
        self.l0 = np.concatenate([self.l0, np.zeros(ns)])
        self.u0 = np.concatenate([self.u0, np.full(ns, np.inf)])

    def _slack_sign(self, facets: np.ndarray) -> np.ndarray:
        """+1 per step whose facet is a lower bound (or free), -1 where it is an upper bound."""
        return np.where((facets >= 0) & ~FACET_IS_LOWER[np.maximum(facets, 0)], -1.0, 1.0).ravel()

    def obstacle_bounds(self, lo: np.ndarray, hi: np.ndarray, facets: np.ndarray, rhs: np.ndarray) -> None:
        super().obstacle_bounds(lo, hi, facets, rhs)
        upper = self._slack_sign(facets) < 0
        lo[self.hard_n_con:] = np.where(upper, -np.inf, 0.0)
        hi[self.hard_n_con:] = np.where(upper, 0.0, np.inf)

    def slack_cost(self, q: np.ndarray, facets: np.ndarray) -> None:
        """Write the slacks' linear cost for ``facets`` into ``q`` (in place)."""
        q[self.slack0:] = self.penalty * self._slack_sign(facets)

    def slacks(self, z: np.ndarray) -> np.ndarray:
        """(K_obs, n, N) metres of intrusion per step."""
        return np.abs(z[self.slack0:]).reshape(len(self.obstacle_horizons), self.n_intruders, self.N)
