"""service/mistep.py directly: one mixed-initiative step (prepare -> command -> record -> advance) on the real
controller and blender that a scenario builds, without a closed loop around it, and BlendMode's checks.

The vehicle hovers at the helix's start with the pilot's sticks at hover-neutral; what is checked is the
λ each step uses and records (the PH index, the initial hold, the no-blend λ, the pilot-loss cap), the
call order the class enforces, and that the command is a finite torque within ±τ̄.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from minmpc.inproc import ClosedLoop, RunOptions
from minmpc.model import hover_state
from minmpc.service.mistep import BlendMode, MiStep
from minmpc.sim.scenario import builtin_scenario, load_scenario


@pytest.fixture(scope="module")
def loop() -> ClosedLoop:
    return ClosedLoop(load_scenario(builtin_scenario("helix-novice")),
                      RunOptions(steps=10, deadline_s=math.inf, write_log=False))


@pytest.fixture
def step(loop) -> MiStep:
    """A fresh MiStep on the loop's controller and blender, reset at hover at the start, blended."""
    st = MiStep(loop.controller, loop.blender, loop.scenario.reference, loop.scenario.world, BlendMode())
    st.reset(_hover(loop))
    return st


def _hover(loop) -> np.ndarray:
    return hover_state(loop.model.params, np.asarray(loop.scenario.start_pos_m, float))


def _neutral(loop) -> np.ndarray:
    """νʳ of hover-neutral sticks: level attitude, every rotor at Ω_hov (6,)."""
    p = loop.model.params
    return np.array([0.0, 0.0, *([p.omega_hover_khz] * 4)])


def _fly(st: MiStep, loop, k: int, **kw):
    t = k * st.dt_s
    st.prepare(t)
    res, rec = st.feedback(t, _hover(loop), _neutral(loop), **kw)
    st.advance()
    return res, rec


@pytest.mark.parametrize("lam", [0.0, 1.0, -0.1, 1.5, math.nan, math.inf])
def test_blend_mode_refuses_a_no_blend_lambda_outside_the_open_unit_interval(lam):
    with pytest.raises(ValueError, match=r"BlendMode.no_blend_lambda must lie strictly inside \(0, 1\)"):
        BlendMode(blend=False, no_blend_lambda=lam)


def test_blend_mode_defaults_and_frozen():
    m = BlendMode()
    assert (m.blend, m.no_blend_lambda) == (True, 1.0 - 1e-4)
    with pytest.raises(AttributeError):
        m.blend = False  # frozen: a mode is replaced, never changed under a running step


def test_calls_out_of_order_are_refused(loop):
    st = MiStep(loop.controller, loop.blender, loop.scenario.reference, loop.scenario.world)
    st.reset(_hover(loop))
    with pytest.raises(RuntimeError, match=r"mode_lambda before prepare"):
        st.mode_lambda
    with pytest.raises(RuntimeError, match=r"command\(\) before prepare"):
        st.command(_hover(loop), _neutral(loop))
    st.prepare(0.0)
    with pytest.raises(RuntimeError, match=r"record\(\) before command"):
        st.record(0.0, _hover(loop), _neutral(loop), None)


def test_initial_hold_then_the_ph_index(step, loop):
    hold = loop.blender.settings.lambda_initial_hold_steps
    recs = [_fly(step, loop, k)[1] for k in range(hold + 3)]
    tau_max = loop.model.params.tau_max_nm
    assert [r.lam for r in recs[:hold]] == [loop.blender.settings.lambda_initial] * hold
    assert [r.lam_held for r in recs] == [True] * hold + [False] * 3
    # at hover on the reference's start point the prediction stays inside B: eq 8 gives the pilot ~all of it
    assert all(r.lam > 0.99 for r in recs[hold:]) and all(r.d_res_m >= 0 for r in recs[hold:])
    for r in recs:
        assert np.all(np.isfinite(r.tau_nm)) and np.all(np.abs(r.tau_nm) <= tau_max + 1e-12)
        np.testing.assert_array_equal(r.ref_pos_m, loop.scenario.reference.position_m(r.t_s))


def test_no_blend_fixes_lambda_from_the_first_step(step, loop):
    step.mode = BlendMode(blend=False, no_blend_lambda=0.9)
    recs = []
    for k in range(4):
        step.prepare(k * step.dt_s)
        assert step.mode_lambda == 0.9  # during the hold too: no-blend does not hold at λ_initial
        recs.append(step.feedback(k * step.dt_s, _hover(loop), _neutral(loop))[1])
        step.advance()
    assert [r.lam for r in recs] == [0.9] * 4 and not any(r.lam_held for r in recs)


def test_lambda_cap_lowers_lambda_only_and_is_checked(step, loop):
    hold = loop.blender.settings.lambda_initial_hold_steps
    for k in range(hold + 1):
        _fly(step, loop, k)
    k = hold + 1
    step.prepare(k * step.dt_s)
    lam = step.mode_lambda
    assert lam > 0.99
    for bad in (0.0, 1.0, -1.0, math.nan):
        with pytest.raises(ValueError, match="lam_cap must lie strictly inside"):
            step.command(_hover(loop), _neutral(loop), lam_cap=bad)
    res, rec = step.feedback(k * step.dt_s, _hover(loop), _neutral(loop), lam_cap=0.25)
    assert rec.lam == 0.25 and not rec.lam_held  # the pilot-loss authority's cap: min(λ, cap)
    step.advance()
    step.mode = BlendMode(blend=False, no_blend_lambda=0.3)
    step.prepare((k + 1) * step.dt_s)
    _, rec2 = step.feedback((k + 1) * step.dt_s, _hover(loop), _neutral(loop), lam_cap=0.5)
    assert rec2.lam == 0.3  # a cap above the mode's λ changes nothing


def test_a_reset_mid_flight_holds_again(step, loop):
    hold = loop.blender.settings.lambda_initial_hold_steps
    for k in range(hold + 2):
        _fly(step, loop, k)
    step.reset(_hover(loop), k0=hold + 2)
    recs = [_fly(step, loop, k)[1] for k in range(hold + 2, 2 * hold + 3)]
    assert [r.lam_held for r in recs] == [True] * hold + [False]
