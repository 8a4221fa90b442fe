"""src/minmpc/pilotproc.py directly (``minmpc pilot`` is otherwise flown only inside SITL runs): the telemetry
assembler, the pilot factory's errors, the lockstep bridge against a scripted service on loopback UDP
(ephemeral ports), and the command line's exit codes.

Stick encoding (docs/sitl.md, MANUAL_CONTROL): x = 1000 · pitch stick (+ forward), y = 1000 · roll stick,
z = 1000 · thrust stick, r = 0.
"""

from __future__ import annotations

import logging
import math
import threading

import numpy as np
import pytest

from minmpc.model import QuadrotorParams, StateIndex, hover_state
from minmpc.pilot import PilotError, StickMapping
from minmpc.pilotproc import PilotBridge, TelemetryAssembler, main, make_pilot
from minmpc.proto import mavlink_minmpc as mav
from minmpc.proto.frames import state_to_ned
from minmpc.proto.link import MavlinkUdp
from minmpc.sim.scenario import builtin_scenario, load_scenario

WAIT_S = 30.0  # bound on every wait for a datagram: generous, loopback delivers in microseconds
# float32 on the wire: 2^-24 relative per field, a few conversions on the way back (docs/sitl.md)
STATE_TOL = 1e-6
ROWS = [(0.0, 0.5, -0.25, 0.53), (0.015, -0.2, 0.1, 0.6), (0.03, 0.0, 0.0, 0.5)]  # t_s, roll, pitch, thrust


def _state(k: int) -> np.ndarray:
    """A moving, tilted state (16,) for step k, rotor speeds distinct."""
    p = QuadrotorParams()
    xi = hover_state(p, np.array([0.3 + 0.01 * k, -0.2, 1.1]), 0.4)
    xi[StateIndex.EULER] = [0.1, -0.05, 0.4]
    xi[StateIndex.VEL_BODY] = [0.2, -0.1, 0.05]
    xi[StateIndex.RATE_BODY] = [0.3, -0.2, 0.1]
    xi[StateIndex.OMEGA] = p.omega_hover_khz * np.array([1.01, 0.99, 1.02, 0.98])
    return xi


def _messages(m: mav.MAVLink, t_ms: int, xi: np.ndarray) -> list:
    """ATTITUDE, LOCAL_POSITION_NED and MINMPC_ROTOR_SPEED of ξ at t_ms, as the service's ground-station link
    sends them, packed and decoded (float32 on the wire)."""
    ned = state_to_ned(xi)
    msgs = [m.attitude_encode(t_ms, *ned.euler_ned_rad, *ned.rate_frd_radps),
            m.local_position_ned_encode(t_ms, *ned.pos_ned_m, *ned.vel_ned_mps),
            m.minmpc_rotor_speed_encode(t_ms * 1000, [float(w) for w in ned.omega_khz], [0.05] * 4)]
    rx = mav.MAVLink(None)
    return [rx.decode(bytearray(x.pack(m))) for x in msgs]


def test_assembler_pairs_the_three_messages_of_one_instant():
    m = mav.MAVLink(None, 1, 1)
    xi = _state(3)
    a = TelemetryAssembler()
    att, lpn, rot = _messages(m, 45, xi)
    assert a.add(rot) is None and a.add(att) is None  # any order, nothing until all three are there
    t_s, got = a.add(lpn)
    assert t_s == 0.045
    np.testing.assert_allclose(got, xi, rtol=STATE_TOL, atol=STATE_TOL)


def test_assembler_drops_older_partial_instants():
    m = mav.MAVLink(None, 1, 1)
    a = TelemetryAssembler()
    old = _messages(m, 15, _state(1))
    new = _messages(m, 30, _state(2))
    assert a.add(old[0]) is None  # ATTITUDE of t = 15 ms, the rest of it lost
    for x in new[:2]:
        assert a.add(x) is None
    assert a.add(new[2])[0] == 0.03
    # the t = 15 ms parts were dropped with the newer instant: their late siblings complete nothing
    assert a.add(old[1]) is None and a.add(old[2]) is None


def test_assembler_ignores_non_finite_telemetry(caplog):
    m = mav.MAVLink(None, 1, 1)
    xi = _state(4)
    xi[StateIndex.OMEGA.start] = math.nan
    a = TelemetryAssembler()
    with caplog.at_level(logging.WARNING, logger="minmpc.pilot"):
        assert [a.add(x) for x in _messages(m, 60, xi)] == [None, None, None]
    assert "non-finite telemetry at t=60 ms ignored" in caplog.text


def test_make_pilot_names_what_is_missing():
    sc = load_scenario(builtin_scenario("helix-novice"))
    mapping = StickMapping(sc.quadrotor_params(), math.radians(25.0))
    with pytest.raises(PilotError, match="--profile replay needs --replay FILE"):
        make_pilot("replay", None, sc, mapping)
    with pytest.raises(PilotError, match=r"unknown pilot profile 'daredevil' \(known: .*replay, adversary\)"):
        make_pilot("daredevil", None, sc, mapping)
    with pytest.raises(PilotError, match="--profile adversary needs a scenario whose \\[pilot\\] is an adversary"):
        make_pilot("adversary", None, sc, mapping)


@pytest.fixture
def sticks_file(tmp_path):
    f = tmp_path / "sticks.csv"
    f.write_text("t_s,roll,pitch,thrust\n" + "".join(f"{t!r},{r!r},{p!r},{z!r}\n" for t, r, p, z in ROWS))
    return f


def _wait_type(link: MavlinkUdp, mtype: str) -> object:
    m = link.recv(WAIT_S, (mtype,))
    assert m is not None, f"no {mtype} within {WAIT_S} s"
    return m


def test_lockstep_bridge_answers_each_state_once_and_a_repeat_with_the_stored_answer(sticks_file):
    sc = load_scenario(builtin_scenario("helix-novice"))
    mapping = StickMapping(sc.quadrotor_params(), math.radians(sc.pilot.max_tilt_deg))
    pilot = make_pilot("replay", sticks_file, sc, mapping)
    service = MavlinkUdp("udpin:127.0.0.1:0", source_system=1, source_component=1)
    link = MavlinkUdp(f"udpout:127.0.0.1:{service.local_port}", source_system=255, source_component=190)
    bridge = PilotBridge(link, pilot, mapping, lockstep=True)
    result: list[int] = []
    runner = threading.Thread(target=lambda: result.append(bridge.run(max_states=3, idle_timeout_s=WAIT_S)),
                              daemon=True)
    try:
        runner.start()
        hb = _wait_type(service, "HEARTBEAT")  # a ground station first: it says who it is
        assert (hb.get_srcSystem(), hb.get_srcComponent(), hb.type) == (255, 190, mav.MAV_TYPE_GCS)
        answers = []
        for k, again in ((0, False), (0, True), (1, False), (2, False)):
            for x in _messages(service.mav, 15 * k, _state(k)):
                service.send(x)
            answers.append(_wait_type(service, "MANUAL_CONTROL"))
        runner.join(WAIT_S)
        assert not runner.is_alive() and result == [0]
    finally:
        bridge.stop()
        link.close()
        service.close()
    got = [(a.target, a.x, a.y, a.z, a.r) for a in answers]
    want = [(1, round(1000 * p), round(1000 * r), round(1000 * z), 0) for _, r, p, z in ROWS]
    assert got == [want[0], want[0], want[1], want[2]]  # the repeat is answered with the same sticks
    assert (bridge.states, bridge.sent, bridge.repeats, bridge.withheld) == (3, 4, 1, 0)


def test_real_time_bridge_keeps_sending_the_newest_states_sticks(sticks_file):
    sc = load_scenario(builtin_scenario("helix-novice"))
    mapping = StickMapping(sc.quadrotor_params(), math.radians(sc.pilot.max_tilt_deg))
    service = MavlinkUdp("udpin:127.0.0.1:0", source_system=1, source_component=1)
    link = MavlinkUdp(f"udpout:127.0.0.1:{service.local_port}", source_system=255, source_component=190)
    bridge = PilotBridge(link, make_pilot("replay", sticks_file, sc, mapping), mapping, rate_hz=50.0)
    runner = threading.Thread(target=bridge.run, kwargs={"idle_timeout_s": WAIT_S}, daemon=True)
    try:
        runner.start()
        _wait_type(service, "HEARTBEAT")
        for x in _messages(service.mav, 15, _state(1)):  # one state (t = 15 ms), then silence
            service.send(x)
        first = _wait_type(service, "MANUAL_CONTROL")
        second = _wait_type(service, "MANUAL_CONTROL")
    finally:
        bridge.stop()
        runner.join(WAIT_S)
        link.close()
        service.close()
    assert not runner.is_alive()
    # the newest state's sticks (row t = 15 ms), sent again each period without a new state
    want = (round(1000 * ROWS[1][2]), round(1000 * ROWS[1][1]), round(1000 * ROWS[1][3]))
    assert (first.x, first.y, first.z) == (second.x, second.y, second.z) == want
    assert bridge.states == 1 and bridge.sent >= 2


@pytest.mark.parametrize(("argv", "message"), [
    (["--rate-hz", "0"], "minmpc pilot: --rate-hz must be positive"),
    (["--profile", "daredevil"], "minmpc pilot: unknown pilot profile 'daredevil'"),
    (["--profile", "replay", "--replay", "/nonexistent/sticks.csv"], "minmpc pilot: "),
    (["--scenario", "no-such-scenario"], "minmpc pilot: "),
])
def test_main_refuses_bad_arguments_with_one_line_and_exit_2(argv, message, capsys):
    assert main(["--gcs", "udpout:127.0.0.1:9", *argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith(message) and err.count("\n") == 1, err
