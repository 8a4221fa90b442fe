"""Latency compensation (service/latency.py) and the in-process transport delay (sim.plant.TransportDelay).

Known answers for the vehicle's per-period hold, the compensator against a second implementation (the
simulator's plant flown over the same torques), the simulator clock's offset once a resting simulator
starts, and in closed loop: a controller whose commands take effect three periods late collides
without compensation and stays in the tube with it.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from minmpc.inproc import RunOptions, run_scenario_inproc
from minmpc.model import QuadrotorModel, hover_state
from minmpc.service.latency import (LatencyCompensator, LatencyEstimate, LatencySettings, SentCommand,
                                    effective_latency_s, held_torques)
from minmpc.service.linkloss import SimLinkWatch
from minmpc.sim.plant import QuadrotorPlant, TorqueSegment, TransportDelay
from minmpc.sim.scenario import open_scenario
from minmpc.sweep import scenario_variant

DT = 0.015
MODEL = QuadrotorModel()
HOVER = np.full(4, MODEL.params.tau_hover_nm)


def test_a_command_takes_effect_at_the_start_of_the_period_it_arrives_in():
    # the real-time simulator flies each period at its end under the last command received
    assert effective_latency_s(0.0, DT) == 0.0
    assert effective_latency_s(0.0149, DT) == 0.0
    assert effective_latency_s(0.015, DT) == pytest.approx(0.015)
    assert effective_latency_s(0.0205, DT) == pytest.approx(0.015)
    assert effective_latency_s(0.0315, DT) == pytest.approx(0.030)
    assert effective_latency_s(math.nan, DT) == 0.0


def test_held_torques_take_each_period_from_the_last_command_sent_before_its_end():
    a, b, c = HOVER * 0.9, HOVER * 1.1, HOVER * 1.2
    sent = [SentCommand(9.990, a), SentCommand(10.004, b), SentCommand(10.020, c)]
    # state of sim time 3.0 s taken at 10.000 s; b sent 4 ms after it, c 20 ms after; this step's command +32 ms
    segs = held_torques(sent, 10.0, 3.0, HOVER * 0.5, 0.032, DT)
    assert [round(s.duration_s, 6) for s in segs] == [0.015, 0.015]
    np.testing.assert_array_equal(segs[0].tau_nm, b)  # period [0, 15) ms: b arrived before its end
    np.testing.assert_array_equal(segs[1].tau_nm, c)  # period [15, 30) ms: c
    # nothing sent since: the last command before the state, merged into one segment
    segs = held_torques([SentCommand(9.990, a)], 10.0, 3.0, HOVER, 0.046, DT)
    assert len(segs) == 1 and segs[0].duration_s == pytest.approx(0.045)
    np.testing.assert_array_equal(segs[0].tau_nm, a)
    # nothing sent at all: the torque the vehicle reported with the state
    np.testing.assert_array_equal(held_torques([], 10.0, 3.0, c, 0.02, DT)[0].tau_nm, c)
    # on time: nothing to predict over
    assert held_torques([SentCommand(9.990, a)], 10.0, 3.0, a, 0.010, DT) == []


def test_held_torques_follow_the_plan_the_vehicle_flies_between_commands():
    """A command with its plan (MINMPC_ROTOR_PLAN): in the period it arrived in, the command; in the periods
    after, the plan's stage for each (the last one held), until a newer command arrives."""
    a = HOVER * 0.9
    plan = np.array([HOVER * 1.01, HOVER * 1.02])
    # sent 4 ms after the state (period 0); its plan's stage 1 starts one period later, at sim 3.015 s
    sent = [SentCommand(10.004, a, plan_start_s=3.015, plan_nm=plan)]
    segs = held_torques(sent, 10.0, 3.0, HOVER, 0.062, DT)  # 4 periods
    got = [(round(s.duration_s, 6), s.tau_nm) for s in segs]
    assert [d for d, _ in got] == [0.015, 0.015, 0.030]
    for (_, tau), want in zip(got, (a, plan[0], plan[1])):
        np.testing.assert_array_equal(tau, want)
    # a newer command (sent in period 2) supersedes the plan from its own period on
    b = HOVER * 1.3
    segs = held_torques([*sent, SentCommand(10.031, b)], 10.0, 3.0, HOVER, 0.062, DT)
    np.testing.assert_array_equal(segs[-1].tau_nm, b)
    assert [round(s.duration_s, 6) for s in segs] == [0.015, 0.015, 0.030]


def test_latency_estimate_is_the_running_median_of_measured_feedback_times():
    e = LatencyEstimate(3)
    assert e.expected_s == 0.0
    for v in (0.020, 0.021, math.nan, -1.0, 0.5, 0.022):  # the NaN and the negative are not measurements
        e.observe(v)
    assert e.expected_s == pytest.approx(0.022)  # median of the last three: 0.021, 0.5, 0.022


@pytest.mark.parametrize("bad, match", [({"window": 0}, "window"), ({"max_s": 0.0}, "max_s"),
                                         ({"substep_s": math.inf}, "substep_s"), ({"compensate": 1}, "compensate")])
def test_latency_settings_name_the_bad_field(bad, match):
    with pytest.raises(ValueError, match=match):
        LatencySettings(**bad)


def test_the_prediction_is_the_simulators_plant_flown_over_the_same_torques():
    """Second implementation: QuadrotorPlant (1 ms RK4 steps) under the same piecewise-constant torques.
    Same model and the same RK4 steps: equal to round-off (1e-12 on states of order 1)."""
    rng = np.random.default_rng(3)
    xi0 = hover_state(MODEL.params, np.array([0.3, -0.2, 1.0]))
    xi0[6:9] = [0.4, -0.3, 0.1]  # moving
    segs = [TorqueSegment(0.015, HOVER * (1 + 0.3 * rng.standard_normal(4))),
            TorqueSegment(0.007, HOVER * (1 + 0.3 * rng.standard_normal(4))),
            TorqueSegment(0.030, HOVER * (1 + 0.3 * rng.standard_normal(4)))]
    comp = LatencyCompensator(MODEL, DT)
    got, span = comp.predict(xi0, segs)
    plant = QuadrotorPlant(MODEL, xi0, DT)
    for s in segs:
        plant.advance(s.tau_nm, s.duration_s)
    err = np.max(np.abs(got - plant.state))
    print(f"prediction vs plant over {span * 1e3:.0f} ms: max |diff| {err:.2e}")
    assert span == pytest.approx(0.052) and err < 1e-12
    assert np.max(np.abs(got - xi0)) > 1e-3  # (it did move)
    # capped at max_s: a stall is not a latency
    capped, span = LatencyCompensator(MODEL, DT, LatencySettings(max_s=0.03)).predict(xi0, segs)
    assert span == pytest.approx(0.030)


def test_transport_delay_holds_earlier_commands_until_each_arrives():
    xi0 = hover_state(MODEL.params)
    a, b = HOVER * 1.05, HOVER * 0.95
    v = TransportDelay(QuadrotorPlant(MODEL, xi0, DT), 0.030)
    assert [(round(s.duration_s, 6)) for s in v.pending()] == [0.030]  # hover until a command sent now arrives
    v.send(a)
    v.advance(DT)
    pend = v.pending()
    assert [round(s.duration_s, 6) for s in pend] == [0.015, 0.015]
    np.testing.assert_array_equal(pend[0].tau_nm, HOVER)
    np.testing.assert_array_equal(pend[1].tau_nm, a)
    v.send(b)
    v.advance(3 * DT)
    ref = QuadrotorPlant(MODEL, xi0, DT)  # by hand: hover 30 ms, a 15 ms, b from then on
    ref.advance(HOVER, 0.030)
    ref.advance(a, 0.015)
    ref.advance(b, 0.015)
    assert np.max(np.abs(v.state - ref.state)) < 1e-12
    with pytest.raises(ValueError, match="multiple of the plant step"):
        TransportDelay(QuadrotorPlant(MODEL, xi0, DT), 0.0005)


def test_the_clock_of_a_started_simulator_is_based_on_its_first_state_not_on_its_rest():
    """A resting simulator re-publishes state 0 with its clock held; its clock starts at the first armed
    command, which a slow first step sends 45 ms after the last rest state.  The first state of the
    started clock is current, and so are the next ones: the offset is based on it."""
    w = SimLinkWatch()
    for k in range(5):
        assert w.on_state(0.0, 20.0 + k * DT)  # at rest, arriving every period
    t_start = 20.0 + 4 * DT + 0.045  # the first command starts the clock
    for k in range(1, 6):
        now = t_start + k * DT + 0.0005
        assert w.on_state(k * DT, now)
        assert w.lateness_s(k * DT, now) == pytest.approx(0.0, abs=1e-9)
    # a state that then waits 12 ms in the socket is 12 ms late
    assert w.lateness_s(6 * DT, t_start + 6 * DT + 0.0125) == pytest.approx(0.012, abs=1e-9)


def _flight(delay_s: float, compensate: bool) -> dict:
    sc = scenario_variant(open_scenario("helix-novice"), "bang-bang@0", 10)
    return run_scenario_inproc(sc, None, RunOptions(
        deadline_s=math.inf, inject_solver_delay_s=delay_s, steps=200, write_log=False,
        latency=LatencySettings(compensate=compensate))).summary


def test_commands_three_periods_late_collide_without_compensation_and_stay_in_the_tube_with_it():
    """In process, every feedback 50 ms slower: its command takes effect 45 ms after its state (3 periods),
    deterministic in simulated time.  The bang-bang adversary of the grid on the helix, 3 s.  Measured:
    without compensation it hits the pillar at 1.6 s (0.74 m from the reference); with it, 0.115 m, as
    without any delay (0.111 m).  The bounds are the grid's targets: no collision, ≤ 1.1 r = 0.33 m."""
    late = _flight(0.05, compensate=False)
    comp = _flight(0.05, compensate=True)
    print(f"uncompensated {late['outcome']} {late['max_deviation_m']:.3f} m; "
          f"compensated {comp['outcome']} {comp['max_deviation_m']:.3f} m")
    assert late["outcome"] == "collision"
    assert comp["outcome"] == "completed" and comp["max_deviation_m"] <= 1.1 * comp["tube_radius_m"]
    assert comp["fraction_outside_tube"] == 0.0


def test_latency_compensation_is_opt_in_and_reaches_only_the_real_time_service(tmp_path):
    """Off by default (docs/controller.md says why); ``--latency-compensation`` of scenario run and sweep reaches
    the real-time service only: a lockstep service has no latency, the simulator and the pilot predict nothing."""
    from minmpc.service.daemon import ServiceSettings
    from minmpc.sim.scenario import builtin_scenario
    from minmpc.sitl import SitlOptions, _child_args
    from minmpc.sweep import SweepSpec

    assert ServiceSettings().latency_compensation is False and SitlOptions().latency_compensation is False
    sc = builtin_scenario("helix-novice")
    sim, svc, pilot = _child_args(sc, tmp_path, SitlOptions(realtime=True, latency_compensation=True, zenoh=False))
    assert "--latency-compensation" in svc and "--latency-compensation" not in sim + pilot
    _, svc, _ = _child_args(sc, tmp_path, SitlOptions(realtime=False, latency_compensation=True, zenoh=False))
    assert "--latency-compensation" not in svc
    spec = SweepSpec(scenario=sc, out_dir=tmp_path, nb=(10,), pilots=("input-loss",), sitl_pilots=("input-loss",),
                     latency_compensation=True, workers=1)
    assert {t.mode: t.latency_compensation for t in spec.tasks()} == {"inproc": True, "sitl-realtime": True}
