"""The real-time daemon beside a ground station: real processes on 127.0.0.1, stopped with SIGINT."""

from __future__ import annotations

import json
import math
import signal
import socket
import subprocess
import sys
import time

import pytest

from minmpc.proto import mavlink_minmpc as mav
from minmpc.proto.link import MavlinkUdp
from minmpc.service.runlog import read_steps, read_summary
from minmpc.sitl import free_port


def _start(args: list[str], log_path):
    f = log_path.open("w")
    return subprocess.Popen([sys.executable, "-m", "minmpc", *args], stdout=f, stderr=subprocess.STDOUT,
                            stdin=subprocess.DEVNULL)


@pytest.fixture
def realtime_system(tmp_path):
    sim_port, gcs_port, z_port = free_port(), free_port(), free_port(socket.SOCK_STREAM)
    out = tmp_path / "svc"
    sim = _start(["sim", "helix-novice", "--link", f"udpin:127.0.0.1:{sim_port}", "--realtime",
                  "--steps", "4000"], tmp_path / "sim.log")
    svc = _start(["service", "--scenario", "helix-novice", "--gcs", f"udpin:127.0.0.1:{gcs_port}",
                  "--sim", f"udpout:127.0.0.1:{sim_port}", "--out", str(out), "--vehicle", "rt1",
                  "--zenoh-listen", f"tcp/127.0.0.1:{z_port}"], tmp_path / "svc.log")
    gcs = MavlinkUdp(f"udpout:127.0.0.1:{gcs_port}", source_system=255, source_component=190)
    try:
        yield gcs, z_port, out, svc, sim, tmp_path
    finally:
        gcs.close()
        for p in (svc, sim):
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        for p in (svc, sim):
            try:
                p.wait(15)
            except subprocess.TimeoutExpired:
                p.kill()


def _heartbeat(gcs):
    gcs.send(gcs.mav.heartbeat_encode(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, mav.MAV_STATE_ACTIVE))


def test_daemon_flies_in_real_time_with_a_ground_station(realtime_system):
    gcs, z_port, out, svc, sim, tmp = realtime_system
    deadline = time.monotonic() + 40
    hb = None
    while hb is None and time.monotonic() < deadline:
        _heartbeat(gcs)
        hb = gcs.recv(0.5, ("HEARTBEAT",))
    assert hb is not None, (tmp / "svc.log").read_text()[-2000:]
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
    # the telemetry over Zenoh, from another process
    w = subprocess.run([sys.executable, "-m", "minmpc", "watch", "--vehicle", "rt1", "--connect",
                        f"tcp/127.0.0.1:{z_port}", "--topic", "pilot", "--count", "5"],
                       capture_output=True, text=True, timeout=60)
    lines = [json.loads(x) for x in w.stdout.splitlines()]
    assert len(lines) == 5 and all(x["key"] == "minmpc/rt1/telemetry/pilot" for x in lines)
    p = lines[-1]["payload"]
    assert p["sticks"] == {"roll": 0.2, "pitch": 0.1, "thrust": 0.53}
    assert p["roll_rad"] == pytest.approx(0.2 * math.radians(25.0), rel=1e-12)
    cfg = subprocess.run([sys.executable, "-m", "minmpc", "watch", "--vehicle", "rt1", "--connect",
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
