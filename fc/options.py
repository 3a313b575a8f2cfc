"""Command-line options that the controller and the ground tools share (field origin, positions);
the Zenoh options are every process's, in :mod:`broadcast.options`."""

from __future__ import annotations

import argparse
import math

from broadcast.options import OptionError
from fc.frames import Origin


def add_origin_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument("--origin", metavar="LAT,LON,ALT",
                   help="field origin: degrees, degrees, metres above the WGS-84 ellipsoid "
                        "(default configs/field.toml)")


def origin_from_args(args) -> Origin:
    try:
        return Origin.parse(args.origin) if args.origin else Origin.load()
    except ValueError as e:
        raise OptionError(str(e)) from None


def parse_ned(text: str, option: str) -> tuple[float, float, float]:
    """``N,E,D`` in metres."""
    try:
        n, e, d = (float(x) for x in text.split(","))
    except ValueError:
        raise OptionError(f"{option}: expected N,E,D in metres, got {text!r}") from None
    if not all(math.isfinite(x) for x in (n, e, d)):
        raise OptionError(f"{option}: values must be finite, got {text!r}")
    return n, e, d


TRAFFIC_SOURCES = ("zenoh", "mavlink", "remote-id")


def traffic_sources(text: str) -> str:
    """``--traffic-source``: known names, joined by commas (``both``: zenoh,mavlink), in a fixed order."""
    names = {n.strip() for n in text.replace("both", "zenoh,mavlink").split(",")}
    unknown = names - set(TRAFFIC_SOURCES)
    if unknown or not names:
        raise argparse.ArgumentTypeError(f"{text!r}: sources are {', '.join(TRAFFIC_SOURCES)} (or both), joined by "
                                         "commas")
    return ",".join(n for n in TRAFFIC_SOURCES if n in names)
