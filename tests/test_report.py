"""``minmpc report``: figures and report from real (short) in-process runs.

The runs are real closed loops (150 controller steps = 2.25 s of helix-novice and
helix-experienced, plus a 100-step novice "second flight" for the pilot trend),
written to temporary directories; every check compares what is drawn with what
the log holds.
"""

from __future__ import annotations

import base64
import dataclasses
import json
import logging
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
from matplotlib.patches import Circle, Rectangle

from minmpc.inproc import RunOptions, run_scenario_inproc
from minmpc.model import QuadrotorParams
from minmpc.figures import FALLBACK_METRICS
from minmpc.report import (
    FIGURE_FILES,
    ReportError,
    RunData,
    fig_distance_lambda,
    fig_inputs,
    fig_rotor_speeds,
    fig_trajectories,
    fig_trend,
    load_run,
    main,
    report_after_run,
    summary_table,
    trend_metrics,
    write_report,
)
from minmpc.service.runlog import (RunLogWriter, example_step, example_summary, read_metadata, read_steps,
                                  read_summary)
from minmpc.sim.scenario import builtin_scenario, load_scenario
from minmpc.sim.world import Cylinder

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _run(tmp_path_factory, name: str, steps: int) -> Path:
    out = tmp_path_factory.mktemp(f"{name}-{steps}")
    run_scenario_inproc(load_scenario(builtin_scenario(name)), out, RunOptions(steps=steps, deadline_s=math.inf))
    return out


@pytest.fixture(scope="module")
def novice_dir(tmp_path_factory) -> Path:
    return _run(tmp_path_factory, "helix-novice", 150)


@pytest.fixture(scope="module")
def experienced_dir(tmp_path_factory) -> Path:
    return _run(tmp_path_factory, "helix-experienced", 150)


@pytest.fixture(scope="module")
def novice2_dir(tmp_path_factory) -> Path:
    return _run(tmp_path_factory, "helix-novice", 100)


def _steps(run_dir: Path) -> list[dict]:
    return list(read_steps(run_dir / "log.mcap"))


def _summary(run_dir: Path) -> dict:
    s = read_summary(run_dir / "log.mcap")
    assert s is not None
    return s


def _by_gid(artists, prefix: str) -> list:
    return [a for a in artists if (a.get_gid() or "").startswith(prefix)]


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


# ----------------------------------------------------------------------------- load_run


def test_load_run_holds_the_logged_steps(novice_dir):
    run = load_run(novice_dir)
    steps = _steps(novice_dir)
    assert isinstance(run, RunData)
    assert run.n_steps == len(steps) == 150
    np.testing.assert_array_equal(run.t_s, [s["t_s"] for s in steps])
    np.testing.assert_array_equal(run.pos_m, [s["pos_m"] for s in steps])
    np.testing.assert_array_equal(run.ref_pos_m, [s["ref_pos_m"] for s in steps])
    np.testing.assert_array_equal(run.lam, [s["blend"]["lambda"] for s in steps])
    np.testing.assert_array_equal(run.mi_omega_khz, [s["mi"]["omega_khz"] for s in steps])
    np.testing.assert_array_equal(run.rti_ms, [s["solver"]["total_ms"] for s in steps])
    assert run.pos_m.shape == (150, 3) and run.omega_khz.shape == (150, 4)
    assert not run.pos_m.flags.writeable  # frozen data: plots cannot alter it
    assert run.label == "novice" and run.pilot == "novice"
    assert run.scenario is not None and run.scenario.name == "helix-novice"
    assert run.tube_radius_m == pytest.approx(0.175)
    assert run.summary["max_deviation_m"] == _summary(novice_dir)["max_deviation_m"]


def test_summary_json_extras_are_merged(novice_dir, tmp_path):
    d = _copy(novice_dir, tmp_path / "run")
    s = json.loads((d / "summary.json").read_text())
    s["skill"] = {"takeover_count": 7}
    s["realtime_factor"] = 123.0
    (d / "summary.json").write_text(json.dumps(s))
    run = load_run(d)
    assert run.summary["skill"] == {"takeover_count": 7}
    assert run.summary["realtime_factor"] == 123.0


def test_unresolvable_scenario_draws_logged_reference_without_obstacles(novice_dir, caplog):
    with caplog.at_level(logging.WARNING, logger="minmpc.report"):
        run = load_run(novice_dir, scenario="no-such-scenario-anywhere")
    assert run.scenario is None
    assert "no-such-scenario-anywhere" in caplog.text and "without obstacles" in caplog.text
    ax = fig_trajectories([run]).axes[0]
    assert _by_gid(ax.collections, "obstacle") == []
    (ref,) = _by_gid(ax.lines, "reference")
    np.testing.assert_array_equal(np.column_stack(ref.get_data_3d()), run.ref_pos_m)


def test_scenario_that_does_not_match_the_log_is_rejected(novice_dir, caplog):
    with caplog.at_level(logging.WARNING, logger="minmpc.report"):
        run = load_run(novice_dir, scenario="soak-circle")
    assert run.scenario is None
    assert "does not match" in caplog.text


# A scenario given as a file (not a built-in name): its TOML ``name`` is neither a
# built-in name nor a file anywhere, so only the recorded path (or a search beside
# the run) can find it again.
CUSTOM_NAME = "my-arena"


@pytest.fixture(scope="module")
def custom_run(tmp_path_factory) -> tuple[Path, Path]:
    """(scenario file, run directory) in unrelated folders: helix-novice renamed, 60 steps."""
    scen_dir = tmp_path_factory.mktemp("scenarios")
    text = builtin_scenario("helix-novice").read_text(encoding="utf-8")
    assert 'name = "helix-novice"' in text
    toml = scen_dir / "arena-file.toml"
    toml.write_text(text.replace('name = "helix-novice"', f'name = "{CUSTOM_NAME}"'), encoding="utf-8")
    out = tmp_path_factory.mktemp("runs") / "run"
    run_scenario_inproc(load_scenario(toml), out, RunOptions(steps=60, deadline_s=math.inf))
    return toml, out


def _with_metadata(src: Path, dst: Path, drop: tuple[str, ...] = (), **extra: str) -> Path:
    """A copy of run directory ``src`` at ``dst`` whose log's metadata also holds ``extra``, without ``drop``."""
    dst.mkdir(parents=True)
    shutil.copy(src / "summary.json", dst / "summary.json")
    log_path = src / "log.mcap"
    meta = {k: v for k, v in {**read_metadata(log_path), **extra}.items() if k not in drop}
    with RunLogWriter(dst / "log.mcap", metadata=meta, validate=False) as w:
        for step in read_steps(log_path):
            w.write_step(step)
        w.write_summary(read_summary(log_path))
    return dst


def test_a_run_records_its_scenario_file_and_the_report_finds_it(custom_run, tmp_path, monkeypatch, caplog):
    """The in-process writer records the scenario's path (and rotor factor) in the log's metadata."""
    toml, run_dir = custom_run
    meta = read_metadata(run_dir / "log.mcap")
    assert meta["scenario_path"] == str(toml) and meta["rotor_factor"] == "jm"
    (tmp_path / "elsewhere").mkdir()
    monkeypatch.chdir(tmp_path / "elsewhere")
    with caplog.at_level(logging.WARNING, logger="minmpc.report"):
        run = load_run(run_dir)
    assert caplog.text == ""
    assert run.scenario is not None and run.scenario.path == toml
    assert len(_obstacle_artists(fig_trajectories([run]))[1]) == 5


def _obstacle_artists(fig) -> tuple[list, list]:
    ax3, axp = fig.axes
    return _by_gid(ax3.collections, "obstacle:"), _by_gid(axp.patches, "obstacle-xy:")


def test_recorded_scenario_path_is_found_from_another_cwd(custom_run, tmp_path, monkeypatch, caplog):
    toml, run_dir = custom_run
    d = _with_metadata(run_dir, tmp_path / "recorded", scenario_path=str(toml))
    (tmp_path / "elsewhere").mkdir()
    monkeypatch.chdir(tmp_path / "elsewhere")
    with caplog.at_level(logging.WARNING, logger="minmpc.report"):
        run = load_run(d)
    assert caplog.text == ""
    assert run.scenario is not None and run.scenario.name == CUSTOM_NAME and run.scenario.path == toml
    in_3d, in_plan = _obstacle_artists(fig_trajectories([run]))
    assert len(in_3d) == len(in_plan) == len(run.scenario.world.obstacles) == 5
    # the figure's obstacles are the file's: the first cylinder's footprint
    (c0,) = [p for p in in_plan if p.get_gid() == "obstacle-xy:0:0"]
    assert c0.center == pytest.approx(run.scenario.world.obstacles[0].center_xy_m)


def test_scenario_file_beside_the_run_is_found_by_name(custom_run, tmp_path, monkeypatch):
    """Logs without a recorded path: the usual ``minmpc scenario run FILE --out DIR`` layout still works."""
    toml, run_dir = custom_run
    d = _with_metadata(run_dir, tmp_path / "runs" / "run", drop=("scenario_path",))
    shutil.copy(toml, tmp_path / "runs" / "renamed-on-disk.toml")  # found by its name field, not the file name
    (tmp_path / "elsewhere").mkdir()
    monkeypatch.chdir(tmp_path / "elsewhere")
    run = load_run(d)
    assert run.scenario is not None and run.scenario.path == tmp_path / "runs" / "renamed-on-disk.toml"
    assert len(_obstacle_artists(fig_trajectories([run]))[1]) == 5


def test_scenario_not_found_is_a_warning_and_shown_in_the_figure(custom_run, tmp_path, monkeypatch, caplog):
    _, run_dir = custom_run
    # neither a recorded path nor the file beside it
    d = _with_metadata(run_dir, tmp_path / "run", drop=("scenario_path",))
    (tmp_path / "elsewhere").mkdir()
    monkeypatch.chdir(tmp_path / "elsewhere")
    with caplog.at_level(logging.WARNING, logger="minmpc.report"):
        run = load_run(d)
    assert run.scenario is None
    (rec,) = [r for r in caplog.records if r.name == "minmpc.report"]
    assert rec.levelno == logging.WARNING
    msg = rec.getMessage()
    assert CUSTOM_NAME in msg and "without obstacles" in msg and "--scenario" in msg
    assert str(tmp_path / "elsewhere") in msg  # says where it looked
    fig = fig_trajectories([run])
    assert _obstacle_artists(fig) == ([], [])
    (note,) = _by_gid(fig.axes[1].texts, "unresolved")
    assert "not found" in note.get_text()


def test_recorded_path_that_does_not_match_falls_back_to_the_name(novice_dir, tmp_path, caplog):
    d = _with_metadata(novice_dir, tmp_path / "run", scenario_path=str(builtin_scenario("soak-circle")))
    with caplog.at_level(logging.WARNING, logger="minmpc.report"):
        run = load_run(d)
    assert run.scenario is not None and run.scenario.name == "helix-novice"  # the built-in name, verified
    assert caplog.text == ""


# ----------------------------------------------------------------------------- figures


def test_fig5_lines_are_the_logged_deviation_and_lambda(novice_dir, experienced_dir):
    runs = [load_run(novice_dir), load_run(experienced_dir)]
    fig = fig_distance_lambda(runs)
    ax_d, ax_l = fig.axes
    for i, d in enumerate((novice_dir, experienced_dir)):
        steps = _steps(d)
        (dev,) = _by_gid(ax_d.lines, f"deviation:{i}")
        np.testing.assert_array_equal(dev.get_xdata(), [s["t_s"] for s in steps])
        np.testing.assert_array_equal(dev.get_ydata(), [s["deviation_m"] for s in steps])
        (lam,) = _by_gid(ax_l.lines, f"lambda:{i}")
        np.testing.assert_array_equal(lam.get_ydata(), [s["blend"]["lambda"] for s in steps])
    assert max(runs[0].deviation_m) > 0.01  # the novice really strays: the comparison is not 0 == 0
    (r_line,) = _by_gid(ax_d.lines, "tube-radius")
    r = _summary(novice_dir)["tube_radius_m"]
    assert r == 0.175
    np.testing.assert_array_equal(r_line.get_ydata(), [r, r])
    assert r_line.get_linestyle() == "--"
    assert [t.get_text() for t in ax_d.get_legend().get_texts()] == ["novice", "experienced", "r = 0.175 m"]
    assert [t.get_text() for t in ax_l.get_legend().get_texts()] == ["novice", "experienced"]
    assert "[m]" in ax_d.get_ylabel() and "[s]" in ax_d.get_xlabel() and "[s]" in ax_l.get_xlabel()
    assert "lambda" in ax_l.get_ylabel()


def test_fig4_pilot_and_mi_commands_in_stated_units(novice_dir, experienced_dir):
    runs = [load_run(novice_dir), load_run(experienced_dir)]
    ax_roll, ax_pitch, ax_omega = fig_inputs(runs).axes
    steps = _steps(experienced_dir)
    (pilot_roll,) = _by_gid(ax_roll.lines, "pilot-roll:1")
    np.testing.assert_array_equal(pilot_roll.get_ydata(), np.degrees([s["pilot"]["roll_rad"] for s in steps]))
    (mi_pitch,) = _by_gid(ax_pitch.lines, "mi-pitch:1")
    np.testing.assert_array_equal(mi_pitch.get_ydata(), np.degrees([s["mi"]["pitch_rad"] for s in steps]))
    (mi_omega,) = _by_gid(ax_omega.lines, "mi-omega:1")
    hover = QuadrotorParams().omega_hover_khz
    np.testing.assert_array_equal(mi_omega.get_ydata(),
                                  np.mean([s["mi"]["omega_khz"] for s in steps], axis=1) - hover)
    (pilot_omega,) = _by_gid(ax_omega.lines, "pilot-omega:1")
    np.testing.assert_array_equal(pilot_omega.get_ydata(),
                                  np.mean([s["pilot"]["omega_khz"] for s in steps], axis=1) - hover)
    assert r"\Omega - \Omega_\mathrm{hov}" in ax_omega.get_ylabel()
    assert r"\bar" not in ax_omega.get_ylabel()  # Ω̄ is the upper bound of Fig 6, not a mean
    assert pilot_roll.get_linestyle() == "--" and mi_pitch.get_linestyle() == "-"
    assert "[deg]" in ax_roll.get_ylabel() and "[deg]" in ax_pitch.get_ylabel()
    assert "[kHz]" in ax_omega.get_ylabel() and "[s]" in ax_omega.get_xlabel()
    assert [t.get_text() for t in ax_roll.get_legend().get_texts()] == [
        "novice: pilot", "novice: MI", "experienced: pilot", "experienced: MI"]
    assert len(ax_roll.lines) == 4  # 2 runs x (pilot, MI), overlaid


def _hline_y(line) -> float:
    y = np.unique(line.get_ydata())
    assert y.size == 1, "not a horizontal line"
    return float(y[0])


def test_fig6_rotor_speeds_torques_and_bounds(novice_dir, experienced_dir):
    runs = [load_run(novice_dir), load_run(experienced_dir)]
    q = QuadrotorParams()
    axes = fig_rotor_speeds(runs).axes
    assert len(axes) == 8  # per rotor: speed, torque
    steps = _steps(novice_dir)
    omega = np.array([s["omega_khz"] for s in steps])
    tau = np.array([s["tau_nm"] for s in steps])
    for k in range(4):
        ax_w, ax_t = axes[2 * k], axes[2 * k + 1]
        (line,) = _by_gid(ax_w.lines, f"omega:0:{k}")
        np.testing.assert_array_equal(line.get_ydata(), omega[:, k])
        (line,) = _by_gid(ax_t.lines, f"tau:0:{k}")
        np.testing.assert_array_equal(line.get_ydata(), tau[:, k])
        assert len(_by_gid(ax_w.lines, "omega:")) == 2 and len(_by_gid(ax_t.lines, "tau:")) == 2
        (w_hi,) = _by_gid(ax_w.lines, "omega-max")
        (w_lo,) = _by_gid(ax_w.lines, "omega-min")
        (t_hi,) = _by_gid(ax_t.lines, "tau-max")
        (t_lo,) = _by_gid(ax_t.lines, "tau-min")
        assert _hline_y(w_hi) == q.omega_max_khz and _hline_y(w_lo) == q.omega_min_khz
        assert _hline_y(t_hi) == q.tau_max_nm and _hline_y(t_lo) == -q.tau_max_nm
        assert all(b.get_linestyle() == "--" for b in (w_hi, w_lo, t_hi, t_lo))
        # the bounds are inside the visible range, not drawn off the frame
        lo, hi = ax_w.get_ylim()
        assert lo < q.omega_min_khz and hi > q.omega_max_khz
        lo, hi = ax_t.get_ylim()
        assert lo < -q.tau_max_nm and hi > q.tau_max_nm
        assert "[kHz]" in ax_w.get_ylabel() and "[N·m]" in ax_t.get_ylabel()
    assert q.omega_min_khz <= omega.min() and omega.max() < q.omega_max_khz  # inside the bounds, as in Fig 6
    assert np.abs(tau).max() <= q.tau_max_nm
    assert "[s]" in axes[-1].get_xlabel() and "[s]" in axes[-2].get_xlabel()


def test_fig6_bounds_follow_the_params(novice_dir):
    """Not hard-coded: other vehicle parameters move the drawn bounds."""
    q = QuadrotorParams().replace(omega_min_khz=0.02, omega_max_khz=0.1, tau_max_nm=0.2)
    axes = fig_rotor_speeds([load_run(novice_dir)], params=q).axes
    (w_lo,) = _by_gid(axes[0].lines, "omega-min")
    (w_hi,) = _by_gid(axes[0].lines, "omega-max")
    (t_lo,) = _by_gid(axes[1].lines, "tau-min")
    assert (_hline_y(w_lo), _hline_y(w_hi), _hline_y(t_lo)) == (0.02, 0.1, -0.2)


def test_fig3_trajectories_obstacles_reference_goal(novice_dir, experienced_dir):
    runs = [load_run(novice_dir), load_run(experienced_dir)]
    sc = load_scenario(builtin_scenario("helix-novice"))
    ax = fig_trajectories(runs).axes[0]
    for i, d in enumerate((novice_dir, experienced_dir)):
        (traj,) = _by_gid(ax.lines, f"trajectory:{i}")
        np.testing.assert_array_equal(np.column_stack(traj.get_data_3d()), [s["pos_m"] for s in _steps(d)])
    # Both scenarios share world and reference: drawn once, one artist per obstacle.
    assert len(sc.world.obstacles) == 5
    assert len(_by_gid(ax.collections, "obstacle")) == len(sc.world.obstacles)
    (ref,) = _by_gid(ax.lines, "reference")
    assert ref.get_linestyle() == "--"
    ref_xyz = np.column_stack(ref.get_data_3d())
    np.testing.assert_allclose(ref_xyz[-1], sc.reference.position_m(sc.duration_s), atol=1e-12)  # the goal
    np.testing.assert_allclose(ref_xyz[0], sc.reference.position_m(0.0), atol=1e-12)
    assert len(_by_gid(ax.collections, "goal")) == 1 and len(_by_gid(ax.collections, "tube")) == 1
    assert (ax.get_xlabel(), ax.get_ylabel(), ax.get_zlabel()) == ("x [m]", "y [m]", "z [m]")
    legend = [t.get_text() for t in ax.get_legend().get_texts()]
    assert legend[:2] == ["novice", "experienced"] and "obstacles" in legend and "tube B (r = 0.175 m)" in legend


def _distance_to_polyline(pts: np.ndarray, line: np.ndarray) -> np.ndarray:
    """Distance (m) of each of pts (n, 2) to the polyline line (m, 2)."""
    a, b = line[:-1], line[1:]
    ab = b - a
    t = np.clip(np.einsum("pmk,mk->pm", pts[:, None, :] - a[None], ab) / np.maximum((ab * ab).sum(1), 1e-300), 0, 1)
    closest = a[None] + t[..., None] * ab[None]
    return np.linalg.norm(pts[:, None, :] - closest, axis=2).min(axis=1)


def test_fig3_plan_view(novice_dir, experienced_dir):
    runs = [load_run(novice_dir), load_run(experienced_dir)]
    sc = load_scenario(builtin_scenario("helix-novice"))
    fig = fig_trajectories(runs)
    assert len(fig.axes) == 2
    ax3, axp = fig.axes
    assert ax3.name == "3d" and axp.name == "rectilinear"
    assert axp.get_aspect() == 1.0  # equal aspect: the helix is a circle from above
    assert (axp.get_xlabel(), axp.get_ylabel()) == ("x [m]", "y [m]")
    for i, d in enumerate((novice_dir, experienced_dir)):
        (traj,) = _by_gid(axp.lines, f"trajectory-xy:{i}")
        np.testing.assert_array_equal(np.column_stack(traj.get_data()), [s["pos_m"][:2] for s in _steps(d)])

    # obstacles at their footprints: a circle per cylinder, a rectangle per box
    patches = {p.get_gid(): p for p in axp.patches if (p.get_gid() or "").startswith("obstacle-xy:")}
    assert len(patches) == len(sc.world.obstacles) == 5
    ref_z = sc.reference.position_m(np.linspace(0.0, sc.duration_s, 500))[:, 2]
    for k, ob in enumerate(sc.world.obstacles):
        patch = patches[f"obstacle-xy:0:{k}"]
        if isinstance(ob, Cylinder):
            assert isinstance(patch, Circle)
            assert patch.center == pytest.approx(ob.center_xy_m) and patch.radius == ob.radius_m
            z = (ob.z_min_m, ob.z_max_m)
        else:
            assert isinstance(patch, Rectangle)
            assert patch.get_xy() == pytest.approx(ob.min_m[:2])
            assert (patch.get_width(), patch.get_height()) == pytest.approx(np.subtract(ob.max_m, ob.min_m)[:2])
            z = (ob.min_m[2], ob.max_m[2])
        overhead = z[0] > ref_z.max() or z[1] < ref_z.min()
        assert bool(patch.get_hatch()) == overhead, k
    # the shipped world has one such obstacle (the beam the helix passes under), labelled with its height
    (beam_label,) = [t for t in axp.texts if (t.get_gid() or "").startswith("obstacle-z:0:")]
    assert beam_label.get_text() == "z 2.3–2.6 m"

    # tube B's footprint: every point within r of the reference's x-y projection, nothing farther
    r = runs[0].tube_radius_m
    ref_xy = sc.reference.position_m(np.linspace(0.0, sc.duration_s, 2000))[:, :2]
    (band,) = [p for p in axp.patches if p.get_gid() == "tube-xy:0"]
    path = band.get_path()
    d = _distance_to_polyline(path.vertices, ref_xy)  # outline vertices, some inside neighbouring capsules
    assert d.max() == pytest.approx(r, abs=1e-4) and d.max() <= r + 1e-4
    rng = np.random.default_rng(0)
    ang = rng.uniform(0.0, 2.0 * np.pi, 400)
    base = ref_xy[rng.integers(0, len(ref_xy), 400)]
    unit = np.column_stack([np.cos(ang), np.sin(ang)])
    inside = base + (0.95 * r) * rng.uniform(0.0, 1.0, (400, 1)) * unit
    assert path.contains_points(inside).all()
    far = base + 1.5 * r * unit
    far = far[_distance_to_polyline(far, ref_xy) > 1.05 * r]
    assert len(far) > 50 and not path.contains_points(far).any()

    # start (the scenario's start position) and goal (the reference's end) marked
    (start,) = _by_gid(axp.lines, "start-xy:0")
    (goal,) = _by_gid(axp.lines, "goal-xy:0")
    np.testing.assert_allclose(np.ravel(start.get_data()), sc.start_pos_m[:2], atol=1e-12)
    np.testing.assert_allclose(np.ravel(goal.get_data()), sc.reference.position_m(sc.duration_s)[:2], atol=1e-12)
    assert len(_by_gid(ax3.collections, "start:0")) == 1
    assert _by_gid(axp.texts, "unresolved") == []


def test_trend_uses_skill_section_else_fallback(novice_dir, novice2_dir, experienced_dir):
    runs = [load_run(novice_dir), load_run(experienced_dir), load_run(novice2_dir)]
    s1, s2 = _summary(novice_dir), _summary(novice2_dir)
    assert "skill" in s1  # written by minmpc.summary
    paths = [p for p, _ in trend_metrics(runs)]
    assert "skill.lambda_mean" in paths and "skill.takeover_lambda" not in paths
    ax = next(a for a in fig_trend(runs).axes if _by_gid(a.lines, "trend:skill.lambda_mean:"))
    (nov,) = _by_gid(ax.lines, "trend:skill.lambda_mean:novice")
    np.testing.assert_array_equal(nov.get_xdata(), [1, 2])
    np.testing.assert_array_equal(nov.get_ydata(), [s1["skill"]["lambda_mean"], s2["skill"]["lambda_mean"]])
    assert s1["skill"]["lambda_mean"] != s2["skill"]["lambda_mean"]  # two different flights
    (exp,) = _by_gid(ax.lines, "trend:skill.lambda_mean:experienced")
    assert len(exp.get_ydata()) == 1

    # Summaries without a skill section (older runs): the fallback figures.
    old = [dataclasses.replace(r, summary={k: v for k, v in r.summary.items() if k != "skill"}) for r in runs]
    assert trend_metrics(old) == list(FALLBACK_METRICS.items())
    axes = fig_trend(old).axes
    (rms,) = [ln for a in axes for ln in _by_gid(a.lines, "trend:pilot_metrics.rms_deviation_m:novice")]
    np.testing.assert_array_equal(rms.get_ydata(), [s1["pilot_metrics"]["rms_deviation_m"],
                                                    s2["pilot_metrics"]["rms_deviation_m"]])
    (dev,) = [ln for a in axes for ln in _by_gid(a.lines, "trend:max_deviation_m:novice")]
    np.testing.assert_array_equal(dev.get_ydata(), [s1["max_deviation_m"], s2["max_deviation_m"]])
    assert "[m]" in next(a for a in axes if dev in a.lines).get_ylabel()


def test_summary_table_formats(novice_dir):
    run = load_run(novice_dir)
    s = run.summary
    rows = dict(summary_table([run]))
    assert rows["max deviation [m]"] == [f"{s['max_deviation_m']:.3f}"]
    assert rows["outside tube [%]"] == [f"{100 * s['fraction_outside_tube']:.1f}"]
    assert rows["λ mean [-]"] == [f"{s['lambda_mean']:.3f}"]
    assert rows["RTI p99 [ms]"] == [f"{s['rti_ms']['p99']:.2f}"]
    assert rows["rotor speed max [kHz]"] == [f"{s['rotor_speed_max_khz']:.4f}"]
    assert rows["collided"] == ["no"] and rows["outcome"] == ["completed"]


# ----------------------------------------------------------------------------- report files


def _assert_png(path: Path) -> None:
    data = path.read_bytes()
    assert len(data) > 1000 and data[:8] == PNG_MAGIC, path


def test_write_report_html_embeds_figures_and_table(novice_dir, experienced_dir, tmp_path):
    out = tmp_path / "rep"
    path = write_report([novice_dir, experienced_dir], out, labels=["rookie", "pro"])
    assert path == out / "report.html"
    text = path.read_text(encoding="utf-8")
    for key in ("trajectories", "inputs", "distance_lambda", "rotor_speeds"):
        png = out / FIGURE_FILES[key]
        _assert_png(png)
        assert base64.b64encode(png.read_bytes()).decode("ascii") in text  # embedded, self-contained
    assert not (out / FIGURE_FILES["trend"]).exists()  # two different pilots: no trend
    for d in (novice_dir, experienced_dir):
        s = _summary(d)
        for number in (f"{s['max_deviation_m']:.3f}", f"{s['lambda_mean']:.3f}", f"{s['rti_ms']['median']:.2f}"):
            assert f"<td>{number}</td>" in text
    assert "<td>rookie</td>" not in text and "<th>rookie</th>" in text and "<th>pro</th>" in text


def test_write_report_md_references_figures(novice_dir, novice2_dir, tmp_path):
    out = tmp_path / "md"
    path = write_report([novice_dir, novice2_dir], out, fmt="md")
    assert path == out / "report.md"
    text = path.read_text(encoding="utf-8")
    for key in FIGURE_FILES:  # the trend too: two flights of the novice
        _assert_png(out / FIGURE_FILES[key])
        assert f"]({FIGURE_FILES[key]})" in text
    assert f"| {_summary(novice2_dir)['max_deviation_m']:.3f} |" in text


def test_default_out_dir_and_unique_labels(novice_dir, tmp_path):
    d = _copy(novice_dir, tmp_path / "run")
    path = write_report([d, d])
    assert path == d / "report" / "report.html"
    assert "<th>novice #1</th>" in path.read_text(encoding="utf-8")


def test_report_after_run(novice_dir, tmp_path, caplog):
    d = _copy(novice_dir, tmp_path / "run")
    assert report_after_run(d) == d / "report" / "report.html"
    _assert_png(d / "report" / FIGURE_FILES["trajectories"])
    with caplog.at_level(logging.WARNING, logger="minmpc.report"):
        assert report_after_run(tmp_path / "missing") is None
    assert "missing" in caplog.text


# ----------------------------------------------------------------------------- bad input


def test_missing_directory(tmp_path):
    with pytest.raises(ReportError, match=r"nowhere.*no such run directory"):
        load_run(tmp_path / "nowhere")


def test_directory_without_log(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(ReportError, match=r"empty.*no log\.mcap"):
        write_report([tmp_path / "empty"], tmp_path / "out")


def test_unreadable_log(tmp_path):
    d = tmp_path / "junk"
    d.mkdir()
    (d / "log.mcap").write_bytes(b"this is not an MCAP file at all" * 10)
    with pytest.raises(ReportError, match=r"junk.*log\.mcap.*unreadable"):
        load_run(d)


def test_cut_log(novice_dir, tmp_path):
    d = _copy(novice_dir, tmp_path / "cut")
    data = (d / "log.mcap").read_bytes()
    (d / "log.mcap").write_bytes(data[: len(data) // 2])  # a run killed mid-way leaves no summary
    with pytest.raises(ReportError, match=r"cut.*log\.mcap.*(no summary|no steps|unreadable)"):
        load_run(d)


def test_log_cut_after_some_chunks(tmp_path):
    """A killed run: complete chunks of steps are readable, the summary is lost."""
    d = tmp_path / "killed"
    with RunLogWriter(d / "log.mcap", chunk_size=4096) as w:
        for k in range(300):
            w.write_step(example_step(k))
        w.write_summary(example_summary(300))
    data = (d / "log.mcap").read_bytes()
    (d / "log.mcap").write_bytes(data[: len(data) // 2])
    assert 0 < len(list(read_steps(d / "log.mcap"))) < 300  # the premise: a partly readable log
    with pytest.raises(ReportError, match=r"killed.*log\.mcap.*no summary record.*cut"):
        load_run(d)


# ----------------------------------------------------------------------------- CLI


def test_cli_writes_report(novice_dir, experienced_dir, tmp_path, capsys):
    out = tmp_path / "cli"
    assert main([str(novice_dir), str(experienced_dir), "--out", str(out)]) == 0
    assert str(out / "report.html") in capsys.readouterr().out
    for key in ("trajectories", "inputs", "distance_lambda", "rotor_speeds"):
        _assert_png(out / FIGURE_FILES[key])
    assert "<th>experienced</th>" in (out / "report.html").read_text(encoding="utf-8")


def test_cli_bad_input_exits_2(novice_dir, tmp_path, capsys):
    assert main(["/nonexistent"]) == 2
    assert "/nonexistent" in capsys.readouterr().err
    assert main([str(novice_dir), "--out", str(tmp_path / "o"), "--label", "a", "b"]) == 2
    assert "2 labels for 1 run" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_cli_help_states_units(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    assert "kHz" in text and "FIRST_DIR/report" in text and "--format" in text
