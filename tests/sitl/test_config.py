"""The vehicle config loader: defaults from the source, and every kind of bad file named precisely."""

import re
from pathlib import Path

import pytest

from sitl.config import DEFAULT_VEHICLE_CONFIG, ConfigError, load_vehicle_config

TEXT = DEFAULT_VEHICLE_CONFIG.read_text()


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "vehicle.toml"
    path.write_text(text)
    return path


def test_defaults_are_luukkonen_and_the_paper(cfg):
    a = cfg.airframe
    assert (a.mass_kg, a.arm_length_m) == (0.468, 0.225)
    assert (a.thrust_coefficient_n_s2, a.drag_torque_coefficient_n_m_s2) == (2.980e-6, 1.140e-7)
    assert a.inertia_kg_m2 == (4.856e-3, 4.856e-3, 8.801e-3)
    assert a.rotor_inertia_kg_m2 == 3.357e-5
    assert a.linear_drag_kg_s == (0.25, 0.25, 0.25)
    assert cfg.hover_thrust == pytest.approx(0.25)
    assert cfg.max_thrust_n == pytest.approx(4 * 0.468 * 9.80665)
    assert a.collision_radius_m == 0.3
    assert cfg.px4["MPC_THR_HOVER"] == pytest.approx(cfg.hover_thrust)


def test_config_is_frozen(cfg):
    with pytest.raises(AttributeError):
        cfg.airframe.mass_kg = 1.0
    with pytest.raises(TypeError):
        cfg.px4["MC_ROLL_P"] = 1.0


@pytest.mark.parametrize(
    ("old", "new", "message"),
    [
        ("mass_kg = 0.468", "mass_g = 468", r"\[airframe\] mass_g: unknown key \(wrong unit\? .*'mass_kg'"),
        ("mass_kg = 0.468", "", r"\[airframe\] mass_kg: missing key"),
        ("mass_kg = 0.468", "mass_kg = 0.468\ncolour = 1", r"\[airframe\] colour: unknown key$"),
        ("mass_kg = 0.468", "mass_kg = -1.0", r"\[airframe\] mass_kg: must be > 0.0"),
        ("mass_kg = 0.468", 'mass_kg = "heavy"', r"\[airframe\] mass_kg: expected a number"),
        ("mass_kg = 0.468", "mass_kg = nan", r"\[airframe\] mass_kg: must be finite"),
        ("linear_drag_kg_s = [0.25, 0.25, 0.25]", "linear_drag_kg_s = [0.25]",
         r"linear_drag_kg_s: expected a list of 3"),
        ("physics_rate_hz = 400", "physics_rate_hz = 400.5", r"physics_rate_hz: expected an integer"),
        ("time_constant_s = 0.02", "time_constant_ms = 20", r"time_constant_ms: unknown key \(wrong unit"),
        ("MC_ROLL_P = 6.5", "MC_ROLL_P = 60.0", r"\[px4\] MC_ROLL_P \(1/s\): must be within \[.*, 12.0\]"),
        ("MC_ROLL_P = 6.5", "MC_ROLL_Q = 6.5", r"\[px4\] MC_ROLL_Q: unknown key"),
        ("[noise]", "[noize]", r"noize: unknown section"),
    ],
)
def test_bad_files_name_file_section_and_key(tmp_path, old, new, message):
    assert old in TEXT
    path = write(tmp_path, TEXT.replace(old, new, 1))
    with pytest.raises(ConfigError, match=re.escape(str(path)) + ": .*" + message):
        load_vehicle_config(path)


def test_unreadable_files(tmp_path):
    with pytest.raises(ConfigError, match="no such file"):
        load_vehicle_config(tmp_path / "absent.toml")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_vehicle_config(write(tmp_path, "mass_kg = = 1"))
