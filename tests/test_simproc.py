"""The simulator process (sim/simproc.py): socket-free core, lockstep and real-time loops over loopback
UDP (ephemeral ports only), and the real process's exit codes.

The peer is a plain :class:`MavlinkUdp` ``udpout`` link, as the service uses.
"""

from __future__ import annotations

import math
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from minmpc.model import QuadrotorModel, StateIndex, hover_state
from minmpc.proto import mavlink_minmpc as mavlink
from minmpc.proto.frames import NedState, ned_to_state, state_to_ned
from minmpc.proto.link import MavlinkUdp
from minmpc.sim.plant import QuadrotorPlant
from minmpc.sim.scenario import builtin_scenario, load_scenario
from minmpc.sim.simproc import (EXIT_COLLIDED, EXIT_OK, EXIT_TIMEOUT, SIM_COMPONENT_ID, SIM_SYSTEM_ID, SimOutcome,
                                SimSettings, Simulator, build_parser, main)

TAU_MAX = 0.1285
PERIOD_US = 15000
ARMED = mavlink.MAV_MODE_FLAG_SAFETY_ARMED
LOCKSTEP = mavlink.HIL_ACTUATOR_CONTROLS_FLAGS_LOCKSTEP
S = mavlink  # enum constants
# Float32 has a 24-bit significand: one rounding is <= 2^-24 ≈ 6e-8 relative.  1e-6 leaves a factor 16
# for the conversions on the receiving side (quaternion -> rotation -> Euler angles multiplies a few of
# them); scaled by max(1, |x|) because angles near 0 come back through asin/atan2 with an absolute error.
STATE_TOL = 1e-6


@pytest.fixture(scope="module")
def scenario():
    return load_scenario(builtin_scenario("helix-novice"))


def hover_c() -> float:
    return QuadrotorModel().params.tau_hover_nm / TAU_MAX


def roundtrip(msg: mavlink.MAVLink_message) -> mavlink.MAVLink_message:
    """Pack with the simulator's ids and decode as a receiver would (float32 on the wire)."""
    tx = mavlink.MAVLink(None, SIM_SYSTEM_ID, SIM_COMPONENT_ID)
    rx = mavlink.MAVLink(None)
    out = rx.decode(bytearray(msg.pack(tx)))
    assert out.get_type() == msg.get_type()
    return out


def wire_ned(odo) -> NedState:
    return NedState(pos_ned_m=(odo.x, odo.y, odo.z), q_ned_frd=tuple(odo.q), euler_ned_rad=(0.0, 0.0, 0.0),
                    vel_frd_mps=(odo.vx, odo.vy, odo.vz), rate_frd_radps=(odo.rollspeed, odo.pitchspeed,
                                                                           odo.yawspeed), omega_khz=(0, 0, 0, 0))


def wire_values(odo) -> np.ndarray:
    return np.array([odo.x, odo.y, odo.z, *odo.q, odo.vx, odo.vy, odo.vz, odo.rollspeed, odo.pitchspeed,
                     odo.yawspeed])


def ned_values(s: NedState) -> np.ndarray:
    return np.array([*s.pos_ned_m, *s.q_ned_frd, *s.vel_frd_mps, *s.rate_frd_radps])


class Peer:
    """The service's end of the link."""

    def __init__(self, port: int) -> None:
        self.link = MavlinkUdp(f"udpout:127.0.0.1:{port}")
        self.statuses: list = []

    def close(self) -> None:
        self.link.close()

    def heartbeat(self) -> None:
        self.link.send(self.link.mav.heartbeat_encode(S.MAV_TYPE_GCS, S.MAV_AUTOPILOT_INVALID, 0, 0, 0))

    def command(self, time_usec: int, controls, armed: bool = True, lockstep: bool = True) -> None:
        c = list(controls) + [0.0] * (16 - len(controls))
        self.link.send(self.link.mav.hil_actuator_controls_encode(
            time_usec, c, ARMED if armed else 0, LOCKSTEP if lockstep else 0))

    def recv_state(self, timeout_s: float = 3.0):
        """(ODOMETRY, MINMPC_ROTOR_SPEED, following MINMPC_SIM_STATUS or None) of the next state burst."""
        deadline = time.monotonic() + timeout_s
        odo = rot = None
        while time.monotonic() < deadline:
            m = self.link.recv(deadline - time.monotonic(), ("ODOMETRY", "MINMPC_ROTOR_SPEED", "MINMPC_SIM_STATUS"))
            if m is None:
                break
            t = m.get_type()
            if t == "MINMPC_SIM_STATUS":
                self.statuses.append(m)
                if rot is not None:
                    return odo, rot, m
            elif t == "ODOMETRY":
                odo, rot = m, None
            elif odo is not None and m.time_usec == odo.time_usec:
                rot = m
        raise AssertionError(f"no complete state burst within {timeout_s} s (got odometry={odo is not None})")

    def recv_type(self, mtype: str, timeout_s: float = 3.0):
        m = self.link.recv(timeout_s, (mtype,))
        assert m is not None, f"no {mtype} within {timeout_s} s"
        return m

    def drain(self, wait_s: float) -> list:
        out = []
        deadline = time.monotonic() + wait_s
        while (m := self.link.recv(max(deadline - time.monotonic(), 0.0))) is not None:
            out.append(m)
        return out


class SimThread:
    """A Simulator on an ephemeral loopback port, run in a thread."""

    def __init__(self, scenario, **settings) -> None:
        self.sim = Simulator(scenario, SimSettings(link="udpin:127.0.0.1:0", **settings))
        self.port = self.sim.open()
        self.thread = threading.Thread(target=self.sim.run, daemon=True)
        self.thread.start()

    def join(self, timeout_s: float = 5.0) -> SimOutcome:
        self.thread.join(timeout_s)
        assert not self.thread.is_alive(), "simulator did not stop"
        assert self.sim.outcome is not None
        return self.sim.outcome

    def stop(self) -> None:
        self.sim.request_stop("test teardown")
        self.thread.join(5.0)


@pytest.fixture
def run_sim(scenario):
    started: list[tuple[SimThread, Peer]] = []

    def start(**settings) -> tuple[SimThread, Peer]:
        st = SimThread(scenario, **settings)
        peer = Peer(st.port)
        started.append((st, peer))
        return st, peer

    yield start
    for st, peer in started:
        st.stop()
        peer.close()


# ----------------------------------------------------------------------------- 1. core, no sockets


def test_settings_validation_names_the_field():
    for kwargs, field in [({"period_s": 0.0}, "period_s"), ({"plant_dt_s": 0.004}, "plant_dt_s"),
                          ({"period_s": 0.0150005}, "period_s"), ({"steps": 0}, "steps"),
                          ({"link": "udpout:127.0.0.1:5"}, "link"), ({"link": "udpin:10.0.0.1:5"}, "link"),
                          ({"resend_s": math.nan}, "resend_s"), ({"lockstep": 1}, "lockstep"),
                          ({"command_timeout_s": -1}, "command_timeout_s")]:
        with pytest.raises(ValueError, match=rf"SimSettings\.{field}"):
            SimSettings(**kwargs)
    assert SimSettings().period_us == PERIOD_US


def test_step_count_from_duration_and_override(scenario):
    assert SimSettings().n_steps(scenario) == round(20.0 / 0.015) == 1333
    assert SimSettings(duration_s=0.3).n_steps(scenario) == 20
    assert SimSettings(duration_s=0.3, steps=7).n_steps(scenario) == 7


def test_step_once_hover_keeps_hover(scenario):
    sim = Simulator(scenario)
    x0 = sim.state
    np.testing.assert_array_equal(x0, hover_state(sim.model.params, np.asarray(scenario.start_pos_m)))
    for k in range(1, 21):
        r = sim.step_once(sim.tau_hover_nm)
        assert r.step == k and r.time_usec == k * PERIOD_US
        assert not r.collision.collided
    np.testing.assert_allclose(r.state, x0, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(r.tau_nm, sim.tau_hover_nm)


def test_state_messages_match_frames_to_float32(scenario):
    sim = Simulator(scenario)
    c = hover_c()
    for k in range(40):  # a tilted, turning, moving state so that every field is non-trivial
        sim.step_once(TAU_MAX * np.array([c + 0.03, c + 0.02 * math.sin(k), c - 0.01, c + 0.015]))
    xi = sim.state
    assert np.all(np.abs(xi[StateIndex.EULER]) > 1e-4) and np.all(np.abs(xi[StateIndex.VEL_BODY]) > 1e-5)
    odo_tx, rot_tx, st_tx = sim.state_messages(S.MINMPC_SIM_STATE_RUNNING)
    odo, rot, st = roundtrip(odo_tx), roundtrip(rot_tx), roundtrip(st_tx)
    ned = state_to_ned(xi)

    assert odo.time_usec == 40 * PERIOD_US and odo.get_srcSystem() == 1 and odo.get_srcComponent() == 200
    assert (odo.frame_id, odo.child_frame_id) == (S.MAV_FRAME_LOCAL_NED, S.MAV_FRAME_BODY_FRD)
    assert all(math.isnan(v) for v in odo.pose_covariance) and all(math.isnan(v) for v in odo.velocity_covariance)
    assert (odo.reset_counter, odo.estimator_type, odo.quality) == (0, S.MAV_ESTIMATOR_TYPE_NAIVE, 100)
    # every float is exactly the float32 rounding of frames.state_to_ned ...
    expected = ned_values(ned)
    got = wire_values(odo)
    np.testing.assert_array_equal(got, expected.astype(np.float32).astype(float))
    np.testing.assert_allclose(got, expected, rtol=STATE_TOL, atol=0)
    # ... and the state the receiver rebuilds from it is ξ within float32 precision
    back = ned_to_state(wire_ned(odo))
    sl = slice(0, 12)
    assert np.max(np.abs(back[sl] - xi[sl]) / np.maximum(1.0, np.abs(xi[sl]))) < STATE_TOL
    np.testing.assert_allclose(rot.omega_khz, xi[StateIndex.OMEGA], rtol=STATE_TOL)
    np.testing.assert_allclose(rot.tau_nm, sim.last_tau_nm, rtol=STATE_TOL)
    assert (st.time_usec, st.step, st.state) == (40 * PERIOD_US, 40, S.MINMPC_SIM_STATE_RUNNING)


def test_accept_command_validation(scenario):
    sim = Simulator(scenario)
    mav = mavlink.MAVLink(None)
    c = hover_c()

    def msg(controls, t=0, mode=ARMED, flags=LOCKSTEP):
        return mav.hil_actuator_controls_encode(t, list(controls) + [0.0] * (16 - len(controls)), mode, flags)

    d = sim.accept_command(msg([c, c, c, -0.5]), 0)
    assert d.matched and np.allclose(d.tau_nm, TAU_MAX * np.array([c, c, c, -0.5]))
    assert not sim.accept_command(msg([c] * 4, t=PERIOD_US), 0).matched
    for bad, reason in [([math.nan, c, c, c], "non_finite"), ([c, math.inf, c, c], "non_finite"),
                        ([c, c, 2.0, c], "out_of_range"), ([c, c, c, -1.0001], "out_of_range")]:
        d = sim.accept_command(msg(bad), 0)
        assert d.matched and d.tau_nm is None and d.reason == reason
    d = sim.accept_command(msg([math.nan] * 4, mode=0), 0)  # disarmed: controls ignored, zero torque
    assert d.matched and np.array_equal(d.tau_nm, np.zeros(4))
    d = sim.accept_command(msg([1.0, 1.0, -1.0, 0.0], flags=0), 0)  # |c| = 1 is allowed; flag mismatch noted
    assert d.tau_nm is not None
    assert dict(sim.counters.rejected) == {"stale": 1, "non_finite": 2, "out_of_range": 2}
    assert sim.counters.commands_disarmed == 1 and sim.counters.commands_applied == 3
    assert sim.counters.flag_mismatch == 1


# ----------------------------------------------------------------------------- 2. lockstep over loopback


def test_lockstep_handshake_matches_inprocess_plant(run_sim, scenario):
    st, peer = run_sim(resend_s=2.0)
    hb_t0 = time.monotonic()
    peer.heartbeat()
    hb = peer.recv_type("HEARTBEAT", 2.0)
    assert (hb.type, hb.autopilot) == (S.MAV_TYPE_GENERIC, S.MAV_AUTOPILOT_INVALID)
    assert (hb.get_srcSystem(), hb.get_srcComponent()) == (SIM_SYSTEM_ID, SIM_COMPONENT_ID)
    odo, rot, status = peer.recv_state()
    assert odo.time_usec == 0 and status.step == 0 and status.state == S.MINMPC_SIM_STATE_WAITING
    np.testing.assert_allclose(rot.tau_nm, [hover_c() * TAU_MAX] * 4, rtol=1e-6)

    # a command for another time is ignored: no step (the sim only re-publishes t=0 after resend_s)
    peer.command(PERIOD_US, [hover_c()] * 4)
    got = [m for m in peer.drain(0.3) if m.get_type() == "ODOMETRY"]
    assert got == [] and st.sim.step == 0 and st.sim.counters.rejected["stale"] == 1

    plant = QuadrotorPlant(QuadrotorModel(), hover_state(QuadrotorModel().params, np.asarray(scenario.start_pos_m)))
    c0 = hover_c()
    t_prev = 0
    wall: list[float] = []
    for k in range(20):
        controls = [c0 + 0.02 * math.sin(0.3 * k + i) for i in range(4)]
        t_send = time.monotonic()
        peer.command(t_prev, controls)
        odo, rot, status = peer.recv_state()
        wall.append(time.monotonic() - t_send)
        assert odo.time_usec == t_prev + PERIOD_US  # exactly one 15 ms step per command
        assert status.step == k + 1 and status.state == S.MINMPC_SIM_STATE_RUNNING
        t_prev = odo.time_usec
        c32 = np.asarray(controls, np.float32).astype(float)  # what the wire carried
        plant.advance(c32 * TAU_MAX)
        np.testing.assert_allclose(rot.tau_nm, c32 * TAU_MAX, rtol=1e-6)
    assert t_prev == 20 * PERIOD_US
    diff = np.abs(wire_values(odo) - ned_values(state_to_ned(plant.state)))
    assert diff.max() < 1e-5, diff.max()
    np.testing.assert_allclose(rot.omega_khz, plant.state[StateIndex.OMEGA], rtol=1e-6)
    assert st.sim.counters.resends == 0 and st.sim.counters.rejected["stale"] == 1
    print(f"\nlockstep round trip over loopback: median {1e3 * np.median(wall):.2f} ms, "
          f"max {1e3 * max(wall):.2f} ms; final |Δ| vs in-process plant {diff.max():.2e}; "
          f"handshake {1e3 * (time.monotonic() - hb_t0):.0f} ms incl. 0.3 s idle")


def test_lockstep_resends_state_when_the_command_is_lost(run_sim):
    resend_s = 0.1
    st, peer = run_sim(resend_s=resend_s)
    t_hello = time.monotonic()
    peer.heartbeat()
    peer.recv_state()
    assert st.sim.counters.resends == 0
    odo, _, _ = peer.recv_state(30.0)  # nobody answered: the same state again
    # the first state left after the heartbeat arrived, so its resend cannot arrive before resend_s after it
    assert odo.time_usec == 0 and time.monotonic() - t_hello >= resend_s
    deadline = time.monotonic() + 30.0  # (the simulator counts the resend once it is out: wait for the count)
    while st.sim.counters.resends == 0 and time.monotonic() < deadline:
        time.sleep(0.001)
    assert st.sim.counters.resends >= 1
    peer.command(0, [hover_c()] * 4)
    odo, _, _ = peer.recv_state()
    assert odo.time_usec == PERIOD_US
    peer.command(0, [hover_c()] * 4)  # a duplicate for the previous state: stale, no step
    peer.command(PERIOD_US, [hover_c()] * 4)
    odo, _, _ = peer.recv_state()
    assert odo.time_usec == 2 * PERIOD_US and st.sim.counters.rejected["stale"] == 1


def test_bad_commands_rejected_and_counted_sim_keeps_running(run_sim):
    st, peer = run_sim()
    peer.link.sock.sendto(b"this is not mavlink at all", ("127.0.0.1", st.port))  # garbage before the peer
    peer.heartbeat()
    odo, rot, _ = peer.recv_state()
    c = hover_c()
    peer.command(0, [c + 0.01, c, c, c])
    odo, rot, _ = peer.recv_state()
    applied = np.array(rot.tau_nm)
    # NaN and 2.0 for the current time are rejected; the step uses the previous torque
    peer.command(odo.time_usec, [math.nan, c, c, c])
    odo, rot, _ = peer.recv_state()
    assert odo.time_usec == 2 * PERIOD_US
    np.testing.assert_array_equal(rot.tau_nm, applied)
    peer.command(odo.time_usec, [c, c, 2.0, c])
    odo, rot, status = peer.recv_state()
    assert odo.time_usec == 3 * PERIOD_US and status.state == S.MINMPC_SIM_STATE_RUNNING
    np.testing.assert_array_equal(rot.tau_nm, applied)
    peer.link.sock.sendto(bytes(range(1, 60)), ("127.0.0.1", st.port))  # garbage mid-run
    peer.command(odo.time_usec, [c] * 4)
    odo, rot, _ = peer.recv_state()
    assert odo.time_usec == 4 * PERIOD_US
    np.testing.assert_allclose(rot.tau_nm, [np.float32(c) * TAU_MAX] * 4, rtol=1e-6)
    assert st.sim.counters.rejected["non_finite"] == 1 and st.sim.counters.rejected["out_of_range"] == 1
    assert st.sim.link.counters.bad_frames >= 2
    assert st.thread.is_alive()


def test_lockstep_finishes_after_steps(run_sim):
    st, peer = run_sim(steps=5)
    peer.heartbeat()
    odo, _, _ = peer.recv_state()
    for _ in range(4):
        peer.command(odo.time_usec, [hover_c()] * 4)
        odo, rot, status = peer.recv_state()
    assert odo.time_usec == 4 * PERIOD_US and status.state == S.MINMPC_SIM_STATE_RUNNING
    peer.command(odo.time_usec, [hover_c()] * 4)
    # after the last step no state is published (no command is wanted for t = duration): only FINISHED
    rest = peer.drain(0.3)
    assert not [m for m in rest if m.get_type() == "ODOMETRY"]
    fin = [m for m in rest if m.get_type() == "MINMPC_SIM_STATUS"]
    assert [m.state for m in fin] == [S.MINMPC_SIM_STATE_FINISHED] * 3
    assert fin[0].step == 5 and fin[0].time_usec == 5 * PERIOD_US
    assert st.join() is SimOutcome.FINISHED


def test_start_timeout_without_peer(run_sim):
    t0 = time.monotonic()
    st, _ = run_sim(start_timeout_s=0.2)
    assert st.join(30.0) is SimOutcome.TIMEOUT and SimOutcome.TIMEOUT.exit_code == EXIT_TIMEOUT
    assert time.monotonic() - t0 >= 0.2  # not before its timeout (join's 30 s bounds the other side)


# ----------------------------------------------------------------------------- 5. real time


def test_realtime_failsafe_and_recovery(run_sim):
    timeout_us, steps = 200_000, 100  # 1.5 s of sim time
    st, peer = run_sim(lockstep=False, command_timeout_s=timeout_us * 1e-6, steps=steps)
    c = hover_c()
    peer.heartbeat()
    odo, _, status = peer.recv_state()
    assert odo.time_usec == 0 and status.state == S.MINMPC_SIM_STATE_WAITING
    log: list[tuple[float, int, int]] = []  # (wall s, time_usec, state)
    sent: list[tuple[int, int]] = []  # each command's sim time when it was sent, and once it was applied (µs)

    def command(time_usec: int) -> None:
        applied = st.sim.counters.commands_applied
        before = st.sim.time_usec
        peer.command(time_usec, [c] * 4, lockstep=False)
        deadline = time.monotonic() + 30.0
        while st.sim.counters.commands_applied == applied and time.monotonic() < deadline:
            time.sleep(0.0002)
        assert st.sim.counters.commands_applied == applied + 1, "the command was not taken"
        sent.append((before, st.sim.time_usec))

    def follow(until_usec: int, send: bool) -> None:
        """Receive states up to sim time ``until_usec``, answering each one if ``send``."""
        while not log or log[-1][1] < until_usec:
            o, _, s = peer.recv_state(30.0)
            if o.time_usec == 0:
                continue  # state 0 re-published at rest before our first command arrived
            log.append((time.monotonic(), o.time_usec, s.state))
            if send:
                command(o.time_usec)

    t_first = time.monotonic()
    command(0)  # the first armed command starts the clock
    follow(350_000, send=True)
    last_before, last_after = sent[-1]
    follow(750_000, send=False)
    i_resumed = len(sent)
    follow(1_050_000, send=True)
    states = [s for _, _, s in log]
    assert S.MINMPC_SIM_STATE_RUNNING in states
    failsafe_times = [t for _, t, s in log if s == S.MINMPC_SIM_STATE_FAILSAFE]
    assert failsafe_times, "no FAILSAFE reported"
    # The promise, in the simulator's own clock: FAILSAFE after command_timeout_s without a command and
    # no later than two periods after that.  The last command was taken at a sim time between the two
    # readings around it, so these bound the delay whatever the wall clock did.
    delay_us = failsafe_times[0] - np.array([last_after, last_before])
    assert delay_us[0] > timeout_us and delay_us[1] <= timeout_us + 2 * PERIOD_US, (delay_us, timeout_us)
    # left FAILSAFE with the first command after the pause: no FAILSAFE state after the one it was taken at
    assert max(failsafe_times) <= sent[i_resumed][1] and log[-1][2] == S.MINMPC_SIM_STATE_RUNNING
    assert st.sim.counters.failsafe_entries == 1
    # One state per period, none skipped, and sim time never ahead of the wall clock: state k leaves at
    # t0 + k·Δt at the earliest, and the clock's t0 is after our first command was sent
    times = np.array([t for _, t, _ in log])
    assert np.all(np.diff(times) == PERIOD_US)
    assert all(w - t_first >= t_us * 1e-6 for w, t_us, _ in log)
    rate = (log[-1][1] - log[0][1]) * 1e-6 / (log[-1][0] - log[0][0])
    delay_s = (failsafe_times[0] - last_before) * 1e-6
    # hover torque in failsafe: the rotors stay at hover speed in this hover run
    fin = peer.recv_type("MINMPC_SIM_STATUS", 2.0)
    while fin.state != S.MINMPC_SIM_STATE_FINISHED:
        fin = peer.recv_type("MINMPC_SIM_STATUS", 2.0)
    assert fin.step == steps and st.join() is SimOutcome.FINISHED
    print(f"\nreal time: failsafe reported {1e3 * delay_s:.0f} ms after the last command "
          f"(timeout 200 ms), sim/wall rate {rate:.3f}, late ticks {st.sim.counters.late_ticks}")


def test_realtime_rests_until_the_first_armed_command(run_sim, scenario):
    """Real time, no service for 3x the failsafe timeout: the clock is held at t = 0 and the vehicle rests
    at its start (no FAILSAFE, no fall), disarmed commands change nothing; the first armed command starts
    the clock from exactly that state."""
    st, peer = run_sim(lockstep=False, command_timeout_s=0.2, steps=200)
    peer.heartbeat()
    start = hover_state(QuadrotorModel().params, np.asarray(scenario.start_pos_m, float))
    want = ned_values(state_to_ned(start))
    wall0 = time.monotonic()
    rest = []
    while time.monotonic() - wall0 < 0.6:  # 3 x --command-timeout-s without a command
        odo, rot, status = peer.recv_state()
        rest.append((odo, rot, status))
        if len(rest) % 5 == 0:
            peer.command(odo.time_usec, [0.3] * 4, armed=False, lockstep=False)  # disarmed: ignored at rest
    assert len(rest) > 0.6 / 0.015 * 0.5, len(rest)  # re-published about every period
    for odo, rot, status in rest:
        assert odo.time_usec == 0 and status.step == 0 and status.state == S.MINMPC_SIM_STATE_WAITING
        np.testing.assert_allclose(wire_values(odo), want, rtol=STATE_TOL, atol=STATE_TOL)
        np.testing.assert_allclose(rot.omega_khz, start[StateIndex.OMEGA], rtol=STATE_TOL)
    assert st.sim.counters.failsafe_entries == 0 and st.sim.counters.steps == 0
    assert st.sim.counters.commands_disarmed >= 1 and st.sim.counters.commands_applied == 0
    np.testing.assert_array_equal(st.sim.state, start)  # nothing integrated: exactly the start state
    # the first armed command (computed from state 0) starts the clock: state 1 is one period later
    c = hover_c()
    peer.command(0, [c] * 4, lockstep=False)
    odo, _, status = peer.recv_state()
    while odo.time_usec == 0:  # (rest states already on their way)
        odo, _, status = peer.recv_state()
    assert odo.time_usec == PERIOD_US and status.state == S.MINMPC_SIM_STATE_RUNNING
    times = [odo.time_usec]
    for _ in range(10):
        peer.command(times[-1], [c] * 4, lockstep=False)
        times.append(peer.recv_state()[0].time_usec)
    assert np.all(np.diff(times) == PERIOD_US)
    print(f"\nat rest {len(rest)} states in 0.6 s, all t = 0 and the start state; clock started by the first "
          f"armed command ({st.sim.counters.rest_states} rest states, {st.sim.counters.commands_disarmed} "
          f"disarmed commands ignored)")


# ----------------------------------------------------------------------------- 3./4. the real process


def spawn(tmp_path: Path, *args: str) -> tuple[subprocess.Popen, int, Path]:
    err = tmp_path / f"sim-{time.monotonic_ns()}.log"
    proc = subprocess.Popen([sys.executable, "-m", "minmpc.sim.simproc", *args, "--link", "udpin:127.0.0.1:0"],
                            stdout=subprocess.DEVNULL, stderr=err.open("w"))
    deadline = time.monotonic() + 20.0
    while time.monotonic() < deadline:
        m = re.search(r"listening on udpin:127\.0\.0\.1:(\d+)", err.read_text())
        if m:
            return proc, int(m.group(1)), err
        if proc.poll() is not None:
            break
        time.sleep(0.02)
    proc.kill()
    raise AssertionError(f"simulator did not start: {err.read_text()}")


def test_process_runs_to_finished(tmp_path):
    proc, port, err = spawn(tmp_path, "helix-novice", "--steps", "10")
    peer = Peer(port)
    try:
        peer.heartbeat()
        odo, _, _ = peer.recv_state(5.0)
        for _ in range(9):
            peer.command(odo.time_usec, [hover_c()] * 4)
            odo, _, status = peer.recv_state()
        assert status.state == S.MINMPC_SIM_STATE_RUNNING and odo.time_usec == 9 * PERIOD_US
        peer.command(odo.time_usec, [hover_c()] * 4)
        fin = [m for m in peer.drain(0.5) if m.get_type() == "MINMPC_SIM_STATUS"]
        assert fin and fin[0].state == S.MINMPC_SIM_STATE_FINISHED and fin[0].step == 10
        assert proc.wait(5.0) == EXIT_OK
        assert "finished: 10 steps" in err.read_text()
    finally:
        proc.kill()
        peer.close()


def test_process_sigint_exits_zero_promptly(tmp_path):
    proc, port, err = spawn(tmp_path, "helix-novice")
    peer = Peer(port)
    try:
        peer.heartbeat()
        peer.recv_state(5.0)
        t0 = time.monotonic()
        proc.send_signal(signal.SIGINT)
        assert proc.wait(5.0) == EXIT_OK  # (the bound on "promptly"; the figure is printed)
        elapsed = time.monotonic() - t0
        assert "stopped (SIGINT)" in err.read_text()
        print(f"\nSIGINT -> exit 0 in {1e3 * elapsed:.0f} ms")
    finally:
        proc.kill()
        peer.close()


def test_process_lockstep_timeout_exits_4(tmp_path):
    proc, port, err = spawn(tmp_path, "helix-novice", "--lockstep-timeout-s", "0.4")
    peer = Peer(port)
    try:
        peer.heartbeat()
        peer.recv_state(5.0)
        t0 = time.monotonic()
        assert proc.wait(5.0) == EXIT_TIMEOUT
        assert 0.3 < time.monotonic() - t0 < 3.0
        assert "--lockstep-timeout-s" in err.read_text()
    finally:
        proc.kill()
        peer.close()


def test_process_bad_input_exits_2(tmp_path):
    r = subprocess.run([sys.executable, "-m", "minmpc.sim.simproc", str(tmp_path / "nope.toml"),
                        "--link", "udpin:127.0.0.1:0"], capture_output=True, text=True, timeout=20)
    assert r.returncode == 2 and "nope.toml" in r.stderr
    assert main(["helix-novice", "--link", "udpin:127.0.0.1:0", "--period-s", "0.0155"]) == 2


def test_process_disarmed_falls_to_floor_and_collides(tmp_path):
    text = builtin_scenario("helix-novice").read_text()
    text = text.replace("[vehicle]\n", "[vehicle]\nstart_pos_m = [1.0, 0.0, 0.45]\n")
    path = tmp_path / "drop.toml"
    path.write_text(text)
    assert load_scenario(path).start_pos_m == (1.0, 0.0, 0.45)
    proc, port, err = spawn(tmp_path, str(path))
    peer = Peer(port)
    try:
        peer.heartbeat()
        odo, _, _ = peer.recv_state(5.0)
        collision = None
        for _ in range(300):
            peer.command(odo.time_usec, [0.5] * 4, armed=False)  # disarmed: zero torque whatever the controls
            deadline = time.monotonic() + 3.0
            while time.monotonic() < deadline:
                m = peer.link.recv(3.0, ("ODOMETRY", "MINMPC_ROTOR_SPEED", "MINMPC_COLLISION"))
                assert m is not None
                if m.get_type() == "MINMPC_ROTOR_SPEED":
                    assert list(m.tau_nm) == [0.0] * 4
                    break
                if m.get_type() == "ODOMETRY":
                    odo = m
                else:
                    collision = m
                    break
            if collision is not None:
                break
        assert collision is not None, "no collision"
        assert collision.obstacle_index == -1 and -0.05 < collision.clearance < 0
        assert collision.time_usec == odo.time_usec and abs(collision.z - odo.z) < 1e-6
        assert -0.3 < collision.z < -0.25  # NED z = -height; the 0.3 m sphere touches the floor at z = 0
        status = peer.recv_type("MINMPC_SIM_STATUS")
        while status.state != S.MINMPC_SIM_STATE_COLLIDED:
            status = peer.recv_type("MINMPC_SIM_STATUS")
        assert proc.wait(5.0) == EXIT_COLLIDED
        print(f"\ndisarmed drop from 0.45 m: floor collision at t = {collision.time_usec * 1e-6:.3f} s, "
              f"clearance {collision.clearance:.4f} m")
    finally:
        proc.kill()
        peer.close()


def test_parser_documents_units_and_defaults():
    text = build_parser().format_help()
    for needle in ("0.015", "0.001", "0.25", "30", "0.5", "compid 200", "N·m", "disarmed", "FAILSAFE"):
        assert needle in text, needle


def test_a_rotor_plan_is_flown_between_commands_and_a_newer_command_supersedes_it(scenario):
    """MINMPC_ROTOR_PLAN (real time): in a period with no newer command the vehicle flies the plan's stage for
    that period, not the held command (the last stage held after the plan); a newer command supersedes the
    plan; an invalid plan is rejected by reason and the held command stays."""
    from minmpc.sim.simproc import _RealtimeClock

    sim = Simulator(scenario)
    mav = mavlink.MAVLink(None, 255, 190)
    held = np.full(4, 0.07)
    clk = _RealtimeClock(t0=0.0, rest_since=0.0, next_rest_pub=0.0, held=held, last_cmd_us=0, resting=False)
    sim._had_command = True
    stages = np.array([[0.5, 0.5, 0.5, 0.5], [0.6, 0.6, 0.6, 0.6]])
    start_us = 2 * PERIOD_US  # stage 1 of the plan flies the period from t = 30 ms
    sim._accept_plan(mav.minmpc_rotor_plan_encode(start_us, 2, [*stages.ravel(), *[0.0] * 8]), clk)
    assert sim.counters.plans == 1
    flown = []
    for _ in range(5):  # periods starting at 0, 15, 30, 45, 60 ms
        flown.append(sim._realtime_torque(clk).copy())
        sim.step_once(flown[-1])
    np.testing.assert_array_equal(flown[0], held)  # before the plan's start: the held command
    np.testing.assert_array_equal(flown[1], held)
    np.testing.assert_allclose(flown[2], 0.5 * TAU_MAX, rtol=1e-7)  # float32 on the wire
    np.testing.assert_allclose(flown[3], 0.6 * TAU_MAX, rtol=1e-7)  # (its last stage)
    np.testing.assert_allclose(flown[4], 0.6 * TAU_MAX, rtol=1e-7)  # the last stage held after the plan
    assert sim.counters.plan_periods == 3 and sim.counters.failsafe_entries == 0
    # invalid plans: rejected, counted by reason, the held command (and the plan before) stay
    for n, controls, reason in ((0, [0.1] * 16, "plan_stages"), (5, [0.1] * 16, "plan_stages"),
                                (2, [math.nan] + [0.1] * 15, "plan_non_finite"),
                                (1, [1.5] + [0.1] * 15, "plan_out_of_range")):
        sim._accept_plan(mav.minmpc_rotor_plan_encode(start_us, n, controls), clk)
        assert sim.counters.rejected[reason] >= 1
    assert sim.counters.plans == 1
    # a newer command supersedes the plan: it is flown, and so from then on
    newer = np.full(4, 0.08)
    sim._hold_command(clk, newer)
    for _ in range(3):
        np.testing.assert_array_equal(sim._realtime_torque(clk), newer)
        sim.step_once(newer)
    assert sim.sim_state == mavlink.MINMPC_SIM_STATE_RUNNING and sim.counters.plan_periods == 3
