"""The engine of ``minmpc sweep``: a grid of runs over arenas, pilots, N_b, safety modes and solver delays.

:class:`SweepSpec` is the grid and where it runs, :func:`scenario_variant` /
:func:`variant_toml` one point's scenario, :func:`run_point` flies one point
(in process or as real-time SITL) and :func:`run_sweep` runs them all on a
local process pool or a Dask cluster, then writes the outputs.  The outputs
(``sweep.csv``, ``sweep.json``, Fig. 7, the grid figure, their columns and
the targets) live in :mod:`minmpc.sweepout`, re-exported here; the command
line, whose help (:data:`minmpc.sweepcli.DESCRIPTION`) documents the grid
for the user (point folders, back ends, reproducibility, exit codes), in
:mod:`minmpc.sweepcli`.
"""

from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import enum
import ipaddress
import json
import logging
import math
import multiprocessing
import os
import time
import uuid
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from minmpc.adversary import is_adversary_name
from minmpc.model import ROTOR_FACTORS
from minmpc.ocp import OcpSettings
from minmpc.pilot import PILOT_PROFILES
from minmpc.safety import SAFETY_MODES
# The outputs, written by run_sweep and re-exported under their old names (tests/test_grid.py imports
# fig_grid from here).  sweepout imports nothing of this module, so this is no import cycle.
from minmpc.sweepout import (CSV_COLUMNS, TARGET_DEVIATION_OVER_R, TARGET_FRACTION_OUTSIDE, fig_grid,
                             fig_solve_times, write_outputs)

log = logging.getLogger(__name__)

__all__ = [
    "DEFAULT_NB", "DEFAULT_PILOTS", "DEFAULT_SCENARIO", "HORIZON_N", "TIMING_KEYS", "CSV_COLUMNS",
    "PointOutcome", "PointResult", "PointTask", "SweepError", "SweepResult", "SweepSpec",
    "POINT_MODES", "TARGET_DEVIATION_OVER_R", "TARGET_FRACTION_OUTSIDE",
    "comparable_summary", "fig_grid", "fig_solve_times", "point_dir_name", "run_point", "run_sweep",
    "scenario_variant", "variant_toml", "write_outputs",
]

DEFAULT_SCENARIO = "helix-novice"
DEFAULT_NB: tuple[int, ...] = (1, 5, 10, 20, 30, 40, 50)
DEFAULT_PILOTS: tuple[str, ...] = ("novice", "experienced")
HORIZON_N: int = OcpSettings().horizon_steps
"""Prediction horizon N of the MI controller (50); the paper requires N_b ≤ N."""

TIMING_KEYS: frozenset[str] = frozenset({"rti_ms", "prep_ms", "feedback_ms", "realtime_factor"})
"""Summary fields measured on the wall clock; every other field is deterministic when deadline_s = ∞."""

LOOPBACK_NAMES = frozenset({"localhost"})
SCHEDULER_SCHEMES = ("tcp", "tls")
DASK_CONNECT_TIMEOUT_S = 10.0
"""How long to wait for the Dask scheduler before reporting it unreachable, s."""


class SweepError(RuntimeError):
    """A sweep (or one of its points) could not run; the message names the point or the cluster."""


class PointOutcome(enum.Enum):
    """How one grid point ended: the run's own outcome, or FAILED when it raised (no summary)."""

    COMPLETED = "completed"
    COLLISION = "collision"
    INTERRUPTED = "interrupted"
    FAILED = "failed"


MAX_INJECTED_DELAY_MS = 1000.0

POINT_MODES = ("inproc", "sitl-realtime")


def point_dir_name(pilot: str, nb: int, delay_ms: float = 0.0, mode: str = "inproc", arena: str = "",
                   safety_mode: str | None = None) -> str:
    """Run folder of one grid point inside the sweep directory, e.g. ``novice-nb10``,
    ``eight-climb/bang-bang@3-nb10-tube-delay20ms-sitl`` (arena folder and safety mode only when given)."""
    name = f"{pilot}-nb{nb}"
    if safety_mode:
        name += f"-{safety_mode}"
    if delay_ms:
        name += f"-delay{delay_ms:g}ms"
    if mode != "inproc":
        name += "-sitl"
    return f"{arena}/{name}" if arena else name


# ----------------------------------------------------------------------------- spec


def _scheduler_host(address: str) -> str:
    """Host part of a Dask scheduler address (``tcp://host:port``, ``host:port``, ``tcp://[::1]:port``)."""
    rest = address
    if "://" in address:
        scheme, rest = address.split("://", 1)
        if scheme not in SCHEDULER_SCHEMES:
            raise ValueError(f"SweepSpec.scheduler: protocol {scheme!r} is not supported "
                             f"(use {' or '.join(s + '://' for s in SCHEDULER_SCHEMES)}), got {address!r}")
    rest = rest.split("/", 1)[0]
    if rest.startswith("["):  # bracketed IPv6 literal
        host, sep, _ = rest[1:].partition("]")
        if not sep:
            raise ValueError(f"SweepSpec.scheduler: unbalanced '[' in {address!r}")
        return host
    return rest.rsplit(":", 1)[0] if ":" in rest else rest


def _is_loopback(host: str) -> bool:
    if host.lower() in LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(host).is_loopback  # 127.0.0.0/8 and ::1
    except ValueError:
        return False  # a DNS name other than localhost: could resolve anywhere


@dataclass(frozen=True)
class SweepSpec:
    """One sweep: the grid N_b × pilots on a base scenario, and where to run it.

    * ``scenario``: base scenario TOML file (must exist);
    * ``out_dir``: sweep directory; point ``(pilot, nb)`` writes ``out_dir/<pilot>-nb<nb>/``;
    * ``nb``: virtual horizons N_b (intervals, integers in 1..N = 50, no duplicates), run and
      tabulated in this order (Fig. 7 sorts them);
    * ``pilots``: emulated pilot profiles (from :data:`minmpc.pilot.PILOT_PROFILES`) or adversarial pilot
      names (:func:`minmpc.adversary.adversary_spec`), one Fig. 7 panel each;
    * ``arenas``: further base scenarios (TOML files): the grid runs on ``scenario`` and each of these,
      point folders then under ``out_dir/<arena name>/``;
    * ``delays_ms``: injected solver delays, ms, each in [0, 1000] (:class:`minmpc.ocp.OcpSettings`
      ``inject_delay_s``), 0 = none; a delay needs ``deadline`` (it acts through the overrun rule);
    * ``sitl_pilots``: pilots (from ``pilots``) whose points also run as real-time SITL;
    * ``safety_modes``: safety layers (:data:`minmpc.safety.SAFETY_MODES`: blend-only = the paper, tube,
      taper) to fly each point with, ``[safety].mode`` replaced (empty: each arena's own ``[safety]``);
    * ``steps``: controller steps of 15 ms per run (None: the scenario's duration, 1333 for 20 s);
    * ``deadline``: True keeps the RTI overrun deadline (the scenario's, else Δt); False uses ∞,
      which makes the runs deterministic;
    * ``workers``: local process-pool size (ignored with ``scheduler``; capped at the number of points);
    * ``scheduler``: Dask scheduler address (``tcp://127.0.0.1:8786``) or None for the local pool;
      only loopback hosts unless ``allow_remote``;
    * ``rotor_factor``: "jm" | "paper-literal" for every run (None: the scenario's ``[model]``);
    * ``latency_compensation``: the real-time SITL points' service with ``--latency-compensation``.
    """

    scenario: Path
    out_dir: Path
    nb: tuple[int, ...] = DEFAULT_NB
    pilots: tuple[str, ...] = DEFAULT_PILOTS
    steps: int | None = None
    deadline: bool = True
    workers: int = field(default_factory=lambda: os.cpu_count() or 1)
    scheduler: str | None = None
    allow_remote: bool = False
    rotor_factor: str | None = None
    arenas: tuple[Path, ...] = ()
    delays_ms: tuple[float, ...] = (0.0,)
    sitl_pilots: tuple[str, ...] = ()
    safety_modes: tuple[str, ...] = ()
    latency_compensation: bool = False

    def __post_init__(self) -> None:
        # normalize sequences/paths so that a spec built from lists is still hashable and comparable
        object.__setattr__(self, "scenario", Path(self.scenario))
        object.__setattr__(self, "out_dir", Path(self.out_dir))
        object.__setattr__(self, "nb", tuple(self.nb))
        object.__setattr__(self, "pilots", tuple(self.pilots))
        object.__setattr__(self, "arenas", tuple(Path(a) for a in self.arenas))
        object.__setattr__(self, "delays_ms", tuple(self.delays_ms))
        object.__setattr__(self, "sitl_pilots", tuple(self.sitl_pilots))
        object.__setattr__(self, "safety_modes", tuple(self.safety_modes))
        self._check_files()
        self._check_modes_and_delays()
        self._check_nb_and_pilots()
        self._check_run()

    def _check_files(self) -> None:
        if not self.scenario.is_file():
            raise ValueError(f"SweepSpec.scenario: file not found: {self.scenario}")
        for a in self.arenas:
            if not a.is_file():
                raise ValueError(f"SweepSpec.arenas: file not found: {a}")
        names = [a.stem for a in self.all_arenas]
        if len(set(names)) != len(names):
            raise ValueError(f"SweepSpec.arenas: two arenas share a name: {', '.join(names)}")

    def _check_modes_and_delays(self) -> None:
        for m in self.safety_modes:
            if m not in SAFETY_MODES:
                raise ValueError(f"SweepSpec.safety_modes: unknown mode {m!r} (known: {', '.join(SAFETY_MODES)})")
        if len(set(self.safety_modes)) != len(self.safety_modes):
            raise ValueError(f"SweepSpec.safety_modes has duplicates: {self.safety_modes}")
        if not self.delays_ms or len(set(self.delays_ms)) != len(self.delays_ms) or not all(
                not isinstance(d, bool) and isinstance(d, (int, float)) and 0 <= d <= MAX_INJECTED_DELAY_MS
                for d in self.delays_ms):
            raise ValueError(f"SweepSpec.delays_ms must be distinct numbers in [0, {MAX_INJECTED_DELAY_MS:g}] ms, "
                             f"got {self.delays_ms!r}")
        object.__setattr__(self, "delays_ms", tuple(float(d) for d in self.delays_ms))
        if not self.deadline and any(self.delays_ms):
            raise ValueError("SweepSpec.delays_ms: an injected solver delay acts only through the deadline; "
                             "without one (deadline=False, --no-deadline) it would only slow the runs down")
        for p in self.sitl_pilots:
            if p not in self.pilots:
                raise ValueError(f"SweepSpec.sitl_pilots: {p!r} is not one of the pilots ({', '.join(self.pilots)})")

    def _check_nb_and_pilots(self) -> None:
        if not self.nb:
            raise ValueError("SweepSpec.nb must list at least one virtual horizon N_b")
        for v in self.nb:
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not 1 <= v <= HORIZON_N:
                raise ValueError(f"SweepSpec.nb: every N_b must be an integer in 1..N={HORIZON_N}, got {v!r}")
        object.__setattr__(self, "nb", tuple(int(v) for v in self.nb))
        if len(set(self.nb)) != len(self.nb):
            raise ValueError(f"SweepSpec.nb has duplicates: {self.nb}")
        if not self.pilots:
            raise ValueError("SweepSpec.pilots must list at least one pilot")
        for p in self.pilots:
            if p not in PILOT_PROFILES and not is_adversary_name(p):
                raise ValueError(f"SweepSpec.pilots: unknown pilot {p!r} (known: {', '.join(PILOT_PROFILES)}, "
                                 f"or an adversary <kind>[@<seed>] of minmpc.adversary)")
        if len(set(self.pilots)) != len(self.pilots):
            raise ValueError(f"SweepSpec.pilots has duplicates: {self.pilots}")

    def _check_run(self) -> None:
        if self.rotor_factor is not None and self.rotor_factor not in ROTOR_FACTORS:
            raise ValueError(f"SweepSpec.rotor_factor must be one of {', '.join(ROTOR_FACTORS)} or None, "
                             f"got {self.rotor_factor!r}")
        if self.steps is not None and (isinstance(self.steps, bool) or not isinstance(self.steps, int)
                                       or self.steps < 1):
            raise ValueError(f"SweepSpec.steps must be an integer >= 1 or None, got {self.steps!r}")
        if isinstance(self.workers, bool) or not isinstance(self.workers, int) or self.workers < 1:
            raise ValueError(f"SweepSpec.workers must be an integer >= 1, got {self.workers!r}")
        if self.scheduler is not None:
            if not isinstance(self.scheduler, str) or not self.scheduler:
                raise ValueError(f"SweepSpec.scheduler must be a non-empty address or None, got {self.scheduler!r}")
            host = _scheduler_host(self.scheduler)
            if not host:
                raise ValueError(f"SweepSpec.scheduler: no host in {self.scheduler!r}")
            if not self.allow_remote and not _is_loopback(host):
                raise ValueError(
                    f"SweepSpec.scheduler: refusing non-loopback scheduler host {host!r} in {self.scheduler!r}; "
                    f"only 127.0.0.1/localhost are allowed unless allow_remote=True (--allow-remote)")

    @property
    def all_arenas(self) -> tuple[Path, ...]:
        """``scenario`` then ``arenas``: the arena axis."""
        return (self.scenario, *self.arenas)

    @property
    def points(self) -> tuple[tuple[str, int], ...]:
        """The (pilot, nb) pairs of the grid, pilot-major, in the order of ``pilots`` and ``nb``."""
        return tuple((p, nb) for p in self.pilots for nb in self.nb)

    def tasks(self) -> tuple[PointTask, ...]:
        """One :class:`PointTask` per grid point: arena-major, then pilot, N_b, safety mode, delay; then the
        SITL points in the same order."""
        many = len(self.all_arenas) > 1
        out: list[PointTask] = []
        for mode in POINT_MODES:
            for arena in self.all_arenas:
                for p, nb in self.points:
                    for sm in self.safety_modes or (None,):
                        for d in self.delays_ms:
                            if mode != "inproc" and p not in self.sitl_pilots:
                                continue
                            label = point_dir_name(p, nb, d, mode, arena.stem if many else "", sm)
                            out.append(PointTask(
                                scenario_path=str(arena.resolve()), pilot=p, nb=nb, steps=self.steps,
                                deadline=self.deadline or mode != "inproc",
                                out_dir=str((self.out_dir / label).resolve()), rotor_factor=self.rotor_factor,
                                arena=arena.stem, delay_ms=d, mode=mode, label=label, safety_mode=sm,
                                latency_compensation=self.latency_compensation))
        return tuple(out)


# ----------------------------------------------------------------------------- one point


def scenario_variant(base, pilot: str, nb: int, safety_mode: str | None = None):
    """``base`` (a :class:`minmpc.sim.scenario.Scenario`) flown by ``pilot`` with N_b = ``nb``.

    Only the pilot (max tilt kept), ``[blender].virtual_horizon`` and, when
    ``safety_mode`` is given, ``[safety].mode`` (the base's other safety fields kept) change; an
    adversary name (:func:`minmpc.adversary.adversary_spec`) gives
    ``profile = "adversary"`` with that spec.  The name gets a
    ``:<pilot>-nb<nb>`` suffix so that each point's summary and log say which
    variant they are.  Raises ValueError for a replay pilot or an unknown
    profile (the Scenario/PilotSpec checks).
    """
    from minmpc.adversary import adversary_spec
    from minmpc.sim.scenario import PilotSpec

    blender = dict(base.blender)
    blender["virtual_horizon"] = int(nb)
    if pilot not in PILOT_PROFILES and is_adversary_name(pilot):
        spec = PilotSpec(profile="adversary", max_tilt_deg=base.pilot.max_tilt_deg, adversary=adversary_spec(pilot))
    else:
        spec = PilotSpec(profile=pilot, max_tilt_deg=base.pilot.max_tilt_deg)
    safety = base.safety
    if safety_mode is not None:
        from minmpc.safety import SafetySettings

        safety = dataclasses.replace(base.safety or SafetySettings(), mode=safety_mode)
    return dataclasses.replace(base, name=f"{base.name}:{point_dir_name(pilot, nb, safety_mode=safety_mode)}",
                               pilot=spec, blender=tuple(sorted(blender.items())), safety=safety)


def variant_toml(base_path: Path, pilot: str, nb: int, safety_mode: str | None = None) -> str:
    """The scenario file of :func:`scenario_variant` (for the processes of a SITL run, which read a file):
    ``base_path``'s TOML with its name, ``[pilot]`` and ``[blender].virtual_horizon`` replaced; a
    relative ``replay_file`` of the base is made absolute."""
    import tomllib

    from minmpc.adversary import adversary_spec

    data = tomllib.loads(Path(base_path).read_text())
    data["name"] = f"{data['name']}:{point_dir_name(pilot, nb, safety_mode=safety_mode)}"
    old = data.get("pilot", {})
    new: dict = {"max_tilt_deg": old["max_tilt_deg"]} if "max_tilt_deg" in old else {}
    if pilot not in PILOT_PROFILES and is_adversary_name(pilot):
        spec = adversary_spec(pilot)
        new["profile"] = "adversary"
        new["kind"] = spec.kind.value
        for f in dataclasses.fields(spec):  # only what differs from the defaults: the file stays readable
            v = getattr(spec, f.name)
            if f.name != "kind" and v != f.default:
                new[f.name] = v
    else:
        new["profile"] = pilot
    data["pilot"] = new
    data.setdefault("blender", {})["virtual_horizon"] = int(nb)
    if safety_mode is not None:
        data.setdefault("safety", {})["mode"] = safety_mode
    return _toml_dumps(data)


def _toml_value(v: object) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        if isinstance(v, float) and not math.isfinite(v):
            raise ValueError(f"cannot write {v!r} to a scenario file")
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)  # a JSON string is a TOML basic string
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise ValueError(f"cannot write {type(v).__name__} {v!r} to a scenario file")


def _toml_dumps(data: dict) -> str:
    """The scenario schema's TOML: top-level keys, then tables of plain values, then arrays of tables."""
    lines = [f"{k} = {_toml_value(v)}" for k, v in data.items() if not isinstance(v, (dict, list)) or (
        isinstance(v, list) and not any(isinstance(x, dict) for x in v))]
    for k, v in data.items():
        if isinstance(v, dict):
            lines += ["", f"[{k}]"] + [f"{kk} = {_toml_value(vv)}" for kk, vv in v.items()]
    for k, v in data.items():
        if isinstance(v, list) and any(isinstance(x, dict) for x in v):
            for item in v:
                lines += ["", f"[[{k}]]"] + [f"{kk} = {_toml_value(vv)}" for kk, vv in item.items()]
    return "\n".join(lines) + "\n"


def comparable_summary(summary: dict) -> dict:
    """``summary`` without the wall-clock fields (:data:`TIMING_KEYS`): equal between identical runs."""
    return {k: v for k, v in summary.items() if k not in TIMING_KEYS}


@dataclass(frozen=True)
class PointTask:
    """What a worker needs to fly one grid point (small and picklable: plain strings and numbers).

    ``scenario_path``/``out_dir`` are absolute paths as strings (a remote worker
    must see the same filesystem); ``deadline`` as in :class:`SweepSpec`.
    """

    scenario_path: str
    pilot: str
    nb: int
    steps: int | None
    deadline: bool
    out_dir: str
    rotor_factor: str | None = None
    arena: str = ""
    delay_ms: float = 0.0
    mode: str = "inproc"
    label: str = ""
    safety_mode: str | None = None
    latency_compensation: bool = False

    def __post_init__(self) -> None:
        if self.mode not in POINT_MODES:
            raise ValueError(f"PointTask.mode must be one of {', '.join(POINT_MODES)}, got {self.mode!r}")
        if not self.label:
            object.__setattr__(self, "label", point_dir_name(self.pilot, self.nb, self.delay_ms, self.mode))


@dataclass(frozen=True)
class PointResult:
    """One grid point's result.

    * ``summary``: the run's summary dict (``summary.schema.json``); empty when ``outcome`` is FAILED;
    * ``solve_times_ms``: per-step RTI solution time prep + feedback, ms, float64, shape (steps,)
      (empty when FAILED);
    * ``wall_s``: wall time of the whole point in its worker (scenario load, controller build, run), s;
    * ``error``: the failure message when FAILED, else "".
    """

    pilot: str
    nb: int
    outcome: PointOutcome
    summary: dict
    solve_times_ms: np.ndarray
    wall_s: float
    error: str = ""
    arena: str = ""
    delay_ms: float = 0.0
    mode: str = "inproc"
    rotor_factor: str | None = None
    deadline: bool | None = None
    tube_radius_m: float | None = None
    label: str = ""
    safety_mode: str | None = None

    def __post_init__(self) -> None:
        if not self.label:
            object.__setattr__(self, "label", point_dir_name(self.pilot, self.nb, self.delay_ms, self.mode))

    @property
    def key(self) -> tuple[str, str, int, float, str, str | None]:
        """(arena, pilot, nb, delay_ms, mode, safety_mode): the point's place in the grid."""
        return (self.arena, self.pilot, self.nb, self.delay_ms, self.mode, self.safety_mode)

    @property
    def failed(self) -> bool:
        return self.outcome is PointOutcome.FAILED

    def row(self) -> dict:
        """One row of ``sweep.csv``/``sweep.json`` (keys :data:`CSV_COLUMNS`; None where unknown)."""
        s = self.summary
        t = self.solve_times_ms
        rti = s.get("rti_ms", {})
        return {
            "pilot": self.pilot, "nb": self.nb, "outcome": self.outcome.value, "steps": s.get("steps"),
            "max_deviation_m": s.get("max_deviation_m"), "fraction_outside_tube": s.get("fraction_outside_tube"),
            "lambda_mean": s.get("lambda_mean"), "min_obstacle_clearance_m": s.get("min_obstacle_clearance_m"),
            # a SITL run's simulator may see a collision in a state the service skipped (its summary's collided is
            # from the service's step records only, docs/scenarios.md): the run's outcome says so then
            "collided": (s.get("collided") or self.outcome is PointOutcome.COLLISION) if s else None,
            "overruns": s.get("overruns"), "solver_failures": s.get("solver_failures"),
            "rti_median_ms": rti.get("median"), "rti_p99_ms": rti.get("p99"),
            "rti_mean_ms": float(np.mean(t)) if t.size else None,
            "wall_s": self.wall_s, "error": self.error,
            "arena": self.arena, "delay_ms": self.delay_ms, "mode": self.mode, "rotor_factor": self.rotor_factor,
            "deadline": self.deadline, "tube_radius_m": self.tube_radius_m,
            # the mode the run reports (its summary's), the grid's axis value when it has none
            "safety_mode": s.get("safety", {}).get("mode", self.safety_mode),
            "tube_steps": s.get("safety", {}).get("tube_steps"),
            "tube_slack_max_m": s.get("safety", {}).get("max_slack_m"),
            "max_deviation_over_r": (s["max_deviation_m"] / self.tube_radius_m
                                     if s.get("max_deviation_m") is not None and self.tube_radius_m else None),
        }

    def meets_targets(self) -> bool:
        """Issue 15's targets on this point: no collision, max deviation ≤ 1.1 r, ≤ 1 % of steps outside B
        (False for a point without a summary)."""
        r = self.row()
        return (r["collided"] is False and r["max_deviation_over_r"] is not None
                and r["max_deviation_over_r"] <= TARGET_DEVIATION_OVER_R
                and r["fraction_outside_tube"] <= TARGET_FRACTION_OUTSIDE)


def _task_fields(task: PointTask) -> dict:
    """The :class:`PointResult` fields a task fixes (its place in the grid and its settings)."""
    return dict(pilot=task.pilot, nb=task.nb, arena=task.arena, delay_ms=task.delay_ms, mode=task.mode,
                rotor_factor=task.rotor_factor, deadline=task.deadline, label=task.label,
                safety_mode=task.safety_mode)


def _failed(task: PointTask, exc: BaseException, wall_s: float = math.nan,
            outcome: PointOutcome = PointOutcome.FAILED) -> PointResult:
    msg = str(exc) if isinstance(exc, SweepError) else f"{task.label}: {type(exc).__name__}: {exc}"
    return PointResult(outcome=outcome, summary={}, solve_times_ms=np.zeros(0), wall_s=wall_s, error=msg,
                       **_task_fields(task))


def run_point(task: PointTask) -> PointResult:
    """Fly one grid point in this process (the worker function of both back ends).

    In process (``mode`` "inproc"): writes ``summary.json``, ``log.mcap`` and
    ``solve_times_ms.npy`` into ``task.out_dir``.  ``mode`` "sitl-realtime":
    writes the variant's ``scenario.toml`` there and runs it as real-time SITL
    (the three processes' logs, the service's ``summary.json`` and
    ``log.mcap``), the solution times then read from the log.  Raises
    :class:`SweepError` naming the point if the scenario cannot be loaded or
    the run raises.
    """
    from minmpc.sim.scenario import open_scenario

    t0 = time.perf_counter()
    try:
        base = open_scenario(task.scenario_path, task.rotor_factor)
        out = Path(task.out_dir)
        if task.mode == "inproc":
            from minmpc.inproc import RunOptions, run_scenario_inproc

            res = run_scenario_inproc(scenario_variant(base, task.pilot, task.nb, task.safety_mode), out, RunOptions(
                steps=task.steps, deadline_s=None if task.deadline else math.inf,
                inject_solver_delay_s=task.delay_ms / 1000.0))
            summary, outcome = res.summary, res.outcome.value
            times = np.array([1e3 * (r.prep_s + r.feedback_s) for r in res.records], dtype=np.float64)
        else:
            from minmpc.service.runlog import read_steps
            from minmpc.sitl import SitlOptions, run_scenario_sitl

            out.mkdir(parents=True, exist_ok=True)
            path = out / "scenario.toml"
            path.write_text(variant_toml(Path(task.scenario_path), task.pilot, task.nb, task.safety_mode))
            summary = run_scenario_sitl(path, out, SitlOptions(realtime=True, steps=task.steps,
                                                               rotor_factor=task.rotor_factor,
                                                               inject_solver_delay_s=task.delay_ms / 1000.0,
                                                               latency_compensation=task.latency_compensation))
            outcome = summary["outcome"]
            times = np.array([m["solver"]["total_ms"] for m in read_steps(out / "log.mcap")], dtype=np.float64)
        np.save(out / "solve_times_ms.npy", times)
    except Exception as exc:
        # a plain message travels back through any pickler; the traceback stays in this worker's log
        log.exception("sweep point %s failed", task.label)
        raise SweepError(f"{task.label}: {type(exc).__name__}: {exc}") from None
    return PointResult(outcome=PointOutcome(outcome), summary=summary, solve_times_ms=times,
                       wall_s=time.perf_counter() - t0, tube_radius_m=base.tube_radius_m, **_task_fields(task))


# ----------------------------------------------------------------------------- back ends


def _init_pool_worker(level: int) -> None:
    # spawned workers start with logging unconfigured; keep the parent's verbosity
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s[worker]: %(message)s")


def _new_pool(workers: int) -> cf.ProcessPoolExecutor:
    # spawn, not fork: the parent may hold threads (rich's refresh thread, CasADi) that fork would copy mid-state
    return cf.ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                                  initializer=_init_pool_worker, initargs=(logging.getLogger().level,))


def _run_local(tasks: Sequence[PointTask], workers: int) -> Iterator[tuple[PointTask, PointResult]]:
    """Run ``tasks`` on a local process pool; yield (task, result) in completion order.

    At most ``workers`` points are submitted at a time: a ProcessPoolExecutor
    pre-queues submitted work, and a queued point would still start after a
    Ctrl-C.  This way an interrupt only has to wait for the running points
    (which receive the terminal's SIGINT too and stop at their current step).

    A worker that dies (a crash in compiled code, a kill) breaks the whole pool
    and fails every point it was running, not only its own.  The pool is then
    rebuilt and the rest of the grid goes on; the points that were running are
    re-run at the end one at a time, each in a fresh one-worker pool, so only a
    point that kills its worker again is FAILED ("its worker process died").
    """
    n = min(workers, len(tasks))
    pool = _new_pool(n)
    queue = list(reversed(tasks))  # pop() from the end = grid order
    running: dict[cf.Future, PointTask] = {}
    suspects: list[PointTask] = []  # running when a worker died: which of them it was is unknown
    try:
        while queue or running:
            broken = False
            while queue and len(running) < n and not broken:
                task = queue.pop()
                try:
                    running[pool.submit(run_point, task)] = task
                except cf.process.BrokenProcessPool:  # the pool broke meanwhile: it takes no more work
                    suspects.append(task)
                    broken = True
            if running:
                done, _ = cf.wait(running, return_when=cf.FIRST_COMPLETED)
                for fut in done:
                    task = running.pop(fut)
                    try:
                        res = fut.result()
                    except cf.process.BrokenProcessPool:
                        suspects.append(task)
                        broken = True
                        continue
                    except Exception as exc:  # SweepError from the point
                        res = _failed(task, exc)
                    yield task, res
            if broken:
                log.warning("a sweep worker died: rebuilding the pool; %d point(s) re-run alone at the end",
                            len(suspects) + len(running))
                suspects += running.values()  # a broken pool fails all its futures
                running.clear()
                pool.shutdown(wait=True, cancel_futures=True)
                pool = _new_pool(n)
        for task in suspects:
            solo = _new_pool(1)
            try:
                yield task, solo.submit(run_point, task).result()
            except cf.process.BrokenProcessPool:
                yield task, _failed(task, SweepError(f"{task.label}: its worker process died (run alone)"))
            except Exception as exc:
                yield task, _failed(task, exc)
            finally:
                solo.shutdown(wait=True, cancel_futures=True)
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _import_distributed():
    try:
        import distributed
    except ImportError as exc:
        raise SweepError("--scheduler needs Dask: pip install 'minmpc[cluster]' "
                         f"(dask[distributed]); import failed: {exc}") from None
    return distributed


def _run_dask(tasks: Sequence[PointTask], address: str) -> Iterator[tuple[PointTask, PointResult]]:
    """Run ``tasks`` on the Dask scheduler at ``address``; yield (task, result) in completion order."""
    distributed = _import_distributed()
    try:
        client = distributed.Client(address, timeout=DASK_CONNECT_TIMEOUT_S, set_as_default=False)
    except (OSError, TimeoutError) as exc:
        raise SweepError(f"cannot connect to the Dask scheduler at {address}: {exc}") from None
    try:
        run_id = uuid.uuid4().hex[:8]  # keys must not collide with another sweep on the same scheduler
        futures = {client.submit(run_point, t, key=f"minmpc-sweep-{run_id}-{t.label}", pure=False): t
                   for t in tasks}
        # loop= explicitly: without it as_completed looks for a *default* client, and ours is not one
        for fut in distributed.as_completed(list(futures), loop=client.loop):
            task = futures[fut]
            try:
                yield task, fut.result()
            except Exception as exc:
                yield task, _failed(task, exc)
    finally:
        client.close()


# ----------------------------------------------------------------------------- sweep


@dataclass(frozen=True)
class SweepResult:
    """All points of a sweep in grid order (:attr:`SweepSpec.points`); ``wall_s``: whole sweep, s;
    ``interrupted``: Ctrl-C stopped it (unfinished points are INTERRUPTED with no summary)."""

    spec: SweepSpec
    points: tuple[PointResult, ...]
    wall_s: float
    interrupted: bool = False

    @property
    def failed(self) -> tuple[PointResult, ...]:
        return tuple(p for p in self.points if p.failed)

    @property
    def ok(self) -> bool:
        """No point failed or was interrupted."""
        return not self.interrupted and all(
            p.outcome not in (PointOutcome.FAILED, PointOutcome.INTERRUPTED) for p in self.points)

    def point(self, pilot: str, nb: int, *, arena: str | None = None, delay_ms: float = 0.0,
              mode: str = "inproc", safety_mode: str | None = None) -> PointResult:
        """The point (pilot, nb[, arena, delay, mode, safety mode]); ``arena`` None: the first arena's."""
        want_arena = self.spec.all_arenas[0].stem if arena is None else arena
        for p in self.points:
            if p.key == (want_arena, pilot, nb, float(delay_ms), mode, safety_mode):
                return p
        raise KeyError((want_arena, pilot, nb, delay_ms, mode, safety_mode))

    @property
    def misses(self) -> tuple[PointResult, ...]:
        """Points that ran and miss a target (:meth:`PointResult.meets_targets`)."""
        return tuple(p for p in self.points if p.summary and not p.meets_targets())


def _run_serial(tasks: Sequence[PointTask]) -> Iterator[tuple[PointTask, PointResult]]:
    """Run ``tasks`` one after the other in this process (real-time SITL points: each needs the cores)."""
    for task in tasks:
        try:
            yield task, run_point(task)
        except Exception as exc:
            yield task, _failed(task, exc)


def _run_all(spec: SweepSpec, tasks: Sequence[PointTask]) -> Iterator[tuple[PointTask, PointResult]]:
    """The in-process points on the pool or cluster, then the SITL points serially; closes the back end."""
    inproc = [t for t in tasks if t.mode == "inproc"]
    runner = _run_dask(inproc, spec.scheduler) if spec.scheduler else _run_local(inproc, spec.workers)
    try:
        if inproc:
            yield from runner
    finally:
        runner.close()  # shuts the pool down / closes the Dask client even on an exception
    yield from _run_serial([t for t in tasks if t.mode != "inproc"])


def run_sweep(spec: SweepSpec, *, progress: bool = False) -> SweepResult:
    """Run every grid point of ``spec``, then write ``sweep.csv``, ``sweep.json`` and Fig. 7.

    ``progress``: show a rich progress bar on stderr (only if it is a terminal).
    A failing point is logged with its pilot/N_b and recorded as FAILED; the
    others still run.  Raises :class:`SweepError` if the back end itself cannot
    start (Dask missing or the scheduler unreachable).
    """
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    spec.out_dir.mkdir(parents=True, exist_ok=True)
    tasks = spec.tasks()
    where = f"Dask scheduler {spec.scheduler}" if spec.scheduler else f"{min(spec.workers, len(tasks))} local workers"
    log.info("sweep: %d points (arenas %s x %s x N_b %s x delay %s ms; SITL %s) on %s -> %s", len(tasks),
             ",".join(a.stem for a in spec.all_arenas), ",".join(spec.pilots), ",".join(map(str, spec.nb)),
             ",".join(f"{d:g}" for d in spec.delays_ms), ",".join(spec.sitl_pilots) or "none", where, spec.out_dir)
    runner = _run_all(spec, tasks)
    done: dict[str, PointResult] = {}
    interrupted = False
    console = Console(stderr=True)
    t0 = time.perf_counter()
    with Progress(TextColumn("[progress.description]{task.description}"), BarColumn(), MofNCompleteColumn(),
                  TimeElapsedColumn(), console=console,
                  disable=not (progress and console.is_terminal)) as bar:
        job = bar.add_task("sweep", total=len(tasks))
        try:
            for task, res in runner:
                done[task.label] = res
                if res.failed:
                    log.error("sweep point %s (pilot=%s N_b=%d) failed: %s", task.label, task.pilot, task.nb,
                              res.error)
                bar.update(job, advance=1, description=f"sweep (last: {task.label} {res.outcome.value})")
        except KeyboardInterrupt:
            interrupted = True
            log.warning("sweep interrupted after %d of %d points", len(done), len(tasks))
        finally:
            runner.close()  # shuts the pool down / closes the Dask client even on an exception
    wall = time.perf_counter() - t0
    points = tuple(done.get(t.label) or _failed(t, SweepError("not finished: sweep interrupted"),
                                                  outcome=PointOutcome.INTERRUPTED) for t in tasks)
    result = SweepResult(spec=spec, points=points, wall_s=wall, interrupted=interrupted)
    write_outputs(result)
    return result
