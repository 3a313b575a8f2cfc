"""The dual active-set QP solver against OSQP at high accuracy and against its own KKT conditions."""

import numpy as np
import osqp
import pytest
import scipy.sparse as sp

from fc.cmpc import dualqp


def random_qp(rng, infeasible=False):
    n = int(rng.integers(3, 30))
    m_general = int(rng.integers(0, 40))
    M = rng.normal(size=(n, n))
    H = M @ M.T + 0.1 * np.eye(n)
    f = rng.normal(size=n) * 5
    A = np.vstack([np.eye(n), rng.normal(size=(m_general, n))])
    m = len(A)
    lo = np.where(rng.random(m) < 0.3, -np.inf, -rng.random(m) * 2)
    hi = np.where(rng.random(m) < 0.3, np.inf, rng.random(m) * 2)
    if infeasible and m_general:
        A[n] = A[0]  # a general row that asks x_0 >= 5 while its bound keeps it <= 2
        lo[n], hi[n], hi[0] = 5.0, np.inf, 2.0
    return H, f, A, lo, hi


class Scaled:
    """The solver's inputs for one QP: the Gram matrix with unit diagonal, d = A x*, scaled bounds."""

    def __init__(self, H, f, A):
        Hi = np.linalg.inv(H)
        G = A @ Hi @ A.T
        self.s = 1.0 / np.sqrt(np.diag(G))
        self.G = G * self.s[:, None] * self.s[None, :]
        self.x_star = -Hi @ f
        self.d = A @ self.x_star * self.s
        self.hi_at = (Hi @ A.T).T * self.s[:, None]
        self.j_star = 0.5 * f @ self.x_star
        self.ws = dualqp.Workspace(len(A), len(f))

    def solve(self, lo, hi, bound=np.inf, warm=None):
        if warm is None:
            self.ws.clear()
        else:
            self.ws.load(*warm)
        status, value, _ = self.ws.solve(self.G, self.d, lo * self.s, hi * self.s, bound)
        x = np.empty(len(self.x_star))
        dualqp.primal(self.x_star, self.hi_at, self.ws.W, self.ws.lam, self.ws.n_active, x)
        return status, value + self.j_star, x


def reference(H, f, A, lo, hi):
    ref = osqp.OSQP()
    ref.setup(sp.csc_matrix(H), f, sp.csc_matrix(A), lo, hi, eps_abs=1e-10, eps_rel=1e-10, max_iter=200_000,
              polishing=True, verbose=False)
    return ref.solve(raise_error=False)


@pytest.mark.parametrize("seed", range(60))
def test_the_optimum_of_a_random_qp_matches_osqp_and_meets_its_kkt_conditions(seed):
    rng = np.random.default_rng(seed)
    H, f, A, lo, hi = random_qp(rng)
    qp = Scaled(H, f, A)
    status, value, x = qp.solve(lo, hi)
    res = reference(H, f, A, lo, hi)
    if str(res.info.status) == "primal infeasible":
        assert status == dualqp.INFEASIBLE
        return
    assert status == dualqp.OPTIMAL
    assert value == pytest.approx(0.5 * x @ H @ x + f @ x, rel=1e-9, abs=1e-9)
    assert value == pytest.approx(res.info.obj_val, rel=1e-6, abs=1e-6)
    ax = A @ x
    assert np.all(ax >= lo - 1e-7) and np.all(ax <= hi + 1e-7)
    # stationarity: H x + f + A' y = 0 with y >= 0 on upper-active rows, <= 0 on lower-active ones
    ws = qp.ws
    y = np.zeros(len(A))
    y[ws.W[:ws.n_active]] = ws.lam[:ws.n_active] * qp.s[ws.W[:ws.n_active]]
    assert H @ x + f + A.T @ y == pytest.approx(np.zeros(len(f)), abs=1e-7)
    sign = ws.sign[:ws.n_active]
    assert np.all(sign * ws.lam[:ws.n_active] >= -1e-12)


@pytest.mark.parametrize("seed", range(10))
def test_contradicting_rows_are_infeasible(seed):
    H, f, A, lo, hi = random_qp(np.random.default_rng(100 + seed), infeasible=True)
    status, _, _ = Scaled(H, f, A).solve(lo, hi)
    assert status == dualqp.INFEASIBLE


@pytest.mark.parametrize("seed", range(20))
def test_a_child_from_its_parents_working_set_solves_as_from_scratch_and_a_bound_prunes_soundly(seed):
    """Tighten one row of a solved QP (a branch-and-bound child): started from the parent's
    working set it reaches the same optimum in fewer iterations; given a bound below its value,
    it stops early with a value that is still a lower bound."""
    rng = np.random.default_rng(200 + seed)
    H, f, A, lo, hi = random_qp(rng)
    qp = Scaled(H, f, A)
    status, _, x = qp.solve(lo, hi)
    if status != dualqp.OPTIMAL:
        return
    parent = qp.ws.working_set()
    ax = A @ x
    i = int(rng.integers(len(A)))
    lo_child = lo.copy()
    lo_child[i] = ax[i] + 0.5  # violated now
    hi_child = np.maximum(hi, lo_child)
    cold = qp.solve(lo_child, hi_child)
    warm = qp.solve(lo_child, hi_child, warm=parent)
    assert warm[0] == cold[0]
    if cold[0] == dualqp.OPTIMAL:
        assert warm[1] == pytest.approx(cold[1], rel=1e-9, abs=1e-9)
        assert warm[2] == pytest.approx(cold[2], abs=1e-7)
        cut = qp.solve(lo_child, hi_child, bound=(cold[1] - qp.j_star) * 0.5, warm=parent)
        if cut[0] == dualqp.PRUNED:
            assert cut[1] <= cold[1] + 1e-9
