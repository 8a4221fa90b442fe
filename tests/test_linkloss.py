"""Links lost and recovered (service/linkloss.py, docs/sitl.md "Link loss").

Unit tests of the two state machines, then one real-time run with real
processes on 127.0.0.1 (free ports), as tests/test_daemon.py: the service, a
MAVLink ground station in a thread of this process (MANUAL_CONTROL at 25 Hz,
roll stick 0.3), then the real-time simulator.  The ground station stops
sending for 1.5 s and resumes; later the simulator is stopped (SIGSTOP) for
0.5 s and continued.  What happened is read back from the service's MCAP log,
its log file, what the ground station received and the Zenoh ``health`` topic.
Every process is stopped with SIGINT in ``finally`` blocks; every wait is bounded.
"""

from __future__ import annotations

import json
import math
import re
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from minmpc.model import QuadrotorParams
from minmpc.proto import mavlink_minmpc as mav
from minmpc.proto import telemetry as T
from helpers.procs import GroundStation, start_minmpc, stop_all, wait_sim_time
from minmpc.service.linkloss import (
    LAMBDA_LOSS,
    LAMBDA_RECOVERY_TAU_S,
    SIM_RESTORE_S,
    SIM_STALE_S,
    PilotAuthority,
    SimLinkWatch,
)
from minmpc.service.blender import BlenderSettings
from minmpc.service.runlog import read_steps, read_summary
from minmpc.sim.scenario import load_scenario, resolve_scenario
from minmpc.sitl import free_port

DT = 0.015
ROLL_STICK = 0.3  # distinctive: MANUAL_CONTROL y = 300
THRUST_Z = 530
FLY_S, GAP_S, RECOVER_S = 4.0, 1.5, 4.0  # sim time flown, wall time without input (the fault), sim time after
SIM_STOP_S, AFTER_S = 0.5, 2.5  # wall time the simulator is stopped (the fault), sim time flown after
INPUT_TIMEOUT_S = 0.5  # COM_RC_LOSS_T's default: real time, the service's wall clock
MANUAL_PERIOD_S = 0.04  # the ground station's MANUAL_CONTROL period (helpers/procs.py)
WAIT_S = 120.0  # wall-clock bound on any one wait: generous, a loaded machine runs behind real time
LOST_TEXT = "minmpc: pilot input lost, automatic control"
BACK_TEXT = "minmpc: pilot input back, authority returning"
SIM_LOST_TEXT = "minmpc: simulator link lost"
SIM_BACK_TEXT = "minmpc: simulator link back, controller restarted"


# ----------------------------------------------------------------- state machines


def test_pilot_authority_loss_holds_lambda_and_recovery_is_rate_limited():
    a = PilotAuthority()
    assert a.update(True, 0.8, DT) == (None, None) and a.state == "pilot"  # fresh from the start: no ramp
    cap, tr = a.update(False, 0.8, DT)
    assert (cap, tr, a.state, a.losses) == (LAMBDA_LOSS, "lost", "automatic", 1)
    assert a.update(False, 0.8, DT) == (LAMBDA_LOSS, None)
    rise = a.max_rise_per_step(DT)
    assert rise == pytest.approx(DT / LAMBDA_RECOVERY_TAU_S)
    lams, trs = [], []
    for k in range(2000):
        lam_mode = 0.8 if k < 150 else 0.5  # the PH index drops: λ follows it down at once
        cap, tr = a.update(True, lam_mode, DT)
        lams.append(lam_mode if cap is None else min(cap, lam_mode))
        trs.append(tr)
        assert lams[-1] == a.lam
    assert trs[0] == "restored" and trs.count("handover") == 1 and a.state == "pilot"
    steps = np.diff([LAMBDA_LOSS] + lams)
    assert steps.max() <= rise + 1e-15  # never faster than Δt/τ
    assert lams[149] < 0.8 and lams[-1] == 0.5
    # lost again while recovering: straight back to the loss value
    a.update(False, 0.9, DT)
    a.update(True, 0.9, DT)
    assert a.update(False, 0.9, DT) == (LAMBDA_LOSS, "lost") and a.losses == 3


def test_pilot_authority_ramps_from_the_initial_lambda_when_armed_with_live_sticks():
    """A start with the sticks already live (ramp_from): λ_initial through the blender's hold, then the
    recovery filter up to the PH index, never faster than Δt/τ per step; without input it does nothing."""
    a = PilotAuthority()
    a.ramp_from(0.5, 3)
    lams, trs = [], []
    for k in range(1200):
        lam_mode = 0.5 if k < 3 else 0.97  # the blender holds λ_initial for 3 steps, then eq 8 gives ~1
        cap, tr = a.update(True, lam_mode, DT)
        lams.append(lam_mode if cap is None else min(cap, lam_mode))
        trs.append(tr)
    assert trs[0] == "ramp" and a.ramps == 1 and trs.count("handover") == 1 and a.state == "pilot"
    assert lams[:3] == [0.5] * 3  # the hold is not cut short
    steps = np.diff(lams)
    assert steps.max() <= DT / LAMBDA_RECOVERY_TAU_S * (0.97 - 0.5) + 1e-15 and steps.min() >= 0
    assert lams[3] == pytest.approx(0.5 + DT / LAMBDA_RECOVERY_TAU_S * 0.47)
    i_hand = trs.index("handover")
    assert lams[i_hand] == 0.97 and 0.97 - lams[i_hand - 1] <= 1e-3 / (1 - DT / LAMBDA_RECOVERY_TAU_S) + 1e-12
    # no input at the start: the request is dropped, automatic control as before
    b = PilotAuthority()
    b.ramp_from(0.5, 3)
    assert b.update(False, 0.5, DT) == (LAMBDA_LOSS, None) and b.ramps == 0
    assert b.update(True, 0.5, DT)[1] == "first_input"
    with pytest.raises(ValueError):
        b.ramp_from(1.0, 3)


def test_pilot_authority_without_any_input_starts_automatic_without_a_loss():
    a = PilotAuthority()
    assert a.update(False, 0.5, DT) == (LAMBDA_LOSS, None) and a.input_lost and a.losses == 0
    cap, tr = a.update(True, 0.5, DT)
    assert tr == "first_input" and cap == pytest.approx(LAMBDA_LOSS + (0.5 - LAMBDA_LOSS) * DT / LAMBDA_RECOVERY_TAU_S)


def test_sim_link_watch_drops_a_backlog_and_restores_on_a_current_state():
    w = SimLinkWatch()
    t0 = 100.0
    for k in range(10):  # 15 ms states arriving 1 ms after their tick
        assert w.on_state(k * DT, t0 + k * DT + 0.001)
    assert not w.check(t0 + 9 * DT + 0.001 + SIM_STALE_S - 0.01)
    # the simulator stops for 0.5 s at k = 9
    assert w.check(t0 + 9 * DT + SIM_STALE_S + 0.01) and w.lost and w.events == 1
    assert not w.check(t0 + 0.4)  # counted once
    # it catches up: states k = 10..43 arrive back to back at t0 + 0.65 s
    t_cont = t0 + 0.65
    fresh = [w.on_state(k * DT, t_cont + 0.0001 * (k - 10)) for k in range(10, 44)]
    late = [t_cont + 0.0001 * (k - 10) - (t0 + k * DT) for k in range(10, 44)]
    assert fresh == [x <= SIM_RESTORE_S for x in late] and fresh[-1]  # only current ones (2 Δt) restore it
    assert not w.lost and w.stale_states == fresh.index(True)
    # sim time going back (a new simulator run): the offset is re-estimated, not "late"
    assert w.on_state(0.0, t0 + 5.0)


def test_sim_link_watch_rebases_a_clock_that_stays_late():
    w = SimLinkWatch()
    assert w.on_state(0.0, 10.0)
    # from now on every state is 0.3 s late (a simulator that re-based its clock)
    results = [w.on_state(0.015 * k, 10.3 + 0.015 * k) for k in range(1, 120)]
    first_ok = results.index(True)
    assert 0.9 < first_ok * 0.015 < 1.2 and all(results[first_ok:]) and w.rebases == 1


def test_sim_link_watch_never_rebases_onto_its_own_backlog():
    """The issue's chain: the service's loop reads one simulator message per iteration and stalls 1.5 s in
    the ground-station poll (a flood) on several iterations in a row, while the simulator keeps sending
    every 15 ms; then the loop drains the backlog faster than real time.  The old rule (late for 1 s of
    wall time) re-based onto a state 1.1 s old and restarted the controller from it; now no backlog state
    is re-based onto, every one later than stale_s is dropped, and control resumes from current states."""
    w = SimLinkWatch()
    t0 = 50.0
    k = 0
    for _ in range(20):  # 0.3 s of normal flight
        assert w.on_state(k * DT, t0 + k * DT + 0.001)
        k += 1
    now = t0 + k * DT
    used = []

    def read_one() -> None:
        nonlocal k
        if w.on_state(k * DT, now):
            used.append(now - (t0 + k * DT))
        k += 1

    for _stall in range(4):  # one state read, then 1.5 s stuck, four times
        read_one()
        now += 1.5
    while k * DT + t0 < now:  # the backlog, 20 µs a state, until the states are current
        read_one()
        now += 20e-6
    assert w.rebases == 0
    assert used and max(used) <= SIM_STALE_S  # only states no later than stale_s were used
    assert w.stale_states >= 390  # 6 s of backlog (400 states) dropped but the last current ones
    for _ in range(10):  # and the link flies on at 15 ms
        now += DT
        read_one()
    assert len(used) >= 10 and max(used[-10:]) < 0.01


def test_lockstep_pilot_loss_is_timed_in_sim_time_and_health_validates():
    """The service's loop in process (sockets unused): lockstep input for steps 0..39 only, back at 100."""
    from minmpc.model import hover_state
    from minmpc.pilot import StickInput
    from minmpc.service.daemon import ControlService, ServiceSettings

    sc = load_scenario(resolve_scenario("helix-novice"))
    svc = ControlService(sc, ServiceSettings(gcs_url="udpin:127.0.0.1:0", sim_url=f"udpout:127.0.0.1:{free_port()}",
                                             zenoh=False, lockstep_pilot=True, arm_on_start=True,
                                             recorder_in_process=True))
    try:
        svc.gcs._sticks = StickInput(ROLL_STICK, 0.0, 0.53)  # as if MANUAL_CONTROL had set them
        k_now = [0]
        recs = []  # the service keeps no steps; collect them as its summary sees them
        add = svc.recorder.summary.add
        svc.recorder.summary.add = lambda r: (recs.append(r), add(r))
        svc._wait_pilot_input = lambda resend=None: k_now[0] < 40 or k_now[0] >= 100  # the pilot answers these
        xi = hover_state(QuadrotorParams(), np.array(sc.start_pos_m, float))
        for k in range(250):
            k_now[0] = k
            svc._on_state(k * 15000, xi)
        lam = np.array([r.lam for r in recs])
        roll = np.array([r.pilot_nu[0] for r in recs])
        # input of step 39 (t = 0.585 s) is fresh until t = 1.085 s: step 72 still flies it, 73 is lost
        assert np.all(roll[:73] > 0) and np.all(roll[73:100] == 0.0) and np.all(roll[100:] > 0)
        assert np.all(lam[73:100] == LAMBDA_LOSS) and np.all(lam[:73] > 1e-3)
        d = np.diff(lam[99:])
        assert d[:10].min() > 0 and d.max() <= DT / LAMBDA_RECOVERY_TAU_S + 1e-12
        assert svc.authority.losses == 1
        h = svc.health_payload()
        T.decode("health", T.encode("health", h))  # the schema accepts what the service builds
        assert h["pilot_loss_events"] == 1 and h["authority"] == "recovering" and h["step"] == 249
    finally:
        svc.gcs.close()
        svc.sim.close()


# ------------------------------------------------------------------ real processes


def _runs(labels: list[str]) -> list[tuple[str, int, int]]:
    """Run-length encoding: (label, first index, end index)."""
    out: list[tuple[str, int, int]] = []
    for i, lab in enumerate(labels):
        if out and out[-1][0] == lab:
            out[-1] = (lab, out[-1][1], i + 1)
        else:
            out.append((lab, i, i + 1))
    return out


def test_links_lost_and_recovered_in_real_time(tmp_path, machine):
    sim_port, gcs_port, z_port = free_port(), free_port(), free_port(socket.SOCK_STREAM)
    out = tmp_path / "svc"
    procs: list[subprocess.Popen] = []
    gcs = GroundStation(gcs_port, ROLL_STICK, THRUST_Z)
    t = {}
    try:
        svc = start_minmpc(["service", "--scenario", "helix-novice", "--gcs", f"udpin:127.0.0.1:{gcs_port}",
                      "--sim", f"udpout:127.0.0.1:{sim_port}", "--out", str(out), "--vehicle", "ll1",
                      "--zenoh-listen", f"tcp/127.0.0.1:{z_port}", "-v"], tmp_path / "svc.log", machine)
        procs.append(svc)
        gcs.start()
        assert gcs.wait_for(lambda: gcs.heartbeats, 40), (tmp_path / "svc.log").read_text()[-2000:]
        watch_out = (tmp_path / "health.jsonl").open("w")
        watch = machine.popen([sys.executable, "-m", "minmpc", "watch", "--vehicle", "ll1", "--connect",
                                  f"tcp/127.0.0.1:{z_port}", "--topic", "health"], stdout=watch_out,
                                 stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        procs.append(watch)
        # sticks first, then arm, then the simulator: the flight starts at t = 0 with fresh input (the arm
        # command leaves the same socket after these MANUAL_CONTROL, so the service has them first)
        gcs.sending.set()
        assert gcs.wait_for(lambda: gcs.manual_sent >= 3, 10)
        gcs.outbox.put(gcs.link.mav.command_long_encode(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0))
        ack = gcs.wait_for(lambda: [a for a in gcs.acks if a.command == mav.MAV_CMD_COMPONENT_ARM_DISARM], 10)
        assert ack and ack[0].result == mav.MAV_RESULT_ACCEPTED
        sim = start_minmpc(["sim", "helix-novice", "--link", f"udpin:127.0.0.1:{sim_port}", "--realtime",
                      "--steps", "4000"], tmp_path / "sim.log", machine)
        procs.insert(0, sim)
        assert gcs.wait_for(lambda: gcs.attitudes > 5, 40), (tmp_path / "sim.log").read_text()[-2000:]

        def texts(text: str) -> list:
            return [x for x in gcs.statustext if x[2] == text]

        # --- pilot input: fly FLY_S of sim time, stop sending for GAP_S of wall time (at least until the
        # service said so), resume
        assert wait_sim_time(gcs, FLY_S, [sim, svc], WAIT_S), (tmp_path / "svc.log").read_text()[-2000:]
        gcs.sending.clear()
        t["cut"] = time.monotonic()
        assert gcs.wait_for(lambda: texts(LOST_TEXT), WAIT_S), (tmp_path / "svc.log").read_text()[-2000:]
        time.sleep(max(t["cut"] + GAP_S - time.monotonic(), 0.0))
        with gcs.lock:
            t["last_input"] = gcs.last_manual_sent  # the newest MANUAL_CONTROL before the gap
            gcs.sending.set()
            t["resume"] = time.monotonic()
        assert gcs.wait_for(lambda: texts(BACK_TEXT), WAIT_S), (tmp_path / "svc.log").read_text()[-2000:]
        assert wait_sim_time(gcs, gcs.attitude_t_ms * 1e-3 + RECOVER_S, [sim, svc], WAIT_S)
        # --- simulator link: SIGSTOP for SIM_STOP_S of wall time
        t["stop"] = time.monotonic()
        sim.send_signal(signal.SIGSTOP)
        time.sleep(SIM_STOP_S)
        sim.send_signal(signal.SIGCONT)
        t["cont"] = time.monotonic()
        with gcs.lock:
            before_ms = gcs.attitude_t_ms  # no state is flown from the stop until the link is back
        assert gcs.wait_for(lambda: texts(SIM_BACK_TEXT), WAIT_S), (tmp_path / "svc.log").read_text()[-2000:]
        # the first state flown after the stop (the notice leaves just before its ATTITUDE), then AFTER_S
        assert gcs.wait_for(lambda: gcs.attitude_t_ms > before_ms, WAIT_S)
        assert wait_sim_time(gcs, gcs.attitude_t_ms * 1e-3 + AFTER_S, [sim, svc], WAIT_S)
        assert sim.poll() is None and svc.poll() is None
        svc.send_signal(signal.SIGINT)
        assert svc.wait(20) == 0

        def final_health() -> bool:  # the service's last health sample, as minmpc watch printed it
            for line in (tmp_path / "health.jsonl").read_text().splitlines()[::-1]:
                if line.startswith("{"):
                    return json.loads(line)["payload"]["controller_restarts"] >= 1
            return False

        assert gcs.wait_for(final_health, 30), (tmp_path / "health.jsonl").read_text()[-2000:]
    finally:
        gcs.close()
        stop_all(procs)
    assert gcs.error is None, gcs.error
    svc_log = (tmp_path / "svc.log").read_text()

    # ------------------------------------------------------------ the step log
    steps = list(read_steps(out / "log.mcap"))
    summary = read_summary(out / "log.mcap")
    r = summary["tube_radius_m"]
    ts = np.array([m["t_s"] for m in steps])
    lam = np.array([m["blend"]["lambda"] for m in steps])
    tau = np.array([m["tau_nm"] for m in steps])
    dev = np.array([m["deviation_m"] for m in steps])
    periods = np.round(np.diff(ts) / DT).astype(int)
    assert np.allclose(np.diff(ts), periods * DT, atol=1e-6) and periods.min() >= 1  # whole steps, in order
    i_gap = int(np.argmax(periods))  # last step before the simulator's stop: the longest gap
    assert periods[i_gap] * DT >= SIM_STOP_S - SIM_RESTORE_S - 2 * DT, periods[i_gap]
    missing = int(np.sum(periods - 1))  # states not flown: each must be one the service dropped as stale

    p = QuadrotorParams()
    sc = load_scenario(resolve_scenario("helix-novice"))
    roll_rad = ROLL_STICK * math.radians(sc.pilot.max_tilt_deg)
    hover_om = math.sqrt(p.mass_kg * p.gravity_mps2 / (4 * p.c_t))

    def label(m) -> str:
        pl = m["pilot"]
        if pl["roll_rad"] == pytest.approx(roll_rad, rel=1e-12):
            return "stick"
        if pl["roll_rad"] == 0.0 and pl["pitch_rad"] == 0.0 and pl["omega_khz"] == pytest.approx([hover_om] * 4,
                                                                                                  rel=1e-12):
            return "neutral"
        return "other"

    runs = _runs([label(m) for m in steps[: i_gap + 1]])
    assert [x[0] for x in runs] == ["stick", "neutral", "stick"], runs
    _, i_loss, i_back = runs[1]  # the neutral run: input lost
    n_loss = i_back - i_loss
    # the loss is where the service said it was, in its own (sim) clock
    lost_at = [float(x) for x in re.findall(r"pilot input lost at t=([0-9.]+) s", svc_log)]
    back_at = [float(x) for x in re.findall(r"pilot input back at t=([0-9.]+) s", svc_log)]
    assert lost_at == [pytest.approx(ts[i_loss], abs=5e-4)] and back_at == [pytest.approx(ts[i_back], abs=5e-4)]
    # and it lasted as long as the promise says, from the events the ground station saw (one monotonic
    # clock for every process of this machine): it starts COM_RC_LOSS_T after the service received the
    # last input, so no earlier than last sent + 0.5 s and no later than the warning's arrival; it ends
    # with the first input received after the resume, so no earlier than the resume and no later than the
    # notice's arrival.  The step log counts it in sim time, where a step is up to SIM_STALE_S (the
    # staleness rule) plus one period late against the wall clock at either end.
    lost_rx = [x[0] for x in gcs.statustext if x[2] == LOST_TEXT]
    back_rx = [x[0] for x in gcs.statustext if x[2] == BACK_TEXT]
    assert len(lost_rx) == 1 and len(back_rx) == 1
    shortest = t["resume"] - lost_rx[0]
    longest = back_rx[0] - (t["last_input"] + INPUT_TIMEOUT_S)
    slack = SIM_STALE_S + DT
    assert shortest - slack <= n_loss * DT <= longest + slack, (shortest, n_loss * DT, longest)
    # --- during the loss: λ at the loss value, νʳ hover-neutral (checked by the label)
    assert np.all(lam[i_loss:i_back] <= LAMBDA_LOSS), lam[i_loss:i_back].max()
    assert np.count_nonzero(lam[i_loss:i_back] == LAMBDA_LOSS) >= n_loss - 2
    # --- after resumption: λ rises no faster than Δt/τ until the blender has it again
    # (the first hand-over after the input returned: arming with the sticks live ramped λ too, and that
    # ramp may have handed over before the loss)
    backs = [float(x) for x in re.findall(r"pilot authority back at t=([0-9.]+) s", svc_log)]
    backs = [x for x in backs if ts[i_back] <= x < ts[i_gap]]
    i_hand = i_gap + 1
    if backs:
        i_hand = int(np.argmin(np.abs(ts - backs[0])))
    rise = DT / LAMBDA_RECOVERY_TAU_S
    d_lam = np.diff(lam[i_back - 1: i_hand + 1])
    assert d_lam.max() <= rise + 1e-12, d_lam.max()
    assert np.all(d_lam[:-1] > 0)  # strictly rising while recovering
    assert lam[i_hand] > 0.3
    # --- the torque command: largest step between consecutive steps.  Normal flight: from the end of
    # the initial λ hold to the loss, the hand-back at arming included; recovery: from the last lost
    # step for RECOVER_S.  Pairs with a step whose QP was not ok are left out of both: a deadline
    # overrun (a loaded machine) applies the fallback command, a step of its own that says nothing
    # about λ.
    d_tau = np.abs(np.diff(tau, axis=0)).max(axis=1)  # d_tau[i]: step i -> i + 1
    ok = np.array([m["solver"]["qp_status"] == "ok" for m in steps])
    pair_ok = ok[:-1] & ok[1:]
    n_hold = BlenderSettings().lambda_initial_hold_steps
    normal = [i for i in range(n_hold, i_loss - 1) if pair_ok[i]]
    rec_end = min(i_back + int(round(RECOVER_S / DT)), i_gap)
    recovery = [i for i in range(i_back - 1, rec_end) if pair_ok[i]]
    y, x = float(d_tau[normal].max()), float(d_tau[recovery].max())
    entry = float(d_tau[i_loss - 1: i_loss + 2].max())
    left_out = int(np.count_nonzero(~pair_ok[: i_gap]))
    print(f"\nlargest torque step at recovery: {x:.4f} N·m vs normal flight {y:.4f} N·m "
          f"(loss entry {entry:.4f} N·m; {left_out} pairs with a QP not ok left out); loss {n_loss * DT:.2f} s "
          f"at lambda {LAMBDA_LOSS:g}, authority back {(i_hand - i_back) * DT:.2f} s after input at lambda "
          f"{lam[i_hand]:.3f}; max deviation {dev[: i_gap + 1].max():.3f} m (r = {r} m)")
    assert len(normal) > 100 and len(recovery) > 100
    # No spike at the hand-back: a λ jumping back at once would step the torque by about what the
    # loss entry did (0.03-0.04 N·m).  The largest step of a hand-back through the filter is where the
    # filtered λ meets a falling PH index (the corner of min(λ_PH, filter)).  Until arming ramped λ
    # too, normal flight was taken from 1 s on, to skip the start (λ 0.5 -> PH index in one step), and
    # measured 0.0023 N·m against 0.0027 at recovery with the 44 ms rotor.  Arming with these live
    # sticks now hands λ to the pilot through the same filter (0.0032 N·m at its hand-over, 0.975 s,
    # and 0.0010 N·m from 1 s to the loss).  What the product promises is the filter (asserted exactly
    # above: λ rises by at most Δt/τ a step); its consequence for the torque is "no spike", i.e. far below
    # what a λ jump gives, the loss entry's step: a quarter of it.  (A bound against the normal flight's own
    # largest step, 1.5x, measured the machine: a loaded CI core gave 0.0051 against 1.5 x 0.0032.)
    assert x < 0.25 * entry, (x, y, entry)
    # --- the vehicle kept tracking the reference: inside the tube
    assert dev[: i_gap + 1].max() < r

    # ------------------------------------------------------------ the simulator's stop
    stop_s = t["cont"] - t["stop"]
    jump = ts[i_gap + 1] - ts[i_gap]
    # no step from the backlog the simulator integrated after SIGCONT: the first step after the gap is
    # (nearly) current, and it is a restart from that state
    assert jump >= stop_s - SIM_RESTORE_S - 2 * DT, (jump, stop_s)
    restarts = re.findall(r"controller restarted from the state at t=([0-9.]+) s", svc_log)
    assert restarts == [f"{ts[i_gap + 1]:.3f}"], (restarts, ts[i_gap + 1])
    after = ts[i_gap + 1:]
    # control resumed: AFTER_S of sim time (the test waited for it); a state that came later than stale_s
    # (the restart's first solve on a loaded core) is dropped, and counted: see the health topic below
    assert after[-1] - after[0] >= AFTER_S - DT - 1e-9, (after[0], after[-1], gcs.attitude_t_ms, svc_log[-3000:])
    sim_lost_log = re.findall(r"simulator link lost: no current state for [0-9]+ ms .* after t=([0-9.]+) s", svc_log)
    assert sim_lost_log == [f"{ts[i_gap]:.3f}"], (sim_lost_log, ts[i_gap])  # the last step before the stop
    print(f"simulator stopped {stop_s:.3f} s: steps jump {jump:.3f} s of sim time, "
          f"{len(after)} steps after, {missing} states not flown in all; max deviation after "
          f"{dev[i_gap + 1:].max():.3f} m")

    # ------------------------------------------------------------ what the ground station saw
    # Each notice comes from the service, so it arrives after the event that caused it (the ground station
    # and the service share the machine's monotonic clock) and, on one socket, in the order it was sent.
    texts = gcs.statustext
    lost = [x for x in texts if x[2] == LOST_TEXT]
    assert len(lost) == 1 and lost[0][1] == mav.MAV_SEVERITY_WARNING
    assert t["last_input"] + INPUT_TIMEOUT_S < lost[0][0] < t["resume"], (t, lost)  # declared during the gap
    back = [x for x in texts if x[2] == BACK_TEXT]
    assert len(back) == 1 and back[0][1] == mav.MAV_SEVERITY_INFO and back[0][0] > t["resume"]
    sim_lost = [x for x in texts if x[2] == SIM_LOST_TEXT]
    assert len(sim_lost) == 1 and sim_lost[0][1] == mav.MAV_SEVERITY_CRITICAL
    sim_back = [x for x in texts if x[2] == SIM_BACK_TEXT]
    assert [x[1] for x in sim_back] == [mav.MAV_SEVERITY_INFO]
    # declared no earlier than the stop and before the link was back
    assert t["stop"] < sim_lost[0][0] < sim_back[0][0] and sim_back[0][0] > t["cont"], (t, sim_lost, sim_back)
    assert texts.index(sim_lost[0]) < texts.index(sim_back[0])
    assert not [x for x in texts if "no pilot input" in x[2]]
    # CRITICAL heartbeats and unhealthy motor outputs only while the link was lost: after the stop, and
    # sent before the link-back notice (heartbeats come on the same socket, so they arrive before it)
    critical = [x for x in gcs.heartbeats if x[1] == mav.MAV_STATE_CRITICAL]
    assert critical and all(t["stop"] < x[0] < sim_back[0][0] for x in critical), critical
    assert all(x[2] & mav.MAV_MODE_FLAG_SAFETY_ARMED for x in critical)
    unhealthy = [x for x in gcs.sys_status if not x[1] & mav.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS]
    assert unhealthy and all(t["stop"] < x[0] < sim_back[0][0] for x in unhealthy)

    # ------------------------------------------------------------ the health topic
    lines = [json.loads(x) for x in (tmp_path / "health.jsonl").read_text().splitlines() if x.startswith("{")]
    health = [x["payload"] for x in lines]
    for h in health:
        T.validate_payload("health", h)
    assert any(h["sim_link_lost"] for h in health) and any(h["authority"] == "automatic" for h in health)
    last = health[-1]
    assert last["sim_link_loss_events"] == 1 and last["pilot_loss_events"] == 1, last
    assert last["controller_restarts"] == 1 and last["stale_states"] >= 1 and not last["sim_link_lost"]
    # every state missing from the step log is one the service counted: dropped as stale, or passed over
    # for a newer one already waiting (``skipped_states``, where the service reports it); none unaccounted
    counted = last["stale_states"] + last.get("skipped_states", 0)
    assert counted == missing and last["rejected_states"] == 0, (last, missing)
    assert last["rejected_inputs"] == 0 and last["bad_frames"] == {"gcs": 0, "sim": 0}
    shown = {k: v for k, v in last.items() if k not in ("schema", "version")}
    print(f"health: {len(health)} samples; last {json.dumps(shown)}")
