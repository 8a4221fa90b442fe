"""Scenario files: the shipped helix scenarios load and are safe; bad files fail naming the field."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from minmpc.sim.reference import HelixReference
from minmpc.sim.scenario import (
    DEFAULT_TUBE_RADIUS_M,
    PilotSpec,
    Scenario,
    ScenarioError,
    builtin_scenario,
    list_builtin_scenarios,
    load_scenario,
)
from minmpc.sim.world import Box, Cylinder

# ----------------------------------------------------------------------------- shipped scenarios


def test_builtin_list():
    assert {"helix-novice", "helix-experienced"} <= set(list_builtin_scenarios())
    assert builtin_scenario("helix-novice") == builtin_scenario("helix-novice.toml")
    with pytest.raises(ScenarioError, match="unknown built-in scenario 'nope'"):
        builtin_scenario("nope")


@pytest.mark.parametrize("name", ["helix-novice", "helix-experienced"])
def test_shipped_scenario_loads(name):
    sc = load_scenario(builtin_scenario(name))
    assert isinstance(sc, Scenario)
    assert sc.name == name
    assert sc.path.is_absolute() and sc.path.name == f"{name}.toml"
    assert sc.duration_s == 20.0 and sc.seed == 0
    assert sc.pilot == PilotSpec(profile=name.split("-")[1], replay_file=None, max_tilt_deg=25.0)
    assert sc.reference == HelixReference(center_m=(0.0, 0.0, 1.0), radius_m=1.0, climb_rate_mps=0.05,
                                          angular_rate_radps=0.35, phase0_rad=0.0, ramp_s=2.0)
    assert sc.start_pos_m == pytest.approx((1.0, 0.0, 1.0))
    assert sc.world.vehicle_radius_m == 0.3
    assert sc.world.arena.min_m == (-3.0, -3.0, 0.0) and sc.world.arena.max_m == (3.0, 3.0, 3.5)
    assert sc.world.obstacles[0] == Cylinder((0.0, 0.0), 0.35, 0.0, 3.0)  # the central pillar
    assert len(sc.world.obstacles) == 5
    assert sc.blender == () and sc.blender_overrides() == {}
    assert sc.tube_radius_m == DEFAULT_TUBE_RADIUS_M == 0.175
    assert sc.controller_deadline_s is None
    # 20 s at 15 ms is 1333 steps
    assert int(sc.duration_s / 0.015) == 1333


def test_shipped_scenarios_share_the_world():
    a = load_scenario(builtin_scenario("helix-novice"))
    b = load_scenario(builtin_scenario("helix-experienced"))
    assert a.world == b.world
    assert a.reference == b.reference
    assert a.duration_s == b.duration_s and a.blender == b.blender
    assert a.pilot.profile != b.pilot.profile


def helix_clearance_from_geometry() -> float:
    """The helix-novice reference's clearance (vehicle radius 0.3 m subtracted), m, from the scenario file's
    numbers by hand: the helix is the curve (R cos α, R sin α, z0 + (c / ω) α) about the z axis, R = 1,
    z0 = 1, c / ω = 0.05 / 0.35 m/rad, α from 0 to 0.35 · s(20 s) = 6.65 rad (the speed ramp changes
    when, not where).  Against each obstacle:

    * pillar, radius 0.35 on the axis: R - 0.35 - 0.3 = 0.35;
    * cylinder radius 0.3 at (0, 1.9): 1.9 - R - 0.3 - 0.3 = 0.30;
    * box x in [-2.2, -1.6], |y| <= 0.4: 1.6 - R - 0.3 = 0.30 (at α = π);
    * cylinder radius 0.35 at (1.69, -0.975): |(1.69, -0.975)| - R - 0.35 - 0.3 = 0.3011;
    * the overhead box, |x| <= 0.25, y in [-1.6, -0.4], z in [2.3, 2.6]: the helix passes under it once,
      where sin α <= -0.4 (α in [π + asin 0.4, 2π - asin 0.4]); its distance there is to the box's lower
      edges, hypot(max(|cos α| - 0.25, 0), 2.3 - z(α)), least on the way out (x = 0.25 edge, α ≈ 5.06
      rad, z ≈ 1.72 m): 0.2842, the smallest of all — the reference clears the arena by more (>= 0.7 m
      below z = 3.5 and the walls at |x|, |y| = 3)."""
    big_r, z0, dz_dalpha, rv = 1.0, 1.0, 0.05 / 0.35, 0.3
    others = [big_r - 0.35 - rv, 1.9 - big_r - 0.3 - rv, 1.6 - big_r - rv, math.hypot(1.69, -0.975) - big_r - 0.35 - rv]
    alpha = np.linspace(math.pi + math.asin(0.4), 2 * math.pi - math.asin(0.4), 1_000_001)
    under = np.hypot(np.maximum(np.abs(np.cos(alpha)) - 0.25, 0.0), 2.3 - (z0 + dz_dalpha * alpha)) - rv
    assert 0.35 * 19.0 > alpha[-1]  # the flight gets past the box (s(20 s) = 19 s)
    return float(min(*others, under.min()))


def test_clearance_by_hand_is_the_overhead_box():
    assert helix_clearance_from_geometry() == pytest.approx(0.28421, abs=1e-5)


def test_shipped_reference_is_safe_but_tight():
    """Clearance of the reference (vehicle radius subtracted) is 0.284 m (derived by hand above; the sampled
    minimum can only lie above the curve's, by at most (0.35 m/s · dt / 2)² / (2 · 0.58 m) = 3e-6 m at
    dt = 10 ms, hence 1e-5): >= r = 0.175 m, and every outer obstacle is within 0.7 m of the path, so
    straying ~0.3 m out of the tube hits something."""
    sc = load_scenario(builtin_scenario("helix-novice"))
    assert sc.reference_clearance_m() == pytest.approx(helix_clearance_from_geometry(), abs=1e-5)
    assert sc.reference_clearance_m(dt_s=0.001) == pytest.approx(helix_clearance_from_geometry(), abs=1e-5)
    t = np.arange(0, 2001) * 0.01
    p = sc.reference.position_m(t)
    surface = np.min(np.stack([ob.signed_distance_m(p) for ob in sc.world.obstacles]), axis=1)
    assert np.min(surface) >= 0.3 + 0.175
    for ob in sc.world.obstacles[1:]:
        assert 0.475 <= np.min(ob.signed_distance_m(p)) <= 0.7
    # the helix climbs from z = 1 to 1.95 and turns through ~381 deg
    assert p[-1, 2] == pytest.approx(1.95)
    assert math.degrees(0.35 * sc.reference.progress_s(20.0)) == pytest.approx(381.0, abs=0.1)


# ----------------------------------------------------------------------------- bad files

BASE = """\
name = "test"
duration_s = 10.0
seed = 3

[reference]
type = "helix"
center_m = [0.0, 0.0, 1.0]
radius_m = 1.0
climb_rate_mps = 0.0
angular_rate_radps = 0.5
phase0_rad = 0.0
ramp_s = 1.0

[pilot]
profile = "novice"

[vehicle]
radius_m = 0.3

[arena]
min_m = [-3.0, -3.0, 0.0]
max_m = [3.0, 3.0, 3.0]

[[obstacles]]
type = "cylinder"
center_xy_m = [0.0, 0.0]
radius_m = 0.3
z_min_m = 0.0
z_max_m = 3.0

[[obstacles]]
type = "box"
min_m = [2.0, -0.5, 0.0]
max_m = [2.5, 0.5, 3.0]
"""


def _write(tmp_path: Path, text: str, name: str = "case.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def _edit(old: str, new: str, text: str = BASE) -> str:
    assert text.count(old) == 1, old
    return text.replace(old, new)


def test_base_is_valid(tmp_path):
    sc = load_scenario(_write(tmp_path, BASE))
    assert sc.seed == 3
    assert sc.world.obstacles == (Cylinder((0.0, 0.0), 0.3, 0.0, 3.0), Box((2.0, -0.5, 0.0), (2.5, 0.5, 3.0)))
    assert sc.pilot.max_tilt_deg == 25.0


def test_optional_sections(tmp_path):
    text = BASE + """
[blender]
radius_m = 0.2
virtual_horizon = 12
mu1 = 0.95
lambda_initial_hold_steps = 7

[controller]
deadline_s = 0.015
"""
    text = _edit('[vehicle]\nradius_m = 0.3\n', '[vehicle]\nradius_m = 0.25\nstart_pos_m = [1.0, 0.1, 1.0]\n', text)
    sc = load_scenario(_write(tmp_path, text))
    assert sc.blender == (("lambda_initial_hold_steps", 7), ("mu1", 0.95), ("radius_m", 0.2), ("virtual_horizon", 12))
    assert sc.blender_overrides() == {"lambda_initial_hold_steps": 7, "mu1": 0.95, "radius_m": 0.2,
                                      "virtual_horizon": 12}
    assert sc.tube_radius_m == 0.2
    assert sc.controller_deadline_s == 0.015
    assert sc.world.vehicle_radius_m == 0.25
    assert sc.start_pos_m == (1.0, 0.1, 1.0)


def test_no_obstacles_and_no_vehicle_section(tmp_path):
    text = BASE.split("[[obstacles]]")[0].replace("[vehicle]\nradius_m = 0.3\n", "")
    sc = load_scenario(_write(tmp_path, text))
    assert sc.world.obstacles == ()
    assert sc.world.vehicle_radius_m == 0.3
    assert sc.seed == 3


def test_seed_defaults_to_zero(tmp_path):
    assert load_scenario(_write(tmp_path, _edit("seed = 3\n", ""))).seed == 0


@pytest.mark.parametrize(
    ("old", "new", "match"),
    [
        # value checks
        ("radius_m = 1.0", "radius_m = -1", r"^case\.toml: \[reference\]\.radius_m must be > 0, got -1$"),
        ("duration_s = 10.0", "duration_s = 0", r"^case\.toml: duration_s must be > 0, got 0$"),
        ("angular_rate_radps = 0.5", "angular_rate_radps = 0.0", r"\[reference\]\.angular_rate_radps must be non-zero"),
        ("ramp_s = 1.0", "ramp_s = -1.0", r"\[reference\]\.ramp_s must be >= 0"),
        ("seed = 3", "seed = -3", r"^case\.toml: seed must be >= 0"),
        ('profile = "novice"', 'profile = "expert"', r"\[pilot\]\.profile must be one of 'novice', 'experienced'"),
        ('profile = "novice"', 'profile = "novice"\nmax_tilt_deg = 70',
         r"\[pilot\]\.max_tilt_deg must be in \(0, 60\)"),
        ("radius_m = 0.3\n\n[arena]", "radius_m = -0.3\n\n[arena]", r"\[vehicle\]\.radius_m must be >= 0"),
        ("max_m = [3.0, 3.0, 3.0]", "max_m = [3.0, -3.0, 3.0]", r"\[arena\]: Arena\.min_m must be < Arena\.max_m"),
        ("z_max_m = 3.0", "z_max_m = -1.0", r"\[obstacles\]\[0\]: Cylinder\.z_min_m must be < z_max_m"),
        ("duration_s = 10.0", "duration_s = inf", r"duration_s must be finite"),
        # wrong types
        ("radius_m = 1.0", 'radius_m = "1.0"', r"\[reference\]\.radius_m must be a number, got string '1\.0'"),
        ("duration_s = 10.0", "duration_s = true", r"duration_s must be a number, got boolean"),
        ("seed = 3", "seed = 3.5", r"seed must be an integer, got float 3\.5"),
        ("center_m = [0.0, 0.0, 1.0]", "center_m = [0.0, 1.0]", r"\[reference\]\.center_m must be an array of 3"),
        ('name = "test"', "name = 5", r"^case\.toml: name must be a string, got integer 5"),
        # unknown keys / types
        ("ramp_s = 1.0", "ramp_s = 1.0\nramps_s = 2.0", r"\[reference\]\.ramps_s is not a known key"),
        ("seed = 3", "seed = 3\ndurration_s = 4.0", r"^case\.toml: durration_s is not a known key"),
        ('type = "box"', 'type = "box"\ncolor = "red"', r"\[obstacles\]\[1\]\.color is not a known key"),
        ('type = "box"', 'type = "sphere"', r"\[obstacles\]\[1\]\.type must be one of 'cylinder', 'box'"),
        ('type = "helix"', 'type = "circle"', r"\[reference\]\.type must be one of 'helix'"),
        ("[vehicle]\nradius_m = 0.3", "[vehicle]\nradius_m = 0.3\nstart = \"reference\"",
         r"\[vehicle\]\.start is not a known key"),
        # missing keys / sections
        ("radius_m = 1.0\n", "", r"\[reference\]\.radius_m is required"),
        ('type = "cylinder"\n', "", r"\[obstacles\]\[0\]\.type is required"),
        ("[arena]\nmin_m = [-3.0, -3.0, 0.0]\nmax_m = [3.0, 3.0, 3.0]\n", "",
         r"^case\.toml: \[arena\] section is missing$"),
        # replay
        ('profile = "novice"', 'profile = "replay"', r'\[pilot\]\.replay_file is required when profile = "replay"'),
        ('profile = "novice"', 'profile = "replay"\nreplay_file = "nope.csv"',
         r"\[pilot\]\.replay_file not found: .*nope\.csv"),
        ('profile = "novice"', 'profile = "novice"\nreplay_file = "x.csv"',
         r"\[pilot\]\.replay_file is only allowed with profile"),
        # safety of the reference tube
        ("radius_m = 0.3\nz_min_m", "radius_m = 0.6\nz_min_m",
         r"^case\.toml: \[obstacles\]\[0\] \(cylinder\) is too close to the reference at t=0\.00 s"),
        ("min_m = [2.0, -0.5, 0.0]", "min_m = [1.4, -0.5, 0.0]",
         r"\[obstacles\]\[1\] \(box\) is too close to the reference at t=0\.00 s: clearance 0\.100 m < tube radius"),
        ("max_m = [3.0, 3.0, 3.0]", "max_m = [3.0, 3.0, 1.4]", r"^case\.toml: \[arena\] the reference comes too close"),
        ("[vehicle]\nradius_m = 0.3", "[vehicle]\nradius_m = 0.3\nstart_pos_m = [0.0, 0.0, 1.0]",
         r"\[vehicle\]\.start_pos_m .* collides \(obstacle index 0"),
    ],
)
def test_bad_file(tmp_path, old, new, match):
    with pytest.raises(ScenarioError, match=match):
        load_scenario(_write(tmp_path, _edit(old, new)))


def test_missing_reference_section(tmp_path):
    text = BASE.split("[reference]")[0] + "[pilot]" + BASE.split("[pilot]")[1]
    with pytest.raises(ScenarioError, match=r"^case\.toml: \[reference\] section is missing$"):
        load_scenario(_write(tmp_path, text))


def test_section_of_wrong_type(tmp_path):
    text = _edit('[pilot]\nprofile = "novice"\n', "")
    text = _edit("seed = 3\n", "seed = 3\npilot = 3\n", text)
    with pytest.raises(ScenarioError, match=r"^case\.toml: \[pilot\] must be a table, got integer 3$"):
        load_scenario(_write(tmp_path, text))
    text = _edit("[[obstacles]]", "[obstacles]", BASE.split("[[obstacles]]\ntype = \"box\"")[0])
    with pytest.raises(ScenarioError, match=r"\[\[obstacles\]\] must be an array of tables"):
        load_scenario(_write(tmp_path, text))


def test_obstacle_hit_later_in_time(tmp_path):
    """A box that only the later part of the path passes is reported with its index and time."""
    text = BASE + """
[[obstacles]]
type = "box"
min_m = [-0.2, 1.1, 0.0]
max_m = [0.2, 1.3, 3.0]
"""
    # path is (cos α, sin α, 1), α = 0.5 s(t); α = π/2 at s = π, t = π + 0.5 = 3.64 s;
    # the box's face is 0.1 m from the path there; the first sample within 0.475 m is earlier.
    with pytest.raises(ScenarioError, match=r"\[obstacles\]\[2\] \(box\) is too close to the reference at t=2\.\d\d s"):
        load_scenario(_write(tmp_path, text))


def test_blender_override_tightens_tube(tmp_path):
    """Cylinder 0 is 0.7 m from the path: clearance 0.4 m passes r = 0.175 but fails r = 0.75."""
    text = BASE + "\n[blender]\nradius_m = 0.75\n"
    with pytest.raises(ScenarioError,
                       match=r"\[obstacles\]\[0\] \(cylinder\) .*: clearance 0\.400 m < tube radius r=0\.750 m"):
        load_scenario(_write(tmp_path, text))
    with pytest.raises(ScenarioError, match=r"\[blender\]\.mu1 must be in \(0, 1\)"):
        load_scenario(_write(tmp_path, BASE + "\n[blender]\nmu1 = 1.0\n"))
    with pytest.raises(ScenarioError, match=r"\[blender\]\.virtual_horizon must be an integer"):
        load_scenario(_write(tmp_path, BASE + "\n[blender]\nvirtual_horizon = 2.5\n"))
    with pytest.raises(ScenarioError, match=r"\[blender\]\.lambda_initial_hold_steps must be >= 1, got 0"):
        load_scenario(_write(tmp_path, BASE + "\n[blender]\nlambda_initial_hold_steps = 0\n"))
    with pytest.raises(ScenarioError, match=r"\[blender\]\.lambda_initial_hold_steps must be an integer"):
        load_scenario(_write(tmp_path, BASE + "\n[blender]\nlambda_initial_hold_steps = 2.0\n"))
    with pytest.raises(ScenarioError, match=r"\[blender\]\.radius is not a known key"):
        load_scenario(_write(tmp_path, BASE + "\n[blender]\nradius = 0.2\n"))
    with pytest.raises(ScenarioError, match=r"\[controller\]\.deadline_s must be > 0"):
        load_scenario(_write(tmp_path, BASE + "\n[controller]\ndeadline_s = 0\n"))
    with pytest.raises(ScenarioError, match=r"\[controller\]\.period_s is not a known key"):
        load_scenario(_write(tmp_path, BASE + "\n[controller]\nperiod_s = 0.01\n"))


def test_replay_file_resolved_relative_to_toml(tmp_path):
    sub = tmp_path / "runs"
    sub.mkdir()
    (sub / "pilot.csv").write_text("t_s,roll,pitch,thrust\n")
    text = _edit('profile = "novice"', 'profile = "replay"\nreplay_file = "runs/pilot.csv"')
    sc = load_scenario(_write(tmp_path, text))
    assert sc.pilot.profile == "replay"
    assert sc.pilot.replay_file == (sub / "pilot.csv").resolve()
    assert sc.pilot.replay_file.is_absolute()


def test_missing_file_and_bad_toml(tmp_path):
    missing = tmp_path / "absent.toml"
    with pytest.raises(ScenarioError, match=r"absent\.toml: scenario file not found"):
        load_scenario(missing)
    with pytest.raises(ScenarioError, match=r"^broken\.toml: invalid TOML"):
        load_scenario(_write(tmp_path, "name = \n", "broken.toml"))
    assert issubclass(ScenarioError, ValueError)


def test_a_folder_named_like_a_builtin_does_not_shadow_it(tmp_path, monkeypatch):
    from minmpc.sim.scenario import builtin_scenario, resolve_scenario

    # e.g. a run directory from `minmpc scenario run helix-novice --out helix-novice`
    (tmp_path / "helix-novice").mkdir()
    monkeypatch.chdir(tmp_path)
    assert resolve_scenario("helix-novice") == builtin_scenario("helix-novice")


# ----------------------------------------------------------------------------- [model]: the rotor factor


def test_model_section_selects_the_rotor_factor(tmp_path):
    from minmpc.model import RotorFactor

    assert load_scenario(_write(tmp_path, BASE)).rotor_factor is RotorFactor.JM  # default: 1/(1000 J_m)
    sc = load_scenario(_write(tmp_path, BASE + '\n[model]\nrotor_factor = "paper-literal"\n'))
    assert sc.rotor_factor is RotorFactor.PAPER_LITERAL
    assert sc.quadrotor_params().rotor_gain == pytest.approx(1 / 1.04, rel=1e-15)  # 1/m as printed
    assert sc.model().params == sc.quadrotor_params()
    with pytest.raises(ScenarioError, match=r"case.toml: \[model\].rotor_factor must be one of 'jm', "
                                            r"'paper-literal', got '1/m'"):
        load_scenario(_write(tmp_path, BASE + '\n[model]\nrotor_factor = "1/m"\n'))
    with pytest.raises(ScenarioError, match=r"\[model\].mass_kg is not a known key"):
        load_scenario(_write(tmp_path, BASE + '\n[model]\nmass_kg = 2.0\n'))


def test_every_role_of_a_run_gets_the_scenario_model(tmp_path):
    from minmpc.model import QuadrotorModel, QuadrotorParams, RotorFactor
    from minmpc.sim.scenario import open_scenario

    sc = load_scenario(_write(tmp_path, BASE))
    lit = open_scenario(str(sc.path), "paper-literal")
    assert lit.rotor_factor is RotorFactor.PAPER_LITERAL and sc.rotor_factor is RotorFactor.JM
    assert open_scenario(str(sc.path)).rotor_factor is RotorFactor.JM  # no option: the file's
    msg = "model rotor factor 'jm' differs from the rotor factor 'paper-literal' of scenario 'test'"
    with pytest.raises(ValueError, match=msg):
        lit.model(QuadrotorModel(QuadrotorParams()))
    with pytest.raises(ValueError, match="rotor factor must be one of"):
        open_scenario(str(sc.path), "slow")


def test_simulator_and_controller_build_the_scenario_model():
    """The simulator process and the in-process loop fly the model of the scenario they were given."""
    from minmpc.inproc import ClosedLoop, RunOptions
    from minmpc.model import RotorFactor
    from minmpc.sim.scenario import open_scenario
    from minmpc.sim.simproc import Simulator

    lit = open_scenario("helix-novice", "paper-literal")
    assert Simulator(lit).model.params.rotor_factor is RotorFactor.PAPER_LITERAL
    loop = ClosedLoop(lit, RunOptions(steps=1, write_log=False))
    assert loop.model.params.rotor_factor is RotorFactor.PAPER_LITERAL
    assert loop.controller.model is loop.model and loop.pilot.model is loop.model


def test_the_tube_radius_has_one_range_everywhere(tmp_path):
    """r's default and range are minmpc.layout's in the scenario, the blender and the service's MI_R: a scenario
    with r = 2.5 m was accepted in process and refused by the service."""
    from minmpc.layout import TUBE_RADIUS_DEFAULT_M, TUBE_RADIUS_MAX_M
    from minmpc.service.blender import BlenderSettings
    from minmpc.service.params import ParamTable

    assert BlenderSettings().radius_m == TUBE_RADIUS_DEFAULT_M == load_scenario(_write(tmp_path, BASE)).tube_radius_m
    spec = ParamTable(50).spec("MI_R")
    assert (spec.default, spec.max) == (TUBE_RADIUS_DEFAULT_M, TUBE_RADIUS_MAX_M)
    too_big = BASE + f"\n[blender]\nradius_m = {TUBE_RADIUS_MAX_M + 0.5}\n"
    with pytest.raises(ScenarioError, match=r"\[blender\]\.radius_m must be in \(0, 2\], got 2\.5"):
        load_scenario(_write(tmp_path, too_big, "big.toml"))
    with pytest.raises(ValueError, match=r"BlenderSettings\.radius_m must be a finite number in \(0, 2\] m"):
        BlenderSettings(radius_m=2.5)
    assert not ParamTable(50).set("MI_R", 2.5).accepted
