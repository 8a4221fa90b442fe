"""``minmpc rerun``: a flight as a `Rerun <https://rerun.io>`_ recording (``.rrd`` file).

Optional: needs the Rerun SDK (``pip install "minmpc[rerun]"``, i.e. ``rerun-sdk``),
imported lazily; without it every entry point raises :class:`RerunUnavailable`
(an :class:`ImportError` whose message carries the pip command) and the command
exits with code 2.  Nothing here spawns a viewer or opens a network connection
for Rerun: the recording streams into a file sink (``RecordingStream.save``);
open the result with ``rerun FILE.rrd``.

Two sources:

* **from a log** (:func:`convert_log`, ``minmpc rerun --from-log DIR``): a run
  directory written by ``minmpc scenario run NAME --out DIR`` (or its
  ``log.mcap``), read with :func:`minmpc.report.load_run` (steps and summary
  from the MCAP log, ``summary.json`` additions, the scenario resolved from the
  log's metadata and verified against the logged reference and clearances);
* **live** (:class:`LiveRecorder`, :func:`record_live`, ``minmpc rerun --live``):
  a running service's Zenoh telemetry (``minmpc/<vehicle>/telemetry/{state,
  reference,prediction,blend}``), joined as an independent peer with the same
  loopback-only configuration as ``minmpc telemetry`` (the shipped peer config
  without its listen endpoint: multicast and gossip scouting off, explicit
  ``tcp/127.0.0.1:PORT`` connect endpoints; never ``zenoh.scout``), each payload
  decoded and validated with :func:`minmpc.proto.telemetry.decode`, until
  SIGINT/SIGTERM or ``--duration-s``.

Entities (frame {I} of :mod:`minmpc.model`: z up, metres; ``world`` is declared
``RIGHT_HAND_Z_UP``).  [L] = live only, [F] = from a log only, [S] = only when
the log's scenario resolves and matches (see :func:`minmpc.report.load_run`;
otherwise a warning and no obstacles):

* ``world/vehicle``: a Transform3D per step, translation ``pos_m``, rotation the
  quaternion of ``euler_rad`` (ZYX, body FLU -> {I}, :func:`quaternion_xyzw`);
  static body axes (TransformAxes3D, 0.15 m);
* ``world/vehicle/body``, ``world/vehicle/body/rotors``: static, in the body
  frame: the two arms (plus configuration, ``arm_m``) and rotors 1-4 at +x, +y,
  -x, -y; ``world/vehicle/sphere`` [F, S]: the collision sphere (``vehicle_radius_m``);
* ``world/trajectory/NNNNN``: the trail, line-strip blocks of :data:`TRAIL_BLOCK`
  segments; at any time t the blocks show the path flown up to t (plain
  latest-at, no blueprint needed);
* ``world/reference``: [F] the whole logged reference ``ref_pos_m`` (one static
  line strip); [L] the reference horizon (N+1 points) per step;
  ``world/reference/now``: the reference point pʳ(t) per step;
* ``world/prediction`` [L]: the MI controller's predicted positions (N+1) per step;
* ``world/tube`` [F]: a static wireframe of the tube B of radius r (summary
  ``tube_radius_m``) about the logged reference (:func:`tube_wireframe`);
  ``world/tube/now`` [F]: the ball of radius r about pʳ(t) per step;
* ``world/obstacles/I`` [F, S]: static Cylinders3D / Boxes3D; ``world/arena``
  [F, S] (wireframe box), ``world/goal`` [F, S] (the reference at ``duration_s``);
* ``plots/lambda``: the healthiness index λ (1 = pilot, 0 = task) [-];
  ``plots/deviation_m``: ‖p − pʳ‖ [m] (live: state vs reference stage 0 of the
  same step); ``plots/tube_radius_m`` [F]: r [m] (a flat line, first and last
  step); ``plots/omega_khz/I``: rotor speeds Ω_I [kHz], I = 1..4 as in the paper;
* ``summary`` [F]: the run summary as a static Markdown document.

Timelines: ``sim_time`` (a duration, the step time ``t_s`` rounded to the
nanosecond) on every temporal entity; live recordings also carry ``step``
(sequence, the controller step index) and Rerun's ``log_time`` (wall clock at
logging), from-log recordings neither (the log's data has no wall clock worth
keeping).  A default blueprint (3-D view of ``world``, plots of λ, deviation vs r
and Ω, ``sim_time`` selected) is stored in the file.

Precision: Rerun stores positions, quaternions and radii as float32 (the
log's float64 values rounded to nearest: relative error <= 2**-24 ~ 6e-8) and
scalars as float64 (exact).

Cost: a from-log conversion sends the per-step data column-wise (one
``send_columns`` per entity and per trail block); the trail stores about
:data:`TRAIL_BLOCK` / 2 points per vertex, so a log longer than
:data:`MAX_TRAIL_VERTICES` steps gets a trail of every k-th position (always
ending at the last one).  A synthetic 40,000-step log converts in about 3 s
(2 s of it reading the MCAP log) into 12 MB.  Live, every state sample adds a
trail vertex; the decoding validates every payload (``prediction`` and
``reference`` about 1.6 ms each, see :mod:`minmpc.dashboard`), which the
recorder does on its own thread, never on Zenoh's.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
import threading

from minmpc.cliconv import (EXIT_BAD_INPUT, EXIT_OK, EXIT_RUN_FAILED, add_common_options, configure_logging,
                            exit_codes_epilog)
from minmpc.proto.telemetry import DEFAULT_ENDPOINT
from minmpc.rerunlive import LiveRecorder, record_live
from minmpc.rerunlog import convert_log, default_out
from minmpc.rerunscene import (APPLICATION_ID, LIVE_TOPICS, MAX_TRAIL_VERTICES, PIP_INSTALL, TIMELINE, TRAIL_BLOCK,
                               RerunInputError, RerunUnavailable, import_rerun, quaternion_xyzw, tube_wireframe)
from minmpc.signals import stop_on_signals

log = logging.getLogger(__name__)

__all__ = [
    "APPLICATION_ID", "DEFAULT_ENDPOINT", "LIVE_TOPICS", "MAX_TRAIL_VERTICES", "PIP_INSTALL", "TIMELINE",
    "TRAIL_BLOCK", "LiveRecorder", "RerunInputError", "RerunUnavailable",
    "build_parser", "convert_log", "default_out", "import_rerun", "main", "quaternion_xyzw", "record_live",
    "tube_wireframe",
]

EXIT_FAILED = EXIT_RUN_FAILED


# ----------------------------------------------------------------------------- CLI


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="minmpc rerun",
        description="Write a flight as a Rerun recording (.rrd; open it with 'rerun FILE.rrd'; no viewer is "
                    "started, no network is used for Rerun). --from-log DIR converts a run directory written by "
                    "'minmpc scenario run NAME --out DIR': the vehicle's pose and trail, the logged reference, the "
                    "tube B of radius r around it, the scenario's obstacles and arena, and time series of λ, the "
                    "deviation ‖p − pʳ‖ and the rotor speeds. --live records a running service's Zenoh "
                    "telemetry (state, reference horizon, MI prediction, λ) until Ctrl-C or --duration-s. Units: "
                    "positions m in frame {I} (z up), time s on the 'sim_time' timeline, rotor speeds kHz, "
                    "λ in [0, 1]. "
                    f"Needs the optional Rerun SDK: {PIP_INSTALL}.",
        epilog=exit_codes_epilog(
            EXIT_OK, EXIT_RUN_FAILED, EXIT_BAD_INPUT,
            say={EXIT_OK: "written", EXIT_RUN_FAILED: "live: no Zenoh session, or no telemetry recorded",
                 EXIT_BAD_INPUT: "bad input (missing run directory or log, a cut run without summary, bad option "
                                 "or endpoint, Rerun SDK missing), one line on stderr"},
            extra="Examples: minmpc rerun --from-log runs/novice; minmpc rerun --live --connect "
                  "tcp/127.0.0.1:7447 --vehicle quad1 --out live.rrd --duration-s 60"))
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--from-log", metavar="DIR", default=None,
                     help="run directory holding log.mcap (and summary.json), or a .mcap file")
    src.add_argument("--live", action="store_true", help="record a running service's Zenoh telemetry")
    p.add_argument("--out", default=None, metavar="FILE.rrd",
                   help="recording to write (overwritten; parent folders created); default with --from-log: "
                        "DIR/rerun/run.rrd; required with --live")
    p.add_argument("--scenario", default=None,
                   help="--from-log: scenario (built-in name or TOML file) to draw obstacles from instead of the "
                        "name in the log's metadata")
    p.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                   help=f"--live: Zenoh endpoint of the service (default {DEFAULT_ENDPOINT}, the shipped config's "
                        "listen endpoint; repeatable; loopback only unless --allow-remote)")
    p.add_argument("--vehicle", default="quad1", help="--live: vehicle id, the <vehicle> key chunk (default quad1)")
    p.add_argument("--duration-s", type=float, default=None, metavar="S",
                   help="--live: stop after this many seconds of wall-clock time (default: until Ctrl-C)")
    p.add_argument("--allow-remote", action="store_true", help="--live: allow non-loopback endpoints")
    add_common_options(p)
    return p


def _fail(msg: str, code: int) -> int:
    print(f"minmpc rerun: {msg}", file=sys.stderr)
    return code


def main(argv: list[str] | None = None) -> int:
    """``minmpc rerun --from-log DIR | --live ...``; returns the exit code (0 written, 1 failed, 2 bad input)."""
    args = build_parser().parse_args(argv)
    configure_logging(args)
    try:
        import_rerun()
    except RerunUnavailable as exc:
        return _fail(str(exc), EXIT_BAD_INPUT)
    if args.from_log is not None:
        for opt in ("connect", "duration_s"):
            if getattr(args, opt) is not None:
                return _fail(f"--{opt.replace('_', '-')} applies to --live only", EXIT_BAD_INPUT)
        try:
            path = convert_log(args.from_log, args.out, scenario=args.scenario)
        except RerunInputError as exc:
            return _fail(str(exc), EXIT_BAD_INPUT)
        print(f"wrote {path}")
        return EXIT_OK

    if args.scenario is not None:
        return _fail("--scenario applies to --from-log only", EXIT_BAD_INPUT)
    if args.out is None:
        return _fail("--live needs --out FILE.rrd", EXIT_BAD_INPUT)
    if args.duration_s is not None and not (math.isfinite(args.duration_s) and args.duration_s > 0):
        return _fail(f"--duration-s must be a positive number of seconds, got {args.duration_s:g}", EXIT_BAD_INPUT)
    import zenoh

    endpoints = args.connect or [DEFAULT_ENDPOINT]
    stop = threading.Event()
    with stop_on_signals(stop):
        try:
            recorder = LiveRecorder(args.out, endpoints, args.vehicle, allow_remote=args.allow_remote)
        except RerunInputError as exc:
            return _fail(str(exc), EXIT_BAD_INPUT)
        except zenoh.ZError as exc:
            return _fail(f"cannot open a Zenoh session to {', '.join(endpoints)}: {exc}", EXIT_FAILED)
        with recorder:
            recorder.run(args.duration_s, stop=stop)
    total = sum(recorder.recorded.values())
    print(f"wrote {recorder.path}: " + ", ".join(f"{t} {n}" for t, n in recorder.recorded.items()))
    if not total:
        return _fail(f"no telemetry on minmpc/{recorder.vehicle}/telemetry/{{{','.join(LIVE_TOPICS)}}} via "
                     f"{', '.join(endpoints)} (is the service running, with Zenoh listening there?)", EXIT_FAILED)
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
