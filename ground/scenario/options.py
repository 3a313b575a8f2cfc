"""The controller configuration a ground command flies: ``--config FILE``, ``--preset NAME`` and
``--set KEY=VALUE``, the same for `cmpc scenario` and `cmpc campaign`."""

from __future__ import annotations

import argparse

from fc.cmpc.config import PRESETS, CmpcConfig, load_cmpc_config, parse_overrides
from ground.scenario.spec import Scenario


def add_controller_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", metavar="FILE", help="controller TOML (default configs/cmpc.toml)")
    p.add_argument("--preset", choices=sorted(PRESETS),
                   help="keys over the controller TOML: robust = the tracker, regions that grow with what is "
                        "not known, the disturbance estimate and the thrust delay (default: the file, the "
                        "paper's CMPC)")
    p.add_argument("--set", metavar="KEY=VALUE", action="append", default=[], dest="overrides",
                   help="override one key of the controller TOML, checked as the file is (repeatable; e.g. "
                        "--set gamma_time=steps --set safety_margin_m=0)")


def controller_config(args: argparse.Namespace, scn: Scenario | None = None) -> CmpcConfig:
    """--config and --preset, then the scenario's [controller] keys, then --set (so the command line
    has the last word)."""
    cfg = load_cmpc_config(args.config, args.preset)
    cfg = scn.controller_config(cfg) if scn is not None else cfg
    return cfg.replace(parse_overrides(args.overrides), "--set") if args.overrides else cfg
