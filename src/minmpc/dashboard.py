"""``minmpc telemetry`` — a live terminal dashboard of a running service's Zenoh telemetry.

It joins the service's Zenoh session as an independent peer (no router; the
same loopback-only configuration as ``minmpc watch``: multicast and gossip
scouting off, no listen endpoint, explicit ``tcp/127.0.0.1:PORT`` connect
endpoints), subscribes to ``minmpc/<vehicle>/telemetry/**`` and shows, a few
times a second:

* blending: λ_k (1 = pilot, 0 = task), d_res, d_max, d_sat [m]; the deviation
  ‖p − pʳ₀‖ [m] of the ``state`` topic's position from the ``reference``
  topic's first point (stage 0), both in the model frame (ENU, z up), paired by
  step; the pilot's normalized sticks and input age [s];
* solver: RTI preparation / feedback / total wall time [µs], QP status and
  iterations, cumulative failures and overruns, stale-state flag;
* link health (``health`` topic, 1 Hz): armed, authority, simulator link,
  rejected messages by reason and the reliability counters;
* per topic: samples received, rate [Hz] (received samples over a sliding
  window of about 5 s of the wall clock), age of the newest sample [s],
  undecodable samples, latest step.

Number formats: λ with 4 decimals (``0.8391``), distances in m with 3 decimals,
solver times in µs with 1 decimal, rates in Hz with 1 decimal, ages in s with
2 decimals, simulation time in s with 3 decimals.

Cost on the machine that runs the controller: the Zenoh callback only stamps
the receive time and appends the raw bytes to a bounded queue (a lock and a
deque append; never blocks Zenoh, which the service's publishers drive with
``CongestionControl.DROP`` anyway). The display thread drains the queue at
``--refresh-hz``: every sample counts towards its topic's rate and age, and
the newest sample of each topic per refresh is decoded and validated with
:func:`minmpc.proto.telemetry.decode`. Decoding all of them would cost about
a third of a core at 67 steps/s (``prediction`` and ``reference`` take ~1.6 ms
each to validate), so a bad payload is counted when it is the newest of its
topic at a refresh — a persistently broken topic always shows.

``--once`` (and any run whose stdout is not a terminal) prints one snapshot
as soon as every topic has been decoded at least once, waiting at most
``--timeout-s``. Exit codes: 0 ok; 1 not every topic arrived in time (what did
arrive is still printed; nothing at all: an error naming the key and
endpoints); 2 bad options.
"""

from __future__ import annotations

import argparse
import collections
import logging
import math
import os
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from rich.console import Console, Group, RenderableType
from rich.panel import Panel
from rich.table import Table
from rich.text import Text

from minmpc.cliconv import (EXIT_BAD_INPUT, EXIT_OK, EXIT_RUN_FAILED, add_common_options, configure_logging,
                            exit_codes_epilog, plain_text)
from minmpc.proto.telemetry import (
    DEFAULT_ENDPOINT,
    TOPICS,
    TelemetrySchemaError,
    decode,
    parse_telemetry_key,
    telemetry_wildcard,
    validate_topic,
    validate_vehicle,
)
from minmpc.signals import stop_on_signals

log = logging.getLogger(__name__)

DEFAULT_REFRESH_HZ = 4.0
DEFAULT_TIMEOUT_S = 10.0
RATE_WINDOW_S = 5.0
RATE_BUCKETS = 20
MAX_QUEUE = 4096
"""Samples buffered between two refreshes at most (67 steps/s x 8 topics / 4 Hz is ~130)."""
MISSING = "—"
UNKNOWN_TOPIC = "(unknown)"
"""Row of samples whose key is not ``minmpc/<vehicle>/telemetry/<topic>`` with a known topic."""


# ----------------------------------------------------------------- the model


class RateCounter:
    """Samples per second over a sliding window, in constant memory.

    Receive times (s, any monotonic clock) go into ``buckets`` fixed buckets of
    ``window_s / buckets`` s each (aligned to multiples of the bucket width),
    each holding its sample count and its first and last receive time. The
    rate at ``now`` uses the buckets that overlap ``(now - window_s, now]``:
    ``(n - 1) / (t_last - t_first)`` over their ``n`` samples, i.e. one over
    the mean interval — 50 samples at 0.00, 0.02, ..., 0.98 s give 50.0 Hz,
    five 1 Hz samples 1.0 Hz. None with fewer than two samples in the window
    (a stream that stopped shows None once its samples have left the window;
    until then the data age tells).
    """

    def __init__(self, window_s: float = RATE_WINDOW_S, buckets: int = RATE_BUCKETS) -> None:
        if not (window_s > 0 and math.isfinite(window_s)):
            raise ValueError(f"window_s must be a positive finite number of seconds, got {window_s!r}")
        if isinstance(buckets, bool) or not isinstance(buckets, int) or buckets < 2:
            raise ValueError(f"buckets must be an integer >= 2, got {buckets!r}")
        self.window_s = float(window_s)
        self.width_s = self.window_s / buckets
        self._index: list[int | None] = [None] * buckets
        self._count = [0] * buckets
        self._first = [0.0] * buckets
        self._last = [0.0] * buckets

    def add(self, t_s: float, n: int = 1) -> None:
        i = math.floor(t_s / self.width_s)
        slot = i % len(self._count)
        if self._index[slot] != i:  # a bucket from an earlier lap of the ring: reuse it
            self._index[slot] = i
            self._count[slot] = 0
            self._first[slot] = self._last[slot] = t_s
        self._count[slot] += n
        self._first[slot] = min(self._first[slot], t_s)
        self._last[slot] = max(self._last[slot], t_s)

    def rate_hz(self, now_s: float) -> float | None:
        i_now = math.floor(now_s / self.width_s)
        lo = i_now - len(self._count) + 1
        live = [k for k, i in enumerate(self._index) if i is not None and lo <= i <= i_now]
        n = sum(self._count[k] for k in live)
        if n < 2:
            return None
        span = max(self._last[k] for k in live) - min(self._first[k] for k in live)
        return (n - 1) / span if span > 0 else None


@dataclass
class TopicStats:
    """Reception statistics of one topic (wall-clock receive times, s)."""

    received: int = 0
    errors: int = 0
    last_rx_s: float | None = None
    last_error: str = ""
    rate: RateCounter = field(default_factory=RateCounter)

    def seen(self, rx_s: float, n: int = 1) -> None:
        self.received += n
        self.rate.add(rx_s, n)
        if self.last_rx_s is None or rx_s > self.last_rx_s:
            self.last_rx_s = rx_s


class DashboardModel:
    """Latest telemetry of one vehicle and per-topic reception statistics; constant memory.

    Not thread-safe: one thread (the display thread) feeds and renders it.
    Receive times are seconds of one monotonic clock (``clock``, default
    :func:`time.monotonic`), the same one :func:`render` reads ``now`` from.

    * :meth:`update` — a decoded, valid sample (the latest payload per topic is kept);
    * :meth:`count` — samples received but superseded before they were decoded
      (they count towards rate and age only);
    * :meth:`reject` — an undecodable sample (counted, reason kept);
    * :meth:`ingest` — raw bytes: decode with :func:`minmpc.proto.telemetry.decode`,
      then :meth:`update` or :meth:`reject`.
    """

    def __init__(self, vehicle: str, *, endpoints: Sequence[str] = (),
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.vehicle = validate_vehicle(vehicle)
        self.endpoints = tuple(endpoints)
        self.clock = clock
        self.latest: dict[str, dict[str, Any]] = {}
        self.stats: dict[str, TopicStats] = {t: TopicStats() for t in (*TOPICS, UNKNOWN_TOPIC)}
        self.queue_overflows = 0
        # deviation |p - p^r_0| [m]: from the newest state and reference of the same step
        self.deviation_m: float | None = None
        self.deviation_step: int | None = None
        self.max_deviation_m: float | None = None

    # -- feeding
    def update(self, topic: str, payload: Mapping[str, Any], rx_s: float) -> None:
        """One decoded sample of ``topic`` received at ``rx_s``."""
        validate_topic(topic)
        self.stats[topic].seen(rx_s)
        self.latest[topic] = dict(payload)
        if topic in ("state", "reference"):
            self._pair_deviation()

    def count(self, topic: str, rx_s: float, n: int = 1) -> None:
        """``n`` samples of ``topic`` received at ``rx_s`` and not decoded (a newer one was)."""
        validate_topic(topic)
        self.stats[topic].seen(rx_s, n)

    def reject(self, topic: str | None, rx_s: float, reason: str) -> None:
        """An undecodable sample (``topic`` None: its key named no known topic)."""
        st = self.stats[UNKNOWN_TOPIC if topic is None else validate_topic(topic)]
        st.seen(rx_s)
        st.errors += 1
        st.last_error = reason
        log.debug("undecodable %s sample: %s", topic or "telemetry", reason)

    def ingest(self, topic: str, data: bytes, rx_s: float) -> bool:
        """Decode and validate one raw sample; True if it was valid."""
        try:
            msg = decode(topic, data)
        except TelemetrySchemaError as exc:
            self.reject(topic, rx_s, str(exc))
            return False
        self.update(topic, msg, rx_s)
        return True

    def _pair_deviation(self) -> None:
        state, ref = self.latest.get("state"), self.latest.get("reference")
        if state is None or ref is None or state["step"] != ref["step"]:
            return  # the other half of this step has not arrived (yet): keep the last pair's value
        dev = math.dist(state["pos_m"], ref["pos_m"][0])
        self.deviation_m = dev
        self.deviation_step = int(state["step"])
        self.max_deviation_m = dev if self.max_deviation_m is None else max(self.max_deviation_m, dev)

    # -- queries
    def missing(self) -> list[str]:
        """Topics without a decoded sample yet, in :data:`TOPICS` order."""
        return [t for t in TOPICS if t not in self.latest]

    def complete(self) -> bool:
        return not self.missing()

    def total_received(self) -> int:
        return sum(st.received for st in self.stats.values())

    def total_errors(self) -> int:
        return sum(st.errors for st in self.stats.values())


# ------------------------------------------------------------------- render


def _f(value: Any, fmt: str, unit: str = "") -> str:
    if value is None:
        return MISSING
    return f"{value:{fmt}}" + (f" {unit}" if unit else "")


def _kv_table(title: str, rows: list[tuple[str, str | Text]]) -> Panel:
    t = Table.grid(padding=(0, 2))
    t.add_column(style="bold", no_wrap=True)
    t.add_column(overflow="fold")
    for k, v in rows:
        t.add_row(k, v)
    return Panel(t, title=title, title_align="left")


def _blend_panel(m: DashboardModel) -> Panel:
    b = m.latest.get("blend", {})
    p = m.latest.get("pilot", {})
    sticks = p.get("sticks")
    dev = _f(m.deviation_m, ".3f", "m")
    if m.deviation_step is not None:
        dev += f" (step {m.deviation_step})"
    rows = [
        ("λ", _f(b.get("lambda"), ".4f")),
        ("d_res", _f(b.get("d_res_m"), ".3f", "m")),
        ("d_max", _f(b.get("d_max_m"), ".3f", "m")),
        ("d_sat", _f(b.get("d_sat_m"), ".3f", "m")),
        ("deviation |p-r0|", dev),
        ("max deviation", _f(m.max_deviation_m, ".3f", "m")),
        ("sticks r/p/thr", MISSING if sticks is None else
         f"{sticks['roll']:+.3f} / {sticks['pitch']:+.3f} / {sticks['thrust']:.3f}"),
        ("pilot input age", _f(p.get("input_age_s"), ".3f", "s")),
    ]
    return _kv_table("blend", rows)


def _solver_panel(m: DashboardModel) -> Panel:
    s = m.latest.get("solver", {})
    c = m.latest.get("command", {})
    status = s.get("qp_status")
    status_text = Text(MISSING if status is None else status, style="green" if status == "ok" else "bold red")
    stale = c.get("stale_state")
    rows = [
        ("prep", _f(s.get("prep_us"), ".1f", "µs")),
        ("feedback", _f(s.get("feedback_us"), ".1f", "µs")),
        ("total", _f(s.get("total_us"), ".1f", "µs")),
        ("qp status", status_text),
        ("qp iterations", _f(s.get("qp_iter"), "d")),
        ("failures", _f(s.get("failures"), "d")),
        ("overruns", _f(s.get("overruns"), "d")),
        ("stale state", MISSING if stale is None else Text("yes" if stale else "no",
                                                            style="bold red" if stale else "")),
    ]
    return _kv_table("solver", rows)


_HEALTH_COUNTERS = ("rejected_inputs", "rejected_states", "pilot_loss_events", "sim_link_loss_events",
                    "stale_states", "controller_restarts", "stale_commands", "pilot_timeouts", "pilot_resends",
                    "takeovers", "solver_failures", "overruns")


def _health_panel(m: DashboardModel) -> Panel:
    h = m.latest.get("health")
    if h is None:
        return _kv_table("link health", [("health", MISSING)])
    authority = h["authority"]
    rejected = ", ".join(f"{k} {v}" for k, v in sorted(h["rejected"].items())) or "none"
    rows: list[tuple[str, str | Text]] = [
        ("armed", "yes" if h["armed"] else "no"),
        ("authority", Text(authority, style="green" if authority == "pilot" else "bold yellow")),
        ("sim link", Text("LOST", style="bold red") if h["sim_link_lost"] else Text("ok", style="green")),
        ("rejected", rejected),
        ("bad frames gcs/sim", f"{h['bad_frames']['gcs']} / {h['bad_frames']['sim']}"),
    ]
    rows += [(k.replace("_", " "), str(h[k])) for k in _HEALTH_COUNTERS]
    return _kv_table("link health", rows)


def _topics_table(m: DashboardModel, now_s: float) -> Table:
    t = Table(title="topics", title_justify="left", expand=False)
    for name, justify in (("topic", "left"), ("received", "right"), ("rate", "right"), ("age", "right"),
                          ("errors", "right"), ("step", "right")):
        t.add_column(name, justify=justify, no_wrap=True)
    for topic, st in m.stats.items():
        if topic == UNKNOWN_TOPIC and st.received == 0:
            continue
        age = None if st.last_rx_s is None else max(now_s - st.last_rx_s, 0.0)
        step = m.latest.get(topic, {}).get("step")
        t.add_row(topic, str(st.received), _f(st.rate.rate_hz(now_s), ".1f", "Hz"), _f(age, ".2f", "s"),
                  Text(str(st.errors), style="bold red" if st.errors else ""), _f(step, "d"))
    return t


def render(model: DashboardModel, now_s: float | None = None) -> RenderableType:
    """The dashboard of ``model`` at ``now_s`` (default ``model.clock()``) as a rich renderable."""
    now = model.clock() if now_s is None else now_s
    state = model.latest.get("state")
    health = model.latest.get("health")
    head = Text(f"minmpc telemetry  vehicle {model.vehicle}", style="bold")
    if model.endpoints:
        head.append(f"  via {', '.join(model.endpoints)}")
    if state is not None:
        head.append(f"  t {state['t_s']:.3f} s  step {state['step']}")
    elif health is not None:
        head.append(f"  t {health['t_s']:.3f} s  step {health['step']}")
    if not model.total_received():
        head.append("  waiting for telemetry…", style="yellow")
    grid = Table.grid(expand=True, padding=(0, 1))
    grid.add_column(ratio=1)
    grid.add_column(ratio=1)
    grid.add_row(_blend_panel(model), _solver_panel(model))
    grid.add_row(_health_panel(model), _topics_table(model, now))
    errors = model.total_errors()
    foot = Text(f"undecodable payloads: {errors}", style="bold red" if errors else "")
    last = next((st.last_error for st in model.stats.values() if st.errors), "")
    if last:
        foot.append(f" (last: {last[:200]})")
    if model.queue_overflows:
        foot.append(f"  queue overflows: {model.queue_overflows}", style="bold red")
    missing = model.missing()
    if missing and model.total_received():
        foot.append(f"  not yet seen: {', '.join(missing)}", style="yellow")
    return Group(head, grid, foot)


# ---------------------------------------------------------------- the feed


class TelemetryFeed:
    """Subscription to ``minmpc/<vehicle>/telemetry/**`` on an open Zenoh session.

    The Zenoh callback stamps the receive time (``clock``), copies the payload
    bytes and appends them to a bounded queue (``max_queue`` samples; when the
    display thread falls that far behind the oldest sample is dropped and
    counted in ``DashboardModel.queue_overflows``). :meth:`drain` moves what
    arrived into a :class:`DashboardModel`, decoding only the newest sample
    of each topic. :meth:`close` undeclares the subscriber (the session is the
    caller's).
    """

    def __init__(self, session: Any, vehicle: str, *, max_queue: int = MAX_QUEUE,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.key = telemetry_wildcard(vehicle)
        self._clock = clock
        self._lock = threading.Lock()
        self._queue: collections.deque[tuple[str, bytes, float]] = collections.deque()
        self._max_queue = max_queue
        self._overflows = 0
        self._sub = session.declare_subscriber(self.key, self._on_sample)
        log.info("subscribed to %s", self.key)

    def _on_sample(self, sample: Any) -> None:
        # Runs on a Zenoh thread: no decoding, no logging, nothing that can block.
        rx = self._clock()
        try:
            item = (str(sample.key_expr), sample.payload.to_bytes(), rx)
        except Exception:  # noqa: BLE001 - never raise into Zenoh
            item = ("", b"", rx)
        with self._lock:
            if len(self._queue) >= self._max_queue:
                self._queue.popleft()
                self._overflows += 1
            self._queue.append(item)

    def drain(self, model: DashboardModel) -> int:
        """Move the queued samples into ``model``; returns how many there were."""
        with self._lock:
            items = list(self._queue)
            self._queue.clear()
            model.queue_overflows = self._overflows
        newest: dict[str, tuple[bytes, float]] = {}
        for key, data, rx in items:
            try:
                _, topic = parse_telemetry_key(key)
            except ValueError as exc:
                model.reject(None, rx, str(exc))
                continue
            older = newest.get(topic)
            if older is not None:
                model.count(topic, older[1])
            newest[topic] = (data, rx)
        for topic, (data, rx) in newest.items():
            model.ingest(topic, data, rx)
        return len(items)

    def close(self) -> None:
        sub, self._sub = self._sub, None
        if sub is not None:
            try:
                sub.undeclare()
            except Exception as exc:  # noqa: BLE001
                log.debug("undeclaring the subscriber: %s", exc)


# ------------------------------------------------------------------- command


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="minmpc telemetry", description=plain_text(__doc__, paragraphs=1),
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog=exit_codes_epilog(EXIT_OK, EXIT_RUN_FAILED, EXIT_BAD_INPUT, say={
                                    EXIT_OK: "--once: every topic arrived; live: stopped by Ctrl-C/SIGTERM",
                                    EXIT_RUN_FAILED: "--once: no telemetry or a topic missing within --timeout-s, "
                                                     "or no Zenoh session"}))
    p.add_argument("--vehicle", default="quad1", help="vehicle id, the <vehicle> key chunk (default quad1)")
    p.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                   help=f"Zenoh endpoint of the service (default {DEFAULT_ENDPOINT}, the shipped config's "
                        "listen endpoint; repeatable)")
    p.add_argument("--refresh-hz", type=float, default=DEFAULT_REFRESH_HZ,
                   help=f"display refresh rate, Hz, 0.2..30 (default {DEFAULT_REFRESH_HZ:g})")
    p.add_argument("--once", action="store_true",
                   help="print one snapshot once every topic has arrived, then exit (implied when stdout "
                        "is not a terminal)")
    p.add_argument("--timeout-s", type=float, default=DEFAULT_TIMEOUT_S,
                   help=f"--once: wait at most this long for every topic, s (default {DEFAULT_TIMEOUT_S:g})")
    p.add_argument("--allow-remote", action="store_true", help="allow non-loopback endpoints")
    add_common_options(p)
    return p


PIPE_WIDTH = 120
"""Columns of ``--once`` output when stdout is not a terminal and ``$COLUMNS`` is unset: the whole
dashboard fits in 120 (rich's default of 80 cut its rows with an ellipsis)."""


def make_console() -> Console:
    """The console the dashboard prints on: the terminal's width, ``$COLUMNS``, else :data:`PIPE_WIDTH`."""
    console = Console()
    if not console.is_terminal and not os.environ.get("COLUMNS"):
        console = Console(width=PIPE_WIDTH)
    return console


def _run_once(feed: TelemetryFeed, model: DashboardModel, console: Console, timeout_s: float,
              stop: threading.Event) -> int:
    deadline = time.monotonic() + timeout_s
    while not stop.is_set():
        feed.drain(model)
        if model.complete() or time.monotonic() >= deadline:
            break
        stop.wait(0.05)
    if not model.total_received():
        print(f"minmpc telemetry: no telemetry on {feed.key} via {', '.join(model.endpoints)} within "
              f"{timeout_s:g} s (is the service running, with Zenoh listening there?)", file=sys.stderr)
        return 1
    console.print(render(model))
    if not model.complete():
        print(f"minmpc telemetry: not every topic arrived within {timeout_s:g} s; missing: "
              f"{', '.join(model.missing())}", file=sys.stderr)
        return 1
    return 0


def _run_live(feed: TelemetryFeed, model: DashboardModel, console: Console, refresh_hz: float,
              stop: threading.Event) -> int:
    from rich.live import Live

    period = 1.0 / refresh_hz
    # auto_refresh off: only this thread renders, at the rate asked for
    with Live(render(model), console=console, auto_refresh=False, transient=False) as live:
        while not stop.is_set():
            feed.drain(model)
            live.update(render(model), refresh=True)
            stop.wait(period)
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    configure_logging(args)
    import zenoh

    from minmpc.service.telemetry import load_zenoh_config

    endpoints = args.connect or [DEFAULT_ENDPOINT]
    try:
        vehicle = validate_vehicle(args.vehicle)
        if not (0.2 <= args.refresh_hz <= 30.0):
            raise ValueError(f"--refresh-hz must be in 0.2..30 Hz, got {args.refresh_hz:g}")
        if not (args.timeout_s > 0 and math.isfinite(args.timeout_s)):
            raise ValueError(f"--timeout-s must be a positive number of seconds, got {args.timeout_s:g}")
        # the shipped peer config without its listen endpoint: multicast and gossip off, loopback only
        conf = load_zenoh_config(None, [], endpoints, allow_remote=args.allow_remote)
    except ValueError as exc:
        print(f"minmpc telemetry: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    console = make_console()
    once = args.once or not console.is_terminal
    stop = threading.Event()
    model = DashboardModel(vehicle, endpoints=endpoints)
    with stop_on_signals(stop):
        try:
            session = zenoh.open(conf)
        except zenoh.ZError as exc:
            print(f"minmpc telemetry: cannot open a Zenoh session to {', '.join(endpoints)}: {exc}", file=sys.stderr)
            return 1
        with session:
            feed = TelemetryFeed(session, vehicle)
            try:
                if once:
                    return _run_once(feed, model, console, args.timeout_s, stop)
                return _run_live(feed, model, console, args.refresh_hz, stop)
            finally:
                feed.close()


__all__ = [
    "DashboardModel",
    "RateCounter",
    "TelemetryFeed",
    "TopicStats",
    "build_parser",
    "main",
    "render",
]


if __name__ == "__main__":
    sys.exit(main())
