"""The pilot's input over the horizon (service/lookahead.py, ``[safety] pilot_lookahead``): held or extrapolated.

Known answers: held, every stage is the input; extrapolated, a ramp's filtered rate follows the first-order
filter's closed form ρ (1 − (1 − α)^k), every stage carries it on to T_e and then holds, clipped to the full
stick tilt and the rotor-speed range with stage 0 untouched.  Then the wiring: the scenario section, the
controller's per-stage references, and MiStep handing the QP the extrapolated horizon only when asked.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from minmpc.inproc import ClosedLoop, RunOptions
from minmpc.model import QuadrotorModel, hover_state
from minmpc.safety import PilotLookahead, SafetySettings
from minmpc.service.controller import SLICE_NU, MiSettings, MixedInitiativeController
from minmpc.service.lookahead import PilotInputLookahead
from minmpc.sim.scenario import ScenarioError, builtin_scenario, load_scenario

N, DT = 50, 0.015
TILT = math.radians(25.0)
OMEGA = (0.0, 0.09)  # kHz
NU0 = np.array([0.05, -0.02, 0.06, 0.061, 0.062, 0.063])  # rad, rad, kHz x4: inside every clip


def _lookahead(mode: str, tf: float = 0.05, te: float = 0.3) -> PilotInputLookahead:
    s = SafetySettings(pilot_lookahead=mode, lookahead_rate_filter_s=tf, lookahead_extrapolate_s=te)
    return PilotInputLookahead(s, N, DT, TILT, OMEGA)


def test_held_every_stage_is_the_input():
    la = _lookahead("hold")
    assert not la.extrapolates
    for k in range(3):
        h = la.horizon(NU0 + 0.01 * k)
        assert h.shape == (N + 1, 6)
        np.testing.assert_array_equal(h, np.tile(NU0 + 0.01 * k, (N + 1, 1)))


def test_a_ramps_rate_is_the_filters_closed_form_carried_on_then_held():
    tf, te = 0.05, 0.3
    la = _lookahead("extrapolate", tf, te)
    rho = np.array([0.2, -0.1, 0.01, 0.0, -0.01, 0.02])  # rad/s, kHz/s: a steady stick motion
    alpha = DT / (tf + DT)
    for k in range(12):
        nu = NU0 + rho * k * DT
        h = la.horizon(nu)
    # 11 filter updates from rate 0 toward the ramp's constant finite difference ρ; 1e-12: rounding of
    # the recursion (the closed form is exact in exact arithmetic)
    want_rate = rho * (1.0 - (1.0 - alpha) ** 11)
    np.testing.assert_allclose(la.rate, want_rate, rtol=0, atol=1e-12)
    ahead = np.minimum(np.arange(N + 1) * DT, te)[:, None]
    np.testing.assert_allclose(h, nu + ahead * want_rate, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(h[0], nu)  # stage 0 is the input
    assert np.all(h[20:] == h[20])  # held after T_e = 0.3 s = 20 stages


def test_a_ramp_sampled_with_states_passed_over_has_the_ramps_rate():
    """A real-time service that passes over states gives horizon() the time since the last input: the
    finite difference is then the ramp's rate, not that many times it.  Known answer: a steady ramp whose
    inputs arrive every third period, from rate 0, reaches ρ (1 − (1 − α₃)^k) after k updates with the
    filter of a 3Δt step, α₃ = 3Δt / (T_f + 3Δt); counting one Δt a step gave 3× that."""
    tf = 0.05
    la = _lookahead("extrapolate", tf, 0.3)
    rho = np.array([0.2, -0.1, 0.01, 0.0, -0.01, 0.02])
    for k in range(6):
        la.horizon(NU0 + rho * 3 * k * DT, elapsed_s=3 * DT)
    a3 = 3 * DT / (tf + 3 * DT)
    # 1e-12: the recursion's rounding, as in the ramp test above
    np.testing.assert_allclose(la.rate, rho * (1.0 - (1.0 - a3) ** 5), rtol=0, atol=1e-12)
    la.reset()
    la.horizon(NU0)
    la.horizon(NU0 + rho * DT)  # the default: one period
    np.testing.assert_allclose(la.rate, rho * DT / (tf + DT), rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match=r"elapsed_s must be a positive number of seconds, got 0\.0"):
        la.horizon(NU0, elapsed_s=0.0)


def test_extrapolation_stays_inside_what_a_pilot_can_command():
    la = _lookahead("extrapolate")
    la.horizon(np.array([0.0, 0.0, 0.05, 0.05, 0.05, 0.05]))
    full = np.array([TILT, -TILT, 0.09, 0.0, 0.09, 0.0])  # a full stick and thrust jump in one step
    h = la.horizon(full)
    assert np.all(np.abs(h[:, :2]) <= TILT) and np.all((h[:, 2:] >= 0.0) & (h[:, 2:] <= 0.09))
    np.testing.assert_array_equal(h[-1], full)  # pushed outward, clipped: the limits themselves
    beyond = np.array([1.2 * TILT, 0.0, 0.05, 0.05, 0.05, 0.05])  # a scenario whose stick tilts further
    h2 = la.horizon(beyond)
    np.testing.assert_array_equal(h2[0], beyond)
    assert np.all(h2[:, 0] <= 1.2 * TILT)
    la.reset()
    np.testing.assert_array_equal(la.horizon(NU0), np.tile(NU0, (N + 1, 1)))  # no history: rate 0
    with pytest.raises(ValueError, match=r"nu_ref must be 6 finite numbers"):
        la.horizon(np.array([np.nan, 0, 0, 0, 0, 0]))


@pytest.mark.parametrize("field, value, match", [
    ("pilot_lookahead", "guess", r"SafetySettings\.pilot_lookahead must be one of hold, extrapolate"),
    ("lookahead_rate_filter_s", 0.0, r"SafetySettings\.lookahead_rate_filter_s must be a positive number"),
    ("lookahead_extrapolate_s", math.inf, r"SafetySettings\.lookahead_extrapolate_s must be a positive number"),
    ("lookahead_extrapolate_s", True, r"SafetySettings\.lookahead_extrapolate_s"),
])
def test_bad_lookahead_settings_are_refused_naming_the_field(field, value, match):
    with pytest.raises(ValueError, match=match):
        SafetySettings(**{field: value})


def test_scenario_section_selects_the_lookahead(tmp_path):
    src = builtin_scenario("helix-experienced").read_text()
    good = tmp_path / "good.toml"
    good.write_text(src + '\n[safety]\npilot_lookahead = "extrapolate"\nlookahead_extrapolate_s = 0.15\n')
    sc = load_scenario(good)
    assert sc.safety == SafetySettings(pilot_lookahead=PilotLookahead.EXTRAPOLATE, lookahead_extrapolate_s=0.15)
    assert SafetySettings().pilot_lookahead is PilotLookahead.HOLD  # the paper's Assumption 1 by default
    bad = tmp_path / "bad.toml"
    bad.write_text(src + '\n[safety]\npilot_lookahead = "psychic"\n')
    with pytest.raises(ScenarioError, match=r"bad\.toml: \[safety\]\.pilot_lookahead"):
        load_scenario(bad)


def test_the_controller_takes_one_input_per_stage():
    c = MixedInitiativeController(QuadrotorModel(), MiSettings())
    eta = np.zeros((N + 1, 3))
    stages = NU0 + np.outer(np.arange(N + 1), np.full(6, 1e-4))
    yref, yterm = c.references(eta, stages)
    want = stages.copy()
    want[:, 2:] /= 0.09  # Ω scaled by Ω̄
    np.testing.assert_allclose(yref[:, SLICE_NU], want[:N], rtol=1e-15)
    np.testing.assert_allclose(yterm[SLICE_NU], want[N], rtol=1e-15)
    held, held_term = c.references(eta, NU0)
    np.testing.assert_allclose(held[:, SLICE_NU], np.tile(want[0], (N, 1)), rtol=1e-15)
    np.testing.assert_allclose(held_term[SLICE_NU], want[0], rtol=1e-15)
    with pytest.raises(ValueError, match=r"nu_ref must have shape \(6,\) or \(51, 6\), got \(50, 6\)"):
        c.references(eta, stages[:N])


@pytest.mark.parametrize("mode", ["hold", "extrapolate"])
def test_mistep_hands_the_qp_the_extrapolated_horizon_only_when_asked(mode):
    sc = load_scenario(builtin_scenario("helix-novice"))
    sc = sc.with_safety_mode("blend-only")
    sc = dataclasses.replace(sc, safety=dataclasses.replace(sc.safety, pilot_lookahead=mode))
    cl = ClosedLoop(sc, RunOptions(deadline_s=math.inf))
    seen = []
    feedback = cl.controller.feedback

    def spy(xi, lam, eta, nu, **kw):
        seen.append(np.array(nu))
        return feedback(xi, lam, eta, nu, **kw)

    cl.controller.feedback = spy
    xi = hover_state(cl.model.params, np.array(sc.start_pos_m))
    cl.stepper.reset(xi)
    for k in range(3):
        cl.stepper.prepare(k * DT)
        cl.stepper.command(xi, NU0 + np.array([0.01, 0, 0, 0, 0, 0]) * k)
        cl.stepper.advance()
    if mode == "hold":
        assert all(s.shape == (6,) for s in seen)  # the paper's path: untouched
    else:
        assert all(s.shape == (N + 1, 6) for s in seen)
        assert np.all(seen[0] == seen[0][0])  # the first input has no rate yet
        assert seen[2][5, 0] > seen[2][0, 0]  # a roll stick moving right: predicted further right


def test_mistep_gives_the_lookahead_the_time_its_samples_are_apart():
    """A service step flown after states were passed over (the daemon prepares the missed samples, then
    commands the newest: MiStep sees a later t_s) feeds the look-ahead that sample time's difference: the
    roll rate of a ramp commanded on every third sample is the ramp's, as on every sample."""
    sc = load_scenario(builtin_scenario("helix-novice")).with_safety_mode("blend-only")
    sc = dataclasses.replace(sc, safety=dataclasses.replace(sc.safety, pilot_lookahead="extrapolate"))
    rates = {}
    for every in (1, 3):
        cl = ClosedLoop(sc, RunOptions(deadline_s=math.inf))
        xi = hover_state(cl.model.params, np.array(sc.start_pos_m))
        cl.stepper.reset(xi)
        for k in range(0, 9, every):
            for skipped in range(k - every + 1, k):  # the daemon's catch-up: prepare and shift, no command
                if skipped >= 0:
                    cl.stepper.prepare(skipped * DT)
                    cl.stepper.advance()
            cl.stepper.prepare(k * DT)
            cl.stepper.command(xi, NU0 + np.array([0.2, 0, 0, 0, 0, 0]) * k * DT)  # 0.2 rad/s of roll
            cl.stepper.advance()
        rates[every] = cl.stepper.lookahead.rate[0]
    tf = sc.safety.lookahead_rate_filter_s
    a1, a3 = DT / (tf + DT), 3 * DT / (tf + 3 * DT)
    # the filter's closed forms after 8 and 2 updates (1e-12: rounding); without the elapsed time the
    # every-third case would have read 3 x 0.2 rad/s as its finite difference
    assert rates[1] == pytest.approx(0.2 * (1 - (1 - a1) ** 8), abs=1e-12)
    assert rates[3] == pytest.approx(0.2 * (1 - (1 - a3) ** 2), abs=1e-12)
