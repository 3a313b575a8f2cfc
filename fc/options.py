"""Command-line options that several processes share (Zenoh, field origin, fleet key, positions).

Defined in ``fc`` so that ``fc`` and ``ground`` use the same names and checks (``ground`` may
import ``fc``; ``fc`` never imports ``ground`` or ``sitl``).
"""

from __future__ import annotations

import argparse
import math

from broadcast import wire
from fc.frames import Origin


class OptionError(ValueError):
    """A bad command-line option; the message names it."""


def add_zenoh_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--ns", default="cmpc", metavar="NS", help="Zenoh key namespace (default cmpc)")
    p.add_argument("--zenoh-connect", action="append", metavar="EP",
                   help="Zenoh endpoint to connect to, repeatable (default tcp/127.0.0.1:7447, the local router)")
    p.add_argument("--zenoh-listen", action="append", metavar="EP",
                   help="Zenoh endpoint to listen on, repeatable (default tcp/127.0.0.1:0)")
    p.add_argument("--zenoh-config", metavar="FILE", help="Zenoh JSON5 config (default configs/zenoh.json5)")
    p.add_argument("--fleet-key", metavar="FILE",
                   help="shared fleet key: sign what is sent, accept only correctly signed reports")


def add_origin_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument("--origin", metavar="LAT,LON,ALT",
                   help="field origin: degrees, degrees, metres above the WGS-84 ellipsoid "
                        "(default configs/field.toml)")


def bus_from_args(args, mode: str = "peer"):
    """The :class:`broadcast.bus.ZenohBus` the options ask for (imported here: the modules that only need
    this file's option parsing stay free of Zenoh)."""
    from broadcast.bus import ZenohBus

    try:
        return ZenohBus(args.ns, mode, args.zenoh_connect, args.zenoh_listen, args.zenoh_config)
    except ValueError as e:
        raise OptionError(str(e)) from None


def origin_from_args(args) -> Origin:
    try:
        return Origin.parse(args.origin) if args.origin else Origin.load()
    except ValueError as e:
        raise OptionError(str(e)) from None


def fleet_key_from_args(args) -> bytes | None:
    if not args.fleet_key:
        return None
    try:
        return wire.read_fleet_key(args.fleet_key)
    except (OSError, ValueError) as e:
        raise OptionError(f"--fleet-key: {e}") from None


def parse_ned(text: str, option: str) -> tuple[float, float, float]:
    """``N,E,D`` in metres."""
    try:
        n, e, d = (float(x) for x in text.split(","))
    except ValueError:
        raise OptionError(f"{option}: expected N,E,D in metres, got {text!r}") from None
    if not all(math.isfinite(x) for x in (n, e, d)):
        raise OptionError(f"{option}: values must be finite, got {text!r}")
    return n, e, d
