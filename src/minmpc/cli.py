"""``minmpc`` command line: scenario runs, benchmark, log export.

Every subcommand has ``--help`` stating units, defaults and its exit codes, and
the common options ``-v/--verbose`` and ``-q/--quiet`` (before or after the
subcommand).  Exit codes (:mod:`minmpc.cliconv`): 0 on success, 1 when a run
fails otherwise (a failed process, an interrupt), 2 on bad input (unreadable
scenario, bad option, an output path that cannot be written), always as one
line on stderr, 3 when the vehicle collided (as ``minmpc sim``).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import re
import sys
from pathlib import Path

from minmpc import __version__
from minmpc.signals import interruptible
from minmpc.cliconv import (EXIT_BAD_INPUT, EXIT_COLLIDED, EXIT_OK, EXIT_RUN_FAILED, OutputPathError,
                            add_common_options, add_scenario_arguments, configure_logging, delay_ms,
                            exit_codes_epilog, in_option_terms, output_dir, output_file, scenario_argument)

__all__ = ["EXIT_BAD_INPUT", "EXIT_COLLIDED", "EXIT_OK", "EXIT_RUN_FAILED", "build_parser", "main"]

RUN_OPTIONS = {"inject_solver_delay_s": "--inject-solver-delay-ms", "blend": "--no-blend",
               "deadline_s": "--no-deadline", "stop_on_collision": "--continue-after-collision"}
"""RunOptions' and SitlOptions' fields whose option is not the field's name with dashes."""

OUTCOME_EXIT = {"completed": EXIT_OK, "collision": EXIT_COLLIDED}
"""A run's outcome as its exit code; any other outcome (interrupted) is EXIT_RUN_FAILED."""

log = logging.getLogger("minmpc")


def _resolve_scenario(arg: str) -> Path:
    from minmpc.sim.scenario import resolve_scenario

    return resolve_scenario(arg)


def _cmd_scenario_run(args: argparse.Namespace) -> int:
    from minmpc.inproc import RunOptions, run_scenario_inproc
    from minmpc.sim.scenario import ScenarioError, open_scenario

    try:
        sc = open_scenario(args.scenario, args.rotor_factor, args.safety_mode)
    except (ScenarioError, ValueError) as exc:
        print(f"minmpc: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if args.sitl:
        from minmpc.sitl import SitlError, SitlOptions, run_scenario_sitl

        try:
            opts_sitl = SitlOptions(realtime=args.realtime, blend=not args.no_blend, steps=args.steps,
                                    rotor_factor=args.rotor_factor, safety_mode=args.safety_mode,
                                    latency_compensation=args.latency_compensation,
                                    inject_solver_delay_s=args.inject_solver_delay_ms / 1000.0)
        except ValueError as exc:
            print(f"minmpc: {in_option_terms(args.parser, str(exc), RUN_OPTIONS)}", file=sys.stderr)
            return EXIT_BAD_INPUT
        try:
            summary = run_scenario_sitl(sc.path, output_dir(args.out), opts_sitl)
        except SitlError as exc:
            print(f"minmpc: SITL run failed: {exc}", file=sys.stderr)
            return EXIT_RUN_FAILED
        print(json.dumps(summary, indent=2) if args.json else
              f"{sc.name} (SITL): {summary['outcome']}; {summary['steps']} steps, max deviation "
              f"{summary['max_deviation_m']:.3f} m, lambda mean {summary['lambda_mean']:.3f}, overruns "
              f"{summary['overruns']} (latest stage flown {summary.get('late_stage_max', 0)}, "
              f"{summary.get('skipped_states', 0)} states passed over); wrote {args.out}")
        _report(args)
        return OUTCOME_EXIT.get(summary["outcome"], EXIT_RUN_FAILED)
    deadline = math.inf if args.no_deadline else None
    try:
        opts = RunOptions(blend=not args.no_blend, steps=args.steps, deadline_s=deadline,
                          stop_on_collision=not args.continue_after_collision,
                          inject_solver_delay_s=args.inject_solver_delay_ms / 1000.0)
    except ValueError as exc:
        print(f"minmpc: {in_option_terms(args.parser, str(exc), RUN_OPTIONS)}", file=sys.stderr)
        return EXIT_BAD_INPUT
    out = output_dir(args.out)
    result = run_scenario_inproc(sc, out, opts)
    if args.json:
        print(json.dumps(result.summary, indent=2))
    else:
        s = result.summary
        print(f"{sc.name} ({s['pilot']}, {'blend' if s['blend'] else 'no blend'}): {result.outcome.value}; "
              f"{s['steps']} steps, max deviation {s['max_deviation_m']:.3f} m (r = {s['tube_radius_m']} m), "
              f"outside tube {100 * s['fraction_outside_tube']:.1f} %, lambda mean {s['lambda_mean']:.3f}, "
              f"RTI median {s['rti_ms']['median']:.2f} ms, p99 {s['rti_ms']['p99']:.2f} ms; "
              f"wrote {out / 'summary.json'}")
    _report(args)
    return OUTCOME_EXIT.get(result.outcome.value, EXIT_RUN_FAILED)


def _report(args: argparse.Namespace) -> None:
    """The run's figures and report (``minmpc report``), unless ``--no-report``; never fails the run."""
    if args.no_report:
        return
    from minmpc.report import report_after_run

    path = report_after_run(Path(args.out))
    if path is not None and not args.json:
        print(f"report: {path}")


def _cmd_scenario_list(args: argparse.Namespace) -> int:
    from minmpc.sim.scenario import builtin_scenario, list_builtin_scenarios

    for name in list_builtin_scenarios():
        print(f"{name}\t{builtin_scenario(name)}")
    return EXIT_OK


def _cmd_bench(args: argparse.Namespace) -> int:
    from minmpc.bench import run_bench

    if args.service:
        from minmpc.servicebench import ServiceBenchError, format_report, run_service_bench

        try:
            r = run_service_bench(steps=args.steps, scenario=_resolve_scenario(args.scenario),
                                  rotor_factor=args.rotor_factor)
        except ServiceBenchError as exc:
            print(f"minmpc bench --service: {exc}", file=sys.stderr)
            return EXIT_RUN_FAILED
        print(json.dumps(r, indent=2) if args.json else format_report(r))
        return EXIT_OK

    result = run_bench(steps=args.steps, scenario=_resolve_scenario(args.scenario), compare=not args.no_compare,
                       rotor_factor=args.rotor_factor, safety_mode=args.safety_mode)
    from minmpc.bench import format_report as format_bench

    print(json.dumps(result, indent=2) if args.json else format_bench(result))
    return EXIT_OK


def _run_log(arg: str) -> Path | None:
    """A run directory's ``log.mcap`` or the given .mcap file; None (reported) if missing."""
    src = Path(arg)
    if src.is_dir():
        src = src / "log.mcap"
    if not src.is_file():
        print(f"minmpc: no log at {src}", file=sys.stderr)
        return None
    return src


def _cmd_log_export(args: argparse.Namespace) -> int:
    from minmpc.service.runlog import export_csv

    src = _run_log(args.log)
    if src is None:
        return EXIT_BAD_INPUT
    out = output_dir(args.out) if args.out else src.parent
    for p in export_csv(src, out):
        print(p)
    return EXIT_OK


def _cmd_log_sticks(args: argparse.Namespace) -> int:
    import math as _m

    from minmpc.model import QuadrotorParams
    from minmpc.pilot import StickMapping, StickSample, write_stick_file
    from minmpc.service.runlog import read_steps

    src = _run_log(args.log)
    if src is None:
        return EXIT_BAD_INPUT
    mapping = StickMapping(QuadrotorParams(), _m.radians(args.max_tilt_deg))
    params = mapping.params
    samples = []
    for msg in read_steps(src):
        pil = msg["pilot"]
        thrust_n = 4.0 * params.c_t * float(pil["omega_khz"][0]) ** 2
        samples.append(StickSample(float(msg["t_s"]), mapping.to_sticks(pil["roll_rad"], pil["pitch_rad"], thrust_n)))
    write_stick_file(output_file(args.out), samples)
    print(f"wrote {len(samples)} stick samples to {args.out}")
    return EXIT_OK


PLAIN_EXITS = exit_codes_epilog(EXIT_OK, EXIT_BAD_INPUT)
RUN_EXITS = exit_codes_epilog(EXIT_OK, EXIT_RUN_FAILED, EXIT_BAD_INPUT, EXIT_COLLIDED, say={
    EXIT_OK: "the run completed",
    EXIT_RUN_FAILED: "interrupted, or (--sitl) a process failed or the run timed out"})


def build_parser() -> argparse.ArgumentParser:
    from minmpc.sim.scenario import add_rotor_factor_option, add_safety_mode_option

    parser = argparse.ArgumentParser(
        prog="minmpc",
        description="Mixed-initiative real-time NMPC for a human-piloted quadrotor (Carlos, Franchi, Oriolo, "
                    "RA-L 2021). Frames: z-up inertial, FLU body; rotor speeds in kHz, torques in N·m.",
        epilog=exit_codes_epilog(EXIT_OK, EXIT_RUN_FAILED, EXIT_BAD_INPUT, EXIT_COLLIDED,
                                 extra="Each subcommand's --help states its own."))
    add_common_options(parser)
    parser.add_argument("--version", action="version", version=f"minmpc {__version__}")
    # -v/-q also after the subcommand (minmpc scenario run ... -v); inherit keeps a -v given before it
    common = argparse.ArgumentParser(add_help=False)
    add_common_options(common, inherit=True)
    sub = parser.add_subparsers(dest="command", required=True)

    for name, what in (("sim", "the quadrotor simulator process (MAVLink, lockstep or real time)"),
                       ("service", "the controller daemon (ground-station link, simulator link, Zenoh)"),
                       ("pilot", "the joystick-bridge pilot process (emulator or replay -> MANUAL_CONTROL)"),
                       ("watch", "print a running service's Zenoh telemetry as JSON lines"),
                       ("soak", "a long lockstep SITL run with the service's memory watched"),
                       ("report", "the paper's figures (Figs 3-6) and a report from one or more run directories"),
                       ("sweep", "a grid of scenario runs on a process pool or a Dask cluster, with Fig 7"),
                       ("telemetry", "a live terminal dashboard of a running service's Zenoh telemetry"),
                       ("joystick", "a USB gamepad bridged to MANUAL_CONTROL for the service"),
                       ("rerun", "a flight (run log or live telemetry) as a Rerun recording (.rrd)")):
        sub.add_parser(name, help=f"{what}; see 'minmpc {name} --help'", add_help=False)
    sc = sub.add_parser("scenario", help="run or list scenarios", parents=[common], epilog=PLAIN_EXITS)
    scs = sc.add_subparsers(dest="scenario_command", required=True)
    run = scs.add_parser(
        "run", parents=[common], help="run one scenario", epilog=RUN_EXITS,
        description="Run a scenario's closed loop (Δt = 15 ms controller, 1 ms RK4 plant) and write "
                    "DIR/summary.json and DIR/log.mcap (per-step log, JSON-schema'd MCAP).")
    add_scenario_arguments(run)
    mode = run.add_mutually_exclusive_group()
    mode.add_argument("--inproc", action="store_true", default=True,
                      help="plant, pilot, controller and blender in this one process: the default, so the "
                           "flag changes nothing (kept for scripts that spell it out)")
    mode.add_argument("--sitl", action="store_true",
                      help="simulator, service and pilot as three processes talking MAVLink 2 on 127.0.0.1 "
                           "(lockstep unless --realtime)")
    run.add_argument("--realtime", action="store_true",
                     help="with --sitl: wall-clock simulator and 50 Hz pilot instead of lockstep")
    run.add_argument("--out", required=True, help="output directory (created if missing)")
    run.add_argument("--json", action="store_true", help="print summary.json to stdout")
    run.add_argument("--no-blend", action="store_true",
                     help="fix λ = 1 − 1e-4: the pilot alone through the same controller")
    run.add_argument("--steps", type=int, default=None,
                     help="number of 15 ms controller steps (default: duration_s / 0.015)")
    run.add_argument("--no-deadline", action="store_true",
                     help="never treat a slow RTI step as an overrun (reproducible offline runs; default: a "
                          "step slower than Δt = 15 ms flies its late plan from the stage at which it is ready)")
    run.add_argument("--continue-after-collision", action="store_true",
                     help="keep flying after a collision (default: stop the run there)")
    run.add_argument("--no-report", action="store_true",
                     help="do not draw the figures and report at the end (default: as 'minmpc report DIR')")
    add_rotor_factor_option(run)
    run.add_argument("--latency-compensation", action="store_true",
                     help="with --sitl --realtime: the service's --latency-compensation (a solver slower than the "
                          "period solved from the predicted state, its plan sent with each command; default off)")
    add_safety_mode_option(run)
    run.add_argument("--inject-solver-delay-ms", type=delay_ms, default=0.0, metavar="MS",
                     help="fault injection: make every RTI feedback phase this much slower, ms (default 0); "
                          "steps over the deadline then fly their late plans (docs/controller.md). In process, "
                          "or with --sitl --realtime (passed to the service; lockstep has no deadline: exit 2)")
    run.set_defaults(func=_cmd_scenario_run, parser=run)
    lst = scs.add_parser("list", help="list the built-in scenarios", parents=[common], epilog=PLAIN_EXITS)
    lst.set_defaults(func=_cmd_scenario_list)

    bench = sub.add_parser(
        "bench", parents=[common], help="time the RTI step on the helix-novice closed loop",
        epilog=exit_codes_epilog(EXIT_OK, EXIT_RUN_FAILED, EXIT_BAD_INPUT,
                                 say={EXIT_RUN_FAILED: "--service: the service process failed"}),
        description="Run the helix-novice closed loop in process (no log) and report RTI step times in ms "
                    "(median, p90, p99, max of prep + feedback as seen from Python), their split "
                    "(linearization, Riccati factorization, QP solver calls, Python), the share of steps the "
                    "Riccati fast path solved, and the same loop with HPIPM on every step for the ratio.")
    bench.add_argument("--steps", type=int, default=1333, help="RTI steps (default 1333 = 20 s; minimum 1)")
    add_scenario_arguments(bench, default="helix-novice")
    bench.add_argument("--json", action="store_true", help="print the figures as JSON")
    add_rotor_factor_option(bench)
    add_safety_mode_option(bench)
    bench.add_argument("--service", action="store_true",
                       help="instead: start a lockstep-pilot service process and time MANUAL_CONTROL arrival -> "
                            "rotor command out from a loopback probe playing simulator and pilot, plus the "
                            "service's per-step work besides the RTI (summary service_overhead_ms)")
    bench.add_argument("--no-compare", action="store_true",
                       help="skip the second run with HPIPM on every step (default: fly it and report the ratio)")
    bench.set_defaults(func=_cmd_bench, parser=bench)

    lg = sub.add_parser("log", help="run logs", parents=[common], epilog=PLAIN_EXITS)
    lgs = lg.add_subparsers(dest="log_command", required=True)
    exp = lgs.add_parser("export", parents=[common], epilog=PLAIN_EXITS,
                         help="export a run's MCAP log as CSV (steps.csv, summary.csv)")
    exp.add_argument("log", help="a run directory (containing log.mcap) or an .mcap file")
    exp.add_argument("--csv", action="store_true", default=True,
                     help="CSV output: the default and only format, so the flag changes nothing (kept for "
                          "scripts that spell it out)")
    exp.add_argument("--out", default=None, help="output directory (default: next to the log)")
    exp.set_defaults(func=_cmd_log_export)
    stk = lgs.add_parser("sticks", parents=[common], epilog=PLAIN_EXITS,
                         help="turn a run's pilot inputs into a replayable stick CSV",
                         description="Write the pilot's νʳ of a run as normalized sticks (t_s, roll, pitch, thrust; "
                                     "roll/pitch in [-1, 1] = ±max tilt, thrust in [0, 1] of 4 C_T Ω̄²).")
    stk.add_argument("log", help="a run directory (containing log.mcap) or an .mcap file")
    stk.add_argument("--out", required=True, help="CSV file to write")
    stk.add_argument("--max-tilt-deg", type=float, default=25.0, help="full-stick tilt, degrees (default 25)")
    stk.set_defaults(func=_cmd_log_sticks)
    return parser


# Process subcommands own their full argument parsers (and --help).
PROCESS_COMMANDS = {
    "sim": "minmpc.sim.simproc",
    "service": "minmpc.service.daemon",
    "pilot": "minmpc.pilotproc",
    "watch": "minmpc.watch",
    "soak": "minmpc.soak",
    "report": "minmpc.report",
    "sweep": "minmpc.sweepcli",
    "telemetry": "minmpc.dashboard",
    "joystick": "minmpc.joystick",
    "rerun": "minmpc.rerunrec",
}


COMMON_FLAGS = re.compile(r"^(?:-v+|--verbose|-q|--quiet)$")
"""The common options as they may stand before a process command (``minmpc -v report ...``)."""


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    lead = 0
    while lead < len(argv) and COMMON_FLAGS.match(argv[lead]):
        lead += 1
    if lead < len(argv) and argv[lead] in PROCESS_COMMANDS:
        import importlib

        # the common options given before the command are the command's own (each has -v/-q)
        return int(importlib.import_module(PROCESS_COMMANDS[argv[lead]]).main(argv[:lead] + argv[lead + 1:]))
    parser = build_parser()
    args = parser.parse_args(argv)
    if hasattr(args, "scenario_option"):
        scenario_argument(args.parser, args)
    configure_logging(args)
    if getattr(args, "steps", None) is not None and args.steps < 1:
        parser.error("--steps must be >= 1")
    try:
        with interruptible():  # (Ctrl-C / kill -INT stop a run also where SIGINT was inherited ignored)
            return int(args.func(args))
    except KeyboardInterrupt:
        print("minmpc: interrupted", file=sys.stderr)
        return EXIT_RUN_FAILED
    except (OutputPathError, ValueError) as exc:
        # bad input found once running (a scenario, a stick file, a setting: ScenarioError, PilotError and
        # the settings' checks are ValueErrors naming what is wrong): one line; the traceback with -vv
        log.debug("bad input", exc_info=exc)
        print(f"minmpc: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT


if __name__ == "__main__":
    sys.exit(main())
