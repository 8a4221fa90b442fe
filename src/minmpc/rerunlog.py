"""A run log (``DIR/log.mcap``) as a Rerun recording (:func:`convert_log`); see :mod:`minmpc.rerunrec`."""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np




from minmpc.rerunscene import (
    _C_ARENA, _C_GOAL, _C_OBSTACLE, _C_REFERENCE, _C_REFERENCE_NOW, _C_SERIES, _C_TUBE, _C_TUBE_NOW,
    _close_recording, import_rerun, _log_vehicle_statics, MAX_TRAIL_VERTICES, _open_recording, _prepare_out,
    quaternion_xyzw, RerunInputError, _send_trail, _time_column, tube_wireframe,
)

log = logging.getLogger("minmpc.rerunrec")  # (one logger for the Rerun tools, as before the split)

# ----------------------------------------------------------------------------- from a log


def default_out(run_dir: Path | str) -> Path:
    """``DIR/rerun/run.rrd`` (a subfolder, as ``minmpc report`` writes ``DIR/report``); for a
    ``.mcap`` file, ``rerun/run.rrd`` next to it."""
    d = Path(run_dir)
    return (d.parent if d.is_file() else d) / "rerun" / "run.rrd"


def _summary_markdown(run: Any) -> str:
    lines = [f"# {run.label}: {run.scenario_name or '?'}", "",
             f"run directory `{run.run_dir}`, {run.n_steps} steps, scenario "
             f"{'resolved' if run.scenario is not None else 'not resolved (no obstacles drawn)'}", "",
             "Frame {I}: z up, metres; time s; rotor speeds kHz; torques N·m.", "", "```json",
             json.dumps(run.summary, indent=2, sort_keys=True, default=str), "```"]
    return "\n".join(lines)


def _log_scenario(rr: ModuleType, rec: Any, sc: Any) -> None:
    from minmpc.sim.world import Box, Cylinder

    world = sc.world
    a_lo, a_hi = np.array(world.arena.min_m), np.array(world.arena.max_m)
    rec.log("world/arena", rr.Boxes3D(mins=[a_lo], sizes=[a_hi - a_lo], colors=[_C_ARENA],
                                      fill_mode=rr.components.FillMode.MajorWireframe), static=True)
    fill = getattr(rr.components.FillMode, "TransparentFillMajorWireframe", rr.components.FillMode.Solid)
    for i, ob in enumerate(world.obstacles):
        path = f"world/obstacles/{i}"
        if isinstance(ob, Cylinder):
            rec.log(path, rr.Cylinders3D(lengths=[ob.z_max_m - ob.z_min_m], radii=[ob.radius_m],
                                         centers=[[*ob.center_xy_m, 0.5 * (ob.z_min_m + ob.z_max_m)]],
                                         colors=[_C_OBSTACLE], fill_mode=fill, labels=[f"obstacle {i}"]),
                    static=True)
        elif isinstance(ob, Box):
            lo, hi = np.array(ob.min_m), np.array(ob.max_m)
            rec.log(path, rr.Boxes3D(mins=[lo], sizes=[hi - lo], colors=[_C_OBSTACLE], fill_mode=fill,
                                     labels=[f"obstacle {i}"]), static=True)
        else:  # pragma: no cover - World accepts only these two
            log.warning("obstacle %d: unknown shape %s not drawn", i, type(ob).__name__)
    goal = np.asarray(sc.reference.position_m(np.array([sc.duration_s])), dtype=float).reshape(3)
    rec.log("world/goal", rr.Points3D([goal], radii=0.06, colors=[_C_GOAL], labels=["goal"]), static=True)


def convert_log(run_dir: Path | str, out: Path | str | None = None, *, scenario: str | Path | None = None) -> Path:
    """Write the Rerun recording of one run directory (or ``log.mcap``) to ``out``; returns its path.

    ``out`` defaults to :func:`default_out`; ``scenario`` (a built-in name or TOML
    path) overrides the log's scenario name, as for ``minmpc report``.  Raises
    :class:`RerunUnavailable` without the SDK and :class:`RerunInputError` for a
    missing or unreadable run (the messages of :func:`minmpc.report.load_run`) or
    an unwritable ``out``.
    """
    rr = import_rerun()
    from minmpc.report import ReportError, load_run

    try:
        run = load_run(run_dir, scenario=scenario)
    except ReportError as exc:
        raise RerunInputError(str(exc)) from exc
    path = _prepare_out(default_out(run.run_dir) if out is None else out)
    n = run.n_steps
    r = run.tube_radius_m
    sc = run.scenario
    rec = _open_recording(rr, path, f"{run.scenario_name or 'run'} {run.pilot} ({run.run_dir.name})",
                          tube=True, log_time=False)
    try:
        if hasattr(rec, "send_property"):
            rec.send_property("minmpc", rr.AnyValues(**{k: str(v) for k, v in run.metadata.items()
                                                        if k.isidentifier()}))
        _log_vehicle_statics(rr, rec, sphere_radius_m=sc.world.vehicle_radius_m if sc is not None else None)
        rec.log("summary", rr.TextDocument(_summary_markdown(run), media_type=rr.MediaType.MARKDOWN), static=True)

        # static geometry: the whole logged reference, the tube about it, the scenario
        rec.log("world/reference", rr.LineStrips3D([run.ref_pos_m], radii=rr.Radius.ui_points(1.5),
                                                   colors=[_C_REFERENCE]), static=True)
        rec.log("world/tube", rr.LineStrips3D(tube_wireframe(run.ref_pos_m, r), radii=rr.Radius.ui_points(0.75),
                                              colors=[_C_TUBE]), static=True)
        rec.log("world/tube/now", rr.Ellipsoids3D.from_fields(
            half_sizes=[[r, r, r]], colors=[_C_TUBE_NOW], fill_mode=rr.components.FillMode.MajorWireframe),
            static=True)
        rec.log("world/reference/now", rr.Points3D.from_fields(radii=0.03, colors=[_C_REFERENCE_NOW]), static=True)
        rec.log("plots/tube_radius_m", rr.SeriesLines(names="r [m]", colors=[_C_SERIES["tube_radius_m"]]),
                static=True)
        if sc is not None:
            _log_scenario(rr, rec, sc)

        # per-step data, column-wise
        times = [_time_column(rr, run.t_s)]
        rec.send_columns("world/vehicle", indexes=times,
                         columns=rr.Transform3D.columns(translation=run.pos_m,
                                                        quaternion=quaternion_xyzw(run.euler_rad)))
        rec.send_columns("world/reference/now", indexes=times, columns=rr.Points3D.columns(positions=run.ref_pos_m))
        rec.send_columns("world/tube/now", indexes=times, columns=rr.Ellipsoids3D.columns(centers=run.ref_pos_m))
        rec.send_columns("plots/lambda", indexes=times, columns=rr.Scalars.columns(scalars=run.lam))
        rec.send_columns("plots/deviation_m", indexes=times, columns=rr.Scalars.columns(scalars=run.deviation_m))
        for i in range(4):
            rec.send_columns(f"plots/omega_khz/{i + 1}", indexes=times,
                             columns=rr.Scalars.columns(scalars=run.omega_khz[:, i]))
        ends = run.t_s[[0, -1]]
        rec.send_columns("plots/tube_radius_m", indexes=[_time_column(rr, ends)],
                         columns=rr.Scalars.columns(scalars=np.full(2, r)))

        # the trail, at most ~MAX_TRAIL_VERTICES vertices
        stride = max(1, math.ceil(n / MAX_TRAIL_VERTICES))
        idx = np.arange(0, n, stride)
        if idx[-1] != n - 1:
            idx = np.append(idx, n - 1)
        _send_trail(rr, rec, run.t_s[idx], run.pos_m[idx])
    finally:
        _close_recording(rec)
    log.info("%s: %d steps (t = %.3f..%.3f s), trail every %d step(s), scenario %s -> %s", run.log_path, n,
             run.t_s[0], run.t_s[-1], stride, "resolved" if sc is not None else "not resolved", path)
    return path
