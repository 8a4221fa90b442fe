"""``minmpc joystick``: axis mapping, validation, the MANUAL_CONTROL bridge, device loss, SDL.

The bridge sends to a plain UDP socket on 127.0.0.1 (a free port) whose
datagrams are decoded with pymavlink's own ``common`` dialect, independently
of the project's link class. SDL runs with its dummy video driver; the
end-to-end test attaches an SDL virtual joystick (SDL >= 2.0.14, through
ctypes on the libSDL2 that pygame loaded) in a time-bounded subprocess.
"""

from __future__ import annotations

import logging
import math
import os
import re
import socket
import subprocess
import sys
import textwrap
import threading
import time

import numpy as np
import pytest

from helpers.procs import stop_all
from pymavlink.dialects.v20 import common as mavlink_common

from minmpc import joystick as J
from minmpc.pilot import StickInput
from minmpc.proto import mavlink_minmpc as mav
from minmpc.proto.link import MavlinkUdp
from minmpc.proto.manual import encode_manual_control
from minmpc.sitl import free_port


# ------------------------------------------------------------------ mapping


def test_deadzone_with_rescaling():
    dz = 0.2
    assert J.apply_deadzone(0.0, dz) == 0.0
    assert J.apply_deadzone(0.19, dz) == 0.0
    assert J.apply_deadzone(-0.19, dz) == 0.0
    assert J.apply_deadzone(0.2, dz) == 0.0  # the edge maps to 0: continuous
    assert J.apply_deadzone(0.6, dz) == pytest.approx(0.5, abs=1e-15)  # (0.6 - 0.2) / 0.8
    assert J.apply_deadzone(-0.6, dz) == pytest.approx(-0.5, abs=1e-15)
    assert J.apply_deadzone(1.0, dz) == 1.0 and J.apply_deadzone(-1.0, dz) == -1.0
    assert J.apply_deadzone(-1.00003, dz) == -1.0  # SDL's -32768 / 32767: clipped
    assert J.apply_deadzone(0.3, 0.0) == 0.3


def test_default_mapping_signs_and_thrust_stick():
    m = J.JoystickMapping()  # Mode 2: roll right X (2), pitch right Y (3), thrust left Y (1); dz 0.05
    assert m.axes == (2, 3, 1) and m.rate_hz == 50.0 and m.period_s == 0.02
    # right stick half right and fully forward (SDL: Y = -1), thrust stick centred
    s = m.sticks(0.5, -1.0, 0.0)
    assert s.roll == pytest.approx(0.45 / 0.95) and s.pitch == 1.0 and s.thrust == 0.5
    assert encode_manual_control(s) == (1000, 474, 500, 0)  # x pitch, y roll, z thrust, r
    # thrust stick fully up (SDL -1) / fully down (+1) / a quarter up
    assert m.sticks(0.0, 0.0, -1.0).thrust == 1.0
    assert m.sticks(0.0, 0.0, 1.0).thrust == 0.0
    assert m.sticks(0.0, 0.0, -0.5).thrust == pytest.approx(0.5 * (1 + 0.45 / 0.95))
    assert encode_manual_control(m.sticks(-0.5, 0.5, -0.5)) == (-474, -474, 737, 0)
    # inside the dead zone: exactly neutral attitude and half thrust
    assert m.sticks(0.04, -0.049, 0.03) == StickInput(0.0, 0.0, 0.5)


def test_inversion_and_trigger_thrust():
    m = J.JoystickMapping(roll_axis=0, pitch_axis=1, thrust_axis=5, thrust_mode="trigger", deadzone=0.2,
                          invert_roll=True, invert_pitch=True)
    s = m.sticks(0.6, 0.6, -1.0)  # inverted roll: right becomes left; inverted pitch: SDL + is forward
    assert s.roll == pytest.approx(-0.5) and s.pitch == pytest.approx(0.5) and s.thrust == 0.0
    assert m.sticks(0.0, 0.0, 1.0).thrust == 1.0  # trigger fully pressed
    assert m.sticks(0.0, 0.0, 0.2).thrust == pytest.approx((0.6 - 0.2) / 0.8)  # 60 % pressed
    assert m.sticks(0.0, 0.0, -0.7).thrust == 0.0  # 15 % pressed: inside the dead zone
    assert J.JoystickMapping(invert_thrust=True).sticks(0.0, 0.0, 1.0).thrust == 1.0
    assert J.JoystickMapping(thrust_mode="trigger", invert_thrust=True, deadzone=0.0).sticks(0, 0, 1.0).thrust == 0.0


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"deadzone": 1.0}, r"JoystickMapping\.deadzone must be in \[0, 1\), got 1\.0"),
    ({"deadzone": -0.01}, r"JoystickMapping\.deadzone"),
    ({"deadzone": math.nan}, r"JoystickMapping\.deadzone"),
    ({"roll_axis": 1}, r"axes must be distinct, got roll_axis=1, pitch_axis=3, thrust_axis=1"),
    ({"pitch_axis": -1}, r"JoystickMapping\.pitch_axis must be a non-negative integer"),
    ({"thrust_axis": 1.0}, r"JoystickMapping\.thrust_axis"),
    ({"rate_hz": 0.5}, r"JoystickMapping\.rate_hz must be in 1\.\.500 Hz, got 0\.5"),
    ({"rate_hz": 501}, r"JoystickMapping\.rate_hz"),
    ({"rate_hz": math.inf}, r"JoystickMapping\.rate_hz"),
    ({"thrust_mode": "throttle"}, r"JoystickMapping\.thrust_mode must be one of stick, trigger"),
    ({"invert_pitch": 1}, r"JoystickMapping\.invert_pitch must be a bool"),
])
def test_mapping_validation_names_the_field(kwargs, match):
    with pytest.raises(ValueError, match=match):
        J.JoystickMapping(**kwargs)


def test_mapping_is_frozen():
    m = J.JoystickMapping()
    with pytest.raises(AttributeError):
        m.deadzone = 0.1  # type: ignore[misc]


# ------------------------------------------------------------------- bridge


class FakeAxes:
    """An :class:`~minmpc.joystick.AxisSource`: fixed axis values; ``connected`` decided per poll."""

    def __init__(self, values, connected=lambda n: True):
        self.values = list(values)
        self.connected = connected
        self.polls = 0
        self._up = True

    @property
    def num_axes(self) -> int:
        return len(self.values) if self._up else 0

    def get_axis(self, index: int) -> float:
        return self.values[index]

    def poll(self) -> bool:
        self._up = bool(self.connected(self.polls))
        self.polls += 1
        return self._up


class Receiver:
    """A UDP socket on 127.0.0.1 that collects MAVLink frames, decoded with pymavlink's common dialect."""

    def __init__(self):
        self.port = free_port()
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        self.sock.bind(("127.0.0.1", self.port))
        self.sock.settimeout(0.1)
        self.parser = mavlink_common.MAVLink(None)
        self.msgs: list[tuple[float, object]] = []

    def collect(self, until=lambda msgs: False, timeout_s: float = 0.3) -> list:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and not until(self.msgs):
            try:
                data, _ = self.sock.recvfrom(65535)
            except socket.timeout:
                continue
            for m in self.parser.parse_buffer(data) or []:
                self.msgs.append((time.monotonic(), m))
        return self.msgs

    def of(self, kind: str) -> list:
        return [m for _, m in self.msgs if m.get_type() == kind]

    def close(self):
        self.sock.close()


@pytest.fixture
def receiver():
    r = Receiver()
    yield r
    r.close()


@pytest.fixture
def link(receiver):
    with MavlinkUdp(f"udpout:127.0.0.1:{receiver.port}", source_system=255, source_component=190) as lk:
        yield lk


def test_bridge_sends_manual_control_at_the_rate_with_heartbeats(receiver, link):
    src = FakeAxes([0.0, 0.0, 0.5, -1.0])  # default mapping: roll axis 2, pitch axis 3, thrust axis 1
    rate_hz, duration_s = 50.0, 1.0
    bridge = J.JoystickBridge(link, src, J.JoystickMapping(rate_hz=rate_hz))
    bridge.check_axes()
    ticks: list[float] = []  # the bridge's own clock at each sample
    tick = bridge.tick
    bridge.tick = lambda now: (ticks.append(now), tick(now))[1]
    assert bridge.run(duration_s=duration_s) == 0
    msgs = receiver.collect(lambda ms: sum(m.get_type() == "MANUAL_CONTROL" for _, m in ms) >= bridge.sent,
                            timeout_s=30.0)
    mc = receiver.of("MANUAL_CONTROL")
    assert len(mc) == bridge.sent == src.polls == len(ticks) >= 1  # every sample sent, every one delivered
    # the rate in the bridge's clock: sample k never before start + k/rate (a late one resets the schedule,
    # never a burst to catch up), so at most duration·rate + 1 of them; fewer on a machine that fell behind
    period = 1.0 / rate_hz
    assert len(ticks) <= duration_s * rate_hz + 1 and ticks[-1] - ticks[0] < duration_s
    assert np.all(np.diff(ticks) > 0)
    # (the schedule starts at run()'s own first clock reading, a heartbeat's send before ticks[0]: half a
    # period of tolerance covers that offset and still tells a schedule from a burst)
    sched = ticks[0]
    for t_prev, t in zip(ticks, ticks[1:]):
        sched = sched + period if sched + period >= t_prev - period else t_prev  # run()'s schedule
        assert t >= sched - period / 2, (t, sched)
    print(f"\n{len(mc)} MANUAL_CONTROL in {duration_s:g} s of the bridge's clock at {rate_hz:g} Hz")
    x, y, z, r = encode_manual_control(StickInput(0.45 / 0.95, 1.0, 0.5))
    assert (x, y, z, r) == (1000, 474, 500, 0)
    for m in mc:
        assert (m.target, m.x, m.y, m.z, m.r, m.buttons) == (1, x, y, z, r, 0)
    hb = receiver.of("HEARTBEAT")
    assert len(hb) == bridge.heartbeats >= 1
    assert all(h.type == mav.MAV_TYPE_GCS and h.autopilot == mav.MAV_AUTOPILOT_INVALID for h in hb)
    assert {(m.get_srcSystem(), m.get_srcComponent()) for _, m in msgs} == {(255, 190)}
    stamps = [t for t, m in msgs if m.get_type() == "MANUAL_CONTROL"]
    assert len(stamps) >= 2


def test_device_loss_stops_manual_control_and_resumes(receiver, link, caplog):
    # connected for polls 0..9, gone for 10..24, back from 25
    src = FakeAxes([0.0, 0.0, -0.5, 0.0], connected=lambda n: not (10 <= n < 25))
    bridge = J.JoystickBridge(link, src, J.JoystickMapping())
    with caplog.at_level(logging.WARNING, logger="minmpc.joystick"):
        sent = [bridge.tick(now=0.02 * k) for k in range(40)]
    assert [s is not None for s in sent] == [True] * 10 + [False] * 15 + [True] * 15
    assert bridge.sent == 25 and bridge.losses == 1
    receiver.collect(lambda ms: len(ms) >= 25)
    mc = receiver.of("MANUAL_CONTROL")
    assert len(mc) == 25 and {(m.x, m.y, m.z) for m in mc} == {(0, -474, 500)}
    assert "the joystick is disconnected: MANUAL_CONTROL stopped" in caplog.text
    assert "COM_RC_LOSS_T" in caplog.text and "joystick input back" in caplog.text
    assert caplog.text.count("MANUAL_CONTROL stopped") == 1  # one warning per loss, not per sample


def test_device_loss_during_run_leaves_a_gap_with_heartbeats(receiver, link):
    src = FakeAxes([0.0, 0.0, 0.0, 0.0], connected=lambda n: n < 5)  # gone after 0.1 s, for good
    bridge = J.JoystickBridge(link, src, J.JoystickMapping(rate_hz=50.0))
    assert bridge.run(duration_s=1.2) == 0
    receiver.collect(lambda ms: len(ms) >= 5 + bridge.heartbeats, timeout_s=0.5)
    assert len(receiver.of("MANUAL_CONTROL")) == bridge.sent == 5
    assert len(receiver.of("HEARTBEAT")) == bridge.heartbeats == 2  # at 0 s and 1 s: the link stays alive
    assert src.polls > 30


def test_missing_axis_bad_values_and_input_timeout(receiver, link, caplog):
    short = FakeAxes([0.0, 0.0])
    bridge = J.JoystickBridge(link, short, J.JoystickMapping())
    with pytest.raises(J.JoystickError, match=r"--roll-axis 2 does not exist: the joystick has 2 axes \(0\.\.1"):
        bridge.check_axes()
    assert bridge.tick(0.0) is None and bridge.losses == 1
    nan = FakeAxes([0.0, 0.0, math.nan, 0.0])
    with caplog.at_level(logging.WARNING, logger="minmpc.joystick"):
        assert J.JoystickBridge(link, nan, J.JoystickMapping()).tick(0.0) is None
    assert "non-finite axis value" in caplog.text
    # --input-timeout-s: axes unchanged for longer than the timeout count as lost until they move
    src = FakeAxes([0.0, 0.0, 0.1, 0.0])
    b = J.JoystickBridge(link, src, J.JoystickMapping(), input_timeout_s=0.5)
    assert b.tick(0.0) is not None and b.tick(0.5) is not None
    assert b.tick(0.6) is None and b.tick(5.0) is None and b.losses == 1
    src.values[2] = 0.2
    assert b.tick(5.1) is not None and b.sending
    with pytest.raises(ValueError, match="input_timeout_s"):
        J.JoystickBridge(link, src, J.JoystickMapping(), input_timeout_s=-1.0)
    with pytest.raises(ValueError, match="target_system"):
        J.JoystickBridge(link, src, J.JoystickMapping(), target_system=0)


def test_arm_waits_for_the_ack():
    port = free_port()
    with MavlinkUdp(f"udpin:127.0.0.1:{port}", source_system=1, source_component=1) as vehicle, \
            MavlinkUdp(f"udpout:127.0.0.1:{port}", source_system=255, source_component=190) as gcs:
        seen = []

        def answer():
            deadline = time.monotonic() + 5.0
            while time.monotonic() < deadline:
                m = vehicle.recv(0.1, ("COMMAND_LONG",))
                if m is not None:
                    seen.append((m.target_system, m.command, m.param1))
                    vehicle.send(vehicle.mav.command_ack_encode(m.command, mav.MAV_RESULT_ACCEPTED))
                    return

        t = threading.Thread(target=answer, daemon=True)
        t.start()
        bridge = J.JoystickBridge(gcs, FakeAxes([0.0] * 4), J.JoystickMapping())
        bridge.arm(timeout_s=5.0)
        t.join(5.0)
        assert seen == [(1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)]


def test_help_documents_mapping_units_and_defaults(capsys):
    with pytest.raises(SystemExit) as ei:
        J.main(["--help"])
    assert ei.value.code == 0
    out = capsys.readouterr().out
    for text in ("--roll-axis", "default 2: right stick X", "--rate-hz", "1..500 (default 50)",
                 "--deadzone", "(default 0.05)", "1/1000 of full stick", "COM_RC_LOSS_T", "--thrust-mode"):
        assert text in " ".join(out.split()), text


def test_bad_options_exit_2(capsys):
    assert J.main(["--deadzone", "1.5"]) == 2
    assert "JoystickMapping.deadzone" in capsys.readouterr().err
    assert J.main(["--gcs", "udpout:192.168.1.5:14550"]) == 2
    assert "not a loopback address" in capsys.readouterr().err
    assert J.main(["--rate-hz", "1000"]) == 2
    assert "rate_hz" in capsys.readouterr().err


# ---------------------------------------------------------------------- SDL

# pygame is a test dependency (".[test]") and CI is Linux (libSDL2 is found through /proc/self/maps): these
# tests run everywhere the suite runs, and fail rather than skip when SDL misbehaves.

SDL_ENV = {"SDL_VIDEODRIVER": "dummy", "SDL_AUDIODRIVER": "dummy", "PYGAME_HIDE_SUPPORT_PROMPT": "1",
           "SDL_JOYSTICK_ALLOW_BACKGROUND_EVENTS": "1"}


def test_no_device_exits_2_naming_sdls_count(monkeypatch, capsys):
    for k, v in SDL_ENV.items():
        monkeypatch.setenv(k, v)
    if J.list_devices():
        pytest.skip("SDL sees a joystick on this machine")
    port = free_port()
    assert J.main(["--gcs", f"udpout:127.0.0.1:{port}"]) == 2
    err = capsys.readouterr().err
    assert "no joystick found: SDL reports 0 devices (SDL_NumJoysticks() = 0)" in err
    assert J.main(["--list"]) == 0
    assert "SDL reports 0 devices" in capsys.readouterr().out


VIRTUAL = textwrap.dedent(r'''
    # Attach an SDL virtual joystick (4 axes) and run `minmpc joystick` against it on the main thread;
    # a timer thread moves, unplugs and re-plugs it, then asks the bridge to stop with SIGINT.
    import ctypes, os, signal, sys, threading, time
    watchdog = threading.Timer(30.0, lambda: os._exit(3))  # hard bound on the helper's life
    watchdog.daemon = True
    watchdog.start()
    import pygame
    path = next((ln.split()[-1] for ln in open("/proc/self/maps")
                 if os.path.basename(ln.split()[-1]).startswith("libSDL2-2")), None)
    if path is None:
        sys.exit(77)
    sdl = ctypes.CDLL(path)  # the same library pygame loaded: one SDL state
    if not hasattr(sdl, "SDL_JoystickAttachVirtual"):
        sys.exit(77)
    sdl.SDL_JoystickAttachVirtual.argtypes = [ctypes.c_int] * 4
    sdl.SDL_JoystickOpen.restype = ctypes.c_void_p
    sdl.SDL_JoystickOpen.argtypes = [ctypes.c_int]
    sdl.SDL_JoystickSetVirtualAxis.argtypes = [ctypes.c_void_p, ctypes.c_int, ctypes.c_int16]
    sdl.SDL_JoystickDetachVirtual.argtypes = [ctypes.c_int]
    pygame.joystick.init()

    def plug(values):
        idx = sdl.SDL_JoystickAttachVirtual(1, 4, 0, 0)  # SDL_JOYSTICK_TYPE_GAMECONTROLLER, 4 axes
        handle = sdl.SDL_JoystickOpen(idx)
        for axis, v in enumerate(values):
            sdl.SDL_JoystickSetVirtualAxis(handle, axis, v)
        print("plugged", idx, values, flush=True)
        return idx

    idx = plug([16384, -32768, 0, 0])  # roll 0.5, pitch fully forward, thrust stick centred

    def script():
        time.sleep(1.0)
        sdl.SDL_JoystickDetachVirtual(0)
        print("unplugged", flush=True)
        time.sleep(1.0)
        plug([-16384, 0, -32768, 0])  # roll -0.5, pitch centred, thrust fully up
        time.sleep(1.0)
        os.kill(os.getpid(), signal.SIGINT)

    threading.Thread(target=script, daemon=True).start()
    from minmpc.joystick import main
    sys.exit(main(sys.argv[1:]))
''')


def _run_virtual(tmp_path, args, receiver=None, timeout_s=30.0):
    script = tmp_path / "vjoy.py"
    script.write_text(VIRTUAL)
    env = {**os.environ, **SDL_ENV}
    proc = subprocess.Popen([sys.executable, str(script), *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=env)
    try:
        if receiver is not None:
            deadline = time.monotonic() + timeout_s
            while proc.poll() is None and time.monotonic() < deadline:
                receiver.collect(timeout_s=0.2)
        out, err = proc.communicate(timeout=timeout_s)
        if receiver is not None:
            receiver.collect(timeout_s=0.2)
    finally:
        stop_all([proc])
    assert proc.returncode != 77, "this SDL cannot attach virtual joysticks (SDL_JoystickAttachVirtual, SDL >= 2.0.14)"
    return proc.returncode, out, err


def test_end_to_end_with_an_sdl_virtual_joystick(tmp_path, receiver):
    rc, out, err = _run_virtual(tmp_path, ["--gcs", f"udpout:127.0.0.1:{receiver.port}", "--roll-axis", "0",
                                           "--pitch-axis", "1", "--thrust-axis", "2", "-v"], receiver)
    assert rc == 0, err
    assert "unplugged" in out
    mc = [(t, (m.x, m.y, m.z, m.r)) for t, m in receiver.msgs if m.get_type() == "MANUAL_CONTROL"]
    first = (1000, 474, 500, 0)  # pitch +1 (SDL -1 = forward), roll D(0.5), thrust centred
    second = (0, -474, 1000, 0)  # roll D(-0.5), thrust stick fully up
    values = [v for _, v in mc]
    assert set(values) == {first, second}, values[:5]
    k = values.index(second)
    assert all(v == first for v in values[:k]) and all(v == second for v in values[k:])
    # every MANUAL_CONTROL the bridge says it sent arrived (loopback, a 1 MB receive buffer)
    sent = re.search(r"joystick bridge stopped: (\d+) MANUAL_CONTROL, (\d+) HEARTBEAT sent, (\d+) input losses", err)
    assert sent and int(sent.group(1)) == len(values) and int(sent.group(3)) == 1, err[-2000:]
    assert k >= 1 and len(values) - k >= 1  # ~50 a second on either side of the gap (fewer if the machine lags)
    # nothing was sent while unplugged: the gap spans the script's 1 s without a device, less at most the
    # receiver's lag on the last sample before it (which the first after it cannot make shorter)
    gap = mc[k][0] - mc[k - 1][0]
    assert gap > 0.5, f"MANUAL_CONTROL gap {gap:.2f} s while unplugged"
    assert len([m for _, m in receiver.msgs if m.get_type() == "HEARTBEAT"]) >= 3  # 1 Hz, also while unplugged
    assert "disconnected" in err and "MANUAL_CONTROL stopped" in err and "joystick input back" in err


@pytest.mark.parametrize(("args", "message"), [
    (["--device", "3"], r"no joystick at --device 3: SDL reports 1 device(s) (indices 0..0"),
    (["--roll-axis", "7"], r"--roll-axis 7 does not exist: the joystick has 4 axes (0..3"),
])
def test_bad_device_or_axis_exits_2(tmp_path, args, message):
    port = free_port()
    rc, _, err = _run_virtual(tmp_path, ["--gcs", f"udpout:127.0.0.1:{port}", *args])
    assert rc == 2 and message in err, err
