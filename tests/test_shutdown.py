"""Nothing recorded is lost: the service's log after SIGINT, SIGTERM and SIGKILL."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import pytest

from minmpc.proto import mavlink_minmpc as mav
from minmpc.proto.link import MavlinkUdp
from minmpc.service.runlog import read_steps, read_summary
from minmpc.sitl import free_port


def _fly(tmp_path, seconds: float):
    sim_port, gcs_port = free_port(), free_port()
    out = tmp_path / "svc"
    sim = subprocess.Popen([sys.executable, "-m", "minmpc", "sim", "helix-novice", "--link",
                            f"udpin:127.0.0.1:{sim_port}", "--realtime", "--steps", "4000"],
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    svc = subprocess.Popen([sys.executable, "-m", "minmpc", "service", "--scenario", "helix-novice", "--gcs",
                            f"udpin:127.0.0.1:{gcs_port}", "--sim", f"udpout:127.0.0.1:{sim_port}", "--arm",
                            "--no-zenoh", "--out", str(out)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    gcs = MavlinkUdp(f"udpout:127.0.0.1:{gcs_port}", source_system=255, source_component=190)
    t_end = time.monotonic() + 60
    first_ms = last_ms = None
    while time.monotonic() < t_end and (first_ms is None or last_ms - first_ms < 1000 * seconds):
        gcs.send(gcs.mav.heartbeat_encode(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0))
        m = gcs.recv(0.1, ("ATTITUDE",))
        if m is not None:
            first_ms = m.time_boot_ms if first_ms is None else first_ms
            last_ms = m.time_boot_ms
    gcs.close()
    return sim, svc, out


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_log_is_closed_on_sigint_and_sigterm(tmp_path, sig):
    sim, svc, out = _fly(tmp_path, 2.0)
    try:
        svc.send_signal(sig)
        assert svc.wait(15) == 0
    finally:
        for p in (svc, sim):
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
                p.wait(15)
    steps = list(read_steps(out / "log.mcap"))
    summary = read_summary(out / "log.mcap")
    assert summary is not None and summary["steps"] == len(steps) > 100
    assert summary["outcome"] == "interrupted"
    assert [m["step"] for m in steps] == list(range(len(steps)))  # nothing missing


def test_log_cut_by_sigkill_is_readable_up_to_its_last_chunk(tmp_path):
    sim, svc, out = _fly(tmp_path, 4.0)
    try:
        svc.kill()
        svc.wait(10)
    finally:
        sim.send_signal(signal.SIGINT)
        sim.wait(15)
    steps = list(read_steps(out / "log.mcap"))
    assert read_summary(out / "log.mcap") is None  # it never got to write one
    # the service flushes a chunk every ~1 s of flight (67 steps): at most that is lost
    print(f"SIGKILL after ~4 s of flight: {len(steps)} steps readable")
    assert len(steps) >= 100
    assert [m["step"] for m in steps] == list(range(len(steps)))
