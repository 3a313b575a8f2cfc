"""The JSON contract of ``cmpc model --json`` and ``cmpc solve``: instances in, plans out.

Instances are validated strictly: a wrong or missing field is an :class:`InstanceError` naming it.
Floats are written at full precision; ``null`` stands for unbounded and for "no facet" at t = 0.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

from fc.cmpc.config import CmpcConfig, ConfigError
from fc.cmpc.controller import CONTROLLERS, horizons_for
from fc.cmpc.model import INPUT_NAMES, NX, STATE_NAMES, LinearModel
from fc.cmpc.predictors import PREDICTORS, Intruder
from fc.cmpc.solver import CmpcSolver, Plan, Problem


class InstanceError(ValueError):
    """An instance file does not match the contract; the message names the field."""


def _vec(value, n: int, where: str) -> np.ndarray:
    if not isinstance(value, list) or len(value) != n:
        raise InstanceError(f"{where}: expected a list of {n} numbers, got {value!r}")
    return np.array([_num(v, f"{where}[{i}]") for i, v in enumerate(value)])


def _num(value, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise InstanceError(f"{where}: expected a finite number, got {value!r}")
    return float(value)


def _table(doc, where: str, required: set[str], optional: set[str] = frozenset()) -> Mapping:
    if not isinstance(doc, dict):
        raise InstanceError(f"{where}: expected an object, got {type(doc).__name__}")
    for key in sorted(set(doc) - required - optional):
        raise InstanceError(f"{where}.{key}: unknown field" if where else f"{key}: unknown field")
    for key in sorted(required - set(doc)):
        raise InstanceError(f"{where}.{key}: missing field" if where else f"{key}: missing field")
    return doc


def parse_instance(doc, base: CmpcConfig) -> tuple[CmpcSolver, Problem, str]:
    """(solver, problem, controller name) for an instance document."""
    doc = _table(doc, "", {"x0", "goal"}, {"controller", "contingency", "intruders", "config"})
    try:
        cfg = base.replace(_table(doc.get("config", {}), "config", set(), set(vars(base))), "config")
    except ConfigError as e:
        raise InstanceError(str(e)) from None
    x0d = _table(doc["x0"], "x0", {"pos_ned_m", "vel_ned_m_s"}, {"roll_rad", "pitch_rad"})
    x0 = np.zeros(NX)
    x0[0:3] = _vec(x0d["pos_ned_m"], 3, "x0.pos_ned_m")
    x0[3:6] = _vec(x0d["vel_ned_m_s"], 3, "x0.vel_ned_m_s")
    x0[6] = _num(x0d.get("roll_rad", 0.0), "x0.roll_rad")
    x0[7] = _num(x0d.get("pitch_rad", 0.0), "x0.pitch_rad")
    goal = _vec(_table(doc["goal"], "goal", {"pos_ned_m"})["pos_ned_m"], 3, "goal.pos_ned_m")
    controller = doc.get("controller", "cmpc")
    if controller not in CONTROLLERS:
        raise InstanceError(f"controller: expected one of {', '.join(CONTROLLERS)}, got {controller!r}")
    if controller == "cmpc-cooperative":
        raise InstanceError("controller: cmpc-cooperative flies around the others' published plans, which an "
                            "instance does not carry; solve it as cmpc")
    contingency = doc.get("contingency", "constant-velocity")
    names = [contingency] if isinstance(contingency, str) else contingency
    if not isinstance(names, list) or not names or any(n not in PREDICTORS for n in names):
        raise InstanceError(f"contingency: expected one of {', '.join(PREDICTORS)} (or a list), got {contingency!r}")
    intruders = []
    raw = doc.get("intruders", [])
    if not isinstance(raw, list):
        raise InstanceError(f"intruders: expected a list, got {raw!r}")
    for i, item in enumerate(raw):
        where = f"intruders[{i}]"
        item = _table(item, where, {"id", "pos_ned_m", "vel_ned_m_s", "radius_m"}, {"max_speed_m_s"})
        if not isinstance(item["id"], str) or not item["id"]:
            raise InstanceError(f"{where}.id: expected a non-empty string, got {item['id']!r}")
        radius = _num(item["radius_m"], f"{where}.radius_m")
        speed = _num(item.get("max_speed_m_s", cfg.ballistic_max_speed_m_s), f"{where}.max_speed_m_s")
        if radius < 0 or speed < 0:
            raise InstanceError(f"{where}: radius_m and max_speed_m_s must be >= 0")
        intruders.append(Intruder(item["id"], _vec(item["pos_ned_m"], 3, f"{where}.pos_ned_m"),
                                  _vec(item["vel_ned_m_s"], 3, f"{where}.vel_ned_m_s"), radius, speed))
    if len({i.id for i in intruders}) != len(intruders):
        raise InstanceError("intruders: ids must be unique")
    if len(intruders) > cfg.max_intruders:
        raise InstanceError(f"intruders: at most max_intruders = {cfg.max_intruders}, got {len(intruders)}")
    solver = CmpcSolver(cfg, horizons_for(controller, tuple(names), cfg))
    return solver, Problem(x0, goal, tuple(intruders)), controller


def _floats(a) -> list:
    return [None if not math.isfinite(v) else float(v) for v in np.asarray(a, float).ravel()]


def model_json(cfg: CmpcConfig, model: LinearModel, reach_margin_m: float = 0.0) -> dict:
    return {
        "dt": model.dt, "N": cfg.horizon_steps, "state_names": list(STATE_NAMES), "input_names": list(INPUT_NAMES),
        "A": model.A.tolist(), "B": model.B.tolist(), "c": model.c.tolist(),
        "Q": np.diag(cfg.state_weights).tolist(), "R": np.diag(cfg.input_weights).tolist(),
        "x_min": _floats(model.x_min), "x_max": _floats(model.x_max),
        "u_min": _floats(model.u_min), "u_max": _floats(model.u_max),
        "tau": cfg.attitude_tau_s, "gamma": cfg.gamma, "gamma_time": cfg.gamma_time,
        "r0": "ownship_radius_m + intruder radius_m", "ownship_radius_m": cfg.ownship_radius_m,
        "safety_margin": cfg.safety_margin_m, "clearance": cfg.clearance,
        "reachability_margin_m": reach_margin_m,
        "radius": ("R_t = r0 * gamma^(t*dt) + s (t*dt -> t when gamma_time is steps); s = safety_margin"
                   " (+ (sqrt(3)-1)*r0 when clearance is euclidean, so that ||d||_1 >= R_t implies"
                   " ||d||_2 >= r0; + reachability_margin_m when that check is on)"),
        "x_ref": "goal position, then zeros (at rest, level)",
        "u_ref": model.u_hover.tolist(),
        "cost": "sum_h w_h [sum_{t=1..N} (x_t-x_ref)' Q (x_t-x_ref) + sum_{t=0..N-1} (u_t-u_ref)' R (u_t-u_ref)]",
        "weights": {"nominal": cfg.nominal_weight, "contingency": cfg.contingency_weight},
        "bounds_apply_to": "u_t for t = 0..N-1; x_t for t = 1..N (never x_0)",
    }


def plan_json(plan: Plan) -> dict:
    return {
        "status": plan.status, "mode": plan.stats.solver,
        "cost": plan.cost if math.isfinite(plan.cost) else None,
        "u0": plan.u0.tolist(), "solve_ms": plan.stats.solve_ms, "nodes": plan.stats.nodes, "gap": plan.stats.gap,
        "x_ref": plan.x_ref.tolist(), "u_ref": plan.u_ref.tolist(),
        "fallback": plan.fallback,
        "horizons": [{
            "name": h.name, "weight": h.weight, "cost": h.cost, "x": h.x.tolist(), "u": h.u.tolist(),
            "obstacles": [{
                "id": o.id, "predicted_ned_m": o.predicted_ned_m.tolist(), "radii_m": o.radii_m.tolist(),
                "facets": o.facets, "r0_m": o.r0_m, "safety_margin_m": o.safety_margin_m,
            } for o in h.obstacles],
        } for h in plan.horizons],
    }
