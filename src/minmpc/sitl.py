"""SITL scenario runs: simulator, service and pilot as three processes on loopback.

``minmpc scenario run PATH --sitl --out DIR`` starts

* ``minmpc sim PATH --link udpin:127.0.0.1:0`` (lockstep by default), whose port, bound by the
  simulator itself, is read from its ``listening on udpin:127.0.0.1:<sim>`` log line,
* ``minmpc service --scenario PATH --gcs udpin:127.0.0.1:0 --sim udpout:127.0.0.1:<sim>
  --lockstep-pilot --exit-with-sim --arm --out DIR --zenoh-listen tcp/127.0.0.1:0``, whose ground-station
  port is read from the ``DIR/service-ports.json`` it writes once bound,
* ``minmpc pilot --gcs udpout:127.0.0.1:<gcs> --scenario PATH --lockstep``,

in this order, each once the one before has said its port, waits for the service to finish (it exits
when the simulator reports FINISHED or COLLIDED), then stops the others with SIGINT.  No port is chosen
by this process: each child binds port 0 and reports the port it got, so two runs started at once
cannot race for one port (:func:`free_port` picked a port and released it before the child bound it;
it stays for tests that need a fixed port in advance).  A child that exits early fails the run with a
message naming it; nothing waits without a timeout.  The service writes the same ``summary.json`` and
``log.mcap`` as an in-process run.
"""

from __future__ import annotations

import json
import logging
import os
import re
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

log = logging.getLogger(__name__)


class SitlError(RuntimeError):
    """A SITL process failed or the run timed out."""


def free_port(kind: int = socket.SOCK_DGRAM) -> int:
    """A currently free 127.0.0.1 port for UDP (default) or TCP.  Racy (another process may bind it before
    the caller's child does): only for tests that must know a port before anything listens on it;
    :func:`run_scenario_sitl` lets its children bind port 0 instead."""
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass(frozen=True)
class SitlOptions:
    """``realtime``: wall-clock simulator and 50 Hz pilot (default lockstep); ``blend``: False runs
    the service with MI_NO_BLEND = 1; ``timeout_s`` bounds the whole run; ``zenoh_port``: the
    service's Zenoh listen port on 127.0.0.1 (default 0: one the recorder binds, for nobody to connect to);
    ``zenoh_connect``: endpoints the service connects to (a subscriber that listens);
    ``steps``: override the scenario's duration; ``on_started``: called with the children {name: Popen} once all
    three are started (tests use it to inject faults); ``pilot_port``: called with the service's ground-station
    port before the pilot starts, returns the port the pilot sends to (a relay in between, for loss tests);
    ``rotor_factor``: ``--rotor-factor`` for all three processes ("jm" | "paper-literal"; None: the scenario's);
    ``safety_mode``: ``--safety-mode`` of the service (None: the scenario's ``[safety]``);
    ``latency_compensation``: ``--latency-compensation`` of the service (real time);
    ``inject_solver_delay_s``: fault injection, the service's every RTI feedback this much slower (s, in
    [0, 1]; ``--inject-solver-delay-ms`` of ``minmpc service``); real time only, since a lockstep service has
    no deadline and a slower solver would change nothing but the wall time."""

    realtime: bool = False
    blend: bool = True
    timeout_s: float = 900.0
    zenoh: bool = True
    zenoh_port: int | None = None
    zenoh_connect: tuple[str, ...] = ()
    vehicle: str = "quad1"
    steps: int | None = None
    on_started: Callable[[dict[str, subprocess.Popen]], None] | None = None
    pilot_port: Callable[[int], int] | None = None
    rotor_factor: str | None = None
    inject_solver_delay_s: float = 0.0
    safety_mode: str | None = None
    latency_compensation: bool = False

    def __post_init__(self) -> None:
        from minmpc.ocp import OcpSettings

        try:  # the range is OcpSettings' (one definition), checked before any process starts
            OcpSettings(inject_delay_s=self.inject_solver_delay_s)
        except ValueError as exc:
            raise ValueError(f"SitlOptions.inject_solver_delay_s: {exc}") from None
        from minmpc.safety import SAFETY_MODES

        if self.safety_mode is not None and self.safety_mode not in SAFETY_MODES:
            raise ValueError(f"SitlOptions.safety_mode must be one of {', '.join(SAFETY_MODES)} or None, "
                             f"got {self.safety_mode!r}")
        if self.inject_solver_delay_s > 0 and not self.realtime:
            raise ValueError("SitlOptions.inject_solver_delay_s needs realtime (--realtime): a lockstep service has no "
                             "deadline, so a slower solver would only slow the run")


@dataclass
class _Child:
    name: str
    proc: subprocess.Popen
    log_path: Path


def _spawn(name: str, args: list[str], out_dir: Path) -> _Child:
    log_path = out_dir / f"{name}.log"
    f = log_path.open("w")
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen([sys.executable, "-m", "minmpc", *args], stdout=f, stderr=subprocess.STDOUT,
                            stdin=subprocess.DEVNULL, env=env)
    f.close()
    return _Child(name, proc, log_path)


def _tail(path: Path, n: int = 15) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-n:])
    except OSError:
        return ""


def _stop(children: list[_Child], grace_s: float = 10.0) -> None:
    for c in children:
        if c.proc.poll() is None:
            c.proc.send_signal(signal.SIGINT)
    deadline = time.monotonic() + grace_s
    for c in children:
        try:
            c.proc.wait(max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            log.warning("%s did not stop on SIGINT; killing it", c.name)
            c.proc.kill()
            c.proc.wait(5)


SIM_LISTENING = re.compile(r"listening on udpin:127\.0\.0\.1:(\d+)")
"""The simulator's log line that names the port it bound (``minmpc sim --link udpin:127.0.0.1:0``)."""


def _sim_port(child: _Child) -> int | None:
    m = SIM_LISTENING.search(child.log_path.read_text(errors="replace"))
    return int(m.group(1)) if m else None


def _gcs_port(ports_file: Path) -> int | None:
    try:
        return int(json.loads(ports_file.read_text())["gcs"])
    except (OSError, ValueError, KeyError):  # not yet written, or half-written
        return None


def _await_port(what: str, read: Callable[[], int | None], children: list[_Child], deadline: float) -> int:
    """The port ``read`` finds once the newest child has bound it; SitlError if a child exits or time is up."""
    while True:
        port = read()
        if port is not None:
            return port
        for c in children:
            rc = c.proc.poll()
            if rc is not None:
                raise SitlError(f"{c.name} exited with status {rc} before {what} was bound; last lines of "
                                f"{c.log_path}:\n{_tail(c.log_path)}")
        if time.monotonic() > deadline:
            raise SitlError(f"{children[-1].name} did not report {what} in time")
        time.sleep(0.02)


def _child_args(scenario: Path, out_dir: Path, options: SitlOptions) -> tuple[list[str], list[str], list[str]]:
    """The command lines of sim, service and pilot, but for the ports they learn from one another."""
    sc = str(scenario)
    sim_args = ["sim", sc, "--link", "udpin:127.0.0.1:0"] + (["--realtime"] if options.realtime else [])
    if options.steps is not None:
        sim_args += ["--steps", str(options.steps)]
    svc_args = ["service", "--scenario", sc, "--gcs", "udpin:127.0.0.1:0", "--exit-with-sim", "--arm",
                "--out", str(out_dir), "--vehicle", options.vehicle]
    if not options.realtime:
        svc_args.append("--lockstep-pilot")
    if not options.blend:
        svc_args.append("--no-blend")
    if options.inject_solver_delay_s > 0:
        svc_args += ["--inject-solver-delay-ms", repr(1e3 * options.inject_solver_delay_s)]
    if options.zenoh:
        svc_args += ["--zenoh-listen", f"tcp/127.0.0.1:{options.zenoh_port or 0}"]
        for ep in options.zenoh_connect:
            svc_args += ["--zenoh-connect", ep]
    else:
        svc_args.append("--no-zenoh")
    pilot_args = ["pilot", "--scenario", sc]
    if not options.realtime:
        pilot_args.append("--lockstep")
    if options.rotor_factor is not None:  # one model for all three: each builds it from the scenario and this
        for args in (sim_args, svc_args, pilot_args):
            args += ["--rotor-factor", options.rotor_factor]
    if options.latency_compensation and options.realtime:
        svc_args.append("--latency-compensation")
    if options.safety_mode is not None:  # the controller's alone: simulator and pilot build no controller of it
        svc_args += ["--safety-mode", options.safety_mode]
    return sim_args, svc_args, pilot_args


def _wait_for_service(children: list[_Child], deadline: float, timeout_s: float) -> None:
    """Until the service exits (0 or 3): SitlError if it fails, another child dies, or time is up."""
    sim, service, pilot = children
    while True:
        rc = service.proc.poll()
        if rc is not None:
            break
        for c in (sim, pilot):
            crc = c.proc.poll()
            # the simulator exits by itself at the end of the scenario; anything else is a failure
            if crc is not None and not (c is sim and crc in (0, 3)):
                raise SitlError(f"{c.name} exited with status {crc} before the service finished; "
                                f"last lines of {c.log_path}:\n{_tail(c.log_path)}")
        if time.monotonic() > deadline:
            raise SitlError(f"SITL run did not finish within {timeout_s:.0f} s")
        time.sleep(0.05)
    if rc not in (0, 3):
        raise SitlError(f"service exited with status {rc}; last lines of {service.log_path}:\n"
                        f"{_tail(service.log_path)}")


def run_scenario_sitl(scenario: Path, out_dir: Path, options: SitlOptions = SitlOptions()) -> dict:
    """Run one scenario as three processes; returns the service's summary dict."""
    out_dir.mkdir(parents=True, exist_ok=True)
    ports_file = out_dir / "service-ports.json"
    ports_file.unlink(missing_ok=True)  # a previous run's ports are no news of this one
    sim_args, svc_args, pilot_args = _child_args(scenario, out_dir, options)
    children: list[_Child] = []
    t0 = time.monotonic()
    deadline = t0 + options.timeout_s
    try:
        children.append(_spawn("sim", sim_args, out_dir))
        sim_port = _await_port("its port", lambda: _sim_port(children[0]), children, deadline)
        children.append(_spawn("service", svc_args + ["--sim", f"udpout:127.0.0.1:{sim_port}"], out_dir))
        gcs_port = _await_port("its ground-station port", lambda: _gcs_port(ports_file), children, deadline)
        pilot_gcs = options.pilot_port(gcs_port) if options.pilot_port is not None else gcs_port
        children.append(_spawn("pilot", pilot_args + ["--gcs", f"udpout:127.0.0.1:{pilot_gcs}"], out_dir))
        (out_dir / "sitl-pids.json").write_text(json.dumps({c.name: c.proc.pid for c in children}) + "\n")
        if options.on_started is not None:
            options.on_started({c.name: c.proc for c in children})
        _wait_for_service(children, deadline, options.timeout_s)
    finally:
        _stop(children)
    summary_path = out_dir / "summary.json"
    if not summary_path.exists():
        raise SitlError(f"the service wrote no {summary_path}")
    summary = json.loads(summary_path.read_text())
    summary["realtime_factor"] = summary["duration_s"] / (time.monotonic() - t0)
    summary_path.write_text(json.dumps(summary, indent=2) + "\n")
    return summary
