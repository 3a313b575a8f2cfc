"""The track table: the latest state of every other aircraft, in local NED, for the controller.

The rules of what is kept and refused (decoding, signing, order, staleness, capacity, ADS-B
plausibility) are every receiver's, in :mod:`broadcast.reports`; this table adds the controller's
view of each report: position and velocity in local NED about the field origin.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from broadcast.reports import Heard, ReportTable
from fc.frames import Origin, geodetic_to_ned


@dataclass(frozen=True)
class Track:
    id: str
    t_us: int                 # the report's own time stamp
    received_us: int          # when we got it
    pos_ned_m: np.ndarray
    vel_ned_m_s: np.ndarray
    radius_m: float
    seq: int | None
    source: str = "zenoh"     # zenoh | adsb | truth
    future: np.ndarray | None = None  # (M+1, 3) NED positions at the controller's steps from received_us,
                                      # where the truth is known (lockstep's oracle, which takes it at the
                                      # tick's own instant: received_us = the tick's); None: a report


class TrackTable(ReportTable):
    def __init__(self, origin: Origin, own_id: str | None = None, **rules):
        super().__init__(own_id, **rules)
        self.origin = origin

    def snapshot(self, now_us: int) -> list[Track]:
        """Live tracks, by id."""
        return self.live(now_us)

    def _view(self, heard: Heard) -> Track:
        s = heard.state
        pos = geodetic_to_ned(s.lat_deg, s.lon_deg, s.alt_m, self.origin)
        return Track(s.id, s.t_us, heard.received_us, pos, np.array(s.vel_ned_m_s), s.radius_m, s.seq, heard.source)
