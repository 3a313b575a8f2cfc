"""The controller's model: the vehicle at its attitude-setpoint interface, linearized about hover.

State ``x`` = (pos_n, pos_e, pos_d, vel_n, vel_e, vel_d, roll, pitch), NED metres, m/s, radians.
Input ``u`` = (roll_cmd, pitch_cmd, thrust), radians and normalized thrust (1 = max_thrust_to_weight
x weight). Yaw is held at 0: the roll/pitch tilt the thrust in the NED frame directly.

Continuous time, small angles about hover (thrust = weight, level)::

    d pos/dt   = vel
    d vel_n/dt = -g pitch          - k vel_n
    d vel_e/dt =  g roll           - k vel_e
    d vel_d/dt =  g - g T thrust   - k vel_d        (T = max_thrust_to_weight)
    d roll/dt  = (roll_cmd - roll) / tau,  d pitch/dt = (pitch_cmd - pitch) / tau

with the drag ``k`` = A / m of the vehicle. Discretized exactly with a zero-order hold on ``u``:
``x+ = A x + B u + c``. Hover ``(x_ref, u_ref)`` is an equilibrium. An estimated
disturbance ``d`` (an acceleration, NED m/s^2: the wind felt through the drag, ``k w``, a thrust
offset) enters the velocities as a known input, ``x+ = A x + B u + c + Bd d`` (offset-free MPC).

The rotors make the lift follow the thrust command with a lag (``cmpc identify``: 21 ms). With
``thrust_delay_s`` = delta the model takes it as a delay: within each step the previous thrust holds
for delta, then the new one, ``x+ = A x + B u + B1 u_prev + c`` -- no new state, the previous input
the only memory (a first-order lag and a delay of its time constant agree at frequencies well below
1 / delta, which holds for everything a 10 Hz plan asks). Pure.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm

from fc.cmpc.config import CmpcConfig

STATE_NAMES = ("pos_n", "pos_e", "pos_d", "vel_n", "vel_e", "vel_d", "roll", "pitch")
INPUT_NAMES = ("roll_cmd", "pitch_cmd", "thrust")
NX, NU = len(STATE_NAMES), len(INPUT_NAMES)
POS = slice(0, 3)
THRUST = 2  # the input the rotors' lag delays


@dataclass(frozen=True)
class LinearModel:
    """``x+ = A x + B u + B1 u_prev + c (+ Bd d)`` at step ``dt``, with hover input and bounds (+-inf
    where unbounded); ``B1`` is zero without a thrust delay."""

    A: np.ndarray
    B: np.ndarray
    c: np.ndarray
    Bd: np.ndarray  # (NX, 3) how an acceleration held over a step moves the state
    B1: np.ndarray  # (NX, NU) the previous input's share of a step (the delayed thrust; zero without a delay)
    dt: float
    tau: float
    u_hover: np.ndarray
    x_min: np.ndarray
    x_max: np.ndarray
    u_min: np.ndarray
    u_max: np.ndarray

    def x_ref(self, goal_ned_m) -> np.ndarray:
        """The reference state: at the goal, at rest, level."""
        x = np.zeros(NX)
        x[POS] = goal_ned_m
        return x

    def reference(self, goal_ned_m, disturbance: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(x_ref, u_ref): the state and input that hold the goal at rest, level at hover without a
        disturbance; against one, tilted and throttled to cancel it (the steady state of offset-free
        MPC, so that the cost does not pull the vehicle off the goal to save the tilt it needs)."""
        x = self.x_ref(goal_ned_m)
        if disturbance is None:
            return x, self.u_hover.copy()
        # x = A x + (B + B1) u + c + Bd d at rest (the input held: u_prev = u): solve the velocity and
        # attitude rows for (roll, pitch, u)
        rows = slice(3, NX)
        lhs = np.hstack([(self.A - np.eye(NX))[rows, 6:], self.B[rows] + self.B1[rows]])
        rhs = -(self.A[rows] @ x - x[rows] + self.c[rows] + self.Bd[rows] @ disturbance)
        z = np.linalg.solve(lhs, rhs)
        x[6:] = z[:2]
        return x, z[2:]

    @property
    def delayed(self) -> bool:
        """The previous input acts within a step (a thrust delay)."""
        return bool(self.B1.any())

    def step(self, x: np.ndarray, u: np.ndarray, u_prev: np.ndarray | None = None) -> np.ndarray:
        """The next state; ``u_prev``: the input in force before ``u`` (a delayed model; None: hover)."""
        x_next = self.A @ x + self.B @ u + self.c
        if not self.delayed:
            return x_next
        return x_next + self.B1 @ (self.u_hover if u_prev is None else u_prev)

    def state_max(self, x0) -> np.ndarray:
        """``x_max`` for a plan from ``x0``: a vehicle already below the floor (D is the third
        component) may climb back but not go lower than it is, so its plan stays feasible."""
        x_max = self.x_max.copy()
        x_max[2] = max(x_max[2], float(x0[2]))
        return x_max

    def speed_bounds(self, level_vel: np.ndarray) -> np.ndarray:
        """(N, 2) the bound on |vel_n|, |vel_e| at steps 1..N for a plan whose response to level
        commands has the horizontal velocities ``level_vel`` (N, 2): the speed limit, or, where that
        response is faster, that response. Level commands meet it by definition (horizontal
        acceleration depends on the tilt, not the thrust), so it never rules out flying level; a
        vehicle over the limit may not speed up, and slows as drag leaves it."""
        return np.maximum(self.x_max[VEL_NE], np.abs(level_vel))

    @property
    def speed_limited(self) -> bool:
        return bool(np.isfinite(self.x_max[VEL_NE]).any())


VEL_NE = slice(3, 5)  # the velocities the speed limit bounds, north and east, each on its own


def continuous(cfg: CmpcConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(Ac, Bc, cc) of the continuous-time affine model."""
    g, k, tau = cfg.gravity_m_s2, cfg.linear_drag_per_mass_1_s, cfg.attitude_tau_s
    ac = np.zeros((NX, NX))
    bc = np.zeros((NX, NU))
    cc = np.zeros(NX)
    ac[0:3, 3:6] = np.eye(3)
    ac[3:6, 3:6] = -k * np.eye(3)
    ac[3, 7] = -g
    ac[4, 6] = g
    bc[5, 2] = -g * cfg.max_thrust_to_weight
    cc[5] = g
    ac[6, 6] = ac[7, 7] = -1.0 / tau
    bc[6, 0] = bc[7, 1] = 1.0 / tau
    return ac, bc, cc


def discretize(ac: np.ndarray, bc: np.ndarray, cc: np.ndarray, dt: float):
    """Exact zero-order-hold discretization of ``dx/dt = Ac x + Bc u + cc``."""
    n, m = bc.shape
    block = np.zeros((n + m + 1, n + m + 1))
    block[:n, :n] = ac
    block[:n, n:n + m] = bc
    block[:n, n + m] = cc
    e = expm(block * dt)
    return e[:n, :n], e[:n, n:n + m], e[:n, n + m]


def predict(cfg: CmpcConfig, x: np.ndarray, u: np.ndarray, delay_s: float,
            disturbance: np.ndarray | None = None) -> np.ndarray:
    """The state ``delay_s`` seconds ahead with input ``u`` (and the disturbance) held (exact,
    continuous model): the controller plans from where the vehicle will be when its command lands,
    not where it was seen."""
    if delay_s <= 0.0:
        return np.asarray(x, float).copy()
    ac, bc, cc = continuous(cfg)
    if disturbance is None:
        a, b, c = discretize(ac, bc, cc, delay_s)
        return a @ x + b @ u + c
    a, b, c = discretize(ac, np.hstack([bc, _disturbance_input()]), cc, delay_s)
    return a @ x + b @ np.concatenate([u, disturbance]) + c


def _disturbance_input() -> np.ndarray:
    bd = np.zeros((NX, 3))
    bd[3:6] = np.eye(3)  # an acceleration on each velocity
    return bd


def build_model(cfg: CmpcConfig) -> LinearModel:
    ac, bc, cc = continuous(cfg)
    inputs = np.hstack([bc, _disturbance_input()])
    delay = cfg.thrust_delay_s
    if delay > 0.0:  # the previous thrust for delay, then this step's: the two phases composed
        a1, b1, c1 = discretize(ac, inputs, cc, delay)
        a2, b2, c2 = discretize(ac, inputs, cc, cfg.dt_s - delay)
        a, c = a2 @ a1, a2 @ c1 + c2
        carried = a2 @ b1  # what each input does in the first phase, carried through the second
        b_all = b2 + carried  # the tilt commands and the disturbance act in both phases...
        b_all[:, THRUST] = b2[:, THRUST]  # ...this step's thrust only in the second,
        b_prev = np.zeros((NX, NU))
        b_prev[:, THRUST] = carried[:, THRUST]  # the previous one in the first
    else:
        a, b_all, c = discretize(ac, inputs, cc, cfg.dt_s)
        b_prev = np.zeros((NX, NU))
    b, bd = b_all[:, :NU], b_all[:, NU:]
    inf = np.inf
    tilt, tilt_cmd = cfg.tilt_max_rad, cfg.tilt_cmd_max_rad
    speed = cfg.max_speed_m_s if cfg.max_speed_m_s > 0.0 else inf
    return LinearModel(
        A=a, B=b, c=c, Bd=bd, B1=b_prev, dt=cfg.dt_s, tau=cfg.attitude_tau_s,
        u_hover=np.array([0.0, 0.0, cfg.hover_thrust]),
        x_min=np.array([-inf] * 3 + [-speed, -speed, -inf] + [-tilt, -tilt]),
        x_max=np.array([inf, inf, -cfg.min_altitude_m] + [speed, speed, inf] + [tilt, tilt]),  # D <= -altitude
        u_min=np.array([-tilt_cmd, -tilt_cmd, cfg.thrust_min]),
        u_max=np.array([tilt_cmd, tilt_cmd, cfg.thrust_max]),
    )
