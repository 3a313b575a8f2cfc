"""Wind in the simulated vehicle: the mean wind's convention, Dryden turbulence of the stated
intensity, its effect through the drag, and a flight that is the same for the same seed."""

import dataclasses

import numpy as np
import pytest

from ground.scenario import spec
from ground.scenario.lockstep import run_fast
from sitl.app import parse_wind
from sitl.config import ConfigError, Wind, load_vehicle_config
from sitl.vehicle import Vehicle
from sitl.wind import Wind as Air
from sitl.wind import dryden_scales, mean_wind_ned

CFG = load_vehicle_config()


def test_the_mean_wind_blows_from_its_direction():
    assert mean_wind_ned(2.0, 90.0) == pytest.approx([0.0, -2.0, 0.0])  # from the east: air moves west
    assert mean_wind_ned(3.0, 0.0) == pytest.approx([-3.0, 0.0, 0.0])


def test_turbulence_has_the_dryden_intensities():
    air = Air(Wind(speed_m_s=2.0, direction_deg=0.0, turbulence_w20_m_s=2.0, seed=4), 10.0, 0.02)
    samples = np.array([air.step() for _ in range(300_000)]) - air.mean
    _, _, sigma_uv, sigma_w = dryden_scales(10.0, 2.0)
    assert samples.std(axis=0) == pytest.approx([sigma_uv, sigma_uv, sigma_w], rel=0.2)
    assert abs(samples[:, 2].mean()) < 0.2 * sigma_w
    calm = Air(Wind(speed_m_s=2.0, direction_deg=0.0, turbulence_w20_m_s=0.0), 10.0, 0.02)
    assert all(np.array_equal(calm.step(), mean_wind_ned(2.0, 0.0)) for _ in range(10))


def test_the_wind_carries_a_hovering_vehicle_through_its_drag():
    windy = dataclasses.replace(CFG, wind=Wind(speed_m_s=2.0, direction_deg=90.0))
    drift = []
    for cfg in (CFG, windy):
        v = Vehicle(cfg, (0.0, 0.0, -10.0), airborne=True)
        v.set_attitude_target(np.array([1.0, 0.0, 0.0, 0.0]), cfg.hover_thrust)
        v.step(4000)  # 10 s level at hover thrust
        drift.append(v.velocity)
    assert np.linalg.norm(drift[0][:2]) < 1e-6
    assert drift[1][1] == pytest.approx(-2.0, abs=0.05) and abs(drift[1][0]) < 1e-6  # it moves with the air


def _flight(wind: Wind) -> np.ndarray:
    vcfg = dataclasses.replace(CFG, wind=wind)
    scn = spec.load("hold-pass")
    return run_fast(scn, scn.variants[-1], vehicle_cfg=vcfg, solver="fast").trajectory.own_pos


def test_wind_changes_the_flight_and_a_seed_repeats_it():
    gusty = Wind(speed_m_s=1.5, direction_deg=200.0, turbulence_w20_m_s=3.0, seed=1)
    a, b = _flight(gusty), _flight(gusty)
    assert np.array_equal(a, b)
    calm, other = _flight(Wind()), _flight(dataclasses.replace(gusty, seed=2))
    n = min(len(a), len(calm), len(other))
    assert np.abs(a[:n] - calm[:n]).max() > 0.05 and np.abs(a[:n] - other[:n]).max() > 0.01


def test_wind_options_are_checked(tmp_path):
    assert parse_wind("3,270,light", 2) == Wind(3.0, 270.0, 7.7, 2)
    assert parse_wind("2,90") == Wind(2.0, 90.0, 0.0, 0)
    for bad in ("3", "a,b", "3,270,hurricane", "-1,0", "3,999", "nan,0"):
        with pytest.raises(ConfigError, match="--wind"):
            parse_wind(bad)
    text = (CFG.source and open(CFG.source).read())
    f = tmp_path / "vehicle.toml"
    f.write_text(text.replace("speed_m_s = 0.0                          # mean wind", "speed_m_s = -2.0"))
    with pytest.raises(ConfigError, match=r"\[wind\] speed_m_s: must be within"):
        load_vehicle_config(f)
    start, end = text.index("[wind]"), text.index("[noise]")
    f.write_text(text[:start] + text[end:])  # a vehicle file without [wind]: no wind
    assert load_vehicle_config(f).wind == Wind()
