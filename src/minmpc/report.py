"""``minmpc report``: the paper's Figs 3-6 and a summary table from run directories.

A *run directory* is what ``minmpc scenario run NAME --out DIR`` writes (in
process or ``--sitl``): ``DIR/log.mcap`` (per-step MCAP log, see
:mod:`minmpc.service.runlog`) and ``DIR/summary.json``.  From one or more runs
this module draws, overlaying every run on the same axes (as the paper overlays
its novice and experienced pilots):

* **Fig 3** (:func:`fig_trajectories`): 3-D trajectories among the obstacles,
  the reference dashed, a translucent tube B of radius r around it, the start
  and the goal (the reference's end point at the scenario's ``duration_s``, a
  star); beside it the x-y plan view of the same with tube B's and the
  obstacles' footprints, equal aspect;
* **Fig 4** (:func:`fig_inputs`): the pilot's inputs νʳ (dashed) against the MI
  controller's stage-1 commands (solid): roll φ and pitch θ in degrees, the
  mean of the four rotor speeds less the hover speed, Ω − Ω_hov, in kHz;
* **Fig 5** (:func:`fig_distance_lambda`): left, the distance ‖p − pʳ‖ to the
  reference with r dashed; right, the healthiness index λ;
* **Fig 6** (:func:`fig_rotor_speeds`): the four rotor speeds with the bounds
  Ω̲ and Ω̄ and the four applied torques with ±τ̄ (Table II, from
  :class:`minmpc.model.QuadrotorParams`) dashed;
* a **pilot trend** (:func:`fig_trend`) of per-run skill metrics over the run
  order, drawn when several runs of the same pilot are given;
* a table of the summary figures (:func:`summary_table`).

Frames and units: positions are in the inertial frame {I} of
:mod:`minmpc.model` (z up, "ENU"-like), metres; time in seconds; angles are
logged in radians; rotor speeds in kHz; torques in N·m.

Output (:func:`write_report`): the PNGs ``fig3_trajectories.png``,
``fig4_inputs.png``, ``fig5_distance_lambda.png``, ``fig6_rotor_speeds.png``
(and ``trend.png`` when drawn) and ``report.html`` or ``report.md`` in the
output directory, by default ``FIRST_DIR/report`` (a subfolder, so that a run
directory keeps only what the run wrote at its top level).  ``report.html`` is
self-contained: the PNGs are embedded as base64 ``data:`` URIs (the files are
written as well); ``report.md`` references the PNGs by relative file name.

Figures are plain :class:`matplotlib.figure.Figure` objects drawn on an Agg
canvas: no pyplot, no global backend switch, no display needed.

Where the data come from: the steps from the log; the summary from the log's
summary record, updated with ``summary.json`` (which may carry figures added
after the run, e.g. the SITL run's ``realtime_factor`` or a ``skill`` section);
the scenario (obstacles, full reference, start, goal) from the path the run
recorded (metadata or summary ``scenario_path``), else the logged scenario name
as a built-in scenario, a path, or a TOML file of that name beside the run or in
the working directory, and accepted only if its reference and obstacle
clearances reproduce the logged ones (otherwise a warning naming where it
looked, and the figures show the logged reference without obstacles and say so).
"""

from __future__ import annotations

import argparse
import base64
import dataclasses
import html
import json
import logging
import math
import sys
import tomllib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Circle, Patch, PathPatch, Rectangle
from matplotlib.path import Path as MplPath
from mpl_toolkits.mplot3d.art3d import Poly3DCollection

from minmpc.model import QuadrotorParams
from minmpc.proto.logschema import NO_OBSTACLES_CLEARANCE_M
from minmpc.sim.scenario import Scenario, ScenarioError, builtin_scenario, list_builtin_scenarios, load_scenario, \
    resolve_scenario
from minmpc.sim.world import Box, Cylinder, Obstacle

log = logging.getLogger(__name__)

__all__ = [
    "FIGURE_FILES", "ReportError", "RunData",
    "fig_distance_lambda", "fig_inputs", "fig_rotor_speeds", "fig_trajectories", "fig_trend",
    "has_trend", "load_run", "main", "report_after_run", "summary_table", "trend_metrics", "write_report",
]

EXIT_OK = 0
EXIT_BAD_INPUT = 2

FIGURE_FILES = {
    "trajectories": "fig3_trajectories.png",
    "inputs": "fig4_inputs.png",
    "distance_lambda": "fig5_distance_lambda.png",
    "rotor_speeds": "fig6_rotor_speeds.png",
    "trend": "trend.png",
}
"""File name of each figure in the output directory."""

CAPTIONS = {
    "trajectories": "Fig. 3. Trajectories among the obstacles (purple); the reference is dashed, the translucent "
                    "tube is B (radius r) around it, the circle marks the start, the star the goal (reference end "
                    "point). Right: the same from above; hatched obstacles lie wholly above or below the "
                    "reference (their z range is written on them).",
    "inputs": "Fig. 4. Pilot inputs (dashed) and mixed-initiative NMPC stage-1 commands (solid) as a result of "
              "the blending mechanism: roll φ, pitch θ, mean rotor speed less the hover speed, Ω − Ω_hov.",
    "distance_lambda": "Fig. 5. Left: distance between the trajectories and the reference; r is dashed. "
                       "Right: healthiness index λ (the pilot's share of control authority).",
    "rotor_speeds": "Fig. 6. Rotor speeds (left) with the bounds Ω̲ and Ω̄ dashed, applied rotor torques (right) "
                    "with ±τ̄ dashed.",
    "trend": "Pilot trend: per-run skill metrics over the run order (as given on the command line).",
}

# Novice blue, experienced red as in the paper's Fig 3, then the usual cycle.
_COLORS = ("tab:blue", "tab:red", "tab:green", "tab:orange", "tab:purple", "tab:brown", "tab:pink",
           "tab:gray", "tab:olive", "tab:cyan")
_OBSTACLE_COLOR = "#8e44ad"
_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
_DPI = 120
# A resolved scenario must reproduce the logged reference and clearances to this
# tolerance (m) to be drawn; the log stores the same float64 values, so any real
# mismatch is a different scenario file under the same name.
_SCENARIO_MATCH_TOL_M = 1e-6
_SCENARIO_CHECK_SAMPLES = 50


class ReportError(ValueError):
    """Bad report input (missing directory, no or unreadable log, cut run); the message names the path."""


# ----------------------------------------------------------------------------- data


@dataclass(frozen=True, eq=False)
class RunData:
    """One run's per-step data as read-only numpy arrays (n = number of logged steps).

    Frame {I} (z up), SI units except rotor speeds (kHz):

    * ``t_s`` (n,): step time, s;
    * ``pos_m``, ``ref_pos_m`` (n, 3): position and reference position, m;
    * ``euler_rad`` (n, 3): φ, θ, ψ (ZYX), rad;
    * ``deviation_m`` (n,): ‖pos − ref‖, m, as logged;
    * ``lam`` (n,): healthiness index λ used by the QP;
    * ``d_max_m`` (n,): the blender's predicted maximum deviation, m;
    * ``pilot_roll_rad``, ``pilot_pitch_rad`` (n,), ``pilot_omega_khz`` (n, 4): the pilot's νʳ;
    * ``mi_roll_rad``, ``mi_pitch_rad`` (n,), ``mi_omega_khz`` (n, 4): the MI controller's
      predicted stage-1 (φ, θ, Ω);
    * ``omega_khz`` (n, 4): measured rotor speeds, kHz; ``tau_nm`` (n, 4): applied torques, N·m;
    * ``rti_ms`` (n,): RTI wall time (prep + feedback), ms;
    * ``clearance_m`` (n,): obstacle/arena clearance, m (1e9 = no obstacles); ``collided`` (n,) bool.

    ``summary`` is the run summary (``proto/schemas/summary.schema.json`` plus any
    extra sections of ``summary.json``), ``metadata`` the MCAP ``"minmpc"`` record,
    ``scenario`` the resolved and verified scenario or None, ``label`` the legend name.
    """

    run_dir: Path
    log_path: Path
    label: str
    summary: Mapping[str, Any]
    metadata: Mapping[str, str]
    scenario: Scenario | None
    t_s: np.ndarray
    pos_m: np.ndarray
    euler_rad: np.ndarray
    ref_pos_m: np.ndarray
    deviation_m: np.ndarray
    lam: np.ndarray
    d_max_m: np.ndarray
    pilot_roll_rad: np.ndarray
    pilot_pitch_rad: np.ndarray
    pilot_omega_khz: np.ndarray
    mi_roll_rad: np.ndarray
    mi_pitch_rad: np.ndarray
    mi_omega_khz: np.ndarray
    omega_khz: np.ndarray
    tau_nm: np.ndarray
    rti_ms: np.ndarray
    clearance_m: np.ndarray
    collided: np.ndarray

    @property
    def n_steps(self) -> int:
        return int(self.t_s.shape[0])

    @property
    def pilot(self) -> str:
        return str(self.summary.get("pilot") or self.metadata.get("pilot") or "pilot")

    @property
    def scenario_name(self) -> str:
        return str(self.metadata.get("scenario") or self.summary.get("scenario") or "")

    @property
    def tube_radius_m(self) -> float:
        """Tube radius r of the run (summary ``tube_radius_m``), m."""
        return float(self.summary["tube_radius_m"])

    def with_label(self, label: str) -> RunData:
        return dataclasses.replace(self, label=label)


def _log_path(run_dir: Path) -> tuple[Path, Path]:
    """(run directory, log file) for a run directory or a ``.mcap`` file; ReportError if missing."""
    if not run_dir.exists():
        raise ReportError(f"{run_dir}: no such run directory")
    if run_dir.is_file():
        return run_dir.parent, run_dir
    log_path = run_dir / "log.mcap"
    if not log_path.is_file():
        raise ReportError(f"{run_dir}: no log.mcap in this directory (not a run directory written by "
                          f"'minmpc scenario run --out DIR'?)")
    return run_dir, log_path


def _read_log(log_path: Path) -> tuple[list[dict], dict | None, dict[str, str]]:
    from minmpc.service.runlog import read_metadata, read_steps, read_summary

    try:
        steps = list(read_steps(log_path))
        summary = read_summary(log_path)
        metadata = read_metadata(log_path)
    except Exception as exc:  # the mcap reader raises several unrelated types on a bad file
        raise ReportError(f"{log_path}: unreadable run log ({type(exc).__name__}: {exc})") from exc
    return steps, summary, metadata


def _column(steps: list[dict], log_path: Path, get: Callable[[dict], Any], name: str,
            dtype: type = float) -> np.ndarray:
    try:
        a = np.array([get(s) for s in steps], dtype=dtype)
    except (KeyError, TypeError, IndexError, ValueError) as exc:
        raise ReportError(f"{log_path}: step field {name} is missing or malformed ({exc!r})") from exc
    a.setflags(write=False)
    return a


def _find_scenario(name: str) -> Scenario:
    """A scenario by built-in name or TOML path; ScenarioError if neither."""
    # A built-in name first: ``resolve_scenario`` prefers an existing path, and
    # ``minmpc scenario run helix-novice --out helix-novice`` makes exactly such a
    # (directory) path in the working directory.
    if name.removesuffix(".toml") in list_builtin_scenarios():
        return load_scenario(builtin_scenario(name))
    return load_scenario(resolve_scenario(name))


# Metadata / summary key of the scenario file's absolute path, as a run records it
# (the ``scenario`` key is the TOML's ``name``, which need not be a file name).
SCENARIO_PATH_KEY = "scenario_path"


def _toml_named(directory: Path, name: str) -> list[Path]:
    """The ``*.toml`` files directly in ``directory`` whose top-level ``name`` is ``name``, sorted."""
    found = []
    try:
        files = sorted(directory.glob("*.toml"))
    except OSError:
        return []
    for f in files:
        try:
            with f.open("rb") as fh:
                data = tomllib.load(fh)
        except (OSError, ValueError):  # not ours to report: an unrelated or broken TOML file
            continue
        if data.get("name") == name:
            found.append(f)
    return found


def _scenario_candidates(name: str, recorded_path: str, run_dir: Path) -> tuple[list[tuple[str, Path]], list[str]]:
    """Where a run's scenario may be: ([(how found, TOML path), ...] in order of trust, [places looked]).

    1. the path the run recorded (absolute; a relative one is taken relative to
       the run directory, the only place it can be relative to now);
    2. the logged ``name`` as a built-in scenario;
    3. the logged ``name`` as a path (absolute, or relative to the working directory);
    4. a TOML file whose ``name`` is the logged one in the run directory, its
       parent and the working directory: where ``minmpc scenario run FILE --out
       DIR`` usually leaves the file, for logs that predate the recorded path.
    """
    out: list[tuple[str, Path]] = []
    looked: list[str] = []
    if recorded_path:
        p = Path(recorded_path).expanduser()
        p = p if p.is_absolute() else run_dir / p
        out.append(("recorded path", p))
        looked.append(f"the recorded path {p}")
    else:
        looked.append(f"no recorded {SCENARIO_PATH_KEY}")
    if name:
        stem = name.removesuffix(".toml")
        if stem in list_builtin_scenarios():
            out.append(("built-in name", builtin_scenario(stem)))
        looked.append("the built-in names")
        as_path = Path(name).expanduser()
        if as_path.is_file():
            out.append(("name as a path", as_path))
        places = [run_dir, run_dir.parent]
        try:
            places.append(Path.cwd())
        except OSError:  # a working directory removed under us: nothing to search there
            pass
        dirs = list(dict.fromkeys(d.resolve() for d in places))
        for d in dirs:
            out.extend(("a TOML file of that name", f) for f in _toml_named(d, name))
        looked.append(f"*.toml named {name!r} in {', '.join(str(d) for d in dirs)}")
    seen: set[Path] = set()
    unique = []
    for how, p in out:
        key = p.resolve()
        if key not in seen:
            seen.add(key)
            unique.append((how, p))
    return unique, looked


def _scenario_matches(sc: Scenario, t_s: np.ndarray, pos_m: np.ndarray, ref_pos_m: np.ndarray,
                      clearance_m: np.ndarray) -> str | None:
    """None if ``sc`` reproduces the logged reference and clearances, else why not."""
    idx = np.unique(np.linspace(0, len(t_s) - 1, min(len(t_s), _SCENARIO_CHECK_SAMPLES)).astype(int))
    ref_err = float(np.max(np.abs(sc.reference.position_m(t_s[idx]) - ref_pos_m[idx])))
    if not ref_err <= _SCENARIO_MATCH_TOL_M:
        return f"its reference differs from the logged one by up to {ref_err:.3g} m"
    clear = np.array([min(sc.world.check(pos_m[i]).clearance_m, NO_OBSTACLES_CLEARANCE_M) for i in idx])
    clear_err = float(np.max(np.abs(clear - clearance_m[idx])))
    if not clear_err <= _SCENARIO_MATCH_TOL_M:
        return f"its obstacles give clearances that differ from the logged ones by up to {clear_err:.3g} m"
    return None


def _resolve_scenario(run_dir: Path, override: str | Path | None, metadata: Mapping[str, str],
                      summary: Mapping[str, Any], logged: tuple[np.ndarray, ...]) -> Scenario | None:
    """The run's scenario, verified against the ``logged`` (t_s, pos_m, ref_pos_m, clearance_m); None and a warning.

    ``override`` (``--scenario``) is the only candidate when given; otherwise
    :func:`_scenario_candidates`' in order, the first that loads and reproduces the
    log.  A scenario not found is a warning naming every place looked, since the
    figures then show no obstacles.
    """
    name = str(metadata.get("scenario") or summary.get("scenario") or "")
    if override is not None:
        candidates, looked = [("--scenario", None)], [f"--scenario {override}"]
    else:
        recorded = str(metadata.get(SCENARIO_PATH_KEY) or summary.get(SCENARIO_PATH_KEY) or "")
        if not name and not recorded:
            log.warning("%s: the log names no scenario: drawing the logged reference without obstacles", run_dir)
            return None
        candidates, looked = _scenario_candidates(name, recorded, run_dir)
    rejected: list[str] = []
    for how, path in candidates:
        try:
            sc = _find_scenario(str(override)) if path is None else load_scenario(path)
        except (ScenarioError, OSError) as exc:
            rejected.append(f"{how}: cannot be loaded ({exc})")
            continue
        why = _scenario_matches(sc, *logged)
        if why is None:
            log.debug("%s: scenario %r from %s (%s)", run_dir, sc.name, sc.path, how)
            return sc
        rejected.append(f"{how} {sc.path} does not match this run: {why}")
    what = repr(str(override)) if override is not None else repr(name or "?")
    log.warning("%s: scenario %s not found or not matching (looked at %s%s): drawing the logged reference "
                "without obstacles; give the scenario file with --scenario PATH", run_dir, what, "; ".join(looked),
                "".join(f"; {r}" for r in rejected))
    return None


def load_run(run_dir: Path | str, label: str | None = None, scenario: str | Path | None = None) -> RunData:
    """Read one run directory (or a ``log.mcap`` file) into a :class:`RunData`.

    ``label``: legend name (default: the summary's pilot name).  ``scenario``: a
    built-in name or TOML path to use instead of the one the log records (see
    :func:`_scenario_candidates` for where a recorded scenario is looked for; one
    not found or not matching the log is a logged warning and ``scenario=None``).  Raises
    :class:`ReportError` naming the path if the directory or log is missing, the log
    is unreadable, has no steps, or has no summary record (a cut or still running run).
    """
    run_dir, log_path = _log_path(Path(run_dir))
    steps, log_summary, metadata = _read_log(log_path)
    if not steps:
        raise ReportError(f"{log_path}: the run log has no steps")
    if log_summary is None:
        raise ReportError(f"{log_path}: the run log has no summary record: the run was cut (killed) or is still "
                          f"running; {len(steps)} steps are readable")
    summary = dict(log_summary)
    json_path = run_dir / "summary.json"
    if json_path.is_file():
        try:
            extra = json.loads(json_path.read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            log.warning("%s: unreadable (%s); using the log's summary only", json_path, exc)
        else:
            if isinstance(extra, dict):
                summary.update(extra)  # newer: post-run additions (SITL realtime_factor, skill section)
    if "tube_radius_m" not in summary:
        raise ReportError(f"{log_path}: the run summary has no tube_radius_m")

    c = lambda get, name, dtype=float: _column(steps, log_path, get, name, dtype)  # noqa: E731
    t_s = c(lambda s: s["t_s"], "t_s")
    pos_m = c(lambda s: s["pos_m"], "pos_m")
    ref_pos_m = c(lambda s: s["ref_pos_m"], "ref_pos_m")
    clearance_m = c(lambda s: s["clearance_m"], "clearance_m")

    sc = _resolve_scenario(run_dir, scenario, metadata, summary, (t_s, pos_m, ref_pos_m, clearance_m))

    return RunData(
        run_dir=run_dir, log_path=log_path,
        label=label if label is not None else str(summary.get("pilot") or metadata.get("pilot") or run_dir.name),
        summary=summary, metadata=dict(metadata), scenario=sc,
        t_s=t_s, pos_m=pos_m, euler_rad=c(lambda s: s["euler_rad"], "euler_rad"), ref_pos_m=ref_pos_m,
        deviation_m=c(lambda s: s["deviation_m"], "deviation_m"),
        lam=c(lambda s: s["blend"]["lambda"], "blend.lambda"),
        d_max_m=c(lambda s: s["blend"]["d_max_m"], "blend.d_max_m"),
        pilot_roll_rad=c(lambda s: s["pilot"]["roll_rad"], "pilot.roll_rad"),
        pilot_pitch_rad=c(lambda s: s["pilot"]["pitch_rad"], "pilot.pitch_rad"),
        pilot_omega_khz=c(lambda s: s["pilot"]["omega_khz"], "pilot.omega_khz"),
        mi_roll_rad=c(lambda s: s["mi"]["roll_rad"], "mi.roll_rad"),
        mi_pitch_rad=c(lambda s: s["mi"]["pitch_rad"], "mi.pitch_rad"),
        mi_omega_khz=c(lambda s: s["mi"]["omega_khz"], "mi.omega_khz"),
        omega_khz=c(lambda s: s["omega_khz"], "omega_khz"),
        tau_nm=c(lambda s: s["tau_nm"], "tau_nm"),
        rti_ms=c(lambda s: s["solver"]["total_ms"], "solver.total_ms"),
        clearance_m=clearance_m,
        collided=c(lambda s: s["collided"], "collided", bool),
    )


def _default_labels(runs: Sequence[RunData]) -> list[str]:
    """Pilot names; made unique with the scenario, then the directory, then a run number."""
    candidates = [
        [r.pilot for r in runs],
        [f"{r.pilot} · {r.scenario_name}" for r in runs],
        [f"{r.pilot} · {r.run_dir.name}" for r in runs],
    ]
    for labels in candidates:
        if len(set(labels)) == len(labels):
            return labels
    return [f"{r.pilot} #{i + 1}" for i, r in enumerate(runs)]


def _color(i: int) -> str:
    return _COLORS[i % len(_COLORS)]


def _new_figure(width_in: float, height_in: float) -> Figure:
    fig = Figure(figsize=(width_in, height_in), layout="constrained")
    FigureCanvasAgg(fig)  # attach an Agg canvas: no pyplot, no global backend
    return fig


# ----------------------------------------------------------------------------- Fig 3


@dataclass(frozen=True)
class _Scene:
    """What Fig 3 draws around the trajectories: reference (m, 3), start and goal (3,), obstacles, r (m)."""

    reference_m: np.ndarray
    start_m: np.ndarray
    goal_m: np.ndarray
    obstacles: tuple[Obstacle, ...]
    tube_radius_m: float


def _scenes(runs: Sequence[RunData]) -> list[_Scene]:
    """One scene per distinct (world, reference, duration, r); the logged reference for unresolved runs."""
    scenes: list[_Scene] = []
    seen: list[tuple] = []
    for r in runs:
        sc = r.scenario
        if sc is None:
            # unresolved: the reference as flown, ending where the log ends
            scenes.append(_Scene(np.asarray(r.ref_pos_m), np.asarray(r.pos_m[0]), np.asarray(r.ref_pos_m[-1]), (),
                                 r.tube_radius_m))
            continue
        key = (sc.world, sc.reference, sc.duration_s, r.tube_radius_m)
        if key in seen:
            continue
        seen.append(key)
        # the planned reference over the whole scenario, also for a run cut short with --steps
        n = max(2, int(math.ceil(sc.duration_s / 0.02)) + 1)
        t = np.linspace(0.0, sc.duration_s, n)
        scenes.append(_Scene(sc.reference.position_m(t), np.asarray(sc.start_pos_m, float),
                             sc.reference.position_m(sc.duration_s), sc.world.obstacles, r.tube_radius_m))
    return scenes


def _cylinder_faces(c: Cylinder, n: int = 32) -> list[np.ndarray]:
    a = np.linspace(0.0, 2.0 * math.pi, n + 1)
    x = c.center_xy_m[0] + c.radius_m * np.cos(a)
    y = c.center_xy_m[1] + c.radius_m * np.sin(a)
    faces = [np.array([[x[i], y[i], c.z_min_m], [x[i + 1], y[i + 1], c.z_min_m],
                       [x[i + 1], y[i + 1], c.z_max_m], [x[i], y[i], c.z_max_m]]) for i in range(n)]
    for z in (c.z_min_m, c.z_max_m):
        faces.append(np.column_stack([x[:-1], y[:-1], np.full(n, z)]))
    return faces


def _box_faces(b: Box) -> list[np.ndarray]:
    (x0, y0, z0), (x1, y1, z1) = b.min_m, b.max_m
    v = np.array([[x0, y0, z0], [x1, y0, z0], [x1, y1, z0], [x0, y1, z0],
                  [x0, y0, z1], [x1, y0, z1], [x1, y1, z1], [x0, y1, z1]])
    quads = ((0, 1, 2, 3), (4, 5, 6, 7), (0, 1, 5, 4), (2, 3, 7, 6), (1, 2, 6, 5), (0, 3, 7, 4))
    return [v[list(q)] for q in quads]


def _obstacle_bounds(ob: Obstacle) -> np.ndarray:
    """Axis-aligned bounds (2, 3): min row, max row, m."""
    if isinstance(ob, Cylinder):
        cx, cy = ob.center_xy_m
        return np.array([[cx - ob.radius_m, cy - ob.radius_m, ob.z_min_m],
                         [cx + ob.radius_m, cy + ob.radius_m, ob.z_max_m]])
    return np.array([ob.min_m, ob.max_m])


def _tube_surface(path_m: np.ndarray, radius_m: float, n_around: int = 20,
                  max_rings: int = 150) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A tube of ``radius_m`` around the polyline ``path_m`` (m, 3): X, Y, Z of shape (rings, n_around + 1)."""
    p = np.asarray(path_m, float)
    if len(p) > max_rings:
        p = p[np.unique(np.linspace(0, len(p) - 1, max_rings).astype(int))]
    tangent = np.gradient(p, axis=0) if len(p) > 1 else np.array([[1.0, 0.0, 0.0]])
    norm = np.linalg.norm(tangent, axis=1)
    # Where the path stands still (a hover reference) carry the last direction on.
    last = np.array([1.0, 0.0, 0.0])
    for i in range(len(tangent)):
        if norm[i] > 1e-12:
            last = tangent[i] / norm[i]
        tangent[i] = last
    up = np.array([0.0, 0.0, 1.0])
    n1 = np.cross(tangent, up)
    vertical = np.linalg.norm(n1, axis=1) < 1e-9
    n1[vertical] = np.cross(tangent[vertical], np.array([1.0, 0.0, 0.0]))
    n1 /= np.linalg.norm(n1, axis=1, keepdims=True)
    n2 = np.cross(tangent, n1)
    a = np.linspace(0.0, 2.0 * math.pi, n_around + 1)
    ring = np.cos(a)[None, :, None] * n1[:, None, :] + np.sin(a)[None, :, None] * n2[:, None, :]
    pts = p[:, None, :] + radius_m * ring
    return pts[..., 0], pts[..., 1], pts[..., 2]


def _band_path_xy(path_m: np.ndarray, radius_m: float, n_arc: int = 12, max_points: int = 300) -> MplPath:
    """The x-y footprint of tube B: every point within ``radius_m`` (m) of the path's x-y projection.

    ``path_m`` (m, >= 2 or 3 columns; only x, y used).  Built as one compound path
    of counter-clockwise capsules, one per segment (a disc for a point): under
    matplotlib's non-zero fill rule their union fills once, so a path that laps
    itself (a helix seen from above) or turns tighter than r leaves no holes,
    which offset curves would not guarantee.
    """
    p = np.asarray(path_m, float)[:, :2]
    if len(p) > max_points:
        p = p[np.unique(np.linspace(0, len(p) - 1, max_points).astype(int))]
    keep = np.concatenate([[True], np.linalg.norm(np.diff(p, axis=0), axis=1) > 1e-9])
    p = p[keep]  # a vertical or hovering stretch projects to one point: no zero-length segments
    half = np.linspace(-0.5 * math.pi, 0.5 * math.pi, n_arc + 1)
    verts, codes = [], []

    def ring(pts: np.ndarray) -> None:
        verts.extend(pts)
        verts.append(pts[0])
        codes.extend([MplPath.MOVETO] + [MplPath.LINETO] * (len(pts) - 1) + [MplPath.CLOSEPOLY])

    if len(p) == 1:
        a = np.linspace(0.0, 2.0 * math.pi, 2 * n_arc, endpoint=False)
        ring(p[0] + radius_m * np.column_stack([np.cos(a), np.sin(a)]))
    for p0, p1 in zip(p[:-1], p[1:]):
        phi = math.atan2(p1[1] - p0[1], p1[0] - p0[0])
        a1 = phi + half            # cap around the end point, right side to left side
        a0 = phi + math.pi + half  # cap around the start point, left side back to right side
        ring(np.vstack([p1 + radius_m * np.column_stack([np.cos(a1), np.sin(a1)]),
                        p0 + radius_m * np.column_stack([np.cos(a0), np.sin(a0)])]))
    return MplPath(np.array(verts), codes)


def _footprint_patch(ob: Obstacle, **kw: Any) -> Patch:
    """An obstacle's x-y footprint: a Circle for a cylinder, a Rectangle for a box (m)."""
    if isinstance(ob, Cylinder):
        return Circle(ob.center_xy_m, ob.radius_m, **kw)
    (x0, y0, _), (x1, y1, _) = ob.min_m, ob.max_m
    return Rectangle((x0, y0), x1 - x0, y1 - y0, **kw)


def _z_range_m(ob: Obstacle) -> tuple[float, float]:
    if isinstance(ob, Cylinder):
        return ob.z_min_m, ob.z_max_m
    return ob.min_m[2], ob.max_m[2]


def _draw_paths(ax, axp, runs: Sequence[RunData]) -> tuple[list[Any], list[np.ndarray]]:
    """Fig 3's paths, in 3-D (``ax``) and plan view (``axp``), with a cross where a run collided; returns
    the legend handles and the points the axes must show."""
    points = []
    handles: list[Any] = []
    for i, r in enumerate(runs):
        (line,) = ax.plot(r.pos_m[:, 0], r.pos_m[:, 1], r.pos_m[:, 2], color=_color(i), lw=1.6,
                          label=r.label, gid=f"trajectory:{i}", zorder=4)
        axp.plot(r.pos_m[:, 0], r.pos_m[:, 1], color=_color(i), lw=1.4, gid=f"trajectory-xy:{i}", zorder=4)
        handles.append(line)
        points.append(r.pos_m)
        hit = np.flatnonzero(r.collided)
        if hit.size:
            k = hit[0]
            ax.scatter([r.pos_m[k, 0]], [r.pos_m[k, 1]], [r.pos_m[k, 2]], marker="x", s=80, color=_color(i),
                       gid=f"collision:{i}", zorder=5)
            axp.plot([r.pos_m[k, 0]], [r.pos_m[k, 1]], "x", ms=10, mew=2, color=_color(i), gid=f"collision-xy:{i}",
                     zorder=5)
    return handles, points


def fig_trajectories(runs: Sequence[RunData], *, draw_tube: bool = True) -> Figure:
    """Fig 3: trajectories of ``runs`` in {I} (z up, m): a 3-D view and an x-y plan view.

    Left (``fig.axes[0]``), 3-D: the paths, the reference dashed, tube B, the
    start, the goal and the obstacles.  Right (``fig.axes[1]``), the plan view
    from above, equal aspect: the same paths and reference in x-y, tube B's
    footprint (the reference's x-y projection widened by r), the obstacles'
    footprints (cylinders as circles, boxes as rectangles; hatched and labelled
    with their z range when they lie wholly above or below the reference, e.g. an
    overhead beam the path passes under), the start and the goal.  In 3-D alone a
    gentle climb on an axis scaled for the obstacles reads as a flat ring.

    Artist gids, 3-D: ``trajectory:i`` (run i's Line3D, data = ``pos_m``),
    ``reference:j``, ``start:j``, ``goal:j``, ``tube:j`` (scene j: one per distinct
    scenario world/reference), ``obstacle:j:k`` (one Poly3DCollection per obstacle
    k of scene j), ``collision:i`` (a cross where run i collided).  Plan view: the
    same names with ``-xy`` (``trajectory-xy:i``, ``reference-xy:j``,
    ``start-xy:j``, ``goal-xy:j``, ``tube-xy:j`` a PathPatch, ``obstacle-xy:j:k`` a
    Circle or Rectangle, ``collision-xy:i``), and ``unresolved`` (a note) when some
    run's scenario was not found, so that a figure without obstacles says why.
    """
    fig = _new_figure(14.0, 7.0)
    gs = fig.add_gridspec(1, 2, width_ratios=(1.15, 1.0))
    ax = fig.add_subplot(gs[0], projection="3d")
    axp = fig.add_subplot(gs[1])
    # mplot3d sorts artists by depth per artist, not per pixel, so a tall obstacle
    # would hide the path passing in front of it: draw in a fixed order instead,
    # obstacles at the back, then the tube, the reference, the paths and the goal.
    ax.computed_zorder = False
    handles, points = _draw_paths(ax, axp, runs)
    any_obstacles = False
    any_hatched = False
    tube_radii = []
    scenes = _scenes(runs)
    for j, s in enumerate(scenes):
        ref = s.reference_m
        (ref_line,) = ax.plot(ref[:, 0], ref[:, 1], ref[:, 2], "k--", lw=1.0, gid=f"reference:{j}", zorder=3,
                              label="reference" if j == 0 else "_nolegend_")
        axp.plot(ref[:, 0], ref[:, 1], "k--", lw=1.0, gid=f"reference-xy:{j}", zorder=3)
        if j == 0:
            handles.append(ref_line)
        start = ax.scatter([s.start_m[0]], [s.start_m[1]], [s.start_m[2]], marker="o", s=70, color="limegreen",
                           edgecolors="k", depthshade=False, gid=f"start:{j}", zorder=6,
                           label="start" if j == 0 else "_nolegend_")
        goal = ax.scatter([s.goal_m[0]], [s.goal_m[1]], [s.goal_m[2]], marker="*", s=220, color="gold",
                          edgecolors="k", depthshade=False, gid=f"goal:{j}", zorder=6,
                          label="goal" if j == 0 else "_nolegend_")
        axp.plot([s.start_m[0]], [s.start_m[1]], "o", ms=8, color="limegreen", mec="k", gid=f"start-xy:{j}",
                 zorder=6)
        axp.plot([s.goal_m[0]], [s.goal_m[1]], "*", ms=15, color="gold", mec="k", gid=f"goal-xy:{j}", zorder=6)
        if j == 0:
            handles += [start, goal]
        points += [ref, s.start_m[None, :]]
        if draw_tube and s.tube_radius_m > 0:
            X, Y, Z = _tube_surface(ref, s.tube_radius_m)
            ax.plot_surface(X, Y, Z, color="0.5", alpha=0.12, linewidth=0, shade=False, gid=f"tube:{j}",
                            zorder=2)
            band = _band_path_xy(ref, s.tube_radius_m)
            axp.add_patch(PathPatch(band, facecolor="0.5", alpha=0.25, edgecolor="none", gid=f"tube-xy:{j}",
                                    zorder=2))
            points.append(np.column_stack([band.vertices, np.full(len(band.vertices), ref[0, 2])]))
            tube_radii.append(s.tube_radius_m)
        z_lo, z_hi = float(ref[:, 2].min()), float(ref[:, 2].max())
        for k, ob in enumerate(s.obstacles):
            faces = _cylinder_faces(ob) if isinstance(ob, Cylinder) else _box_faces(ob)
            pc = Poly3DCollection(faces, facecolor=_OBSTACLE_COLOR, edgecolor="none", alpha=0.3,
                                  gid=f"obstacle:{j}:{k}", zorder=1)
            ax.add_collection3d(pc)
            ob_lo, ob_hi = _z_range_m(ob)
            # An obstacle wholly above or below the reference (an overhead beam) is one the
            # path passes under or over: hatch its footprint and give its height, else
            # the plan view would show the path running through it.
            apart = ob_lo > z_hi or ob_hi < z_lo
            patch = _footprint_patch(ob, facecolor=_OBSTACLE_COLOR, alpha=0.2 if apart else 0.45,
                                     edgecolor=_OBSTACLE_COLOR, hatch="///" if apart else None,
                                     gid=f"obstacle-xy:{j}:{k}", zorder=1)
            axp.add_patch(patch)
            if apart:
                any_hatched = True
                lo, hi = _obstacle_bounds(ob)
                # at the footprint's bottom edge: its centre is where the path crosses a beam
                axp.text(0.5 * (lo[0] + hi[0]), lo[1] + 0.03, f"z {ob_lo:g}–{ob_hi:g} m", ha="center",
                         va="bottom", fontsize="x-small", color="k", zorder=7, gid=f"obstacle-z:{j}:{k}",
                         bbox=dict(boxstyle="round,pad=0.15", facecolor="white", alpha=0.7, edgecolor="none"))
            points.append(_obstacle_bounds(ob))
            any_obstacles = True
    if tube_radii:
        radii = ", ".join(f"{v:g}" for v in sorted(set(tube_radii)))
        handles.append(Patch(facecolor="0.5", alpha=0.3, label=f"tube B (r = {radii} m)"))
    if any_obstacles:
        handles.append(Patch(facecolor=_OBSTACLE_COLOR, alpha=0.5, label="obstacles"))
    if any_hatched:
        handles.append(Patch(facecolor=_OBSTACLE_COLOR, alpha=0.2, hatch="///", edgecolor=_OBSTACLE_COLOR,
                             label="obstacle above/below the reference"))
    unresolved = [r.label for r in runs if r.scenario is None]
    if unresolved:
        axp.text(0.02, 0.98, f"scenario not found for {', '.join(unresolved)}: obstacles not drawn",
                 transform=axp.transAxes, ha="left", va="top", fontsize="small", color="tab:red", gid="unresolved",
                 wrap=True)
    # Collections added with add_collection3d do not autoscale: set limits from
    # everything drawn, with equal scale on all axes (a helix must look round).
    allp = np.vstack(points)
    lo, hi = allp.min(axis=0) - 0.1, allp.max(axis=0) + 0.1
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_zlim(lo[2], hi[2])
    ax.set_box_aspect(tuple(np.maximum(hi - lo, 1e-3)))
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
    ax.set_title("Trajectories (frame {I}, z up)")
    ax.legend(handles=handles, loc="upper left", fontsize="small")
    axp.set_xlim(lo[0], hi[0])
    axp.set_ylim(lo[1], hi[1])
    axp.set_aspect("equal")
    axp.set_xlabel("x [m]")
    axp.set_ylabel("y [m]")
    axp.set_title("Plan view (from above)")
    axp.grid(True, alpha=0.3)
    return fig


# ----------------------------------------------------------------------------- Fig 4, 5, 6


def fig_inputs(runs: Sequence[RunData], *, omega_hover_khz: float | None = None) -> Figure:
    """Fig 4: pilot inputs (dashed) vs MI stage-1 commands (solid) over time (s).

    Three rows sharing the time axis: roll φ [deg], pitch θ [deg] (converted with
    ``np.degrees`` from the logged rad) and the mean of the four rotor speeds less
    the hover speed, Ω − Ω_hov [kHz] (the pilot's four are equal: its thrust
    command).  The deviation, not Ω itself, because the commands move by a few
    per cent around hover, and not labelled Ω̄, which is the upper bound in Fig 6.
    ``omega_hover_khz`` defaults to :class:`minmpc.model.QuadrotorParams`'s
    ``omega_hover_khz`` (the log does not record the vehicle parameters).  Line
    gids: ``pilot-roll:i``, ``mi-roll:i``, ``pilot-pitch:i``, ``mi-pitch:i``,
    ``pilot-omega:i``, ``mi-omega:i`` (the last two in kHz from hover).
    """
    hover = QuadrotorParams().omega_hover_khz if omega_hover_khz is None else float(omega_hover_khz)
    fig = _new_figure(9.0, 8.0)
    axes = fig.subplots(3, 1, sharex=True)
    rows = (
        ("roll", r"roll $\varphi$ [deg]", lambda r: np.degrees(r.pilot_roll_rad), lambda r: np.degrees(r.mi_roll_rad)),
        ("pitch", r"pitch $\theta$ [deg]", lambda r: np.degrees(r.pilot_pitch_rad),
         lambda r: np.degrees(r.mi_pitch_rad)),
        ("omega", "mean rotor speed from hover\n" + r"$\Omega - \Omega_\mathrm{hov}$ [kHz]",
         lambda r: r.pilot_omega_khz.mean(axis=1) - hover, lambda r: r.mi_omega_khz.mean(axis=1) - hover),
    )
    for ax, (key, ylabel, pilot_of, mi_of) in zip(axes, rows):
        for i, r in enumerate(runs):
            ax.plot(r.t_s, pilot_of(r), "--", color=_color(i), lw=1.0, alpha=0.8, label=f"{r.label}: pilot",
                    gid=f"pilot-{key}:{i}")
            ax.plot(r.t_s, mi_of(r), "-", color=_color(i), lw=1.4, label=f"{r.label}: MI", gid=f"mi-{key}:{i}")
        ax.set_ylabel(ylabel)
        ax.grid(True, alpha=0.3)
    # Deviations of a few 1e-4 kHz: a common power of ten above the axis instead of 0.00015-style ticks.
    axes[2].ticklabel_format(axis="y", style="sci", scilimits=(-2, 3), useMathText=True)
    axes[2].axhline(0.0, color="k", lw=0.8, gid="omega-hover")
    axes[2].text(0.995, 0.03, rf"$\Omega_\mathrm{{hov}}$ = {hover:.4g} kHz", transform=axes[2].transAxes,
                 ha="right", va="bottom", fontsize="small", gid="omega-hover-label")
    axes[0].legend(loc="upper right", fontsize="small", ncol=max(1, len(runs)))
    axes[0].set_title("Pilot inputs vs mixed-initiative commands")
    axes[-1].set_xlabel("t [s]")
    return fig


def fig_distance_lambda(runs: Sequence[RunData]) -> Figure:
    """Fig 5: left, ``deviation_m`` [m] over t [s] with r dashed; right, λ [-] over t [s].

    Line gids: ``deviation:i`` (data = the logged ``deviation_m``), ``lambda:i``
    (= ``blend.lambda``), ``tube-radius:j`` (horizontal line at each distinct r).
    """
    fig = _new_figure(11.0, 4.2)
    ax_d, ax_l = fig.subplots(1, 2)
    for i, r in enumerate(runs):
        ax_d.plot(r.t_s, r.deviation_m, color=_color(i), lw=1.4, label=r.label, gid=f"deviation:{i}")
        ax_l.plot(r.t_s, r.lam, color=_color(i), lw=1.4, label=r.label, gid=f"lambda:{i}")
    for j, radius in enumerate(sorted({r.tube_radius_m for r in runs})):
        ax_d.axhline(radius, color="k", ls="--", lw=1.0, label=f"r = {radius:g} m", gid=f"tube-radius:{j}")
    ax_d.set_xlabel("t [s]")
    ax_d.set_ylabel(r"distance to reference $\|p - p^r\|$ [m]")
    # Head room above the higher of r and the data, so the legend never sits on the r line.
    top = max([r.tube_radius_m for r in runs] + [float(np.max(r.deviation_m)) for r in runs])
    ax_d.set_ylim(0.0, 1.3 * top if top > 0 else 1.0)
    ax_d.legend(fontsize="small", loc="upper right", ncol=2)
    ax_d.grid(True, alpha=0.3)
    ax_l.set_xlabel("t [s]")
    ax_l.set_ylabel(r"healthiness index $\lambda$ [-]")
    ax_l.set_ylim(0.0, 1.02)
    ax_l.legend(fontsize="small")
    ax_l.grid(True, alpha=0.3)
    return fig


def fig_rotor_speeds(runs: Sequence[RunData], *, params: QuadrotorParams | None = None) -> Figure:
    """Fig 6: per rotor k (one row each), the speed Ω_k [kHz] and the applied torque τ_k [N·m] over t [s].

    Left column: Ω_k with the bounds Ω̲ (``omega_min_khz``) and Ω̄
    (``omega_max_khz``) dashed; right column: τ_k with ±``tau_max_nm`` dashed
    (the input set U of eq 9).  The bounds come from ``params``, by default
    :class:`minmpc.model.QuadrotorParams` (Table II; the log does not record the
    vehicle parameters).  The y axes span the admissible sets, so the figure
    shows how far from its limits each rotor ran.  Line gids: ``omega:i:k``
    (run i, rotor k = 0..3, data = ``omega_khz[:, k]``), ``omega-max:k``,
    ``omega-min:k``, ``tau:i:k`` (data = ``tau_nm[:, k]``), ``tau-max:k``,
    ``tau-min:k``.  ``fig.axes`` is row-major: Ω_1, τ_1, Ω_2, τ_2, ...
    """
    q = QuadrotorParams() if params is None else params
    w_lo, w_hi, tau_max = q.omega_min_khz, q.omega_max_khz, q.tau_max_nm
    fig = _new_figure(11.0, 8.5)
    axes = fig.subplots(4, 2, sharex=True)
    for k in range(4):
        ax_w, ax_t = axes[k]
        for i, r in enumerate(runs):
            ax_w.plot(r.t_s, r.omega_khz[:, k], color=_color(i), lw=1.2, label=r.label, gid=f"omega:{i}:{k}")
            ax_t.plot(r.t_s, r.tau_nm[:, k], color=_color(i), lw=1.2, label=r.label, gid=f"tau:{i}:{k}")
        ax_w.axhline(w_hi, color="k", ls="--", lw=1.0, label=rf"$\bar\Omega$ = {w_hi:g} kHz", gid=f"omega-max:{k}")
        ax_w.axhline(w_lo, color="0.4", ls="--", lw=1.0, label=rf"$\underline{{\Omega}}$ = {w_lo:g} kHz",
                     gid=f"omega-min:{k}")
        ax_t.axhline(tau_max, color="k", ls="--", lw=1.0, label=rf"$\pm\bar\tau$ = ±{tau_max:g} N·m",
                     gid=f"tau-max:{k}")
        ax_t.axhline(-tau_max, color="k", ls="--", lw=1.0, gid=f"tau-min:{k}")
        # a margin of 8 % of the admissible range: bound lines off the frame, room for the legend
        pad_w, pad_t = 0.08 * (w_hi - w_lo), 0.08 * 2.0 * tau_max
        ax_w.set_ylim(w_lo - pad_w, w_hi + pad_w)
        ax_t.set_ylim(-tau_max - pad_t, tau_max + pad_t)
        ax_w.set_ylabel(rf"$\Omega_{k + 1}$ [kHz]")
        ax_t.set_ylabel(rf"$\tau_{k + 1}$ [N·m]")
        for ax in (ax_w, ax_t):
            ax.grid(True, alpha=0.3)
    axes[0, 0].set_title("rotor speeds")
    axes[0, 1].set_title("applied rotor torques")
    for ax in axes[-1]:
        ax.set_xlabel("t [s]")
    axes[0, 0].legend(fontsize="small", loc="best", ncol=2)
    axes[0, 1].legend(fontsize="small", loc="best", ncol=2)
    return fig


# ----------------------------------------------------------------------------- trend

# Skill metrics the summary's ``skill`` section may carry (see minmpc.summary), in
# drawing order, with axis labels; other numeric keys are drawn after them.
SKILL_METRICS = {
    "time_inside_tube_fraction": "time inside tube [fraction]",
    "lambda_mean": r"mean $\lambda$ [-]",
    "takeover_count": "takeovers [count]",
    "takeover_time_s": "time taken over [s]",
    "takeover_longest_s": "longest takeover [s]",
    "input_smoothness_radps": "attitude input rate RMS [rad/s]",
    "thrust_rate_rms_khzps": "thrust input rate RMS [kHz/s]",
    "tracking_rms_m": "RMS deviation [m]",
    "rms_deviation_m": "RMS deviation [m]",
    "tracking_max_m": "max deviation [m]",
}
# ``skill`` keys that are not per-run measurements worth a trend: the takeover
# threshold is a constant, the time inside the tube in seconds repeats the fraction.
SKILL_IGNORED = frozenset({"takeover_lambda", "time_inside_tube_s"})
# Without a ``skill`` section: summary figures (dotted path into the summary) and labels.
FALLBACK_METRICS = {
    "lambda_mean": r"mean $\lambda$ [-]",
    "max_deviation_m": "max deviation [m]",
    "pilot_metrics.rms_deviation_m": "RMS deviation [m]",
    "fraction_outside_tube": "outside tube [fraction]",
}
_UNIT_SUFFIXES = (("_radps", "rad/s"), ("_khzps", "kHz/s"), ("_mps", "m/s"), ("_khz", "kHz"), ("_rad", "rad"),
                  ("_nm", "N·m"), ("_ms", "ms"), ("_m", "m"), ("_s", "s"), ("_fraction", "fraction"))


def _number(v: Any) -> float | None:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        return None
    return float(v)


def _lookup(summary: Mapping[str, Any], dotted: str) -> float | None:
    v: Any = summary
    for part in dotted.split("."):
        if not isinstance(v, Mapping) or part not in v:
            return None
        v = v[part]
    return _number(v)


def _generic_label(key: str) -> str:
    for suffix, unit in _UNIT_SUFFIXES:
        if key.endswith(suffix):
            return f"{key.removesuffix(suffix).replace('_', ' ')} [{unit}]"
    return f"{key.replace('_', ' ')} [-]"


def trend_metrics(runs: Sequence[RunData]) -> list[tuple[str, str]]:
    """The (summary path, axis label) pairs the trend draws.

    If any run's summary has a ``skill`` section: its numeric keys but
    :data:`SKILL_IGNORED` (known ones in :data:`SKILL_METRICS` order, then others
    sorted), as ``skill.KEY``; otherwise
    :data:`FALLBACK_METRICS`.
    """
    skills = [r.summary.get("skill") for r in runs]
    skills = [s for s in skills if isinstance(s, Mapping)]
    if not skills:
        return list(FALLBACK_METRICS.items())
    keys = {k for s in skills for k, v in s.items() if _number(v) is not None} - SKILL_IGNORED
    known = [k for k in SKILL_METRICS if k in keys]
    other = sorted(keys - set(SKILL_METRICS))
    return [(f"skill.{k}", SKILL_METRICS[k]) for k in known] + [(f"skill.{k}", _generic_label(k)) for k in other]


def _pilot_groups(runs: Sequence[RunData]) -> dict[str, list[int]]:
    groups: dict[str, list[int]] = {}
    for i, r in enumerate(runs):
        groups.setdefault(r.pilot, []).append(i)
    return groups


def has_trend(runs: Sequence[RunData]) -> bool:
    """True if some pilot flew two or more of ``runs`` (then :func:`write_report` draws the trend)."""
    return any(len(ix) >= 2 for ix in _pilot_groups(runs).values())


def fig_trend(runs: Sequence[RunData]) -> Figure:
    """Per-run skill metrics over the run order, one line per pilot (summary ``pilot``).

    x is the run number of that pilot, 1..k, in the order of ``runs`` (the
    command-line order: give flights oldest first).  One panel per metric of
    :func:`trend_metrics`; a metric a run lacks is NaN (a gap).  Line gids:
    ``trend:PATH:PILOT`` (e.g. ``trend:skill.lambda_mean:novice``).
    """
    metrics = trend_metrics(runs)
    groups = _pilot_groups(runs)
    ncol = min(3, len(metrics))
    nrow = int(math.ceil(len(metrics) / ncol))
    fig = _new_figure(4.0 * ncol, 3.2 * nrow)
    axes = np.atleast_1d(fig.subplots(nrow, ncol, squeeze=False)).ravel()
    for ax, (path, ylabel) in zip(axes, metrics):
        for g, (pilot, idx) in enumerate(groups.items()):
            x = np.arange(1, len(idx) + 1, dtype=float)
            y = np.array([_lookup(runs[i].summary, path) for i in idx], dtype=float)  # None -> nan
            ax.plot(x, y, "o-", color=_color(g), label=pilot, gid=f"trend:{path}:{pilot}")
        ax.set_ylabel(ylabel)
        ax.set_xlabel("run of this pilot [#]")
        ax.xaxis.get_major_locator().set_params(integer=True)
        ax.grid(True, alpha=0.3)
    for ax in axes[len(metrics):]:
        ax.set_visible(False)
    axes[0].legend(fontsize="small")
    fig.suptitle("Pilot trend over runs")
    return fig


# ----------------------------------------------------------------------------- table


def _fmt(v: Any, spec: str) -> str:
    x = _number(v)
    return "–" if x is None else format(x, spec)


def summary_table(runs: Sequence[RunData]) -> list[tuple[str, list[str]]]:
    """Rows (name with unit, one formatted cell per run) of the summary figures.

    Formats: deviations and clearances ``.3f`` m, fractions as percent ``.1f``,
    λ ``.3f``, rotor speeds ``.4f`` kHz, torques ``.4f`` N·m, RTI times ``.2f`` ms.
    """
    def row(name: str, get: Callable[[Mapping[str, Any]], str]) -> tuple[str, list[str]]:
        return name, [get(r.summary) for r in runs]

    def clearance(s: Mapping[str, Any]) -> str:
        v = _number(s.get("min_obstacle_clearance_m"))
        if v is None:
            return "–"
        return "no obstacles" if v >= NO_OBSTACLES_CLEARANCE_M else f"{v:.3f}"

    return [
        ("run", [r.label for r in runs]),
        ("directory", [str(r.run_dir) for r in runs]),
        row("scenario", lambda s: str(s.get("scenario", "–"))),
        row("pilot", lambda s: str(s.get("pilot", "–"))),
        row("mode", lambda s: str(s.get("mode", "–"))),
        row("blend", lambda s: "yes" if s.get("blend") else "no"),
        row("steps", lambda s: str(s.get("steps", "–"))),
        row("duration [s]", lambda s: _fmt(s.get("duration_s"), ".2f")),
        row("tube radius r [m]", lambda s: _fmt(s.get("tube_radius_m"), ".3f")),
        row("max deviation [m]", lambda s: _fmt(s.get("max_deviation_m"), ".3f")),
        row("outside tube [%]", lambda s: _fmt(100.0 * s["fraction_outside_tube"], ".1f")
            if _number(s.get("fraction_outside_tube")) is not None else "–"),
        row("λ mean [-]", lambda s: _fmt(s.get("lambda_mean"), ".3f")),
        row("λ min [-]", lambda s: _fmt(s.get("lambda_min"), ".3f")),
        row("rotor speed max [kHz]", lambda s: _fmt(s.get("rotor_speed_max_khz"), ".4f")),
        row("|τ| max [N·m]", lambda s: _fmt(s.get("torque_abs_max_nm"), ".4f")),
        row("RTI median [ms]", lambda s: _fmt(_lookup(s, "rti_ms.median"), ".2f")),
        row("RTI p99 [ms]", lambda s: _fmt(_lookup(s, "rti_ms.p99"), ".2f")),
        row("min obstacle clearance [m]", clearance),
        row("collided", lambda s: "yes" if s.get("collided") else "no"),
        row("outcome", lambda s: str(s.get("outcome", "–"))),
    ]


# ----------------------------------------------------------------------------- report


def _save_png(fig: Figure, path: Path) -> Path:
    fig.savefig(path, format="png", dpi=_DPI)
    data = path.read_bytes()[:8]
    if data != _PNG_MAGIC:  # pragma: no cover - would be a matplotlib bug
        raise RuntimeError(f"{path}: matplotlib wrote no PNG")
    return path


def _html(title: str, table: list[tuple[str, list[str]]], figures: list[tuple[str, Path]], notes: list[str]) -> str:
    e = html.escape
    head = "".join(f"<th>{e(c)}</th>" for c in table[0][1])
    body = "\n".join("<tr><th>{}</th>{}</tr>".format(e(name), "".join(f"<td>{e(c)}</td>" for c in cells))
                     for name, cells in table[1:])
    figs = []
    for key, path in figures:
        b64 = base64.b64encode(path.read_bytes()).decode("ascii")
        figs.append(f'<figure id="{e(key)}"><img src="data:image/png;base64,{b64}" alt="{e(path.name)}">'
                    f"<figcaption>{e(CAPTIONS[key])} <small>({e(path.name)})</small></figcaption></figure>")
    note_html = "".join(f"<li>{e(n)}</li>" for n in notes)
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>{e(title)}</title>
<style>
body {{ font-family: sans-serif; margin: 2em; max-width: 1200px; }}
table {{ border-collapse: collapse; margin: 1em 0; }}
th, td {{ border: 1px solid #bbb; padding: 0.25em 0.6em; text-align: right; }}
tr > th:first-child {{ text-align: left; }}
figure {{ margin: 2em 0; }} img {{ max-width: 100%; }}
figcaption {{ color: #333; }}
</style></head>
<body>
<h1>{e(title)}</h1>
<p>Frame {{I}}: z up, metres; time in s; rotor speeds in kHz; torques in N·m.</p>
<ul>{note_html}</ul>
<h2>Summary</h2>
<table>
<tr><th>run</th>{head}</tr>
{body}
</table>
<h2>Figures</h2>
{chr(10).join(figs)}
</body></html>
"""


def _markdown(title: str, table: list[tuple[str, list[str]]], figures: list[tuple[str, Path]],
              notes: list[str]) -> str:
    def cell(s: str) -> str:
        return s.replace("|", "\\|")

    lines = [f"# {title}", "", "Frame {I}: z up, metres; time in s; rotor speeds in kHz; torques in N·m.", ""]
    lines += [f"* {n}" for n in notes] + [""]
    lines += ["## Summary", "", "| run | " + " | ".join(cell(c) for c in table[0][1]) + " |",
              "|---|" + "---:|" * len(table[0][1])]
    lines += ["| " + cell(name) + " | " + " | ".join(cell(c) for c in cells) + " |" for name, cells in table[1:]]
    lines += ["", "## Figures", ""]
    for key, path in figures:
        lines += [f"![{path.stem}]({path.name})", "", f"*{CAPTIONS[key]}*", ""]
    return "\n".join(lines)


def write_report(run_dirs: Sequence[Path | str], out_dir: Path | str | None = None,
                 labels: Sequence[str] | None = None, fmt: str = "html",
                 scenario: str | Path | None = None) -> Path:
    """Draw the figures of ``run_dirs`` into ``out_dir`` and write ``report.html`` or ``report.md``.

    ``out_dir`` defaults to ``run_dirs[0]/report`` (created if missing).
    ``labels``: legend names, one per run (default: pilot names, made unique).
    ``fmt``: ``"html"`` (self-contained, PNGs embedded as base64) or ``"md"``
    (PNGs referenced by relative name).  ``scenario``: a built-in name or TOML path
    overriding every log's scenario name.  Returns the report file's path; raises
    :class:`ReportError` on bad input.
    """
    if fmt not in ("html", "md"):
        raise ReportError(f"unknown report format {fmt!r} (html or md)")
    dirs = [Path(d) for d in run_dirs]
    if not dirs:
        raise ReportError("no run directory given")
    if labels is not None and len(labels) != len(dirs):
        raise ReportError(f"{len(labels)} labels for {len(dirs)} run directories: give one --label per run")
    runs = [load_run(d, scenario=scenario) for d in dirs]
    names = list(labels) if labels is not None else _default_labels(runs)
    runs = [r.with_label(n) for r, n in zip(runs, names)]

    if out_dir is None:
        out = runs[0].run_dir / "report"
    else:
        out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ReportError(f"{out}: cannot create the output directory ({exc})") from exc

    builders: list[tuple[str, Callable[[Sequence[RunData]], Figure]]] = [
        ("trajectories", fig_trajectories), ("inputs", fig_inputs),
        ("distance_lambda", fig_distance_lambda), ("rotor_speeds", fig_rotor_speeds)]
    if has_trend(runs):
        builders.append(("trend", fig_trend))
    figures: list[tuple[str, Path]] = []
    for key, build in builders:
        fig = build(runs)
        figures.append((key, _save_png(fig, out / FIGURE_FILES[key])))

    notes = [f"{r.label}: {r.run_dir} ({r.n_steps} steps, scenario "
             f"{r.scenario_name or '?'}{'' if r.scenario is not None else ' - not resolved: no obstacles drawn'})"
             for r in runs]
    notes.append(f"generated {datetime.now(timezone.utc).isoformat(timespec='seconds')}")
    title = "minmpc report: " + ", ".join(r.label for r in runs)
    table = summary_table(runs)
    if fmt == "html":
        path = out / "report.html"
        path.write_text(_html(title, table, figures, notes), encoding="utf-8")
    else:
        path = out / "report.md"
        path.write_text(_markdown(title, table, figures, notes), encoding="utf-8")
    log.info("report of %d run(s) written to %s", len(runs), path)
    return path


def report_after_run(out_dir: Path) -> Path | None:
    """The report of one finished run, into ``out_dir/report``; None (and a warning) if it fails.

    Meant for the end of ``minmpc scenario run``: a plotting problem must not turn
    a successful run into a failed command, so every ``Exception`` is logged, not raised.
    """
    try:
        return write_report([Path(out_dir)], Path(out_dir) / "report")
    except Exception as exc:  # noqa: BLE001 - see docstring
        log.warning("no report for %s: %s: %s", out_dir, type(exc).__name__, exc)
        return None


# ----------------------------------------------------------------------------- CLI


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="minmpc report",
        description="Draw the paper's Figs 3-6 (trajectories among obstacles with the reference, tube B, start "
                    "and goal, in 3-D and from above; pilot inputs vs MI commands; distance to the reference with "
                    "r and λ; rotor speeds and torques with their bounds), a pilot trend when several runs of "
                    "one pilot are given, and a summary table, from run directories written by 'minmpc scenario "
                    "run NAME --out DIR'. Several runs are overlaid. Units: positions m (frame {I}, z up), time "
                    "s, angles deg in the plots (rad in the log), rotor speeds kHz, torques N·m, solver times ms.",
        epilog="Exit codes: 0 report written, 2 bad input (missing directory, no or unreadable log.mcap, a "
               "cut run without summary). Example: minmpc report runs/novice runs/experienced --label novice "
               "experienced --out runs/compare")
    p.add_argument("dirs", nargs="+", metavar="DIR",
                   help="run directory holding log.mcap (and summary.json), or a .mcap file")
    p.add_argument("--out", default=None,
                   help="output directory for the PNGs and the report (default: FIRST_DIR/report)")
    p.add_argument("--label", nargs="+", action="extend", default=None, metavar="NAME",
                   help="legend name of each run, one per DIR in order (default: the summary's pilot names, "
                        "made unique with scenario or directory names)")
    p.add_argument("--format", choices=("html", "md"), default="html",
                   help="html: one self-contained report.html with the PNGs embedded (default); "
                        "md: report.md referencing the PNGs by relative name")
    p.add_argument("--scenario", default=None,
                   help="scenario (built-in name or TOML file) to draw obstacles and reference from, instead of "
                        "the one each log records (its scenario_path, else its scenario name)")
    p.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv for debug)")
    return p


def main(argv: list[str] | None = None) -> int:
    """``minmpc report DIR [DIR ...]``; returns the exit code (0 written, 2 bad input)."""
    args = build_parser().parse_args(argv)
    from minmpc.logsetup import configure

    configure(args.verbose)
    try:
        path = write_report(args.dirs, args.out, labels=args.label, fmt=args.format, scenario=args.scenario)
    except ReportError as exc:
        print(f"minmpc report: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    print(f"wrote {path}")
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
