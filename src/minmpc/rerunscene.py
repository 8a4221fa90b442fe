"""The Rerun recording's common parts: the lazy ``rerun`` import, the vehicle's geometry, the tube's
wireframe, the recording's set-up and blueprint, the trails.  :mod:`minmpc.rerunrec` describes the
recording; :mod:`minmpc.rerunlog` writes one from a run log, :mod:`minmpc.rerunlive` from live telemetry.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

from minmpc.model import QuadrotorParams


log = logging.getLogger("minmpc.rerunrec")  # (one logger for the Rerun tools, as before the split)


APPLICATION_ID = "minmpc"
TIMELINE = "sim_time"
"""The timeline every temporal entity is on: simulation time, a duration in ns (shown in s)."""
STEP_TIMELINE = "step"
PIP_INSTALL = 'pip install "minmpc[rerun]"'
"""How to get the optional dependency (the extra pulls ``rerun-sdk``)."""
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
