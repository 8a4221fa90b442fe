"""``minmpc bench --service``: the service's latency, measured from outside by a loopback probe.

The probe is one process playing both the simulator and the pilot of a
lockstep-pilot service (``minmpc service --lockstep-pilot --arm``, Zenoh
telemetry and the MCAP log on, as in a SITL run):

1. it sends the state of step k (ODOMETRY + MINMPC_ROTOR_SPEED of its own
   plant, :class:`minmpc.sim.plant.QuadrotorPlant`) to the service's
   simulator link;
2. it waits for the service's telemetry of that state on the ground-station
   link (the pilot's view), then sends MANUAL_CONTROL and starts the clock;
3. it stops the clock when HIL_ACTUATOR_CONTROLS for step k arrives: that is
   **MANUAL_CONTROL arrival → rotor command out** as a ground station and a
   simulator see it (two loopback datagrams, MAVLink parsing on both sides,
   the service's feedback phase and its command encoding);
4. it applies the command to its plant and goes on.

The service reports, in its ``summary.json`` (``service_overhead_ms``, written by
its recorder), the per-step wall time of its own work besides the RTI: MAVLink
in and out, the frame conversion, the step's hand-off to the recorder process
(which does the log, the summary and Zenoh), the pilot authority and stick
mapping; ``service_overhead_cpu_ms`` the same in thread CPU time.

Sticks: the scenario's emulated pilot (eq 12-13) flying the probe's plant,
computed outside the timed interval, through MANUAL_CONTROL's encoding as
``minmpc pilot`` sends it.
"""

from __future__ import annotations

import json
import math
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from minmpc.bench import percentile_stats
from minmpc.gcsclient import send_gcs_heartbeat
from minmpc.model import QuadrotorModel, hover_state
from minmpc.proto.link import MavlinkUdp
from minmpc.proto.manual import encode_manual_control
from minmpc.sim.plant import QuadrotorPlant
from minmpc.sim.scenario import builtin_scenario, open_scenario
from minmpc.sim.simproc import encode_state_messages

STEP_TIMEOUT_S = 5.0
"""Each wait of the probe is bounded: a service that stops answering fails the benchmark, it never hangs it."""
START_TIMEOUT_S = 120.0
"""The service's start-up (its controller built, its recorder started: the ports are written then), s."""


class ServiceBenchError(RuntimeError):
    """The service did not start, or stopped answering the probe."""


def run_service_bench(steps: int = 1333, scenario: Path | None = None, zenoh: bool = True,
                      rotor_factor: str | None = None) -> dict:
    """Run the probe for ``steps`` lockstep steps against a fresh service process; returns the figures.

    ``zenoh`` False runs the service with ``--no-zenoh`` (to see what the telemetry costs)."""
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps!r}")
    sc = open_scenario(str(scenario or builtin_scenario("helix-novice")), rotor_factor)
    model = sc.model()
    p = model.params
    with tempfile.TemporaryDirectory(prefix="minmpc-servicebench-") as tmp:
        out = Path(tmp) / "service"
        log_path = Path(tmp) / "service.log"
        # every port bound where it is used, 0 = the kernel's choice (no free-port race): the probe's simulator
        # end here, the service's ground-station and Zenoh ends by the service, read from service-ports.json
        sim = MavlinkUdp("udpin:127.0.0.1:0", source_system=1, source_component=200)
        gcs: MavlinkUdp | None = None
        with log_path.open("w") as logf:
            proc = subprocess.Popen(
                [sys.executable, "-m", "minmpc", "service", "--scenario", str(sc.path), "--gcs",
                 "udpin:127.0.0.1:0", "--sim", f"udpout:127.0.0.1:{sim.local_port}", "--lockstep-pilot",
                 "--arm", "--out", str(out), "--rotor-factor", sc.rotor_factor.value,
                 *(["--zenoh-listen", "tcp/127.0.0.1:0"] if zenoh else ["--no-zenoh"])],
                stdout=logf, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        try:
            gcs_port = _service_gcs_port(out / "service-ports.json", proc, log_path)
            gcs = MavlinkUdp(f"udpout:127.0.0.1:{gcs_port}", source_system=255, source_component=190)
            latency = _probe(sim, gcs, model, sc, steps, proc, log_path)
        finally:
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
            try:
                proc.wait(20)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5)
            sim.close()
            if gcs is not None:
                gcs.close()
        summary_path = out / "summary.json"
        if not summary_path.exists():
            raise ServiceBenchError(f"the service wrote no summary; last lines of its log:\n"
                                    f"{log_path.read_text()[-2000:]}")
        summary = json.loads(summary_path.read_text())
    lat = np.array(latency) * 1e3
    return {"steps": len(lat), "scenario": sc.name,
            "manual_control_to_command_ms": percentile_stats(lat),
            "service_overhead_ms": summary["service_overhead_ms"],
            "service_overhead_cpu_ms": summary["service_overhead_cpu_ms"],
            "service_overhead_split_ms": summary["service_overhead_split_ms"],
            "service_rti_ms": summary["rti_ms"],
            "service_feedback_ms": summary["feedback_ms"],
            "service_qp_iter": summary["qp_iter"],
            "service_torque_abs_max_nm": summary["torque_abs_max_nm"],
            "tau_hover_nm": p.tau_hover_nm}


def _service_gcs_port(ports_file: Path, proc: subprocess.Popen, log_path: Path) -> int:
    """The ground-station port the service bound (its ``service-ports.json``), within START_TIMEOUT_S."""
    deadline = time.monotonic() + START_TIMEOUT_S
    while time.monotonic() < deadline:
        try:
            return int(json.loads(ports_file.read_text())["gcs"])
        except (OSError, ValueError, KeyError):  # not yet written, or half-written
            pass
        if proc.poll() is not None:
            raise ServiceBenchError(f"the service exited with status {proc.returncode} before binding its "
                                    f"ground-station port; last lines of its log:\n{log_path.read_text()[-2000:]}")
        time.sleep(0.02)
    raise ServiceBenchError(f"the service reported no ground-station port within {START_TIMEOUT_S:g} s")


def _wait(link: MavlinkUdp, pred, what: str, proc: subprocess.Popen, log_path: Path):
    deadline = time.monotonic() + STEP_TIMEOUT_S
    while time.monotonic() < deadline:
        m = link.recv(min(0.05, max(deadline - time.monotonic(), 0.0)))
        if m is not None and pred(m):
            return m
        if m is None and proc.poll() is not None:
            raise ServiceBenchError(f"the service exited with status {proc.returncode} while the probe waited for "
                                    f"{what}; last lines of its log:\n{log_path.read_text()[-2000:]}")
    raise ServiceBenchError(f"no {what} from the service within {STEP_TIMEOUT_S:g} s")


def _probe(sim: MavlinkUdp, gcs: MavlinkUdp, model: QuadrotorModel, sc, steps: int, proc: subprocess.Popen,
           log_path: Path) -> list[float]:
    import dataclasses

    from minmpc.inproc import make_pilot
    from minmpc.ocp import OcpSettings
    from minmpc.pilot import StickMapping

    p = model.params
    dt = 0.015
    plant = QuadrotorPlant(model, hover_state(p, np.asarray(sc.start_pos_m, float)), dt, 0.001)
    tau = np.full(4, p.tau_hover_nm)
    pilot = make_pilot(sc, model, dataclasses.replace(OcpSettings(), deadline_s=math.inf))
    pilot.reset(0.0, plant.state)
    mapping = StickMapping(p, math.radians(sc.pilot.max_tilt_deg))
    # the service waits for a ground station before it processes states (lockstep)
    t0 = time.monotonic()
    while True:
        send_gcs_heartbeat(gcs)
        if gcs.recv(0.2, ("HEARTBEAT",)) is not None:
            break
        if proc.poll() is not None or time.monotonic() - t0 > 60.0:
            raise ServiceBenchError(f"the service did not come up; last lines of its log:\n"
                                    f"{log_path.read_text()[-2000:]}")
    # our simulator side is udpin: it learns the service's address from its first frame (a 1 Hz HEARTBEAT)
    _wait(sim, lambda m: m.get_type() == "HEARTBEAT", "HEARTBEAT on the simulator link", proc, log_path)
    latency: list[float] = []
    last_hb = time.monotonic()
    for k in range(steps):
        t_us = k * 15_000
        for m in encode_state_messages(sim.mav, t_us, k, plant.state, tau, None):
            sim.send(m)
        t_ms = t_us // 1000
        _wait(gcs, lambda m: m.get_type() == "ATTITUDE" and m.time_boot_ms == t_ms, f"ATTITUDE of step {k}",
              proc, log_path)
        cmd = pilot.command(k * dt, plant.state)
        x, y, z, r = encode_manual_control(mapping.to_sticks(cmd.roll_rad, cmd.pitch_rad, cmd.thrust_n_for(p)))
        msg = gcs.mav.manual_control_encode(1, x, y, z, r, 0)
        t_send = time.perf_counter()
        gcs.send(msg)
        cmd = _wait(sim, lambda m: m.get_type() == "HIL_ACTUATOR_CONTROLS" and m.time_usec == t_us,
                    f"HIL_ACTUATOR_CONTROLS of step {k}", proc, log_path)
        latency.append(time.perf_counter() - t_send)
        tau = np.array(cmd.controls[:4], float) * p.tau_max_nm
        plant.advance(tau)
        if time.monotonic() - last_hb >= 1.0:
            send_gcs_heartbeat(gcs)
            last_hb = time.monotonic()
    return latency


def format_report(r: dict) -> str:
    lines = [f"service probe: {r['steps']} lockstep steps of {r['scenario']} (ms)"]
    for key in ("manual_control_to_command_ms", "service_overhead_ms", "service_overhead_cpu_ms", "service_rti_ms",
                "service_feedback_ms"):
        v = r[key]
        lines.append(f"  {key:30s} median {v['median']:.3f}  p90 {v['p90']:.3f}  p99 {v['p99']:.3f}  "
                     f"max {v['max']:.3f}")
        if key == "service_overhead_cpu_ms":
            lines.append("  service_overhead_ms by kind (median): " + ", ".join(
                f"{part} {st['median']:.3f}" for part, st in r["service_overhead_split_ms"].items()))
    return "\n".join(lines)

