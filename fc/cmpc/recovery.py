"""The recovery plan: the least intrusion into the avoidance regions, for when no plan keeps out.

Inside an avoidance region (tracking error, a late report) every facet choice can be infeasible.
Rather than fly old inputs toward the intruder, the controller flies the plan that intrudes least
over the horizon -- so it gets out as fast as it can -- and costs least after. Every obstacle step
is softened, ``a_f . p + |s| >= a_f . o + R`` costing ``penalty |s| + quadratic s^2`` (nearly an
exact penalty: no slack where the rows can be met), and solved by OSQP on the sparse layout of
:class:`fc.cmpc.qp.SoftQpLayout`; facets come from the search's starts and its settling loop.
Every candidate QP is feasible, so OSQP converges instead of proving infeasibility.
"""

from __future__ import annotations

import time

import numpy as np

from fc.cmpc.model import NU, NX, POS, VEL_NE
from fc.cmpc.qp import QpSolver, SoftQpLayout
from fc.cmpc.search import settle

PENALTY = (1e3, 1e2)  # cost per metre and per metre^2 of intrusion into a region
MAX_QPS = 4


class Recovery:
    """The soft QPs of one :class:`fc.cmpc.solver.CmpcSolver`, one OSQP workspace per intruder count."""

    def __init__(self, solver):
        self.solver = solver
        self._qp: dict[int, tuple[SoftQpLayout, QpSolver]] = {}
        self.tried = 0  # QPs the last solve took

    def warm_up(self, max_intruders: int) -> None:
        """Build the workspaces and run each once (:meth:`QpSolver.warm_up`)."""
        for n in range(1, max_intruders + 1):
            self._workspace(n)[1].warm_up()

    def solve(self, tick, starts: list[np.ndarray], deadline: float | None = None, until: float | None = None):
        """(inputs v, facets, deepest intrusion m) of the best candidate, or None. After ``deadline``
        (``time.perf_counter()``) no new QP starts once one has been solved; at ``until`` every QP
        stops, solved or not (the tick's setpoint must not be late)."""
        lay, qp = self._workspace(tick.n_intruders)
        q0, const = lay.linear_cost(tick.x_ref, tick.u_ref)
        lo0, hi0 = lay.l0.copy(), lay.u0.copy()
        lay.dynamics_bounds(lo0, hi0, tick.x0)
        lay.state_upper(hi0, 2, tick.floor)
        if tick.speed is not None:
            for axis, i in enumerate(range(VEL_NE.start, VEL_NE.stop)):
                lay.state_bounds_per_step(lo0, hi0, i, -tick.speed[:, axis], tick.speed[:, axis])
        k_obs, N = len(lay.obstacle_horizons), lay.N

        def solve(facets, _chain):
            q, lo, hi = q0.copy(), lo0.copy(), hi0.copy()
            lay.obstacle_bounds(lo, hi, facets, tick.rhs)
            lay.slack_cost(q, facets)
            res = qp.solve(q, lo, hi, until=until)
            if not res.solved:
                return None
            pos = np.stack([res.x[lay.x_index(h, 1):lay.x_index(h, 1) + N * NX].reshape(N, NX)[:, POS]
                            for h in lay.obstacle_horizons]).reshape(k_obs, N, 3)
            return res.obj + const, pos, res.x, None

        def exhausted(tried: int) -> bool:
            now = time.perf_counter()
            return tried >= MAX_QPS or (tried > 0 and deadline is not None and now > deadline) or (
                until is not None and now >= until)

        found, self.tried = settle([(f, 2) for f in starts], solve, tick.settled_facets, exhausted)
        if found is None:
            return None
        _, facets, z = found
        return self._inputs(lay, z), facets, float(lay.slacks(z).max())

    @staticmethod
    def _inputs(lay: SoftQpLayout, z: np.ndarray) -> np.ndarray:
        """The condensed variables (u_0, then u_{h,1..N-1} per horizon) of a sparse solution."""
        parts = [z[0:NU]]
        for h in range(lay.K):
            start = lay.u_index(h, 1)
            parts.append(z[start:start + (lay.N - 1) * NU])
        return np.concatenate(parts)

    def _workspace(self, n: int) -> tuple[SoftQpLayout, QpSolver]:
        if n not in self._qp:
            s, c = self.solver, self.solver.cfg
            lay = SoftQpLayout(s.model, len(s.horizons), c.horizon_steps, s.obstacle_horizons, n,
                               tuple(h.weight for h in s.horizons), c.state_weights, c.input_weights,
                               penalty=PENALTY[0], quadratic=PENALTY[1])
            self._qp[n] = (lay, QpSolver(lay, c.eps_abs, c.eps_rel, c.max_iter, False,
                                         c.osqp_rho, c.osqp_rho_tolerance))
        return self._qp[n]
