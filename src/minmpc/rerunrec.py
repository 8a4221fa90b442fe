"""``minmpc rerun``: a flight as a `Rerun <https://rerun.io>`_ recording (``.rrd`` file).

Optional: needs the Rerun SDK (``pip install "minmpc[rerun]"``, i.e. ``rerun-sdk``),
imported lazily; without it every entry point raises :class:`RerunUnavailable`
(an :class:`ImportError` whose message carries the pip command) and the command
exits with code 2.  Nothing here spawns a viewer or opens a network connection
for Rerun: the recording streams into a file sink (``RecordingStream.save``);
open the result with ``rerun FILE.rrd``.

Two sources:

* **from a log** (:func:`convert_log`, ``minmpc rerun --from-log DIR``): a run
  directory written by ``minmpc scenario run NAME --out DIR`` (or its
  ``log.mcap``), read with :func:`minmpc.report.load_run` (steps and summary
  from the MCAP log, ``summary.json`` additions, the scenario resolved from the
  log's metadata and verified against the logged reference and clearances);
* **live** (:class:`LiveRecorder`, :func:`record_live`, ``minmpc rerun --live``):
  a running service's Zenoh telemetry (``minmpc/<vehicle>/telemetry/{state,
  reference,prediction,blend}``), joined as an independent peer with the same
  loopback-only configuration as ``minmpc telemetry`` (the shipped peer config
  without its listen endpoint: multicast and gossip scouting off, explicit
  ``tcp/127.0.0.1:PORT`` connect endpoints; never ``zenoh.scout``), each payload
  decoded and validated with :func:`minmpc.proto.telemetry.decode`, until
  SIGINT/SIGTERM or ``--duration-s``.

Entities (frame {I} of :mod:`minmpc.model`: z up, metres; ``world`` is declared
``RIGHT_HAND_Z_UP``).  [L] = live only, [F] = from a log only, [S] = only when
the log's scenario resolves and matches (see :func:`minmpc.report.load_run`;
otherwise a warning and no obstacles):

* ``world/vehicle``: a Transform3D per step, translation ``pos_m``, rotation the
  quaternion of ``euler_rad`` (ZYX, body FLU -> {I}, :func:`quaternion_xyzw`);
  static body axes (TransformAxes3D, 0.15 m);
* ``world/vehicle/body``, ``world/vehicle/body/rotors``: static, in the body
  frame: the two arms (plus configuration, ``arm_m``) and rotors 1-4 at +x, +y,
  -x, -y; ``world/vehicle/sphere`` [F, S]: the collision sphere (``vehicle_radius_m``);
* ``world/trajectory/NNNNN``: the trail, line-strip blocks of :data:`TRAIL_BLOCK`
  segments; at any time t the blocks show the path flown up to t (plain
  latest-at, no blueprint needed);
* ``world/reference``: [F] the whole logged reference ``ref_pos_m`` (one static
  line strip); [L] the reference horizon (N+1 points) per step;
  ``world/reference/now``: the reference point pʳ(t) per step;
* ``world/prediction`` [L]: the MI controller's predicted positions (N+1) per step;
* ``world/tube`` [F]: a static wireframe of the tube B of radius r (summary
  ``tube_radius_m``) about the logged reference (:func:`tube_wireframe`);
  ``world/tube/now`` [F]: the ball of radius r about pʳ(t) per step;
* ``world/obstacles/I`` [F, S]: static Cylinders3D / Boxes3D; ``world/arena``
  [F, S] (wireframe box), ``world/goal`` [F, S] (the reference at ``duration_s``);
* ``plots/lambda``: the healthiness index λ (1 = pilot, 0 = task) [-];
  ``plots/deviation_m``: ‖p − pʳ‖ [m] (live: state vs reference stage 0 of the
  same step); ``plots/tube_radius_m`` [F]: r [m] (a flat line, first and last
  step); ``plots/omega_khz/I``: rotor speeds Ω_I [kHz], I = 1..4 as in the paper;
* ``summary`` [F]: the run summary as a static Markdown document.

Timelines: ``sim_time`` (a duration, the step time ``t_s`` rounded to the
nanosecond) on every temporal entity; live recordings also carry ``step``
(sequence, the controller step index) and Rerun's ``log_time`` (wall clock at
logging), from-log recordings neither (the log's data has no wall clock worth
keeping).  A default blueprint (3-D view of ``world``, plots of λ, deviation vs r
and Ω, ``sim_time`` selected) is stored in the file.

Precision: Rerun stores positions, quaternions and radii as float32 (the
log's float64 values rounded to nearest: relative error <= 2**-24 ~ 6e-8) and
scalars as float64 (exact).

Cost: a from-log conversion sends the per-step data column-wise (one
``send_columns`` per entity and per trail block); the trail stores about
:data:`TRAIL_BLOCK` / 2 points per vertex, so a log longer than
:data:`MAX_TRAIL_VERTICES` steps gets a trail of every k-th position (always
ending at the last one).  A synthetic 40,000-step log converts in about 3 s
(2 s of it reading the MCAP log) into 12 MB.  Live, every state sample adds a
trail vertex; the decoding validates every payload (``prediction`` and
``reference`` about 1.6 ms each, see :mod:`minmpc.dashboard`), which the
recorder does on its own thread, never on Zenoh's.
"""

from __future__ import annotations

import argparse
import collections
import json
import logging
import math
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

from minmpc.model import QuadrotorParams
from minmpc.proto.telemetry import (
    DEFAULT_ENDPOINT,
    TelemetrySchemaError,
    decode,
    parse_telemetry_key,
    telemetry_key,
    validate_vehicle,
)
from minmpc.signals import stop_on_signals

log = logging.getLogger(__name__)

__all__ = [
    "APPLICATION_ID", "DEFAULT_ENDPOINT", "LIVE_TOPICS", "MAX_TRAIL_VERTICES", "PIP_INSTALL", "TIMELINE",
    "TRAIL_BLOCK", "LiveRecorder", "RerunInputError", "RerunUnavailable",
    "build_parser", "convert_log", "default_out", "import_rerun", "main", "quaternion_xyzw", "record_live",
    "tube_wireframe",
]

EXIT_OK = 0
EXIT_FAILED = 1
EXIT_BAD_INPUT = 2

APPLICATION_ID = "minmpc"
TIMELINE = "sim_time"
"""The timeline every temporal entity is on: simulation time, a duration in ns (shown in s)."""
STEP_TIMELINE = "step"
PIP_INSTALL = 'pip install "minmpc[rerun]"'
"""How to get the optional dependency (the extra pulls ``rerun-sdk``)."""
"""The service's Zenoh listen endpoint in the shipped config (as ``minmpc telemetry``)."""
LIVE_TOPICS: tuple[str, ...] = ("state", "reference", "prediction", "blend")
"""Telemetry topics a live recording subscribes to."""
TRAIL_BLOCK = 64
"""Segments per trail block entity (``world/trajectory/NNNNN``)."""
MAX_TRAIL_VERTICES = 20_000
"""A from-log trail keeps at most about this many vertices (every k-th step beyond)."""
MAX_QUEUE = 8192
"""Live samples buffered between two drains at most (4 topics x 67 steps/s is ~270/s)."""
DEFAULT_POLL_S = 0.05

# Colours (RGBA): the report's novice blue for the flown path, its purple for obstacles.
_C_VEHICLE = (31, 119, 180, 255)
_C_REFERENCE = (40, 40, 40, 255)
_C_REFERENCE_NOW = (0, 0, 0, 255)
_C_TUBE = (120, 120, 120, 110)
_C_TUBE_NOW = (120, 120, 120, 60)
_C_PREDICTION = (255, 127, 14, 255)
_C_OBSTACLE = (142, 68, 173, 150)
_C_ARENA = (160, 160, 160, 255)
_C_GOAL = (214, 39, 40, 255)
_C_ROTORS = ((214, 39, 40, 255), (44, 160, 44, 255), (90, 90, 90, 255), (90, 90, 90, 255))  # 1 front red, 2 left green
_C_SERIES = {"lambda": (44, 160, 44, 255), "deviation_m": (31, 119, 180, 255), "tube_radius_m": (0, 0, 0, 255)}
_C_OMEGA = ((31, 119, 180, 255), (255, 127, 14, 255), (44, 160, 44, 255), (214, 39, 40, 255))

_DEDUP_M = 1e-6  # reference points closer than this are one point for the tube's geometry


class RerunUnavailable(ImportError):
    """The optional Rerun SDK is missing (or too old); the message says how to install it."""


class RerunInputError(ValueError):
    """Bad input: a missing or unreadable run directory, a bad output path, option or endpoint."""


# ----------------------------------------------------------------------------- rerun import


def import_rerun() -> ModuleType:
    """The ``rerun`` module, imported on first use; :class:`RerunUnavailable` if missing or too old.

    Needs the time/column API of rerun-sdk 0.23 or newer (``set_time(duration=)``,
    ``TimeColumn(duration=)``, ``Scalars``); tested with 0.41.
    """
    try:
        import rerun as rr
    except ImportError as exc:
        raise RerunUnavailable(
            f"the Rerun SDK is not installed ({exc}); install it with: {PIP_INSTALL}  "
            f"(or: pip install \"rerun-sdk>=0.23\")") from exc
    if not all(hasattr(rr, name) for name in ("RecordingStream", "TimeColumn", "Scalars", "Transform3D")):
        raise RerunUnavailable(
            f"rerun-sdk {getattr(rr, '__version__', '?')} is too old (needs 0.23 or newer); upgrade with: "
            f"pip install -U \"rerun-sdk>=0.23\" (or {PIP_INSTALL})")
    return rr


# ----------------------------------------------------------------------------- geometry


def quaternion_xyzw(euler_rad: np.ndarray | Sequence[float]) -> np.ndarray:
    """Unit quaternions (x, y, z, w) of ZYX Euler angles (φ, θ, ψ), shape (..., 3) -> (..., 4).

    The rotation is ``R = Rz(ψ) Ry(θ) Rx(φ)`` of :func:`minmpc.model.rotation_body_to_inertial`
    (body FLU -> inertial {I}), i.e. ``q = qz(ψ) ⊗ qy(θ) ⊗ qx(φ)``.
    """
    e = np.asarray(euler_rad, dtype=float)
    if e.shape[-1:] != (3,):
        raise ValueError(f"euler_rad must have shape (..., 3), got {e.shape}")
    cr, sr = np.cos(e[..., 0] / 2), np.sin(e[..., 0] / 2)
    cp, sp = np.cos(e[..., 1] / 2), np.sin(e[..., 1] / 2)
    cy, sy = np.cos(e[..., 2] / 2), np.sin(e[..., 2] / 2)
    return np.stack([sr * cp * cy - cr * sp * sy,
                     cr * sp * cy + sr * cp * sy,
                     cr * cp * sy - sr * sp * cy,
                     cr * cp * cy + sr * sp * sy], axis=-1)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _perpendicular(t: np.ndarray) -> np.ndarray:
    """A unit vector perpendicular to the unit vector ``t``."""
    axis = np.eye(3)[int(np.argmin(np.abs(t)))]
    return _unit(np.cross(t, axis))


def _circle(center: np.ndarray, u: np.ndarray, v: np.ndarray, radius: float, segments: int) -> np.ndarray:
    a = np.linspace(0.0, 2.0 * math.pi, segments + 1)
    return center + radius * (np.cos(a)[:, None] * u + np.sin(a)[:, None] * v)


def tube_wireframe(path_m: np.ndarray, radius_m: float, *, rings: int = 200, longitudinal: int = 8,
                   ring_segments: int = 32, max_points: int = 2000) -> list[np.ndarray]:
    """Line strips drawing the tube of radius ``radius_m`` (m) about the polyline ``path_m`` (n, 3), frame {I}.

    The path is resampled uniformly by arc length (spacing about r/2, at most
    ``max_points`` points; consecutive points closer than 1 µm count as one); a
    rotation-minimizing frame (parallel transport of a normal) is carried along
    it.  Returned: ``longitudinal`` lines at distance r, then circles of radius r
    perpendicular to the path every ~2r of arc length (at most ``rings``, always
    at both ends), each ``ring_segments`` segments.  A path shorter than 1 µm (a
    hover) gives the ball of radius r as three great circles.  Every vertex lies
    at distance r from a point of the polyline.
    """
    p = np.asarray(path_m, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) == 0 or not np.all(np.isfinite(p)):
        raise ValueError(f"path_m must be finite points of shape (n, 3), n >= 1; got shape {p.shape}")
    r = float(radius_m)
    if not (math.isfinite(r) and r > 0):
        raise ValueError(f"radius_m must be a finite number > 0, got {radius_m!r}")
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    length = float(s[-1])
    if length < _DEDUP_M:
        e = np.eye(3)
        return [_circle(p[0], e[i], e[(i + 1) % 3], r, ring_segments) for i in range(3)]
    _, first = np.unique(s, return_index=True)  # drop exact repeats: np.interp wants increasing abscissae
    s, p = s[first], p[first]
    m = int(min(max(math.ceil(length / (0.5 * r)) + 1, 2), max_points))
    u = np.linspace(0.0, length, m)
    q = np.stack([np.interp(u, s, p[:, k]) for k in range(3)], axis=1)
    tangents = np.gradient(q, axis=0)
    normals = np.empty_like(q)
    t_prev = None
    for i in range(m):
        n_t = np.linalg.norm(tangents[i])
        tangents[i] = tangents[i] / n_t if n_t > 1e-12 else (t_prev if t_prev is not None else np.array([1.0, 0, 0]))
        t_prev = tangents[i]
        if i == 0:
            normals[0] = _perpendicular(tangents[0])
            continue
        n = normals[i - 1] - np.dot(normals[i - 1], tangents[i]) * tangents[i]
        n_n = np.linalg.norm(n)
        normals[i] = n / n_n if n_n > 1e-9 else _perpendicular(tangents[i])
    binormals = np.cross(tangents, normals)
    strips: list[np.ndarray] = []
    for a in np.linspace(0.0, 2.0 * math.pi, longitudinal, endpoint=False):
        strips.append(q + r * (math.cos(a) * normals + math.sin(a) * binormals))
    n_rings = int(min(max(math.ceil(length / (2.0 * r)) + 1, 2), rings))
    for i in np.unique(np.rint(np.linspace(0, m - 1, n_rings)).astype(int)):
        strips.append(_circle(q[i], normals[i], binormals[i], r, ring_segments))
    return strips


def _nanos(t_s: np.ndarray) -> np.ndarray:
    """Seconds -> integer nanoseconds, rounded to nearest (Rerun's own float-array path truncates)."""
    return np.rint(np.asarray(t_s, dtype=float) * 1e9).astype(np.int64)


def _time_column(rr: ModuleType, t_s: np.ndarray) -> Any:
    return rr.TimeColumn(TIMELINE, duration=_nanos(t_s).astype("timedelta64[ns]"))


# ----------------------------------------------------------------------------- recording set-up


def _prepare_out(out: Path | str) -> Path:
    path = Path(out)
    if path.is_dir():
        raise RerunInputError(f"{path}: is a directory; --out names the .rrd file to write")
    if path.suffix != ".rrd":
        log.warning("%s: Rerun recordings are usually named *.rrd", path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise RerunInputError(f"{path.parent}: cannot create the output directory ({exc})") from exc
    return path


def _blueprint(rr: ModuleType, *, tube: bool) -> Any | None:
    """The default layout stored in the file; None (and a debug line) if this SDK's blueprint API differs."""
    try:
        import rerun.blueprint as rrb

        dev_contents = ["/plots/deviation_m", "/plots/tube_radius_m"] if tube else ["/plots/deviation_m"]
        return rrb.Blueprint(
            rrb.Horizontal(
                rrb.Spatial3DView(origin="/world", name="flight (frame {I}, z up, m)"),
                rrb.Vertical(
                    rrb.TimeSeriesView(origin="/plots/lambda", name="λ (1 = pilot, 0 = task)"),
                    rrb.TimeSeriesView(origin="/plots", contents=dev_contents,
                                       name="deviation ‖p − pʳ‖ vs r [m]"),
                    rrb.TimeSeriesView(origin="/plots/omega_khz", name="rotor speeds Ω [kHz]"),
                ),
                column_shares=[3, 2],
            ),
            rrb.TimePanel(timeline=TIMELINE),
        )
    except Exception as exc:  # noqa: BLE001 - a layout is a nicety; the data matter
        log.debug("no default blueprint (%s: %s)", type(exc).__name__, exc)
        return None


def _open_recording(rr: ModuleType, out: Path, name: str, *, tube: bool, log_time: bool) -> Any:
    """A recording stream (not the global one) saving to ``out``; no viewer, no network."""
    rec = rr.RecordingStream(APPLICATION_ID)
    if not log_time and hasattr(rec, "set_log_time_enabled"):
        rec.set_log_time_enabled(False)
    try:
        rec.save(out, default_blueprint=_blueprint(rr, tube=tube))
    except Exception as exc:  # noqa: BLE001 - the sink reports I/O problems with its own types
        raise RerunInputError(f"{out}: cannot write the recording ({type(exc).__name__}: {exc})") from exc
    if hasattr(rec, "send_recording_name"):
        rec.send_recording_name(name)
    return rec


def _close_recording(rec: Any) -> None:
    rec.flush()
    rec.disconnect()


def _log_vehicle_statics(rr: ModuleType, rec: Any, params: QuadrotorParams = QuadrotorParams(),
                         sphere_radius_m: float | None = None) -> None:
    """The world's axes convention, the vehicle's body geometry and the plot styles (all static)."""
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    if hasattr(rr, "TransformAxes3D"):
        rec.log("world/vehicle", rr.TransformAxes3D(0.15), static=True)
    arm = params.arm_m
    rotors = np.array([[arm, 0, 0], [0, arm, 0], [-arm, 0, 0], [0, -arm, 0]])
    rec.log("world/vehicle/body", rr.LineStrips3D([rotors[[0, 2]], rotors[[1, 3]]], radii=0.012,
                                                  colors=[(60, 60, 60, 255)]), static=True)
    rec.log("world/vehicle/body/rotors", rr.Points3D(rotors, radii=0.05, colors=list(_C_ROTORS),
                                                     labels=["1", "2", "3", "4"]), static=True)
    if sphere_radius_m:
        rec.log("world/vehicle/sphere", rr.Ellipsoids3D(half_sizes=[[sphere_radius_m] * 3],
                                                         colors=[(31, 119, 180, 60)],
                                                         fill_mode=rr.components.FillMode.MajorWireframe),
                static=True)
    rec.log("plots/lambda", rr.SeriesLines(names="λ", colors=[_C_SERIES["lambda"]]), static=True)
    rec.log("plots/deviation_m", rr.SeriesLines(names="‖p − pʳ‖ [m]", colors=[_C_SERIES["deviation_m"]]),
            static=True)
    for i in range(4):
        rec.log(f"plots/omega_khz/{i + 1}", rr.SeriesLines(names=f"Ω{i + 1} [kHz]", colors=[_C_OMEGA[i]]),
                static=True)


TRAJECTORY = "world/trajectory"


def _trail_block_path(j: int) -> str:
    return f"{TRAJECTORY}/{j:05d}"


def _log_trail_style(rr: ModuleType, rec: Any, j: int) -> None:
    rec.log(_trail_block_path(j), rr.LineStrips3D.from_fields(radii=rr.Radius.ui_points(2.0), colors=[_C_VEHICLE]),
            static=True)


class _Trail:
    """The flown path as blocks of line strips (``world/trajectory/NNNNN``), fed one vertex at a time.

    Block j holds vertices j·B .. (j+1)·B (consecutive blocks share one); each new
    vertex re-logs its block's strip so far at the current time.  With latest-at
    semantics, at any time t the viewer shows every finished block whole and the
    current one up to t: the path flown so far, in about B/2 stored points per vertex.
    :func:`_send_trail` writes the same rows column-wise for a whole log.
    """

    def __init__(self, rr: ModuleType, rec: Any, block: int = TRAIL_BLOCK) -> None:
        self._rr, self._rec, self._block = rr, rec, block
        self._index = 0
        self._vertices: list[np.ndarray] = []

    def add(self, p: np.ndarray) -> None:
        """Append a vertex; log it at the recording's current time (set by the caller)."""
        self._vertices.append(np.asarray(p, dtype=float))
        if len(self._vertices) == 2:
            _log_trail_style(self._rr, self._rec, self._index)
        if len(self._vertices) >= 2:
            self._rec.log(_trail_block_path(self._index), self._rr.LineStrips3D([np.array(self._vertices)]))
        if len(self._vertices) == self._block + 1:
            self._index += 1
            self._vertices = [self._vertices[-1]]


def _send_trail(rr: ModuleType, rec: Any, t_s: np.ndarray, pos_m: np.ndarray, block: int = TRAIL_BLOCK) -> None:
    """The rows :class:`_Trail` would log for the vertices ``pos_m`` at times ``t_s``, one call per block."""
    n = len(pos_m)
    for j, start in enumerate(range(0, n - 1, block)):
        ks = np.arange(start + 1, min(start + block, n - 1) + 1)
        _log_trail_style(rr, rec, j)
        rec.send_columns(_trail_block_path(j), indexes=[_time_column(rr, t_s[ks])],
                         columns=rr.LineStrips3D.columns(strips=[pos_m[start:k + 1] for k in ks]))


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


# ----------------------------------------------------------------------------- live


class LiveRecorder:
    """A live recording of one vehicle's Zenoh telemetry into an ``.rrd`` file (context manager).

    Opens the recording (file sink at ``out``), a Zenoh peer session from
    :func:`minmpc.service.telemetry.load_zenoh_config` with no listen endpoint and
    ``connect`` as the connect endpoints (loopback only unless ``allow_remote``;
    multicast scouting refused), and one subscriber per topic of
    :data:`LIVE_TOPICS`.  The Zenoh callback only copies the payload into a bounded
    queue (``max_queue``; when full the oldest sample is dropped and counted in
    :attr:`overflows`); :meth:`drain` decodes and logs what arrived, :meth:`run`
    drains until a duration, a stop event or a predicate.  :meth:`close` (idempotent)
    undeclares the subscribers, closes the session, drains the rest and closes the
    file.

    Counters (per topic): :attr:`received` samples, :attr:`recorded` samples decoded
    and logged, :attr:`errors` undecodable ones (the last reason in :attr:`last_error`).

    Raises :class:`RerunUnavailable` without the SDK, :class:`RerunInputError` for a
    bad vehicle id, endpoint or output path, and ``zenoh.ZError`` if no session opens.
    """

    def __init__(self, out: Path | str, connect: Sequence[str] = (DEFAULT_ENDPOINT,), vehicle: str = "quad1", *,
                 allow_remote: bool = False, max_queue: int = MAX_QUEUE,
                 clock: Callable[[], float] = time.monotonic) -> None:
        rr = import_rerun()
        import zenoh

        from minmpc.service.telemetry import load_zenoh_config

        endpoints = [connect] if isinstance(connect, str) else list(connect)
        if not endpoints:
            raise RerunInputError("no Zenoh endpoint to connect to")
        try:
            self.vehicle = validate_vehicle(vehicle)
            conf = load_zenoh_config(None, [], endpoints, allow_remote=allow_remote)
        except ValueError as exc:
            raise RerunInputError(str(exc)) from exc
        self.path = _prepare_out(out)
        self.endpoints = tuple(endpoints)
        self._rr = rr
        self._clock = clock
        self._lock = threading.Lock()
        self._queue: collections.deque[tuple[str, bytes]] = collections.deque()
        self._max_queue = max_queue
        self.overflows = 0
        self.received = dict.fromkeys(LIVE_TOPICS, 0)
        self.recorded = dict.fromkeys(LIVE_TOPICS, 0)
        self.errors = dict.fromkeys(LIVE_TOPICS, 0)
        self.last_error = ""
        self._closed = False
        self._last_state: tuple[int, float, np.ndarray] | None = None
        self._last_ref: tuple[int, np.ndarray] | None = None
        self._deviation_step: int | None = None
        self._subs: list[Any] = []
        self._session: Any = None
        self._rec = _open_recording(rr, self.path, f"live {self.vehicle} via {', '.join(self.endpoints)}",
                                    tube=False, log_time=True)
        self._trail = _Trail(rr, self._rec)
        try:
            _log_vehicle_statics(rr, self._rec)
            self._session = zenoh.open(conf)
            for topic in LIVE_TOPICS:
                self._subs.append(self._session.declare_subscriber(telemetry_key(self.vehicle, topic),
                                                                   self._on_sample))
        except BaseException:
            self.close()
            raise
        log.info("recording %s telemetry (%s) via %s into %s", self.vehicle, ", ".join(LIVE_TOPICS),
                 ", ".join(self.endpoints), self.path)

    # -- context manager
    def __enter__(self) -> LiveRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def closed(self) -> bool:
        return self._closed

    # -- Zenoh thread
    def _on_sample(self, sample: Any) -> None:
        # Runs on a Zenoh thread: no decoding, no logging, nothing that can block.
        try:
            item = (str(sample.key_expr), sample.payload.to_bytes())
        except Exception:  # noqa: BLE001 - never raise into Zenoh
            item = ("", b"")
        with self._lock:
            if len(self._queue) >= self._max_queue:
                self._queue.popleft()
                self.overflows += 1
            self._queue.append(item)

    # -- recorder thread
    def drain(self) -> int:
        """Decode and log the queued samples; returns how many there were."""
        with self._lock:
            items = list(self._queue)
            self._queue.clear()
        for key, data in items:
            try:
                _, topic = parse_telemetry_key(key)
            except ValueError as exc:
                log.debug("ignoring a sample on %r: %s", key, exc)
                continue
            if topic not in self.received:
                continue
            self.received[topic] += 1
            try:
                msg = decode(topic, data)
            except TelemetrySchemaError as exc:
                self.errors[topic] += 1
                self.last_error = str(exc)
                if self.errors[topic] == 1:
                    log.warning("undecodable %s sample (further ones counted): %s", topic, exc)
                continue
            self._log(topic, msg)
            self.recorded[topic] += 1
        return len(items)

    def _set_time(self, t_s: float, step: int) -> None:
        self._rec.set_time(TIMELINE, duration=np.timedelta64(int(_nanos(t_s)), "ns"))
        self._rec.set_time(STEP_TIMELINE, sequence=int(step))

    def _log(self, topic: str, msg: Mapping[str, Any]) -> None:
        rr, rec = self._rr, self._rec
        t_s, step = float(msg["t_s"]), int(msg["step"])
        self._set_time(t_s, step)
        if topic == "state":
            pos = np.asarray(msg["pos_m"], dtype=float)
            rec.log("world/vehicle", rr.Transform3D(translation=pos,
                                                    quaternion=rr.Quaternion(xyzw=quaternion_xyzw(msg["euler_rad"]))))
            for i, w in enumerate(msg["omega_khz"]):
                rec.log(f"plots/omega_khz/{i + 1}", rr.Scalars(float(w)))
            self._trail.add(pos)
            self._last_state = (step, t_s, pos)
        elif topic == "reference":
            pts = np.asarray(msg["pos_m"], dtype=float)
            rec.log("world/reference", rr.LineStrips3D([pts], radii=rr.Radius.ui_points(1.5), colors=[_C_REFERENCE]))
            rec.log("world/reference/now", rr.Points3D(pts[:1], radii=0.03, colors=[_C_REFERENCE_NOW]))
            self._last_ref = (step, pts[0])
        elif topic == "prediction":
            pts = np.asarray(msg["pos_m"], dtype=float)
            rec.log("world/prediction", rr.LineStrips3D([pts], radii=rr.Radius.ui_points(1.5),
                                                        colors=[_C_PREDICTION]))
        elif topic == "blend":
            rec.log("plots/lambda", rr.Scalars(float(msg["lambda"])))
        if topic in ("state", "reference"):
            self._pair_deviation()

    def _pair_deviation(self) -> None:
        """‖p − pʳ₀‖ once per step, when the newest state and reference are of the same step."""
        if self._last_state is None or self._last_ref is None:
            return
        step, t_s, pos = self._last_state
        if self._last_ref[0] != step or self._deviation_step == step:
            return
        self._deviation_step = step
        self._set_time(t_s, step)
        self._rec.log("plots/deviation_m", self._rr.Scalars(float(np.linalg.norm(pos - self._last_ref[1]))))

    def run(self, duration_s: float | None = None, *, stop: threading.Event | None = None,
            until: Callable[[], bool] | None = None, poll_s: float = DEFAULT_POLL_S) -> None:
        """Drain every ``poll_s`` (s) until ``duration_s`` (s of the wall clock) has passed, ``stop`` is
        set or ``until()`` is true (checked after each drain); None: no such limit."""
        stop = stop if stop is not None else threading.Event()
        deadline = None if duration_s is None else self._clock() + float(duration_s)
        while True:
            self.drain()
            if stop.is_set() or (until is not None and until()):
                return
            left = poll_s if deadline is None else min(poll_s, deadline - self._clock())
            if left <= 0:
                self.drain()
                return
            stop.wait(left)

    def close(self) -> None:
        """Undeclare, close the session, log what is left and close the file (idempotent)."""
        if self._closed:
            return
        self._closed = True
        for sub in self._subs:
            try:
                sub.undeclare()
            except Exception as exc:  # noqa: BLE001
                log.debug("undeclaring a subscriber: %s", exc)
        self._subs = []
        if self._session is not None:
            try:
                self._session.close()
            except Exception as exc:  # noqa: BLE001
                log.debug("closing the Zenoh session: %s", exc)
            self._session = None
        try:
            self.drain()
        finally:
            _close_recording(self._rec)
        log.info("%s: recorded %s (errors %s, overflows %d)", self.path, self.recorded, self.errors, self.overflows)


def record_live(out: Path | str, *, connect: Sequence[str] = (DEFAULT_ENDPOINT,), vehicle: str = "quad1",
                duration_s: float | None = None, stop: threading.Event | None = None,
                allow_remote: bool = False) -> dict[str, int]:
    """Record ``vehicle``'s telemetry into ``out`` until ``duration_s`` (s) or ``stop``; returns the
    recorded samples per topic.  Exceptions as :class:`LiveRecorder`."""
    if duration_s is not None and not (math.isfinite(duration_s) and duration_s > 0):
        raise RerunInputError(f"duration must be a positive number of seconds, got {duration_s!r}")
    with LiveRecorder(out, connect, vehicle, allow_remote=allow_remote) as rec:
        rec.run(duration_s, stop=stop)
    return dict(rec.recorded)


# ----------------------------------------------------------------------------- CLI


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="minmpc rerun",
        description="Write a flight as a Rerun recording (.rrd; open it with 'rerun FILE.rrd'; no viewer is "
                    "started, no network is used for Rerun). --from-log DIR converts a run directory written by "
                    "'minmpc scenario run NAME --out DIR': the vehicle's pose and trail, the logged reference, the "
                    "tube B of radius r around it, the scenario's obstacles and arena, and time series of λ, the "
                    "deviation ‖p − pʳ‖ and the rotor speeds. --live records a running service's Zenoh "
                    "telemetry (state, reference horizon, MI prediction, λ) until Ctrl-C or --duration-s. Units: "
                    "positions m in frame {I} (z up), time s on the 'sim_time' timeline, rotor speeds kHz, "
                    "λ in [0, 1]. "
                    f"Needs the optional Rerun SDK: {PIP_INSTALL}.",
        epilog="Exit codes: 0 written; 1 live: no Zenoh session, or no telemetry recorded; 2 bad input (missing "
               "run directory or log, a cut run without summary, bad option or endpoint, Rerun SDK missing). "
               "Examples: minmpc rerun --from-log runs/novice; "
               "minmpc rerun --live --connect tcp/127.0.0.1:7447 --vehicle quad1 --out live.rrd --duration-s 60")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--from-log", metavar="DIR", default=None,
                     help="run directory holding log.mcap (and summary.json), or a .mcap file")
    src.add_argument("--live", action="store_true", help="record a running service's Zenoh telemetry")
    p.add_argument("--out", default=None, metavar="FILE.rrd",
                   help="recording to write (overwritten; parent folders created); default with --from-log: "
                        "DIR/rerun/run.rrd; required with --live")
    p.add_argument("--scenario", default=None,
                   help="--from-log: scenario (built-in name or TOML file) to draw obstacles from instead of the "
                        "name in the log's metadata")
    p.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                   help=f"--live: Zenoh endpoint of the service (default {DEFAULT_ENDPOINT}, the shipped config's "
                        "listen endpoint; repeatable; loopback only unless --allow-remote)")
    p.add_argument("--vehicle", default="quad1", help="--live: vehicle id, the <vehicle> key chunk (default quad1)")
    p.add_argument("--duration-s", type=float, default=None, metavar="S",
                   help="--live: stop after this many seconds of wall-clock time (default: until Ctrl-C)")
    p.add_argument("--allow-remote", action="store_true", help="--live: allow non-loopback endpoints")
    p.add_argument("-v", "--verbose", action="count", default=0, help="more log output on stderr (-vv debug)")
    return p


def _fail(msg: str, code: int) -> int:
    print(f"minmpc rerun: {msg}", file=sys.stderr)
    return code


def main(argv: list[str] | None = None) -> int:
    """``minmpc rerun --from-log DIR | --live ...``; returns the exit code (0 written, 1 failed, 2 bad input)."""
    args = build_parser().parse_args(argv)
    from minmpc.logsetup import configure

    configure(args.verbose)
    try:
        import_rerun()
    except RerunUnavailable as exc:
        return _fail(str(exc), EXIT_BAD_INPUT)
    if args.from_log is not None:
        for opt in ("connect", "duration_s"):
            if getattr(args, opt) is not None:
                return _fail(f"--{opt.replace('_', '-')} applies to --live only", EXIT_BAD_INPUT)
        try:
            path = convert_log(args.from_log, args.out, scenario=args.scenario)
        except RerunInputError as exc:
            return _fail(str(exc), EXIT_BAD_INPUT)
        print(f"wrote {path}")
        return EXIT_OK

    if args.scenario is not None:
        return _fail("--scenario applies to --from-log only", EXIT_BAD_INPUT)
    if args.out is None:
        return _fail("--live needs --out FILE.rrd", EXIT_BAD_INPUT)
    if args.duration_s is not None and not (math.isfinite(args.duration_s) and args.duration_s > 0):
        return _fail(f"--duration-s must be a positive number of seconds, got {args.duration_s:g}", EXIT_BAD_INPUT)
    import zenoh

    endpoints = args.connect or [DEFAULT_ENDPOINT]
    stop = threading.Event()
    with stop_on_signals(stop):
        try:
            recorder = LiveRecorder(args.out, endpoints, args.vehicle, allow_remote=args.allow_remote)
        except RerunInputError as exc:
            return _fail(str(exc), EXIT_BAD_INPUT)
        except zenoh.ZError as exc:
            return _fail(f"cannot open a Zenoh session to {', '.join(endpoints)}: {exc}", EXIT_FAILED)
        with recorder:
            recorder.run(args.duration_s, stop=stop)
    total = sum(recorder.recorded.values())
    print(f"wrote {recorder.path}: " + ", ".join(f"{t} {n}" for t, n in recorder.recorded.items()))
    if not total:
        return _fail(f"no telemetry on minmpc/{recorder.vehicle}/telemetry/{{{','.join(LIVE_TOPICS)}}} via "
                     f"{', '.join(endpoints)} (is the service running, with Zenoh listening there?)", EXIT_FAILED)
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
