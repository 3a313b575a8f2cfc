"""The controller's configuration: ``configs/cmpc.toml`` into a frozen, validated dataclass.

Unknown or missing keys, wrong types and out-of-range values are errors naming the file, the
section and the key. Overrides (``cmpc solve``'s instance ``config``) go through the same checks.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

CONFIG_DIR = Path(__file__).resolve().parents[2] / "configs"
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
    # [limits]
    tilt_cmd_max_rad: float = 0.6
    thrust_min: float = 0.0
    thrust_max: float = 1.0
    tilt_max_rad: float = 0.7
    min_altitude_m: float = 0.5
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
    # [solver]
    solver: str = "exact"
    exact_gap: float = 1e-4
    fast_max_nodes: int = 96
    exact_max_nodes: int = 50_000
    settle_rounds: int = 4
    solve_budget_ms: float = 60.0
    eps_abs: float = 5e-4
    eps_rel: float = 5e-4
    max_iter: int = 1200
    osqp_rho: float = 10.0
    osqp_rho_tolerance: float = 20.0
    ballistic_max_speed_m_s: float = 2.0

    @property
    def hover_thrust(self) -> float:
        return 1.0 / self.max_thrust_to_weight

    def replace(self, overrides: Mapping[str, object], where: str = "config") -> CmpcConfig:
        """A copy with ``overrides`` (flat key -> value) applied and validated."""
        values = dataclasses.asdict(self)
        for key, value in overrides.items():
            if key not in values:
                raise ConfigError(f"{where}: {key}: unknown key")
            values[key] = value
        return _validated(values, where)


# Section of every key, for the file layout and error messages.
SECTIONS: dict[str, tuple[str, ...]] = {
    "model": ("dt_s", "horizon_steps", "attitude_tau_s", "gravity_m_s2", "max_thrust_to_weight",
              "linear_drag_per_mass_1_s"),
    "limits": ("tilt_cmd_max_rad", "thrust_min", "thrust_max", "tilt_max_rad", "min_altitude_m"),
    "cost": ("state_weights", "input_weights", "nominal_weight", "contingency_weight"),
    "obstacles": ("ownship_radius_m", "gamma", "gamma_time", "safety_margin_m", "clearance",
                  "reachability_margin", "max_intruders"),
    "solver": ("solver", "exact_gap", "fast_max_nodes", "exact_max_nodes", "settle_rounds", "solve_budget_ms",
               "eps_abs", "eps_rel", "max_iter", "osqp_rho", "osqp_rho_tolerance", "ballistic_max_speed_m_s"),
}

# key -> (low, high) inclusive; None = unbounded on that side. Non-numeric keys are checked below.
_RANGES: dict[str, tuple[float | None, float | None]] = {
    "dt_s": (0.01, 1.0), "horizon_steps": (1, 200), "attitude_tau_s": (0.01, 2.0), "gravity_m_s2": (1.0, 20.0),
    "max_thrust_to_weight": (1.01, 20.0), "linear_drag_per_mass_1_s": (0.0, 10.0),
    "tilt_cmd_max_rad": (0.01, 1.5), "thrust_min": (0.0, 1.0), "thrust_max": (0.0, 1.0), "tilt_max_rad": (0.01, 1.5),
    "min_altitude_m": (-1e4, 1e5),
    "nominal_weight": (0.0, 1e6), "contingency_weight": (0.0, 1e6), "ownship_radius_m": (0.0, 100.0),
    "gamma": (1.0, 2.0), "safety_margin_m": (0.0, 100.0), "max_intruders": (1, 64),
    "exact_gap": (0.0, 1.0), "fast_max_nodes": (1, 1_000_000),
    "exact_max_nodes": (1, 10_000_000), "settle_rounds": (1, 20),
    "solve_budget_ms": (1.0, 10_000.0), "eps_abs": (1e-10, 1.0), "eps_rel": (1e-10, 1.0),
    "max_iter": (10, 1_000_000), "osqp_rho": (1e-6, 1e6), "osqp_rho_tolerance": (1.0, 1e6),
    "ballistic_max_speed_m_s": (0.0, 100.0),
}
_CHOICES = {"gamma_time": ("seconds", "steps"), "clearance": ("euclidean", "l1"), "solver": ("fast", "exact")}
_VECTORS = {"state_weights": 8, "input_weights": 3}


def load_cmpc_config(path: str | Path | None = None) -> CmpcConfig:
    """Read and validate a controller TOML file (default ``configs/cmpc.toml``)."""
    path = Path(path) if path is not None else DEFAULT_CMPC_CONFIG
    try:
        with path.open("rb") as f:
            doc = tomllib.load(f)
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such file") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML: {e}") from None
    values = {}
    for key in sorted(set(doc) - set(SECTIONS)):
        raise ConfigError(f"{path}: {key}: unknown section")
    for section, keys in SECTIONS.items():
        table = doc.get(section)
        if not isinstance(table, dict):
            raise ConfigError(f"{path}: [{section}]: missing section")
        for key in sorted(set(table) - set(keys)):
            raise ConfigError(f"{path}: [{section}] {key}: unknown key")
        for key in keys:
            if key not in table:
                raise ConfigError(f"{path}: [{section}] {key}: missing key")
            values[key] = table[key]
    return _validated(values, str(path))


def _validated(values: dict, where: str) -> CmpcConfig:
    defaults = CmpcConfig()
    out = {}
    for f in dataclasses.fields(CmpcConfig):
        key, value = f.name, values[f.name]
        here = f"{where}: {_section_of(key)}{key}"
        kind = type(getattr(defaults, key))
        if key in _VECTORS:
            n = _VECTORS[key]
            if not isinstance(value, list | tuple) or len(value) != n:
                raise ConfigError(f"{here}: expected a list of {n} numbers, got {value!r}")
            value = tuple(_number(v, here) for v in value)
            if any(v < 0 for v in value):
                raise ConfigError(f"{here}: weights must be >= 0, got {list(value)}")
        elif kind is bool:
            if not isinstance(value, bool):
                raise ConfigError(f"{here}: expected true or false, got {value!r}")
        elif kind is str:
            if value not in _CHOICES[key]:
                raise ConfigError(f"{here}: expected one of {', '.join(_CHOICES[key])}, got {value!r}")
        else:
            value = _number(value, here)
            if kind is int:
                if not float(value).is_integer():
                    raise ConfigError(f"{here}: expected an integer, got {value!r}")
                value = int(value)
            lo, hi = _RANGES[key]
            if (lo is not None and value < lo) or (hi is not None and value > hi):
                raise ConfigError(f"{here}: must be within [{lo}, {hi}], got {value}")
        out[key] = value
    cfg = CmpcConfig(**out)
    if cfg.thrust_min >= cfg.thrust_max:
        raise ConfigError(f"{where}: thrust_min must be below thrust_max")
    if cfg.exact_max_nodes < cfg.fast_max_nodes:
        raise ConfigError(f"{where}: exact_max_nodes must be at least fast_max_nodes (exact is never cut shorter)")
    if not cfg.thrust_min <= cfg.hover_thrust <= cfg.thrust_max:
        raise ConfigError(f"{where}: hover thrust {cfg.hover_thrust:g} is outside [thrust_min, thrust_max]")
    return cfg


def _section_of(key: str) -> str:
    return next(f"[{s}] " for s, keys in SECTIONS.items() if key in keys)


def _number(value: object, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ConfigError(f"{where}: expected a number, got {value!r}")
    if not math.isfinite(value):
        raise ConfigError(f"{where}: must be finite, got {value!r}")
    return value
