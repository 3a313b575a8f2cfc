"""Our own broadcast: the ownship's state on Zenoh, as every aircraft sends it."""

from __future__ import annotations

from typing import TYPE_CHECKING

from broadcast import wire
from fc.frames import Origin, ned_to_geodetic

if TYPE_CHECKING:  # a bus is anything with ``ns`` and ``put(key, payload)``: Zenoh's, or lockstep's
    from broadcast.bus import ZenohBus


class OwnshipBroadcaster:
    """Publishes our own state as every aircraft does, at most ``rate_hz`` times a second."""

    def __init__(self, bus: ZenohBus, own_id: str, origin: Origin, radius_m: float, rate_hz: float = 20.0,
                 fleet_key: bytes | None = None):
        self.bus, self.id, self.origin, self.radius_m = bus, wire.check_id(own_id), origin, radius_m
        self.period_us = int(1e6 / rate_hz)
        self.fleet_key = fleet_key
        self.key = wire.traffic_key(bus.ns, own_id)
        self.seq = 0
        self._last_us: int | None = None

    def maybe_publish(self, t_us: int, pos_ned_m, vel_ned_m_s) -> bool:
        if self._last_us is not None and (t_us - self._last_us < self.period_us or t_us <= self._last_us):
            return False
        lat, lon, alt = ned_to_geodetic(pos_ned_m, self.origin)
        state = wire.TrafficState(self.id, int(t_us), lat, lon, alt, tuple(float(v) for v in vel_ned_m_s),
                                  self.radius_m, 0.5, 0.8, 0.2, self.seq)
        self.bus.put(self.key, state.encode(self.fleet_key))
        self.seq += 1
        self._last_us = t_us
        return True
