"""The simulated vehicle's failsafe (sim/failsafe.py): it levels the vehicle and stops it, under both rotor factors.

Known answers: at hover the failsafe commands the hover torque; the moments it asks of the rotors are the
ones the model's own mixer (eqs 10-11, CasADi) produces from its rotor speeds; flown by the simulator's plant
(eq 9, 1 ms RK4) from a tilted, spinning, moving start it comes to rest level, where hover torque flies away.
And the simulator process in real time flies it when commands stop.
"""

from __future__ import annotations

import math
import threading
import time

import casadi as ca
import numpy as np
import pytest

from minmpc.layout import RotorFactor, StateIndex
from minmpc.model import QuadrotorModel, QuadrotorParams, hover_state, rotor_wrench
from minmpc.proto import mavlink_minmpc as mavlink
from minmpc.proto.frames import rotation_from_quat
from minmpc.proto.link import MavlinkUdp
from minmpc.sim.failsafe import FailsafeMode, FailsafeSettings, HoldFailsafe
from minmpc.sim.plant import QuadrotorPlant
from minmpc.sim.scenario import builtin_scenario, load_scenario
from minmpc.sim.simproc import SimOutcome, SimSettings, Simulator

DT = 0.015


def _perturbed(P: QuadrotorParams) -> np.ndarray:
    xi = hover_state(P, np.array([0.0, 0.0, 1.0]))
    xi[StateIndex.EULER] = [math.radians(15), math.radians(-10), 0.3]
    xi[StateIndex.VEL_BODY] = [1.0, 0.5, -0.3]
    xi[StateIndex.RATE_BODY] = [0.5, -0.3, 0.2]
    return xi


def _fly(P: QuadrotorParams, policy, seconds: float) -> tuple[np.ndarray, float]:
    """The plant from the perturbed start under ``policy(xi) -> tau``, held per 15 ms period: (final state,
    largest distance from the start, m)."""
    plant = QuadrotorPlant(QuadrotorModel(P), _perturbed(P), DT, 0.001)
    far = 0.0
    for _ in range(int(round(seconds / DT))):
        plant.advance(policy(plant.state))
        far = max(far, float(np.linalg.norm(plant.state[StateIndex.POS] - [0.0, 0.0, 1.0])))
    return plant.state, far


@pytest.mark.parametrize("factor", list(RotorFactor), ids=[f.value for f in RotorFactor])
def test_hover_is_the_failsafes_equilibrium(factor):
    P = QuadrotorParams(rotor_factor=factor)
    fs = HoldFailsafe(P, DT)
    tau = fs.torque_nm(hover_state(P, np.array([1.0, -2.0, 3.0]), yaw_rad=0.7))
    np.testing.assert_allclose(tau, P.tau_hover_nm, rtol=0, atol=1e-12)  # rounding of a few operations


def test_the_mixer_inverts_the_models_eqs_10_11():
    """The rotor speeds the failsafe wants give, through the model's CasADi rotor_wrench, its thrust and moments."""
    P = QuadrotorParams()
    fs = HoldFailsafe(P, DT)
    want = np.array([11.0, 0.05, -0.03, 0.004])  # F_z N, M N·m: inside what the rotors can do
    w2 = fs._mix_inv @ want
    assert np.all(w2 > 0)
    om = ca.SX.sym("om", 4)
    f_b, m_b = rotor_wrench(om, P)
    got = np.array(ca.Function("w", [om], [ca.vertcat(f_b[2], m_b)])(np.sqrt(w2))).ravel()
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("factor", list(RotorFactor), ids=[f.value for f in RotorFactor])
def test_the_failsafe_levels_and_stops_the_vehicle_where_hover_torque_loses_it(factor):
    """From 15° roll, -10° pitch, 1.2 m/s and 0.6 rad/s: after 3 s level to 0.5°, still to 2 cm/s and
    0.01 rad/s, within 1 m of where it began; hover torque for the same 3 s leaves it over 5 m away."""
    P = QuadrotorParams(rotor_factor=factor)
    fs = HoldFailsafe(P, DT)
    xi, far = _fly(P, fs.torque_nm, 3.0)
    _, far_hover = _fly(P, lambda x: np.full(4, P.tau_hover_nm), 3.0)
    att = np.degrees(np.abs(xi[StateIndex.EULER][:2]))
    print(f"\n{factor.value}: hold ends at roll/pitch {att.round(3)} deg, |v| "
          f"{np.linalg.norm(xi[StateIndex.VEL_BODY]):.4f} m/s, {far:.2f} m from the start at most "
          f"(K_Omega {fs.rotor_speed_gain_nm_per_khz:.2f} N·m/kHz); hover torque: {far_hover:.1f} m")
    assert np.all(att < 0.5)
    assert np.linalg.norm(xi[StateIndex.VEL_BODY]) < 0.02 and np.linalg.norm(xi[StateIndex.RATE_BODY]) < 0.01
    assert far < 1.0 and far_hover > 5.0


def test_failsafe_settings_are_checked():
    with pytest.raises(ValueError, match="FailsafeSettings.damping must be a finite positive number"):
        FailsafeSettings(damping=0.0)
    with pytest.raises(ValueError, match="FailsafeSettings.velocity_bandwidth_fraction must be below 1"):
        FailsafeSettings(velocity_bandwidth_fraction=1.5)
    with pytest.raises(ValueError, match="rotor_speed_pole must be below the rotors' own decay"):
        HoldFailsafe(QuadrotorParams(rotor_factor=RotorFactor.PAPER_LITERAL), DT,
                     FailsafeSettings(rotor_speed_pole=0.99))
    with pytest.raises(ValueError, match="HoldFailsafe: period_s must be positive"):
        HoldFailsafe(QuadrotorParams(), 0.0)
    with pytest.raises(ValueError, match="SimSettings.failsafe must be a FailsafeMode"):
        SimSettings(failsafe="hold")


@pytest.mark.parametrize("mode", list(FailsafeMode), ids=[m.value for m in FailsafeMode])
def test_the_real_time_simulator_flies_its_failsafe_when_commands_stop(mode):
    """The simulator process in real time: one armed command with a roll torque, then silence.  After its
    0.2 s command timeout it flies the failsafe: ``hold`` ends level and nearly still 2.5 s of sim time
    later; under ``hover-torque`` the roll the command started goes on and the vehicle falls."""
    sc = load_scenario(builtin_scenario("helix-novice"))
    sim = Simulator(sc, SimSettings(link="udpin:127.0.0.1:0", lockstep=False, command_timeout_s=0.2, steps=200,
                                    failsafe=mode))
    port = sim.open()
    th = threading.Thread(target=sim.run, daemon=True)
    th.start()
    peer = MavlinkUdp(f"udpout:127.0.0.1:{port}")
    try:
        P = sim.model.params
        c = P.tau_hover_nm / P.tau_max_nm
        peer.send(peer.mav.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0))
        controls = [c, c + 0.02, c, c - 0.02] + [0.0] * 12  # rotor 2 up, 4 down: a rolling moment
        peer.send(peer.mav.hil_actuator_controls_encode(0, controls, 128, 0))  # armed, not lockstep
        last = None
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline and th.is_alive():
            m = peer.recv(1.0, ("ODOMETRY",))
            if m is None:
                continue
            last = m
            if m.time_usec >= 2_700_000:
                break
        assert last is not None and sim.counters.failsafe_entries == 1
        # tilt: the angle between the body's z axis and the vertical (the same in NED/FRD as in ENU/FLU)
        R = rotation_from_quat(tuple(last.q))
        tilt = float(np.degrees(math.acos(min(max(R[2, 2], -1.0), 1.0))))
        speed = float(np.linalg.norm([last.vx, last.vy, last.vz]))
        print(f"\n{mode.value}: at t = {last.time_usec * 1e-6:.2f} s tilt {tilt:.2f} deg, speed {speed:.3f} m/s, "
              f"outcome {sim.outcome}")
        if mode is FailsafeMode.HOLD:
            assert last.time_usec >= 2_700_000, "the simulator did not fly 2.7 s"
            assert tilt < 1.0 and speed < 0.1
        else:  # the roll goes on: the vehicle tilts further and falls, here onto the arena's floor
            assert sim.outcome is SimOutcome.COLLIDED or tilt > 5.0
    finally:
        sim.request_stop("test over")
        th.join(10.0)
        peer.close()
        sim.close()
