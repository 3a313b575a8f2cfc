"""`cmpc scenario run --mode fast`: one process, lockstep, faster than real time; one ownship or a fleet.

The same code the processes run, only without the transport. Every ownship is the vehicle and
autopilot of `cmpc sitl` (physics at 400 Hz, commander at 50 Hz) under its own `cmpc fc` tick
(:class:`fc.core.ControlCore`, 10 Hz) whose attitude command reaches the autopilot as MAVSDK would
send it (3-2-1 Euler -> quaternion, thrust rescaled by MPC_THR_HOVER), with its own track table.
Each hears only what it would hear over Zenoh, encoded and decoded as there: the traffic of
`cmpc traffic` (50 Hz, reported at their start before t = 0, as `cmpc traffic --start-at` does), the
other ownships' state (`cmpc fc`'s broadcaster, at its tick) and, for the cooperative controller, the
plans the others published at the previous tick (one control period late, for all alike: no ownship
sees a plan made in the same tick, whatever the order they are stepped in).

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
from fc.broadcaster import OwnshipBroadcaster
from fc.cmpc.config import CmpcConfig
from fc.core import AttitudeCommand, ControlCore, HeardPlan, Tick, measured_state, plan_message
from fc.frames import Origin
from fc.tracks import Track, TrackTable
from ground.scenario.metrics import Trajectory, all_goals_held
from ground.scenario.spec import Ownship, Scenario, ScenarioError, Variant
from ground.traffic.sim import LEAD_IN_S, STEP_S, TrafficSim, encode_report
from sitl import traffic_avoidance as daa
from sitl.autopilot import Autopilot, Mode
from sitl.config import FieldOrigin, VehicleConfig, load_vehicle_config
from sitl.vehicle import Vehicle

NS = "lockstep"
CONTROL_PERIOD_S = 0.1
MAX_OWNSHIPS = 256       # each its own measurement noise seed (see _noise_seed)
ORACLE_ROUNDS = 3        # the oracle re-predicts a pursuer against its own plan at most this often a tick
ORACLE_SETTLED_M = 0.01  # ... and stops once the predicted path moves less than this


@dataclass
class FastRun:
    trajectories: dict[str, Trajectory]  # per ownship, the others (ownships, then intruders) as its intruders
    wall_s: float             # wall time of the flight loop
    sim_s: float              # simulated time it flew (the lead-in included)
    avoidance_actions: int = 0  # what the vehicles' own traffic avoidance did (its mode changes, escapes)

    @property
    def trajectory(self) -> Trajectory:
        """The first ownship's: the only one's in a scenario with one."""
        return next(iter(self.trajectories.values()))

    @property
    def real_time_factor(self) -> float:
        return self.sim_s / self.wall_s if self.wall_s > 0 else math.inf


class _Air:
    """What the ownships put on the air in one tick, as a bus takes it (``ns``, ``put``)."""

    ns = NS

    def __init__(self):
        self.sent: list[tuple[str, bytes]] = []

    def put(self, key: str, payload: bytes) -> None:
        self.sent.append((key, payload))


class _Flown:
    """One ownship: its vehicle and autopilot, and either its controller and track table (with its
    broadcaster, when others hear it) or, ``autopilot_params`` given, the autopilot's own go-to."""

    def __init__(self, own: Ownship, vcfg: VehicleConfig, cfg: CmpcConfig, variant: Variant, solver: str | None,
                 origin: Origin, others: int, air: _Air | None, autopilot_params: dict | None, hears: bool):
        self.own = own
        self.vehicle = Vehicle(vcfg, own.start_ned_m, airborne=True)
        self.vehicle.warm_up()
        self.autopilot = Autopilot(self.vehicle)
        self.autonomous = autopilot_params is not None
        for name, value in (autopilot_params or {}).items():
            self.vehicle.set_param(name, value)
        # No controller warm-up: nothing waits on a lockstep tick, and a workspace built when first
        # needed solves as a warmed one does.
        self.core = ControlCore(cfg, variant.controller, variant.contingencies, deadline_ms=None, solver=solver,
                                own_id=own.id, vehicle_hover_thrust=self.vehicle.params["MPC_THR_HOVER"])
        # as many tracks as `cmpc fc` keeps (32), or every other aircraft of a larger fleet
        self.tracks = TrackTable(origin, own_id=own.id, tracker=cfg.tracker_config(),
                                 **({"max_tracks": max(32, others + 1)} if air else {}))
        # A controller that holds no intruder (none) is not handed the reports.
        self.hears = hears and bool(self.core.controller.solver.obstacle_horizons)
        self.broadcaster = OwnshipBroadcaster(air, own.id, origin, cfg.ownship_radius_m) if air else None
        if not self.autonomous:  # the fc's start-up: a first setpoint, then OFFBOARD
            self.command(0, self.core.command(self.core.model.u_hover))
            main, sub = Mode.OFFBOARD.value
            self.autopilot.set_mode(0, main, sub)

    def command(self, t_us: int, c: AttitudeCommand) -> None:
        self.autopilot.offboard_attitude(t_us, c.quaternion(), c.thrust)


def _noise_seed(base: int, seed: int, i: int, fleet: bool) -> int:
    """Vehicle ``i``'s measurement noise under run ``seed``: distinct for every vehicle of a fleet
    (i < 256); a lone ownship's is the base plus the run's seed, the numbering its records use."""
    return base + ((seed << 8) + i if fleet else seed)


def run_fast(scn: Scenario, variant: Variant, *, vehicle_cfg: VehicleConfig | None = None,
             cmpc_cfg: CmpcConfig | None = None, origin: Origin | None = None, seed: int = 0,
             solver: str | None = None, progress=None, on_tick=None, oracle: bool = False,
             autopilot_params: dict | None = None) -> FastRun:
    """Fly every ownship of ``scn`` with ``variant`` in lockstep; ``progress(fraction)`` is called
    now and then, ``on_tick(tick)`` with every controller tick (:class:`fc.core.Tick`).
    ``cmpc_cfg``: by default configs/cmpc.toml under the scenario's [controller]; ``solver``:
    ``exact`` or ``fast`` (default: the configuration's); ``seed``: moves the vehicles' measurement
    noise and every intruder's noise and drops. One ownship only: ``oracle``: the controller is
    handed the truth instead of its track table (:func:`true_tracks`), for the perfect-information
    bound; ``autopilot_params``: no offboard controller; the vehicle, these parameters set (as over
    MAVLink), flies to the goal itself (a go-to at t = 0) and hears the traffic as ADS-B through its
    receiver (every report passed on, as ``cmpc sitl --adsb --adsb-rate 10`` does), for its own
    traffic avoidance (:mod:`sitl.traffic_avoidance`)."""
    if scn.fleet and (oracle or autopilot_params is not None):
        raise ScenarioError(f"{scn.name}: the oracle and the autopilots' own avoidance fly one ownship")
    if len(scn.ownships) > MAX_OWNSHIPS:
        raise ScenarioError(f"{scn.name}: at most {MAX_OWNSHIPS} ownships")
    vcfg = vehicle_cfg or load_vehicle_config()
    cfg = cmpc_cfg or scn.controller_config()
    origin = origin or Origin.load()
    aircraft = scn.aircraft()
    for a in aircraft if seed else ():  # a seed moves every intruder's noise and drops together
        a.broadcast.rng = np.random.default_rng(a.broadcast.rng.integers(2**32) + seed)
    traffic = TrafficSim(aircraft)
    others = len(scn.ownships) - 1 + len(aircraft)
    air = _Air() if scn.fleet else None  # with one ownship nobody hears its broadcast
    fleet = []
    for i, own in enumerate(scn.ownships):
        noise = dataclasses.replace(vcfg.noise, seed=_noise_seed(vcfg.noise.seed, seed, i, scn.fleet))
        fleet.append(_Flown(own, dataclasses.replace(vcfg, noise=noise), cfg, variant, solver, origin, others, air,
                            autopilot_params, hears=not (oracle or autopilot_params is not None)))
    field = FieldOrigin(origin.lat_deg, origin.lon_deg, origin.alt_m)
    radius = vcfg.airframe.collision_radius_m
    physics_per_step = physics_steps(vcfg)
    steps_per_tick = round(CONTROL_PERIOD_S / STEP_S)
    n_steps = int(round(scn.duration_s / STEP_S))
    ids = [f.own.id for f in fleet] + [a.intruder.id for a in aircraft]
    radii = [radius] * len(fleet) + [a.intruder.radius_m for a in aircraft]
    recorders = [Recorder([x for x in ids if x != f.own.id],
                          [r for x, r in zip(ids, radii, strict=True) if x != f.own.id], n_steps + 1) for f in fleet]
    cooperative = variant.controller == "cmpc-cooperative"
    plans: dict[str, HeardPlan] = {}
    targets: dict[str, np.ndarray] = {}
    last: list[Tick | None] = [None] * len(fleet)
    wall0 = time.perf_counter()
    # As over the processes, the ownships hold their starts under their controllers while the
    # intruders are reported waiting at theirs (the lead-in of `cmpc traffic --start-at`), then all
    # go at t = 0. Times: the vehicles' clock (from the lead-in's start) stamps the tracks; t_s is t.
    lead_in = round(LEAD_IN_S / STEP_S)
    for k in range(-lead_in, n_steps + 1):
        t_s, t_us = k * STEP_S, fleet[0].vehicle.clock.t_us
        truth = [(f.vehicle.position.copy(), f.vehicle.velocity.copy()) for f in fleet] + \
                [(a.intruder.pos.copy(), a.intruder.vel.copy()) for a in aircraft]
        ticks: list[Tick | None] = [None] * len(fleet)
        if k % steps_per_tick == 0:
            published: dict[str, HeardPlan] = {}
            for i, f in enumerate(fleet):
                if f.autonomous:
                    if k == 0 and f.autopilot.mode is Mode.HOLD and not f.autopilot.avoiding:  # unless it avoids
                        f.autopilot.goto(t_us, f.own.goal_ned_m)
                    targets[f.own.id] = f.vehicle.measure().pos_ned_m  # its broadcast, for pursuers
                    continue
                s = f.vehicle.measure()
                measured = measured_state(s.pos_ned_m, s.vel_ned_m_s, s.euler_rad)
                goal = f.own.goal_ned_m if k >= 0 else f.own.start_ned_m
                seen = true_tracks(traffic, t_s, t_us, measured, goal, last[i], f.core) if oracle else \
                    f.tracks.snapshot(t_us)
                tick = f.core.tick(measured, goal, seen, at_us=t_us, plans=plans if cooperative else None)
                f.command(t_us, tick.command)
                if on_tick is not None:
                    on_tick(tick)
                ticks[i] = last[i] = tick
                targets[f.own.id] = tick.x0[:3].copy()  # our broadcast, for pursuers
                if f.broadcaster is not None:
                    f.broadcaster.maybe_publish(t_us, tick.x0[:3], tick.x0[3:6])
                if cooperative:
                    msg = wire.decode_plan(plan_message(f.own.id, t_us, t_us, tick, cfg.dt_s,
                                                        variant.controller).encode(), f.own.id)
                    heard = HeardPlan.from_message(msg) if msg else None
                    if heard is not None:
                        published[f.own.id] = heard
            for key, payload in air.sent if air else ():  # heard by the others (each table ignores its own)
                for f in fleet:
                    f.tracks.offer(key, payload, t_us)
            if air:
                air.sent.clear()
            plans = published  # heard at the next tick
        if k >= 0:
            for i, (f, rec) in enumerate(zip(fleet, recorders, strict=True)):
                rec.add(t_s, truth[i][0], truth[i][1], f.own.goal_ned_m, truth[:i] + truth[i + 1:], ticks[i],
                        f.core.u_applied, f.autopilot.mode.name)
            if scn.stop_when_goal_held_s is not None and k % steps_per_tick == 0 and all_goals_held(
                    (rec.trajectory() for rec in recorders), scn.stop_when_goal_held_s):
                break
        if k == n_steps:
            break
        for a, pos, vel, age_s in traffic.step(t_s, targets):  # reports at t, then intruders advance
            report = None  # encoded once, and only for a listener (an encoding counts the aircraft's reports)
            for f in fleet:
                if f.hears:
                    report = report or encode_report(a, pos, vel, t_us - round(age_s * 1e6), origin, NS)  # as measured
                    f.tracks.offer(*report, t_us)
                elif f.autonomous:  # ADS-B: no time stamp of its own, heard now
                    f.autopilot.hear_traffic(as_adsb(encode_report(a, pos, vel, t_us, origin, NS)[1], field, t_us))
        for f in fleet:
            f.vehicle.step(physics_per_step)
            f.autopilot.update(f.vehicle.clock.t_us)
        if progress is not None and k % 50 == 0 and k >= 0:
            progress(k / n_steps)
    wall = time.perf_counter() - wall0
    trajs = {f.own.id: rec.trajectory() for f, rec in zip(fleet, recorders, strict=True)}
    return FastRun(trajs, wall, float(next(iter(trajs.values())).t_s[-1]) + lead_in * STEP_S,
                   sum(f.autopilot.avoidance_actions for f in fleet))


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
