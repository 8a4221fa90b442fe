"""The paper's claims measured on the shipped scenarios (in-process closed loop).

Runs use ``deadline_s = inf`` so that the figures do not depend on how busy
the machine is (a slow step would otherwise be replaced by the previous
stage-1 input, paper IV.D); timing is `minmpc bench`'s job, not a test's.
"""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from minmpc.inproc import ClosedLoop, RunOptions, RunOutcome, run_scenario_inproc
from minmpc.model import hover_state
from minmpc.service.blender import BlenderSettings
from minmpc.service.mistep import BlendMode
from minmpc.sim.plant import QuadrotorPlant
from minmpc.proto.logschema import validate_summary
from minmpc.service.runlog import export_csv, read_steps, read_summary
from minmpc.sim.scenario import builtin_scenario, load_scenario

R = 0.175
OMEGA_MAX, TAU_MAX = 0.09, 0.1285
# Bounds are hard constraints of an interior-point QP at the shooting nodes
# (tolerance 1e-6 in scaled units) and the plant integrates 1 ms sub-steps in
# between: 1e-6 of the scaled range is the honest slack.
BOUND_TOL = 1e-6


def _run(tmp_path_factory, name: str, blend: bool):
    out = tmp_path_factory.mktemp(f"{name}-{'blend' if blend else 'noblend'}")
    res = run_scenario_inproc(load_scenario(builtin_scenario(name)), out,
                              RunOptions(blend=blend, deadline_s=math.inf))
    return res, out


@pytest.fixture(scope="module")
def novice(tmp_path_factory):
    return _run(tmp_path_factory, "helix-novice", True)


@pytest.fixture(scope="module")
def experienced(tmp_path_factory):
    return _run(tmp_path_factory, "helix-experienced", True)


@pytest.fixture(scope="module")
def novice_alone(tmp_path_factory):
    return _run(tmp_path_factory, "helix-novice", False)


@pytest.mark.slow
@pytest.mark.parametrize("which", ["novice", "experienced"])
def test_mi_keeps_both_pilots_inside_the_tube(which, request):
    res, out = request.getfixturevalue(which)
    s = res.summary
    print(f"{which}: max dev {s['max_deviation_m']:.4f} m, outside {s['fraction_outside_tube']:.4f}, "
          f"clearance {s['min_obstacle_clearance_m']:.3f} m, lambda mean {s['lambda_mean']:.3f}")
    assert res.outcome is RunOutcome.COMPLETED
    assert s["steps"] == 1333
    assert s["max_deviation_m"] <= 1.05 * R
    assert s["fraction_outside_tube"] <= 0.02
    assert not s["collided"]
    assert s["min_obstacle_clearance_m"] > 0.0
    assert 0.0 - BOUND_TOL <= s["rotor_speed_min_khz"] and s["rotor_speed_max_khz"] <= OMEGA_MAX + BOUND_TOL
    assert s["torque_abs_max_nm"] <= TAU_MAX + 1e-12  # commands are clipped before they leave the controller
    assert s["solver_failures"] == 0


@pytest.mark.slow
def test_novice_gets_clearly_less_authority(novice, experienced):
    ln, le = novice[0].summary["lambda_mean"], experienced[0].summary["lambda_mean"]
    print(f"lambda mean: novice {ln:.3f}, experienced {le:.3f}")
    # "clearly below": measured 0.84 vs 0.99; a 0.05 margin is far above run-to-run noise (runs are deterministic)
    assert ln < le - 0.05


@pytest.mark.slow
def test_novice_alone_leaves_the_tube(novice_alone, novice):
    s = novice_alone[0].summary
    print(f"novice alone: max dev {s['max_deviation_m']:.3f} m, outside {s['fraction_outside_tube']:.3f}")
    assert not s["blend"]
    assert s["lambda_mean"] == pytest.approx(1 - 1e-4)
    assert s["max_deviation_m"] > R
    assert s["fraction_outside_tube"] > 0.02
    # and the assistance is what keeps it in: the same pilot with blending stays inside
    assert novice[0].summary["max_deviation_m"] < s["max_deviation_m"]


@pytest.mark.slow
def test_mi_commands_follow_the_pilot_where_the_tube_is_far(experienced, novice):
    # Figure used: over the steps with d_max <= r/2, the RMS difference between
    # the MI controller's predicted stage-1 attitude and the pilot's (phi_h,
    # theta_h), relative to the RMS of the pilot's attitude input itself.
    for res, _ in (experienced, novice):
        f = res.summary["follow"]
        print(f"{res.summary['pilot']}: follow {f}")
        assert f["steps"] > 0.5 * res.summary["steps"]
        assert f["relative_attitude_diff"] < 0.25


@pytest.mark.slow
def test_outputs_are_complete_and_consistent(novice):
    res, out = novice
    s = json.loads((out / "summary.json").read_text())
    validate_summary(s)
    for key in ("pilot", "duration_s", "steps", "max_deviation_m", "fraction_outside_tube",
                "min_obstacle_clearance_m", "collided", "lambda_mean", "lambda_min", "rotor_speed_max_khz",
                "rotor_speed_min_khz", "torque_abs_max_nm", "rti_ms", "solver_failures", "overruns"):
        assert key in s
    assert set(s["rti_ms"]) == {"median", "p90", "p99", "max"}
    steps = list(read_steps(out / "log.mcap"))
    assert len(steps) == s["steps"]
    assert read_summary(out / "log.mcap") == s
    dev = np.array([m["deviation_m"] for m in steps])
    assert dev.max() == pytest.approx(s["max_deviation_m"], rel=1e-12)
    lam = np.array([m["blend"]["lambda"] for m in steps])
    assert lam[0] == 0.5  # lambda = 0.5 at start (Table II text)
    assert lam.mean() == pytest.approx(s["lambda_mean"], rel=1e-12)
    files = export_csv(out / "log.mcap", out / "csv")
    assert (out / "csv" / "steps.csv") in files
    assert len((out / "csv" / "steps.csv").read_text().splitlines()) == s["steps"] + 1


@pytest.mark.slow
def test_replayed_sticks_reproduce_the_emulated_run(experienced, tmp_path):
    """A second implementation of the pilot: the shipped stick file (recorded from
    the experienced emulator) replayed through the same closed loop."""
    res, out = experienced
    rep = run_scenario_inproc(load_scenario(builtin_scenario("helix-replay")), tmp_path,
                              RunOptions(deadline_s=math.inf))
    a = np.array([r.xi[:3] for r in res.records])
    b = np.array([r.xi[:3] for r in rep.records])
    diff = float(np.abs(a - b).max())
    print(f"replay vs emulator: max position difference {diff:.3e} m")
    # The CSV stores repr() floats (exact) but sticks <-> attitude/thrust
    # conversions round at 1 ulp; a stable closed loop keeps that at ~1e-14 m.
    assert diff < 1e-9


def test_first_steps_start_at_hover_and_lambda_initial(tmp_path):
    sc = load_scenario(builtin_scenario("helix-experienced"))
    res = ClosedLoop(sc, RunOptions(steps=6, deadline_s=math.inf)).run(tmp_path)
    hold = BlenderSettings().lambda_initial_hold_steps
    assert res.summary["steps"] == 6 and hold == 3
    assert [r.lam for r in res.records[:hold]] == [0.5] * hold  # λ = 0.5 "during the first iterations"
    assert [r.lam_held for r in res.records] == [True] * hold + [False] * (6 - hold)
    assert all(r.d_res_m == 0.0 for r in res.records[:hold]) and res.records[hold].d_res_m > 0
    assert min(r.lam for r in res.records[hold:]) > 0.99  # from rest on the reference: the pilot flies
    s = res.summary
    assert s["lambda_initial_hold"] == {"steps": hold, "lambda": 0.5} and s["lambda_min"] > 0.99
    assert [m["blend"]["lambda_held"] for m in read_steps(tmp_path / "log.mcap")] == [r.lam_held for r in res.records]
    np.testing.assert_allclose(res.records[0].xi[:3], sc.start_pos_m, atol=0)
    assert all(r.qp_status == "ok" for r in res.records)


def test_the_hold_is_a_setting_and_a_restart_holds_again():
    """MiStep holds λ for the scenario's lambda_initial_hold_steps after every reset, k0 > 0 included (the
    service's restart mid-flight: its guess is the current state at every stage, not a plan); no-blend runs
    fly their fixed λ and are never "held"."""
    base = load_scenario(builtin_scenario("helix-experienced"))
    sc = dataclasses.replace(base, blender=(("lambda_initial_hold_steps", 5), ("lambda_initial", 0.4)))
    loop = ClosedLoop(sc, RunOptions(steps=1, deadline_s=math.inf, write_log=False))
    st, dt = loop.stepper, loop.dt_s
    plant = QuadrotorPlant(loop.model, hover_state(loop.model.params, np.array(sc.start_pos_m)), dt, 0.001)

    def fly(k0: int, n: int, restart: bool) -> list:
        if restart:
            st.reset(plant.state, k0=k0, tau_nm=None if k0 == 0 else res_tau[-1])
        recs = []
        for k in range(k0, k0 + n):
            st.prepare(k * dt)
            xi = plant.state
            res, rec = st.feedback(k * dt, xi, loop.pilot.command(k * dt, xi).nu_ref())
            recs.append(rec)
            res_tau.append(res.tau_nm)
            plant.advance(res.tau_nm)
            st.advance()
        return recs

    res_tau: list = []
    loop.pilot.reset(0.0, plant.state)
    first = fly(0, 8, restart=True)
    assert [r.lam_held for r in first] == [True] * 5 + [False] * 3
    assert [r.lam for r in first[:5]] == [0.4] * 5 and all(r.lam > 0.99 for r in first[5:])
    again = fly(8, 7, restart=True)  # a restart at k0 = 8 holds again, for the same 5 steps
    assert [r.lam_held for r in again] == [True] * 5 + [False] * 2
    assert [r.lam for r in again[:5]] == [0.4] * 5
    st.mode = BlendMode(blend=False)
    alone = fly(15, 2, restart=True)
    assert [r.lam for r in alone] == [1.0 - 1e-4] * 2 and not any(r.lam_held for r in alone)


def test_run_options_are_validated():
    with pytest.raises(ValueError, match="RunOptions.no_blend_lambda"):
        RunOptions(no_blend_lambda=1.0)
    with pytest.raises(ValueError, match="RunOptions.steps"):
        RunOptions(steps=0)


@pytest.mark.slow
@pytest.mark.parametrize("compensate", [True, False])
def test_a_solver_slower_than_dt_flies_its_late_plans_and_stays_inside_the_tube(caplog, compensate):
    """Fault injection: every RTI feedback 20 ms slower (1.4 Δt), the default 15 ms deadline, so every
    step overruns, and in process its command takes effect a period after its state (sim.plant.TransportDelay).
    Uncompensated, the overrun rule flies each late plan from the stage its step ends in (stage 1) and keeps
    it as the next guess: the experienced pilot stays inside B (measured 0.118 m, λ mean 0.62).  With latency
    compensation (the in-process default, service/latency.py) the plan starts from the state predicted for
    the instant it takes effect and flies from stage 0: measured 0.034 m, λ mean 0.995, as without any delay
    (0.031 m, 0.999).  Either way no re-initialization, and the log says the steps overran."""
    import logging

    from minmpc.service.latency import LatencySettings

    sc = load_scenario(builtin_scenario("helix-experienced"))
    with caplog.at_level(logging.WARNING, logger="minmpc.ocp"):
        loop = ClosedLoop(sc, RunOptions(steps=300, write_log=False, inject_solver_delay_s=0.020,
                                         latency=LatencySettings(compensate=compensate)))
        run = loop.run(None)
    s = run.summary
    c = loop.controller.ocp.counters
    print(f"20 ms slower solver, compensated {compensate}: {s['overruns']} overruns of {s['steps']}, max deviation "
          f"{s['max_deviation_m']:.3f} m, lambda mean {s['lambda_mean']:.3f}, late stage max {c.late_stage_max}")
    assert s["overruns"] == s["steps"] == 300 and c.reinitializations == 0
    assert c.late_stage_max == (0 if compensate else 1)
    assert not s["collided"] and s["max_deviation_m"] <= sc.tube_radius_m and s["fraction_outside_tube"] == 0.0
    if compensate:  # (as close as the flight without a delay: 0.031 m; 2x is far below the uncompensated 0.118 m)
        assert s["max_deviation_m"] < 0.062 and s["lambda_mean"] > 0.95
    assert any("its plan flies from stage" in r.getMessage() for r in caplog.records)  # it says so
