"""Reading a run directory for the report: its steps, summary and scenario (:func:`load_run`).

A *run directory* is what ``minmpc scenario run NAME --out DIR`` writes: ``DIR/log.mcap`` and
``DIR/summary.json``.  The scenario (obstacles, full reference, start, goal) comes from the path the
run recorded, else the logged name as a built-in scenario, a path, or a TOML file of that name beside
the run or in the working directory, and is accepted only if its reference and obstacle clearances
reproduce the logged ones.  Frames and units as :mod:`minmpc.model`: {I} z up, metres, seconds.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import tomllib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from minmpc.proto.logschema import NO_OBSTACLES_CLEARANCE_M
from minmpc.sim.scenario import Scenario, ScenarioError, builtin_scenario, list_builtin_scenarios, load_scenario, \
    resolve_scenario


log = logging.getLogger("minmpc.report")  # (the report's logger, as before the split)

__all__ = ["ReportError", "RunData", "load_run"]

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
