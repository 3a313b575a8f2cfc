"""Strict TOML configuration: every table checked key by key against a schema of rules.

Units are in the key names (``mass_kg``, ``dt_s``): a key that differs from an expected one only in
its unit suffix is reported as a unit mistake. Unknown keys, missing keys, wrong types, values that
are not finite and values out of range are errors that name the file, the section and the key, in
one form for every loader: ``<file>: [<section>] <key>: <what is wrong>``.

Standard library only, so the vehicle (``sitl``), the controller (``fc``) and the ground tools all
use it without importing each other. Each loader passes its own error class.
"""

from __future__ import annotations

import importlib.resources
import math
import re
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

# The shipped configs/ (a package: in a checkout its folder, installed the copy the wheel carries).
CONFIG_DIR = Path(str(importlib.resources.files("configs")))

@dataclass(frozen=True)
class Rule:
    """What one key may hold: a ``kind`` (float, int, bool, str, or a vector of floats of
    ``length``), inclusive bounds ``lo``/``hi``, an exclusive lower bound ``gt``, ``choices``, or a
    ``pattern`` a string must match whole (any non-empty string without one)."""

    kind: type
    lo: float | None = None
    hi: float | None = None
    gt: float | None = None
    choices: tuple[str, ...] = ()
    length: int = 0
    pattern: str | None = None

    def check(self, value: object, where: str, error: type[Exception]):
        """``value`` as the rule reads it, or ``error("<where>: <what is wrong>")``."""
        try:
            return self.parse(value)
        except ValueError as e:
            raise error(f"{where}: {e}") from None

    def parse(self, value: object):
        """``value`` as the rule reads it; ValueError saying what is wrong (without where)."""
        if self.length:
            if not isinstance(value, list | tuple) or len(value) != self.length:
                raise ValueError(f"expected a list of {self.length} numbers, got {value!r}")
            out = tuple(_finite(v) for v in value)
            for v in out:
                self._in_range(v)
            return out
        if self.kind is bool:
            if not isinstance(value, bool):
                raise ValueError(f"expected true or false, got {value!r}")
            return value
        if self.kind is str:
            return self._text(value)
        if self.kind is int:
            if isinstance(value, bool) or not isinstance(value, int):
                raise ValueError(f"expected an integer, got {value!r}")
            self._in_range(value)
            return value
        value = _finite(value)
        self._in_range(value)
        return value

    def _text(self, value: object) -> str:
        if self.choices:
            if value not in self.choices:
                raise ValueError(f"expected one of {', '.join(self.choices)}, got {value!r}")
        elif not isinstance(value, str) or not value.strip():
            raise ValueError(f"expected a non-empty string, got {value!r}")
        elif self.pattern is not None and not re.fullmatch(self.pattern, value):
            raise ValueError(f"expected a string matching {self.pattern}, got {value!r}")
        return value

    def _in_range(self, value: float) -> None:
        if self.gt is not None and not value > self.gt:
            raise ValueError(f"must be > {self.gt}, got {value}")
        if (self.lo is not None and value < self.lo) or (self.hi is not None and value > self.hi):
            bounds = f"[{'-inf' if self.lo is None else self.lo}, {'inf' if self.hi is None else self.hi}]"
            raise ValueError(f"must be within {bounds}, got {value}")


def number(lo: float | None = None, hi: float | None = None, *, gt: float | None = None) -> Rule:
    return Rule(float, lo, hi, gt)


def integer(lo: int | None = None, hi: int | None = None) -> Rule:
    return Rule(int, lo, hi)


def vector(length: int, lo: float | None = None, hi: float | None = None, *, gt: float | None = None) -> Rule:
    return Rule(float, lo, hi, gt, length=length)


def flag() -> Rule:
    return Rule(bool)


def choice(*options: str) -> Rule:
    return Rule(str, choices=tuple(options))


def text(pattern: str | None = None) -> Rule:
    return Rule(str, pattern=pattern)


def read_toml(path: Path, error: type[Exception]) -> dict:
    """The document in ``path``; unreadable or invalid TOML is an ``error`` naming the file."""
    try:
        with path.open("rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise error(f"{path}: no such file") from None
    except OSError as e:
        raise error(f"{path}: cannot read: {e.strerror}") from None
    except UnicodeDecodeError:
        raise error(f"{path}: not valid TOML: not UTF-8 text") from None
    except tomllib.TOMLDecodeError as e:
        raise error(f"{path}: not valid TOML: {e}") from None


def parse_toml(text: str, source: Path | str, error: type[Exception]) -> dict:
    """The document in ``text`` (a file's contents carried elsewhere); invalid TOML is an ``error``
    naming ``source``."""
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise error(f"{source}: not valid TOML: {e}") from None


def parse_assignment(text: str, where: str, error: type[Exception]) -> tuple[str, object]:
    """``KEY=VALUE`` from a command line: (KEY, VALUE read as a TOML value). A VALUE that is not
    TOML (``steps``, ``l1``) is the string itself, so strings need no quotes."""
    key, sep, raw = text.partition("=")
    key, raw = key.strip(), raw.strip()
    if not sep or not key or not raw:
        raise error(f"{where}: expected KEY=VALUE, got {text!r}")
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return key, value


def to_toml(sections: Mapping[str, Mapping[str, object]]) -> str:
    """A document of ``sections`` (section -> key -> value) that :func:`read_toml` reads back as given."""
    out = []
    for section, table in sections.items():
        out.append(f"[{section}]")
        out.extend(f"{key} = {_toml_value(value)}" for key, value in table.items())
        out.append("")
    return "\n".join(out)


def _toml_value(value: object) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(value)
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"no TOML form for {value!r}")


def where(path: Path | str, section: str = "", key: str = "") -> str:
    """``<file>: [<section>] <key>`` (the parts that are given)."""
    return f"{path}: [{section}] {key}".rstrip() if section else f"{path}: {key}".rstrip(": ")


def check_keys(table: object, expected: set[str], path: Path | str, section: str,
               error: type[Exception], kind: str = "key", optional: frozenset[str] = frozenset()) -> None:
    """``table`` is a table with the ``expected`` keys, perhaps some of ``optional`` too, and no
    other (``kind``: what a key is, for the message: "key" or "section")."""
    if not isinstance(table, dict):
        raise error(f"{where(path, section)}: expected a table")
    for key in sorted(set(table) - expected - optional):
        stems = [e for e in sorted(expected | optional) if key.startswith(_stem(e) + "_") and _stem(e) != e]
        hint = f" (wrong unit? this file expects '{stems[0]}')" if stems else ""
        raise error(f"{where(path, section, key)}: unknown {kind}{hint}")
    for key in sorted(expected - set(table)):
        raise error(f"{where(path, section, key)}: missing {kind}")


def check_table(table: object, rules: Mapping[str, Rule], path: Path | str, section: str,
                error: type[Exception], optional: frozenset[str] = frozenset()) -> dict:
    """The values of ``table``, each checked against its rule: the rules' keys, those in
    ``optional`` only where given."""
    check_keys(table, set(rules) - optional, path, section, error, optional=optional)
    return {key: rule.check(table[key], where(path, section, key), error) for key, rule in rules.items()
            if key in table}


def check_document(doc: dict, schema: Mapping[str, Mapping[str, Rule]], path: Path | str,
                   error: type[Exception]) -> dict[str, dict]:
    """Every section of ``schema`` in ``doc``, and no other: section -> checked values."""
    check_keys(doc, set(schema), path, "", error, kind="section")
    return {section: check_table(doc[section], rules, path, section, error) for section, rules in schema.items()}


_UNIT_SUFFIXES = ("_n_m_s2", "_n_s2", "_kg_m2", "_kg_s", "_m_s2", "_m_s", "_rad_s", "_rad", "_kg",
                  "_hz", "_ms", "_m", "_s")


def _stem(key: str) -> str:
    for suffix in _UNIT_SUFFIXES:
        if key.endswith(suffix):
            return key[: -len(suffix)]
    return key


def _finite(value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ValueError(f"expected a number, got {value!r}")
    try:
        ok = math.isfinite(value)
    except OverflowError:  # an integer beyond float's range
        ok = False
    if not ok:
        raise ValueError(f"must be finite, got {value!r}")
    return float(value)
