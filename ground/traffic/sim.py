"""The traffic flown on a fixed step, each aircraft broadcasting at its own rate, and the wire
message of one broadcast. Pure (time passed in), so `cmpc traffic` and the lockstep scenario runner
fly the same traffic."""

from __future__ import annotations

import copy
import math

import numpy as np

from broadcast import wire
from fc.frames import Origin, ned_to_geodetic
from ground.traffic.intruders import Pursuit
from ground.traffic.spec import Aircraft

STEP_S = 0.02         # kinematics at 50 Hz
LEAD_IN_S = 0.54      # with a start time, the aircraft are reported at their start this long before it,
                      # so that every receiver knows them when the encounter begins: at t = 0 as at any
                      # other time (a first report racing the controller's first tick decided the
                      # path of a head-on run: over the intruder or past it). Not a multiple of the
                      # control period (t = 0 is a tick), so the first report races no tick either.


class TrafficSim:
    """The aircraft flown on a fixed STEP_S step, each broadcasting at its own rate. Pure (time
    passed in), so `cmpc traffic` and the lockstep scenario runner fly the same traffic."""

    def __init__(self, aircraft: list[Aircraft]):
        self.aircraft = aircraft

    @property
    def target_ids(self) -> set[str]:
        """Aircraft that some intruder pursues (their broadcasts must be fed to :meth:`step`)."""
        return {a.intruder.behavior.target_id for a in self.aircraft if isinstance(a.intruder.behavior, Pursuit)}

    def step(self, t_s: float, targets: dict[str, np.ndarray]) -> list[tuple[Aircraft, np.ndarray, np.ndarray, float]]:
        """The reports due at ``t_s`` (aircraft, pos, vel, age s: how long ago it was measured, which
        its time stamp says), then every aircraft advanced by STEP_S;
        ``targets`` holds the latest broadcast position of each pursued aircraft. Before t = 0 (a
        lead-in) nothing moves: each aircraft is reported flying straight into its start state at
        its initial velocity (at rest there, for every behaviour but a replay)."""
        reports = []
        for a in self.aircraft:
            if a.next_report is None:  # the first report at or after the first step
                a.next_report = math.ceil(t_s * a.rate_hz - 1e-6)
            if t_s * a.rate_hz + 1e-6 >= a.next_report:
                pos, vel = a.intruder.pos, a.intruder.vel
                a.broadcast.offer(t_s, pos + vel * min(t_s, 0.0), vel)
                a.next_report += 1
            reports.extend((a, pos, vel, t_s - t_meas) for t_meas, pos, vel in a.broadcast.due(t_s))
            if t_s >= -1e-9:
                a.intruder.step(t_s, STEP_S, targets.get(getattr(a.intruder.behavior, "target_id", None)))
        return reports

    def futures(self, t_s: float, steps: int, dt_s: float, target_path: np.ndarray | None = None,
                pursuers_only: bool = False) -> list[np.ndarray | None]:
        """Each aircraft's true positions at ``t_s + i dt_s``, i = 0..steps (``(steps + 1, 3)`` each),
        flown forward on copies by the same kinematics and behaviours as :meth:`step`. A pursuer
        chases ``target_path[i]`` over step i (its target's broadcast positions to come, e.g. a
        plan's; held at its last row); without one it does what it does without a target report
        (flies back to its start). ``pursuers_only``: the others' futures are None (they do not
        depend on the target's)."""
        sub = round(dt_s / STEP_S)
        out = []
        for a in self.aircraft:
            chases = isinstance(a.intruder.behavior, Pursuit)
            if pursuers_only and not chases:
                out.append(None)
                continue
            x = copy.deepcopy(a.intruder)
            pos = np.empty((steps + 1, 3))
            pos[0] = x.pos
            t = t_s
            for i in range(steps):
                target = None
                if chases and target_path is not None:
                    target = target_path[min(i, len(target_path) - 1)]
                for _ in range(sub):
                    if t >= -1e-9:  # nothing moves in a lead-in
                        x.step(t, STEP_S, target)
                    t += STEP_S
                pos[i + 1] = x.pos
            out.append(pos)
        return out

    def totals(self) -> tuple[int, int]:
        return sum(a.broadcast.sent for a in self.aircraft), sum(a.broadcast.dropped for a in self.aircraft)


def encode_report(a: Aircraft, pos, vel, t_us: int, origin: Origin, ns: str,
                  fleet_key: bytes | None = None) -> tuple[str, bytes]:
    """(key, payload) of one broadcast stamped ``t_us``, its state's own time (the measurement's, as
    a Remote ID or Zenoh broadcast says it; kept strictly increasing per sender, and not before 0)."""
    t_us = max(int(t_us), a.last_t_us + 1, 0)
    lat, lon, alt = ned_to_geodetic(pos, origin)
    s = a.broadcast.shaping
    state = wire.TrafficState(a.intruder.id, t_us, lat, lon, alt, tuple(float(v) for v in vel),
                              a.intruder.radius_m, s.pos_noise_m, s.pos_noise_m, s.vel_noise_m_s, a.seq)
    a.seq += 1
    a.last_t_us = t_us
    return wire.traffic_key(ns, a.intruder.id), state.encode(fleet_key)
