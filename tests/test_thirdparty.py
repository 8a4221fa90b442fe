"""Real third-party ground stations drive the service over loopback UDP: MAVSDK and MAVProxy.

Processes, all on 127.0.0.1 (free ports picked per test, so runs can overlap;
every process runs in the test's tmp_path):

* ``minmpc service --scenario helix-novice --gcs udpin:127.0.0.1:GCS
  --sim udpout:127.0.0.1:SIM --no-zenoh --out DIR -v`` (a MAVLink vehicle on the
  ground-station link, sysid 1 compid 1);
* ``minmpc sim helix-novice --link udpin:127.0.0.1:SIM --realtime --steps 4000``
  (wall-clock simulator, 15 ms steps), started once the vehicle is armed, so
  that the controller flies the scenario from its start (vehicle and
  reference at t = 0), and stopped before it is disarmed;
* the ground station:

  - ``tests/helpers/mavsdk_client.py GCS``: MAVSDK (PyPI ``mavsdk`` 4.x, the
    native C++ library through ctypes -- no mavsdk_server, no gRPC port) with
    the connection URL ``udpout://127.0.0.1:GCS``, in a process of its own so
    that a hang in the C++ library is bounded and killed;
  - ``python -m MAVProxy.mavproxy --master=udpout:127.0.0.1:GCS --no-state
    --default-modules=param,arm,rc,cmdlong`` driven through its shell on a pipe.

MAVSDK connects (HEARTBEAT discovery: autopilot GENERIC, vehicle MULTICOPTER),
reads and sets a REAL32 and a bytewise INT32 parameter, sees a rejected set
and an unknown name fail, lists all parameters, arms (COMMAND_ACK ACCEPTED and
HEARTBEAT's SAFETY_ARMED seen by its telemetry), sends MANUAL_CONTROL through
``set_manual_control_input`` and ``start_altitude_control`` (DO_SET_MODE),
reads the service's LOCAL_POSITION_NED, and disarms.  MAVProxy lists, fetches
and sets parameters, arms, overrides RC channels 1-3 and disarms.  What the
service did with it is checked from its own records: the MCAP step log (the
pilot's commanded attitude and rotor speed of every step) and summary.json
(the tube radius the controller used).

Loopback only: every URL names 127.0.0.1, and one test runs the whole MAVSDK
session with all three processes inside a fresh network namespace whose only
interface is ``lo`` (``unshare -n`` + ``nsenter``), so no packet can have
used another interface.
"""

from __future__ import annotations

import importlib.metadata
import importlib.util
import json
import math
import os
import queue
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

import mavsdk  # a test dependency (the "test" extra): when missing the module fails, it is not skipped

from helpers.procs import GroundStation, wait_log_line, wait_sim_time
from minmpc.model import QuadrotorParams
from minmpc.service.runlog import read_steps
from minmpc.sitl import free_port

CLIENT = Path(__file__).parent / "helpers" / "mavsdk_client.py"
SCENARIO = "helix-novice"
MAX_TILT_DEG = 25.0  # helix-novice [pilot] max_tilt_deg -> MI_MAX_TILT
# Sticks MAVSDK sends: x pitch, y roll, z thrust.  MAVSDK puts int16(v * 1000) on the
# wire (float32 arithmetic, truncated); these three give exactly 100, -200 and 530.
X_PITCH, Y_ROLL, Z_THRUST = 0.1, -0.2, 0.53
STOP_TIMEOUT_S = 10.0
DT = 0.015  # the control period, s
OVERRIDE_S = 2.0  # sim time flown on MAVProxy's RC override, s
WAIT_S = 120.0  # wall-clock bound on a wait for the flight's progress: generous, a loaded machine lags


def _wait_for_text(path: Path, text: str, timeout_s: float, procs: dict[str, subprocess.Popen]) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if path.exists() and text in path.read_text(errors="replace"):
            return
        for name, p in procs.items():
            if p.poll() is not None:
                raise AssertionError(f"{name} exited with {p.returncode} while waiting for {text!r} in {path.name}")
        time.sleep(0.05)
    raise AssertionError(f"{text!r} not in {path.name} within {timeout_s} s")


def _stop_leftovers(procs: dict[str, subprocess.Popen]) -> None:
    """SIGINT whatever of ``procs`` still runs; kill what does not stop in time."""
    for p in procs.values():
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
            try:
                p.wait(STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)


def _stop(proc: subprocess.Popen, name: str) -> int:
    """SIGINT and the exit code within STOP_TIMEOUT_S (killed and failed otherwise)."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    try:
        return proc.wait(STOP_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(5)
        raise AssertionError(f"{name} did not exit within {STOP_TIMEOUT_S} s of SIGINT") from None


class _Client:
    """The MAVSDK helper process: JSON events on stdout (``@@ `` lines), commands on stdin."""

    def __init__(self, cmd: list[str], cwd: Path, stderr_path: Path) -> None:
        self.stderr = open(stderr_path, "w")
        env = dict(os.environ, HOME=str(cwd))  # MAVSDK makes ~/.cache/mavsdk: keep it in tmp_path
        self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self.stderr,
                                     text=True, bufsize=1, cwd=cwd, env=env)
        self.events: queue.Queue = queue.Queue()
        self.other: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            if line.startswith("@@ "):
                self.events.put(json.loads(line[3:]))
            else:
                self.other.append(line)
        self.events.put(None)

    def expect(self, event: str, timeout_s: float) -> dict:
        try:
            got = self.events.get(timeout=timeout_s)
        except queue.Empty:
            raise AssertionError(f"MAVSDK client: no {event!r} within {timeout_s} s") from None
        if got is None:
            raise AssertionError(f"MAVSDK client exited (rc {self.proc.poll()}) before {event!r}")
        if got.get("event") != event:
            raise AssertionError(f"MAVSDK client: expected {event!r}, got {got}")
        return got

    def send(self, line: str) -> None:
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(5)
        self.stderr.close()


def run_mavsdk_session(tmp_path: Path, prefix: list[str] = ()) -> dict:
    """Service, MAVSDK client and (once armed) simulator; ``prefix`` runs each command under
    e.g. ``nsenter``.  Returns the client's report, the paths and the measured times."""
    prefix = list(prefix)
    gcs, simp = free_port(), free_port()
    out = tmp_path / "run"
    logs = {n: tmp_path / f"{n}.log" for n in ("service", "sim", "mavsdk")}
    py = sys.executable
    service_cmd = prefix + [py, "-m", "minmpc", "service", "--scenario", SCENARIO, "--gcs", f"udpin:127.0.0.1:{gcs}",
                            "--sim", f"udpout:127.0.0.1:{simp}", "--no-zenoh", "--out", str(out), "-v"]
    sim_cmd = prefix + [py, "-m", "minmpc", "sim", SCENARIO, "--link", f"udpin:127.0.0.1:{simp}", "--realtime",
                        "--steps", "4000"]
    client_cmd = prefix + [py, str(CLIENT), str(gcs), "--x", str(X_PITCH), "--y", str(Y_ROLL), "--z", str(Z_THRUST),
                           "--manual-s", "2.0", "--timeout-s", "45"]
    files = {n: open(p, "w") for n, p in logs.items() if n != "mavsdk"}
    procs: dict[str, subprocess.Popen] = {}
    client = None
    rc: dict[str, int] = {}
    t = {}
    try:
        procs["service"] = subprocess.Popen(service_cmd, stdout=files["service"], stderr=subprocess.STDOUT,
                                            cwd=tmp_path)
        _wait_for_text(logs["service"], "minmpc service: ground station", 30, procs)
        t0 = time.monotonic()
        client = _Client(client_cmd, tmp_path, logs["mavsdk"])
        armed = client.expect("armed", 30)
        t["armed_after_client_start_s"] = time.monotonic() - t0

        procs["sim"] = subprocess.Popen(sim_cmd, stdout=files["sim"], stderr=subprocess.STDOUT, cwd=tmp_path)
        client.send("go")
        manual = client.expect("manual_done", 25)
        # Stop the simulator before disarming: disarmed, nothing stabilizes the (tilted) vehicle.
        rc["sim"] = _stop(procs.pop("sim"), "simulator")
        client.send("disarm")
        done = client.expect("done", 15)
        rc["mavsdk"] = client.proc.wait(10)
        rc["service"] = _stop(procs.pop("service"), "service")
    finally:
        _stop_leftovers(procs)  # only on failure: whatever is still running
        if client is not None:
            client.close()
        for f in files.values():
            f.close()
    return {"report": done, "armed": armed, "manual": manual, "rc": rc, "out": out, "logs": logs, "times": t}


def check_session(s: dict) -> None:
    r, logs = s["report"], s["logs"]
    service_log = logs["service"].read_text()
    sim_log = logs["sim"].read_text()
    assert s["rc"] == {"sim": 0, "mavsdk": 0, "service": 0}, (s["rc"], service_log[-2000:], sim_log[-2000:])

    # --- connection: discovered from HEARTBEAT as the vehicle the service says it is
    assert r["mavsdk_python"] == mavsdk.__version__ and r["mavsdk_python"].startswith("4.")
    assert r["url"].startswith("udpout://127.0.0.1:")
    assert r["is_connected"] is True
    assert r["system_id"] == 1 and r["component_ids"] == [1]
    assert r["autopilot_type"] == "GENERIC" and r["vehicle_type"] == "MULTICOPTER"

    # --- parameters: REAL32, INT32 bytewise, set, rejected set, unknown name, full list
    assert r["MI_R"] == pytest.approx(0.175, abs=1e-7)  # float32 of 0.175
    assert r["MI_NB"] == 10 and isinstance(r["MI_NB"], int)
    assert r["COM_RC_LOSS_T"] == pytest.approx(0.5)
    assert r["MI_R_after_set"] == pytest.approx(0.2, abs=1e-7)
    assert r["MI_NB_after_set"] == 12
    # set_param_float on an INT32 parameter: applied (an integer value, the C-cast convention) and echoed in
    # the type MAVSDK asked in, so MAVSDK reports SUCCESS (it had reported WRONG_TYPE for an applied value)
    assert r["set_int_as_float"] == "SUCCESS" and r["MI_NB_after_float_set"] == 3
    # a mode and health MAVSDK understands (it reported UNKNOWN and every health field false)
    assert r["flight_mode"] == "MANUAL"
    assert r["health"] == {"is_gyrometer_calibration_ok": True, "is_accelerometer_calibration_ok": True,
                           "is_magnetometer_calibration_ok": True, "is_armable": True}
    # MI_R is in (0, 2]: the service answers with the old value (and a STATUSTEXT), which
    # MAVSDK does not take as an acknowledgement -- it retries, then gives up; nothing changed.
    assert r["set_out_of_range"] != "SUCCESS"
    assert r["MI_R_after_rejected_set"] == pytest.approx(0.2, abs=1e-7)
    assert "MI_R rejected" in logs["mavsdk"].read_text()  # the service's STATUSTEXT, as MAVSDK logged it
    assert r["get_unknown"] != "SUCCESS"
    assert set(r["all_params"]) == {"MI_NB", "MI_R", "MI_MU1", "MI_MU2", "MI_THETA2", "MI_ZETA", "MI_LAMBDA0",
                                    "MI_LAMBDA0_STEPS", "MI_MAX_TILT", "COM_RC_LOSS_T", "MI_NO_BLEND", "MI_NOBLEND_LAM",
                                    "MI_DEADLINE_MS"}
    assert r["all_params"]["MI_NB"] == 3 and r["all_params"]["MI_MAX_TILT"] == MAX_TILT_DEG
    assert "parameter MI_R set to 0.2 by" in service_log and "parameter MI_NB set to 12 by" in service_log
    assert "MI_R set to 5" not in service_log

    # --- arming: ACK (arm() returned) and the HEARTBEAT's armed flag both ways
    assert r["armed_before"] is False
    assert "armed by ground station" in service_log and "disarmed by ground station" in service_log
    assert r["start_altitude_control"] == "SUCCESS"
    # every command the simulator applied was an armed one (it started after arming)
    assert "'commands_disarmed': 0" in sim_log

    # --- what the controller did with it, from the service's own step log
    steps = list(read_steps(s["out"] / "log.mcap"))
    assert len(steps) > 100  # ~2.5 s of 15 ms steps
    summary = json.loads((s["out"] / "summary.json").read_text())
    assert summary["tube_radius_m"] == 0.2  # MAVSDK's set reached the blender
    assert summary["collided"] is False
    p = QuadrotorParams()
    tilt = math.radians(MAX_TILT_DEG)
    want = (Y_ROLL * tilt, X_PITCH * tilt, math.sqrt(Z_THRUST * 4 * p.c_t * p.omega_max_khz ** 2 / (4 * p.c_t)))
    hover = (0.0, 0.0, math.sqrt(p.mass_kg * p.gravity_mps2 / (4 * p.c_t)))

    def pilot(m):
        om = m["pilot"]["omega_khz"]
        assert max(om) == min(om)
        return m["pilot"]["roll_rad"], m["pilot"]["pitch_rad"], om[0]

    seen = [pilot(m) for m in steps]
    first = next(i for i, v in enumerate(seen) if v != seen[0])
    # neutral sticks (hover thrust) until MAVSDK's first MANUAL_CONTROL, then exactly the sent ones
    assert first >= 1
    for v in seen[:first]:
        assert v == pytest.approx(hover, rel=1e-12, abs=1e-15)
    for v in seen[first:]:
        assert v == pytest.approx(want, rel=1e-12)
    assert len(seen) - first > 100
    assert r["manual_sent"] > 30

    # --- the service's telemetry as MAVSDK decoded it: LOCAL_POSITION_NED of a logged step
    ned = np.array([[m["pos_m"][1], m["pos_m"][0], -m["pos_m"][2]] for m in steps])  # ENU -> NED
    assert np.allclose(r["first_position_ned"], ned[0], atol=1e-6)
    assert float(np.min(np.linalg.norm(ned - np.array(r["last_position_ned"]), axis=1))) < 1e-5

    print(f"\nMAVSDK {r['mavsdk_python']} (core {r['mavsdk_core']}) on {r['url']}: connected in "
          f"{r['connect_s']:.3f} s; param get {1e3 * r['get_float_median_s']:.1f} ms (median of 10), "
          f"set {1e3 * r['set_float_s']:.1f} ms (float) / {1e3 * r['set_int_s']:.1f} ms (int), all 12 in "
          f"{1e3 * r['all_params_s']:.1f} ms; arm ack {1e3 * r['arm_s']:.1f} ms, armed in HEARTBEAT after "
          f"{r['armed_seen_s']:.2f} s; {r['manual_sent']} MANUAL_CONTROL, {len(seen) - first} of {len(seen)} "
          f"steps on the sent sticks; first telemetry {r['telemetry_after_go_s']:.2f} s after the sim start")


def test_mavsdk_connects_sets_params_arms_and_flies_the_service(tmp_path):
    check_session(run_mavsdk_session(tmp_path))


def _netns_available() -> str | None:
    if os.geteuid() != 0:
        return "needs root"
    for tool in ("unshare", "nsenter", "ip"):
        if shutil.which(tool) is None:
            return f"needs {tool}"
    return None


@pytest.mark.skipif(_netns_available() is not None, reason=f"network namespace: {_netns_available()}")
def test_mavsdk_session_inside_a_network_namespace_with_only_loopback(tmp_path):
    holder = subprocess.Popen(["unshare", "-n", "sleep", "120"])
    try:
        ours = os.readlink("/proc/self/ns/net")
        deadline = time.monotonic() + 5
        while os.readlink(f"/proc/{holder.pid}/ns/net") == ours:
            assert time.monotonic() < deadline, "unshare -n did not create a network namespace"
            time.sleep(0.01)
        enter = ["nsenter", "-t", str(holder.pid), "-n"]
        subprocess.run(enter + ["ip", "link", "set", "lo", "up"], check=True, timeout=10)
        links = subprocess.run(enter + ["ip", "-o", "link", "show"], check=True, capture_output=True, text=True,
                               timeout=10).stdout.splitlines()
        assert len(links) == 1 and ": lo:" in links[0], links
        check_session(run_mavsdk_session(tmp_path, prefix=enter))
    finally:
        holder.kill()
        holder.wait(5)


# ---------------------------------------------------------------------------- MAVProxy

MAVPROXY_MODULES = "param,arm,rc,cmdlong"  # not the default list: its terrain module looks up a tile server
# RC_CHANNELS_OVERRIDE: ch1 roll (1400 -> -0.2), ch2 pitch (1550 -> -0.1: 1000 us is full forward),
# ch3 throttle (1530 -> 0.53)
RC_ROLL, RC_PITCH, RC_THROTTLE = 1400, 1550, 1530


class _MavProxy:
    """MAVProxy's interactive shell on a pipe: commands on stdin, its console output collected."""

    def __init__(self, cmd: list[str], cwd: Path, log_path: Path) -> None:
        env = dict(os.environ, HOME=str(cwd))  # no ~/.mavinit.scr of the user's
        self.log = open(log_path, "w")
        self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                     text=True, bufsize=1, cwd=cwd, env=env)
        self.text = ""
        self._lock = threading.Lock()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.log.write(line)
            self.log.flush()
            with self._lock:
                self.text += line

    def send(self, line: str) -> None:
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()

    def wait_for(self, pattern: str, timeout_s: float = 10.0, since: int = 0) -> re.Match:
        deadline = time.monotonic() + timeout_s
        while True:
            with self._lock:
                m = re.compile(pattern).search(self.text, since)
            if m:
                return m
            if self.proc.poll() is not None or time.monotonic() > deadline:
                raise AssertionError(f"MAVProxy: no {pattern!r} within {timeout_s} s; output:\n{self.text[-3000:]}")
            time.sleep(0.02)

    def mark(self) -> int:
        with self._lock:
            return len(self.text)

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(5)
        self.log.close()


def test_mavproxy_fetches_and_sets_params_arms_and_overrides_rc(tmp_path):
    # a test dependency like mavsdk; `pip install --no-deps MAVProxy pyserial` is enough: the modules
    # used here need only pymavlink, pyserial and numpy (not its GUI, map or terrain dependencies)
    assert importlib.util.find_spec("MAVProxy") is not None, "MAVProxy is not installed"
    mavproxy_version = importlib.metadata.version("MAVProxy")
    gcs, simp = free_port(), free_port()
    out = tmp_path / "run"
    logs = {n: tmp_path / f"{n}.log" for n in ("service", "sim", "mavproxy")}
    py = sys.executable
    files = {n: open(logs[n], "w") for n in ("service", "sim")}
    procs: dict[str, subprocess.Popen] = {}
    mp = None
    rc: dict[str, int] = {}
    try:
        procs["service"] = subprocess.Popen(
            [py, "-m", "minmpc", "service", "--scenario", SCENARIO, "--gcs", f"udpin:127.0.0.1:{gcs}", "--sim",
             f"udpout:127.0.0.1:{simp}", "--no-zenoh", "--out", str(out), "-v"],
            stdout=files["service"], stderr=subprocess.STDOUT, cwd=tmp_path)
        _wait_for_text(logs["service"], "minmpc service: ground station", 30, procs)
        t0 = time.monotonic()
        mp = _MavProxy([py, "-m", "MAVProxy.mavproxy", f"--master=udpout:127.0.0.1:{gcs}", "--no-state",
                        f"--default-modules={MAVPROXY_MODULES}", "--target-system=1", "--target-component=1"],
                       tmp_path, logs["mavproxy"])
        mp.wait_for(r"Detected vehicle 1:1 on link 0", 20)
        t_connect = time.monotonic() - t0
        mp.wait_for(r"Received 13 parameters", 20)  # the param module's PARAM_REQUEST_LIST on connect
        t_list = time.monotonic() - t0

        k = mp.mark()
        mp.send("param fetch MI_R")
        mp.wait_for(r"MI_R = 0\.1750000", 10, k)
        k = mp.mark()
        t1 = time.monotonic()
        mp.send("param set MI_R 0.2")
        _wait_for_text(logs["service"], "parameter MI_R set to 0.2 by 255/230", 10, procs)
        t_set = time.monotonic() - t1
        mp.send("param fetch MI_R")
        mp.wait_for(r"MI_R = 0\.2000000", 10, k)
        # An integer parameter: MAVProxy sends 12.0 (C-cast, ArduPilot style), which the service
        # takes as 12; MAVProxy cannot read it back (it does not decode PX4's bytewise INT32).
        mp.send("param set MI_NB 12")
        _wait_for_text(logs["service"], "parameter MI_NB set to 12 by 255/230", 10, procs)

        k = mp.mark()
        mp.send("arm throttle")
        mp.wait_for(r"COMPONENT_ARM_DISARM: ACCEPTED", 10, k)
        mp.wait_for(r"\bARMED\b", 5, k)  # HEARTBEAT's SAFETY_ARMED
        procs["sim"] = subprocess.Popen(
            [py, "-m", "minmpc", "sim", SCENARIO, "--link", f"udpin:127.0.0.1:{simp}", "--realtime", "--steps",
             "4000"], stdout=files["sim"], stderr=subprocess.STDOUT, cwd=tmp_path)
        _wait_for_text(logs["sim"], "peer 127.0.0.1:", 15, procs)
        # a second ground station that only listens: the flight's sim time from the service's ATTITUDE
        watcher = GroundStation(gcs, 0.0, 0)
        watcher.start()
        try:
            # a few steps without input first (the first step flown is without any), then the override
            assert wait_sim_time(watcher, 0.3, list(procs.values()), WAIT_S), logs["service"].read_text()[-2000:]
            mp.send(f"rc 1 {RC_ROLL};rc 2 {RC_PITCH};rc 3 {RC_THROTTLE}")
            first = wait_log_line(logs["service"], r"first pilot input at t=([0-9.]+) s", WAIT_S, procs["service"])
            assert first, logs["service"].read_text()[-2000:]
            # OVERRIDE_S of sim time on the override (the rc module repeats it at 10 Hz)
            assert wait_sim_time(watcher, float(first.group(1)) + OVERRIDE_S, list(procs.values()), WAIT_S)
        finally:
            watcher.close()
        assert watcher.error is None, watcher.error
        rc["sim"] = _stop(procs.pop("sim"), "simulator")
        k = mp.mark()
        mp.send("disarm")
        mp.wait_for(r"\bDISARMED\b", 5, k)
        mp.proc.stdin.close()  # EOF ends MAVProxy's shell
        try:
            rc["mavproxy"] = mp.proc.wait(STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            raise AssertionError("MAVProxy did not exit on EOF") from None
        mp.wait_for(r"Unloading module cmdlong", 2)  # its orderly shutdown ran...
        rc["service"] = _stop(procs.pop("service"), "service")
    finally:
        _stop_leftovers(procs)
        if mp is not None:
            mp.close()
        for f in files.values():
            f.close()

    service_log = logs["service"].read_text()
    # ... and MAVProxy 1.8 ends every orderly shutdown with sys.exit(1)
    assert rc == {"sim": 0, "mavproxy": 1, "service": 0}, (rc, service_log[-2000:])
    assert "armed by ground station" in service_log and "disarmed by ground station" in service_log
    assert "'commands_disarmed': 0" in logs["sim"].read_text()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["tube_radius_m"] == 0.2 and summary["collided"] is False

    p = QuadrotorParams()
    tilt = math.radians(MAX_TILT_DEG)
    roll, pitch, thrust = (RC_ROLL - 1500) / 500, (1500 - RC_PITCH) / 500, (RC_THROTTLE - 1000) / 1000
    hover_om = math.sqrt(p.mass_kg * p.gravity_mps2 / (4 * p.c_t))
    thrust_om = math.sqrt(thrust * 4 * p.c_t * p.omega_max_khz ** 2 / (4 * p.c_t))
    # set_override sends at once after each of the three `rc` commands: the service may see
    # the partial overrides (ch1 only, ch1 + ch2) for a step
    allowed = [(0.0, 0.0, hover_om), (roll * tilt, 0.0, hover_om), (roll * tilt, pitch * tilt, hover_om),
               (roll * tilt, pitch * tilt, thrust_om)]
    steps = list(read_steps(out / "log.mcap"))
    seen = [(m["pilot"]["roll_rad"], m["pilot"]["pitch_rad"], m["pilot"]["omega_khz"][0]) for m in steps]
    assert len(seen) > 100
    assert seen[0] == pytest.approx(allowed[0], rel=1e-12)
    for v in seen:
        assert any(v == pytest.approx(a, rel=1e-12, abs=1e-15) for a in allowed), v
    on_final = sum(v == pytest.approx(allowed[-1], rel=1e-12) for v in seen)
    # OVERRIDE_S of sim time from the first (partial) override is OVERRIDE_S / Δt = 133 steps; the partial
    # ones last until MAVProxy's third `rc` arrives, a few steps: 33 steps (0.5 s) are left for them
    assert on_final > OVERRIDE_S / DT - 33 and seen[-1] == pytest.approx(allowed[-1], rel=1e-12)
    print(f"\nMAVProxy {mavproxy_version} on udpout:127.0.0.1:{gcs}: vehicle detected in {t_connect:.2f} s, "
          f"13 parameters listed after {t_list:.2f} s, param set applied within {1e3 * t_set:.0f} ms; "
          f"{on_final} of {len(seen)} steps on the RC override")
