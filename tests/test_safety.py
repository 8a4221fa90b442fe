"""The safety layer beyond the paper's blending (minmpc.safety, the tube rows in minmpc.ocp, the λ taper).

Closed loops run in process without a deadline (reproducible, machine-independent).
"""

from __future__ import annotations

import dataclasses
import json
import math
from importlib import resources

import numpy as np
import pytest

from minmpc.inproc import ClosedLoop, RunOptions
from minmpc.model import QuadrotorModel, RotorFactor
from minmpc.ocp import OcpSettings, SettingsLocked
from minmpc.proto.logschema import validate_step, validate_summary
from minmpc.safety import SAFETY_MODES, SafetyMode, SafetySettings, tube_halfspaces
from minmpc.service.controller import MiSettings, MixedInitiativeController
from minmpc.sim.scenario import ScenarioError, builtin_scenario, load_scenario
from minmpc.summary import step_message

R = 0.175  # m, Table II's r (typed again: the test does not trust the defaults)
N = 50


def random_plan(rng: np.random.Generator, scale_m: float) -> tuple[np.ndarray, np.ndarray]:
    ref = rng.normal(size=(N + 1, 3))
    pred = ref + rng.normal(scale=scale_m, size=(N + 1, 3))
    return pred, ref


# ------------------------------------------------------------------ settings


@pytest.mark.parametrize("field, value, match", [
    ("mode", "tubes", r"SafetySettings\.mode must be one of blend-only, tube, taper"),
    ("mode", 1, r"SafetySettings\.mode must be one of"),
    ("tube_radius_fraction", 0.0, r"SafetySettings\.tube_radius_fraction must lie in \(0, 1\]"),
    ("tube_radius_fraction", 1.2, r"SafetySettings\.tube_radius_fraction"),
    ("activation_fraction", -0.1, r"SafetySettings\.activation_fraction must lie in \[0, 1\)"),
    ("activation_fraction", math.nan, r"SafetySettings\.activation_fraction"),
    ("activation_fraction", 0.95, r"SafetySettings\.activation_fraction \(0\.95\) must be below tube_radius"),
    ("taper_start_fraction", 1.0, r"SafetySettings\.taper_start_fraction must lie in \[0, 1\)"),
    ("radial_fraction", 1.0, r"SafetySettings\.radial_fraction must lie in \(0, 1\)"),
    ("radial_fraction", True, r"SafetySettings\.radial_fraction"),
    ("slack_weight", -1.0, r"SafetySettings\.slack_weight must be a finite number >= 0, got -1\.0"),
    ("slack_weight", math.inf, r"SafetySettings\.slack_weight must be a finite number >= 0"),
    ("tube_qp_tol", 0.0, r"SafetySettings\.tube_qp_tol must lie in \(0, 1e-3\], got 0\.0"),
    ("tube_qp_tol", 0.01, r"SafetySettings\.tube_qp_tol must lie in \(0, 1e-3\]"),
    ("tube_qp_tol", math.nan, r"SafetySettings\.tube_qp_tol"),
    ("tube_rows_rho", 0.0, r"SafetySettings\.tube_rows_rho must be a finite number > 0, got 0\.0"),
    ("tube_rows_rho", math.inf, r"SafetySettings\.tube_rows_rho must be a finite number > 0, got inf"),
    ("row_stride", 0, r"SafetySettings\.row_stride must be an integer >= 1, got 0"),
    ("row_stride", 2.0, r"SafetySettings\.row_stride must be an integer >= 1, got 2\.0"),
])
def test_bad_settings_are_refused_naming_the_field(field, value, match):
    with pytest.raises(ValueError, match=match):
        SafetySettings(**{field: value})


def test_mode_names_are_the_schemas():
    """The schema is the source of truth for the mode names the logs carry."""
    for name in ("summary.schema.json", "step.schema.json"):
        schema = json.loads(resources.files("minmpc.proto.schemas").joinpath(name).read_text())
        assert tuple(schema["properties"]["safety"]["properties"]["mode"]["enum"]) == SAFETY_MODES
    assert SafetySettings(mode="tube").mode is SafetyMode.TUBE
    assert SafetySettings().mode is SafetyMode.BLEND_ONLY  # the paper, unless asked otherwise


def test_tube_mode_needs_the_compiled_interior_point():
    with pytest.raises(ValueError, match=r"OcpSettings\.safety: mode 'tube' needs qp_fast_path=True and "
                                         r"qp_solver='ipm'"):
        OcpSettings(safety=SafetySettings(mode="tube"), qp_solver="hpipm")
    with pytest.raises(ValueError, match=r"OcpSettings\.safety must be a SafetySettings"):
        OcpSettings(safety="tube")


def test_the_mode_cannot_change_after_build():
    c = MixedInitiativeController(QuadrotorModel(), MiSettings(ocp=OcpSettings(safety=SafetySettings(mode="tube"))))
    c.build()
    with pytest.raises(SettingsLocked, match="cannot change settings after build"):
        c.ocp.settings = dataclasses.replace(c.ocp.settings, safety=SafetySettings())
    assert c.ocp.tube_rows_enabled
    paper = MixedInitiativeController(c.model, MiSettings()).build()
    paper.initialize(np.zeros(16))
    paper.prepare()
    with pytest.raises(RuntimeError, match=r"built without tube rows"):
        paper.ocp.set_tube_rows(None)


def test_scenario_safety_section(tmp_path):
    src = builtin_scenario("helix-experienced").read_text()
    good = tmp_path / "good.toml"
    good.write_text(src + '\n[safety]\nmode = "tube"\nradial_fraction = 0.7\n')
    sc = load_scenario(good)
    assert sc.safety == SafetySettings(mode=SafetyMode.TUBE, radial_fraction=0.7)
    assert load_scenario(builtin_scenario("helix-experienced")).safety is None
    bad = tmp_path / "bad.toml"
    bad.write_text(src + '\n[safety]\nmode = "cage"\n')
    with pytest.raises(ScenarioError, match=r"bad\.toml: \[safety\]\.mode"):
        load_scenario(bad)
    bad.write_text(src + '\n[safety]\nmode = "tube"\ntube_radius_fraction = 2.0\n')
    with pytest.raises(ScenarioError, match=r"bad\.toml.*tube_radius_fraction must lie in \(0, 1\]"):
        load_scenario(bad)


# ------------------------------------------------------------------ the linearization


def test_row_direction_is_the_gradient_of_the_distance_by_finite_differences():
    """n_i is ∇‖p − pʳ‖ at p̂_i: central differences with h = 1e-6 m have error O(h²/‖d‖) ≈ 1e-11,
    rounding ε‖d‖/h ≈ 1e-10; 1e-8 leaves room for both."""
    rng = np.random.default_rng(1)
    pred, ref = random_plan(rng, 0.2)
    rows = tube_halfspaces(pred, ref, R, SafetySettings(activation_fraction=0.0, row_stride=1))
    h = 1e-6
    for i in rows.stages:
        g = np.array([(np.linalg.norm(pred[i] + h * e - ref[i]) - np.linalg.norm(pred[i] - h * e - ref[i])) / (2 * h)
                      for e in np.eye(3)])
        np.testing.assert_allclose(rows.normal[i], g, atol=1e-8)
    # exact at the linearization point: the row reads the true distance there
    d = rows.deviation_m(pred)[:, 0]
    np.testing.assert_allclose(d, np.linalg.norm(pred - ref, axis=1)[rows.stages], rtol=1e-14)
    # the frames are orthonormal and right-handed
    F = rows.frame[rows.stages]
    np.testing.assert_allclose(F @ np.transpose(F, (0, 2, 1)), np.broadcast_to(np.eye(3), F.shape), atol=1e-14)
    np.testing.assert_allclose(np.linalg.det(F), 1.0, atol=1e-14)


def test_rows_admit_only_points_inside_the_exact_ball_and_are_tight_at_the_corners():
    """The rows are an inner approximation of the ball of radius r_c: every point they admit is in it,
    and their corners lie on its sphere (so the approximation gives away no more than it must)."""
    rng = np.random.default_rng(2)
    pred, ref = random_plan(rng, 0.2)
    s = SafetySettings(activation_fraction=0.0, tube_radius_fraction=0.9, radial_fraction=0.8, row_stride=1)
    rows = tube_halfspaces(pred, ref, R, s)
    rc = 0.9 * R
    assert rows.radius_m == pytest.approx(rc, rel=1e-15)
    hw = rows.half_width_m
    np.testing.assert_allclose(hw, [0.8 * rc, rc * math.sqrt(0.18), rc * math.sqrt(0.18)], rtol=1e-15)
    i = int(rows.stages[7])
    corners = np.array(np.meshgrid(*[[-1, 1]] * 3)).reshape(3, -1).T * hw  # (8, 3) in the frame
    np.testing.assert_allclose(np.linalg.norm(corners @ rows.frame[i], axis=1), rc, rtol=1e-14)
    # 20,000 points of a box of half-width 1.2 r_c (corners 2.1 r_c out): admitted ones are inside the ball
    pts = rng.uniform(-1.2 * rc, 1.2 * rc, size=(20000, 3))
    pos = np.repeat(pred[None], len(pts), 0)
    pos[:, i] = ref[i] + pts
    comp = np.einsum("jk,pk->pj", rows.frame[i], pts)
    admitted = np.all(np.abs(comp) <= hw, axis=1)
    assert admitted.sum() > 1000  # the sample reaches the rows' region
    assert np.linalg.norm(pts[admitted], axis=1).max() <= rc * (1 + 1e-12)


def test_rows_are_posed_only_near_the_boundary_and_then_on_every_strideth_stage_and_the_last():
    rng = np.random.default_rng(3)
    ref = rng.normal(size=(N + 1, 3))
    far = SafetySettings(activation_fraction=0.6)
    pred = ref + 0.05 * R * rng.normal(size=(N + 1, 3)) / math.sqrt(3)
    pred[0] = ref[0] + [0.7 * R, 0, 0]  # stage 0 is the measured state: it never triggers
    assert tube_halfspaces(pred, ref, R, far).stages.size == 0
    pred[30] = ref[30] + [0.0, 0.61 * R, 0.0]
    rows = tube_halfspaces(pred, ref, R, far)
    np.testing.assert_array_equal(rows.stages, [10, 20, 30, 40, 50])  # the default stride, 10
    every = tube_halfspaces(pred, ref, R, SafetySettings(activation_fraction=0.6, row_stride=1))
    np.testing.assert_array_equal(every.stages, np.arange(1, N + 1))
    seven = tube_halfspaces(pred, ref, R, SafetySettings(activation_fraction=0.6, row_stride=7))
    np.testing.assert_array_equal(seven.stages, [7, 14, 21, 28, 35, 42, 49, 50])  # and the last, always
    np.testing.assert_array_equal(rows.frame[rows.stages], every.frame[rows.stages])  # the same rows there
    assert not rows.frame[[1, 9, 11, 49]].any()  # none between
    with pytest.raises(ValueError, match=r"tube_halfspaces: pred_pos_m and ref_pos_m must both be \(N\+1, 3\)"):
        tube_halfspaces(pred[:, :2], ref, R, far)
    pred[3, 1] = np.nan
    with pytest.raises(ValueError, match="tube_halfspaces: positions must be finite"):
        tube_halfspaces(pred, ref, R, far)


# ------------------------------------------------------------------ closed loops


def fly(name: str, rotor_factor: RotorFactor, mode: str, steps: int | None = None):
    sc = load_scenario(builtin_scenario(name))
    sc = dataclasses.replace(sc, rotor_factor=rotor_factor, safety=SafetySettings(mode=mode))
    loop = ClosedLoop(sc, RunOptions(deadline_s=math.inf, write_log=False, stop_on_collision=True, steps=steps))
    return loop, loop.run(None)


def test_the_tube_keeps_a_full_stick_pilot_inside_where_blending_alone_collides():
    """bounds-stick-steps with the paper-literal rotor factor (rotor time constant 0.57 s): full-stick
    steps and reversals.  Blending alone leaves the tube and hits the last column (README: 0.599 m);
    the tube rows keep every step within 1.1 r (the issue's target) without a collision."""
    _, paper = fly("bounds-stick-steps", RotorFactor.PAPER_LITERAL, "blend-only")
    assert paper.summary["collided"] and paper.summary["max_deviation_m"] > 2 * R
    loop, run = fly("bounds-stick-steps", RotorFactor.PAPER_LITERAL, "tube")
    s = run.summary
    print(f"tube: max deviation {s['max_deviation_m']:.4f} m, outside {s['fraction_outside_tube']:.4f}, "
          f"lambda mean {s['lambda_mean']:.3f}, safety {s['safety']}")
    assert s["steps"] == 1333 and not s["collided"]
    assert s["max_deviation_m"] <= 1.1 * R
    assert s["safety"]["mode"] == "tube" and s["safety"]["tube_active_steps"] > 100
    assert s["safety"]["tube_steps"] >= s["safety"]["tube_active_steps"]
    # a step whose interior point with rows stalls goes to HPIPM without them (measured: 1 of 1061 row steps)
    c = loop.controller.counters
    assert c.tube_dropped <= 0.01 * c.tube_steps
    validate_summary({**s, "outcome": "completed"})
    validate_step(step_message(10, run.records[-1]))


def test_tube_mode_without_a_row_posed_flies_the_paper_controller_bit_for_bit():
    """helix-experienced never comes near the boundary (max deviation 0.031 m): no row is posed, the λ
    taper never acts, and the tube mode's flight is the blend-only flight exactly."""
    _, paper = fly("helix-experienced", RotorFactor.JM, "blend-only", steps=400)
    _, tube = fly("helix-experienced", RotorFactor.JM, "tube", steps=400)
    assert tube.summary["safety"] == {"mode": "tube", "tube_steps": 0, "tube_active_steps": 0, "max_slack_m": 0.0}
    for a, b in zip(paper.records, tube.records):
        np.testing.assert_array_equal(a.xi, b.xi)
        assert a.lam == b.lam


def test_the_service_recorder_carries_the_safety_fields():
    """A SITL service's steps reach its recorder (and so its summary) through StepWire: the mode and the
    rows' activity survive the round trip exactly, and a bad mode code is refused."""
    from minmpc.service.recorder import SPLIT_PARTS, StepExtras, StepWire
    from minmpc.summary import StepRecord

    wire = StepWire(N)
    rec = StepRecord(t_s=1.5, xi=np.arange(16.0), ref_pos_m=np.ones(3), pilot_nu=np.zeros(6), tau_nm=np.zeros(4),
                     mi_stage1=np.zeros(6), lam=0.3, d_res_m=0.1, d_max_m=0.1, d_sat_m=0.05, prep_s=1e-3,
                     feedback_s=2e-3, qp_status="ok", qp_iter=9, failures=0, overruns=0, clearance_m=math.nan,
                     collided=False, safety_mode="tube", tube_rows=50, tube_active=7, tube_slack_m=0.0125)
    ex = StepExtras(sticks=(0.0, 0.0, 0.5), input_age_s=0.01, stale=False, tube_radius_m=R, overhead_s=1e-4,
                    overhead_cpu_s=1e-4, split_s=(0.0,) * len(SPLIT_PARTS), pred_pos_m=np.zeros((N + 1, 3)),
                    href_pos_m=None)
    payload = wire.pack(3, rec, ex)
    _, back, _ = wire.unpack(payload)
    assert (back.safety_mode, back.tube_rows, back.tube_active, back.tube_slack_m) == ("tube", 50, 7, 0.0125)
    v = np.frombuffer(payload, dtype=np.float64).copy()
    v[wire.layout["safety_mode"].start] = 9
    with pytest.raises(ValueError, match="step frame with safety mode code 9"):
        wire.unpack(v.tobytes())


def test_the_safety_mode_option_overrides_the_scenario_and_reaches_only_the_service(tmp_path):
    """``--safety-mode`` (scenario run, service, bench): the scenario's [safety] mode replaced, its other
    settings kept; in SITL only the service gets it (the simulator and the pilot build no such controller)."""
    from minmpc.sim.scenario import open_scenario
    from minmpc.sitl import SitlOptions, _child_args

    sc = open_scenario("helix-novice", safety_mode="tube")
    assert sc.safety is not None and sc.safety.mode is SafetyMode.TUBE
    assert open_scenario("helix-novice").safety is None  # (none given: the default, blend-only)
    toml = tmp_path / "s.toml"
    text = builtin_scenario("helix-novice").read_text() + "\n[safety]\nmode = \"taper\"\nslack_weight = 2e3\n"
    toml.write_text(text)
    s2 = open_scenario(str(toml), safety_mode="tube").safety
    assert s2.mode is SafetyMode.TUBE and s2.slack_weight == 2e3
    sim, svc, pilot = _child_args(toml, tmp_path, SitlOptions(safety_mode="tube", zenoh=False))
    assert svc[svc.index("--safety-mode") + 1] == "tube"
    assert "--safety-mode" not in sim and "--safety-mode" not in pilot
    with pytest.raises(ValueError, match="SitlOptions.safety_mode must be one of blend-only, tube, taper"):
        SitlOptions(safety_mode="hard")
