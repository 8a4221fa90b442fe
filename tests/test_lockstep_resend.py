"""Lockstep: a MANUAL_CONTROL lost between pilot and service costs one resend, not a timeout, and no change.

A relay thread on 127.0.0.1 sits between ``minmpc pilot --lockstep`` and the
service's ground-station port and drops the pilot's MANUAL_CONTROL number
DROP_INDEX, once.  The service sends that step's state again after
``--pilot-resend-s`` (1 s), the pilot answers the repeated state with its
stored answer, and the run is the undisturbed one: the step logs are identical
but for the wall-clock solver timings.
"""

from __future__ import annotations

import json
import re
import select
import socket
import threading

from minmpc.service.runlog import read_steps
from minmpc.sim.scenario import builtin_scenario
from minmpc.sitl import SitlOptions, run_scenario_sitl

STEPS = 200
DROP_INDEX = 120  # the 120th MANUAL_CONTROL: well after start-up (the pilot answers one per state)
MANUAL_CONTROL_ID = 69
TIMING_FIELDS = ("prep_ms", "feedback_ms", "total_ms")


class DroppingRelay(threading.Thread):
    """UDP relay pilot <-> service that drops one MAVLink 2 MANUAL_CONTROL datagram (the n-th)."""

    def __init__(self, service_port: int, drop_index: int) -> None:
        super().__init__(daemon=True)
        self.front = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.front.bind(("127.0.0.1", 0))
        self.back = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.back.bind(("127.0.0.1", 0))
        self.back.connect(("127.0.0.1", service_port))
        self.drop_index = drop_index
        self.manual_seen = 0
        self.dropped = 0
        self.stop = threading.Event()
        self._pilot: tuple[str, int] | None = None

    @property
    def port(self) -> int:
        return self.front.getsockname()[1]

    def run(self) -> None:
        while not self.stop.is_set():
            ready, _, _ = select.select([self.front, self.back], [], [], 0.05)
            for s in ready:
                if s is self.front:
                    data, self._pilot = self.front.recvfrom(65535)
                    msg_id = int.from_bytes(data[7:10], "little") if len(data) >= 10 else -1
                    if data[0] == 0xFD and msg_id == MANUAL_CONTROL_ID:
                        self.manual_seen += 1
                        if self.manual_seen == self.drop_index:
                            self.dropped += 1
                            continue
                    try:
                        self.back.send(data)
                    except ConnectionRefusedError:  # the service is not up yet / has exited
                        pass
                else:
                    try:
                        data = self.back.recv(65535)
                    except ConnectionRefusedError:
                        continue
                    if self._pilot is not None:
                        self.front.sendto(data, self._pilot)

    def close(self) -> None:
        self.stop.set()
        if self.is_alive():
            self.join(5)
        self.front.close()
        self.back.close()


def _steps_without_timing(path):
    out = []
    for m in read_steps(path):
        m = json.loads(json.dumps(m))
        for k in TIMING_FIELDS:
            m["solver"].pop(k)
        out.append(m)
    return out


def test_lost_manual_control_is_resent_and_changes_nothing(tmp_path):
    sc = builtin_scenario("helix-novice")
    base = run_scenario_sitl(sc, tmp_path / "base", SitlOptions(steps=STEPS, zenoh=False))
    relays: list[DroppingRelay] = []

    def via_relay(service_port: int) -> int:
        r = DroppingRelay(service_port, DROP_INDEX)
        r.start()
        relays.append(r)
        return r.port

    try:
        lossy = run_scenario_sitl(sc, tmp_path / "lossy", SitlOptions(steps=STEPS, zenoh=False, pilot_port=via_relay))
    finally:
        for r in relays:
            r.close()
    assert relays[0].dropped == 1 and relays[0].manual_seen > STEPS
    health = json.loads((tmp_path / "lossy" / "service-counters.json").read_text())["health"]
    assert health["pilot_resends"] == 1 and health["pilot_timeouts"] == 0
    pilot_log = (tmp_path / "lossy" / "pilot.log").read_text()
    assert len(re.findall(r"received again: our MANUAL_CONTROL was lost; sent again", pilot_log)) == 1
    a = _steps_without_timing(tmp_path / "base" / "log.mcap")
    b = _steps_without_timing(tmp_path / "lossy" / "log.mcap")
    assert len(a) == len(b) == STEPS and base["outcome"] == lossy["outcome"] == "completed"
    diff = [i for i, (x, y) in enumerate(zip(a, b)) if x != y]
    assert diff == [], f"steps differ from {diff[:5]}"
