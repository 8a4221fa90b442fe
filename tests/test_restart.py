"""A service killed (SIGKILL) during a real-time flight and started again takes over without a torque spike.

Real processes on 127.0.0.1 (free ports): the real-time simulator, a first
service, a ground station in a thread of this process (fixed sticks,
MANUAL_CONTROL at 25 Hz).  After FLY_S of flight the first service is killed;
a second one is started at once with the same links and ``--arm`` (a daemon
resuming a flight).  While nobody commands the simulator, its failsafe levels
the vehicle and damps its velocity (sim/failsafe.py); the second service initializes from the current state and the
applied torque the simulator reports, and takes over under the slew limit of
service/takeover.py.  What it commanded is read back from its MCAP log.
"""

from __future__ import annotations

import re
import signal

import numpy as np

from helpers.procs import GroundStation, start_minmpc, stop_all, wait_log_line, wait_sim_time
from minmpc.proto import mavlink_minmpc as mav
from minmpc.service.runlog import read_steps
from minmpc.service.takeover import TakeoverSettings
from minmpc.sitl import free_port

DT = 0.015
FLY_S, AFTER_S = 4.0, 3.5  # s of sim time: flown before the kill, and by the second service after its takeover
WAIT_S = 120.0  # wall-clock bound on any one wait: generous, a loaded machine runs the sim slower than real time
SLEW = TakeoverSettings().slew_nm_per_step
# The held torque is read from the service's log line, printed to 1e-6 N·m; the commands themselves are
# held to the limit exactly (clipped), so 1e-6 is the whole tolerance.  Step k may move s_k (the limit
# doubles every few steps, service/takeover.py).
LOG_TOL_NM = 1e-6


def _service(tag: str, gcs_port: int, sim_port: int, tmp_path, extra: list[str], machine):
    return start_minmpc(["service", "--scenario", "helix-novice", "--gcs", f"udpin:127.0.0.1:{gcs_port}",
                         "--sim", f"udpout:127.0.0.1:{sim_port}", "--out", str(tmp_path / tag), "--no-zenoh",
                         "-v", *extra], tmp_path / f"{tag}.log", machine)


def test_killed_service_restarted_mid_flight_takes_over_smoothly(tmp_path, machine):
    sim_port, gcs_port = free_port(), free_port()
    procs = []
    gcs = GroundStation(gcs_port, 0.05, 530)  # a gentle stick: the outage must not tilt the vehicle into a pillar
    try:
        first = _service("first", gcs_port, sim_port, tmp_path, ["--arm"], machine)
        procs.append(first)
        gcs.start()
        gcs.sending.set()
        assert gcs.wait_for(lambda: gcs.heartbeats, 40), (tmp_path / "first.log").read_text()[-2000:]
        sim = start_minmpc(["sim", "helix-novice", "--link", f"udpin:127.0.0.1:{sim_port}", "--realtime",
                            "--steps", "3000"], tmp_path / "sim.log", machine)
        procs.insert(0, sim)
        assert gcs.wait_for(lambda: gcs.attitudes > 5, 40), (tmp_path / "sim.log").read_text()[-2000:]
        assert wait_sim_time(gcs, FLY_S, procs, WAIT_S), (tmp_path / "first.log").read_text()[-2000:]
        first.kill()
        first.wait(10)
        second = _service("second", gcs_port, sim_port, tmp_path, ["--arm"], machine)
        procs.append(second)
        take = wait_log_line(tmp_path / "second.log", r"taking over the flight at t=([0-9.]+) s", WAIT_S, second)
        assert take, (tmp_path / "second.log").read_text()[-3000:]
        # AFTER_S of the simulator's time flown by the second service, however long it took to start
        flown = wait_sim_time(gcs, float(take.group(1)) + AFTER_S, [sim, second], WAIT_S)
        assert sim.poll() is None and second.poll() is None, (tmp_path / "second.log").read_text()[-3000:]
        assert flown, (tmp_path / "second.log").read_text()[-3000:]
        second.send_signal(signal.SIGINT)
        assert second.wait(20) == 0
    finally:
        gcs.close()
        stop_all(procs)
    assert gcs.error is None, gcs.error
    log2 = (tmp_path / "second.log").read_text()
    m = re.search(r"taking over the flight at t=([0-9.]+) s from tau = \[([^\]]+)\]", log2)
    assert m, log2[-3000:]
    t_take = float(m.group(1))
    held = np.array([float(v) for v in m.group(2).split()])
    sim_log = (tmp_path / "sim.log").read_text()
    failsafe = ": FAILSAFE, " in sim_log
    fs = re.search(r"no valid rotor command for ([0-9.]+) s .* at t=([0-9.]+) s: FAILSAFE", sim_log)
    # outage in sim time: from the last command the simulator applied to the first of the new service
    outage_s = t_take - (float(fs.group(2)) - float(fs.group(1))) if fs else float("nan")
    steps = list(read_steps(tmp_path / "second" / "log.mcap"))
    ts = np.array([s["t_s"] for s in steps])
    tau = np.array([s["tau_nm"] for s in steps])
    dev = np.array([s["deviation_m"] for s in steps])
    # the log holds the takeover and every step after it up to the SIGINT: AFTER_S of sim time at least, in
    # 15 ms steps (a step whose state came late is dropped as stale, never logged twice or out of order)
    assert abs(ts[0] - t_take) < 1e-9 and ts[-1] - ts[0] >= AFTER_S - DT - 1e-9, (ts[0], ts[-1])
    assert np.all(np.diff(ts) > 0) and np.allclose(np.diff(ts) / DT, np.round(np.diff(ts) / DT), atol=1e-6)
    d_tau = np.abs(np.diff(np.vstack([held, tau]), axis=0)).max(axis=1)  # d_tau[0]: held -> first command
    first_steps = list(read_steps(tmp_path / "first" / "log.mcap"))  # cut by SIGKILL: up to its last chunk
    normal = np.abs(np.diff(np.array([s["tau_nm"] for s in first_steps[67:]]), axis=0)).max()
    released = re.search(r"takeover slew limit (released|widened) at t=([0-9.]+) s", log2)
    print(f"\nrestart: takeover at t={t_take:.3f} s, {outage_s:.2f} s after the last command "
          f"({'after' if failsafe else 'before'} the simulator's failsafe), "
          f"largest torque step {d_tau.max():.4f} N·m (first {d_tau[0]:.4f}), normal flight {normal:.4f} N·m; "
          f"limit {released.group(1) if released else 'still active'} "
          f"{float(released.group(2)) - t_take if released else float('nan'):.2f} s after takeover; "
          f"max deviation {dev.max():.3f} m")
    schedule = np.array([TakeoverSettings().slew_at(k) for k in range(len(d_tau))])
    assert d_tau[0] <= SLEW + LOG_TOL_NM and np.all(d_tau <= schedule + LOG_TOL_NM)
    assert released, log2[-3000:]
    assert len(first_steps) > 100
    statustext = [t for _, _, t in gcs.statustext]
    assert gcs.heartbeats[-1][2] & mav.MAV_MODE_FLAG_SAFETY_ARMED, statustext
