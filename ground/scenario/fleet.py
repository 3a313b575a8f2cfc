"""`cmpc scenario run` of a scenario with several ownships ([[ownships]]): lockstep, one process.

Every ownship is the vehicle and autopilot of `cmpc sitl` under its own `cmpc fc` tick
(:class:`fc.core.ControlCore`, 10 Hz) with its own track table, and each hears only what it would
hear over Zenoh, encoded and decoded as there: the others' state (`cmpc fc`'s broadcaster, at its
tick), the intruders' reports, and, for the cooperative controller, the plans the others published
at the previous tick (one control period late, for all alike: no ownship sees a plan made in the
same tick, whatever the order they are stepped in).

Deterministic, as the single-ownship runner (:mod:`ground.scenario.lockstep`).
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass

import numpy as np

from broadcast import wire
from fc.broadcaster import OwnshipBroadcaster
from fc.cmpc.config import CmpcConfig
from fc.core import ControlCore, HeardPlan, measured_state, plan_message
from fc.frames import Origin
from fc.tracks import TrackTable
from ground.scenario.lockstep import CONTROL_PERIOD_S, NS, Recorder, physics_steps
from ground.scenario.metrics import Trajectory, all_goals_held
from ground.scenario.spec import Ownship, Scenario, ScenarioError, Variant
from ground.traffic.sim import LEAD_IN_S, STEP_S, TrafficSim, encode_report
from sitl.autopilot import Autopilot, Mode
from sitl.config import VehicleConfig, load_vehicle_config
from sitl.vehicle import Vehicle


@dataclass
class FleetRun:
    trajectories: dict[str, Trajectory]  # per ownship, the others (ownships, then intruders) as its intruders
    wall_s: float
    sim_s: float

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
    """One ownship: its vehicle, autopilot, controller and track table, and its broadcaster."""

    def __init__(self, own: Ownship, vcfg: VehicleConfig, cfg: CmpcConfig, variant: Variant, solver: str | None,
                 origin: Origin, others: int, air: _Air):
        self.own, self.cfg, self.origin = own, cfg, origin
        self.vehicle = Vehicle(vcfg, own.start_ned_m, airborne=True)
        self.vehicle.warm_up()
        self.autopilot = Autopilot(self.vehicle)
        self.core = ControlCore(cfg, variant.controller, variant.contingencies, deadline_ms=None, solver=solver,
                                own_id=own.id, vehicle_hover_thrust=self.vehicle.params["MPC_THR_HOVER"])
        self.core.controller.warm_up()
        self.tracks = TrackTable(origin, own_id=own.id, tracker=cfg.tracker_config(), max_tracks=max(32, others + 1))
        self.broadcaster = OwnshipBroadcaster(air, own.id, origin, cfg.ownship_radius_m)
        self.command(0, self.core.command(self.core.model.u_hover))
        main, sub = Mode.OFFBOARD.value
        self.autopilot.set_mode(0, main, sub)

    def command(self, t_us: int, c) -> None:
        self.autopilot.offboard_attitude(t_us, c.quaternion(), c.thrust)



def run_fleet(scn: Scenario, variant: Variant, *, vehicle_cfg: VehicleConfig | None = None,
              cmpc_cfg: CmpcConfig | None = None, origin: Origin | None = None, seed: int = 0,
              solver: str | None = None, progress=None) -> FleetRun:
    """Fly every ownship of ``scn`` with ``variant``, in lockstep (``seed``: measurement noise and
    the intruders' drops, as :func:`ground.scenario.lockstep.run_fast`); ``cmpc_cfg`` by default
    configs/cmpc.toml under the scenario's [controller]."""
    if not scn.fleet:
        raise ScenarioError(f"{scn.name}: has one ownship: flown by the single-ownship runner")
    if len(scn.ownships) > 256:
        raise ScenarioError(f"{scn.name}: at most 256 ownships")
    vcfg = vehicle_cfg or load_vehicle_config()
    cfg = cmpc_cfg or scn.controller_config()
    origin = origin or Origin.load()
    aircraft = scn.aircraft()
    for a in aircraft if seed else ():
        a.broadcast.rng = np.random.default_rng(a.broadcast.rng.integers(2**32) + seed)
    traffic = TrafficSim(aircraft)
    others = len(scn.ownships) - 1 + len(aircraft)
    fleet = []
    air = _Air()
    for i, own in enumerate(scn.ownships):  # each vehicle its own measurement noise
        noise = dataclasses.replace(vcfg.noise, seed=vcfg.noise.seed + (seed << 8) + i)  # distinct for i < 256
        fleet.append(_Flown(own, dataclasses.replace(vcfg, noise=noise), cfg, variant, solver, origin, others, air))
    radius = vcfg.airframe.collision_radius_m
    physics_per_step = physics_steps(vcfg)
    steps_per_tick = round(CONTROL_PERIOD_S / STEP_S)
    n_steps = int(round(scn.duration_s / STEP_S))
    ids = [f.own.id for f in fleet] + [a.intruder.id for a in aircraft]
    radii = [radius] * len(fleet) + [a.intruder.radius_m for a in aircraft]
    recorders = [Recorder([x for x in ids if x != f.own.id], [r for x, r in zip(ids, radii, strict=True)
                                                               if x != f.own.id], n_steps + 1) for f in fleet]
    cooperative = variant.controller == "cmpc-cooperative"
    plans: dict[str, HeardPlan] = {}
    targets: dict[str, np.ndarray] = {}
    lead_in = round(LEAD_IN_S / STEP_S)
    wall0 = time.perf_counter()
    for k in range(-lead_in, n_steps + 1):
        t_s, t_us = k * STEP_S, fleet[0].vehicle.clock.t_us
        truth = [(f.vehicle.position.copy(), f.vehicle.velocity.copy()) for f in fleet] + \
                [(a.intruder.pos.copy(), a.intruder.vel.copy()) for a in aircraft]
        ticks = [None] * len(fleet)
        if k % steps_per_tick == 0:
            published: dict[str, HeardPlan] = {}
            for i, f in enumerate(fleet):
                s = f.vehicle.measure()
                goal = f.own.goal_ned_m if k >= 0 else f.own.start_ned_m
                tick = f.core.tick(measured_state(s.pos_ned_m, s.vel_ned_m_s, s.euler_rad), goal,
                                   f.tracks.snapshot(t_us), at_us=t_us, plans=plans if cooperative else None)
                f.command(t_us, tick.command)
                ticks[i] = tick
                targets[f.own.id] = tick.x0[:3].copy()
                f.broadcaster.maybe_publish(t_us, tick.x0[:3], tick.x0[3:6])
                if cooperative:
                    msg = wire.decode_plan(plan_message(f.own.id, t_us, t_us, tick, cfg.dt_s,
                                                        variant.controller).encode(), f.own.id)
                    heard = HeardPlan.from_message(msg) if msg else None
                    if heard is not None:
                        published[f.own.id] = heard
            for key, payload in air.sent:  # heard by the others (each table ignores its own)
                for f in fleet:
                    f.tracks.offer(key, payload, t_us)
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
        for a, pos, vel, age_s in traffic.step(t_s, targets):
            key, payload = encode_report(a, pos, vel, t_us - round(age_s * 1e6), origin, NS)
            for f in fleet:
                f.tracks.offer(key, payload, t_us)
        for f in fleet:
            f.vehicle.step(physics_per_step)
            f.autopilot.update(f.vehicle.clock.t_us)
        if progress is not None and k % 50 == 0 and k >= 0:
            progress(k / n_steps)
    wall = time.perf_counter() - wall0
    trajs = {f.own.id: rec.trajectory() for f, rec in zip(fleet, recorders, strict=True)}
    first = next(iter(trajs.values()))
    return FleetRun(trajs, wall, float(first.t_s[-1]) + lead_in * STEP_S)

