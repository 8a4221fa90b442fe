"""A simulator that ends its scenario is the end of a run, not a lost link (real processes, loopback)."""

from __future__ import annotations

import time

from helpers.procs import start_minmpc, stop_all
from minmpc.proto import mavlink_minmpc as mav
from minmpc.proto.link import MavlinkUdp
from minmpc.sitl import free_port


def test_a_finished_simulator_is_reported_as_finished_not_as_a_lost_link(tmp_path):
    sim_port, gcs_port = free_port(), free_port()
    sim = start_minmpc(["sim", "helix-novice", "--link", f"udpin:127.0.0.1:{sim_port}", "--realtime",
                        "--steps", "100"], tmp_path / "sim.log")
    svc = start_minmpc(["service", "--scenario", "helix-novice", "--gcs", f"udpin:127.0.0.1:{gcs_port}",
                        "--sim", f"udpout:127.0.0.1:{sim_port}", "--arm", "--no-zenoh", "-v"], tmp_path / "svc.log")
    gcs = MavlinkUdp(f"udpout:127.0.0.1:{gcs_port}", source_system=255, source_component=190)
    texts: list[tuple[int, str]] = []
    try:
        # the 1.5 s scenario runs once the armed service commands; listen well past its end (the link
        # would be declared lost 0.1 s after the last state)
        t_end, next_hb = time.monotonic() + 30.0, 0.0
        while time.monotonic() < t_end:
            if time.monotonic() >= next_hb:
                gcs.send(gcs.mav.heartbeat_encode(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0,
                                                  mav.MAV_STATE_ACTIVE))
                next_hb = time.monotonic() + 1.0
            m = gcs.recv(0.1, ("STATUSTEXT",))
            if m is not None:
                texts.append((m.severity, m.text))
            if sim.poll() is not None and t_end - time.monotonic() > 2.0:
                t_end = time.monotonic() + 2.0  # the simulator has exited: 2 s more of the service
        assert sim.returncode == 0, (tmp_path / "sim.log").read_text()[-2000:]
        assert (mav.MAV_SEVERITY_INFO, "minmpc: simulator finished its scenario") in texts, texts
        assert not [t for t in texts if "simulator link lost" in t[1]], texts
        assert svc.poll() is None  # the daemon flies on, waiting for a new simulator
    finally:
        gcs.close()
        stop_all([svc, sim])
    assert "simulator finished; no more states" in (tmp_path / "svc.log").read_text()
