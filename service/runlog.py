"""Per-step run log: MCAP with JSON-schema'd JSON messages, and its CSV export.

File layout (what Foxglove and the ``mcap`` CLI read):

* profile ``""``; one metadata record ``"minmpc"`` (schema version, minmpc
  version, creation time and the caller's entries: scenario, pilot, ...);
* topic :data:`STEP_TOPIC` (``/minmpc/step``), schema ``minmpc.Step``
  (encoding ``jsonschema``, data = ``proto/schemas/step.schema.json``), message
  encoding ``json``: one message per controller step with
  ``log_time = publish_time = round(t_s * 1e9)`` ns and ``sequence = step``;
* topic :data:`SUMMARY_TOPIC` (``/minmpc/summary``), schema ``minmpc.Summary``:
  at most one message, written by :meth:`RunLogWriter.write_summary`.

Crash tolerance: messages are grouped in chunks of about ``chunk_size``
uncompressed bytes; the file object is flushed each time a chunk is written (and
right after the header and metadata), so a run killed with SIGKILL leaves a file
whose complete chunks :func:`read_steps` still returns (it warns and stops at
the cut). Pass ``flush_every_steps`` to bound the loss further (at the cost of
smaller chunks and worse compression).
"""

from __future__ import annotations

import csv
import json
import logging
import math
import struct
from collections.abc import Iterator, Mapping
from datetime import datetime, timezone
from importlib.metadata import PackageNotFoundError
from importlib.metadata import version as _dist_version
from pathlib import Path
from typing import IO, Any

from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader, make_reader
from mcap.records import Message
from mcap.writer import CompressionType, Writer

from minmpc.proto import jsonwire
from minmpc.proto.logschema import (
    NO_OBSTACLES_CLEARANCE_M,
    SCHEMA_VERSION,
    STEP_SCHEMA_NAME,
    SUMMARY_SCHEMA_NAME,
    LogSchemaError,
    schema_bytes,
    validate_step,
    validate_summary,
)

log = logging.getLogger(__name__)

STEP_TOPIC = "/minmpc/step"
SUMMARY_TOPIC = "/minmpc/summary"
METADATA_NAME = "minmpc"
EXAMPLE_DT_S = 0.015

_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}

# What a cut file can raise while it is read linearly (the mcap reader's own
# errors, CRCValidationError (a ValueError), short struct reads, decompression).
_TRUNCATION_ERRORS: tuple[type[BaseException], ...] = (McapError, ValueError, struct.error, EOFError, OSError)
try:
    import zstandard as _zstd

    _TRUNCATION_ERRORS += (_zstd.ZstdError,)
except ImportError:  # pragma: no cover - zstandard is a dependency of mcap
    pass


def _minmpc_version() -> str:
    try:
        return _dist_version("minmpc")
    except PackageNotFoundError:  # pragma: no cover - running from a bare checkout
        return "unknown"


def _encode(kind: str, msg: Mapping[str, Any]) -> bytes:
    try:
        return jsonwire.dumps(msg)
    except jsonwire.NonFiniteError as exc:  # NaN or inf somewhere: say where
        raise LogSchemaError(kind, exc.paths) from None


def _time_ns(t_s: float) -> int:
    ns = round(t_s * 1e9)
    if ns < 0:
        raise LogSchemaError("step", [("t_s", f"{t_s!r} is negative")])
    return ns


class RunLogWriter:
    """Write one run's per-step log as MCAP; use as a context manager.

    ``metadata`` (string keys and values, e.g. scenario, pilot) goes into the
    ``"minmpc"`` metadata record together with ``schema_version``,
    ``minmpc_version`` and ``created_utc``. ``chunk_size`` is the uncompressed
    chunk size in bytes; ``compression`` is ``"zstd"``, ``"lz4"`` or ``"none"``.
    ``validate`` (default for :meth:`write_step` / :meth:`write_summary`)
    checks each message against its schema, as serialized (so numpy arrays and
    tuples are accepted and checked as the JSON arrays they become).
    """

    def __init__(
        self,
        path: Path | str,
        *,
        metadata: Mapping[str, str] | None = None,
        chunk_size: int = 256 * 1024,
        compression: str = "zstd",
        validate: bool = True,
        flush_every_steps: int | None = None,
    ):
        if compression not in _COMPRESSION:
            raise ValueError(f"compression must be one of {sorted(_COMPRESSION)}, got {compression!r}")
        if chunk_size <= 0:
            raise ValueError(f"chunk_size must be positive, got {chunk_size}")
        if flush_every_steps is not None and flush_every_steps <= 0:
            raise ValueError(f"flush_every_steps must be positive or None, got {flush_every_steps}")
        meta = {
            "schema_version": str(SCHEMA_VERSION),
            "minmpc_version": _minmpc_version(),
            "created_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        }
        for k, v in (metadata or {}).items():
            if not isinstance(k, str) or not isinstance(v, str):
                raise TypeError(f"metadata must map str to str, got {k!r}: {v!r}")
            meta[k] = v

        self.path = Path(path)
        self.validate = validate
        self.flush_every_steps = flush_every_steps
        self.steps_written = 0
        self.summary_written = False
        self._closed = False
        self._last_time_ns = 0

        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file: IO[bytes] = open(self.path, "wb")
        try:
            self._writer = Writer(self._file, chunk_size=chunk_size, compression=_COMPRESSION[compression])
            self._writer.start(profile="", library=f"minmpc/{_minmpc_version()}")
            self._writer.add_metadata(METADATA_NAME, meta)
            step_schema_id = self._writer.register_schema(STEP_SCHEMA_NAME, "jsonschema", schema_bytes("step"))
            summary_schema_id = self._writer.register_schema(
                SUMMARY_SCHEMA_NAME, "jsonschema", schema_bytes("summary")
            )
            self._step_channel = self._writer.register_channel(STEP_TOPIC, "json", step_schema_id)
            self._summary_channel = self._writer.register_channel(SUMMARY_TOPIC, "json", summary_schema_id)
            self._file.flush()
            self._flushed_pos = self._file.tell()
        except BaseException:
            self._file.close()
            raise
        log.debug("run log %s opened (chunk_size=%d, compression=%s)", self.path, chunk_size, compression)

    # -- context manager ---------------------------------------------------------------------------
    def __enter__(self) -> RunLogWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close()

    @property
    def closed(self) -> bool:
        return self._closed

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError(f"run log {self.path} is closed")

    def _flush_if_chunk_written(self) -> None:
        # The mcap writer writes a chunk to the file only when it finalizes it,
        # so a moved file position means a new complete chunk: push it to the OS.
        pos = self._file.tell()
        if pos != self._flushed_pos:
            self._file.flush()
            self._flushed_pos = pos

    # -- writing -----------------------------------------------------------------------------------
    def write_step(self, msg: Mapping[str, Any], *, validate: bool | None = None) -> None:
        """Append one ``minmpc.Step`` message (see ``proto/schemas/step.schema.json``)."""
        self._check_open()
        data = _encode("step", msg)
        if self.validate if validate is None else validate:
            validate_step(json.loads(data))
        t_ns = _time_ns(msg["t_s"])
        self._writer.add_message(
            self._step_channel, log_time=t_ns, data=data, publish_time=t_ns, sequence=int(msg["step"]) & 0xFFFFFFFF
        )
        self._last_time_ns = max(self._last_time_ns, t_ns)
        self.steps_written += 1
        if self.flush_every_steps is not None and self.steps_written % self.flush_every_steps == 0:
            self._writer.flush()  # finalizes the open chunk and flushes the file
            self._flushed_pos = self._file.tell()
        else:
            self._flush_if_chunk_written()

    def write_summary(self, d: Mapping[str, Any], *, validate: bool | None = None) -> None:
        """Write the run summary (once), stamped with the last step's time."""
        self._check_open()
        if self.summary_written:
            raise RuntimeError(f"run log {self.path} already has a summary")
        data = _encode("summary", d)
        if self.validate if validate is None else validate:
            validate_summary(json.loads(data))
        self._writer.add_message(
            self._summary_channel, log_time=self._last_time_ns, data=data, publish_time=self._last_time_ns
        )
        self.summary_written = True
        self._flush_if_chunk_written()

    def close(self) -> None:
        """Finish the MCAP file (summary section, footer) and close it; idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            self._writer.finish()
        finally:
            self._file.close()
        log.debug("run log %s closed: %d steps, summary=%s", self.path, self.steps_written, self.summary_written)


# -- reading ---------------------------------------------------------------------------------------
def _iter_topic(path: Path | str, topic: str) -> Iterator[Message]:
    """Messages of ``topic`` in file order; on a cut file, those before the cut (with a warning)."""
    path = Path(path)
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        try:
            indexed = reader.get_summary() is not None
        except _TRUNCATION_ERRORS as e:
            indexed = False
            log.warning("run log %s has no valid summary section (%s: %s); it was probably cut: "
                        "reading it linearly up to its last complete chunk", path, type(e).__name__, e)
        if indexed:
            for _schema, _channel, message in reader.iter_messages(topics=[topic], log_time_order=False):
                yield message
            return
        f.seek(0)
        count = 0
        try:
            for _schema, _channel, message in NonSeekingReader(f, validate_crcs=True).iter_messages(
                topics=[topic], log_time_order=False
            ):
                count += 1
                yield message
        except _TRUNCATION_ERRORS as e:
            log.warning("run log %s ends in an incomplete record (%s: %s): stopped after %d %s messages",
                        path, type(e).__name__, e, count, topic)


def read_steps(path: Path | str) -> Iterator[dict]:
    """The step messages of a run log, in file (= step) order, as dicts.

    A cut file (no footer) is read linearly up to its last complete chunk, with a
    warning; a file that is not MCAP at all raises :class:`mcap.exceptions.McapError`.
    """
    for message in _iter_topic(path, STEP_TOPIC):
        yield json.loads(message.data)


def read_summary(path: Path | str) -> dict | None:
    """The run summary, or ``None`` if the log has none (a run cut before its end)."""
    summary = None
    for message in _iter_topic(path, SUMMARY_TOPIC):
        summary = json.loads(message.data)
    return summary


def read_metadata(path: Path | str, name: str = METADATA_NAME) -> dict[str, str]:
    """The entries of metadata record ``name`` (``{}`` if absent)."""
    path = Path(path)
    out: dict[str, str] = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        try:
            records = list(reader.iter_metadata())
        except _TRUNCATION_ERRORS:
            # The seeking reader fell back to a linear read that hit the cut:
            # collect what precedes it (the metadata record is at the start).
            f.seek(0)
            records = []
            try:
                for record in NonSeekingReader(f).iter_metadata():
                    records.append(record)
            except _TRUNCATION_ERRORS as e:
                log.warning("run log %s ends in an incomplete record (%s: %s)", path, type(e).__name__, e)
    for record in records:
        if record.name == name:
            out.update(record.metadata)
    return out


# -- CSV export ------------------------------------------------------------------------------------
def flatten(msg: Mapping[str, Any], sep: str = "_") -> dict[str, Any]:
    """Flatten nested dicts and lists: ``pos_m[1]`` → ``pos_m_1``, ``pilot.roll_rad`` → ``pilot_roll_rad``."""
    out: dict[str, Any] = {}

    def walk(prefix: str, v: Any) -> None:
        if isinstance(v, Mapping):
            for k, w in v.items():
                walk(f"{prefix}{sep}{k}" if prefix else str(k), w)
        elif isinstance(v, (list, tuple)):
            for i, w in enumerate(v):
                walk(f"{prefix}{sep}{i}", w)
        else:
            if prefix in out:
                raise ValueError(f"flattened column {prefix!r} occurs twice")
            out[prefix] = v

    walk("", msg)
    return out


def _csv_value(v: Any) -> Any:
    if isinstance(v, bool):
        return int(v)  # 0/1: numeric tools read it as a number
    return v  # floats go through repr(): exact round trip


def step_columns() -> list[str]:
    """The ``steps.csv`` columns, in schema order."""
    return list(flatten(example_step(0)))


def export_csv(mcap_path: Path | str, out_dir: Path | str) -> list[Path]:
    """Write ``steps.csv`` (and ``summary.csv`` if the log has a summary) into ``out_dir``.

    Columns are :func:`flatten`-ed field names; booleans are written as 0/1.
    Returns the paths written.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    columns = step_columns()
    steps_path = out_dir / "steps.csv"
    n = 0
    with open(steps_path, "w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=columns, extrasaction="raise", lineterminator="\n")
        w.writeheader()
        for msg in read_steps(mcap_path):
            row = flatten(msg)
            if len(row) != len(columns):
                missing = sorted(set(columns) - set(row))
                raise ValueError(f"step {msg.get('step')} of {mcap_path} lacks columns {missing}")
            w.writerow({k: _csv_value(v) for k, v in row.items()})
            n += 1
    written = [steps_path]
    summary = read_summary(mcap_path)
    if summary is not None:
        row = {k: _csv_value(v) for k, v in flatten(summary).items()}
        summary_path = out_dir / "summary.csv"
        with open(summary_path, "w", newline="", encoding="utf-8") as f:
            w = csv.DictWriter(f, fieldnames=list(row), lineterminator="\n")
            w.writeheader()
            w.writerow(row)
        written.append(summary_path)
    log.info("exported %d steps of %s to %s", n, mcap_path, ", ".join(map(str, written)))
    return written


# -- examples (for tests and docs) -----------------------------------------------------------------
def example_step(step: int, *, dt_s: float = EXAMPLE_DT_S) -> dict:
    """A valid synthetic ``minmpc.Step`` message for step ``step`` (deterministic, non-round floats)."""
    t = step * dt_s
    s, c = math.sin(t), math.cos(t)
    pos = [0.5 * s, 0.5 * c - 0.5, 1.0 + 0.1 * s * c]
    ref = [0.5 * math.sin(t + 0.1), 0.5 * math.cos(t + 0.1) - 0.5, 1.0]
    lam = 0.5 + 0.5 * math.sin(0.3 * t) ** 2 * (1 if step % 2 else 0.9)
    hover = 1.5 + 0.01 * s
    return {
        "schema_version": SCHEMA_VERSION,
        "t_s": t,
        "step": step,
        "pos_m": pos,
        "euler_rad": [0.05 * s, -0.04 * c, 0.01 * t],
        "vel_body_mps": [0.5 * c, -0.5 * s, 0.01 * math.cos(2 * t)],
        "rate_body_radps": [0.1 * c, 0.2 * s, 0.01],
        "omega_khz": [hover + 0.001 * i for i in range(4)],
        "ref_pos_m": ref,
        "deviation_m": math.dist(pos, ref),
        "pilot": {"roll_rad": 0.06 * s, "pitch_rad": -0.05 * c, "omega_khz": [hover] * 4},
        "tau_nm": [0.01 + 1e-4 * i + 1e-5 * s for i in range(4)],
        "mi": {"roll_rad": 0.055 * s, "pitch_rad": -0.045 * c, "omega_khz": [hover - 0.002 * i for i in range(4)]},
        "blend": {"lambda": lam, "lambda_held": step == 0, "d_res_m": 0.1 * abs(s), "d_max_m": 0.5, "d_sat_m": 0.8},
        "solver": {
            "prep_ms": 1.0 + 0.1 * abs(s),
            "feedback_ms": 0.5 + 0.05 * abs(c),
            "total_ms": 1.5 + 0.1 * abs(s) + 0.05 * abs(c),
            "qp_status": "overrun" if step % 97 == 96 else "ok",
            "qp_iter": 3 + step % 5,
            "failures": 0,
            "overruns": (step + 1) // 97,
        },
        "clearance_m": NO_OBSTACLES_CLEARANCE_M if step % 50 == 0 else 0.8 + 0.3 * c,
        "collided": False,
        "safety": {"mode": "tube", "tube_rows": 50 if step % 3 else 0, "tube_active": step % 3,
                   "slack_m": 0.001 * (step % 3)},
    }


def example_summary(steps: int = 200, *, dt_s: float = EXAMPLE_DT_S) -> dict:
    """A valid synthetic ``minmpc.Summary``."""
    stats = {"median": 1.55, "p90": 1.6, "p99": 1.64, "max": 1.65}
    return {
        "schema_version": SCHEMA_VERSION,
        "pilot": "synthetic",
        "scenario": "example",
        "mode": "inproc",
        "blend": True,
        "duration_s": steps * dt_s,
        "steps": steps,
        "max_deviation_m": 0.051,
        "fraction_outside_tube": 0.0,
        "min_obstacle_clearance_m": 0.5,
        "collided": False,
        "lambda_mean": 0.62,
        "lambda_min": 0.5,
        "lambda_initial_hold": {"steps": 3, "lambda": 0.5},
        "rotor_speed_max_khz": 1.513,
        "rotor_speed_min_khz": 1.484,
        "torque_abs_max_nm": 0.0103,
        "bounds": {"omega_min_khz": 0.0, "omega_max_khz": 0.09, "tau_max_nm": 0.1285, "tolerance_fraction": 0.001,
                   "rotor_speed_max_fraction": 0.74, "rotor_at_bound_fraction": 0.0,
                   "torque_at_bound_fraction": 0.01, "torque_abs_max_fraction": 0.9975},
        "rti_ms": stats,
        "prep_ms": {"median": 1.05, "p90": 1.09, "p99": 1.1, "max": 1.1},
        "feedback_ms": {"median": 0.52, "p90": 0.54, "p99": 0.55, "max": 0.55},
        "qp_iter": {"mean": 5.0, "max": 7},
        "solver_failures": 0,
        "overruns": 2,
        "tube_radius_m": 0.2,
        "realtime_factor": 9.5,
        "outcome": "completed",
        "pilot_metrics": {"max_deviation_m": 0.3, "fraction_outside_tube": 0.25},
        "follow": {"rms_error_m": 0.02, "by_boundary_distance": [
            {"deviation_fraction_lo": 0.0, "deviation_fraction_hi": 0.25, "steps": 150, "mi_attitude_rms_rad": 0.05,
             "pilot_attitude_rms_rad": 0.052, "magnitude_ratio": 0.96, "correlation": 0.99},
            {"deviation_fraction_lo": 1.0, "deviation_fraction_hi": None, "steps": 1, "mi_attitude_rms_rad": 0.01,
             "pilot_attitude_rms_rad": 0.1, "magnitude_ratio": 0.1, "correlation": None}]},
    }


__all__ = [
    "METADATA_NAME",
    "STEP_TOPIC",
    "SUMMARY_TOPIC",
    "RunLogWriter",
    "example_step",
    "example_summary",
    "export_csv",
    "flatten",
    "read_metadata",
    "read_steps",
    "read_summary",
    "step_columns",
]
