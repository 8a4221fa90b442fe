"""The real-time daemon beside a ground station: real processes on 127.0.0.1, stopped with SIGINT."""

from __future__ import annotations

import json
import math
import re
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from helpers.procs import start_minmpc, stop_all
from minmpc.proto import mavlink_minmpc as mav
from minmpc.proto.link import MavlinkUdp
from minmpc.service.runlog import read_steps, read_summary
from minmpc.sitl import free_port


@pytest.fixture
def realtime_system(tmp_path, machine):
    """The README's recipe: the real-time simulator first, then the (disarmed) service, on ``machine``."""
    sim_port, gcs_port, z_port = free_port(), free_port(), free_port(socket.SOCK_STREAM)
    out = tmp_path / "svc"
    sim = start_minmpc(["sim", "helix-novice", "--link", f"udpin:127.0.0.1:{sim_port}", "--realtime",
                        "--steps", "4000"], tmp_path / "sim.log", machine)
    svc = start_minmpc(["service", "--scenario", "helix-novice", "--gcs", f"udpin:127.0.0.1:{gcs_port}",
                        "--sim", f"udpout:127.0.0.1:{sim_port}", "--out", str(out), "--vehicle", "rt1",
                        "--zenoh-listen", f"tcp/127.0.0.1:{z_port}", "-v"], tmp_path / "svc.log", machine)
    gcs = MavlinkUdp(f"udpout:127.0.0.1:{gcs_port}", source_system=255, source_component=190)
    try:
        yield gcs, z_port, out, svc, sim, tmp_path, machine
    finally:
        gcs.close()
        stop_all([svc, sim])


def _heartbeat(gcs):
    gcs.send(gcs.mav.heartbeat_encode(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, mav.MAV_STATE_ACTIVE))


def _first_heartbeat(gcs, tmp):
    """Announce ourselves until the service's HEARTBEAT comes back (the service starts within 40 s)."""
    deadline = time.monotonic() + 40
    hb = None
    while hb is None and time.monotonic() < deadline:
        _heartbeat(gcs)
        hb = gcs.recv(0.5, ("HEARTBEAT",))
    assert hb is not None, (tmp / "svc.log").read_text()[-2000:]
    return hb


def test_daemon_flies_in_real_time_with_a_ground_station(realtime_system):
    gcs, z_port, out, svc, sim, tmp, machine = realtime_system
    hb = _first_heartbeat(gcs, tmp)
    assert hb.type == mav.MAV_TYPE_QUADROTOR and hb.autopilot == mav.MAV_AUTOPILOT_GENERIC
    # arm, then fly sticks at 25 Hz (QGroundControl's rate) for ~3 s: right stick, a little forward
    gcs.send(gcs.mav.command_long_encode(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0))
    ack = gcs.recv_match(("COMMAND_ACK",), 5.0)
    assert ack.result == mav.MAV_RESULT_ACCEPTED
    att = []
    t_end = time.monotonic() + 3.0
    while time.monotonic() < t_end:
        _heartbeat(gcs)
        gcs.send(gcs.mav.manual_control_encode(1, 100, 200, 530, 0, 0))
        m = gcs.recv(0.04, ("ATTITUDE",))
        if m is not None:
            att.append(m)
    assert len(att) > 20  # streamed every step while a ground station is connected
    # the telemetry over Zenoh, from another process.  The sticks go on while it starts, as a ground
    # station's joystick does: had they stopped first, the watch would have had to start and receive within
    # COM_RC_LOSS_T (0.5 s) to see them rather than the input-loss neutral sticks, a race with the
    # machine's process start-up (lost once on a shared 2-core machine), not a property of the service.
    w = machine.popen([sys.executable, "-m", "minmpc", "watch", "--vehicle", "rt1", "--connect",
                       f"tcp/127.0.0.1:{z_port}", "--topic", "pilot", "--count", "5"],
                      stdout=subprocess.PIPE, stderr=subprocess.PIPE, stdin=subprocess.DEVNULL, text=True)
    try:
        t_end = time.monotonic() + 60
        while w.poll() is None and time.monotonic() < t_end:
            _heartbeat(gcs)
            gcs.send(gcs.mav.manual_control_encode(1, 100, 200, 530, 0, 0))
            gcs.recv(0.04, ("ATTITUDE",))
        w_out, w_err = w.communicate(timeout=10)
    finally:
        stop_all([w])
    lines = [json.loads(x) for x in w_out.splitlines()]
    assert len(lines) == 5 and all(x["key"] == "minmpc/rt1/telemetry/pilot" for x in lines)
    p = lines[-1]["payload"]
    assert p["sticks"] == {"roll": 0.2, "pitch": 0.1, "thrust": 0.53}
    assert p["roll_rad"] == pytest.approx(0.2 * math.radians(25.0), rel=1e-12)
    cfg = machine.run([sys.executable, "-m", "minmpc", "watch", "--vehicle", "rt1", "--connect",
                          f"tcp/127.0.0.1:{z_port}", "--config"], capture_output=True, text=True, timeout=60)
    assert json.loads(cfg.stdout)["MI_R"] == pytest.approx(0.175)
    # Ctrl-C: the service stops cleanly and what it recorded is readable
    svc.send_signal(signal.SIGINT)
    assert svc.wait(15) == 0
    steps = list(read_steps(out / "log.mcap"))
    assert len(steps) > 100
    s = read_summary(out / "log.mcap")
    assert s["mode"] == "sitl" and s["outcome"] == "interrupted" and s["steps"] == len(steps)
    late = [m for m in steps if m["pilot"]["roll_rad"] != 0.0]
    assert late and late[-1]["pilot"]["roll_rad"] == pytest.approx(0.2 * math.radians(25.0), rel=1e-12)


REST_S = 2.0  # 4x the simulator's failsafe timeout (0.5 s) before anyone arms
REST_STATES = 21  # and at least this many rest states seen meanwhile (the simulator re-publishes every 15 ms)
REST_WAIT_S = 120.0  # wall-clock bound on that: a loaded machine may take long to deliver them
FLY_SIM_S = 2.0  # sim time flown after arming at least (133 steps; the hand-over comes at ~1.2 s)
DT = 0.015


def test_readme_recipe_rests_until_armed_and_arming_with_live_sticks_ramps_lambda(realtime_system):
    """The README's recipe with a joystick already streaming: simulator, service, then a ground station
    that sends sticks for REST_S before it arms.  Until the first armed command the simulator's clock is
    held and the vehicle rests at its start (no FAILSAFE, no fall), so the first step the service flies is
    t = 0 at the start state; arming with live sticks ramps λ from the hold's 0.5 through the recovery
    filter (service/linkloss.py), never faster than Δt/τ_r per step."""
    from minmpc.model import QuadrotorParams, hover_state
    from minmpc.service.blender import BlenderSettings
    from minmpc.service.linkloss import LAMBDA_RECOVERY_TAU_S
    from minmpc.sim.scenario import load_scenario, resolve_scenario

    gcs, z_port, out, svc, sim, tmp, machine = realtime_system
    sc = load_scenario(resolve_scenario("helix-novice"))
    start = hover_state(QuadrotorParams(), np.asarray(sc.start_pos_m, float))
    _first_heartbeat(gcs, tmp)

    def sticks_for(duration_s: float, arm: bool = False, until=lambda got: True) -> list:
        """Stream sticks for ``duration_s`` of wall time and until ``until(got)`` holds (at most REST_WAIT_S)."""
        t0 = time.monotonic()
        got, t_end, next_hb = [], t0 + duration_s, 0.0
        if arm:
            gcs.send(gcs.mav.command_long_encode(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0))
        while time.monotonic() < t_end or (not until(got) and time.monotonic() < t0 + REST_WAIT_S):
            if time.monotonic() >= next_hb:
                _heartbeat(gcs)
                next_hb = time.monotonic() + 1.0
            gcs.send(gcs.mav.manual_control_encode(1, 100, 200, 530, 0, 0))
            m = gcs.recv(0.04, ("LOCAL_POSITION_NED", "COMMAND_ACK"))
            if m is not None:
                got.append(m)
        return got

    def lpn(got: list) -> list:
        return [m for m in got if m.get_type() == "LOCAL_POSITION_NED"]

    rest = lpn(sticks_for(REST_S, until=lambda got: len(lpn(got)) >= REST_STATES))
    def flown_s(got: list) -> float:  # the flight's sim time in the newest LOCAL_POSITION_NED, s
        return max((m.time_boot_ms for m in lpn(got)), default=0) / 1000.0

    flown = sticks_for(3.0, arm=True, until=lambda got: flown_s(got) >= FLY_SIM_S)  # 3 s, and FLY_SIM_S flown
    acks = [m for m in flown if m.get_type() == "COMMAND_ACK"]
    assert acks and acks[0].result == mav.MAV_RESULT_ACCEPTED
    svc.send_signal(signal.SIGINT)
    assert svc.wait(15) == 0
    # at rest: sim time held at 0, the vehicle where the scenario starts it
    assert len(rest) >= REST_STATES, len(rest)
    start_ned = (start[1], start[0], -start[2])
    for m in rest:
        assert m.time_boot_ms == 0 and (m.vx, m.vy, m.vz) == (0.0, 0.0, 0.0)
        assert (m.x, m.y, m.z) == pytest.approx(start_ned, abs=1e-6)
    # the first step flown: t = 0, the start state (float32 on the wire)
    steps = list(read_steps(out / "log.mcap"))
    assert len(steps) > 100  # FLY_SIM_S of flight was seen: 133 steps
    sim_log = (tmp / "sim.log").read_text()
    assert "first armed command after" in sim_log, sim_log[-2000:]
    # no FAILSAFE before arming or while flown; the one 0.5 s after the service's Ctrl-C is the simulator's
    # (nothing commands the vehicle then, and it may coast into a pillar before the fixture stops it)
    failsafe_t = [float(x) for x in re.findall(r"at t=([0-9.]+) s: FAILSAFE", sim_log)]
    assert all(t > steps[-1]["t_s"] for t in failsafe_t), (failsafe_t, steps[-1]["t_s"])
    s0 = steps[0]
    assert s0["t_s"] == 0.0 and s0["pos_m"] == pytest.approx(list(sc.start_pos_m), abs=1e-6)
    assert s0["vel_body_mps"] == pytest.approx([0, 0, 0], abs=1e-6)
    assert s0["euler_rad"] == pytest.approx([0, 0, 0], abs=1e-6)
    # λ: the hold, then the recovery filter from 0.5 (not a jump to the PH index)
    lam = np.array([m["blend"]["lambda"] for m in steps])
    held = [m["blend"]["lambda_held"] for m in steps]
    n_hold = BlenderSettings().lambda_initial_hold_steps
    assert held[:n_hold] == [True] * n_hold and not any(held[n_hold:])
    assert np.all(lam[:n_hold] == 0.5)
    svc_log = (tmp / "svc.log").read_text()
    assert "with pilot input live: lambda rises from 0.5" in svc_log, svc_log[-2000:]
    # until the hand-over (the filtered λ meets the PH index; from then on the PH index alone, at its
    # own rate) λ_k - λ_k-1 <= Δt/τ (λ_mode - λ_k-1) <= Δt/τ · 0.5, and it rises
    back = re.search(r"pilot authority back at t=([0-9.]+) s", svc_log)
    ts = np.array([m["t_s"] for m in steps])
    i_hand = int(np.argmin(np.abs(ts - float(back.group(1))))) if back else len(steps) - 1
    rise = DT / LAMBDA_RECOVERY_TAU_S
    d = np.diff(lam[: i_hand + 1])
    assert i_hand > n_hold + 20 and d.max() <= rise * (1 - 0.5) + 1e-12, (i_hand, d.max())
    assert np.all(d[n_hold - 1: n_hold + 20] > 0)  # rising from the hold
    i_1s = min(int(round(1.0 / DT)), i_hand)
    assert lam[i_1s] < 0.5 + 0.5 * (1 - math.exp(-i_1s * DT / LAMBDA_RECOVERY_TAU_S)) + 1e-3, lam[i_1s]
    dev = np.array([m["deviation_m"] for m in steps])
    assert dev.max() < read_summary(out / "log.mcap")["tube_radius_m"]
    print(f"\nrecipe: {len(rest)} states at rest in {REST_S} s (t = 0, start state), no FAILSAFE; "
          f"{len(steps)} steps flown from t = 0; lambda {lam[n_hold]:.4f} after the hold, {lam[i_1s]:.3f} at "
          f"{i_1s * DT:.2f} s, hand-over at {ts[i_hand]:.2f} s (lambda {lam[i_hand]:.3f}); largest rise until then "
          f"{d.max():.5f} per step (filter bound {rise * 0.5:.5f}); max deviation {dev.max():.3f} m")
