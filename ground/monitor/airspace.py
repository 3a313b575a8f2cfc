"""What the ground station says about the airspace: closest approaches and separation alerts.

Pure: positions and velocities (local NED, m and m/s) in, numbers and alert levels out. The
monitor's configuration (`configs/monitor.toml`) is loaded and validated here too.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from configschema import CONFIG_DIR, check_document, integer, number, read_toml

DEFAULT_MONITOR_CONFIG = CONFIG_DIR / "monitor.toml"
LEVELS = ("clear", "caution", "warning")


class MonitorConfigError(ValueError):
    """A bad monitor configuration; the message names the file and key."""


@dataclass(frozen=True)
class MonitorConfig:
    caution_m: float = 2.0
    warning_m: float = 1.0
    lookahead_s: float = 5.0
    stale_s: float = 3.0
    push_hz: float = 20.0
    trail_s: float = 30.0
    statustext_keep: int = 50


# section -> key -> rule
_SCHEMA = {
    "alerts": {"caution_m": number(0.0, 1e5), "warning_m": number(0.0, 1e5), "lookahead_s": number(0.0, 3600.0),
               "stale_s": number(0.1, 3600.0)},
    "display": {"push_hz": number(10.0, 60.0), "trail_s": number(0.0, 600.0), "statustext_keep": integer(1, 10_000)},
}


def load_monitor_config(path: str | Path | None = None) -> MonitorConfig:
    path = Path(path) if path else DEFAULT_MONITOR_CONFIG
    sections = check_document(read_toml(path, MonitorConfigError), _SCHEMA, path, MonitorConfigError)
    cfg = MonitorConfig(**{k: v for table in sections.values() for k, v in table.items()})
    if cfg.warning_m > cfg.caution_m:
        raise MonitorConfigError(f"{path}: [alerts] warning_m ({cfg.warning_m}) must not exceed "
                                 f"caution_m ({cfg.caution_m})")
    return cfg


@dataclass(frozen=True)
class Encounter:
    """One intruder seen from one ownship: separation now, closing speed and the closest approach
    if both keep their velocity (``cpa_t_s`` 0 when they are already diverging); ``worst_m``: the
    least separation from now to the end of the look-ahead, which sets the level."""

    distance_m: float
    closing_m_s: float
    cpa_t_s: float
    cpa_m: float
    worst_m: float
    level: str

    @property
    def threat(self) -> tuple[int, float]:
        """Orders encounters: the higher level first, then the smaller separation."""
        return -LEVELS.index(self.level), self.worst_m


def encounter(own_pos, own_vel, pos, vel, cfg: MonitorConfig) -> Encounter:
    rel = np.asarray(pos, float) - np.asarray(own_pos, float)
    rel_v = np.asarray(vel, float) - np.asarray(own_vel, float)
    distance = float(np.linalg.norm(rel))
    closing = -float(rel @ rel_v) / distance if distance > 1e-9 else 0.0
    v2 = float(rel_v @ rel_v)
    t_cpa = max(0.0, -float(rel @ rel_v) / v2) if v2 > 1e-12 else 0.0
    cpa = float(np.linalg.norm(rel + rel_v * t_cpa))
    # the closest approach ahead counts only within the look-ahead; nearer than that, now counts
    ahead = cpa if t_cpa <= cfg.lookahead_s else float(np.linalg.norm(rel + rel_v * cfg.lookahead_s))
    worst = min(distance, ahead)
    level = "warning" if worst < cfg.warning_m else "caution" if worst < cfg.caution_m else "clear"
    return Encounter(distance, closing, t_cpa, cpa, worst, level)


# PX4's custom modes (HEARTBEAT.custom_mode = main << 16 | sub << 24), as QGroundControl names them
_PX4_MAIN = {1: "Manual", 2: "Altitude", 3: "Position", 5: "Acro", 6: "Offboard", 7: "Stabilized", 8: "Rattitude"}
_PX4_AUTO = {1: "Ready", 2: "Takeoff", 3: "Hold", 4: "Mission", 5: "Return", 6: "Land", 8: "Follow Me",
             9: "Precision Land"}


def px4_mode_name(custom_mode: int) -> str:
    main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
    if main == 4:
        return _PX4_AUTO.get(sub, f"Auto {sub}")
    return _PX4_MAIN.get(main, f"Mode {main}.{sub}")
