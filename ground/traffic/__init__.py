"""Simulated traffic: the aircraft a scenario specifies (spec), flown and broadcast (sim, pure),
and `cmpc traffic`, which publishes them over Zenoh (app)."""
