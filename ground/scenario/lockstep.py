"""`cmpc scenario run --mode fast`: one process, lockstep, faster than real time.

The same code the processes run, only without the transport: the vehicle and its autopilot of
`cmpc sitl` (physics at 400 Hz, commander at 50 Hz), the traffic of `cmpc traffic` (50 Hz, each
report encoded and decoded as on Zenoh, into the track table of `cmpc fc`; reported at their start
before t = 0, as `cmpc traffic --start-at` does), and the control tick of
`cmpc fc` (:class:`fc.core.ControlCore`, 10 Hz) whose attitude command reaches the autopilot as
MAVSDK would send it (3-2-1 Euler -> quaternion, thrust rescaled by MPC_THR_HOVER).

Deterministic: time is the simulated clock, and nothing depends on the machine's speed (no
solve deadline and no wall-time budget for the search: the exact solver certifies every tick).
"""

from __future__ import annotations

import dataclasses
import math
import time
import types
from dataclasses import dataclass

import numpy as np

from broadcast import adsb, wire
from fc.cmpc.config import CmpcConfig, load_cmpc_config
from fc.core import AttitudeCommand, ControlCore, measured_state
from fc.frames import Origin
from fc.tracks import Track, TrackTable
from ground.scenario.metrics import Trajectory, goal_held_since
from ground.scenario.spec import OWN_ID, Scenario, ScenarioError, Variant
from ground.traffic.sim import LEAD_IN_S, STEP_S, TrafficSim, encode_report
from sitl import traffic_avoidance as daa
from sitl.autopilot import Autopilot, Mode
from sitl.config import FieldOrigin, VehicleConfig, load_vehicle_config
from sitl.vehicle import Vehicle

NS = "lockstep"
CONTROL_PERIOD_S = 0.1
ORACLE_ROUNDS = 3        # the oracle re-predicts a pursuer against its own plan at most this often a tick
ORACLE_SETTLED_M = 0.01  # ... and stops once the predicted path moves less than this


@dataclass
class FastRun:
    trajectory: Trajectory
    wall_s: float             # wall time of the flight loop
    sim_s: float              # simulated time it flew (the lead-in included)
    avoidance_actions: int = 0  # what the vehicle's own traffic avoidance did (its mode changes, escapes)

    @property
    def real_time_factor(self) -> float:
        return self.sim_s / self.wall_s if self.wall_s > 0 else math.inf


def run_fast(scn: Scenario, variant: Variant, *, vehicle_cfg: VehicleConfig | None = None,
             cmpc_cfg: CmpcConfig | None = None, origin: Origin | None = None, seed: int = 0,
             solver: str | None = None, progress=None, on_tick=None, oracle: bool = False,
             autopilot_params: dict | None = None) -> FastRun:
    """Fly ``scn`` with ``variant`` in lockstep; ``progress(fraction)`` is called now and then,
    ``on_tick(tick)`` with every controller tick (:class:`fc.core.Tick`). ``solver``: ``exact`` or
    ``fast`` (default: the configuration's). ``oracle``: the controller is handed the truth instead
    of its track table (:func:`true_tracks`), for the perfect-information bound.
    ``autopilot_params``: no offboard controller; the vehicle, these parameters set (as over
    MAVLink), flies to the goal itself (a go-to at t = 0) and hears the traffic as ADS-B through its
    receiver (every report passed on, as ``cmpc sitl --adsb --adsb-rate 10`` does), for its own
    traffic avoidance (:mod:`sitl.traffic_avoidance`)."""
    if scn.fleet:
        raise ScenarioError(f"{scn.name}: several ownships: flown by ground.scenario.fleet")
    vcfg = vehicle_cfg or load_vehicle_config()
    if seed:
        vcfg = dataclasses.replace(vcfg, noise=dataclasses.replace(vcfg.noise, seed=vcfg.noise.seed + seed))
    cfg = cmpc_cfg or load_cmpc_config()
    origin = origin or Origin.load()
    vehicle = Vehicle(vcfg, scn.start_ned_m, airborne=True)
    vehicle.warm_up()
    autopilot = Autopilot(vehicle)
    autonomous = autopilot_params is not None
    for name, value in (autopilot_params or {}).items():
        vehicle.set_param(name, value)
    core = ControlCore(cfg, variant.controller, variant.contingencies, deadline_ms=None, solver=solver,
                       vehicle_hover_thrust=vehicle.params["MPC_THR_HOVER"])
    tracks = TrackTable(origin, own_id=OWN_ID, tracker=cfg.tracker_config())
    aircraft = scn.aircraft()
    # No warm-up: nothing waits on a lockstep tick, and a workspace built when first needed solves as
    # a warmed one does. A controller that holds no intruder (none) is not handed the reports.
    hears = bool(core.controller.solver.obstacle_horizons) and not (oracle or autonomous)
    field = FieldOrigin(origin.lat_deg, origin.lon_deg, origin.alt_m)
    for a in aircraft if seed else ():  # a seed moves every intruder's noise and drops together
        a.broadcast.rng = np.random.default_rng(a.broadcast.rng.integers(2**32) + seed)
    traffic = TrafficSim(aircraft)

    def command(t_us: int, c: AttitudeCommand) -> None:
        autopilot.offboard_attitude(t_us, c.quaternion(), c.thrust)

    if not autonomous:  # the fc's start-up: a first setpoint, then OFFBOARD
        command(0, core.command(core.model.u_hover))
        main, sub = Mode.OFFBOARD.value
        autopilot.set_mode(0, main, sub)
    physics_per_step = physics_steps(vcfg)
    steps_per_tick = round(CONTROL_PERIOD_S / STEP_S)
    n_steps = int(round(scn.duration_s / STEP_S))
    rec = Recorder([a.intruder.id for a in aircraft], [a.intruder.radius_m for a in aircraft], n_steps + 1)
    targets: dict[str, np.ndarray] = {}
    wall0 = time.perf_counter()
    # As over the processes, the ownship holds its start under the controller while the intruders
    # are reported waiting at theirs (the lead-in of `cmpc traffic --start-at`), then both go at
    # t = 0. Times: the vehicle's clock (from the lead-in's start) stamps the tracks; t_s is t.
    lead_in = round(LEAD_IN_S / STEP_S)
    tick = None
    for k in range(-lead_in, n_steps + 1):
        t_s, t_us = k * STEP_S, vehicle.clock.t_us
        goal = scn.goal_ned_m if k >= 0 else scn.start_ned_m
        truth = [(a.intruder.pos.copy(), a.intruder.vel.copy()) for a in aircraft]
        if autonomous and k % steps_per_tick == 0:
            if k == 0 and autopilot.mode is Mode.HOLD and not autopilot.avoiding:  # unless it avoids already
                autopilot.goto(t_us, scn.goal_ned_m)
            targets[OWN_ID] = vehicle.measure().pos_ned_m  # its broadcast, for pursuers
        elif k % steps_per_tick == 0:
            s = vehicle.measure()
            measured = measured_state(s.pos_ned_m, s.vel_ned_m_s, s.euler_rad)
            seen = true_tracks(traffic, t_s, t_us, measured, goal, tick, core) if oracle else tracks.snapshot(t_us)
            tick = core.tick(measured, goal, seen, at_us=t_us)
            command(t_us, tick.command)
            if on_tick is not None:
                on_tick(tick)
            targets[OWN_ID] = tick.x0[:3].copy()  # our broadcast, for pursuers
        if k >= 0:
            rec.add(t_s, vehicle.position, vehicle.velocity, goal, truth,
                    tick if k % steps_per_tick == 0 and not autonomous else None, core.u_applied, autopilot.mode.name)
            if scn.stop_when_goal_held_s is not None and k % steps_per_tick == 0:
                held = goal_held_since(rec.trajectory())
                if held is not None and t_s - held >= scn.stop_when_goal_held_s:
                    break
        if k == n_steps:
            break
        for a, pos, vel, age_s in traffic.step(t_s, targets):  # reports at t, then intruders advance
            if hears:  # stamped when measured, as the broadcaster knows
                tracks.offer(*encode_report(a, pos, vel, t_us - round(age_s * 1e6), origin, NS), t_us)
            elif autonomous:  # ADS-B: no time stamp of its own, heard now
                autopilot.hear_traffic(as_adsb(encode_report(a, pos, vel, t_us, origin, NS)[1], field, t_us))
        vehicle.step(physics_per_step)
        autopilot.update(vehicle.clock.t_us)
        if progress is not None and k % 50 == 0 and k >= 0:
            progress(k / n_steps)
    wall = time.perf_counter() - wall0
    traj = rec.trajectory()
    return FastRun(traj, wall, float(traj.t_s[-1]) + lead_in * STEP_S, autopilot.avoidance_actions)


def as_adsb(payload: bytes, field: FieldOrigin, t_us: int) -> daa.Traffic:
    """A traffic report as the vehicle's receiver passes it on, ADSB_VEHICLE's units and all."""
    state = wire.decode_traffic(payload)
    report = adsb.report_from_message(types.SimpleNamespace(**adsb.message_fields(state)))
    return daa.heard(report, state.id, field, t_us)


def true_tracks(traffic: TrafficSim, t_s: float, t_us: int, measured: np.ndarray, goal, last,
                core: ControlCore) -> list[Track]:
    """What the oracle is handed instead of reports: every aircraft's true state now and its true
    future over the horizon (no noise, latency or drops). A scripted intruder's future is flown
    forward by its own behaviour. A pursuer's depends on the ownship's: it is flown by its true
    guidance law and limits against the ownship's plan -- the horizon that holds the intruders, the
    way out the ownship would fly -- first the last tick's (a step on), then this tick's own plan
    against that prediction, up to :data:`ORACLE_ROUNDS` times or until the path settles (1 cm)."""
    cfg = core.cfg
    own = measured[:3]
    held = core.controller.solver.obstacle_horizons

    def path_of(plan, skip: int) -> np.ndarray:
        if plan is None or not plan.horizons or not held:
            return np.repeat(own[None, :], 2, axis=0)
        return np.vstack([own, plan.horizons[held[-1]].x[1 + skip:, :3]])

    def tracks_of(path, known=None) -> list[Track]:
        futures = traffic.futures(t_s, cfg.horizon_steps, cfg.dt_s, path, pursuers_only=known is not None)
        if known is not None:  # the scripted ones do not depend on our plan
            futures = [f if f is not None else k.future for f, k in zip(futures, known, strict=True)]
        return [Track(a.intruder.id, t_us, t_us, a.intruder.pos.copy(), a.intruder.vel.copy(), a.intruder.radius_m,
                      None, "truth", f) for a, f in zip(traffic.aircraft, futures, strict=True)]

    made_last_tick = last is not None and last.decision.fallback in (None, "recovery")
    out = tracks_of(path_of(last.decision.plan if made_last_tick else None, 1))
    if not traffic.target_ids:
        return out
    for _ in range(ORACLE_ROUNDS):
        plan = core.trial(measured, goal, out, at_us=t_us)
        if not plan.found:
            break
        again = tracks_of(path_of(plan, 0), out)
        settled = all(np.abs(a.future - b.future).max() < ORACLE_SETTLED_M for a, b in zip(out, again, strict=True))
        out = again
        if settled:
            break
    return out


def physics_steps(vcfg: VehicleConfig) -> int:
    """Physics steps per lockstep step (the traffic's 50 Hz); the rate must be a multiple of it."""
    n = round(vcfg.simulation.physics_rate_hz * STEP_S)
    if abs(n - vcfg.simulation.physics_rate_hz * STEP_S) > 1e-9:
        raise ScenarioError(f"lockstep needs a physics rate that is a multiple of {1 / STEP_S:g} Hz, "
                            f"got {vcfg.simulation.physics_rate_hz}")
    return n


class Recorder:
    """Samples into preallocated arrays (one row per 50 Hz step)."""

    def __init__(self, ids: list[str], radii: list[float], capacity: int):
        m = len(ids)
        self.ids, self.radii, self.n = ids, np.array(radii, float), 0
        self.t = np.zeros(capacity)
        self.pos, self.vel, self.goal, self.u = (np.zeros((capacity, 3)) for _ in range(4))
        self.ipos, self.ivel = np.zeros((capacity, m, 3)), np.zeros((capacity, m, 3))
        self.tick = np.zeros(capacity, bool)
        self.solve = np.full(capacity, math.nan)
        self.gap = np.full(capacity, math.nan)
        self.nodes = np.full(capacity, math.nan)
        self.status: list[str] = []
        self.fallback: list[str] = []
        self.mode: list[str] = []

    def add(self, t_s, pos, vel, goal, truth, tick, u, mode: str) -> None:
        k = self.n
        self.t[k], self.pos[k], self.vel[k], self.goal[k], self.u[k] = t_s, pos, vel, goal, u
        for m, (p, v) in enumerate(truth):
            self.ipos[k, m], self.ivel[k, m] = p, v
        if tick is not None:
            self.tick[k] = True
            stats = tick.decision.plan.stats
            self.solve[k] = stats.solve_ms
            self.nodes[k] = stats.nodes
            if tick.decision.fallback is None and stats.gap is not None:
                self.gap[k] = stats.gap
        self.status.append(tick.decision.plan.status if tick else "")
        self.fallback.append((tick.decision.fallback or "") if tick else "")
        self.mode.append(mode)
        self.n += 1

    def trajectory(self) -> Trajectory:
        n = self.n
        return Trajectory(t_s=self.t[:n], own_pos=self.pos[:n], own_vel=self.vel[:n], goal=self.goal[:n],
                          intruder_ids=list(self.ids), intruder_radius_m=self.radii, intruder_pos=self.ipos[:n],
                          intruder_vel=self.ivel[:n], tick=self.tick[:n], u=self.u[:n], solve_ms=self.solve[:n],
                          status=self.status[:n], fallback=self.fallback[:n], mode=self.mode[:n], gap=self.gap[:n],
                          nodes=self.nodes[:n])
