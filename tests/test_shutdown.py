"""Nothing recorded is lost: the service's log after SIGINT, SIGTERM and SIGKILL."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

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


def _recorder_pid(svc: subprocess.Popen) -> int:
    """The service's recorder process (service/recorder.py), its only child."""
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        kids = Path(f"/proc/{svc.pid}/task/{svc.pid}/children").read_text().split()
        if kids:
            return int(kids[0])
        time.sleep(0.05)
    raise AssertionError("the service has no recorder process")


def _wait_gone(pid: int, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while Path(f"/proc/{pid}").exists() and time.monotonic() < deadline:
        status = Path(f"/proc/{pid}/stat").read_text().split()[2] if Path(f"/proc/{pid}/stat").exists() else "X"
        if status == "Z":  # exited, not yet reaped (its parent was killed: init reaps it)
            return
        time.sleep(0.05)
    assert not Path(f"/proc/{pid}").exists() or Path(f"/proc/{pid}/stat").read_text().split()[2] == "Z"


def test_a_service_killed_outright_still_leaves_a_closed_log_and_its_summary(tmp_path):
    """SIGKILL gives the service no chance; its recorder sees the pipe end and closes the log properly."""
    sim, svc, out = _fly(tmp_path, 4.0)
    try:
        rec = _recorder_pid(svc)
        svc.kill()
        svc.wait(10)
        _wait_gone(rec)
    finally:
        sim.send_signal(signal.SIGINT)
        sim.wait(15)
    steps = list(read_steps(out / "log.mcap"))
    summary = read_summary(out / "log.mcap")
    print(f"SIGKILL after ~4 s of flight: {len(steps)} steps, summary of {summary and summary['steps']}")
    assert summary is not None and summary["outcome"] == "interrupted"
    assert summary["steps"] == len(steps) >= 200  # 4 s at 66.7 Hz, less the one step in hand
    assert [m["step"] for m in steps] == list(range(len(steps)))
    assert json.loads((out / "summary.json").read_text())["steps"] == len(steps)


def test_log_cut_by_sigkill_of_both_is_readable_up_to_its_last_chunk(tmp_path):
    sim, svc, out = _fly(tmp_path, 4.0)
    try:
        rec = _recorder_pid(svc)
        os.kill(rec, signal.SIGKILL)  # the recorder first: it must not get to finish the log
        _wait_gone(rec)
        svc.kill()
        svc.wait(10)
    finally:
        sim.send_signal(signal.SIGINT)
        sim.wait(15)
    steps = list(read_steps(out / "log.mcap"))
    assert read_summary(out / "log.mcap") is None  # it never got to write one
    # the recorder flushes a chunk every ~1 s of flight (67 steps): at most that is lost
    print(f"SIGKILL of service and recorder after ~4 s of flight: {len(steps)} steps readable")
    assert len(steps) >= 100
    assert [m["step"] for m in steps] == list(range(len(steps)))
