"""Live Zenoh telemetry as a Rerun recording (:class:`LiveRecorder`, :func:`record_live`); see
:mod:`minmpc.rerunrec`."""

from __future__ import annotations

import collections
import logging
import math
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from minmpc.proto.telemetry import (
    DEFAULT_ENDPOINT,
    TelemetrySchemaError,
    decode,
    parse_telemetry_key,
    telemetry_key,
    validate_vehicle,
)



from minmpc.rerunscene import (
    _C_PREDICTION, _C_REFERENCE, _C_REFERENCE_NOW, _close_recording, DEFAULT_POLL_S, import_rerun, LIVE_TOPICS,
    _log_vehicle_statics, MAX_QUEUE, _nanos, _open_recording, _prepare_out, quaternion_xyzw, RerunInputError,
    STEP_TIMELINE, TIMELINE, _Trail,
)

log = logging.getLogger("minmpc.rerunrec")  # (one logger for the Rerun tools, as before the split)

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
