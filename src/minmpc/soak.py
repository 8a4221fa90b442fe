"""``minmpc soak`` — one long lockstep SITL run, with the service's memory watched.

Flies the ``soak-circle`` scenario (a level circle, so that the reference stays
in the arena for as long as wanted) as a normal three-process lockstep SITL
run of ``--duration-s`` simulated seconds (default 3600), samples the
service's resident memory (``VmRSS`` of ``/proc/<pid>/status``) every
``--sample-s`` wall seconds, and reports

* steps flown, solver failures, overruns, outcome;
* rejected inputs and bad frames (``service-counters.json``);
* RSS of the service and of its recorder process (``rss_mib``,
  ``recorder_rss_mib``) at the first sample 3 s after start-up (imports and loading the
  compiled code take ~1 s), at the end, its peak, and the slope of a
  least-squares line through the samples (all after start-up, with its
  standard error, and those after the first minute), per wall hour and per
  simulated hour, and as growth per control step (KiB): memory must not grow
  with time;
* the largest RTI step time (``summary.json`` ``rti_ms.max``).

The report is printed as JSON and written to ``DIR/soak.json``.  A full hour
takes about 50 minutes of wall time on a 2-core machine; it is not part of
the default test command.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import threading
import time
from pathlib import Path

import numpy as np

from minmpc.cliconv import (EXIT_BAD_INPUT, EXIT_COLLIDED, EXIT_OK, EXIT_RUN_FAILED, add_common_options,
                            add_scenario_arguments, configure_logging, exit_codes_epilog, plain_text,
                            scenario_argument)
from minmpc.sim.scenario import builtin_scenario, open_scenario
from minmpc.sitl import SitlError, SitlOptions, run_scenario_sitl

log = logging.getLogger(__name__)

PROGRESS_S = 60.0
"""Wall seconds between two progress lines (INFO of ``minmpc.soak``: shown by default, hidden by ``-q``)."""

STARTUP_S = 3.0
"""RSS samples taken in the first seconds (imports ~1 s, the cached compiled code, the first QP's allocations) are
not the steady state."""


def _rss_mib(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


RECORDER_MODULE = "minmpc.service.recorder"
"""What the service's recorder runs as (``python -m minmpc.service.recorder``): the child to sample, not the
compiler the service may start to build its code at start-up."""


def _children(pid: int) -> list[int]:
    """The recorder processes among ``pid``'s children (``-m`` :data:`RECORDER_MODULE`), from /proc; []
    where the kernel does not say."""
    try:
        kids = [int(c) for c in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    except (OSError, ValueError):
        return []
    out = []
    for c in kids:
        try:
            argv = Path(f"/proc/{c}/cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if RECORDER_MODULE.encode() in argv:
            out.append(c)
    return out


STEPS_PER_SIMULATED_H = 3600.0 / 0.015
"""Control steps in one simulated hour (Δt = 15 ms)."""


def _slope_mib_per_h(arr: np.ndarray) -> tuple[float | None, float | None]:
    """Least-squares slope of RSS (MiB) over wall time (h) of ``arr`` (n, 2) [s, MiB], and its standard
    error (MiB/h); (None, None) with fewer than 3 samples (the error: None with fewer than 4) or no spread
    in time."""
    if len(arr) < 3 or np.ptp(arr[:, 0]) <= 0:
        return None, None
    t_h = arr[:, 0] / 3600.0
    (slope, icept), res, *_ = np.polyfit(t_h, arr[:, 1], 1, full=True)
    if len(arr) < 4:
        return float(slope), None
    sigma2 = float(res[0]) / (len(arr) - 2) if len(res) else 0.0
    return float(slope), float(np.sqrt(sigma2 / np.sum((t_h - t_h.mean()) ** 2)))


def _rss_report(samples: list[tuple[float, float]], speed: float) -> dict:
    """RSS (MiB) of ``samples`` [(s since start, MiB)] after :data:`STARTUP_S`: start / end / peak, and the
    least-squares slope over all of them (``slope_mib_per_h``, with its standard error) and over those after
    the first minute, per wall hour and per simulated hour (``speed``: simulated s per wall s); the steady
    slope as growth per control step (``growth_kib_per_step``), the figure a leak of something per step
    shows up in whatever the run's length, over all samples and over their second half."""
    arr = np.array(samples) if samples else np.zeros((0, 2))
    arr = arr[arr[:, 0] >= STARTUP_S] if len(arr) else arr  # after imports and the JIT build
    late = arr[arr[:, 0] >= 60.0] if len(arr) else arr
    slope_all, stderr_all = _slope_mib_per_h(arr)
    slope, _ = _slope_mib_per_h(late)

    def per_sim_h(x: float | None) -> float | None:
        # per hour of *flight*: a lockstep run flies faster than real time, so a wall-clock slope overstates it
        return x / speed if x is not None and speed > 0 else None

    # the second half of the samples: start-up growth (allocator arenas, the first chunks' buffers) has
    # settled there, a leak has not
    half, half_err = _slope_mib_per_h(arr[len(arr) // 2:])

    def kib_per_step(x: float | None) -> float | None:
        x = per_sim_h(x)
        return None if x is None else 1024.0 * x / STEPS_PER_SIMULATED_H

    return {"start": float(arr[0, 1]) if len(arr) else None, "end": float(arr[-1, 1]) if len(arr) else None,
            "peak": float(arr[:, 1].max()) if len(arr) else None, "samples": len(arr),
            "slope_mib_per_h": slope_all, "slope_stderr_mib_per_h": stderr_all,
            "slope_mib_per_h_after_1_min": slope, "slope_mib_per_simulated_h": per_sim_h(slope),
            "growth_kib_per_step": kib_per_step(slope_all), "growth_stderr_kib_per_step": kib_per_step(stderr_all),
            "growth_kib_per_step_second_half": kib_per_step(half),
            "growth_stderr_kib_per_step_second_half": kib_per_step(half_err)}


def run_soak(out_dir: Path, duration_s: float = 3600.0, sample_s: float = 5.0,
             scenario: Path | None = None) -> dict:
    """Fly ``duration_s`` simulated seconds in lockstep SITL; returns the soak report."""
    if not (duration_s > 0 and sample_s > 0):
        raise ValueError("run_soak: duration_s and sample_s must be positive")
    samples: list[tuple[float, float]] = []
    recorder_samples: list[tuple[float, float]] = []
    stop = threading.Event()

    def watch(children) -> None:
        pid = children["service"].pid
        t0 = time.monotonic()
        seen: dict[str, float] = {}

        def loop() -> None:
            while not stop.is_set() and children["service"].poll() is None:
                rss = _rss_mib(pid)
                now = time.monotonic() - t0
                if rss is not None:
                    samples.append((now, rss))
                rec = [r for r in map(_rss_mib, _children(pid)) if r is not None]
                if rec:  # (timed from its own start: the service starts it once its controller is built)
                    seen.setdefault("recorder", now)
                    recorder_samples.append((now - seen["recorder"], sum(rec)))
                progress.tick(now, samples, recorder_samples)
                stop.wait(sample_s)

        threading.Thread(target=loop, daemon=True).start()

    steps = int(round(duration_s / 0.015))
    progress = _Progress(duration_s)
    t_wall = time.monotonic()
    try:
        summary = run_scenario_sitl(scenario or builtin_scenario("soak-circle"), out_dir,
                                    SitlOptions(steps=steps, zenoh=False, on_started=watch,
                                                timeout_s=max(600.0, 10.0 * duration_s)))
    finally:
        stop.set()
    wall = time.monotonic() - t_wall
    counters = json.loads((out_dir / "service-counters.json").read_text())
    speed = summary["duration_s"] / wall if wall > 0 else 0.0
    report = {
        "scenario": summary["scenario"],
        "simulated_s": summary["duration_s"],
        "wall_s": wall,
        "steps": summary["steps"],
        "outcome": summary["outcome"],
        "solver_failures": summary["solver_failures"],
        "overruns": summary["overruns"],
        "rejected_inputs": counters["gcs"].get("rejected_inputs", 0),
        "gcs_bad_frames": counters["gcs"]["link"]["bad_frames"],
        "sim_link_bad_frames": counters["sim_link"]["bad_frames"],
        "rss_mib": _rss_report(samples, speed),
        "recorder_rss_mib": _rss_report(recorder_samples, speed),
        "recorder": counters.get("recorder"),
        "rti_ms_max": summary["rti_ms"]["max"],
        "rti_ms_p99": summary["rti_ms"]["p99"],
        "max_deviation_m": summary["max_deviation_m"],
    }
    (out_dir / "soak.json").write_text(json.dumps(report, indent=2) + "\n")
    return report


class _Progress:
    """One line a minute of wall time (:data:`PROGRESS_S`) while a soak flies: a 50-minute run is not silent."""

    def __init__(self, duration_s: float) -> None:
        self.duration_s = duration_s
        self.next_s = PROGRESS_S

    def tick(self, now_s: float, samples: list[tuple[float, float]], recorder: list[tuple[float, float]]) -> None:
        if now_s < self.next_s:
            return
        self.next_s = now_s + PROGRESS_S
        rss = f"{samples[-1][1]:.1f} MiB (first {samples[0][1]:.1f})" if samples else "not read"
        rec = f", recorder {recorder[-1][1]:.1f} MiB" if recorder else ""
        log.info("soak: %.0f min of wall time, %g s simulated to fly in all; service RSS %s%s",
                 now_s / 60.0, self.duration_s, rss, rec)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="minmpc soak", description=plain_text(__doc__), formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=exit_codes_epilog(EXIT_OK, EXIT_RUN_FAILED, EXIT_BAD_INPUT, EXIT_COLLIDED, say={
            EXIT_OK: "the run completed (the report is printed and in DIR/soak.json)",
            EXIT_RUN_FAILED: "interrupted, or a process failed or timed out"}))
    add_scenario_arguments(p, default="soak-circle")
    p.add_argument("--out", required=True, help="output directory (logs, summary.json, soak.json)")
    p.add_argument("--duration-s", type=float, default=3600.0, help="simulated seconds, > 0 (default 3600)")
    p.add_argument("--sample-s", type=float, default=5.0,
                   help="RSS sampling period, wall seconds, > 0 (default 5)")
    add_common_options(p)
    return p


def main(argv: list[str] | None = None) -> int:
    p = build_parser()
    args = p.parse_args(argv)
    scenario_argument(p, args)
    configure_logging(args)
    for opt, value in (("--duration-s", args.duration_s), ("--sample-s", args.sample_s)):
        if not value > 0:
            print(f"minmpc soak: {opt} must be a positive number of seconds, got {value:g}", file=sys.stderr)
            return EXIT_BAD_INPUT
    try:
        scenario = open_scenario(args.scenario, None).path  # read once here: bad input before any process starts
    except ValueError as exc:
        print(f"minmpc soak: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        report = run_soak(Path(args.out), args.duration_s, args.sample_s, scenario)
    except SitlError as exc:
        print(f"minmpc soak: {exc}", file=sys.stderr)
        return EXIT_RUN_FAILED
    print(json.dumps(report, indent=2))
    return {"completed": EXIT_OK, "collision": EXIT_COLLIDED}.get(report["outcome"], EXIT_RUN_FAILED)


if __name__ == "__main__":
    sys.exit(main())
