"""Tests of the pilots (paper IV.A.3, eqs 12-13 and Remark 1): sticks, stick files, replay, emulators.

Conventions under test (see src/minmpc/pilot.py and src/minmpc/model.py): inertial frame
z up, body frame FLU, ZYX Euler angles with R = Rz(psi) Ry(theta) Rx(phi).
``roll = +1`` is full right stick (phi_h = +max_tilt, the vehicle accelerates to
its right, -y), ``pitch = +1`` full forward stick (theta_h = +max_tilt, the
vehicle accelerates forward, +x), ``thrust = 1`` is F_max = 4 C_T Omega_max^2.

Every numeric tolerance carries a comment explaining its size.  The closed-loop
tests use ``deadline_s = inf`` in both NMPCs, so the figures they measure do not
depend on the speed of the machine (only on floating-point round-off).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Callable

import numpy as np
import pytest

from minmpc.model import NX, QuadrotorModel, QuadrotorParams, StateIndex, hover_state
from minmpc.ocp import OcpSettings
from minmpc.pilot import (
    PILOT_PROFILES,
    EmulatedPilot,
    PilotCommand,
    PilotError,
    PilotProfile,
    ReplayPilot,
    StickInput,
    StickMapping,
    StickSample,
    load_stick_file,
    write_stick_file,
)
from minmpc.service.controller import MiSettings, MixedInitiativeController
from minmpc.sim.plant import QuadrotorPlant
from minmpc.sim.reference import HelixReference

# Table I / Table II, typed in again so that the tests do not trust the defaults.
M = 1.04  # kg
G = 9.81  # m/s^2
C_T = 595.0  # N/kHz^2
OMEGA_MAX = 0.09  # kHz
F_MAX = 4.0 * C_T * OMEGA_MAX ** 2  # N, = 19.278 N
OMEGA_HOV = math.sqrt(M * G / (4.0 * C_T))  # kHz, Remark 1 with F = m g
MAX_TILT = math.radians(25.0)  # rad, the shipped scenarios' max_tilt_deg
DT = 0.015  # s, controller period
N = 50  # horizon steps

# Round-off: every quantity here is O(1) or smaller and goes through a handful of
# float operations, so 1e-12 leaves ~4 orders of magnitude above double precision
# while catching any real formula error.
TIGHT = 1e-12

PARAMS = QuadrotorParams()
MODEL = QuadrotorModel(PARAMS)
STICKS = StickMapping(PARAMS, MAX_TILT)

# The shipped helix scenarios' reference (sim/scenarios/helix-*.toml).
HELIX = HelixReference(center_m=(0.0, 0.0, 1.0), radius_m=1.0, climb_rate_mps=0.05,
                       angular_rate_radps=0.35, phase0_rad=0.0, ramp_s=2.0)

# ----------------------------------------------------------------------------- stick mapping


def test_parameters_typed_in_agree_with_defaults():
    assert PARAMS.mass_kg == M and PARAMS.gravity_mps2 == G and PARAMS.c_t == C_T
    assert PARAMS.omega_max_khz == OMEGA_MAX
    assert STICKS.thrust_max_n == pytest.approx(F_MAX, rel=TIGHT)
    assert PARAMS.omega_hover_khz == pytest.approx(OMEGA_HOV, rel=TIGHT)


def test_attitude_sticks_signs_and_scale():
    assert STICKS.to_command(StickInput(1.0, 0.0, 0.5)).roll_rad == pytest.approx(MAX_TILT, abs=TIGHT)
    assert STICKS.to_command(StickInput(-1.0, 0.0, 0.5)).roll_rad == pytest.approx(-MAX_TILT, abs=TIGHT)
    assert STICKS.to_command(StickInput(0.0, 1.0, 0.5)).pitch_rad == pytest.approx(MAX_TILT, abs=TIGHT)
    assert STICKS.to_command(StickInput(0.0, -1.0, 0.5)).pitch_rad == pytest.approx(-MAX_TILT, abs=TIGHT)
    c = STICKS.to_command(StickInput(0.4, -0.3, 0.5))
    assert c.roll_rad == pytest.approx(0.4 * MAX_TILT, abs=TIGHT)
    assert c.pitch_rad == pytest.approx(-0.3 * MAX_TILT, abs=TIGHT)
    # roll does not leak into pitch and vice versa
    assert STICKS.to_command(StickInput(1.0, 0.0, 0.5)).pitch_rad == 0.0
    assert STICKS.to_command(StickInput(0.0, 1.0, 0.5)).roll_rad == 0.0
    # another max tilt scales linearly
    c10 = StickMapping(PARAMS, math.radians(10.0)).to_command(StickInput(0.5, 1.0, 0.5))
    assert c10.roll_rad == pytest.approx(math.radians(5.0), abs=TIGHT)
    assert c10.pitch_rad == pytest.approx(math.radians(10.0), abs=TIGHT)


@pytest.mark.parametrize("thrust", [0.0, 0.1, 0.37, 0.5, 0.9, 1.0])
def test_thrust_stick_is_remark_1(thrust):
    # Omega_ss = sqrt(F / (4 C_T)) with F = thrust * 4 C_T Omega_max^2, i.e. sqrt(thrust) * Omega_max
    omega = STICKS.to_command(StickInput(0.0, 0.0, thrust)).omega_khz
    assert omega == pytest.approx(math.sqrt(thrust * F_MAX / (4.0 * C_T)), abs=TIGHT)
    assert omega == pytest.approx(math.sqrt(thrust) * OMEGA_MAX, abs=TIGHT)


def test_full_and_hover_thrust():
    assert STICKS.to_command(StickInput(0.0, 0.0, 1.0)).omega_khz == pytest.approx(OMEGA_MAX, abs=TIGHT)
    hover_stick = M * G / F_MAX  # = 0.529, the stick position that holds m g
    cmd = STICKS.to_command(StickInput(0.0, 0.0, hover_stick))
    assert cmd.omega_khz == pytest.approx(OMEGA_HOV, abs=TIGHT)
    assert cmd.thrust_n_for(PARAMS) == pytest.approx(M * G, rel=TIGHT)
    assert STICKS.to_command(StickInput(0.0, 0.0, 0.0)).omega_khz == 0.0


@pytest.mark.parametrize("sticks, expected", [
    (StickInput(2.0, 0.0, 0.5), (MAX_TILT, 0.0, math.sqrt(0.5) * OMEGA_MAX)),
    (StickInput(-3.0, 0.0, 0.5), (-MAX_TILT, 0.0, math.sqrt(0.5) * OMEGA_MAX)),
    (StickInput(0.0, 1.5, 0.5), (0.0, MAX_TILT, math.sqrt(0.5) * OMEGA_MAX)),
    (StickInput(0.0, -1e9, 0.5), (0.0, -MAX_TILT, math.sqrt(0.5) * OMEGA_MAX)),
    (StickInput(0.0, 0.0, -0.5), (0.0, 0.0, 0.0)),
    (StickInput(0.0, 0.0, 1.7), (0.0, 0.0, OMEGA_MAX)),
])
def test_out_of_range_sticks_are_clipped(sticks, expected):
    c = STICKS.to_command(sticks)
    assert (c.roll_rad, c.pitch_rad, c.omega_khz) == pytest.approx(expected, abs=TIGHT)


@pytest.mark.parametrize("sticks", [
    StickInput(math.nan, 0.0, 0.5), StickInput(0.0, math.inf, 0.5), StickInput(0.0, 0.0, -math.inf),
    StickInput(0.0, 0.0, math.nan),
])
def test_non_finite_sticks_raise(sticks):
    with pytest.raises(ValueError, match="finite"):
        STICKS.to_command(sticks)


@pytest.mark.parametrize("tilt", [0.0, -0.1, math.radians(60.0), math.radians(75.0), math.nan])
def test_bad_max_tilt(tilt):
    with pytest.raises(ValueError, match="StickMapping.max_tilt_rad"):
        StickMapping(PARAMS, tilt)


def test_to_sticks_inverts_to_command_within_range():
    rng = np.random.default_rng(0)
    cases = [StickInput(float(r), float(p), float(t))
             for r, p, t in zip(rng.uniform(-1, 1, 50), rng.uniform(-1, 1, 50), rng.uniform(0, 1, 50))]
    cases += [StickInput(1.0, -1.0, 1.0), StickInput(-1.0, 1.0, 0.0), StickInput(0.0, 0.0, M * G / F_MAX)]
    for s in cases:
        c = STICKS.to_command(s)
        back = STICKS.to_sticks(c.roll_rad, c.pitch_rad, c.thrust_n_for(PARAMS))
        assert (back.roll, back.pitch, back.thrust) == pytest.approx((s.roll, s.pitch, s.thrust), abs=TIGHT)


def test_to_sticks_saturates():
    s = STICKS.to_sticks(1.0, -1.0, 100.0)  # 57 deg tilts and 100 N are beyond the sticks
    assert (s.roll, s.pitch, s.thrust) == (1.0, -1.0, 1.0)
    s = STICKS.to_sticks(0.0, 0.0, -5.0)
    assert s.thrust == 0.0


# ----------------------------------------------------------------------------- physical signs


def _rot_zyx(phi: float, theta: float, psi: float) -> np.ndarray:
    """R = Rz(psi) Ry(theta) Rx(phi), body -> inertial, typed in independently of the model."""
    cx, sx = math.cos(phi), math.sin(phi)
    cy, sy = math.cos(theta), math.sin(theta)
    cz, sz = math.cos(psi), math.sin(psi)
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return rz @ ry @ rx


def _inertial_accel(cmd: PilotCommand) -> np.ndarray:
    """p̈ at rest (v_b = 0, ω = 0) holding the command's attitude and rotor speeds.

    d/dt (R v_b) = Ṙ v_b + R v̇_b = R v̇_b at v_b = 0, with v̇_b from the model's eq (9).
    """
    xi = hover_state(PARAMS, np.array([0.0, 0.0, 1.0]))
    xi[StateIndex.ROLL] = cmd.roll_rad
    xi[StateIndex.PITCH] = cmd.pitch_rad
    xi[StateIndex.OMEGA] = cmd.omega_khz
    xi_dot = np.asarray(MODEL.rhs()(xi, np.full(4, PARAMS.tau_hover_nm))).ravel()
    assert xi_dot.shape == (NX,)
    np.testing.assert_allclose(xi_dot[StateIndex.POS], 0.0, atol=TIGHT)  # at rest: ṗ = R v_b = 0
    v_dot_b = xi_dot[StateIndex.VEL_BODY]
    return _rot_zyx(cmd.roll_rad, cmd.pitch_rad, 0.0) @ v_dot_b


def test_roll_right_accelerates_to_minus_y():
    phi = 0.1
    cmd = STICKS.to_command(StickInput(phi / MAX_TILT, 0.0, M * G / F_MAX))  # right stick, hover thrust
    assert cmd.roll_rad == pytest.approx(phi, abs=TIGHT) and cmd.omega_khz == pytest.approx(OMEGA_HOV, abs=TIGHT)
    acc = _inertial_accel(cmd)
    # p̈ = R (0, 0, m g / m) - g e3 = g (0, -sin phi, cos phi - 1); m/s^2 of size ~1, 1e-12 is round-off
    np.testing.assert_allclose(acc, G * np.array([0.0, -math.sin(phi), math.cos(phi) - 1.0]), atol=TIGHT)
    assert acc[1] < -0.9  # towards -y: the vehicle's right when facing +x (FLU, z up)


def test_pitch_forward_accelerates_to_plus_x():
    theta = 0.1
    cmd = STICKS.to_command(StickInput(0.0, theta / MAX_TILT, M * G / F_MAX))  # forward stick, hover thrust
    assert cmd.pitch_rad == pytest.approx(theta, abs=TIGHT)
    acc = _inertial_accel(cmd)
    np.testing.assert_allclose(acc, G * np.array([math.sin(theta), 0.0, math.cos(theta) - 1.0]), atol=TIGHT)
    assert acc[0] > 0.9  # forward


# ----------------------------------------------------------------------------- νʳ and the Pilot protocol


def test_nu_ref_layout():
    cmd = STICKS.to_command(StickInput(0.2, -0.4, 0.6))
    nu = cmd.nu_ref()
    assert nu.shape == (6,) and nu.dtype == np.float64
    np.testing.assert_array_equal(nu, [cmd.roll_rad, cmd.pitch_rad] + [cmd.omega_khz] * 4)
    assert nu[0] == pytest.approx(0.2 * MAX_TILT, abs=TIGHT)
    assert nu[1] == pytest.approx(-0.4 * MAX_TILT, abs=TIGHT)
    np.testing.assert_allclose(nu[2:], math.sqrt(0.6) * OMEGA_MAX, atol=TIGHT)


def _samples() -> list[StickSample]:
    return [StickSample(0.5, StickInput(0.1, -0.2, 0.5)),
            StickSample(1.0, StickInput(-1.0, 1.0, 1.0)),
            StickSample(2.0, StickInput(0.0, 0.25, 0.0))]


def _check_pilot_protocol(pilot) -> None:
    for attr in ("command", "reset", "name"):
        assert hasattr(pilot, attr), attr
    assert callable(pilot.command) and callable(pilot.reset)
    assert isinstance(pilot.name, str) and pilot.name


def test_replay_pilot_conforms_to_protocol():
    p = ReplayPilot(_samples(), STICKS)
    _check_pilot_protocol(p)
    assert p.name == "replay"
    assert p.reset(0.0, hover_state(PARAMS)) is None
    assert isinstance(p.command(0.0, hover_state(PARAMS)), PilotCommand)


# ----------------------------------------------------------------------------- stick files

HEADER = "t_s,roll,pitch,thrust\n"


def test_stick_file_round_trip(tmp_path):
    samples = _samples() + [StickSample(2.0 + 1e-9, StickInput(1 / 3, -2 / 3, math.pi / 4))]
    path = tmp_path / "sticks.csv"
    write_stick_file(path, samples)
    assert path.read_text().splitlines()[0] == "t_s,roll,pitch,thrust"
    assert load_stick_file(path) == samples  # repr() of floats round-trips exactly


def test_stick_file_round_trip_numpy_values(tmp_path):
    # Values computed with NumPy (np.float64) must be written as plain numbers:
    # under NumPy 2 repr(np.float64(0.1)) is "np.float64(0.1)".
    t = np.arange(3) * 0.015
    r = np.linspace(-0.5, 0.5, 3)
    samples = [StickSample(t[i], StickInput(r[i], -r[i], np.float64(0.5))) for i in range(3)]
    path = tmp_path / "np.csv"
    write_stick_file(path, samples)
    assert "np.float64" not in path.read_text()
    back = load_stick_file(path)
    assert [(s.t_s, s.sticks.roll, s.sticks.pitch, s.sticks.thrust) for s in back] == \
        [(float(t[i]), float(r[i]), float(-r[i]), 0.5) for i in range(3)]


def test_stick_file_tolerates_spaces_and_blank_lines(tmp_path):
    path = tmp_path / "s.csv"
    path.write_text("t_s, roll, pitch, thrust\n0.0, 0.5, -0.5, 0.3\n\n  ,  , ,\n0.1,0,0,1\n")
    assert load_stick_file(path) == [StickSample(0.0, StickInput(0.5, -0.5, 0.3)),
                                     StickSample(0.1, StickInput(0.0, 0.0, 1.0))]


@pytest.mark.parametrize("text, match", [
    ("time,roll,pitch,thrust\n0,0,0,0.5\n", r"s\.csv:1: header must be 't_s, roll, pitch, thrust'"),
    ("t_s,pitch,roll,thrust\n0,0,0,0.5\n", r":1: header"),
    (HEADER + "0,0,0,0.5\n0.1,abc,0,0.5\n", r"s\.csv:3: non-numeric value"),
    (HEADER + "0,0,0,0.5\n0.1,0,0,0.5\n0.2,1.01,0,0.5\n", r"s\.csv:4: roll must be in \[-1, 1\], got 1\.01"),
    (HEADER + "0,-1.5,0,0.5\n", r":2: roll must be in \[-1, 1\]"),
    (HEADER + "0,0,-2,0.5\n", r":2: pitch must be in \[-1, 1\]"),
    (HEADER + "0,0,0,0.5\n0.1,0,0,1.2\n", r"s\.csv:3: thrust must be in \[0, 1\], got 1\.2"),
    (HEADER + "0,0,0,-0.1\n", r":2: thrust must be in \[0, 1\]"),
    (HEADER + "0,0,0,0.5\n0.1,0,0,0.5\n0.1,0,0,0.5\n", r"s\.csv:4: t_s must increase strictly"),
    (HEADER + "0.2,0,0,0.5\n0.1,0,0,0.5\n", r"s\.csv:3: t_s must increase strictly \(0\.1 after 0\.2\)"),
    (HEADER + "0,0,0,0.5\n0.1,0,0\n", r"s\.csv:3: expected 4 columns, got 3"),
    (HEADER + "0,0,0,0.5,9\n", r"s\.csv:2: expected 4 columns, got 5"),
    (HEADER + "0,nan,0,0.5\n", r"s\.csv:2: non-finite value"),
    (HEADER + "inf,0,0,0.5\n", r":2: non-finite value"),
    ("", r"s\.csv: empty stick file"),
    (HEADER, r"s\.csv: no samples"),
    (HEADER + "\n\n", r"no samples"),
])
def test_bad_stick_file(tmp_path, text, match):
    path = tmp_path / "s.csv"
    path.write_text(text)
    with pytest.raises(PilotError, match=match):
        load_stick_file(path)


def test_missing_stick_file(tmp_path):
    with pytest.raises(PilotError, match=r"stick file not found: .*nope\.csv"):
        load_stick_file(tmp_path / "nope.csv")
    with pytest.raises(PilotError, match="stick file not found"):
        load_stick_file(tmp_path)  # a directory is not a stick file
    with pytest.raises(PilotError, match="stick file not found"):
        ReplayPilot.from_file(tmp_path / "nope.csv", STICKS)


def test_pilot_error_is_a_value_error():
    assert issubclass(PilotError, ValueError)


# ----------------------------------------------------------------------------- replay


@pytest.mark.parametrize("t, index", [
    (-1.0, 0), (0.0, 0), (0.499, 0),  # before the first sample: the first sample
    (0.5, 0), (0.75, 0), (0.999999, 0),  # between samples: the earlier one
    (1.0, 1), (1.5, 1), (1.999, 1),
    (2.0, 2), (2.5, 2), (1e6, 2),  # after the last: the last
])
def test_replay_zero_order_hold(t, index):
    samples = _samples()
    pilot = ReplayPilot(samples, STICKS)
    cmd = pilot.command(t, hover_state(PARAMS))
    assert cmd == STICKS.to_command(samples[index].sticks)


def test_replay_from_file_matches_samples(tmp_path):
    samples = _samples()
    path = tmp_path / "rec.csv"
    write_stick_file(path, samples)
    pilot = ReplayPilot.from_file(path, STICKS)
    for t, i in ((0.0, 0), (0.7, 0), (1.2, 1), (3.0, 2)):
        assert pilot.command(t, hover_state(PARAMS)) == STICKS.to_command(samples[i].sticks)
    # the state is ignored: a replay does not react
    moved = hover_state(PARAMS, np.array([5.0, -3.0, 2.0]))
    assert pilot.command(1.2, moved) == STICKS.to_command(samples[1].sticks)


def test_replay_needs_samples():
    with pytest.raises(PilotError, match="at least one sample"):
        ReplayPilot([], STICKS)


# ----------------------------------------------------------------------------- profiles


def _profile(**changes) -> PilotProfile:
    return dataclasses.replace(PILOT_PROFILES["experienced"], **changes)


def test_shipped_profiles():
    assert set(PILOT_PROFILES) == {"novice", "experienced"}
    for name, prof in PILOT_PROFILES.items():
        assert prof.name == name
    nov, exp = PILOT_PROFILES["novice"], PILOT_PROFILES["experienced"]
    # the paper: experienced = heavily weighted tracking, novice = small weights; skill lives
    # in the weights of eq 12 alone (same look-ahead stage, no delay, same stick period)
    assert all(n < e for n, e in zip(nov.q_pos, exp.q_pos))
    assert all(n < e for n, e in zip(nov.q_vel, exp.q_vel))
    assert (nov.lead_stage, nov.reaction_delay_s, nov.update_period_s) == \
        (exp.lead_stage, exp.reaction_delay_s, exp.update_period_s) == (3, 0.0, 0.015)


@pytest.mark.slow
def test_the_novice_needs_the_assistance_and_the_experienced_pilot_does_not():
    """The skill levels as the paper describes them, on the shipped helix (in process, no deadline):
    the novice alone (λ fixed at 1 − 1e-4) leaves the tube and collides, with the PH blender it
    stays inside and λ drops; the experienced pilot stays inside alone and keeps λ ≈ 1.
    Bounds are set halfway between the measured figures (docs/pilots.md) and the claim's edge."""
    from minmpc.inproc import ClosedLoop, RunOptions
    from minmpc.sim.scenario import open_scenario

    def fly(name: str, blend: bool) -> dict:
        loop = ClosedLoop(open_scenario(f"helix-{name}"), RunOptions(blend=blend, deadline_s=math.inf,
                                                                     write_log=False))
        return loop.run(None).summary

    r = 0.175
    nov_alone, nov_mi = fly("novice", False), fly("novice", True)
    exp_alone, exp_mi = fly("experienced", False), fly("experienced", True)
    print({k: (v["max_deviation_m"], v["fraction_outside_tube"], v["lambda_mean"]) for k, v in
           dict(nov_alone=nov_alone, nov_mi=nov_mi, exp_alone=exp_alone, exp_mi=exp_mi).items()})
    assert nov_alone["collided"] and nov_alone["max_deviation_m"] > 1.5 * r  # measured 0.37 m
    assert not nov_mi["collided"] and nov_mi["fraction_outside_tube"] == 0.0
    assert nov_mi["max_deviation_m"] < 0.5 * r  # measured 0.066 m
    assert nov_mi["lambda_mean"] < 0.97  # measured 0.94: the assistance acts
    assert not exp_alone["collided"] and exp_alone["max_deviation_m"] < 0.3 * r  # measured 0.031 m
    assert exp_mi["lambda_mean"] > 0.99  # measured 0.999: the pilot keeps the authority
    # oscillatory novice inputs: their rate is several times the experienced pilot's (measured 8x)
    assert nov_mi["pilot_metrics"]["attitude_rate_rms_radps"] > 3 * exp_mi["pilot_metrics"]["attitude_rate_rms_radps"]


@pytest.mark.parametrize("field, value", [
    ("q_pos", (1.0, 2.0)),
    ("q_pos", (1.0, 0.0, 1.0)),
    ("q_att", (1.0, -1.0, 1.0)),
    ("q_vel", (math.nan, 1.0, 1.0)),
    ("q_rate", (1.0, 1.0, math.inf)),
    ("q_rate", (1.0, 1.0, 1.0, 1.0)),
    ("q_omega", 0.0),
    ("r_tau", -1.0),
    ("r_tau", math.nan),
    ("terminal_factor", math.inf),
    ("reaction_delay_s", -0.01),
    ("reaction_delay_s", 2.0),
    ("reaction_delay_s", math.nan),
    ("update_period_s", 0.0),
    ("update_period_s", 2.5),
    ("lead_stage", 0),
    ("lead_stage", 1.5),
])
def test_profile_validation_names_the_field(field, value):
    with pytest.raises(ValueError, match=rf"PilotProfile\.{field}"):
        _profile(**{field: value})


# ----------------------------------------------------------------------------- emulated pilots

OCP = OcpSettings(deadline_s=math.inf)
LAMBDA = 1.0 - 1e-4  # the pilot alone through the MI controller (RunOptions.no_blend_lambda)
STEPS = 300  # 4.5 s: the 2 s ramp and 2.5 s at the nominal speed


@pytest.fixture(scope="module")
def controller():
    return MixedInitiativeController(QuadrotorModel(), MiSettings(ocp=OCP)).build()


_PILOTS: dict[str, EmulatedPilot] = {}


def _emulated(profile: PilotProfile) -> EmulatedPilot:
    """Built pilots, cached per profile (each build compiles an OCP, ~1 s)."""
    key = repr(profile)
    if key not in _PILOTS:
        _PILOTS[key] = EmulatedPilot(MODEL, profile, HELIX.position_m, STICKS, OCP).build()
    return _PILOTS[key]


def _fly(pilot: EmulatedPilot, ctl: MixedInitiativeController, steps: int = STEPS,
         ahead: Callable[[int, float], float | None] | None = None) -> dict:
    """Closed loop: the pilot's νʳ through the MI controller at fixed λ; the plant at 1 ms RK4.

    ``ahead(k, t)`` returns the instant to call ``pilot.prepare_next`` for after step k (or None: no call).
    """
    xi0 = hover_state(PARAMS, HELIX.position_m(0.0))
    plant = QuadrotorPlant(MODEL, xi0, DT, 0.001)
    ctl.initialize(xi0)
    pilot.reset(0.0, xi0)
    dev, att, statuses = [], [], set()
    for k in range(steps):
        t = k * DT
        xi = plant.state
        cmd = pilot.command(t, xi)
        if ahead is not None and (t_next := ahead(k, t)) is not None:
            pilot.prepare_next(t_next)
        res = ctl.feedback(xi, LAMBDA, HELIX.horizon(t, N + 1, DT), cmd.nu_ref())
        statuses.add(res.status.value)
        dev.append(np.linalg.norm(xi[StateIndex.POS] - HELIX.position_m(t)))
        att.append((cmd.roll_rad, cmd.pitch_rad, cmd.omega_khz))
        plant.advance(res.tau_nm)
        ctl.shift()
    dev = np.array(dev)
    att = np.array(att)
    rate = np.diff(att[:, :2], axis=0) / DT
    return {"rms_dev_m": float(np.sqrt(np.mean(dev ** 2))), "max_dev_m": float(dev.max()),
            "att_rate_rms_radps": float(np.sqrt(np.mean(np.sum(rate ** 2, axis=1)))),
            "statuses": statuses, "final_xi": plant.state, "commands": att}


@pytest.fixture(scope="module")
def flights(controller):
    return {name: _fly(_emulated(PILOT_PROFILES[name]), controller) for name in ("novice", "experienced")}


@pytest.mark.parametrize("name", ["novice", "experienced"])
def test_prepare_next_changes_no_command(controller, name):
    """The SITL pilot works between steps (``prepare_next``): the novice's 90 ms reaction delay lets it
    solve the next step in advance, the experienced pilot only linearizes and factorizes ahead.  The
    commands are the same to rounding, with right guesses (as in lockstep) and with wrong ones (every
    7th step here: the advance answer is undone and the step solved as usual from a restored copy of
    the iterate).  Same operations on the same numbers, but NumPy's SIMD loops may round differently
    when an array sits at another address: measured up to 1.3e-15, so 1e-12 rad / kHz."""
    pilot = _emulated(PILOT_PROFILES[name])
    steps = 60
    plain = _fly(pilot, controller, steps)["commands"]
    right = _fly(pilot, controller, steps, ahead=lambda k, t: t + DT)["commands"]
    print(f"{name}: max |difference| with right guesses {np.max(np.abs(right - plain)):.1e}")
    np.testing.assert_allclose(right, plain, rtol=0, atol=1e-12)
    wrong = lambda k, t: t + (2 if k % 7 == 3 else 1) * DT  # noqa: E731
    undone = _fly(pilot, controller, steps, ahead=wrong)["commands"]
    print(f"{name}: max |difference| with undone guesses {np.max(np.abs(undone - plain)):.1e}")
    np.testing.assert_allclose(undone, plain, rtol=0, atol=1e-12)
    assert len(np.unique(plain[:, 0])) > 10  # the pilot really moved the sticks


def test_emulated_pilots_conform_to_protocol():
    for name in ("novice", "experienced"):
        p = _emulated(PILOT_PROFILES[name])
        _check_pilot_protocol(p)
        assert p.name == name


def test_emulated_pilot_at_rest_asks_for_hover():
    # Reference held at its start point (t < 0) and the vehicle hovering there:
    # the pilot's optimum is to stay, i.e. level sticks and hover thrust.
    pilot = _emulated(PILOT_PROFILES["experienced"])
    xi0 = hover_state(PARAMS, HELIX.position_m(0.0))
    pilot.reset(-2.0, xi0)
    cmd = pilot.command(-2.0, xi0)  # horizon -2.0 .. -1.25 s: all at the start point
    # QP tolerance 1e-6 in scaled units: 1e-5 rad and 1e-6 kHz (0.001 % of Omega_max)
    assert abs(cmd.roll_rad) < 1e-5 and abs(cmd.pitch_rad) < 1e-5
    assert cmd.omega_khz == pytest.approx(OMEGA_HOV, abs=1e-6)


def test_novice_deviates_more_than_experienced(flights):
    nov, exp = flights["novice"], flights["experienced"]
    for name, f in flights.items():
        print(f"\n{name}: RMS deviation {f['rms_dev_m']:.4f} m, max {f['max_dev_m']:.4f} m, "
              f"attitude-input rate RMS {f['att_rate_rms_radps']:.4f} rad/s, QP {sorted(f['statuses'])}")
    print(f"ratios novice/experienced: deviation {nov['rms_dev_m'] / exp['rms_dev_m']:.2f}, "
          f"input rate {nov['att_rate_rms_radps'] / exp['att_rate_rms_radps']:.2f}")
    for f in flights.values():
        assert f["statuses"] == {"ok"}  # no failed QP: deadline is inf, nothing should fall back
        assert np.all(np.isfinite(f["final_xi"]))
        assert f["max_dev_m"] < 0.175  # both stay inside the tube radius r (measured 0.092 and 0.042 m)
    # Measured (4.5 s, deterministic up to round-off): RMS deviation 0.0617 m vs 0.0328 m (x1.88);
    # attitude-input rate RMS 0.0353 vs 0.0245 rad/s (x1.44).  Margins leave room for round-off
    # and small retuning, yet fail if the profiles swap or stop differing.
    assert nov["rms_dev_m"] > 1.5 * exp["rms_dev_m"]
    assert nov["att_rate_rms_radps"] > 1.2 * exp["att_rate_rms_radps"]


def _moving_states(n: int, step_m: float = 0.03) -> list[np.ndarray]:
    """A state history where the vehicle is found ``step_m`` further to the left (+y) every period.

    Level and at rest in each state (a synthetic history, not a trajectory): the
    pilot's reaction then depends on the position it sees only.
    """
    return [hover_state(PARAMS, HELIX.position_m(0.0) + np.array([0.0, step_m * k, 0.0])) for k in range(n)]


def test_reaction_delay_acts_on_the_old_state():
    delayed_profile = _profile(name="experienced-delayed", reaction_delay_s=0.09)  # 6 periods of 15 ms
    delay_steps = 6
    delayed = _emulated(delayed_profile)
    prompt = _emulated(PILOT_PROFILES["experienced"])  # same weights, no delay
    states = _moving_states(14)
    seen = [states[max(0, k - delay_steps)] for k in range(len(states))]

    def run(pilot, history):
        pilot.reset(0.0, history[0])
        return [pilot.command(k * DT, xi) for k, xi in enumerate(history)]

    cmd_delayed = run(delayed, states)
    cmd_on_seen = run(prompt, seen)  # the prompt pilot, fed what the delayed one should see
    cmd_prompt = run(prompt, states)
    # Identical arithmetic on identical inputs: equal to round-off (rad and kHz, O(0.1)).
    for a, b in zip(cmd_delayed, cmd_on_seen):
        np.testing.assert_allclose(a.nu_ref(), b.nu_ref(), rtol=0, atol=TIGHT)
    # The first delay_steps + 1 commands are computed on the initial state; afterwards
    # on the state 6 steps old.  Reacting to the fresh state gives other sticks: measured
    # 2.4 mrad apart at k = 1 (3 cm offset seen), up to 14 mrad at k = 6; 1 mrad is the floor.
    diff = [abs(a.roll_rad - b.roll_rad) for a, b in zip(cmd_delayed, cmd_prompt)]
    assert diff[0] < TIGHT  # at k = 0 both see states[0]
    assert min(diff[1:]) > 1e-3, diff
    # The reference starts towards +y, so at rest both roll slightly left (< 0).  The prompt
    # pilot answers the offset to the left with right stick (roll > 0, towards -y) from k = 2
    # on; the delayed one keeps rolling left until it sees the first moved state at k = 7.
    assert cmd_delayed[0].roll_rad < 0 and cmd_prompt[0].roll_rad < 0
    assert all(c.roll_rad < 0 for c in cmd_delayed[:delay_steps + 1])
    assert all(c.roll_rad > 0 for c in cmd_prompt[2:])
    assert cmd_delayed[delay_steps + 1].roll_rad > cmd_delayed[delay_steps].roll_rad + 1e-3


def test_update_period_holds_the_sticks():
    held = _emulated(_profile(name="experienced-held", update_period_s=0.045))  # sticks moved every 3 periods
    states = _moving_states(10)
    held.reset(0.0, states[0])
    cmds = [held.command(k * DT, xi) for k, xi in enumerate(states)]
    for k in range(len(cmds)):
        if k % 3:
            assert cmds[k] == cmds[k - 1]  # zero-order hold between updates: the same object
        elif k:
            assert cmds[k] != cmds[k - 1]  # a fresh solve on a moved vehicle gives other sticks
