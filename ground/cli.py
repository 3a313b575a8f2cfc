"""`cmpc`: the one command-line entry point of the stack.

Each subcommand lives in the module that implements it; this file only wires them together, so
`cmpc --help` lists everything and `cmpc <command> --help` explains every option with its unit.
"""

from __future__ import annotations

import os

# Set before numpy loads (this module starts every process): OpenBLAS's worker threads spin while
# they wait for work, and the controller's many small matrix products kept one spinning all the
# time -- `cmpc fc` used 113 % CPU instead of 15 % (measured), starving the other processes of a
# flight on 2 cores. Small matrices gain nothing from BLAS threads. A user's own setting wins.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402 - after the thread settings
import json  # noqa: E402
import logging  # noqa: E402
import re  # noqa: E402
import sys  # noqa: E402

from fc.cmpc.config import ConfigError as CmpcConfigError  # noqa: E402
from fc.options import OptionError  # noqa: E402
from ground.signals import Terminated  # noqa: E402
from sitl.config import ConfigError  # noqa: E402


def _bench_args(p) -> None:
    size = p.add_mutually_exclusive_group()
    size.add_argument("--quick", dest="size", action="store_const", const="quick", default="full",
                      help="shorter runs (for a look; the figures in docs/benchmarks.md are the full size)")
    size.add_argument("--size", choices=("full", "quick", "tiny"), default="full",
                      help="how much each section measures (tiny: only that it runs; default: full)")
    p.add_argument("--json", metavar="FILE", help="also write the figures to FILE as JSON")
    p.add_argument("--only", metavar="SECTION", action="append",
                   help="run only this section (repeatable): physics, sitl, cmpc, exact-loop, gamma, traffic, fc, "
                        "scenario, monitor, campaign, fleet, load")
    p.set_defaults(func=_bench)


def _bench(args) -> int:
    from ground.bench import registry
    from ground.bench.section import Size
    from ground.signals import unwind_on_sigterm

    unwind_on_sigterm()  # its sections start processes: they are stopped on the way out
    unknown = sorted(set(args.only or ()) - set(registry.SECTIONS))
    if unknown:
        print(f"cmpc bench: --only {unknown[0]}: no such section (one of {', '.join(registry.SECTIONS)})",
              file=sys.stderr)
        return 2
    registry.run(args.only, Size(args.size), args.json)
    return 0


def _identify_args(p) -> None:
    p.add_argument("--vehicle", metavar="FILE", help="vehicle TOML (default: configs/vehicle.toml)")
    p.add_argument("--step-deg", type=float, default=10.0, metavar="DEG",
                   help="roll step size in degrees (default: 10)")
    p.set_defaults(func=_identify)


def _identify(args) -> int:
    from sitl.config import load_vehicle_config
    from sitl.identify import roll_step, thrust_step

    if not 0.5 <= args.step_deg <= 45.0:
        raise SystemExit("cmpc identify: --step-deg must be within [0.5, 45] degrees")
    cfg = load_vehicle_config(args.vehicle)
    r = roll_step(cfg, step_deg=args.step_deg)
    tau, rms = r.first_order_fit()
    lift = thrust_step(cfg)
    thrust_tau, thrust_rms = lift.first_order_fit()
    print(json.dumps({"tau_s": tau, "fit_rms_rad": rms, "step_deg": args.step_deg,
                      "overshoot": r.overshoot, "settling_time_10pct_s": r.settling_time_s(0.1),
                      "thrust_tau_s": thrust_tau, "thrust_fit_rms_m_s2": thrust_rms,
                      "thrust_step_fraction": 0.3}, indent=2))
    return 0


def _sitl_args(p) -> None:
    from sitl import app

    app.add_arguments(p)
    p.set_defaults(func=app.main)


def _fc_args(p) -> None:
    from fc import app

    app.add_arguments(p)
    p.set_defaults(func=app.main)


def _model_args(p) -> None:
    p.add_argument("--json", action="store_true", required=True, help="as JSON on stdout (the only format)")
    p.add_argument("--config", metavar="FILE", help="controller TOML (default: configs/cmpc.toml)")
    p.set_defaults(func=_model)


def _model(args) -> int:
    from fc.cmpc.condensed import reachability_margin
    from fc.cmpc.config import load_cmpc_config
    from fc.cmpc.instance import model_json
    from fc.cmpc.model import build_model

    cfg = load_cmpc_config(args.config)
    model = build_model(cfg)
    print(json.dumps(model_json(cfg, model, reachability_margin(model) if cfg.reachability_margin else 0.0), indent=1))
    return 0


def _solve_args(p) -> None:
    p.add_argument("instances", nargs="+", metavar="INSTANCE.json",
                   help="instance files, solved in order, one JSON line each ('-': standard input)")
    p.add_argument("--mode", choices=("fast", "exact"), default="fast",
                   help="exact: branch and bound to the certified optimum; fast: the same search cut at "
                        "fast_max_nodes QPs (its proven gap reported)")
    p.add_argument("--config", metavar="FILE", help="controller TOML (default: configs/cmpc.toml)")
    p.set_defaults(func=_solve)


def _solve(args) -> int:
    import time

    from fc.cmpc.config import ConfigError, load_cmpc_config
    from fc.cmpc.instance import InstanceError, parse_instance, plan_json

    if args.instances.count("-") > 1:
        raise SystemExit("cmpc solve: standard input ('-') can be read once")
    try:
        cfg = load_cmpc_config(args.config)
    except ConfigError as e:
        print(f"cmpc solve: {e}", file=sys.stderr)
        return 2
    failed, warmed = 0, set()
    for name in args.instances:
        try:
            text = sys.stdin.read() if name == "-" else open(name).read()
            solver, problem, _ = parse_instance(json.loads(text), cfg)
        except OSError as e:
            print(f"cmpc solve: {name}: {e.strerror}", file=sys.stderr)
            failed += 1
            continue
        except json.JSONDecodeError as e:
            print(f"cmpc solve: {name}: not valid JSON: {e}", file=sys.stderr)
            failed += 1
            continue
        except InstanceError as e:
            print(f"cmpc solve: {name}: {e}", file=sys.stderr)
            failed += 1
            continue
        # the compiled kernels load once a process (~0.5 s): before the first solve of each kind, so
        # that solve_ms is the solve's alone
        kind = (len(solver.horizons), bool(solver.obstacle_horizons))
        warmup_ms = 0.0
        if kind not in warmed:
            t0 = time.perf_counter()
            solver.warm_up()
            warmup_ms = (time.perf_counter() - t0) * 1e3
            warmed.add(kind)
        plan = solver.solve(problem, solver=args.mode)
        print(json.dumps({"instance": name, **plan_json(plan), "warmup_ms": warmup_ms}), flush=True)
    return 2 if failed else 0


def _router_args(p) -> None:
    from ground import router

    router.add_arguments(p)
    p.set_defaults(func=router.main)


def _traffic_args(p) -> None:
    from ground.traffic import app as traffic

    traffic.add_arguments(p)
    p.set_defaults(func=traffic.main)


def _monitor_args(p) -> None:
    from ground.monitor import app as monitor

    monitor.add_arguments(p)
    p.set_defaults(func=monitor.main)


def _campaign_args(p) -> None:
    from ground.campaign import cli as campaign_cli

    campaign_cli.add_arguments(p)
    p.set_defaults(func=campaign_cli.main)


def _soak_args(p) -> None:
    from ground.soak import run as soak

    soak.add_arguments(p)
    p.set_defaults(func=soak.main)


def _scenario_args(p) -> None:
    from ground.scenario import cli as scenario_cli

    scenario_cli.add_arguments(p)
    p.set_defaults(func=_scenario)


def _scenario(args) -> int:
    from ground.launch import ProcessError
    from ground.scenario import cli as scenario_cli

    try:
        return scenario_cli.main(args)
    except ProcessError as e:  # a part of the stack failed (StackError among them)
        print(f"cmpc scenario: {e}", file=sys.stderr)
        return 1
    except OSError as e:  # e.g. an --out that cannot be written
        print(f"cmpc scenario: {e.filename}: {e.strerror}" if e.filename else f"cmpc scenario: {e}",
              file=sys.stderr)
        return 1


# name: (one-line help, description, the function that adds its options). A command's module is
# imported only when that command runs (or its --help is asked), so a process starts in a fraction of a
# second instead of importing every other command's dependencies (matplotlib, numba kernels, MAVSDK).
COMMANDS = {
    "sitl": ("run a simulated quadrotor that speaks MAVLink like PX4 SITL",
             "A simulated quadrotor that behaves on the wire like a PX4 autopilot in SITL: MAVSDK, QGroundControl "
             "and MAVProxy work with it unchanged. Offboard link: binds udp 127.0.0.1:14580+I, sends to 14540+I "
             "(MAVSDK: udpin://0.0.0.0:14540+I). GCS link: binds 18570+I, sends to 14550. Stops cleanly on "
             "SIGINT/SIGTERM.", _sitl_args),
    "fc": ("run the offboard flight controller (CMPC over MAVSDK, traffic over Zenoh)",
           "The offboard flight controller: connects to the vehicle with MAVSDK, takes off or takes over, and flies "
           "the contingency MPC at 10 Hz with attitude + thrust setpoints, avoiding the aircraft it hears on "
           "<ns>/traffic/*/state. Publishes its own state and its plan; takes new goals on <ns>/fc/<id>/goal. "
           "SIGINT/SIGTERM: Hold, then exit 0 with a summary.", _fc_args),
    "router": ("run a Zenoh router for this machine",
               "A Zenoh router (a session in router mode) that the processes of a flight connect to. Multicast "
               "scouting is off. Stops cleanly on SIGINT/SIGTERM.", _router_args),
    "traffic": ("fly simulated intruders that broadcast their state over Zenoh",
                "Simulated intruders (point masses with maximum speed and acceleration) that broadcast their state "
                "on <ns>/traffic/<id>/state as aircraft do (ADS-B / Remote ID). Behaviors: line, divert, pursuit, "
                "hold, waypoints, replay. Positions are metres NED about the field origin. Clean by default: no "
                "noise, latency or drops unless asked.", _traffic_args),
    "monitor": ("the ground station: live web dashboard, operator actions, flight recording",
                "Listens like QGroundControl (MAVLink on UDP 14550, several vehicles by system id, GCS heartbeat) "
                "and on Zenoh (traffic and the controllers' plans), serves a live dashboard (loopback by default) "
                "with separation alerts and Hold / Land / new-goal actions, and records the flight (.tlog and "
                "JSONL). --once prints what it sees and exits.", _monitor_args),
    "scenario": ("the paper's experiments: list, run one, or run them all into a report",
                 "Scripted encounters from configs/scenarios/ (the paper's section IV), flown in lockstep faster "
                 "than real time (--mode fast) or over the real processes (--mode sitl).", _scenario_args),
    "campaign": ("encounter Monte Carlo: NMAC and LoWC rates and risk ratios over sampled encounters",
                 "Sample encounters from a parametric small-UAS encounter model (configs/encounters.toml), fly each "
                 "with no avoidance, the MPC and the CMPC in lockstep (on a process pool or a Ray cluster), and "
                 "report P(NMAC), P(LoWC) and risk ratios with 95 % intervals.", _campaign_args),
    "soak": ("fly the whole stack for a long time under a seeded schedule of faults",
             "Router, sitl, fc, traffic and a recording monitor fly random encounters while a seeded schedule "
             "injects link, process, input, machine and vehicle faults (one every 25 s after a 60 s warm-up). "
             "Writes soak.json and soak.md: every fault with what the stack did and how soon control came "
             "back, crashes, collisions, memory and descriptor growth, records lost, unresponsive processes.",
             _soak_args),
    "model": ("print the controller's model, weights and bounds",
              "The controller's linear model x+ = A x + B u + c at dt, with names, cost weights, bounds, tau, "
              "gamma, r0 and how x_ref/u_ref are formed.", _model_args),
    "solve": ("solve CMPC instances (JSON in, one JSON plan line each out)",
              "Solve instances: {x0: {pos_ned_m, vel_ned_m_s, roll_rad, pitch_rad}, goal: {pos_ned_m}, "
              "controller, contingency, intruders: [{id, pos_ned_m, vel_ned_m_s, radius_m, max_speed_m_s}], "
              "config: {overrides}}. Prints each plan as a JSON line (its instance named, solve_ms the "
              "solve alone, warmup_ms the kernels' load before the first of its kind); a bad instance is "
              "named on stderr and skipped; exit 2 if any was bad.", _solve_args),
    "identify": ("measure the simulated vehicle's attitude and thrust response time constants",
                 "Fly a roll step on the simulated vehicle and fit the first-order model "
                 "d(roll)/dt = (roll_cmd - roll) / tau that the controller uses; then a thrust step (30 % "
                 "above hover) and the same fit to the lift. Prints JSON.", _identify_args),
    "bench": ("run the benchmarks (ratios measured side by side in one run)",
              "Benchmarks that print ratios measured side by side in one run.", _bench_args),
}


class _Version(argparse.Action):
    """--version, looked up only when asked (reading the package metadata costs every start ~30 ms)."""

    def __call__(self, parser, namespace, values, option_string=None):
        from importlib.metadata import PackageNotFoundError, version

        try:
            text = version("cmpc-sitl")
        except PackageNotFoundError:  # run from a checkout that was never installed
            text = "unknown (not installed)"
        print(f"{parser.prog} {text}")
        parser.exit()


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The whole parser; with ``command``, only that command's options are added (and its module
    imported): the others are listed by name and help."""
    parser = argparse.ArgumentParser(
        prog="cmpc",
        description="A MAVLink SITL quadrotor stack with Contingency MPC collision avoidance.",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    parser.add_argument("--version", action=_Version, nargs=0, help="print the installed version and exit")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, (help_text, description, add_options) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=description)
        if command is None or command == name:
            add_options(p)
    return parser


def _command_of(argv: list[str]) -> str:
    """The command word of ``argv`` ("" if none): the first argument that is not a global option."""
    return next((a for a in argv if not a.startswith("-")), "")


_NEGATIVE_VECTOR = re.compile(r"^-[0-9.]")


def glue_negative_vectors(argv: list[str]) -> list[str]:
    """``--to -4,-4,-10`` -> ``--to=-4,-4,-10``: argparse takes a value that starts with '-' for an
    option unless it is a plain number, and NED vectors often start with a minus."""
    out: list[str] = []
    for arg in argv:
        if out and "," in arg and _NEGATIVE_VECTOR.match(arg) and out[-1].startswith("--") and "=" not in out[-1]:
            out[-1] = f"{out[-1]}={arg}"
        else:
            out.append(arg)
    return out


def main(argv: list[str] | None = None) -> int:
    argv = glue_negative_vectors(sys.argv[1:] if argv is None else argv)
    args = build_parser(_command_of(argv)).parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        return args.func(args)
    except (ConfigError, CmpcConfigError, OptionError) as e:
        print(f"cmpc {args.command}: {e}", file=sys.stderr)
        return 2
    except Terminated:
        return 143
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
