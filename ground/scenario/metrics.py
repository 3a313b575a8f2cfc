"""A flown encounter as arrays (`trajectory.csv`) and its metrics (`metrics.json`, docs/usage.md). Pure.

Rows are samples in time: ownship and intruder positions/velocities (local NED about the field
origin), the goal, and the controller's columns on the rows where it ticked (``tick`` = 1).
"""

from __future__ import annotations

import csv
import dataclasses
import math
from pathlib import Path

import numpy as np

from ground.scenario.spec import GOAL_TOLERANCE_M

AXES = ("n", "e", "d")


@dataclasses.dataclass(kw_only=True)
class Trajectory:
    t_s: np.ndarray                # (T,) seconds since the encounter started
    own_pos: np.ndarray            # (T, 3) m NED
    own_vel: np.ndarray            # (T, 3) m/s
    goal: np.ndarray               # (T, 3) m NED
    intruder_ids: list[str]
    intruder_radius_m: np.ndarray  # (M,)
    intruder_pos: np.ndarray       # (T, M, 3); NaN before an intruder is known
    intruder_vel: np.ndarray       # (T, M, 3)
    tick: np.ndarray               # (T,) bool: the controller ticked at this sample
    u: np.ndarray                  # (T, 3) roll_cmd rad, pitch_cmd rad, normalized thrust (in force)
    solve_ms: np.ndarray           # (T,) NaN where it did not tick
    status: list[str]              # (T,) the plan's status ("" where it did not tick)
    fallback: list[str]            # (T,) the fallback taken ("" for none)
    mode: list[str]                # (T,) the vehicle's flight mode
    gap: np.ndarray | None = None    # (T,) the flown plan's proven optimality gap; NaN without one
    nodes: np.ndarray | None = None  # (T,) QPs its search solved; NaN where it did not tick

    def __post_init__(self) -> None:
        if self.gap is None:
            self.gap = np.full(len(self.t_s), math.nan)
        if self.nodes is None:
            self.nodes = np.full(len(self.t_s), math.nan)

    def rows(self, keep: np.ndarray) -> Trajectory:
        """The samples where ``keep`` (a boolean mask) holds."""
        idx = np.flatnonzero(keep)
        per_sample = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
                      if f.name not in ("intruder_ids", "intruder_radius_m")}
        return Trajectory(intruder_ids=self.intruder_ids, intruder_radius_m=self.intruder_radius_m,
                          **{k: [v[i] for i in idx] if isinstance(v, list) else v[keep] for k, v in per_sample.items()})

    def __len__(self) -> int:
        return len(self.t_s)

    def separations(self) -> np.ndarray:
        """(T, M) centre distances to each intruder (NaN where unknown)."""
        return np.linalg.norm(self.intruder_pos - self.own_pos[:, None, :], axis=2)

    def write_csv(self, path: Path) -> None:
        head = ["t_s", *(f"own_{a}_m" for a in AXES), *(f"own_v{a}_m_s" for a in AXES),
                *(f"goal_{a}_m" for a in AXES), "tick", "roll_cmd_rad", "pitch_cmd_rad", "thrust", "solve_ms",
                "status", "fallback", "mode", "gap", "nodes"]
        for i in self.intruder_ids:
            head += [*(f"{i}_{a}_m" for a in AXES), *(f"{i}_v{a}_m_s" for a in AXES)]
        with open(path, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(head)
            for k in range(len(self)):
                row = [f"{self.t_s[k]:.4f}", *_fmt(self.own_pos[k]), *_fmt(self.own_vel[k]), *_fmt(self.goal[k]),
                       int(self.tick[k]), *_fmt(self.u[k], 5), "" if math.isnan(self.solve_ms[k]) else
                       f"{self.solve_ms[k]:.3f}", self.status[k], self.fallback[k], self.mode[k],
                       "" if math.isnan(self.gap[k]) else f"{self.gap[k]:.3e}",
                       "" if math.isnan(self.nodes[k]) else str(int(self.nodes[k]))]
                for m in range(len(self.intruder_ids)):
                    row += [*_fmt(self.intruder_pos[k, m]), *_fmt(self.intruder_vel[k, m])]
                w.writerow(row)

    @classmethod
    def read_csv(cls, path: Path, radii: dict[str, float]) -> Trajectory:
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
        ids = [h[:-4] for h in (rows[0].keys() if rows else []) if h.endswith("_n_m") and not h.startswith(("own_",
                                                                                                            "goal_"))]

        def col(names):
            return np.array([[float(r[n]) if r[n] != "" else math.nan for n in names] for r in rows]).reshape(
                len(rows), len(names))

        def per_intruder(suffix):
            if not ids:
                return np.zeros((len(rows), 0, 3))
            return np.stack([col([f"{i}_{suffix(a)}" for a in AXES]) for i in ids], 1)

        return cls(t_s=col(["t_s"])[:, 0], own_pos=col([f"own_{a}_m" for a in AXES]),
                   own_vel=col([f"own_v{a}_m_s" for a in AXES]), goal=col([f"goal_{a}_m" for a in AXES]),
                   intruder_ids=ids, intruder_radius_m=np.array([radii[i] for i in ids]),
                   intruder_pos=per_intruder(lambda a: f"{a}_m"), intruder_vel=per_intruder(lambda a: f"v{a}_m_s"),
                   tick=col(["tick"])[:, 0] > 0, u=col(["roll_cmd_rad", "pitch_cmd_rad", "thrust"]),
                   solve_ms=col(["solve_ms"])[:, 0], status=[r["status"] for r in rows],
                   fallback=[r["fallback"] for r in rows], mode=[r["mode"] for r in rows],
                   gap=col(["gap"])[:, 0] if rows and "gap" in rows[0] else None,
                   nodes=col(["nodes"])[:, 0] if rows and "nodes" in rows[0] else None)


def _fmt(v, digits: int = 4) -> list[str]:
    return ["" if math.isnan(x) else f"{x:.{digits}f}" for x in v]


def time_to_goal(traj: Trajectory, tolerance_m: float = GOAL_TOLERANCE_M) -> float | None:
    """The first time the ownship is within ``tolerance_m`` of its goal (interpolated between
    samples, so that 10 Hz and 50 Hz trajectories give the same answer), or None."""
    dist = np.linalg.norm(traj.own_pos - traj.goal, axis=1)
    near = np.flatnonzero(dist <= tolerance_m)
    if not near.size:
        return None
    k = int(near[0])
    if k == 0 or dist[k - 1] <= dist[k]:
        return float(traj.t_s[k])
    share = (dist[k - 1] - tolerance_m) / (dist[k - 1] - dist[k])
    return float(traj.t_s[k - 1] + share * (traj.t_s[k] - traj.t_s[k - 1]))


def goal_held_since(traj: Trajectory, tolerance_m: float = GOAL_TOLERANCE_M) -> float | None:
    """The start of the final stretch within ``tolerance_m`` of the goal (None if not at it now)."""
    far = np.linalg.norm(traj.own_pos - traj.goal, axis=1) > tolerance_m
    if len(traj) == 0 or far[-1]:
        return None
    out = np.flatnonzero(far)
    return float(traj.t_s[out[-1] + 1]) if out.size else float(traj.t_s[0])


def compute(traj: Trajectory, own_radius_m: float, *, scenario: str, controller: str, mode: str,
            solver: str | None = None) -> dict:
    """metrics.json: the keys every run reports (docs/usage.md), then a few more (after ``duration_s``).

    ``gap_p50``/``gap_max``: over the ticks that flew a plan of their own (not a fallback);
    ``certified_fraction``: the share of all ticks whose plan was certified optimal."""
    sep = traj.separations()
    combined = own_radius_m + traj.intruder_radius_m
    known = ~np.isnan(sep)
    collided = bool(np.any((sep < combined[None, :]) & known))
    min_sep = float(np.nanmin(sep)) if known.any() else None
    deviation = np.linalg.norm(traj.own_pos - traj.goal, axis=1)
    solve = traj.solve_ms[traj.tick & ~np.isnan(traj.solve_ms)]
    steps = np.linalg.norm(np.diff(traj.own_pos, axis=0), axis=1)
    speed = np.linalg.norm(traj.own_vel, axis=1)
    late = traj.t_s >= traj.t_s[-1] / 2 if len(traj) else np.zeros(0, bool)
    ticks = np.flatnonzero(traj.tick)
    gaps = traj.gap[ticks][~np.isnan(traj.gap[ticks])]
    nodes = traj.nodes[ticks][~np.isnan(traj.nodes[ticks])]
    return {
        "scenario": scenario,
        "controller": controller,
        "mode": mode,
        "collided": collided,
        "min_separation_m": min_sep,
        "time_to_goal_s": time_to_goal(traj),
        "mean_goal_deviation_m": float(deviation.mean()) if len(traj) else None,
        "max_goal_deviation_m": float(deviation.max()) if len(traj) else None,
        "path_length_m": float(steps.sum()),
        "solve_ms_p50": float(np.percentile(solve, 50)) if solve.size else None,
        "solve_ms_p99": float(np.percentile(solve, 99)) if solve.size else None,
        "fallbacks": int(sum(1 for k in np.flatnonzero(traj.tick) if traj.fallback[k])),
        "duration_s": float(traj.t_s[-1] - traj.t_s[0]) if len(traj) else 0.0,
        "solver": solver,
        "gap_p50": float(np.percentile(gaps, 50)) if gaps.size else None,
        "gap_max": float(gaps.max()) if gaps.size else None,
        "certified_fraction": float(np.mean([traj.status[k] == "optimal" for k in ticks])) if ticks.size else None,
        "nodes_p99": float(np.percentile(nodes, 99)) if nodes.size else None,
        # beyond the contract
        "min_clearance_m": float(np.nanmin(sep - combined[None, :])) if known.any() else None,
        "ticks": int(traj.tick.sum()),
        "mean_speed_second_half_m_s": float(speed[late].mean()) if late.any() else None,
        "goal_crossings": goal_crossings(traj),
    }


def goal_crossings(traj: Trajectory, tolerance_m: float = GOAL_TOLERANCE_M) -> int:
    """How many times the ownship came back within ``tolerance_m`` of the goal after leaving it."""
    near = np.linalg.norm(traj.own_pos - traj.goal, axis=1) <= tolerance_m
    return int(np.count_nonzero(near[1:] & ~near[:-1]))


DEADLOCK_S = 5.0           # no progress toward the goal for this long (and not at it): a deadlock
PROGRESS_M = 0.1           # ...progress being at least this much closer


def deadlocked(traj: Trajectory, window_s: float = DEADLOCK_S, tolerance_m: float = GOAL_TOLERANCE_M) -> bool:
    """Whether the ownship, away from its goal all along some ``window_s`` stretch (or more: the
    samples need not be evenly spaced), came no closer to it by PROGRESS_M over it (waiting for
    another, or circling)."""
    dist = np.linalg.norm(traj.own_pos - traj.goal, axis=1)
    t = traj.t_s
    j = 0
    for k in range(len(t)):
        while j + 1 < k and t[k] - t[j + 1] >= window_s - 1e-9:  # the latest start a window back
            j += 1
        stretch = dist[j:k + 1]
        if t[k] - t[j] >= window_s - 1e-9 and stretch.min() > tolerance_m and stretch.min() > dist[j] - PROGRESS_M:
            return True
    return False


def all_goals_held(trajs, hold_s: float) -> bool:
    """Every ownship has held its goal for ``hold_s`` at the end of its trajectory."""
    for traj in trajs:
        held = goal_held_since(traj) if len(traj) else None
        if held is None or traj.t_s[-1] - held < hold_s:
            return False
    return True


def fleet(per_ownship: dict[str, dict], trajs: dict[str, Trajectory], own_radius_m: float, *, scenario: str,
          controller: str, mode: str, solver: str | None = None) -> dict:
    """metrics.json of a run with several ownships: today's keys for the run as a whole (collided:
    any pair closer than their radii summed; min_separation_m over every pair; time_to_goal_s: the
    time until all reach their goals), then nmac_count (pairs that came that close), time_to_all_goals_s,
    deadlock, path_ratio_mean (path length over the straight line), and each ownship's own metrics."""
    ms = list(per_ownship.values())
    nmac_pairs = set()
    for oid, traj in trajs.items():
        sep = traj.separations()
        combined = own_radius_m + traj.intruder_radius_m
        close = np.any((sep < combined[None, :]) & ~np.isnan(sep), axis=0)
        nmac_pairs |= {tuple(sorted((oid, other))) for other, c in zip(traj.intruder_ids, close, strict=True) if c}
    arrivals = [m["time_to_goal_s"] for m in ms]
    all_goals = None if any(a is None for a in arrivals) else float(max(arrivals))
    ratios = []
    for traj in trajs.values():
        straight = float(np.linalg.norm(traj.goal[-1] - traj.own_pos[0]))
        steps = float(np.linalg.norm(np.diff(traj.own_pos, axis=0), axis=1).sum())
        if straight > GOAL_TOLERANCE_M:
            ratios.append(steps / straight)
    solve = np.concatenate([t.solve_ms[t.tick & ~np.isnan(t.solve_ms)] for t in trajs.values()])
    certified = [m["certified_fraction"] for m in ms if m["certified_fraction"] is not None]
    gaps = np.concatenate([t.gap[np.flatnonzero(t.tick)] for t in trajs.values()])
    gaps = gaps[~np.isnan(gaps)]
    seps = [m["min_separation_m"] for m in ms if m["min_separation_m"] is not None]
    out = {
        "scenario": scenario, "controller": controller, "mode": mode,
        "collided": bool(nmac_pairs), "min_separation_m": min(seps) if seps else None,
        "time_to_goal_s": all_goals,
        "mean_goal_deviation_m": float(np.mean([m["mean_goal_deviation_m"] for m in ms])),
        "max_goal_deviation_m": float(max(m["max_goal_deviation_m"] for m in ms)),
        "path_length_m": float(sum(m["path_length_m"] for m in ms)),
        "solve_ms_p50": float(np.percentile(solve, 50)) if solve.size else None,
        "solve_ms_p99": float(np.percentile(solve, 99)) if solve.size else None,
        "fallbacks": int(sum(m["fallbacks"] for m in ms)),
        "duration_s": float(max(m["duration_s"] for m in ms)),
        "solver": solver,
        "gap_p50": float(np.percentile(gaps, 50)) if gaps.size else None,
        "gap_max": float(gaps.max()) if gaps.size else None,
        "certified_fraction": float(np.mean(certified)) if certified else None,
        "nodes_p99": max((m["nodes_p99"] for m in ms if m["nodes_p99"] is not None), default=None),
        "nmac_count": len(nmac_pairs),
        "time_to_all_goals_s": all_goals,
        "deadlock": any(deadlocked(t) for t in trajs.values()),
        "path_ratio_mean": float(np.mean(ratios)) if ratios else None,
        "ownships": [dict(m, id=oid, deadlock=deadlocked(trajs[oid])) for oid, m in per_ownship.items()],
    }
    return out
