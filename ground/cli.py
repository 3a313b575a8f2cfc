"""`cmpc`: the one command-line entry point of the stack.

Each subcommand lives in the module that implements it; this file only wires them together, so
`cmpc --help` lists everything and `cmpc <command> --help` explains every option with its unit.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys

from sitl.config import ConfigError


def _add_bench(sub) -> None:
    p = sub.add_parser(
        "bench", help="run the benchmarks (ratios measured side by side in one run)",
        description="Benchmarks that print ratios measured side by side in one run.")
    p.add_argument("--quick", action="store_true", help="shorter runs (for a smoke check)")
    p.add_argument("--json", metavar="FILE", help="also write the figures to FILE as JSON")
    p.add_argument("--only", metavar="SECTION", action="append",
                   help="run only this section (repeatable): physics, sitl")
    p.set_defaults(func=_bench)


def _bench(args) -> int:
    from ground import bench

    bench.run(args.only, args.quick, args.json)
    return 0


def _add_identify(sub) -> None:
    p = sub.add_parser(
        "identify", help="measure the simulated vehicle's attitude response time constant",
        description="Fly a roll step on the simulated vehicle and fit the first-order model "
                    "d(roll)/dt = (roll_cmd - roll) / tau that the controller uses. Prints JSON.")
    p.add_argument("--vehicle", metavar="FILE", help="vehicle TOML (default: configs/vehicle.toml)")
    p.add_argument("--step-deg", type=float, default=10.0, metavar="DEG",
                   help="roll step size in degrees (default: 10)")
    p.set_defaults(func=_identify)


def _identify(args) -> int:
    from sitl.config import load_vehicle_config
    from sitl.identify import roll_step

    if not 0.5 <= args.step_deg <= 45.0:
        raise SystemExit("cmpc identify: --step-deg must be within [0.5, 45] degrees")
    r = roll_step(load_vehicle_config(args.vehicle), step_deg=args.step_deg)
    tau, rms = r.first_order_fit()
    print(json.dumps({"tau_s": tau, "fit_rms_rad": rms, "step_deg": args.step_deg,
                      "overshoot": r.overshoot, "settling_time_10pct_s": r.settling_time_s(0.1)}, indent=2))
    return 0


def _add_sitl(sub) -> None:
    from sitl import app

    p = sub.add_parser(
        "sitl", help="run a simulated quadrotor that speaks MAVLink like PX4 SITL",
        description="A simulated quadrotor that behaves on the wire like a PX4 autopilot in SITL: "
                    "MAVSDK, QGroundControl and MAVProxy work with it unchanged. Offboard link: binds "
                    "udp 127.0.0.1:14580+I, sends to 14540+I (MAVSDK: udpin://0.0.0.0:14540+I). GCS link: "
                    "binds 18570+I, sends to 14550. Stops cleanly on SIGINT/SIGTERM.")
    app.add_arguments(p)
    p.set_defaults(func=app.main)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="cmpc",
        description="A MAVLink SITL quadrotor stack with Contingency MPC collision avoidance.",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for add in (_add_sitl, _add_identify, _add_bench):
        add(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        return args.func(args)
    except ConfigError as e:
        print(f"cmpc {args.command}: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
