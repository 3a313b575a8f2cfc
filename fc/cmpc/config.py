"""The controller's configuration: ``configs/cmpc.toml`` into a frozen, validated dataclass.

Unknown or missing keys, wrong types and out-of-range values are errors naming the file, the
section and the key. Overrides (``cmpc solve``'s instance ``config``) go through the same checks.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from configschema import (
    CONFIG_DIR,
    Rule,
    check_document,
    check_table,
    choice,
    flag,
    integer,
    number,
    parse_assignment,
    read_toml,
    to_toml,
    vector,
    where,
)
from fc.tracker import TrackerConfig

DEFAULT_CMPC_CONFIG = CONFIG_DIR / "cmpc.toml"


class ConfigError(ValueError):
    """A configuration file or override does not match its schema."""


@dataclass(frozen=True)
class CmpcConfig:
    # [model]
    dt_s: float = 0.1
    horizon_steps: int = 30
    attitude_tau_s: float = 0.151
    gravity_m_s2: float = 9.80665
    max_thrust_to_weight: float = 4.0
    linear_drag_per_mass_1_s: float = 0.5342
    thrust_delay_s: float = 0.0
    disturbance_gain: float = 0.0
    disturbance_max_m_s2: float = 3.0
    # [limits]
    tilt_cmd_max_rad: float = 0.6
    thrust_min: float = 0.0
    thrust_max: float = 1.0
    tilt_max_rad: float = 0.7
    min_altitude_m: float = 0.5
    max_speed_m_s: float = 0.0
    # [cost]
    state_weights: tuple[float, ...] = (1.0,) * 8
    input_weights: tuple[float, ...] = (1.0,) * 3
    nominal_weight: float = 1.0
    contingency_weight: float = 1.0
    # [obstacles]
    ownship_radius_m: float = 0.3
    gamma: float = 1.1
    gamma_time: str = "seconds"
    safety_margin_m: float = 0.15
    clearance: str = "euclidean"
    reachability_margin: bool = False
    max_intruders: int = 8
    vertical_sense_m: float = 1.0
    # [solver]
    solver: str = "exact"
    exact_gap: float = 1e-4
    fast_max_nodes: int = 96
    exact_max_nodes: int = 50_000
    settle_rounds: int = 4
    solve_budget_ms: float = 60.0
    solve_budget_nodes: int = 600
    ballistic_max_speed_m_s: float = 2.0
    # [tracking]
    tracker: str = "none"
    tracker_accel_sigma_m_s2: float = 2.0
    tracker_min_position_sigma_m: float = 0.02
    tracker_min_velocity_sigma_m_s: float = 0.02
    tracker_unknown_position_sigma_m: float = 1.0
    tracker_unknown_velocity_sigma_m_s: float = 0.5
    uncertainty_sigmas: float = 0.0
    ownship_error_sigmas: float = 0.0

    def tracker_config(self) -> TrackerConfig | None:
        """The tracker's parameters, or None without one (the latest report as it came)."""
        if self.tracker == "none":
            return None
        return TrackerConfig(self.tracker_accel_sigma_m_s2, self.tracker_min_position_sigma_m,
                             self.tracker_min_velocity_sigma_m_s, self.tracker_unknown_position_sigma_m,
                             self.tracker_unknown_velocity_sigma_m_s)

    @property
    def hover_thrust(self) -> float:
        return 1.0 / self.max_thrust_to_weight

    def replace(self, overrides: Mapping[str, object], where: str = "config") -> CmpcConfig:
        """A copy with ``overrides`` (flat key -> value) applied and validated."""
        values = dataclasses.asdict(self)
        _refuse_retired(overrides, where)
        for key, value in overrides.items():
            if key not in values:
                raise ConfigError(f"{where}: {key}: unknown key")
            values[key] = value
        return _validated(values, where)

    def to_toml(self) -> str:
        """This configuration as a file :func:`load_cmpc_config` reads back to it."""
        values = dataclasses.asdict(self)
        return to_toml({section: {key: values[key] for key in rules} for section, rules in SCHEMA.items()})


def check_overrides(table: object, path: Path | str, section: str, error: type[Exception]) -> dict[str, object]:
    """Overrides written as a table (a scenario's ``[controller]``): any keys of configs/cmpc.toml,
    each value checked by its key's rule; errors name ``path`` and ``section``."""
    rules = {key: SCHEMA[sec][key] for key, sec in _SECTION_OF.items()}
    if isinstance(table, dict):
        _refuse_retired(table, f"{path}: [{section}]")
    return check_table(table, rules, path, section, error, optional=frozenset(rules))


def parse_overrides(assignments: list[str], where: str = "--set") -> dict[str, object]:
    """``KEY=VALUE`` assignments (a key of configs/cmpc.toml, bare or as ``section.key``) as overrides
    for :meth:`CmpcConfig.replace`; the values are checked there."""
    out: dict[str, object] = {}
    for text in assignments:
        key, value = parse_assignment(text, where, ConfigError)
        section, _, name = key.rpartition(".")
        _refuse_retired([name], where)
        if name not in _SECTION_OF:
            raise ConfigError(f"{where} {key}: unknown key (the keys of configs/cmpc.toml)")
        if section and section != _SECTION_OF[name]:
            raise ConfigError(f"{where} {key}: {name} is in [{_SECTION_OF[name]}], not [{section}]")
        out[name] = value
    return out


# section -> key -> rule: the file's layout and every key's type and range.
SCHEMA: dict[str, dict[str, Rule]] = {
    "model": {"dt_s": number(0.01, 1.0), "horizon_steps": integer(1, 200), "attitude_tau_s": number(0.01, 2.0),
              "gravity_m_s2": number(1.0, 20.0), "max_thrust_to_weight": number(1.01, 20.0),
              "linear_drag_per_mass_1_s": number(0.0, 10.0), "thrust_delay_s": number(0.0, 1.0),
              "disturbance_gain": number(0.0, 1.0),
              "disturbance_max_m_s2": number(0.0, 50.0)},
    "limits": {"tilt_cmd_max_rad": number(0.01, 1.5), "thrust_min": number(0.0, 1.0), "thrust_max": number(0.0, 1.0),
               "tilt_max_rad": number(0.01, 1.5), "min_altitude_m": number(-1e4, 1e5),
               "max_speed_m_s": number(0.0, 1e3)},
    "cost": {"state_weights": vector(8, 0.0), "input_weights": vector(3, 0.0), "nominal_weight": number(0.0, 1e6),
             "contingency_weight": number(0.0, 1e6)},
    "obstacles": {"ownship_radius_m": number(0.0, 100.0), "gamma": number(1.0, 2.0),
                  "gamma_time": choice("seconds", "steps"), "safety_margin_m": number(0.0, 100.0),
                  "clearance": choice("euclidean", "l1"), "reachability_margin": flag(),
                  "max_intruders": integer(1, 64), "vertical_sense_m": number(0.0, 100.0)},
    "solver": {"solver": choice("fast", "exact"), "exact_gap": number(0.0, 1.0),
               "fast_max_nodes": integer(1, 1_000_000), "exact_max_nodes": integer(1, 10_000_000),
               "settle_rounds": integer(1, 20),
               "solve_budget_ms": number(1.0, 10_000.0), "solve_budget_nodes": integer(0, 10_000_000),
               "ballistic_max_speed_m_s": number(0.0, 100.0)},
    "tracking": {"tracker": choice("none", "kalman"), "tracker_accel_sigma_m_s2": number(0.0, 100.0),
                 "tracker_min_position_sigma_m": number(1e-4, 100.0),
                 "tracker_min_velocity_sigma_m_s": number(1e-4, 100.0),
                 "tracker_unknown_position_sigma_m": number(1e-4, 1e4),
                 "tracker_unknown_velocity_sigma_m_s": number(1e-4, 1e3), "uncertainty_sigmas": number(0.0, 10.0),
                 "ownship_error_sigmas": number(0.0, 10.0)},
}
_SECTION_OF = {key: section for section, rules in SCHEMA.items() for key in rules}
# keys an earlier build read, and why they are gone: a file that still sets one is told so
RETIRED = {key: "retired: the recovery is solved exactly by the search's dual active-set solver, not OSQP; "
                "remove the key" for key in ("eps_abs", "eps_rel", "max_iter", "osqp_rho", "osqp_rho_tolerance")}


def _refuse_retired(keys, where_: str) -> None:
    for key in keys:
        if key in RETIRED:
            raise ConfigError(f"{where_}: {key}: {RETIRED[key]}")


# Named sets of keys over the controller's file (`--preset`). The file is the paper's CMPC; `robust`
# turns on every piece of the robust CMPC at the settings the encounter campaign measured
# (docs/decisions.md, "Safe under uncertainty"): the tracker, regions grown by 1 sigma of each
# intruder's and of our own prediction error, the disturbance estimate and the thrust delay.
PRESETS: dict[str, dict[str, object]] = {
    "robust": {"tracker": "kalman", "tracker_accel_sigma_m_s2": 1.0, "uncertainty_sigmas": 1.0,
               "ownship_error_sigmas": 1.0, "disturbance_gain": 0.2, "thrust_delay_s": 0.021},
}


def load_cmpc_config(path: str | Path | None = None, preset: str | None = None) -> CmpcConfig:
    """Read and validate a controller TOML file (default ``configs/cmpc.toml``), then ``preset``'s
    keys over it (:data:`PRESETS`; None: the file as it is)."""
    if preset is not None and preset not in PRESETS:
        raise ConfigError(f"--preset {preset}: no such preset (one of {', '.join(PRESETS)})")
    cfg = _load(path)
    return cfg.replace(PRESETS[preset], f"--preset {preset}") if preset else cfg


def _load(path: str | Path | None) -> CmpcConfig:
    path = Path(path) if path is not None else DEFAULT_CMPC_CONFIG
    doc = read_toml(path, ConfigError)
    for section, table in doc.items():
        if isinstance(table, dict):
            _refuse_retired(table, f"{path}: [{section}]")
    sections = check_document(doc, SCHEMA, path, ConfigError)
    return _validated({k: v for table in sections.values() for k, v in table.items()}, str(path))


def _validated(values: dict, source: str) -> CmpcConfig:
    out = {key: SCHEMA[_SECTION_OF[key]][key].check(values[key], where(source, _SECTION_OF[key], key), ConfigError)
           for key in _SECTION_OF}
    cfg = CmpcConfig(**out)
    if cfg.uncertainty_sigmas > 0.0 and cfg.tracker == "none":
        raise ConfigError(f"{source}: uncertainty_sigmas needs a tracker (tracker = \"kalman\"): without one "
                          "no intruder has a covariance to grow its region by")
    if cfg.thrust_delay_s >= cfg.dt_s:
        raise ConfigError(f"{source}: thrust_delay_s must be shorter than a step (dt_s = {cfg.dt_s:g})")
    if cfg.thrust_min >= cfg.thrust_max:
        raise ConfigError(f"{source}: thrust_min must be below thrust_max")
    if cfg.exact_max_nodes < cfg.fast_max_nodes:
        raise ConfigError(f"{source}: exact_max_nodes must be at least fast_max_nodes (exact is never cut shorter)")
    if cfg.solve_budget_nodes and not cfg.fast_max_nodes <= cfg.solve_budget_nodes <= cfg.exact_max_nodes:
        raise ConfigError(f"{source}: solve_budget_nodes must be 0 (none) or within [fast_max_nodes, exact_max_nodes]")
    if not cfg.thrust_min <= cfg.hover_thrust <= cfg.thrust_max:
        raise ConfigError(f"{source}: hover thrust {cfg.hover_thrust:g} is outside [thrust_min, thrust_max]")
    return cfg
