"""Real processes and a scripted ground station for the process tests (loopback only, bounded waits)."""

from __future__ import annotations

import queue
import re
import signal
import subprocess
import sys
import threading
import time

from helpers.load import IDLE, Machine
from minmpc.proto import mavlink_minmpc as mav
from minmpc.proto.link import MavlinkUdp


def start_minmpc(args: list[str], log_path, machine: Machine = IDLE):
    """``python -m minmpc ARGS`` with stdout + stderr to ``log_path``, on ``machine`` (tests/helpers/load.py)."""
    f = log_path.open("w")
    return machine.popen([sys.executable, "-m", "minmpc", *args], stdout=f, stderr=subprocess.STDOUT,
                         stdin=subprocess.DEVNULL)


class GroundStation(threading.Thread):
    """HEARTBEAT at 1 Hz, MANUAL_CONTROL at 25 Hz while ``sending`` is set; records what arrives.

    The sticks are fixed: ``roll_stick`` in [-1, 1] (MANUAL_CONTROL y = 1000 · roll_stick), ``thrust_z``
    the raw z axis (0..1000).
    """

    def __init__(self, port: int, roll_stick: float, thrust_z: int) -> None:
        super().__init__(daemon=True)
        self.roll_stick, self.thrust_z = roll_stick, thrust_z
        self.link = MavlinkUdp(f"udpout:127.0.0.1:{port}", source_system=255, source_component=190)
        self.sending = threading.Event()
        self.done = threading.Event()
        self.outbox: queue.Queue = queue.Queue()
        self.lock = threading.Lock()
        self.statustext: list[tuple[float, int, str]] = []
        self.heartbeats: list[tuple[float, int, int]] = []
        self.sys_status: list[tuple[float, int]] = []
        self.acks: list = []
        self.attitudes = 0
        self.attitude_t_ms = -1  # time_boot_ms of the newest ATTITUDE: the simulator's clock, ms
        self.manual_sent = 0
        self.last_manual_sent = float("nan")  # time.monotonic() of the newest MANUAL_CONTROL sent
        self.error: BaseException | None = None

    def run(self) -> None:
        try:
            next_hb = next_mc = 0.0
            while not self.done.is_set():
                now = time.monotonic()
                if now >= next_hb:
                    self.link.send(self.link.mav.heartbeat_encode(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0,
                                                                  mav.MAV_STATE_ACTIVE))
                    next_hb = now + 1.0
                if self.sending.is_set() and now >= next_mc:
                    self.link.send(self.link.mav.manual_control_encode(1, 0, int(self.roll_stick * 1000),
                                                                       self.thrust_z, 0, 0))
                    self.manual_sent += 1
                    self.last_manual_sent = now
                    next_mc = now + 0.04
                while not self.outbox.empty():
                    self.link.send(self.outbox.get_nowait())
                m = self.link.recv(0.004)
                while m is not None:
                    self._record(m, time.monotonic())
                    m = self.link.recv(0.0)
        except BaseException as exc:  # noqa: BLE001 - reported by the test
            self.error = exc

    def _record(self, m, t: float) -> None:
        mt = m.get_type()
        with self.lock:
            if mt == "STATUSTEXT":
                self.statustext.append((t, m.severity, m.text))
            elif mt == "HEARTBEAT":
                self.heartbeats.append((t, m.system_status, m.base_mode))
            elif mt == "SYS_STATUS":
                self.sys_status.append((t, m.onboard_control_sensors_health))
            elif mt == "COMMAND_ACK":
                self.acks.append(m)
            elif mt == "ATTITUDE":
                self.attitudes += 1
                self.attitude_t_ms = max(self.attitude_t_ms, int(m.time_boot_ms))

    def close(self) -> None:
        """Stop the thread (bounded) and close its link."""
        self.done.set()
        if self.is_alive():
            self.join(5)
        self.link.close()

    def wait_for(self, what, timeout_s: float):
        """``what()`` (called under the lock) once it is truthy, or None after ``timeout_s`` of wall time."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self.lock:
                v = what()
            if v:
                return v
            time.sleep(0.02)
        return None


def wait_sim_time(gcs: GroundStation, t_s: float, procs: list[subprocess.Popen], timeout_s: float) -> bool:
    """Wait until the ground station has seen an ATTITUDE of sim time ``t_s`` or later (the product's own
    clock, whatever the wall clock did); False after ``timeout_s`` of wall time or as soon as one of
    ``procs`` has exited."""
    return bool(gcs.wait_for(lambda: gcs.attitude_t_ms >= round(1e3 * t_s) or any(p.poll() is not None for p in procs),
                             timeout_s)) and gcs.attitude_t_ms >= round(1e3 * t_s)


def wait_log_line(path, pattern: str, timeout_s: float, proc: subprocess.Popen | None = None):
    """The first :func:`re.search` match of ``pattern`` in the text file ``path`` once it is there; None after
    ``timeout_s`` of wall time or once ``proc`` has exited without writing it."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        text = path.read_text(errors="replace") if path.exists() else ""
        m = re.search(pattern, text)
        if m or (proc is not None and proc.poll() is not None):
            return m
        time.sleep(0.02)
    return None


def stop_all(procs: list[subprocess.Popen]) -> None:
    for p in procs:
        if p.poll() is None:
            try:
                p.send_signal(signal.SIGCONT)  # a stopped simulator must be able to act on SIGINT
                p.send_signal(signal.SIGINT)
            except ProcessLookupError:
                pass
    for p in procs:
        try:
            p.wait(15)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(5)
