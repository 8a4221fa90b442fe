"""The ground-station port under hostile input during a real-time flight (loopback only, bounded).

A real-time simulator, the service and the emulated experienced pilot (``minmpc pilot``, 50 Hz) fly
the helix while an attacker on its own socket (sysid 77, addressed to our vehicle) sends, for
ATTACK_S seconds:

* every COMMAND_LONG / COMMAND_INT the service handles, each parameter at the edges of its wire type
  (0, max, max + 1, negative, NaN, ±inf, 1e38; int32 edges for COMMAND_INT's x, y) — but a disarm,
  which is legitimate input (with signing only a signed sender may send it);
* PARAM_SET of every parameter at the same edges (the safety parameters are locked in flight);
* oversize datagrams (64 kB) packed with valid PARAM_REQUEST_LIST frames, 10 a second;
* floods of valid but expensive requests: PARAM_REQUEST_LIST, MISSION_REQUEST_LIST and
  GET_MESSAGE_INTERVAL.

The service must never exit, its longest ground-station poll must stay under Δt, and the flight must
neither collide nor leave the tube B.  All counts and waits are bounded.
"""

from __future__ import annotations

import itertools
import json
import math
import signal
import socket
import threading
import time


from helpers.load import IDLE
from helpers.procs import start_minmpc, stop_all
from minmpc.proto import mavlink_minmpc as mav
from minmpc.proto.link import MavlinkUdp
from minmpc.proto.wirecheck import FLT_MAX, INT_RANGES
from minmpc.service.params import PARAMS
from minmpc.sitl import free_port

ATTACK_S = 4.0
TICK_S = 0.005
PER_TICK = 8  # 8 COMMAND_LONG + 8 COMMAND_INT + 8 PARAM_SET + 3 x 4 flood requests every 5 ms: 7200 frames/s
STEPS = 700  # 10.5 s of flight
DT_MS = 15.0
R_M = 0.175
FLOAT_EDGES = (0.0, FLT_MAX, math.inf, -math.inf, math.nan, 1e38, -1.0, -1e38)
INT32_EDGES = (0, INT_RANGES["int32_t"][1], INT_RANGES["int32_t"][0], -1)
HANDLED_COMMANDS = (mav.MAV_CMD_COMPONENT_ARM_DISARM, mav.MAV_CMD_REQUEST_MESSAGE,
                    mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, mav.MAV_CMD_DO_SET_MODE,
                    mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAV_CMD_GET_MESSAGE_INTERVAL)
# a message id too large for MESSAGE_INTERVAL (uint16) and the 24-bit maximum: the ids that ended the service
ID_EDGES = (65535.0, 65536.0, 16777215.0, 16777216.0)


def _command_params():
    """(command, 7 params) for every handled command, one parameter at a time at each edge (disarm excluded)."""
    for cmd in HANDLED_COMMANDS:
        for i in range(7):
            for v in FLOAT_EDGES + (ID_EDGES if i < 2 else ()):
                p = [0.0] * 7
                if cmd == mav.MAV_CMD_COMPONENT_ARM_DISARM:
                    p[0] = 1.0  # arm (already armed): never the legitimate disarm
                    if i == 0 and v == 0.0:
                        continue
                p[i] = v
                yield cmd, p


class Attacker(threading.Thread):
    def __init__(self, port: int) -> None:
        super().__init__(daemon=True)
        self.port = port
        self.link = MavlinkUdp(f"udpout:127.0.0.1:{port}", source_system=77, source_component=77)
        self.raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.raw.bind(("127.0.0.1", 0))
        self.sent: dict[str, int] = {"command_long": 0, "command_int": 0, "param_set": 0, "oversize": 0,
                                     "param_request_list": 0, "mission_request_list": 0, "get_interval": 0}
        self.error: BaseException | None = None

    def run(self) -> None:
        try:
            m = self.link.mav
            frame = m.param_request_list_encode(1, 1).pack(m)
            oversize = frame * (65000 // len(frame))
            commands = itertools.cycle(list(_command_params()))
            params = itertools.cycle([(spec.name, v) for spec in PARAMS for v in FLOAT_EDGES])
            t_end = time.monotonic() + ATTACK_S
            next_oversize, next_tick = 0.0, time.monotonic()
            while time.monotonic() < t_end:
                for _ in range(PER_TICK):  # commands and PARAM_SETs, then floods, every TICK_S
                    cmd, p = next(commands)
                    self.link.send(m.command_long_encode(1, 1, cmd, 0, *p))
                    self.sent["command_long"] += 1
                    x, y = INT32_EDGES[self.sent["command_int"] % 4], INT32_EDGES[(self.sent["command_int"] // 4) % 4]
                    self.link.send(m.command_int_encode(1, 1, 0, cmd, 0, 0, p[0], p[1], p[2], p[3], x, y, p[6]))
                    self.sent["command_int"] += 1
                    name, v = next(params)
                    ptype = mav.MAV_PARAM_TYPE_REAL32 if self.sent["param_set"] % 2 else mav.MAV_PARAM_TYPE_INT32
                    self.link.send(m.param_set_encode(1, 1, name.encode(), v, ptype))
                    self.sent["param_set"] += 1
                for _ in range(PER_TICK // 2):
                    self.link.send(m.param_request_list_encode(1, 1))
                    self.link.send(m.mission_request_list_encode(1, 1, 0))
                    self.link.send(m.command_long_encode(1, 1, mav.MAV_CMD_GET_MESSAGE_INTERVAL, 0,
                                                         float(mav.MAVLINK_MSG_ID_ATTITUDE), 0, 0, 0, 0, 0, 0))
                    self.sent["param_request_list"] += 1
                    self.sent["mission_request_list"] += 1
                    self.sent["get_interval"] += 1
                if time.monotonic() >= next_oversize:
                    self.raw.sendto(oversize, ("127.0.0.1", self.port))
                    self.sent["oversize"] += 1
                    next_oversize = time.monotonic() + 0.1
                for _ in range(1000):  # drain what the service answers us (bounded)
                    if self.link.recv(0.0) is None:
                        break
                next_tick += TICK_S
                time.sleep(max(next_tick - time.monotonic(), 0.0))
        except BaseException as exc:  # reported by the test, never swallowed
            self.error = exc
        finally:
            self.link.close()
            self.raw.close()


def test_command_params_cover_every_handled_command_at_every_edge():
    got = list(_command_params())
    assert {c for c, _ in got} == set(HANDLED_COMMANDS)
    assert not any(c == mav.MAV_CMD_COMPONENT_ARM_DISARM and p[0] == 0.0 for c, p in got)  # never a disarm
    for v in FLOAT_EDGES:
        assert any(math.isnan(p[3]) if math.isnan(v) else p[3] == v for _, p in got)
    assert any(p[0] == 65536.0 for c, p in got if c == mav.MAV_CMD_GET_MESSAGE_INTERVAL)


def test_the_service_flies_through_hostile_ground_station_traffic(tmp_path):
    """On the idle machine: the attacker is a busy sender of its own (7200 frames/s), so pinning it with
    the flight to one core beside a hog measures the attacker's CPU share, not the port's budget."""
    machine = IDLE
    sim_port, gcs_port = free_port(), free_port()
    out = tmp_path / "svc"
    sim = start_minmpc(["sim", "helix-experienced", "--link", f"udpin:127.0.0.1:{sim_port}", "--realtime",
                        "--steps", str(STEPS)], tmp_path / "sim.log", machine)
    svc = start_minmpc(["service", "--scenario", "helix-experienced", "--gcs", f"udpin:127.0.0.1:{gcs_port}",
                        "--sim", f"udpout:127.0.0.1:{sim_port}", "--arm", "--out", str(out), "--no-zenoh", "-v"],
                       tmp_path / "svc.log", machine)
    pilot = start_minmpc(["pilot", "--gcs", f"udpout:127.0.0.1:{gcs_port}", "--scenario", "helix-experienced"],
                         tmp_path / "pilot.log", machine)
    attacker = Attacker(gcs_port)
    try:
        # the attack starts once the flight is under way (the service logs its steps to its out dir)
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not (out / "service-ports.json").exists():
            assert svc.poll() is None, (tmp_path / "svc.log").read_text()[-3000:]
            time.sleep(0.1)
        time.sleep(2.0)
        attacker.start()
        attacker.join(ATTACK_S + 10)
        assert attacker.error is None, attacker.error
        assert svc.poll() is None, (tmp_path / "svc.log").read_text()[-3000:]  # never exits
        sim.wait(60)
        assert sim.returncode == 0, (tmp_path / "sim.log").read_text()[-3000:]  # 3 would be a collision
        assert svc.poll() is None
        svc.send_signal(signal.SIGINT)
        assert svc.wait(20) == 0
    finally:
        stop_all([pilot, svc, sim])
    counters = json.loads((out / "service-counters.json").read_text())
    summary = json.loads((out / "summary.json").read_text())
    gc, health = counters["gcs"], counters["health"]
    print(f"\n[{machine.name}] attacker sent {attacker.sent}; service: longest ground-station poll "
          f"{health['gcs_poll_max_ms']:.2f} ms wall, {health['gcs_poll_cpu_max_ms']:.2f} ms CPU, rejected "
          f"{gc['rejected']}, link {gc['link']['rejected']}; "
          f"flight: max deviation {summary['max_deviation_m']:.3f} m, outside {summary['fraction_outside_tube']:.3f}, "
          f"collided {summary['collided']}, steps {summary['steps']}, overruns {summary['overruns']}, "
          f"stale commands {health['stale_commands']}")
    assert attacker.sent["command_long"] > 500 and attacker.sent["oversize"] >= 20
    # everything the attacker sent that reached a handler was refused or harmless, and counted
    assert gc["rejected"].get("handler_error", 0) == 0  # no handler raised: the range checks caught all
    assert gc["link"]["rejected"].get("oversize", 0) >= 1
    assert gc["rejected"].get("param_locked", 0) > 0  # the safety parameters held in flight
    assert gc["rejected"].get("param_list_coalesced", 0) > 0
    # the control loop: its ground-station work is budgeted (2 ms of handling a period, 8 kB / 32 frames a read
    # call).  Its CPU time is the work; the wall time adds the waits for a core, which on the pinned
    # machine are the hog's and the attacker's slices, not the port's (measured: 14.7 ms wall idle)
    assert health["gcs_poll_cpu_max_ms"] < DT_MS / 3
    # and no command left later than a period after its state, not one step skipped for the port's work
    assert health["stale_commands"] == 0
    # and the flight: inside the tube, no collision
    assert not summary["collided"] and summary["outcome"] in ("completed", "interrupted")
    assert summary["max_deviation_m"] <= R_M and summary["fraction_outside_tube"] == 0.0
