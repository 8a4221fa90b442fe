"""``minmpc sweep`` — a grid of in-process runs over the virtual horizon N_b and the pilot, with Fig. 7.

The grid is N_b × pilots (default N_b ∈ {1, 5, 10, 20, 30, 40, 50}, pilots
novice and experienced) on one base scenario (default ``helix-novice``).  Each
grid point is the base scenario with ``[blender].virtual_horizon = N_b`` and
``[pilot].profile = <pilot>`` (everything else unchanged), flown by
:func:`minmpc.inproc.run_scenario_inproc` into ``DIR/<pilot>-nb<N_b>/``
(``summary.json``, ``log.mcap``, and ``solve_times_ms.npy``: the per-step RTI
solution time prep + feedback, ms, shape (steps,)).

The points run in parallel on a local process pool (default: one worker per
CPU) or, with ``--scheduler ADDRESS``, on a running Dask cluster.  At the end
``DIR/sweep.csv`` and ``DIR/sweep.json`` hold one row per point and
``DIR/fig7_solve_times.png`` is the paper's Fig. 7: violin plots of the
solution times per N_b, one panel per pilot, central bars at the means.

Reproducibility: with ``--no-deadline`` (deadline ∞) a run does not depend on
the machine's speed, so the local pool, a Dask cluster and a direct
``minmpc scenario run`` give the same summary numbers except the wall-clock
timings (:data:`TIMING_KEYS`).  With the default deadline (the scenario's,
else Δt = 15 ms) a slow step applies the previous stage-1 input (paper IV.D),
so results then depend on how loaded the machine is — note that parallel
points compete for the same cores and their solution times include that.

Exit codes: 0 when every point ran (collisions are results, shown in the
table), 1 if any point failed or the sweep was interrupted, 2 on bad arguments.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import csv
import dataclasses
import enum
import ipaddress
import json
import logging
import math
import multiprocessing
import os
import sys
import time
import uuid
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from minmpc.model import ROTOR_FACTORS
from minmpc.ocp import OcpSettings
from minmpc.pilot import PILOT_PROFILES
from minmpc.sim.scenario import add_rotor_factor_option

log = logging.getLogger(__name__)

__all__ = [
    "DEFAULT_NB", "DEFAULT_PILOTS", "DEFAULT_SCENARIO", "HORIZON_N", "TIMING_KEYS", "CSV_COLUMNS",
    "PointOutcome", "PointResult", "PointTask", "SweepError", "SweepResult", "SweepSpec",
    "comparable_summary", "fig_solve_times", "main", "point_dir_name", "run_point", "run_sweep",
    "scenario_variant", "write_outputs",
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

CSV_COLUMNS: tuple[str, ...] = (
    "pilot", "nb", "outcome", "steps", "max_deviation_m", "fraction_outside_tube", "lambda_mean",
    "min_obstacle_clearance_m", "collided", "overruns", "solver_failures",
    "rti_median_ms", "rti_p99_ms", "rti_mean_ms", "wall_s", "error")
"""Columns of ``sweep.csv`` (and keys of each row of ``sweep.json``); empty/null when a point failed."""


class SweepError(RuntimeError):
    """A sweep (or one of its points) could not run; the message names the point or the cluster."""


class PointOutcome(enum.Enum):
    """How one grid point ended: the run's own outcome, or FAILED when it raised (no summary)."""

    COMPLETED = "completed"
    COLLISION = "collision"
    INTERRUPTED = "interrupted"
    FAILED = "failed"


def point_dir_name(pilot: str, nb: int) -> str:
    """Run folder of one grid point inside the sweep directory, e.g. ``novice-nb10``."""
    return f"{pilot}-nb{nb}"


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
    * ``pilots``: emulated pilot profiles (from :data:`minmpc.pilot.PILOT_PROFILES`), one panel each;
    * ``steps``: controller steps of 15 ms per run (None: the scenario's duration, 1333 for 20 s);
    * ``deadline``: True keeps the RTI overrun deadline (the scenario's, else Δt); False uses ∞,
      which makes the runs deterministic;
    * ``workers``: local process-pool size (ignored with ``scheduler``; capped at the number of points);
    * ``scheduler``: Dask scheduler address (``tcp://127.0.0.1:8786``) or None for the local pool;
      only loopback hosts unless ``allow_remote``;
    * ``rotor_factor``: "jm" | "paper-literal" for every run (None: the scenario's ``[model]``).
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

    def __post_init__(self) -> None:
        # normalize sequences/paths so that a spec built from lists is still hashable and comparable
        object.__setattr__(self, "scenario", Path(self.scenario))
        object.__setattr__(self, "out_dir", Path(self.out_dir))
        object.__setattr__(self, "nb", tuple(self.nb))
        object.__setattr__(self, "pilots", tuple(self.pilots))
        if not self.scenario.is_file():
            raise ValueError(f"SweepSpec.scenario: file not found: {self.scenario}")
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
            if p not in PILOT_PROFILES:
                raise ValueError(f"SweepSpec.pilots: unknown pilot {p!r} (known: {', '.join(PILOT_PROFILES)})")
        if len(set(self.pilots)) != len(self.pilots):
            raise ValueError(f"SweepSpec.pilots has duplicates: {self.pilots}")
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
    def points(self) -> tuple[tuple[str, int], ...]:
        """The grid as (pilot, nb) pairs, pilot-major, in the order of ``pilots`` and ``nb``."""
        return tuple((p, nb) for p in self.pilots for nb in self.nb)

    def tasks(self) -> tuple[PointTask, ...]:
        """One :class:`PointTask` per grid point (same order as :attr:`points`)."""
        return tuple(PointTask(scenario_path=str(self.scenario.resolve()), pilot=p, nb=nb, steps=self.steps,
                               deadline=self.deadline, out_dir=str((self.out_dir / point_dir_name(p, nb)).resolve()),
                               rotor_factor=self.rotor_factor)
                     for p, nb in self.points)


# ----------------------------------------------------------------------------- one point


def scenario_variant(base, pilot: str, nb: int):
    """``base`` (a :class:`minmpc.sim.scenario.Scenario`) flown by ``pilot`` with N_b = ``nb``.

    Only ``[pilot].profile`` (max tilt kept) and ``[blender].virtual_horizon``
    change; the name gets a ``:<pilot>-nb<nb>`` suffix so that each point's
    summary and log say which variant they are.  Raises ValueError for a
    replay pilot or an unknown profile (the Scenario/PilotSpec checks).
    """
    from minmpc.sim.scenario import PilotSpec

    blender = dict(base.blender)
    blender["virtual_horizon"] = int(nb)
    return dataclasses.replace(
        base, name=f"{base.name}:{point_dir_name(pilot, nb)}",
        pilot=PilotSpec(profile=pilot, max_tilt_deg=base.pilot.max_tilt_deg),
        blender=tuple(sorted(blender.items())))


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

    @property
    def label(self) -> str:
        return point_dir_name(self.pilot, self.nb)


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

    @property
    def label(self) -> str:
        return point_dir_name(self.pilot, self.nb)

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
            "collided": s.get("collided"), "overruns": s.get("overruns"), "solver_failures": s.get("solver_failures"),
            "rti_median_ms": rti.get("median"), "rti_p99_ms": rti.get("p99"),
            "rti_mean_ms": float(np.mean(t)) if t.size else None,
            "wall_s": self.wall_s, "error": self.error,
        }


def _failed(task: PointTask, exc: BaseException, wall_s: float = math.nan) -> PointResult:
    msg = str(exc) if isinstance(exc, SweepError) else f"{task.label}: {type(exc).__name__}: {exc}"
    return PointResult(pilot=task.pilot, nb=task.nb, outcome=PointOutcome.FAILED, summary={},
                       solve_times_ms=np.zeros(0), wall_s=wall_s, error=msg)


def run_point(task: PointTask) -> PointResult:
    """Fly one grid point in this process (the worker function of both back ends).

    Writes ``summary.json``, ``log.mcap`` and ``solve_times_ms.npy`` into
    ``task.out_dir``.  Raises :class:`SweepError` naming the point if the
    scenario cannot be loaded or the run raises.
    """
    from minmpc.inproc import RunOptions, run_scenario_inproc
    from minmpc.sim.scenario import open_scenario

    t0 = time.perf_counter()
    try:
        variant = scenario_variant(open_scenario(task.scenario_path, task.rotor_factor), task.pilot, task.nb)
        out = Path(task.out_dir)
        res = run_scenario_inproc(variant, out, RunOptions(
            steps=task.steps, deadline_s=None if task.deadline else math.inf))
        times = np.array([1e3 * (r.prep_s + r.feedback_s) for r in res.records], dtype=np.float64)
        np.save(out / "solve_times_ms.npy", times)
    except Exception as exc:
        # a plain message travels back through any pickler; the traceback stays in this worker's log
        log.exception("sweep point %s failed", task.label)
        raise SweepError(f"{task.label}: {type(exc).__name__}: {exc}") from None
    return PointResult(pilot=task.pilot, nb=task.nb, outcome=PointOutcome(res.outcome.value),
                       summary=res.summary, solve_times_ms=times, wall_s=time.perf_counter() - t0)


# ----------------------------------------------------------------------------- back ends


def _init_pool_worker(level: int) -> None:
    # spawned workers start with logging unconfigured; keep the parent's verbosity
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s[worker]: %(message)s")


def _run_local(tasks: Sequence[PointTask], workers: int) -> Iterator[tuple[PointTask, PointResult]]:
    """Run ``tasks`` on a local process pool; yield (task, result) in completion order.

    At most ``workers`` points are submitted at a time: a ProcessPoolExecutor
    pre-queues submitted work, and a queued point would still start after a
    Ctrl-C.  This way an interrupt only has to wait for the running points
    (which receive the terminal's SIGINT too and stop at their current step).
    """
    # spawn, not fork: the parent may hold threads (rich's refresh thread, CasADi) that fork would copy mid-state
    ctx = multiprocessing.get_context("spawn")
    n = min(workers, len(tasks))
    pool = cf.ProcessPoolExecutor(max_workers=n, mp_context=ctx, initializer=_init_pool_worker,
                                  initargs=(logging.getLogger().level,))
    queue = list(reversed(tasks))  # pop() from the end = grid order
    running: dict[cf.Future, PointTask] = {}
    try:
        while queue or running:
            while queue and len(running) < n:
                task = queue.pop()
                try:
                    running[pool.submit(run_point, task)] = task
                except Exception as exc:  # BrokenProcessPool: a worker died and the pool takes no more work
                    yield task, _failed(task, exc)
            done, _ = cf.wait(running, return_when=cf.FIRST_COMPLETED)
            for fut in done:
                task = running.pop(fut)
                try:
                    res = fut.result()
                except Exception as exc:  # SweepError from the point, or BrokenProcessPool if a worker died
                    res = _failed(task, exc)
                yield task, res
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

    def point(self, pilot: str, nb: int) -> PointResult:
        for p in self.points:
            if p.pilot == pilot and p.nb == nb:
                return p
        raise KeyError((pilot, nb))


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
    log.info("sweep: %d points (%s x N_b %s) on %s -> %s", len(tasks), ",".join(spec.pilots),
             ",".join(map(str, spec.nb)), where, spec.out_dir)
    runner = _run_dask(tasks, spec.scheduler) if spec.scheduler else _run_local(tasks, spec.workers)
    done: dict[tuple[str, int], PointResult] = {}
    interrupted = False
    console = Console(stderr=True)
    t0 = time.perf_counter()
    with Progress(TextColumn("[progress.description]{task.description}"), BarColumn(), MofNCompleteColumn(),
                  TimeElapsedColumn(), console=console,
                  disable=not (progress and console.is_terminal)) as bar:
        job = bar.add_task("sweep", total=len(tasks))
        try:
            for task, res in runner:
                done[(task.pilot, task.nb)] = res
                if res.failed:
                    log.error("sweep point pilot=%s N_b=%d failed: %s", task.pilot, task.nb, res.error)
                bar.update(job, advance=1, description=f"sweep (last: {task.label} {res.outcome.value})")
        except KeyboardInterrupt:
            interrupted = True
            log.warning("sweep interrupted after %d of %d points", len(done), len(tasks))
        finally:
            runner.close()  # shuts the pool down / closes the Dask client even on an exception
    wall = time.perf_counter() - t0
    points = tuple(done.get((t.pilot, t.nb)) or PointResult(
        pilot=t.pilot, nb=t.nb, outcome=PointOutcome.INTERRUPTED, summary={}, solve_times_ms=np.zeros(0),
        wall_s=math.nan, error="not finished: sweep interrupted") for t in tasks)
    result = SweepResult(spec=spec, points=points, wall_s=wall, interrupted=interrupted)
    write_outputs(result)
    return result


def _csv_value(v: object) -> object:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)  # full precision: the CSV is compared against summary.json
    return v


def _json_value(v: object) -> object:
    return None if isinstance(v, float) and not math.isfinite(v) else v


def write_outputs(result: SweepResult) -> tuple[Path, Path, Path]:
    """Write ``sweep.csv``, ``sweep.json`` and ``fig7_solve_times.png`` into the sweep directory."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    out = result.spec.out_dir
    rows = [p.row() for p in result.points]
    csv_path = out / "sweep.csv"
    with csv_path.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=CSV_COLUMNS)
        w.writeheader()
        for r in rows:
            w.writerow({k: _csv_value(r[k]) for k in CSV_COLUMNS})
    s = result.spec
    json_path = out / "sweep.json"
    json_path.write_text(json.dumps({
        "scenario": str(s.scenario), "nb": list(s.nb), "pilots": list(s.pilots), "steps": s.steps,
        "deadline": s.deadline, "backend": s.scheduler or "local", "wall_s": result.wall_s,
        "interrupted": result.interrupted,
        "points": [{k: _json_value(v) for k, v in r.items()} for r in rows],
    }, indent=2) + "\n")
    fig = fig_solve_times(result.points)
    FigureCanvasAgg(fig)
    fig_path = out / "fig7_solve_times.png"
    fig.savefig(fig_path, dpi=150)
    return csv_path, json_path, fig_path


# ----------------------------------------------------------------------------- Fig. 7


def fig_solve_times(results: SweepResult | Iterable[PointResult]):
    """Fig. 7: violin plots of the RTI solution times (ms) per N_b, one panel per pilot.

    One violin body per (pilot, N_b) point with solution times, gid
    ``"<pilot>-nb<N_b>"``, at x position = index of N_b in ascending order;
    the bars mark each point's mean (the paper's central bars; their
    LineCollection has gid ``"<pilot>-means"``) and extremes.
    Failed points are left out; a point with fewer than two distinct times
    (a KDE needs a spread) is drawn as a marker with the same gid.  Returns a
    :class:`matplotlib.figure.Figure` (no pyplot state; attach a canvas to save).
    """
    from matplotlib.figure import Figure

    pts = list(results.points if isinstance(results, SweepResult) else results)
    pilots = list(dict.fromkeys(p.pilot for p in pts))
    nbs = sorted({p.nb for p in pts})
    pos = {nb: i for i, nb in enumerate(nbs)}
    fig = Figure(figsize=(max(4.0, 0.6 * len(nbs) + 2.0) * max(1, len(pilots)), 4.0), layout="constrained")
    axes = fig.subplots(1, max(1, len(pilots)), sharey=True, squeeze=False)[0]
    for ax, pilot in zip(axes, pilots or ["(no points)"]):
        mine = [p for p in pts if p.pilot == pilot and p.solve_times_ms.size]
        violins = [p for p in mine if p.solve_times_ms.size >= 2 and np.ptp(p.solve_times_ms) > 0]
        if violins:
            parts = ax.violinplot([p.solve_times_ms for p in violins], positions=[pos[p.nb] for p in violins],
                                  widths=0.8, showmeans=True, showextrema=True)
            for body, p in zip(parts["bodies"], violins):
                body.set_gid(p.label)
            parts["cmeans"].set_gid(f"{pilot}-means")  # segments in the order of the bodies
        for p in mine:
            if p not in violins:
                ax.plot([pos[p.nb]], [float(np.mean(p.solve_times_ms))], "_", markersize=20, gid=p.label)
        if not mine:
            ax.text(0.5, 0.5, "no data", transform=ax.transAxes, ha="center", va="center")
        ax.set_xticks(range(len(nbs)), [str(nb) for nb in nbs])
        ax.set_xlim(-0.6, len(nbs) - 0.4)
        ax.set_xlabel("virtual horizon $N_b$")
        ax.set_title(f"{pilot} pilot")
        ax.grid(True, axis="y", alpha=0.3)
    axes[0].set_ylabel("solution time [ms]")
    # A few slow steps (a shared machine) would squash every violin to a line: the axis ends above the
    # 99.5th percentiles, and a maximum beyond it is written at the top of its column instead.
    timed = [p for p in pts if p.solve_times_ms.size]
    if timed:
        top = 1.25 * max(float(np.percentile(p.solve_times_ms, 99.5)) for p in timed)
        if any(float(p.solve_times_ms.max()) > top for p in timed):
            for ax, pilot in zip(axes, pilots):
                ax.set_ylim(0.0, top)
                for p in timed:
                    if p.pilot == pilot and float(p.solve_times_ms.max()) > top:
                        ax.text(pos[p.nb], 0.98 * top, f"max {float(p.solve_times_ms.max()):.1f}", ha="center",
                                va="top", fontsize="x-small", gid=f"{p.label}-max")
    # A one-pilot figure is as narrow as 4 in, narrower than the title: wrap it to the width (constrained
    # layout then makes room for every line) instead of letting it run off both edges.
    title_pt = 10.0
    fig.suptitle(_wrap_to_width(("RTI solution time (preparation + feedback) per virtual horizon",
                                 "bars: mean, min, max"), 0.92 * fig.get_figwidth() * 72.0, title_pt),
                 fontsize=title_pt)
    return fig


def _wrap_to_width(parts: Sequence[str], width_pt: float, fontsize_pt: float) -> str:
    """``parts`` joined with ``"; "`` on one line if that is at most ``width_pt`` (points) wide, else one
    part per line, each broken between words where it is still wider.

    Breaking between the parts first keeps a phrase together ("bars: mean, min,
    max" rather than an orphaned "max").  Widths are measured with matplotlib's own
    font metrics at ``fontsize_pt`` (the default font), so the result holds at any
    dpi; a single word wider than the width stays whole on its line.
    """
    from matplotlib.font_manager import FontProperties
    from matplotlib.textpath import text_to_path

    prop = FontProperties(size=fontsize_pt)

    def width(s: str) -> float:
        return text_to_path.get_text_width_height_descent(s, prop, ismath=False)[0]

    one = "; ".join(parts)
    if width(one) <= width_pt:
        return one
    lines: list[str] = []
    for part in parts:
        start = len(lines)
        for word in part.split():
            if len(lines) > start and width(f"{lines[-1]} {word}") <= width_pt:
                lines[-1] = f"{lines[-1]} {word}"
            else:
                lines.append(word)
    return "\n".join(lines)


# ----------------------------------------------------------------------------- CLI


def _int_list(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None


def _str_list(text: str) -> tuple[str, ...]:
    return tuple(v.strip() for v in text.split(",") if v.strip())


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="minmpc sweep", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenario", default=DEFAULT_SCENARIO,
                   help=f"base scenario: TOML file or built-in name (default {DEFAULT_SCENARIO}); "
                        "its pilot and [blender].virtual_horizon are replaced per point")
    p.add_argument("--nb", type=_int_list, default=DEFAULT_NB,
                   help=f"virtual horizons N_b, comma-separated intervals of Δt = 15 ms, each in 1..N={HORIZON_N} "
                        f"(default {','.join(map(str, DEFAULT_NB))})")
    p.add_argument("--pilots", type=_str_list, default=DEFAULT_PILOTS,
                   help=f"emulated pilots, comma-separated, from {','.join(PILOT_PROFILES)} "
                        f"(default {','.join(DEFAULT_PILOTS)})")
    p.add_argument("--steps", type=int, default=None,
                   help="15 ms controller steps per run (default: the scenario's duration, 1333 = 20 s)")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1,
                   help=f"local process-pool size (default os.cpu_count() = {os.cpu_count()}; "
                        "ignored with --scheduler)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="run on a Dask cluster, e.g. tcp://127.0.0.1:8786 (needs minmpc[cluster]; default: "
                        "local pool); only 127.0.0.1/localhost unless --allow-remote")
    p.add_argument("--allow-remote", action="store_true",
                   help="accept a non-loopback scheduler (its workers must see --out and the scenario "
                        "at the same paths)")
    p.add_argument("--no-deadline", action="store_true",
                   help="deadline ∞: no RTI step counts as an overrun, so runs are reproducible "
                        "(default: the scenario's deadline, else Δt = 15 ms)")
    add_rotor_factor_option(p)
    p.add_argument("--quiet", action="store_true", help="no progress bar (it is also off when stderr is not a TTY)")
    p.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv for debug)")
    p.add_argument("--out", required=True, metavar="DIR",
                   help="sweep directory: DIR/<pilot>-nb<N_b>/, sweep.csv, sweep.json, fig7_solve_times.png")
    return p


def _fmt(v: object, spec: str) -> str:
    return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, spec)


def _print_table(result: SweepResult) -> None:
    from rich.console import Console
    from rich.markup import escape
    from rich.table import Table

    table = Table(title=f"minmpc sweep: {result.spec.scenario.stem}, {len(result.points)} points, "
                        f"{result.wall_s:.1f} s wall")
    for name in ("pilot", "N_b", "outcome", "max dev [m]", "outside tube [%]", "λ mean",
                 "RTI median [ms]", "RTI p99 [ms]", "collided", "wall [s]"):
        # escape: rich would read "[m]" or "[ms]" as markup tags and drop the units
        text = name in ("pilot", "outcome")
        # names and outcomes stay whole on a narrow terminal; the numeric headers may wrap instead
        table.add_column(escape(name), justify="left" if text else "right", no_wrap=text,
                         min_width=11 if text else None)
    for p in result.points:
        r = p.row()
        frac = r["fraction_outside_tube"]
        table.add_row(p.pilot, str(p.nb), p.outcome.value, _fmt(r["max_deviation_m"], ".3f"),
                      _fmt(None if frac is None else 100 * frac, ".1f"), _fmt(r["lambda_mean"], ".3f"),
                      _fmt(r["rti_median_ms"], ".2f"), _fmt(r["rti_p99_ms"], ".2f"),
                      "-" if r["collided"] is None else ("yes" if r["collided"] else "no"), _fmt(p.wall_s, ".1f"))
    console = Console()
    if not console.is_terminal:
        console = Console(width=160)  # a pipe gets 80 columns by default, too narrow for ten columns
    console.print(table)
    for p in result.failed:
        console.print(f"failed: pilot={p.pilot} N_b={p.nb}: {p.error}", markup=False, highlight=False)


def main(argv: list[str] | None = None) -> int:
    """``minmpc sweep``: 0 if every point ran, 1 if any failed or Ctrl-C, 2 on bad arguments."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse exits 2 on bad arguments and 0 for --help
        return int(exc.code or 0)
    from minmpc.logsetup import configure
    from minmpc.sim.scenario import resolve_scenario

    configure(args.verbose)
    try:
        spec = SweepSpec(scenario=resolve_scenario(args.scenario), out_dir=Path(args.out), nb=args.nb,
                         pilots=args.pilots, steps=args.steps, deadline=not args.no_deadline,
                         workers=args.workers, scheduler=args.scheduler, allow_remote=args.allow_remote,
                         rotor_factor=args.rotor_factor)
    except ValueError as exc:
        print(f"minmpc sweep: {exc}", file=sys.stderr)
        return 2
    if spec.scheduler:
        try:
            _import_distributed()  # lazily: the cluster extra is optional
        except SweepError as exc:
            print(f"minmpc sweep: {exc}", file=sys.stderr)
            return 2
    try:
        result = run_sweep(spec, progress=not args.quiet)
    except SweepError as exc:
        print(f"minmpc sweep: {exc}", file=sys.stderr)
        return 1
    _print_table(result)
    return 0 if result.ok else 1


if __name__ == "__main__":
    sys.exit(main())
