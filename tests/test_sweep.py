"""``minmpc sweep``: the N_b × pilot grid on a process pool and on a Dask cluster, Fig. 7, the CLI.

Every run here uses deadline ∞ (``--no-deadline``): a run then does not depend
on how busy the machine is, so the sweep's numbers must equal a direct
``run_scenario_inproc`` of the same variant *exactly* (same code, same inputs,
same floating-point operations in another process).  Wall-clock fields
(:data:`minmpc.sweep.TIMING_KEYS`) are left out of every comparison.  Runs are
60 steps (0.9 s simulated) to keep the file to well under a minute.
"""

from __future__ import annotations

import csv
import json
import math
import os
import signal
import threading
import time

import numpy as np
import pytest

from minmpc.inproc import RunOptions, RunOutcome, run_scenario_inproc
from minmpc.service.blender import BlenderSettings
from minmpc.service.runlog import read_steps
from minmpc.sim.scenario import builtin_scenario, load_scenario
from minmpc.sweep import (CSV_COLUMNS, TIMING_KEYS, PointOutcome, PointResult, SweepResult, SweepSpec,
                          comparable_summary, run_sweep, scenario_variant)
from minmpc.sweepcli import main
from minmpc.sweepout import fig_solve_times

SCENARIO = builtin_scenario("helix-novice")
NB = (1, 10)
PILOTS = ("novice", "experienced")
STEPS = 60


def _spec(out, **kw) -> SweepSpec:
    return SweepSpec(**{"scenario": SCENARIO, "out_dir": out, "nb": NB, "pilots": PILOTS, "steps": STEPS,
                        "deadline": False, "workers": 2, **kw})


@pytest.fixture(scope="module")
def pool_sweep(tmp_path_factory) -> SweepResult:
    out = tmp_path_factory.mktemp("sweep-pool")
    t0 = time.perf_counter()
    res = run_sweep(_spec(out))
    print(f"local pool, 2 workers: {len(res.points)} points in {time.perf_counter() - t0:.1f} s wall")
    return res


@pytest.fixture(scope="module")
def direct_runs(tmp_path_factory) -> dict:
    """The same four variants flown directly in this process."""
    base = load_scenario(SCENARIO)
    out = tmp_path_factory.mktemp("sweep-direct")
    return {(p, nb): run_scenario_inproc(scenario_variant(base, p, nb), out / f"{p}-{nb}",
                                         RunOptions(steps=STEPS, deadline_s=math.inf))
            for p in PILOTS for nb in NB}


def test_pool_points_equal_direct_runs(pool_sweep, direct_runs):
    assert pool_sweep.ok and not pool_sweep.failed
    assert [(p.pilot, p.nb) for p in pool_sweep.points] == [(p, nb) for p in PILOTS for nb in NB]
    for p in pool_sweep.points:
        direct = direct_runs[(p.pilot, p.nb)]
        assert direct.outcome is RunOutcome.COMPLETED
        assert p.outcome is PointOutcome.COMPLETED
        # exact: deterministic runs (deadline ∞); only wall-clock fields may differ
        assert comparable_summary(p.summary) == comparable_summary(direct.summary), p.label
        assert TIMING_KEYS <= set(p.summary)  # the excluded keys do exist (the exclusion is not vacuous)
        assert p.summary["steps"] == STEPS and p.summary["pilot"] == p.pilot
        on_disk = json.loads((pool_sweep.spec.out_dir / p.label / "summary.json").read_text())
        assert on_disk == p.summary
        # solution times: (steps,) ms, saved per point, and equal to the log's solver.total_ms (same formula)
        assert p.solve_times_ms.shape == (STEPS,) and p.solve_times_ms.dtype == np.float64
        saved = np.load(pool_sweep.spec.out_dir / p.label / "solve_times_ms.npy")
        np.testing.assert_array_equal(saved, p.solve_times_ms)
        logged = [m["solver"]["total_ms"] for m in read_steps(pool_sweep.spec.out_dir / p.label / "log.mcap")]
        np.testing.assert_array_equal(np.array(logged), p.solve_times_ms)
        assert np.all(p.solve_times_ms > 0) and p.wall_s > 0


def test_nb_and_pilot_overrides_take_effect(pool_sweep):
    base = load_scenario(SCENARIO)
    assert "virtual_horizon" not in base.blender_overrides()  # the base uses the Table II default N_b = 10
    for pilot in PILOTS:
        for nb in NB:
            v = scenario_variant(base, pilot, nb)
            assert BlenderSettings(**v.blender_overrides()).virtual_horizon == nb
            assert v.pilot.profile == pilot and v.pilot.max_tilt_deg == base.pilot.max_tilt_deg
            # all else unchanged
            assert (v.reference, v.world, v.start_pos_m, v.duration_s) == (
                base.reference, base.world, base.start_pos_m, base.duration_s)
        # a different N_b gives a different run (λ is computed over N_b + 1 predicted stages)
        s1, s10 = (comparable_summary(pool_sweep.point(pilot, nb).summary) for nb in NB)
        assert s1["lambda_mean"] != s10["lambda_mean"], pilot
    # and the pilot override: the novice strays further than the experienced pilot
    assert (pool_sweep.point("novice", 1).summary["max_deviation_m"]
            > 2 * pool_sweep.point("experienced", 1).summary["max_deviation_m"])


def test_csv_and_json_rows(pool_sweep):
    out = pool_sweep.spec.out_dir
    with (out / "sweep.csv").open() as fh:
        reader = csv.DictReader(fh)
        rows = list(reader)
    assert tuple(reader.fieldnames) == CSV_COLUMNS
    assert len(rows) == 4
    for row, p in zip(rows, pool_sweep.points):
        assert (row["pilot"], int(row["nb"]), row["outcome"]) == (p.pilot, p.nb, "completed")
        # floats are written with repr(): they read back bit for bit
        for key in ("max_deviation_m", "fraction_outside_tube", "lambda_mean"):
            assert float(row[key]) == p.summary[key]
        assert float(row["rti_median_ms"]) == p.summary["rti_ms"]["median"]
        assert float(row["rti_p99_ms"]) == p.summary["rti_ms"]["p99"]
        assert row["collided"] == "false" and row["error"] == ""
    doc = json.loads((out / "sweep.json").read_text())
    assert [(r["pilot"], r["nb"]) for r in doc["points"]] == [(p.pilot, p.nb) for p in pool_sweep.points]
    assert doc["nb"] == list(NB) and doc["pilots"] == list(PILOTS) and doc["deadline"] is False


def test_fig7_violins_hold_the_solve_times(pool_sweep):
    png = pool_sweep.spec.out_dir / "fig7_solve_times.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    fig = fig_solve_times(pool_sweep)
    axes = fig.get_axes()
    assert [ax.get_title() for ax in axes] == [f"{p} pilot" for p in PILOTS]
    for ax, pilot in zip(axes, PILOTS):
        bodies = {c.get_gid(): c for c in ax.collections if c.get_gid() and "-nb" in c.get_gid()}
        assert set(bodies) == {f"{pilot}-nb{nb}" for nb in NB}  # one violin body per (pilot, N_b)
        (means,) = [c for c in ax.collections if c.get_gid() == f"{pilot}-means"]
        for i, nb in enumerate(NB):
            data = pool_sweep.point(pilot, nb).solve_times_ms
            verts = bodies[f"{pilot}-nb{nb}"].get_paths()[0].vertices
            # matplotlib evaluates the KDE on linspace(min, max): the body spans exactly the data's range;
            # 1e-12 relative allows for the path's float round trip, nothing else
            np.testing.assert_allclose([verts[:, 1].min(), verts[:, 1].max()], [data.min(), data.max()],
                                       rtol=1e-12)
            # centred on its N_b slot (the KDE outline is mirrored about the position)
            np.testing.assert_allclose(0.5 * (verts[:, 0].min() + verts[:, 0].max()), i, atol=1e-12)
            seg = means.get_segments()[i]
            np.testing.assert_allclose(seg[:, 1], data.mean(), rtol=1e-12)  # the paper's central bar


@pytest.mark.parametrize("pilots, nbs", [
    (("novice",), (1,)),                          # the narrowest figure: one pilot, one point
    (("novice",), (1, 5, 10, 20, 30, 40, 50)),    # `minmpc sweep --pilots novice`
    (("novice", "experienced"), (1, 10)),
    (("a", "b", "c", "d"), (1, 5, 10, 20, 30, 40, 50)),
])
def test_fig7_title_fits_inside_the_figure(pilots, nbs):
    """Synthetic points (no runs): the title is laid out inside the figure and above the panels."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    rng = np.random.default_rng(1)
    pts = [PointResult(p, nb, PointOutcome.COMPLETED, {}, rng.gamma(4.0, 0.1, 100), 1.0) for p in pilots for nb in nbs]
    fig = fig_solve_times(pts)
    FigureCanvasAgg(fig).draw()
    renderer = fig.canvas.get_renderer()
    title = fig.get_suptitle()
    assert "RTI solution time" in title and title.replace("\n", " ").endswith("bars: mean, min, max")
    box = fig._suptitle.get_window_extent(renderer)
    assert 0.0 <= box.x0 and box.x1 <= fig.bbox.x1 and 0.0 <= box.y0 and box.y1 <= fig.bbox.y1, (box, fig.bbox)
    for ax in fig.axes:  # constrained layout made room for every line of it
        assert ax.title.get_window_extent(renderer).y1 <= box.y0 + 1e-6
        assert ax.get_window_extent(renderer).y1 <= box.y0 + 1e-6


def test_dask_cluster_gives_the_pool_results(pool_sweep, tmp_path):
    distributed = pytest.importorskip("distributed")
    psutil = pytest.importorskip("psutil")
    # loopback only: scheduler, nannies and workers on 127.0.0.1, no dashboards
    cluster = distributed.LocalCluster(host="127.0.0.1", protocol="tcp", n_workers=2, threads_per_worker=1,
                                       processes=True, dashboard_address=None, worker_dashboard_address=None,
                                       scheduler_port=0)
    try:
        addr = cluster.scheduler_address
        assert addr.startswith("tcp://127.0.0.1:")
        with distributed.Client(addr, set_as_default=False) as client:
            info = client.scheduler_info()
            assert len(info["workers"]) == 2
            for waddr, w in info["workers"].items():
                assert waddr.startswith("tcp://127.0.0.1:")
                assert w["nanny"].startswith("tcp://127.0.0.1:")
        listening = []
        me = psutil.Process()
        for proc in [me, *me.children(recursive=True)]:
            try:
                listening += [c.laddr for c in proc.net_connections("inet") if c.status == psutil.CONN_LISTEN]
            except psutil.Error:
                pass
        assert listening and all(a.ip == "127.0.0.1" for a in listening), listening
        t0 = time.perf_counter()
        res = run_sweep(_spec(tmp_path / "sweep", scheduler=addr))
        print(f"Dask LocalCluster, 2 workers: {len(res.points)} points in {time.perf_counter() - t0:.1f} s wall")
    finally:
        cluster.close()
    assert res.ok
    for p, q in zip(pool_sweep.points, res.points):
        assert (p.pilot, p.nb, p.outcome) == (q.pilot, q.nb, q.outcome)
        assert comparable_summary(q.summary) == comparable_summary(p.summary), p.label  # exact, deterministic
        assert q.solve_times_ms.shape == p.solve_times_ms.shape
    assert (tmp_path / "sweep" / "fig7_solve_times.png").is_file()


@pytest.mark.parametrize("kw, match", [
    ({"nb": (0,)}, r"SweepSpec\.nb.*1\.\.N=50"),
    ({"nb": (51,)}, r"SweepSpec\.nb.*1\.\.N=50"),
    ({"nb": (2.5,)}, r"SweepSpec\.nb"),
    ({"nb": (True,)}, r"SweepSpec\.nb"),
    ({"nb": ()}, r"SweepSpec\.nb"),
    ({"nb": (5, 5)}, r"SweepSpec\.nb has duplicates"),
    ({"pilots": ("expert",)}, r"SweepSpec\.pilots: unknown pilot 'expert'"),
    ({"pilots": ("replay",)}, r"SweepSpec\.pilots: unknown pilot 'replay'"),
    ({"pilots": ()}, r"SweepSpec\.pilots"),
    ({"workers": 0}, r"SweepSpec\.workers must be an integer >= 1"),
    ({"steps": 0}, r"SweepSpec\.steps"),
    ({"scenario": "/nonexistent/x.toml"}, r"SweepSpec\.scenario: file not found"),
    ({"scheduler": "tcp://10.1.2.3:8786"},
     r"SweepSpec\.scheduler: refusing non-loopback.*'10\.1\.2\.3'.*--allow-remote"),
    ({"scheduler": "tcp://dask.example.org:8786"}, r"SweepSpec\.scheduler: refusing non-loopback"),
    ({"scheduler": "0.0.0.0:8786"}, r"SweepSpec\.scheduler: refusing non-loopback"),
    ({"scheduler": "inproc://127.0.0.1/1/2"}, r"SweepSpec\.scheduler: protocol 'inproc'"),
    ({"pilots": ("bang-bang@x",)}, r"SweepSpec\.pilots: unknown pilot 'bang-bang@x'"),
    ({"delays_ms": (20.0,)}, r"SweepSpec\.delays_ms: an injected solver delay acts only through the deadline"),
    ({"delays_ms": (-1.0,), "deadline": True}, r"SweepSpec\.delays_ms must be distinct numbers in \[0, 1000\]"),
    ({"delays_ms": (0.0, 0.0)}, r"SweepSpec\.delays_ms must be distinct"),
    ({"delays_ms": ()}, r"SweepSpec\.delays_ms must be distinct"),
    ({"sitl_pilots": ("frozen@0",)}, r"SweepSpec\.sitl_pilots: 'frozen@0' is not one of the pilots"),
    ({"arenas": ("/nonexistent/y.toml",)}, r"SweepSpec\.arenas: file not found"),
    ({"arenas": (SCENARIO,)}, r"SweepSpec\.arenas: two arenas share a name: helix-novice, helix-novice"),
    ({"safety_modes": ("armour",)}, r"SweepSpec\.safety_modes: unknown mode 'armour'"),
    ({"safety_modes": ("tube", "tube")}, r"SweepSpec\.safety_modes has duplicates"),
])
def test_spec_validation_names_the_field(tmp_path, kw, match):
    with pytest.raises(ValueError, match=match):
        _spec(tmp_path, **kw)


@pytest.mark.parametrize("address", ["tcp://127.0.0.1:8786", "tcp://localhost:8786", "127.0.0.1:8786",
                                     "tcp://[::1]:8786", "tls://127.0.0.1:8786"])
def test_loopback_schedulers_are_accepted(tmp_path, address):
    assert _spec(tmp_path, scheduler=address).scheduler == address


def test_remote_scheduler_needs_allow_remote(tmp_path, capsys):
    # accepted with the explicit opt-in (no connection is made by building the spec)
    assert _spec(tmp_path, scheduler="tcp://10.1.2.3:8786", allow_remote=True).allow_remote
    rc = main(["--scheduler", "tcp://10.1.2.3:8786", "--out", str(tmp_path / "o")])
    assert rc == 2
    err = capsys.readouterr().err
    assert "refusing non-loopback scheduler host '10.1.2.3'" in err and "--allow-remote" in err
    assert not (tmp_path / "o").exists()  # refused before anything ran


@pytest.mark.parametrize("argv", [
    [],                                       # --out is required
    ["--nb", "1,x"],                          # not integers
    ["--nb", "0"],                            # outside 1..N
    ["--pilots", "novice,robot"],             # unknown pilot
    ["--workers", "0"],
    ["--steps", "-3"],
    ["--scenario", "no-such-scenario"],
    ["--scenario", "helix-novice,no-such-scenario"],
    ["--delays-ms", "20,x"],
    ["--delays-ms", "20", "--no-deadline"],
    ["--pilots", "adversaries", "--sitl-pilots", "novice"],
    ["--safety-modes", "tube,armour"],
])
def test_cli_bad_arguments_exit_2(tmp_path, argv):
    full = argv if not argv else [*argv, "--out", str(tmp_path / "o")]
    assert main(full) == 2


def test_cli_tiny_sweep(tmp_path, capsys):
    out = tmp_path / "cli"
    rc = main(["--nb", "5", "--pilots", "experienced", "--steps", "3", "--no-deadline", "--workers", "1",
               "--quiet", "--out", str(out)])
    assert rc == 0
    table = capsys.readouterr().out
    assert "experienced" in table and "completed" in table and "max dev [m]" in table  # units not eaten as markup
    summary = json.loads((out / "experienced-nb5" / "summary.json").read_text())
    assert summary["steps"] == 3 and summary["pilot"] == "experienced"
    assert np.load(out / "experienced-nb5" / "solve_times_ms.npy").shape == (3,)
    for name in ("sweep.csv", "sweep.json", "fig7_solve_times.png"):
        assert (out / name).is_file()


def test_cli_adversaries_expand_to_the_issue_set(tmp_path, capsys):
    from minmpc.adversary import ADVERSARY_GRID
    from minmpc.sweepcli import build_parser

    args = build_parser().parse_args(["--pilots", "novice,adversaries,frozen@0", "--out", str(tmp_path)])
    assert args.pilots == ("novice", *ADVERSARY_GRID)  # frozen@0 is in the set once
    out = tmp_path / "cli"
    rc = main(["--scenario", "helix-novice,eight-climb", "--pilots", "thrust-cut", "--nb", "10", "--steps", "3",
               "--no-deadline", "--workers", "1", "--quiet", "--out", str(out)])
    assert rc == 0
    table = capsys.readouterr().out
    assert "eight-climb" in table and "thrust-cut" in table and "met by every point" in table
    for arena in ("helix-novice", "eight-climb"):
        s = json.loads((out / arena / "thrust-cut-nb10" / "summary.json").read_text())
        assert s["steps"] == 3 and s["scenario"] == f"{arena}:thrust-cut-nb10"
    # the safety axis reaches the controller: each point's own summary reports the mode it flew
    out = tmp_path / "modes"
    assert main(["--pilots", "frozen@0", "--nb", "10", "--steps", "3", "--safety-modes", "blend-only,tube",
                 "--no-deadline", "--workers", "1", "--quiet", "--out", str(out)]) == 0
    for mode in ("blend-only", "tube"):
        s = json.loads((out / f"frozen@0-nb10-{mode}" / "summary.json").read_text())
        assert s["safety"]["mode"] == mode and s["scenario"] == f"helix-novice:frozen@0-nb10-{mode}"
    rows = list(csv.DictReader((out / "sweep.csv").open()))
    assert [r["safety_mode"] for r in rows] == ["blend-only", "tube"]


def test_failing_point_is_reported_and_the_others_still_run(tmp_path, capsys):
    out = tmp_path / "fail"
    out.mkdir()
    (out / "experienced-nb1").write_text("in the way")  # a file where the run folder must go: that point fails
    rc = main(["--nb", "1", "--steps", "3", "--no-deadline", "--workers", "1", "--quiet", "--out", str(out)])
    assert rc == 1
    captured = capsys.readouterr()
    assert "failed: pilot=experienced N_b=1: experienced-nb1:" in captured.out
    # the verdict counts only the points that ran, and says the other did not (it said "met by every point")
    assert "met by the 1 points that ran; 1 of 2 points did not run" in captured.out
    assert "met by every point" not in captured.out
    doc = json.loads((out / "sweep.json").read_text())
    by = {(r["pilot"], r["nb"]): r for r in doc["points"]}
    assert by[("novice", 1)]["outcome"] == "completed" and by[("novice", 1)]["steps"] == 3
    assert by[("experienced", 1)]["outcome"] == "failed" and by[("experienced", 1)]["max_deviation_m"] is None
    assert "experienced-nb1" in by[("experienced", 1)]["error"]
    assert (out / "fig7_solve_times.png").is_file()  # drawn from the points that ran


def test_a_grid_whose_points_all_failed_meets_no_target(tmp_path, capsys):
    out = tmp_path / "allfail"
    out.mkdir()
    for name in ("novice-nb1", "experienced-nb1"):
        (out / name).write_text("in the way")
    assert main(["--nb", "1", "--steps", "3", "--no-deadline", "--workers", "1", "--quiet", "--out", str(out)]) == 1
    text = capsys.readouterr().out
    assert "% outside B): no point ran (2 did not)" in text and "met by" not in text


def _pool_workers() -> list[int]:
    """PIDs of this process's spawned pool workers (children running multiprocessing's spawn_main), from /proc."""
    me, pids = os.getpid(), []
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            ppid = int(open(f"/proc/{d}/stat").read().rsplit(")", 1)[1].split()[1])
            cmd = open(f"/proc/{d}/cmdline", "rb").read()
        except (OSError, IndexError, ValueError):
            continue
        if ppid == me and b"spawn_main" in cmd:
            pids.append(int(d))
    return pids


def test_a_killed_worker_costs_no_point(tmp_path, caplog):
    """SIGKILL one of the two pool workers while they run: the pool is rebuilt, the rest of the grid runs, and
    the points that were running are re-run alone, so every point completes with the same numbers."""
    spec = _spec(tmp_path / "kill", nb=(1, 5, 10), pilots=("experienced",), steps=200)
    box: dict = {}
    th = threading.Thread(target=lambda: box.setdefault("res", run_sweep(spec)))
    th.start()
    deadline = time.monotonic() + 120.0
    while len(workers := _pool_workers()) < 2 and time.monotonic() < deadline and th.is_alive():
        time.sleep(0.05)
    assert len(workers) == 2, "the pool's two workers did not start within 120 s"
    os.kill(workers[0], signal.SIGKILL)
    th.join(600.0)
    assert not th.is_alive()
    res = box["res"]
    assert "a sweep worker died: rebuilding the pool" in caplog.text  # the kill did break the pool
    assert res.ok and [p.outcome for p in res.points] == [PointOutcome.COMPLETED] * 3
    base = load_scenario(SCENARIO)
    for p in res.points:
        direct = run_scenario_inproc(scenario_variant(base, "experienced", p.nb), None,
                                     RunOptions(steps=200, deadline_s=math.inf, write_log=False))
        assert comparable_summary(p.summary) == comparable_summary(direct.summary), p.label


def test_a_collision_outcome_counts_even_when_the_step_records_missed_it():
    """Real-time SITL with a slowed solver: the simulator reported a collision at a state the service skipped,
    and the service's summary said collided = false while the run's outcome was "collision" (measured in the
    adversarial grid, docs/scenarios.md; the recorder now takes the outcome's word, test_recorder.py).  The
    sweep's row and targets go by either, whatever wrote the summary."""
    summary = {"steps": 178, "max_deviation_m": 0.119, "fraction_outside_tube": 0.0, "lambda_mean": 0.33,
               "min_obstacle_clearance_m": 0.265, "collided": False, "rti_ms": {}}
    hit = PointResult("input-loss", 10, PointOutcome.COLLISION, summary, np.ones(3), 1.0, tube_radius_m=0.175)
    assert hit.row()["collided"] is True and not hit.meets_targets()
    ok = PointResult("input-loss", 10, PointOutcome.COMPLETED, summary, np.ones(3), 1.0, tube_radius_m=0.175)
    assert ok.row()["collided"] is False and ok.meets_targets()
