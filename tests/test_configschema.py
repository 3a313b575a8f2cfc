"""The loaders' shared schema helper: one message form naming the file, section and key."""

import math

import pytest

from configschema import check_document, choice, flag, integer, number, read_toml, vector


class BadConfigError(ValueError):
    pass


SCHEMA = {"motor": {"time_constant_s": number(0.001, 1.0), "poles": integer(2, 64), "spin": choice("cw", "ccw"),
                    "enabled": flag(), "offset_m": vector(3), "mass_kg": number(gt=0.0)}}
GOOD = {"time_constant_s": 0.02, "poles": 14, "spin": "cw", "enabled": True, "offset_m": [0, 0.1, -0.2],
        "mass_kg": 0.03}


def check(**changes):
    table = dict(GOOD, **changes)
    for key in [k for k, v in changes.items() if v is None]:
        del table[key]
    return check_document({"motor": table}, SCHEMA, "m.toml", BadConfigError)


def test_a_good_table_comes_back_typed():
    out = check()["motor"]
    assert out["offset_m"] == (0.0, 0.1, -0.2) and isinstance(out["time_constant_s"], float) and out["poles"] == 14


@pytest.mark.parametrize(("changes", "message"), [
    ({"time_constant_ms": 20}, "m.toml: [motor] time_constant_ms: unknown key (wrong unit? this file expects "
                               "'time_constant_s')"),
    ({"colour": 1}, "m.toml: [motor] colour: unknown key"),
    ({"poles": None}, "m.toml: [motor] poles: missing key"),
    ({"time_constant_s": 2.0}, "m.toml: [motor] time_constant_s: must be within [0.001, 1.0], got 2.0"),
    ({"time_constant_s": "fast"}, "m.toml: [motor] time_constant_s: expected a number, got 'fast'"),
    ({"time_constant_s": True}, "expected a number, got True"),
    ({"mass_kg": math.nan}, "m.toml: [motor] mass_kg: must be finite, got nan"),
    ({"mass_kg": 10**400}, "mass_kg: must be finite"),
    ({"mass_kg": 0.0}, "m.toml: [motor] mass_kg: must be > 0.0, got 0.0"),
    ({"poles": 14.0}, "m.toml: [motor] poles: expected an integer, got 14.0"),
    ({"spin": "up"}, "m.toml: [motor] spin: expected one of cw, ccw, got 'up'"),
    ({"enabled": 1}, "m.toml: [motor] enabled: expected true or false, got 1"),
    ({"offset_m": [0, 0]}, "m.toml: [motor] offset_m: expected a list of 3 numbers, got [0, 0]"),
    ({"offset_m": [0, 0, math.inf]}, "offset_m: must be finite"),
])
def test_every_problem_names_file_section_and_key(changes, message):
    with pytest.raises(BadConfigError) as e:
        check(**changes)
    assert message in str(e.value) and str(e.value).startswith("m.toml: [motor] "), str(e.value)


def test_sections_and_files():
    with pytest.raises(BadConfigError, match=r"^m.toml: rotor: unknown section$"):
        check_document({"motor": GOOD, "rotor": {}}, SCHEMA, "m.toml", BadConfigError)
    with pytest.raises(BadConfigError, match=r"^m.toml: motor: missing section$"):
        check_document({}, SCHEMA, "m.toml", BadConfigError)
    with pytest.raises(BadConfigError, match=r"\[motor\]: expected a table"):
        check_document({"motor": 3}, SCHEMA, "m.toml", BadConfigError)


def test_unreadable_files(tmp_path):
    with pytest.raises(BadConfigError, match="no such file"):
        read_toml(tmp_path / "absent.toml", BadConfigError)
    bad = tmp_path / "bad.toml"
    bad.write_text("a = = 1")
    with pytest.raises(BadConfigError, match=r"bad.toml: not valid TOML"):
        read_toml(bad, BadConfigError)
