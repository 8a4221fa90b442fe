"""The adversarial grid (issue 15) through minmpc sweep's own API: arenas × adversarial pilots × N_b × delay.

A reduced grid — six adversarial pilots on the three arenas, 900 steps (13.5 s simulated) each, N_b = 10,
the default rotor factor jm, blending alone (the paper's blend-only) — runs on the local 2-worker pool
with deadline ∞ (deterministic).  The targets of the issue are asserted on every point: no collision,
max deviation ≤ 1.1 r, at most 1 % of steps outside B.  They hold there because the full grid measured
them (docs/scenarios.md, "Adversarial grid"): with jm, blending alone meets them on every point; the
misses (the paper-literal rotor factor) are listed in the docs, not asserted here.

Also: the solver slowed by fault injection (+20 ms per feedback, over the 15 ms deadline: every step
overruns and its command takes effect a period late), and one point as real-time SITL (its input loss goes through the
service's own link-loss rule) on the ``machine`` fixture's idle and one-core-hog machines.
"""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest

from minmpc.inproc import RunOptions, run_scenario_inproc
from minmpc.sim.scenario import builtin_scenario, load_scenario
from minmpc.sweep import (CSV_COLUMNS, TARGET_DEVIATION_OVER_R, TARGET_FRACTION_OUTSIDE, PointOutcome, SweepSpec,
                          comparable_summary, fig_grid, run_sweep, scenario_variant, variant_toml)

ARENAS = tuple(builtin_scenario(n) for n in ("helix-novice", "eight-climb", "helix-cw-shaft"))
PILOTS = ("toward-obstacles", "bang-bang@1", "random@2", "thrust-cut", "frozen@0", "input-loss")
STEPS = 900


def _assert_targets(p) -> None:
    s = p.summary
    r = p.tube_radius_m
    assert p.outcome is PointOutcome.COMPLETED, p.label
    assert s["collided"] is False and s["min_obstacle_clearance_m"] > 0, p.label
    assert s["max_deviation_m"] <= TARGET_DEVIATION_OVER_R * r, (p.label, s["max_deviation_m"] / r)
    assert s["fraction_outside_tube"] <= TARGET_FRACTION_OUTSIDE, (p.label, s["fraction_outside_tube"])
    assert p.meets_targets()


@pytest.fixture(scope="module")
def grid(tmp_path_factory):
    out = tmp_path_factory.mktemp("grid")
    spec = SweepSpec(scenario=ARENAS[0], arenas=ARENAS[1:], out_dir=out, nb=(10,), pilots=PILOTS, steps=STEPS,
                     deadline=False, workers=2, rotor_factor="jm")
    return run_sweep(spec)


def test_every_point_of_the_reduced_grid_meets_the_targets(grid):
    assert grid.ok and not grid.failed
    assert [(p.arena, p.pilot) for p in grid.points] == [(a.stem, pl) for a in ARENAS for pl in PILOTS]
    for p in grid.points:
        assert p.summary["steps"] == STEPS and p.rotor_factor == "jm" and p.tube_radius_m == 0.175
        _assert_targets(p)
    assert grid.misses == ()


def test_the_adversaries_push_toward_the_boundary(grid):
    """The grid is not a set of gentle flights: λ falls far below the gentle pilots' ~0.94-1 (the PH index
    taking authority away), and the vehicle strays well away from the reference beyond the start offset."""
    for p in grid.points:
        assert p.summary["lambda_mean"] < 0.85, p.label
    for arena in ("helix-novice",):  # starts on the reference: the deviation is the adversary's doing
        assert max(grid.point(pl, 10, arena=arena).summary["max_deviation_m"] for pl in PILOTS) > 0.5 * 0.175


def test_grid_points_equal_direct_runs_and_the_table_holds_them(grid, tmp_path):
    p = grid.point("bang-bang@1", 10, arena="eight-climb")
    direct = run_scenario_inproc(scenario_variant(load_scenario(ARENAS[1]), "bang-bang@1", 10), tmp_path / "d",
                                 RunOptions(steps=STEPS, deadline_s=math.inf))
    assert comparable_summary(direct.summary) == comparable_summary(p.summary)  # exact: deadline ∞
    out = grid.spec.out_dir
    assert (out / "eight-climb" / "bang-bang@1-nb10" / "summary.json").is_file()
    with (out / "sweep.csv").open() as fh:
        reader = csv.DictReader(fh)
        rows = list(reader)
    assert tuple(reader.fieldnames) == CSV_COLUMNS and len(rows) == len(grid.points)
    for row, q in zip(rows, grid.points):
        assert (row["arena"], row["pilot"], row["mode"]) == (q.arena, q.pilot, "inproc")
        assert float(row["max_deviation_over_r"]) == q.summary["max_deviation_m"] / 0.175
        assert float(row["min_obstacle_clearance_m"]) == q.summary["min_obstacle_clearance_m"]
    doc = json.loads((out / "sweep.json").read_text())
    assert doc["misses"] == [] and doc["targets"]["max_deviation_over_r"] == TARGET_DEVIATION_OVER_R
    assert doc["arenas"] == [str(a) for a in ARENAS]


def test_grid_figure_plots_the_table(grid):
    png = grid.spec.out_dir / "grid_deviation_clearance.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    fig = fig_grid(grid)
    lines = {ln.get_gid(): ln for ax in fig.axes for ln in ax.get_lines() if ln.get_gid()}
    for arena in (a.stem for a in ARENAS):
        dev, clr = lines[f"{arena}|dev|N_b 10"], lines[f"{arena}|clr|N_b 10"]
        want = [grid.point(pl, 10, arena=arena) for pl in PILOTS]
        np.testing.assert_array_equal(dev.get_ydata(), [q.summary["max_deviation_m"] / 0.175 for q in want])
        np.testing.assert_array_equal(clr.get_ydata(), [q.summary["min_obstacle_clearance_m"] for q in want])
        np.testing.assert_array_equal(np.round(dev.get_xdata()), np.arange(len(PILOTS)))
        assert f"{arena}|collided" not in lines  # nothing collided


@pytest.mark.parametrize("safety_mode", [None, "tube"])
def test_variant_file_reads_back_as_the_variant(tmp_path, safety_mode):
    for arena in ARENAS:
        base = load_scenario(arena)
        path = tmp_path / f"{arena.stem}.toml"
        path.write_text(variant_toml(arena, "input-loss@3", 5, safety_mode))
        got, want = load_scenario(path), scenario_variant(base, "input-loss@3", 5, safety_mode)
        assert (got.name, got.pilot, got.blender, got.reference, got.world, got.start_pos_m, got.safety) == (
            want.name, want.pilot, want.blender, want.reference, want.world, want.start_pos_m, want.safety)
        assert (got.safety is None) == (safety_mode is None)


def test_a_slowed_solver_overruns_every_step_and_blending_still_holds(tmp_path):
    """Every RTI feedback 20 ms slower than it is, against the 15 ms deadline: each step overruns, its command
    takes effect a period after its state (in simulated time, sim.plant.TransportDelay) and it is solved from
    the state predicted for that instant (docs/controller.md, "Latency compensation").  400 steps (6 s) to keep
    the wall time down."""
    spec = SweepSpec(scenario=builtin_scenario("helix-cw-shaft"), out_dir=tmp_path, nb=(10,),
                     pilots=("bang-bang@0", "frozen@1"), steps=400, deadline=True, delays_ms=(20.0,), workers=2,
                     rotor_factor="jm")
    res = run_sweep(spec)
    assert res.ok
    for p in res.points:
        assert p.delay_ms == 20.0 and p.label.endswith("-delay20ms")
        assert p.summary["overruns"] == 400  # every step: > 20 ms against 15 ms
        assert np.all(p.solve_times_ms > 20.0)
        _assert_targets(p)


def test_realtime_sitl_point_loses_its_input_through_the_service(machine, tmp_path):
    """The input-loss adversary as real-time SITL: the pilot process stops sending at 5 s, the service's
    link-loss rule takes authority (a counted loss event) and hands it back; targets hold, as in process."""
    spec = SweepSpec(scenario=builtin_scenario("helix-novice"), out_dir=tmp_path, nb=(10,), pilots=("input-loss",),
                     steps=600, deadline=True, sitl_pilots=("input-loss",), workers=1, rotor_factor="jm")
    res = run_sweep(spec)
    assert res.ok and [p.mode for p in res.points] == ["inproc", "sitl-realtime"]
    sitl = res.point("input-loss", 10, mode="sitl-realtime")
    out = tmp_path / "input-loss-nb10-sitl"
    counters = json.loads((out / "service-counters.json").read_text())
    assert counters["health"]["pilot_loss_events"] == 1
    assert "pilot input lost at t=5.0" in (out / "pilot.log").read_text()
    # flown to the end of its 600 steps (9 s of simulated time); in real time on a loaded machine the service
    # may skip states (measured 519 handled of 600 on one core beside the hog), so the count is not exact
    assert sitl.summary["duration_s"] >= 8.9 and sitl.solve_times_ms.size == sitl.summary["steps"] > 300
    for p in res.points:
        _assert_targets(p)
