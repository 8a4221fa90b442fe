"""service/daemon.py directly, in this process (tests/test_daemon.py flies it as a process): its settings'
checks, the simulator-state assembler, the loop's step with MI_NO_BLEND set over the parameter table, and
``minmpc service``'s refusals; then the no-blend path flown through the real service in a lockstep SITL
run, against the same run in process."""

from __future__ import annotations

import math

import numpy as np
import pytest

from minmpc.inproc import ClosedLoop, RunOptions
from minmpc.model import QuadrotorParams, StateIndex, hover_state
from minmpc.pilot import StickInput
from minmpc.proto import mavlink_minmpc as mav
from minmpc.service.daemon import ControlService, ServiceSettings, _StateAssembler, main
from minmpc.service.runlog import read_steps
from minmpc.sim.scenario import builtin_scenario, load_scenario
from minmpc.sim.simproc import encode_state_messages
from minmpc.sitl import SitlOptions, free_port, run_scenario_sitl

NO_BLEND_LAMBDA = 1.0 - 1e-4  # MI_NOBLEND_LAM's default (docs/sitl.md)
STATE_TOL = 1e-6  # float32 on the wire (2^-24 relative), a few conversions on the way back


@pytest.mark.parametrize(("field", "value", "message"), [
    ("sysid", 0, "ServiceSettings.sysid must be 1..255, got 0"),
    ("sysid", 256, "ServiceSettings.sysid must be 1..255, got 256"),
    ("pilot_timeout_s", 0.0, "ServiceSettings.pilot_timeout_s must be positive"),
    ("pilot_resend_s", math.inf, "ServiceSettings.pilot_resend_s must be positive"),
    ("pilot_resend_s", -1.0, "ServiceSettings.pilot_resend_s must be positive"),
    ("sim_timeout_s", 0.0, "ServiceSettings.sim_timeout_s must be positive"),
    ("sim_stale_s", math.nan, "ServiceSettings.sim_stale_s must be positive"),
])
def test_settings_name_the_bad_field(field, value, message):
    with pytest.raises(ValueError, match=message):
        ServiceSettings(**{field: value})


def _state() -> np.ndarray:
    p = QuadrotorParams()
    xi = hover_state(p, np.array([0.4, -0.3, 1.2]), 0.3)
    xi[StateIndex.EULER] = [0.08, -0.06, 0.3]
    xi[StateIndex.VEL_BODY] = [0.2, 0.1, -0.05]
    xi[StateIndex.OMEGA] = p.omega_hover_khz * np.array([1.01, 0.99, 1.02, 0.98])
    return xi


def _wire(messages: list) -> list:
    tx, rx = mav.MAVLink(None, 1, 200), mav.MAVLink(None)
    return [rx.decode(bytearray(m.pack(tx))) for m in messages]


def test_state_assembler_pairs_odometry_and_rotor_speed_of_one_time():
    tau = np.array([0.07, 0.075, 0.08, 0.072])
    odo, rot = _wire(encode_state_messages(mav.MAVLink(None, 1, 200), 30_000, 2, _state(), tau, None))
    a = _StateAssembler()
    assert a.add(rot) is None  # half a state
    t_us, xi = a.add(odo)
    assert t_us == 30_000 and a.rejected == 0
    np.testing.assert_allclose(xi, _state(), rtol=STATE_TOL, atol=STATE_TOL)
    np.testing.assert_allclose(a.applied_tau_nm, tau, rtol=STATE_TOL)  # what the simulator says it applied


def test_state_assembler_rejects_and_counts_bad_halves(caplog):
    m = mav.MAVLink(None, 1, 200)
    a = _StateAssembler()
    bad_frame = m.odometry_encode(15_000, mav.MAV_FRAME_BODY_FRD, mav.MAV_FRAME_LOCAL_NED, 0, 0, 0,
                                  [1.0, 0.0, 0.0, 0.0], 0, 0, 0, 0, 0, 0, [math.nan] * 21, [math.nan] * 21)
    assert a.add(_wire([bad_frame])[0]) is None and a.rejected == 1
    xi = _state()
    xi[StateIndex.VEL_BODY.start] = math.nan
    odo, rot = _wire(encode_state_messages(m, 45_000, 3, xi, np.zeros(4), None))
    assert a.add(odo) is None and a.add(rot) is None and a.rejected == 2
    assert "ODOMETRY with frame" in caplog.text and "non-finite state at t=45000 us rejected" in caplog.text
    # an older half never completed is dropped once a newer state is whole
    old_odo, _ = _wire(encode_state_messages(m, 60_000, 4, _state(), np.zeros(4), None))
    new_odo, new_rot = _wire(encode_state_messages(m, 75_000, 5, _state(), np.zeros(4), None))
    _, old_rot = _wire(encode_state_messages(m, 60_000, 4, _state(), np.zeros(4), None))
    assert a.add(old_odo) is None and a.add(new_odo) is None and a.add(new_rot)[0] == 75_000
    assert a.add(old_rot) is None  # its ODOMETRY went with the newer state


def test_mi_no_blend_set_in_flight_fixes_lambda_from_the_next_preparation():
    """The service's loop in process (sockets unused, lockstep input always there): blended for 20 steps,
    then MI_NO_BLEND = 1 through the parameter table, as PARAM_SET does; from the next preparation phase
    on λ is MI_NOBLEND_LAM, and back to the blender when it is cleared."""
    sc = load_scenario(builtin_scenario("helix-novice"))
    svc = ControlService(sc, ServiceSettings(gcs_url="udpin:127.0.0.1:0", sim_url=f"udpout:127.0.0.1:{free_port()}",
                                             zenoh=False, lockstep_pilot=True, arm_on_start=True,
                                             recorder_in_process=True))
    try:
        svc.gcs._sticks = StickInput(0.1, 0.0, 0.53)  # as if MANUAL_CONTROL had set them
        recs = []
        add = svc.recorder.summary.add
        svc.recorder.summary.add = lambda r: (recs.append(r), add(r))
        svc._wait_pilot_input = lambda resend=None: True
        svc._pilot_input_fresh = lambda t_s: True
        xi = hover_state(QuadrotorParams(), np.array(sc.start_pos_m, float))
        for k in range(60):
            if k == 20:
                svc.params.set("MI_NO_BLEND", 1)
            if k == 40:
                svc.params.set("MI_NO_BLEND", 0)
            svc._on_state(k * 15000, xi)
        svc._flush_deferred()  # the last step's record waits for the next state otherwise
        lam = np.array([r.lam for r in recs])
        assert len(recs) == 60
        blended = lam[3:20]  # after the initial hold
        assert np.all(blended != NO_BLEND_LAMBDA) and np.all(blended > 0.9)
        # set before state 20 arrives: step 20 was prepared at the end of step 19 (RTI), so the change
        # takes effect at the next preparation, step 21, and likewise when it is cleared
        assert np.all(lam[20:21] != NO_BLEND_LAMBDA) and np.all(lam[21:41] == NO_BLEND_LAMBDA), lam[18:42]
        assert np.all(lam[41:] != NO_BLEND_LAMBDA)
        assert svc.stepper.mode.blend
    finally:
        svc.gcs.close()
        svc.sim.close()


@pytest.mark.parametrize(("argv", "message"), [
    (["--sysid", "0"], "minmpc service: --sysid must be 1..255, got 0"),
    (["--sim-stale-s", "-1"], "minmpc service: --sim-stale-s must be positive"),
    (["--scenario", "no-such-scenario"], "minmpc service: "),
])
def test_main_refuses_bad_arguments_with_one_line_and_exit_2(argv, message, capsys):
    assert main(["--gcs", "udpin:127.0.0.1:0", "--sim", f"udpout:127.0.0.1:{free_port()}", "--no-zenoh",
                 *argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith(message) and err.count("\n") == 1, err


@pytest.mark.slow
def test_no_blend_flown_through_the_service_is_the_pilot_alone(tmp_path):
    """A lockstep SITL run with --no-blend (the service started with MI_NO_BLEND = 1): λ is MI_NOBLEND_LAM
    at every step, the initial hold included, and the flight is the in-process no-blend run's (sticks
    through MANUAL_CONTROL's encoding in both)."""
    steps = 200
    sc = builtin_scenario("helix-novice")
    s = run_scenario_sitl(sc, tmp_path / "sitl", SitlOptions(steps=steps, zenoh=False, blend=False))
    assert s["outcome"] == "completed" and s["steps"] == steps
    logged = list(read_steps(tmp_path / "sitl" / "log.mcap"))
    assert [m["blend"]["lambda"] for m in logged] == [NO_BLEND_LAMBDA] * steps
    assert not any(m["blend"]["lambda_held"] for m in logged)
    loop = ClosedLoop(load_scenario(sc), RunOptions(steps=steps, deadline_s=math.inf, wire_sticks=True,
                                                    write_log=False, blend=False))
    inproc = np.array([r.xi[:3] for r in loop.run(None).records])
    pos = np.array([m["pos_m"] for m in logged])
    diff = float(np.abs(pos - inproc).max())
    print(f"no-blend SITL vs in-process: max |Δp| {diff:.2e} m over {steps} steps")
    # the float32 wire of the simulator link is the only difference (docs/sitl.md: 8e-8 m over 200 steps
    # blended); 1e-6 m as tests/test_sitl.py's lockstep agreement
    assert diff < 1e-6
