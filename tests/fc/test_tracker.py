"""The Kalman filter per intruder and the track table that feeds it."""

import dataclasses

import numpy as np
import pytest

from broadcast import wire
from fc.frames import Origin, ned_to_geodetic
from fc.tracker import KalmanTrack, TrackerConfig
from fc.tracks import TrackTable

CFG = TrackerConfig(accel_sigma_m_s2=0.5)
ORIGIN = Origin(47.397742, 8.545594, 488.0)


def _line(t_s: float) -> tuple[np.ndarray, np.ndarray]:
    """A scripted intruder: north-east at (1.0, 0.5) m/s from (5, -3, -10)."""
    vel = np.array([1.0, 0.5, 0.0])
    return np.array([5.0, -3.0, -10.0]) + vel * t_s, vel


def test_the_filter_converges_on_a_noisy_line_and_beats_the_raw_reports():
    rng = np.random.default_rng(3)
    sigma = 0.2
    pos, vel = _line(0.0)
    f = KalmanTrack(CFG, 0, pos + rng.normal(0, sigma, 3), vel + rng.normal(0, 0.1, 3), (sigma, sigma, 0.1))
    raw, filtered, nees = [], [], []
    for k in range(1, 101):  # 10 Hz for 10 s
        t = k * 0.1
        pos, vel = _line(t)
        z = pos + rng.normal(0, sigma, 3)
        f.update(round(t * 1e6), z, vel + rng.normal(0, 0.1, 3), (sigma, sigma, 0.1))
        if k > 50:
            error = f.x[:, 0] - pos
            raw.append(np.linalg.norm(z - pos))
            filtered.append(np.linalg.norm(error))
            nees.append(float(np.sum(error ** 2 / f.P[:, 0, 0])))
    assert np.mean(filtered) < 0.5 * np.mean(raw)
    assert f.x[:, 1] == pytest.approx([1.0, 0.5, 0.0], abs=0.08)
    # what it claims is what it is: the normalized squared error averages the 3 of its 3 axes (it is
    # conservative here, its acceleration noise unused by a straight line)
    assert 0.3 < np.mean(nees) < 4.5


def test_the_covariance_grows_through_a_dropout_and_shrinks_when_reports_return():
    pos, vel = _line(0.0)
    f = KalmanTrack(CFG, 0, pos, vel, (0.1, 0.1, 0.05))
    for k in range(1, 21):
        p, v = _line(k * 0.1)
        f.update(k * 100_000, p, v, (0.1, 0.1, 0.05))
    settled = KalmanTrack.position_sigma(f.P)
    grown = [KalmanTrack.position_sigma(f.at(2_000_000 + k * 500_000)[1]) for k in range(1, 5)]
    assert np.all(np.diff(np.array(grown)[:, 0]) > 0) and grown[0][0] > settled[0]  # nothing heard: it grows
    x, _ = f.at(4_000_000)
    assert x[:, 0] == pytest.approx(_line(4.0)[0], abs=1e-6)  # ... and predicts on along the line
    p, v = _line(4.0)
    f.update(4_000_000, p, v, (0.1, 0.1, 0.05))
    assert KalmanTrack.position_sigma(f.P)[0] < grown[-1][0]


def test_a_late_report_does_not_move_the_filter_back():
    pos, vel = _line(0.0)
    f = KalmanTrack(CFG, 0, pos, vel, (0.1, 0.1, 0.05))
    p, v = _line(1.0)
    f.update(1_000_000, p, v, (0.1, 0.1, 0.05))
    before = (f.t_us, f.x.copy(), f.P.copy())
    assert not f.update(500_000, pos + 5.0, vel, (0.1, 0.1, 0.05))  # older than the filter, and far off
    assert f.t_us == before[0] and np.array_equal(f.x, before[1]) and np.array_equal(f.P, before[2])
    assert f.late == 1


def _report(aid: str, t_us: int, pos, vel, sigma: float = 0.2, seq: int = 0) -> tuple[str, bytes]:
    lat, lon, alt = ned_to_geodetic(pos, ORIGIN)
    state = wire.TrafficState(aid, t_us, lat, lon, alt, tuple(vel), 0.3, sigma, sigma, 0.1, seq)
    return wire.traffic_key("test", aid), state.encode()


def test_the_track_table_hands_out_the_filter_at_the_snapshot_s_instant():
    """A report 0.3 s old when it arrives: without a tracker the track is where the report said;
    with one, where the filter predicts the intruder to be now, from the report's own time stamp."""
    plain, tracked = TrackTable(ORIGIN), TrackTable(ORIGIN, tracker=CFG)
    for k in range(10):
        t = k * 0.1
        pos, vel = _line(t)
        for table in (plain, tracked):
            table.offer(*_report("i1", round(t * 1e6), pos, vel, seq=k), round((t + 0.3) * 1e6))
    now = round(1.2 * 1e6)  # the last report is of t = 0.9 s
    (raw,), (filt,) = plain.snapshot(now), tracked.snapshot(now)
    truth = _line(1.2)[0]
    assert np.linalg.norm(raw.pos_ned_m - _line(0.9)[0]) < 1e-3          # as reported
    assert np.linalg.norm(filt.pos_ned_m - truth) < 0.15                 # where it is now
    assert filt.received_us == now and filt.pos_sigma_m is not None and raw.pos_sigma_m is None


def test_a_report_without_accuracies_is_taken_as_unknown_and_ads_b_for_its_coarse_time():
    """Accuracy 0 says unknown (ADS-B as decoded here): the filter takes the configured unknown
    sigmas, not its floor; an ADS-B report's time is known to a second, so its position is also off
    by its speed times that."""
    from broadcast.reports import ADSB, REMOTE_ID, TIME_UNCERTAINTY_S, ZENOH, Heard
    from fc.tracks import filter_accuracies

    cfg = TrackerConfig(unknown_position_sigma_m=2.0, unknown_velocity_sigma_m_s=0.7)
    f = KalmanTrack(cfg, 0, np.zeros(3), np.zeros(3), (0.0, 0.0, 0.0))
    assert np.sqrt(f.P[:, 0, 0]) == pytest.approx([2.0, 2.0, 2.0]) and np.sqrt(f.P[:, 1, 1]) == pytest.approx(0.7)
    state = wire.TrafficState("a", 0, 0.0, 0.0, 10.0, (3.0, 4.0, -1.0), 0.3, 0.0, 0.0, 0.0, 0)
    h, v, vel = filter_accuracies(Heard(state, 0, ADSB), cfg)
    assert h == pytest.approx(np.hypot(2.0, 5.0 * TIME_UNCERTAINTY_S[ADSB]))
    assert v == pytest.approx(np.hypot(2.0, 1.0 * TIME_UNCERTAINTY_S[ADSB])) and vel == 0.0
    assert filter_accuracies(Heard(state, 0, ZENOH), cfg) == (0.0, 0.0, 0.0)  # a broadcast's own time is exact
    # Remote ID: its categories as 1-sigma (here < 1 m: 0.5 m), its time to 0.1 s along the velocity
    rid = dataclasses.replace(state, pos_acc_h_m=0.5, pos_acc_v_m=0.5, vel_acc_m_s=0.15)
    h, v, vel = filter_accuracies(Heard(rid, 0, REMOTE_ID), cfg)
    assert (h, v, vel) == (pytest.approx(np.hypot(0.5, 5.0 * 0.1)), pytest.approx(np.hypot(0.5, 0.1)), 0.15)
