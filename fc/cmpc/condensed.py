"""The CMPC as a condensed QP: the states eliminated, the inputs the only variables.

Every horizon h starts at the measured x_0 and shares u_0 (the paper's eq. 6), so with
U_h = (u_0, u_{h,1}, ..., u_{h,N-1}) its states are X_h = Phi x_0 + zeta + Gamma U_h (the exact
discrete model, t = 1..N; with a disturbance estimate d and a thrust delay also + D d + P u_prev,
u_prev the input in force before u_0). The variables are v = (u_0 | u_{0,1..N-1} | ... | u_{K-1,1..N-1}),
3 + 3 K (N - 1) numbers, and the QP of a tick is

    minimize 1/2 v'Hv + f'v + const   subject to   lo <= A v <= hi

with rows, in order:
  inputs      u_min <= v <= u_max (one row per variable)
  states      x_min <= x_{h,t} <= x_max for the components with a finite bound (down, then roll, pitch)
  obstacles   a . p_{k,t} for each obstacle horizon k, step t = 1..N and the 4 directions a of the
              L1 ball with a first component of +1: facet a of intruder j is the lower bound
              a . o_{j,t} + R_{j,t}, facet -a the upper bound a . o_{j,t} - R_{j,t}; intruders share
              the rows (the tightest bound holds), so their number does not change the layout.

H and A are the same every tick (:class:`CondensedLayout`, built once); x_0, the goal and the
intruders move f and the bounds only (:class:`TickQp`). A facet is switched on through the bounds,
so a branch-and-bound node is a bound change, and the Gram matrix A H^-1 A' that the dual
active-set solver (:mod:`fc.cmpc.dualqp`) works on is computed once. Positions are relative to the
ownship at x_0: the QP solves the same at any altitude and any distance from the field origin.

Cost: sum_h w_h [ sum_{t=1..N} |x_{h,t} - x_ref|_Q^2 + sum_{t=0..N-1} |u_{h,t} - u_ref|_R^2 ]. Pure.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla
from numba import njit

from fc.cmpc.model import NU, NX, POS, VEL_NE, LinearModel

FACETS = np.array(list(itertools.product((1.0, -1.0), repeat=3)))  # 8 sign vectors, NED order
N_FACETS = len(FACETS)
ROWS_PER_STEP = N_FACETS // 2  # facet f and facet 7 - f (= -a_f) share row min(f, 7 - f)
FACET_ROW = np.minimum(np.arange(N_FACETS), N_FACETS - 1 - np.arange(N_FACETS))
FACET_IS_LOWER = np.arange(N_FACETS) < ROWS_PER_STEP  # a_f . p >= rhs; else -a_f . p <= -rhs
_FACET_BITS = np.array([4, 2, 1], np.int64)  # a facet's index: north bit 4, east bit 2, down bit 1
HESSIAN_RIDGE = 1e-9  # added to H (relative to its largest diagonal) when a zero weight leaves it singular


def facet_of(offset: np.ndarray) -> np.ndarray:
    """Index of the facet whose half-space contains ``offset`` deepest (sign pattern; 0 -> +1).
    Works on (..., 3) arrays."""
    return (np.asarray(offset) < 0) @ _FACET_BITS  # True where the facet's sign is -1


class CondensedLayout:
    """The constant part of the QP for K horizons of N steps (any number of intruders).

    Args:
        model: the discrete model.
        n_horizons: K.
        steps: N.
        obstacle_horizons: which horizons (indices) avoid the intruders.
        weights: w_h per horizon.
        q_diag, r_diag: state and input weights.
    """

    def __init__(self, model: LinearModel, n_horizons: int, steps: int, obstacle_horizons: tuple[int, ...],
                 weights: tuple[float, ...], q_diag, r_diag):
        K, N = n_horizons, steps
        self.model, self.K, self.N = model, K, N
        self.obstacle_horizons = tuple(obstacle_horizons)
        self.weights = np.asarray(weights, float)
        self.Q, self.R = np.diag(q_diag), np.diag(r_diag)
        self.n = NU + K * (N - 1) * NU
        powers = [np.eye(NX)]
        for _ in range(N):
            powers.append(model.A @ powers[-1])
        gamma = np.zeros((N * NX, N * NU))
        self.phi = np.zeros((N * NX, NX))
        self.zeta = np.zeros(N * NX)
        drift = np.zeros(NX)
        for t in range(1, N + 1):
            self.phi[(t - 1) * NX:t * NX] = powers[t]
            drift = model.A @ drift + model.c
            self.zeta[(t - 1) * NX:t * NX] = drift
            for s in range(t):
                gamma[(t - 1) * NX:t * NX, s * NU:(s + 1) * NU] = powers[t - 1 - s] @ model.B
                if s < t - 1 and model.delayed:  # u_s holds (its delayed thrust) into step s + 1 as well
                    gamma[(t - 1) * NX:t * NX, s * NU:(s + 1) * NU] += powers[t - 2 - s] @ model.B1
        # E_h picks U_h out of v; S_h = Gamma E_h maps v to the states of horizon h
        self.E, self.S = [], []
        for h in range(K):
            e = np.zeros((N * NU, self.n))
            e[0:NU, 0:NU] = np.eye(NU)
            start = self.input_index(h, 1)
            e[NU:, start:start + (N - 1) * NU] = np.eye((N - 1) * NU)
            self.E.append(e)
            self.S.append(gamma @ e)
        q_bar, r_bar = np.tile(np.diag(self.Q), N), np.tile(np.diag(self.R), N)  # diagonals
        H = sum(2.0 * w * (s.T @ (q_bar[:, None] * s) + e.T @ (r_bar[:, None] * e))
                for w, s, e in zip(self.weights, self.S, self.E, strict=True))
        self._q_bar, self._r_bar = q_bar, r_bar
        H = 0.5 * (H + H.T)
        try:
            self._chol = sla.cho_factor(H, lower=True)
        except np.linalg.LinAlgError:  # an input or horizon without cost: make it the least-norm choice
            H = H + HESSIAN_RIDGE * max(float(np.max(np.diag(H))), 1.0) * np.eye(self.n)
            self._chol = sla.cho_factor(H, lower=True)
        self.H = H
        # bounded state components, the floor (down) first: their rows come in blocks of one component
        # (every horizon and step), so that the blocks that cannot bind this tick (tilt, usually) trail
        bounded = np.nonzero(np.isfinite(model.x_min) | np.isfinite(model.x_max))[0]
        self.bounded_states = np.array(sorted(bounded, key=lambda i: (i != 2, i)))
        nb = len(self.bounded_states)
        self.row_states = self.n
        self.row_obs = self.n + K * N * nb
        k_obs = len(self.obstacle_horizons)
        self.m = self.row_obs + k_obs * N * ROWS_PER_STEP
        a = np.zeros((self.m, self.n))
        a[:self.n, :self.n] = np.eye(self.n)
        states = np.stack([s.reshape(N, NX, self.n)[:, self.bounded_states, :] for s in self.S])  # (K, N, nb, n)
        a[self.row_states:self.row_obs] = states.transpose(2, 0, 1, 3).reshape(nb * K * N, self.n)
        # positions of the obstacle horizons, (K_obs * N * 3, n), and the obstacle rows
        self.spos = np.zeros((k_obs * N * 3, self.n))
        for k, h in enumerate(self.obstacle_horizons):
            sp = self.S[h].reshape(N, NX, self.n)[:, POS, :]
            self.spos[k * N * 3:(k + 1) * N * 3] = sp.reshape(N * 3, self.n)
            rows = np.einsum("ad,tdn->tan", FACETS[:ROWS_PER_STEP], sp).reshape(N * ROWS_PER_STEP, self.n)
            a[self.row_obs + k * N * ROWS_PER_STEP:self.row_obs + (k + 1) * N * ROWS_PER_STEP] = rows
        self.A = a
        # each state row's range over the input box (u_min <= v <= u_max), before the free response:
        # a row whose whole range lies within its bounds cannot bind (tilt, with |tilt cmd| <= tilt max)
        states = a[self.row_states:self.row_obs]
        u_lo, u_hi = np.tile(model.u_min, self.n // NU), np.tile(model.u_max, self.n // NU)
        self._state_reach = (np.minimum(states * u_lo, states * u_hi).sum(axis=1),
                             np.maximum(states * u_lo, states * u_hi).sum(axis=1))
        self._lo0, self._hi0 = np.full(self.m, -np.inf), np.full(self.m, np.inf)  # the inputs' box; no other row
        self._lo0[:self.n], self._hi0[:self.n] = u_lo, u_hi
        hi_a = sla.cho_solve(self._chol, a.T).T                      # (m, n): rows of A H^-1
        gram = hi_a @ a.T
        self.scale = 1.0 / np.sqrt(np.diag(gram))                     # rows scaled to G_ii = 1
        self.G = np.ascontiguousarray(gram * self.scale[:, None] * self.scale[None, :])
        self.hi_at = np.ascontiguousarray(hi_a * self.scale[:, None])  # x = x* - hi_at[W]' lam
        self.pos_of_row = np.ascontiguousarray(self.hi_at @ self.spos.T)  # p = p* - pos_of_row[W]' lam
        # A tick's data is affine in w = (x_0, x_ref, u_ref, 1): every horizon starts at x_0 and tracks
        # the same reference, so f = f_x dx - f_u u_bar with dx = Phi x_0 + zeta - (x_ref per step) and
        # u_bar = (u_ref per step). The maps below are small (20 columns): a tick reads them, not the
        # large matrices (~2 MB, out of the cache by the next tick in a flight's loop).
        f_x = sum(2.0 * w * s.T * q_bar[None, :] for w, s in zip(self.weights, self.S, strict=True))
        f_u = sum(2.0 * w * e.T * r_bar[None, :] for w, e in zip(self.weights, self.E, strict=True))
        tile_x, tile_u = np.tile(np.eye(NX), (N, 1)), np.tile(np.eye(NU), (N, 1))
        free_of_w = np.hstack([self.phi, np.zeros((N * NX, NX + NU)), self.zeta[:, None]])  # Phi x_0 + zeta
        dx_of_w = free_of_w - np.hstack([np.zeros((N * NX, NX)), tile_x, np.zeros((N * NX, NU + 1))])
        ubar_of_w = np.hstack([np.zeros((N * NU, 2 * NX)), tile_u, np.zeros((N * NU, 1))])
        f_of_w = f_x @ dx_of_w - f_u @ ubar_of_w

        def stacked(free, dx, ubar, f):
            x_star = -sla.cho_solve(self._chol, f)
            return {"free": free, "dx": dx, "ubar": ubar, "f": f, "x_star": x_star,
                    "d": (a @ x_star) * self.scale[:, None],
                    "p_star": self.spos @ x_star  # + the free response's positions, once per obstacle horizon
                    + np.tile(free.reshape(N, NX, -1)[:, POS].reshape(N * 3, -1), (k_obs, 1))}

        maps = stacked(free_of_w, dx_of_w, ubar_of_w, f_of_w)
        # one product a tick: the maps stacked, each a slice of the result
        self._maps = np.ascontiguousarray(np.vstack(list(maps.values())))
        ends = np.cumsum([len(v) for v in maps.values()])
        self._slices = {k: slice(e - len(v), e) for (k, v), e in zip(maps.items(), ends, strict=True)}
        # the same for a disturbance d held over the horizon (an acceleration): it moves the free
        # response by sum_s A^(t-1-s) Bd d, and everything that follows from it, added when one is given
        free_of_d = np.zeros((N * NX, 3))
        acc = np.zeros((NX, 3))
        for t in range(1, N + 1):
            acc = model.A @ acc + model.Bd
            free_of_d[(t - 1) * NX:t * NX] = acc
        self._maps_d = np.ascontiguousarray(np.vstack(list(stacked(free_of_d, free_of_d, np.zeros((N * NU, 3)),
                                                                   f_x @ free_of_d).values())))
        # and for the input in force before u_0, whose delayed thrust acts in the first step
        free_of_u = np.zeros((N * NX, NU))
        free_of_u[:NX] = model.B1
        for t in range(2, N + 1):
            free_of_u[(t - 1) * NX:t * NX] = model.A @ free_of_u[(t - 2) * NX:(t - 1) * NX]
        self._maps_u = np.ascontiguousarray(np.vstack(list(stacked(free_of_u, free_of_u, np.zeros((N * NU, NU)),
                                                                   f_x @ free_of_u).values())))
        self._x_min = np.tile(model.x_min, (N, 1))  # (N, NX): steps 1..N
        self._x_max = np.tile(model.x_max, (N, 1))

    def input_index(self, h: int, t: int) -> int:
        """First index of u_{h,t} in v (t = 0 is shared by every horizon)."""
        return 0 if t == 0 else NU + h * (self.N - 1) * NU + (t - 1) * NU

    def trajectories(self, v: np.ndarray, x0: np.ndarray, disturbance: np.ndarray | None = None,
                     u_prev: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """States (K, N+1, NX) including ``x0`` and inputs (K, N, NU) of the plan ``v`` from ``x0``
        (the model stepped forward: the same states as the QP's ``S_h v`` plus its free response,
        reading less); ``u_prev``: the input in force before ``u_0`` (a delayed model only; None:
        hover)."""
        us = np.empty((self.K, self.N, NU))
        for h in range(self.K):
            us[h, 0] = v[0:NU]
            start = self.input_index(h, 1)
            us[h, 1:] = v[start:start + (self.N - 1) * NU].reshape(self.N - 1, NU)
        m = self.model
        c = m.c if disturbance is None else m.c + m.Bd @ disturbance
        return _rollout(m.A, m.B, m.B1, c, np.asarray(x0, float), us, self._u_prev(u_prev)), us

    def _u_prev(self, u_prev: np.ndarray | None) -> np.ndarray:
        return self.model.u_hover.copy() if u_prev is None else np.asarray(u_prev, float)

    def tick(self, x0_rel: np.ndarray, x_ref_rel: np.ndarray, u_ref: np.ndarray, floor_rel: float,
             predictions: np.ndarray, radii: np.ndarray, origin: np.ndarray, r0: np.ndarray,
             margin: np.ndarray, disturbance: np.ndarray | None = None, u_prev: np.ndarray | None = None) -> TickQp:
        """The QP of one tick, in the frame of the ownship (positions relative to it).

        Args:
            x0_rel: measured state with a zero position (NX).
            x_ref_rel: reference state (NX), u_ref: reference input (NU).
            floor_rel: the highest down coordinate allowed (the floor), relative.
            predictions: (K_obs, n, N+1, 3) intruder positions along each obstacle horizon, relative.
            radii: (n, N+1) the whole right-hand side R_t of every intruder's L1 constraint.
            origin: (3,) NED position of the frame's origin (the ownship at x_0).
            r0, margin: (n,) each intruder's collision radius and the margin added to it.
            disturbance: (3,) an acceleration (NED m/s^2) held over the horizon, or None.
            u_prev: (3,) the input in force before u_0, for a delayed model (None: hover).
        """
        N, m, at = self.N, self.model, self._slices
        w = np.concatenate([x0_rel, x_ref_rel, u_ref, [1.0]])
        maps = self._maps @ w
        if disturbance is not None:
            maps += self._maps_d @ disturbance
        if m.delayed:
            u_prev = self._u_prev(u_prev)
            maps += self._maps_u @ u_prev
        free_steps = maps[at["free"]].reshape(N, NX)
        dx, u_bar = maps[at["dx"]], maps[at["ubar"]]
        f, x_star = maps[at["f"]], maps[at["x_star"]]
        const = float(self.weights.sum() * (dx @ (self._q_bar * dx) + u_bar @ (self._r_bar * u_bar)))
        lo, hi = self._lo0.copy(), self._hi0.copy()
        x_min, x_max = self._x_min.copy(), self._x_max.copy()
        x_max[:, 2] = floor_rel
        speed = None
        if m.speed_limited:
            speed = m.speed_bounds(free_steps[:, VEL_NE])  # level commands: zero tilt, any thrust
            x_min[:, VEL_NE], x_max[:, VEL_NE] = -speed, speed
        bs, nb = self.bounded_states, len(self.bounded_states)
        states = slice(self.row_states, self.row_obs)
        shape = (nb, self.K, N)  # every horizon starts at x_0: the same free response
        lo_s = np.broadcast_to((x_min[:, bs] - free_steps[:, bs]).T[:, None, :], shape).ravel()
        hi_s = np.broadcast_to((x_max[:, bs] - free_steps[:, bs]).T[:, None, :], shape).ravel()
        cannot_bind = (self._state_reach[0] >= lo_s) & (self._state_reach[1] <= hi_s)
        lo[states] = np.where(cannot_bind, -np.inf, lo_s)
        hi[states] = np.where(cannot_bind, np.inf, hi_s)
        # the row values are computed densely up to the last state block that can bind, beyond it
        # only for the rows switched on (the obstacle rows of fixed facets, mostly)
        live_blocks = np.flatnonzero(~cannot_bind.reshape(nb, -1).all(axis=1))
        dense_end = self.row_states + (int(live_blocks[-1]) + 1) * self.K * N if live_blocks.size else self.row_states
        k_obs, n = predictions.shape[:2]
        if k_obs and n:
            # rhs[k, j, t-1, f] = a_f . o_{k,j,t} + R_{j,t}, and what it asks of a_f . (S v)
            rhs = np.einsum("kjtd,fd->kjtf", predictions[:, :, 1:], FACETS) + radii[None, :, 1:, None]
            rhs_v = np.ascontiguousarray(rhs - np.einsum("td,fd->tf", free_steps[:, POS], FACETS)[None, None])
            implied = implied_regions(predictions[:, :, 1:], radii[:, 1:])
        else:
            rhs = rhs_v = np.zeros((k_obs, n, N, N_FACETS))
            implied = np.zeros((k_obs, n, N), bool)
        return TickQp(self, f, const, x_star, float(0.5 * f @ x_star), lo * self.scale, hi * self.scale,
                      maps[at["d"]], predictions, radii, rhs, rhs_v, maps[at["p_star"]],
                      x0_rel, n, x_ref_rel, u_ref, floor_rel, origin, r0, margin, implied, dense_end, speed,
                      disturbance, u_prev)


@dataclass(frozen=True)
class TickQp:
    """The QP of one tick: cost terms, bounds without obstacles and the obstacle data.

    Bounds and ``d`` are in the layout's scaled row units; positions relative to the ownship.
    The value of a plan v is ``1/2 v'Hv + f'v + const``; at the unconstrained optimum x* it is
    ``j_star + const``, and the dual solver reports values relative to ``j_star``.
    """

    layout: CondensedLayout
    f: np.ndarray            # (n,)
    const: float
    x_star: np.ndarray       # (n,) the unconstrained optimum
    j_star: float            # 1/2 x*'Hx* + f'x*
    lo: np.ndarray           # (m,) scaled, no obstacle row switched on
    hi: np.ndarray
    d: np.ndarray            # (m,) scaled row values at x*
    predictions: np.ndarray  # (K_obs, n, N+1, 3)
    radii: np.ndarray        # (n, N+1)
    rhs: np.ndarray          # (K_obs, n, N, 8): a_f . o + R
    rhs_v: np.ndarray        # (K_obs, n, N, 8): what facet f asks of a_f . (S v), before scaling
    p_star: np.ndarray       # (K_obs * N * 3,) obstacle-horizon positions at x*
    x0: np.ndarray           # (NX,) relative
    n_intruders: int
    x_ref: np.ndarray        # (NX,) relative
    u_ref: np.ndarray        # (NU,)
    floor: float             # the highest down coordinate allowed, relative
    origin: np.ndarray       # (3,) NED position of the frame's origin: the ownship at x_0
    r0: np.ndarray           # (n,) collision radius (ownship + intruder)
    margin: np.ndarray       # (n,) the constant the radii add to r0 gamma^t (the growth with uncertainty beside)
    implied: np.ndarray      # (K_obs, n, N) bool: the step's region lies inside another intruder's
    dense_end: int           # rows before this are evaluated densely by the solver, the rest if bounded
    speed: np.ndarray | None = None  # (N, 2) the bound on |vel_n|, |vel_e| at steps 1..N (None: no limit)
    disturbance: np.ndarray | None = None  # (3,) the acceleration the plan expects (None: none)
    u_prev: np.ndarray | None = None       # (3,) the input in force before u_0 (read by a delayed model; None:
                                           # hover)

    def bounds(self, facets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Scaled (lo, hi) with ``facets`` (K_obs, n, N; -1 = free) switched on."""
        lo, hi = self.lo.copy(), self.hi.copy()
        obstacle_bounds(self.lo, self.hi, self.layout.scale, facets, self.rhs_v, self.layout.row_obs, lo, hi)
        return lo, hi

    def positions(self, v: np.ndarray) -> np.ndarray:
        """(K_obs, N, 3) positions of the obstacle horizons along the plan ``v``."""
        lay = self.layout
        return (lay.spos @ (v - self.x_star)).reshape(-1, lay.N, 3) + self.p_star.reshape(-1, lay.N, 3)

    def settled_facets(self, positions: np.ndarray) -> np.ndarray:
        """The facet each step of ``positions`` lies deepest in, per intruder."""
        return facet_of(positions[:, None, :, :] - self.predictions[:, :, 1:])

    def margins(self, positions: np.ndarray, facets: np.ndarray) -> np.ndarray:
        """a_f . p - (a_f . o + R) for every fixed facet (metres; >= 0 means met)."""
        on = facets >= 0
        k, j, t = np.nonzero(on)
        f = facets[on]
        return np.einsum("id,id->i", FACETS[f], positions[k, t]) - self.rhs[k, j, t, f]


@njit(cache=True)
def _rollout(A, B, B1, c, x0, us, u_prev):
    """x_{t+1} = A x_t + B u_t + B1 u_{t-1} + c for every horizon (u_{-1} = u_prev; B1 = 0: no delay,
    each state exactly A x + B u + c)."""
    K, N, nu = us.shape
    nx = x0.shape[0]
    xs = np.empty((K, N + 1, nx))
    for h in range(K):
        xs[h, 0] = x0
        for t in range(N):
            for i in range(nx):
                acc = c[i]
                for j in range(nx):
                    acc += A[i, j] * xs[h, t, j]
                for j in range(nu):
                    acc += B[i, j] * us[h, t, j] + B1[i, j] * (us[h, t - 1, j] if t > 0 else u_prev[j])
                xs[h, t + 1, i] = acc
    return xs


@njit(cache=True)
def obstacle_bounds(base_lo, base_hi, scale, facets, rhs_v, row_obs, lo, hi):
    """lo/hi = the base bounds with every fixed facet's bound (the tightest per shared row)."""
    for i in range(base_lo.shape[0]):
        lo[i], hi[i] = base_lo[i], base_hi[i]
    k_obs, n, N = facets.shape
    for k in range(k_obs):
        for j in range(n):
            for t in range(N):
                f = facets[k, j, t]
                if f < 0:
                    continue
                row = row_obs + (k * N + t) * 4 + min(f, 7 - f)
                if f < 4:
                    lo[row] = max(lo[row], rhs_v[k, j, t, f] * scale[row])
                else:
                    hi[row] = min(hi[row], -rhs_v[k, j, t, f] * scale[row])


def implied_regions(centres: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """(K_obs, n, N) True where intruder j's region at step t lies inside another's, so that
    keeping out of that one keeps out of it: ``|o_j - o_i|_1 + R_j <= R_i`` (of two equal regions,
    the later one). Ballistic intruders all end at the ownship's position; their regions then
    coincide, and branching on each of them would only repeat the same choice.

    Args:
        centres: (K_obs, n, N, 3) predicted positions; radii: (n, N).
    """
    k_obs, n, N, _ = centres.shape
    out = np.zeros((k_obs, n, N), bool)
    for j in range(n):
        for i in range(n):
            if i == j:
                continue
            apart = np.abs(centres[:, j] - centres[:, i]).sum(axis=-1)  # (K_obs, N)
            slack = radii[i][None, :] - radii[j][None, :] - apart
            out[:, j] |= (slack > 1e-12) | ((slack >= -1e-12) & (i < j))
    return out


def reachability_margin(model: LinearModel) -> float:
    """Width, along the worst facet normal, of the positions one step of any input can reach: the
    paper's III-C check keeps that whole set outside the avoidance region (added to the margin)."""
    bp = model.B[POS]
    span = model.u_max - model.u_min
    return float(max(np.abs(a @ bp) @ span for a in FACETS))


def radii(r0: np.ndarray, margin: np.ndarray, gamma: float, dt: float, steps: int) -> np.ndarray:
    """(n, N+1): R_t = r0 gamma^t + margin, t in the unit ``dt`` gives (seconds: dt; steps: 1)."""
    t = np.arange(steps + 1) * dt
    return np.asarray(r0)[:, None] * gamma ** t[None, :] + np.asarray(margin)[:, None]


