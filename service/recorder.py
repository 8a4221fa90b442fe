"""The service's step recorder: summary, MCAP step log and Zenoh telemetry, in a process of its own.

The control loop's business is the command; what it leaves behind — the
collision check of the step for the record, the running summary, the MCAP
step log, the Zenoh topics, the timing histograms — is the recorder's.  As in
PX4, where the logger is a task of its own, the recorder runs beside the
loop: ``minmpc service`` starts ``python -m minmpc.service.recorder`` and hands
it each step over a pipe (:class:`RecorderProcess`), so none of that work,
nor a slow disk or a stuck Zenoh peer, can delay a command, and a service
killed outright still leaves a closed, readable log and a summary.

The pipe carries length-prefixed frames:

* ``STEP`` — one step as float64 values in the fixed :data:`STEP_LAYOUT`
  (named slices; N is the horizon) — about 2.9 kB, one ``write`` of fewer
  than ``PIPE_BUF`` bytes;
* ``HEALTH`` / ``CONFIG`` / ``FINAL`` — JSON: the ``health`` topic's payload,
  the parameter set the ``config`` queryable answers with, and the run's
  outcome, wall time and blend mode.

The service never wakes the recorder: its pipe is non-blocking and the
recorder polls it every :data:`POLL_S` (a ``write`` to a pipe nobody waits on
costs about a microsecond; waking a process on the other CPU costs this VM
tens).  Telemetry therefore reaches Zenoh up to ``POLL_S`` after its step.
If the pipe is full (the recorder stalled), a lockstep service waits for it
up to :data:`FULL_WAIT_S` — simulated time waits, nothing is lost — and a
real-time service drops the step from the record rather than wait; dropped
steps are counted (``recorder.steps_dropped`` in ``service-counters.json``)
and logged.  A recorder that died is logged once and the service flies on.

At the end of the pipe (the service closed it or died) the recorder writes
the summary (the MCAP summary record and ``summary.json``), closes the log
and the Zenoh session and exits.  It ignores SIGINT: Ctrl-C in a terminal
goes to the whole process group, and the recorder must outlive the service
long enough to record its last steps.

:class:`Recorder` is the same work in the calling process (the recorder
process runs one; tests that drive :class:`~minmpc.service.daemon.ControlService`
step by step use one directly).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import os
import select
import signal
import struct
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from minmpc import __version__
from minmpc.layout import TUBE_RADIUS_DEFAULT_M
from minmpc.model import StateIndex
from minmpc.ocp import SolveStatus
from minmpc.safety import SAFETY_MODES
from minmpc.proto import jsonwire
from minmpc.sim.world import World
from minmpc.summary import (StepRecord, SummaryAccumulator, TimingStats, blend_fields, solver_payload, state_fields,
                            step_message)

log = logging.getLogger("minmpc.service.recorder")

POLL_S = 0.01
"""The recorder reads the pipe this often (s): the most telemetry waits for Zenoh."""
FULL_WAIT_S = 2.0
"""A lockstep service waits this long (s) for a full pipe before it drops a step."""
READY_TIMEOUT_S = 60.0
"""Start-up (imports, the Zenoh session, the log file) must be done within this (s)."""
CLOSE_TIMEOUT_S = 30.0
"""After the pipe closes, the recorder must have written the summary within this (s)."""
NICE = 10
"""The recorder's scheduling niceness: below the loop's, as PX4's logger runs below its controllers, so that
on a machine with fewer cores than busy processes a command never waits for the record of an earlier step."""
PIPE_BYTES = 1 << 20
"""Pipe capacity asked of the kernel (Linux allows 1 MiB unprivileged): 256 pages, and a step frame takes a page
of its own (two do not fit in one), so 256 steps, 3.8 s of real time."""
MAX_PENDING_BYTES = 4 << 20
"""Frames the service holds back while the pipe is full, at most (then steps are dropped)."""

QP_STATUSES = tuple(s.value for s in SolveStatus)
"""``StepRecord.qp_status`` by its code on the wire (the position in :class:`minmpc.ocp.SolveStatus`)."""
OVERHEAD_PARTS = ("mavlink", "zenoh", "log", "record")
"""The service's per-step work besides the RTI by kind (summary ``service_overhead_split_ms``, plus ``other``):
MAVLink in and out on both links (parsing the state and the pilot's input excepted: they arrive before a step
or during the wait), the Zenoh hand-off, the step log, the step record and its hand-off to the recorder;
``other`` is the rest (pilot authority, stick mapping, the takeover limit, the timing itself; the
references and weights are the feedback phase's, the iterate's shift the preparation's).  With the
recorder in its own process, ``zenoh`` and ``log`` are the service's share of them (health and config
frames) and ``record`` is the step's hand-off."""
SPLIT_PARTS = (*OVERHEAD_PARTS, "other")

KIND_STEP, KIND_HEALTH, KIND_CONFIG, KIND_FINAL = 1, 2, 3, 4
_FRAME = struct.Struct("<IB")  # payload length, kind


class RecorderError(RuntimeError):
    """The recorder process did not start, or its pipe is unusable."""


class _Layout:
    """Named slices of a flat float64 vector (the step frame): defined once, used on both ends."""

    def __init__(self, fields: tuple[tuple[str, int], ...]) -> None:
        self.slices: dict[str, slice] = {}
        i = 0
        for name, n in fields:
            self.slices[name] = slice(i, i + n)
            i += n
        self.size = i

    def __getitem__(self, name: str) -> slice:
        return self.slices[name]


def step_layout(horizon_steps: int) -> _Layout:
    """The step frame for an N-step horizon: the record, the pilot's view, the timings, two (N+1, 3) paths."""
    n3 = (horizon_steps + 1) * 3
    return _Layout((
        ("k", 1), ("t_s", 1), ("xi", 16), ("ref_pos_m", 3), ("pilot_nu", 6), ("tau_nm", 4), ("mi_stage1", 6),
        ("lam", 1), ("d_res_m", 1), ("d_max_m", 1), ("d_sat_m", 1), ("prep_s", 1), ("feedback_s", 1),
        ("qp_status", 1), ("qp_iter", 1), ("failures", 1), ("overruns", 1), ("lam_held", 1),
        ("safety_mode", 1), ("tube_rows", 1), ("tube_active", 1), ("tube_slack_m", 1),
        ("sticks", 3), ("input_age_s", 1), ("stale", 1), ("tube_radius_m", 1),
        ("overhead_s", 1), ("overhead_cpu_s", 1), ("split_s", len(SPLIT_PARTS)),
        ("has_href", 1), ("pred_pos_m", n3), ("href_pos_m", n3)))


@dataclass(frozen=True)
class StepExtras:
    """What the recorder needs of a step besides its :class:`StepRecord`.

    ``sticks`` (roll, pitch, thrust) the normalized sticks the step used;
    ``input_age_s`` of the pilot input at the step (inf: none yet); ``stale``
    the command left later than one period after its state; ``tube_radius_m``
    MI_R at the step; ``overhead_s`` / ``overhead_cpu_s`` the step's work
    besides the RTI, wall and thread CPU, and ``split_s`` its wall time by
    :data:`SPLIT_PARTS`; ``pred_pos_m`` (N+1, 3) m the predicted positions,
    ``href_pos_m`` (N+1, 3) m the reference horizon (None: not prepared).
    """

    sticks: tuple[float, float, float]
    input_age_s: float
    stale: bool
    tube_radius_m: float
    overhead_s: float
    overhead_cpu_s: float
    split_s: tuple[float, ...]
    pred_pos_m: np.ndarray
    href_pos_m: np.ndarray | None


class StepWire:
    """Packs a step into the ``STEP`` frame's payload and back (:func:`step_layout`)."""

    def __init__(self, horizon_steps: int) -> None:
        self.horizon_steps = int(horizon_steps)
        self.layout = step_layout(self.horizon_steps)
        self._buf = np.zeros(self.layout.size)
        self.payload_bytes = self.layout.size * 8

    def pack(self, k: int, rec: StepRecord, ex: StepExtras) -> bytes:
        L, b = self.layout.slices, self._buf
        b[L["k"]] = k
        b[L["t_s"]] = rec.t_s
        b[L["xi"]] = rec.xi
        b[L["ref_pos_m"]] = rec.ref_pos_m
        b[L["pilot_nu"]] = rec.pilot_nu
        b[L["tau_nm"]] = rec.tau_nm
        b[L["mi_stage1"]] = rec.mi_stage1
        b[L["lam"].start:L["tube_slack_m"].stop] = (
            rec.lam, rec.d_res_m, rec.d_max_m, rec.d_sat_m, rec.prep_s, rec.feedback_s,
            QP_STATUSES.index(rec.qp_status), rec.qp_iter, rec.failures, rec.overruns, rec.lam_held,
            SAFETY_MODES.index(rec.safety_mode), rec.tube_rows, rec.tube_active, rec.tube_slack_m)
        b[L["sticks"].start:L["has_href"].stop] = (
            *ex.sticks, ex.input_age_s, ex.stale, ex.tube_radius_m, ex.overhead_s, ex.overhead_cpu_s, *ex.split_s,
            ex.href_pos_m is not None)
        b[L["pred_pos_m"]] = ex.pred_pos_m.reshape(-1)
        if ex.href_pos_m is not None:
            b[L["href_pos_m"]] = ex.href_pos_m.reshape(-1)
        return b.tobytes()

    def unpack(self, payload: bytes) -> tuple[int, StepRecord, StepExtras]:
        if len(payload) != self.payload_bytes:
            raise ValueError(f"step frame of {len(payload)} bytes, expected {self.payload_bytes} "
                             f"(horizon {self.horizon_steps})")
        v = np.frombuffer(payload, dtype=np.float64)
        L = self.layout.slices

        def s(name: str) -> float:
            return float(v[L[name].start])

        def a(name: str) -> np.ndarray:
            return v[L[name]].copy()

        code = int(s("qp_status"))
        if not 0 <= code < len(QP_STATUSES):
            raise ValueError(f"step frame with QP status code {code}")
        if not 0 <= int(s("safety_mode")) < len(SAFETY_MODES):
            raise ValueError(f"step frame with safety mode code {int(s('safety_mode'))}")
        rec = StepRecord(t_s=s("t_s"), xi=a("xi"), ref_pos_m=a("ref_pos_m"), pilot_nu=a("pilot_nu"),
                         tau_nm=a("tau_nm"), mi_stage1=a("mi_stage1"), lam=s("lam"), d_res_m=s("d_res_m"),
                         d_max_m=s("d_max_m"), d_sat_m=s("d_sat_m"), prep_s=s("prep_s"), feedback_s=s("feedback_s"),
                         qp_status=QP_STATUSES[code], qp_iter=int(s("qp_iter")), failures=int(s("failures")),
                         overruns=int(s("overruns")), clearance_m=math.nan, collided=False,
                         lam_held=bool(s("lam_held")), safety_mode=SAFETY_MODES[int(s("safety_mode"))],
                         tube_rows=int(s("tube_rows")), tube_active=int(s("tube_active")),
                         tube_slack_m=s("tube_slack_m"))
        n1 = self.horizon_steps + 1
        ex = StepExtras(sticks=tuple(float(x) for x in v[L["sticks"]]), input_age_s=s("input_age_s"),
                        stale=bool(s("stale")), tube_radius_m=s("tube_radius_m"), overhead_s=s("overhead_s"),
                        overhead_cpu_s=s("overhead_cpu_s"), split_s=tuple(float(x) for x in v[L["split_s"]]),
                        pred_pos_m=a("pred_pos_m").reshape(n1, 3),
                        href_pos_m=a("href_pos_m").reshape(n1, 3) if s("has_href") else None)
        return int(s("k")), rec, ex


def frame(kind: int, payload: bytes) -> bytes:
    return _FRAME.pack(len(payload), kind) + payload


# ------------------------------------------------------------------ the work


@dataclass(frozen=True)
class RecorderSettings:
    """What a :class:`Recorder` writes, and for which run.

    The recorder process's command line is these settings (:meth:`to_args`,
    :meth:`from_args`: one format, both ends here).  The tube radius is not one of them: each
    step brings the MI_R of its time (:class:`StepExtras`), the one path r takes; ``omega_min_khz``, ``omega_max_khz``,
    ``tau_max_nm`` the flying model's rotor-speed and torque bounds (kHz, N·m;
    its :class:`~minmpc.model.QuadrotorParams`) for the summary's ``bounds``; the ``zenoh_*`` fields as for
    :func:`minmpc.service.telemetry.load_zenoh_config`; ``verbose`` the log level
    as ``-v`` counts.
    """

    scenario: Path
    horizon_steps: int
    omega_min_khz: float
    omega_max_khz: float
    tau_max_nm: float
    out_dir: Path | None = None
    vehicle: str = "quad1"
    zenoh: bool = False
    metadata: tuple[tuple[str, str], ...] = ()
    blend: bool = True
    zenoh_config: Path | None = None
    zenoh_listen: str | None = None
    zenoh_connect: tuple[str, ...] | None = None
    zenoh_allow_remote: bool = False
    zenoh_allow_multicast: bool = False
    verbose: int = 0

    def __post_init__(self) -> None:
        if self.horizon_steps < 1:
            raise ValueError(f"RecorderSettings.horizon_steps must be >= 1, got {self.horizon_steps}")
        for name in ("omega_max_khz", "tau_max_nm"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"RecorderSettings.{name} must be positive, got {v}")
        if not (math.isfinite(self.omega_min_khz) and 0 <= self.omega_min_khz < self.omega_max_khz):
            raise ValueError(f"RecorderSettings.omega_min_khz must lie in [0, omega_max_khz), got {self.omega_min_khz}")

    def to_args(self) -> list[str]:
        """The recorder process's command line after ``--fd`` (:func:`build_parser`)."""
        args = ["--scenario", str(self.scenario), "--horizon-steps", str(self.horizon_steps),
                "--omega-min-khz", repr(self.omega_min_khz),
                "--omega-max-khz", repr(self.omega_max_khz), "--tau-max-nm", repr(self.tau_max_nm),
                "--metadata", json.dumps(dict(self.metadata)),
                "--vehicle", self.vehicle, *["-v"] * self.verbose]
        if self.out_dir is not None:
            args += ["--out", str(self.out_dir)]
        if not self.blend:
            args.append("--no-blend")
        if not self.zenoh:
            return [*args, "--no-zenoh"]
        if self.zenoh_config is not None:
            args += ["--zenoh-config", str(self.zenoh_config)]
        if self.zenoh_listen is not None:
            args += ["--zenoh-listen", self.zenoh_listen]
        if self.zenoh_connect == ():
            args.append("--zenoh-connect-none")
        for c in self.zenoh_connect or ():
            args += ["--zenoh-connect", c]
        if self.zenoh_allow_remote:
            args.append("--zenoh-allow-remote")
        if self.zenoh_allow_multicast:
            args.append("--zenoh-allow-multicast")
        return args

    @classmethod
    def from_args(cls, a: argparse.Namespace) -> "RecorderSettings":
        return cls(scenario=Path(a.scenario), horizon_steps=a.horizon_steps,
                   omega_min_khz=a.omega_min_khz, omega_max_khz=a.omega_max_khz, tau_max_nm=a.tau_max_nm,
                   out_dir=Path(a.out) if a.out else None, vehicle=a.vehicle, zenoh=not a.no_zenoh,
                   metadata=tuple(sorted(json.loads(a.metadata).items())), blend=not a.no_blend,
                   zenoh_config=a.zenoh_config, zenoh_listen=a.zenoh_listen,
                   zenoh_connect=() if a.zenoh_connect_none else None if a.zenoh_connect is None
                   else tuple(a.zenoh_connect),
                   zenoh_allow_remote=a.zenoh_allow_remote, zenoh_allow_multicast=a.zenoh_allow_multicast,
                   verbose=a.verbose)


def open_recorder(settings: RecorderSettings, scenario, config_provider: Callable[[], dict] | None = None,
                  ) -> "Recorder":
    """The :class:`Recorder` of ``settings`` for ``scenario`` (a loaded :class:`~minmpc.sim.scenario.Scenario`),
    with its Zenoh session if ``settings.zenoh``; the ``config`` queryable answers ``config_provider()``
    (default: the last :meth:`Recorder.set_config`)."""
    telemetry = None
    holder: list[Recorder] = []
    if settings.zenoh:
        from minmpc.service.telemetry import TelemetryPublisher, load_zenoh_config

        cfg = load_zenoh_config(settings.zenoh_config, settings.zenoh_listen,
                                None if settings.zenoh_connect is None else list(settings.zenoh_connect),
                                allow_multicast=settings.zenoh_allow_multicast,
                                allow_remote=settings.zenoh_allow_remote)
        # (opened before the log file: a Zenoh config that fails leaves no empty log behind)
        telemetry = TelemetryPublisher(cfg, settings.vehicle, config_provider=config_provider or (
            lambda: holder[0].config if holder else {}))
    holder.append(Recorder(settings, scenario.world, scenario.pilot.profile, scenario.name, telemetry))
    return holder[0]


HEALTH_IN_SUMMARY = ("late_stage_max", "skipped_states", "latency_compensated", "guess_resimulations")
"""The service's counts that the step records do not carry (``overruns`` they do): the latest stage of a late
plan flown, the states passed over for a newer one, the steps solved from a predicted state, and the guesses
re-simulated because they were no trajectory (proto/schemas/telemetry.schema.json)."""


class Recorder:
    """Steps in, record out: the collision check, the summary, the MCAP log, the Zenoh topics.

    ``world`` for the collision check of each step's position; ``pilot`` (its
    profile) and ``scenario_name`` for the summary; ``telemetry`` a
    :class:`~minmpc.service.telemetry.TelemetryPublisher` or None (:func:`open_recorder`
    builds one from the settings).
    """

    def __init__(self, settings: RecorderSettings, world: World, pilot: str, scenario_name: str,
                 telemetry=None) -> None:
        from minmpc.service.runlog import RunLogWriter

        self.settings = settings
        self.world = world
        self._pilot = pilot
        self._scenario_name = scenario_name
        self.telemetry = telemetry
        # (r: a placeholder until the first step, which brings MI_R, as every step does, before it is judged)
        self.summary = SummaryAccumulator(tube_radius_m=TUBE_RADIUS_DEFAULT_M, omega_min_khz=settings.omega_min_khz,
                                          omega_max_khz=settings.omega_max_khz, tau_max_nm=settings.tau_max_nm)
        self.overhead = TimingStats()
        self.overhead_cpu = TimingStats()
        self.split = {part: TimingStats() for part in SPLIT_PARTS}
        self.steps = 0
        self.config: dict = {}
        self._health: dict = {}  # the service's latest health payload: its deadline counts go into the summary
        self.writer = None
        if settings.out_dir is not None:
            settings.out_dir.mkdir(parents=True, exist_ok=True)
            self.writer = RunLogWriter(settings.out_dir / "log.mcap", validate=False, flush_every_steps=67,
                                       metadata=dict(settings.metadata))

    def add(self, k: int, rec: StepRecord, ex: StepExtras) -> StepRecord:
        """Record step ``k``; returns its record with the collision check filled in."""
        check = self.world.check(rec.xi[StateIndex.POS])
        rec = dataclasses.replace(rec, clearance_m=check.clearance_m, collided=check.collided)
        self.summary.tube_radius_m = ex.tube_radius_m  # each step judged against MI_R of its time
        self.summary.add(rec)
        self.steps += 1
        self.overhead.add(max(ex.overhead_s, 0.0))
        self.overhead_cpu.add(max(ex.overhead_cpu_s, 0.0))
        for part, v in zip(SPLIT_PARTS, ex.split_s):
            self.split[part].add(max(v, 0.0))
        if self.writer is not None:
            self.writer.write_step(step_message(k, rec))
        if self.telemetry is not None:
            self.telemetry.publish_many(telemetry_topics(k, rec, ex))
        return rec

    def health(self, payload: dict) -> None:
        self._health = payload
        if self.telemetry is not None:
            self.telemetry.publish("health", payload)

    def set_config(self, config: dict) -> None:
        self.config = dict(config)  # replaced whole: the queryable's thread reads one or the other

    def finish(self, outcome: str, wall_s: float, blend: bool) -> dict | None:
        """Write the summary (MCAP and ``summary.json``), close the log and Zenoh; returns the summary."""
        summary = None
        try:
            if self.steps:
                summary = self.summary.result(pilot=self._pilot, scenario=self._scenario_name, mode="sitl",
                                              blend=blend, wall_s=wall_s)
                summary["outcome"] = outcome
                if outcome == "collision":
                    # The simulator's report is the collision: its 1 ms plant can touch an obstacle between two
                    # of the states the service flew (or in one it passed over), and a summary that said
                    # collided: false beside outcome collision let a sweep point count as meeting the targets
                    summary["collided"] = True
                summary["service_overhead_ms"] = self.overhead.stats_ms()
                summary["service_overhead_cpu_ms"] = self.overhead_cpu.stats_ms()
                summary["service_overhead_split_ms"] = {part: st.stats_ms() for part, st in self.split.items()}
                for key in HEALTH_IN_SUMMARY:  # (the service sends its final health just before the outcome)
                    summary[key] = int(self._health.get(key, 0))
        except (ArithmeticError, ValueError) as exc:  # the steps already logged are kept: close the log anyway
            log.error("no summary of %d steps: %s", self.steps, exc)
            summary = None
        if self.writer is not None:
            if summary is not None:
                self.writer.write_summary(summary)
            self.writer.close()
        if summary is not None and self.settings.out_dir is not None:
            (self.settings.out_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
        if self.telemetry is not None:
            self.telemetry.close()
        return summary


def telemetry_topics(k: int, rec: StepRecord, ex: StepExtras) -> list[tuple[str, dict]]:
    """A step's Zenoh topics (``proto/schemas/telemetry``): state, pilot, command, blend, solver, prediction,
    reference (when the step had a reference horizon)."""
    base = {"t_s": rec.t_s, "step": k}
    xi = rec.xi  # arrays go as they are (jsonwire encodes NumPy); none of them is written to again
    roll, pitch, thrust = ex.sticks
    topics = [
        ("state", {**base, **state_fields(xi)}),
        ("pilot", {**base, "roll_rad": float(rec.pilot_nu[0]), "pitch_rad": float(rec.pilot_nu[1]),
                   "omega_khz": float(rec.pilot_nu[2]),
                   "sticks": {"roll": roll, "pitch": pitch, "thrust": thrust},
                   "input_age_s": None if math.isinf(ex.input_age_s) else float(ex.input_age_s)}),
        ("command", {**base, "tau_nm": rec.tau_nm, "mi_roll_rad": float(rec.mi_stage1[0]),
                     "mi_pitch_rad": float(rec.mi_stage1[1]), "mi_omega_khz": rec.mi_stage1[2:],
                     "stale_state": bool(ex.stale)}),
        ("blend", {**base, **blend_fields(rec)}),
        ("solver", {**base, **solver_payload(rec)}),
        ("prediction", {**base, "pos_m": np.ascontiguousarray(ex.pred_pos_m)}),
    ]
    if ex.href_pos_m is not None:
        topics.append(("reference", {**base, "pos_m": ex.href_pos_m}))
    return topics


# ----------------------------------------------------- the service's end of the pipe


class RecorderProcess:
    """Starts ``python -m minmpc.service.recorder`` and feeds it (the service side).

    ``settings`` its command line (:meth:`RecorderSettings.to_args`);
    ``block_when_full`` True (lockstep) waits up to :data:`FULL_WAIT_S` for a
    full pipe, False (real time) drops the step instead.  Counters:
    ``steps_sent``, ``steps_dropped``; ``lost`` once the recorder has gone.
    """

    def __init__(self, settings: RecorderSettings, *, block_when_full: bool) -> None:
        self.wire = StepWire(settings.horizon_steps)
        self.block_when_full = block_when_full
        self.steps_sent = 0
        self.steps_dropped = 0
        self.lost = False
        self._pending = bytearray()
        self._warned_at = -math.inf
        r, w = os.pipe()
        try:
            try:
                import fcntl

                fcntl.fcntl(w, fcntl.F_SETPIPE_SZ, PIPE_BYTES)
            except (ImportError, AttributeError, OSError) as exc:  # smaller pipe: more waiting, nothing lost
                log.debug("pipe size left at the default: %s", exc)
            os.set_blocking(w, False)
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "minmpc.service.recorder", "--fd", str(r), *settings.to_args()],
                pass_fds=(r,), stdin=subprocess.DEVNULL, stdout=subprocess.PIPE)
        except BaseException:
            os.close(w)
            raise
        finally:
            os.close(r)
        self._fd: int | None = w
        self._ready = False

    def wait_ready(self, timeout_s: float = READY_TIMEOUT_S) -> None:
        """Block until the recorder says it is recording; :class:`RecorderError` with its reason if not."""
        if self._ready:
            return
        out = self.proc.stdout
        deadline = time.monotonic() + timeout_s
        line = b""
        while not line.endswith(b"\n"):
            left = deadline - time.monotonic()
            if left <= 0:
                self._abort()
                raise RecorderError(f"the recorder did not start within {timeout_s:g} s")
            r, _, _ = select.select([out], [], [], left)
            if r:
                chunk = os.read(out.fileno(), 4096)
                if not chunk:
                    code = self.proc.wait(5)
                    raise RecorderError(f"the recorder exited with status {code} before it was ready"
                                        + (f": {line.decode(errors='replace').strip()}" if line else ""))
                line += chunk
        try:
            msg = json.loads(line)
        except ValueError:
            msg = {"ready": False, "error": line.decode(errors="replace").strip()}
        if not msg.get("ready"):
            self._abort()
            raise RecorderError(f"the recorder failed to start: {msg.get('error', 'no reason given')}")
        self._ready = True

    def _abort(self) -> None:
        self._close_fd()
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(5)

    def _close_fd(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    def _drain(self) -> bool:
        """Write what is pending; True when nothing is."""
        while self._pending and self._fd is not None:
            try:
                n = os.write(self._fd, self._pending)
            except BlockingIOError:
                return False
            except (BrokenPipeError, OSError) as exc:
                self._on_lost(exc)
                return True
            del self._pending[:n]
        return True

    def _on_lost(self, exc: BaseException) -> None:
        if not self.lost:
            self.lost = True
            log.error("the recorder is gone (%s): no more steps are logged, summarized or published on Zenoh; "
                      "the service flies on", exc)
        self._pending.clear()
        self._close_fd()

    def _write(self, data: bytes, droppable: bool) -> bool:
        if self.lost or self._fd is None:
            return False
        if not self._pending:
            try:
                n = os.write(self._fd, data)
            except BlockingIOError:
                n = 0
            except (BrokenPipeError, OSError) as exc:
                self._on_lost(exc)
                return False
            if n == len(data):
                return True
            data = data[n:]
        elif not self._drain() and droppable and len(self._pending) + len(data) > MAX_PENDING_BYTES:
            if not self.block_when_full or not self._wait_writable():
                return self._drop()
        self._pending += data
        self._drain()
        return True

    def _wait_writable(self) -> bool:
        deadline = time.monotonic() + FULL_WAIT_S
        while not self._drain():
            left = deadline - time.monotonic()
            if left <= 0:
                return False
            select.select([], [self._fd], [], left)
        return True

    def _drop(self) -> bool:
        self.steps_dropped += 1
        now = time.monotonic()
        if now - self._warned_at >= 1.0:
            self._warned_at = now
            log.warning("recorder pipe full: step dropped from the record (%d so far)", self.steps_dropped)
        return False

    def add(self, k: int, rec: StepRecord, ex: StepExtras) -> None:
        if self._write(frame(KIND_STEP, self.wire.pack(k, rec, ex)), droppable=True):
            self.steps_sent += 1

    def health(self, payload: dict) -> None:
        self._write(frame(KIND_HEALTH, jsonwire.dumps(payload)), droppable=False)

    def set_config(self, config: dict) -> None:
        self._write(frame(KIND_CONFIG, jsonwire.dumps(config)), droppable=False)

    def finish(self, outcome: str, wall_s: float, blend: bool, timeout_s: float = CLOSE_TIMEOUT_S) -> int | None:
        """Send the outcome, close the pipe and wait for the summary; returns the recorder's exit status."""
        self._write(frame(KIND_FINAL, jsonwire.dumps({"outcome": outcome, "wall_s": wall_s, "blend": blend})),
                    droppable=False)
        deadline = time.monotonic() + timeout_s
        while self._pending and self._fd is not None and time.monotonic() < deadline:
            if not self._drain():
                select.select([], [self._fd], [], max(deadline - time.monotonic(), 0.0))
        self._close_fd()
        try:
            code = self.proc.wait(max(deadline - time.monotonic(), 0.1))
        except subprocess.TimeoutExpired:
            log.error("the recorder did not finish within %.0f s: stopped; the summary may be missing", timeout_s)
            self.proc.kill()
            return self.proc.wait(5)
        finally:
            if self.proc.stdout is not None:
                self.proc.stdout.close()
        if code != 0:
            log.error("the recorder exited with status %d", code)
        return code

    def counters(self) -> dict:
        return {"steps_sent": self.steps_sent, "steps_dropped": self.steps_dropped, "lost": self.lost}


# ------------------------------------------------------------------ the process


class _Reader:
    """Frames from the non-blocking read end, polled (never woken by the writer)."""

    def __init__(self, fd: int) -> None:
        self.fd = fd
        os.set_blocking(fd, False)
        self._buf = bytearray()
        self.eof = False

    def frames(self) -> list[tuple[int, bytes]]:
        while True:
            try:
                chunk = os.read(self.fd, PIPE_BYTES)
            except BlockingIOError:
                break
            if not chunk:
                self.eof = True
                break
            self._buf += chunk
        out = []
        b, i = self._buf, 0
        while len(b) - i >= _FRAME.size:
            n, kind = _FRAME.unpack_from(b, i)
            if len(b) - i - _FRAME.size < n:
                break
            out.append((kind, bytes(b[i + _FRAME.size:i + _FRAME.size + n])))
            i += _FRAME.size + n
        del b[:i]
        return out


def serve(fd: int, recorder: Recorder, wire: StepWire, *, poll_s: float = POLL_S,
          clock: Callable[[], float] = time.monotonic) -> dict | None:
    """Record what arrives on ``fd`` until its end; returns the summary written (None: no steps)."""
    reader = _Reader(fd)
    final: dict = {}
    t0 = clock()
    bad = 0
    while True:
        for kind, payload in reader.frames():
            try:
                if kind == KIND_STEP:
                    recorder.add(*wire.unpack(payload))
                elif kind == KIND_HEALTH:
                    recorder.health(json.loads(payload))
                elif kind == KIND_CONFIG:
                    recorder.set_config(json.loads(payload))
                elif kind == KIND_FINAL:
                    final = json.loads(payload)
                else:
                    raise ValueError(f"unknown frame kind {kind}")
            except (ValueError, TypeError, KeyError) as exc:  # counted, logged, the rest still recorded
                bad += 1
                log.error("recorder frame of kind %d rejected (%d so far): %s", kind, bad, exc)
        if reader.eof:
            break
        time.sleep(poll_s)
    if not final:
        log.warning("the service closed the recorder's pipe without an outcome (it died?): recorded as "
                    "interrupted")
    return recorder.finish(str(final.get("outcome", "interrupted")), float(final.get("wall_s", clock() - t0)),
                           bool(final.get("blend", recorder.settings.blend)))


def build_parser() -> argparse.ArgumentParser:
    from minmpc.service.telemetry import add_zenoh_arguments

    p = argparse.ArgumentParser(
        prog="python -m minmpc.service.recorder",
        description="The step recorder of a minmpc service (started by `minmpc service`, not by hand): reads "
                    "steps from a pipe, writes log.mcap and summary.json, publishes the Zenoh telemetry. Exits "
                    "when the pipe closes.")
    p.add_argument("--fd", type=int, required=True, help="the read end of the service's pipe (an inherited fd)")
    p.add_argument("--scenario", required=True, help="scenario file (its world for the collision check)")
    p.add_argument("--horizon-steps", type=int, required=True, help="the controller's N (the step frame's size)")
    p.add_argument("--omega-min-khz", type=float, required=True, help="the model's lower rotor-speed bound, kHz")
    p.add_argument("--omega-max-khz", type=float, required=True, help="the model's upper rotor-speed bound, kHz")
    p.add_argument("--tau-max-nm", type=float, required=True, help="the model's rotor-torque bound, N·m")
    p.add_argument("--out", default=None, help="write log.mcap and summary.json here (default: neither)")
    p.add_argument("--metadata", default="{}", help="MCAP metadata, a JSON object of strings")
    p.add_argument("--no-blend", action="store_true", help="the run starts with MI_NO_BLEND = 1")
    p.add_argument("--vehicle", default="quad1", help="vehicle id in Zenoh keys (default quad1)")
    p.add_argument("--no-zenoh", action="store_true", help="publish nothing on Zenoh")
    add_zenoh_arguments(p)
    p.add_argument("--zenoh-connect-none", action="store_true",
                   help="replace the config file's connect endpoints with none (the service's connect=())")
    p.add_argument("-v", "--verbose", action="count", default=0, help="more log output")
    return p


def main(argv: list[str] | None = None) -> int:
    from minmpc.heap import settle_heap
    from minmpc.logsetup import configure
    from minmpc.sim.scenario import load_scenario

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the service ends us by closing the pipe (module docstring)
    args = build_parser().parse_args(argv)
    configure(args.verbose)
    try:
        os.nice(NICE)
    except OSError as exc:  # (not allowed here: the record is the same, only less polite)
        log.debug("niceness unchanged: %s", exc)

    def say(msg: dict) -> None:
        sys.stdout.write(json.dumps(msg) + "\n")
        sys.stdout.flush()

    try:
        settings = RecorderSettings.from_args(args)
        recorder = open_recorder(settings, load_scenario(settings.scenario))
    except Exception as exc:  # noqa: BLE001 - whatever it is, the service must hear why we cannot record
        say({"ready": False, "error": f"{type(exc).__name__}: {exc}"})
        return 2
    say({"ready": True, "pid": os.getpid(), "version": __version__})
    settle_heap()
    serve(args.fd, recorder, StepWire(settings.horizon_steps))
    return 0


if __name__ == "__main__":
    sys.exit(main())
