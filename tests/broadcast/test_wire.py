"""The Zenoh payload schema: round trips, every rejection reason, signing, and a fuzz of the decoder."""

import dataclasses
import json
import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from broadcast import wire

STATE = wire.TrafficState("intruder-1", 1_700_000_000_000_000, 47.397742, 8.545594, 498.0, (-0.7, -0.7, 0.0),
                          0.3, 0.5, 0.8, 0.2, 7)
KEY = b"fleet-key-for-tests-only"


def test_round_trip_and_keys():
    assert wire.decode_traffic(STATE.encode(), "intruder-1") == STATE
    assert wire.traffic_key("cmpc", "a") == "cmpc/traffic/a/state"
    assert wire.id_from_key("t/x/traffic/own-1/state") == "own-1"
    assert wire.id_from_key("cmpc/traffic/own-1/plan") is None and wire.id_from_key("cmpc/fc/x/plan", "fc") == "x"
    with pytest.raises(ValueError):
        wire.traffic_key("cmpc", "a/b")
    with pytest.raises(ValueError):
        wire.check_ns("bad ns")
    plan = wire.PlanMessage("own", 5, "feasible", None, 0.8, (0.1, 0.0, 0.25), (2.0, 2.0, 0.0), 1.2,
                            (("nominal", ((0.0, 0.0, 0.0), (0.1, 0.1, 0.0))),))
    assert wire.decode_plan(plan.encode(), "own") == plan
    certified = dataclasses.replace(plan, status="optimal", solver="exact", gap=0.0, nodes=42)
    assert wire.decode_plan(certified.encode(), "own") == certified
    older = {k: v for k, v in plan.to_dict().items() if k not in ("solver", "gap", "nodes")}
    assert wire.decode_plan(json.dumps(older).encode(), "own") == plan  # without the optional fields
    for bad, reason in (({"solver": "best"}, "range"), ({"gap": -1.0}, "range"), ({"nodes": 1.5}, "type"),
                        ({"gap": float("nan")}, None)):
        out = wire.decode_plan(json.dumps(certified.to_dict() | bad).encode(), "own")
        assert isinstance(out, wire.Rejected) and (reason is None or out.reason == reason), (bad, out)
    goal = wire.GoalMessage("own", 9, (1.0, 2.0, -3.0))
    assert wire.decode_goal(goal.encode(), "own") == goal


def mutated(**changes):
    d = STATE.to_dict()
    for k, v in changes.items():
        if v is ...:
            d.pop(k)
        else:
            d[k] = v
    return json.dumps(d).encode()


@pytest.mark.parametrize(("payload", "reason"), [
    (b"\xff\xfe", "not-json"), (b"[1, 2]", "not-object"), (b"{not json", "not-json"),
    (mutated(v=2), "version"), (mutated(v=True), "version"), (mutated(v=...), "version"),
    (mutated(lat_deg=...), "missing-field"), (mutated(extra=1), "extra-field"),
    (mutated(lat_deg="47"), "type"), (mutated(lat_deg=91.0), "range"), (mutated(lat_deg=10**400), "range"),
    (mutated(vel_ned_m_s=[0, 0, -10**400]), "range"), (mutated(t_us=-1), "range"),
    (mutated(t_us=1.5), "type"), (mutated(seq=True), "type"), (mutated(vel_ned_m_s=[1, 2]), "type"),
    (mutated(vel_ned_m_s=[1, 2, 1000]), "range"), (mutated(radius_m=-0.1), "range"),
    (mutated(id="has space"), "bad-id"), (mutated(id="someone-else"), "id-mismatch"),
    (STATE.encode().replace(b"498.0", b"NaN"), "nonfinite"), (STATE.encode().replace(b"498.0", b"1e400"), "nonfinite"),
    (b" " * (wire.MAX_PAYLOAD_BYTES + 1), "too-large"),
])
def test_rejections_have_reasons(payload, reason):
    out = wire.decode_traffic(payload, "intruder-1")
    assert isinstance(out, wire.Rejected) and not out and out.reason == reason, out


def test_signing():
    signed = STATE.encode(KEY)
    assert wire.decode_traffic(signed, "intruder-1", KEY) == STATE
    assert wire.decode_traffic(signed, "intruder-1") == STATE  # without a key, a signature is ignored
    assert wire.decode_traffic(STATE.encode(), "intruder-1", KEY).reason == "unsigned"
    assert wire.decode_traffic(STATE.encode(b"another-fleet-key-000"), "intruder-1", KEY).reason == "bad-signature"
    forged = json.loads(signed)
    forged["lat_deg"] += 0.001  # a man in the middle moves the aircraft
    assert wire.decode_traffic(json.dumps(forged).encode(), "intruder-1", KEY).reason == "bad-signature"


@settings(max_examples=500, deadline=None)
@given(payload=st.binary(max_size=600))
def test_any_bytes_give_a_value_or_a_rejection(payload):
    for decode in (wire.decode_traffic, wire.decode_plan, wire.decode_goal):
        out = decode(payload, None)
        assert isinstance(out, wire.Rejected | wire.TrafficState | wire.PlanMessage | wire.GoalMessage)


json_values = st.recursive(st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=10),
                           lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner,
                                                                                       max_size=4), max_leaves=20)


@settings(max_examples=500, deadline=None)
@given(base=st.fixed_dictionaries({}, optional={k: json_values for k in STATE.to_dict()}), extra=json_values)
def test_any_json_object_gives_a_value_or_a_rejection(base, extra):
    for payload in (json.dumps(base).encode(), json.dumps(dict(STATE.to_dict(), **base)).encode(),
                    json.dumps(extra).encode()):
        out = wire.decode_traffic(payload, None)
        if isinstance(out, wire.TrafficState):
            assert all(math.isfinite(v) for v in (out.lat_deg, out.lon_deg, out.alt_m, *out.vel_ned_m_s))
        else:
            assert isinstance(out, wire.Rejected)
