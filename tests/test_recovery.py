"""A guess that is no trajectory of the model is re-simulated (OcpSettings.resimulate_defect, RtiOcp.prepare).

Known answers first: the shooting defect of a guess held at one state is the state's own motion over Δt
(a level vehicle at hover speeds moving at v: v Δt in position, nothing else), and a re-simulated guess
is the model's trajectory (that vehicle's straight line, p_i = p_0 + i v Δt).  Then the case the rule is
for, against the controller without it: a vehicle tumbling (roll 100°, pitch 70°, 6 rad/s, two rotors at
full and two near zero torque, falling at 2 m/s), caught by the MI controller of the shipped helix from that
state, in process on the 1 ms plant (sim.plant) with the pilot's sticks centred.  Measured (this 2-core
machine, 300 steps): with the rule 0 failed QPs, 53 re-simulations, level (roll, pitch -0.1°, -0.4°) and 1.17
m from where it started at the end; without it (resimulate_defect = inf) 233 of 300 QPs failed, the guess re-initialized
every third step, and the vehicle fell 98 m.  No timing is asserted.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from minmpc.inproc import ClosedLoop, RunOptions
from minmpc.layout import StateIndex
from minmpc.model import hover_state
from minmpc.ocp import OcpSettings
from minmpc.service.controller import MiSettings
from minmpc.sim.plant import QuadrotorPlant
from minmpc.sim.scenario import builtin_scenario, load_scenario

STEPS = 300  # 4.5 s of simulated time


def _loop(resimulate_defect: float) -> ClosedLoop:
    base = MiSettings()
    mi = dataclasses.replace(base, ocp=dataclasses.replace(base.ocp, resimulate_defect=resimulate_defect))
    return ClosedLoop(load_scenario(builtin_scenario("helix-novice")), RunOptions(deadline_s=math.inf),
                      mi_settings=mi)


def _tumbling_state(cl: ClosedLoop) -> tuple[np.ndarray, np.ndarray]:
    p = cl.model.params
    xi = hover_state(p, np.array(cl.scenario.start_pos_m))
    xi[StateIndex.EULER] = [math.radians(100.0), math.radians(70.0), 0.3]
    xi[StateIndex.RATE_BODY] = [6.0, -6.0, 3.0]
    xi[StateIndex.VEL_BODY] = [1.0, -1.0, -2.0]
    xi[StateIndex.OMEGA] = [0.095, 0.02, 0.095, 0.02]
    tau = np.array([1.0, -1.0, 1.0, -1.0]) * p.tau_max_nm
    return xi, tau


def _fly_from(cl: ClosedLoop, xi0: np.ndarray, tau0: np.ndarray, steps: int) -> tuple[np.ndarray, int]:
    """Fly ``steps`` from ``xi0`` (the controller restarted there, ``tau0`` applied): final state, QP failures."""
    p = cl.model.params
    plant = QuadrotorPlant(cl.model, xi0.copy(), cl.dt_s, 1e-3)
    cl.stepper.reset(xi0, 0, tau0)
    nu_centred = np.array([0.0, 0.0, *([p.omega_hover_khz] * 4)])  # sticks centred: level, hover thrust
    for k in range(steps):
        cl.stepper.prepare(k * cl.dt_s)
        res = cl.stepper.command(plant.state, nu_centred)
        plant.advance(res.tau_nm, cl.dt_s)
        cl.stepper.advance()
    return plant.state, cl.controller.counters.qp_failures


def test_a_guess_held_at_one_state_has_that_states_motion_as_its_defect():
    cl = _loop(OcpSettings().resimulate_defect)
    ocp = cl.controller.ocp
    xi = hover_state(cl.model.params, np.array([0.0, 0.0, 1.0]))
    ocp.initialize(xi)
    ocp.prepare()
    assert ocp.guess_defect() < 1e-12  # hover at hover torque: an equilibrium (rounding only)
    xi[StateIndex.VEL_BODY] = [2.0, 0.0, 0.0]  # level, yaw 0: body x = inertial x
    ocp.initialize(xi)
    ocp.prepare()
    # v Δt = 0.03 m (position scale 1): RK4 integrates a constant velocity exactly; 1e-12 is rounding
    assert ocp.guess_defect() == pytest.approx(2.0 * 0.015, abs=1e-12)
    assert ocp.counters.resimulations == 0  # below the default 2.0: the guess is left as it was


def test_a_resimulated_guess_is_the_models_trajectory():
    cl = _loop(0.01)  # below the guess' 0.03: re-simulated
    ocp = cl.controller.ocp
    xi = hover_state(cl.model.params, np.array([0.0, 0.0, 1.0]))
    xi[StateIndex.VEL_BODY] = [2.0, 0.0, 0.0]
    ocp.initialize(xi)
    ocp.prepare()
    assert ocp.counters.resimulations == 1
    assert ocp.guess_defect() < 1e-12  # no rotor speed reached a bound: a trajectory of the model
    X = ocp.predicted_states()
    i = np.arange(ocp.horizon_steps + 1)
    want = np.array([0.0, 0.0, 1.0]) + np.outer(i * 0.015, [2.0, 0.0, 0.0])
    np.testing.assert_allclose(X[:, StateIndex.POS], want, rtol=0, atol=1e-12)  # the straight line
    np.testing.assert_array_equal(X[:, StateIndex.VEL_BODY], np.tile(xi[StateIndex.VEL_BODY], (i.size, 1)))
    ocp.prepare()  # a consistent guess is not re-simulated again
    assert ocp.counters.resimulations == 1


@pytest.mark.parametrize("bad", [0, -1.0, math.nan, True, "2"])
def test_resimulate_defect_must_be_positive(bad):
    with pytest.raises(ValueError, match=r"OcpSettings.resimulate_defect must be a positive number"):
        OcpSettings(resimulate_defect=bad)


def test_a_tumbling_vehicle_is_caught_with_the_rule_and_not_without():
    caught = _loop(OcpSettings().resimulate_defect)
    xi0, tau0 = _tumbling_state(caught)
    end, failures = _fly_from(caught, xi0, tau0, STEPS)
    resims = caught.controller.counters.resimulations
    lost = _loop(math.inf)
    end_lost, failures_lost = _fly_from(lost, xi0, tau0, STEPS)
    dist = float(np.linalg.norm(end[StateIndex.POS] - xi0[StateIndex.POS]))
    fall = float(xi0[StateIndex.POS][2] - end_lost[StateIndex.POS][2])
    print(f"\nwith the rule: {failures} failed QPs of {STEPS}, {resims} re-simulations, final roll/pitch "
          f"{np.degrees(end[StateIndex.EULER][:2]).round(2)} deg, {dist:.2f} m from the start; without: "
          f"{failures_lost} failed, fell {fall:.1f} m")
    assert failures == 0 and resims > 0
    # level at the end: 3° is five times what it reached (0.1-0.6° measured), far below the tumble's 100°
    assert np.all(np.abs(np.degrees(end[StateIndex.EULER][:2])) < 3.0)
    # (the tumble itself carries it ~1 m before it is caught: 1.5 m says caught, not fallen or flown away)
    assert dist < 1.5 and np.all(np.abs(end[StateIndex.RATE_BODY][:2]) < 0.5)
    assert lost.controller.counters.resimulations == 0
    assert failures_lost > STEPS // 3 and fall > 10.0  # the controller without the rule never catches it
