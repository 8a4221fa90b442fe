"""Telemetry over Zenoh: a non-blocking publisher, the config queryable and the liveliness token.

Keys and payloads are defined in :mod:`minmpc.proto.telemetry`
(``minmpc/<vehicle>/telemetry/<topic>``, ``minmpc/<vehicle>/config``,
``minmpc/<vehicle>/alive``).

:class:`TelemetryPublisher` never lets Zenoh slow the control loop:
:meth:`~TelemetryPublisher.publish` only appends the payload to a bounded
in-memory queue (a lock, a deque append and a condition notify: a few
microseconds). A daemon thread drains the queue, encodes the JSON and hands it
to Zenoh publishers declared with ``CongestionControl.DROP``. When the queue is
full the OLDEST queued message is dropped (the newest telemetry is the most
useful) and counted per topic; :meth:`~TelemetryPublisher.stats` reports them.
Missing or slow subscribers therefore change nothing for the caller.

Zenoh configuration: :func:`load_zenoh_config` loads ``zenoh-default.json5``
(next to this module: peer mode, listen ``tcp/127.0.0.1:7447``, no connect
endpoints, multicast scouting and gossip off) or a user file, applies the
listen/connect overrides and refuses multicast scouting and non-loopback
endpoints unless explicitly allowed.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import enum
import ipaddress
import json
import logging
import math
import threading
import time
from collections.abc import Callable, Iterable, Mapping
from importlib.resources import files
from pathlib import Path
from typing import Any

import zenoh

from minmpc.proto.telemetry import TOPICS, alive_key, config_key, encode, schema_name, telemetry_key, validate_vehicle

log = logging.getLogger(__name__)

DEFAULT_CONFIG_RESOURCE = "zenoh-default.json5"
DEFAULT_QUEUE_SIZE = 256
DEFAULT_CLOSE_TIMEOUT_S = 2.0

# Protocols whose endpoints never leave the machine.
_LOCAL_PROTOCOLS = frozenset({"unixsock-stream", "unixpipe"})
# IP protocols whose endpoint host we can check for loopback.
_IP_PROTOCOLS = frozenset({"tcp", "udp", "tls", "quic", "ws"})


# ------------------------------------------------------------------- config


def default_config_text() -> str:
    """The shipped default config (``service/zenoh-default.json5``) as text."""
    return (files("minmpc.service") / DEFAULT_CONFIG_RESOURCE).read_text(encoding="utf-8")


def is_loopback_endpoint(endpoint: str) -> bool:
    """True if a Zenoh endpoint (``proto/address[?metadata][#config]``) stays on this machine.

    Loopback IP addresses (127.0.0.0/8, ::1), ``localhost`` and Unix sockets /
    pipes qualify; wildcard, interface and host-name addresses do not (no DNS
    lookup is made).
    """
    locator = str(endpoint).split("#", 1)[0].split("?", 1)[0]
    proto, sep, addr = locator.partition("/")
    if not sep:
        return False
    proto = proto.lower()
    if proto in _LOCAL_PROTOCOLS:
        return True
    if proto not in _IP_PROTOCOLS:
        return False
    if addr.startswith("["):
        end = addr.find("]")
        if end < 0:
            return False
        host = addr[1:end]
    else:
        host = addr.rsplit(":", 1)[0] if ":" in addr else addr
    host = host.split("%", 1)[0]  # IPv6 zone id
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _config_value(cfg: zenoh.Config, key: str) -> Any:
    return json.loads(cfg.get_json(key))


def _endpoint_list(value: Any) -> list[str]:
    """Endpoints of a listen/connect section: a list, or a dict per mode (``{"peer": [...], ...}``)."""
    if value is None:
        return []
    if isinstance(value, str):
        return [value]
    if isinstance(value, Mapping):
        out: list[str] = []
        for v in value.values():
            out.extend(_endpoint_list(v))
        return out
    return [str(v) for v in value]


def _as_endpoints(name: str, value: str | Iterable[str]) -> list[str]:
    eps = [value] if isinstance(value, str) else list(value)
    for ep in eps:
        if not isinstance(ep, str) or "/" not in ep:
            raise ValueError(f"{name}: {ep!r} is not a Zenoh endpoint (expected e.g. tcp/127.0.0.1:7447)")
    return eps


def check_zenoh_config(cfg: zenoh.Config, *, allow_multicast: bool = False, allow_remote: bool = False,
                       source: str = "zenoh config") -> None:
    """Raise ValueError if ``cfg`` enables multicast scouting or uses non-loopback endpoints (unless allowed)."""
    multicast = _config_value(cfg, "scouting/multicast/enabled")
    if not allow_multicast and multicast is not False:
        state = "enables multicast scouting" if multicast else "leaves multicast scouting at Zenoh's default (on)"
        raise ValueError(f"{source} {state} (scouting/multicast/enabled); set it to false, "
                         "or pass allow_multicast=True (--zenoh-allow-multicast) to join a LAN deliberately")
    if not allow_remote:
        for section in ("listen", "connect"):
            eps = _endpoint_list(_config_value(cfg, f"{section}/endpoints"))
            bad = [ep for ep in eps if not is_loopback_endpoint(ep)]
            if bad:
                raise ValueError(f"{source} has non-loopback {section} endpoint(s) {', '.join(bad)} "
                                 f"({section}/endpoints); use tcp/127.0.0.1:PORT, or pass allow_remote=True "
                                 "(--zenoh-allow-remote) to reach other machines")
        if _config_value(cfg, "scouting/gossip/enabled") is not False:
            log.warning("%s leaves gossip scouting on (scouting/gossip/enabled): connected peers may "
                        "introduce non-loopback peers", source)


def load_zenoh_config(path: Path | str | None = None, listen: str | list[str] | None = None,
                      connect: list[str] | None = None, *, allow_multicast: bool = False,
                      allow_remote: bool = False) -> zenoh.Config:
    """Load the Zenoh config for the service.

    ``path``: a JSON5/JSON/YAML Zenoh config file, or None for the shipped
    ``zenoh-default.json5``. ``listen`` (an endpoint or a list of them) replaces
    ``listen/endpoints``; ``connect`` (a list, possibly empty) replaces
    ``connect/endpoints``; None keeps the file's.

    Refuses (ValueError) configs that enable multicast scouting, or leave it at
    Zenoh's default (on), unless ``allow_multicast``; and configs with listen or
    connect endpoints that are not loopback (see :func:`is_loopback_endpoint`),
    including Zenoh's default wildcard listen endpoint when the file has none,
    unless ``allow_remote``.
    """
    if path is None:
        source = f"default config {DEFAULT_CONFIG_RESOURCE}"
        cfg = zenoh.Config.from_json5(default_config_text())
    else:
        p = Path(path)
        source = f"zenoh config {p}"
        if not p.is_file():
            raise FileNotFoundError(f"zenoh config {p} does not exist")
        try:
            cfg = zenoh.Config.from_file(p)
        except zenoh.ZError as e:
            raise ValueError(f"cannot load {source}: {e}") from None
    try:
        if listen is not None:
            cfg.insert_json5("listen/endpoints", json.dumps(_as_endpoints("listen", listen)))
        if connect is not None:
            cfg.insert_json5("connect/endpoints", json.dumps(_as_endpoints("connect", connect)))
    except zenoh.ZError as e:
        raise ValueError(f"invalid endpoint override for {source}: {e}") from None
    check_zenoh_config(cfg, allow_multicast=allow_multicast, allow_remote=allow_remote, source=source)
    return cfg


def add_zenoh_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--zenoh-config``, ``--zenoh-listen``, ``--zenoh-connect`` and the two ``--zenoh-allow-*`` flags."""
    g = parser.add_argument_group("zenoh")
    g.add_argument("--zenoh-config", type=Path, default=None, metavar="PATH",
                   help="Zenoh config file (default: the shipped peer config, tcp/127.0.0.1:7447, multicast off)")
    g.add_argument("--zenoh-listen", default=None, metavar="ENDPOINT",
                   help="replace the listen endpoint, e.g. tcp/127.0.0.1:7448")
    g.add_argument("--zenoh-connect", action="append", default=None, metavar="ENDPOINT",
                   help="endpoint to connect to (repeatable; replaces the file's connect endpoints)")
    g.add_argument("--zenoh-allow-remote", action="store_true", help="accept non-loopback Zenoh endpoints")
    g.add_argument("--zenoh-allow-multicast", action="store_true", help="accept multicast scouting")


def zenoh_config_from_args(args: argparse.Namespace) -> zenoh.Config:
    """:func:`load_zenoh_config` from the options added by :func:`add_zenoh_arguments`."""
    return load_zenoh_config(args.zenoh_config, args.zenoh_listen, args.zenoh_connect,
                             allow_multicast=args.zenoh_allow_multicast, allow_remote=args.zenoh_allow_remote)


# ------------------------------------------------------------- config reply


def _jsonable(obj: Any) -> Any:
    """Plain JSON value of a parameter tree (dataclasses, enums, numpy, paths; non-finite floats as strings)."""
    if obj is None or isinstance(obj, (bool, int, str)):
        return obj
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else str(obj)  # "inf", "-inf", "nan": JSON has no such numbers
    if isinstance(obj, enum.Enum):
        return _jsonable(obj.value)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: _jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, Mapping):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple, set, frozenset)):
        return [_jsonable(v) for v in obj]
    if hasattr(obj, "tolist"):
        return _jsonable(obj.tolist())
    if isinstance(obj, Path):
        return str(obj)
    return str(obj)


def config_json(params: Any) -> bytes:
    """The config queryable's reply body: compact JSON of ``params``."""
    return json.dumps(_jsonable(params), separators=(",", ":"), allow_nan=False).encode("utf-8")


# ----------------------------------------------------------------- publisher


class TelemetryPublisher:
    """Zenoh telemetry of one vehicle (context manager).

    Opens a Zenoh session from ``config`` (a :class:`zenoh.Config`, e.g. from
    :func:`load_zenoh_config`; None loads the default one), declares one
    publisher per topic of :data:`~minmpc.proto.telemetry.TOPICS`
    (``CongestionControl.DROP``, ``express=False`` so Zenoh batches, encoding
    ``application/json;minmpc.telemetry.<topic>``), the queryable
    ``minmpc/<vehicle>/config`` (replies ``config_provider()`` as JSON; it runs
    on a Zenoh thread, so it must be thread-safe and quick) and the liveliness
    token ``minmpc/<vehicle>/alive``.

    :meth:`publish` hands the payload over to the drain thread: do not mutate it
    afterwards (build fresh lists / dicts per step). ``validate=True`` checks
    every payload against the schema in the drain thread (for tests; it costs
    about 0.3 ms per message). :meth:`close` is idempotent and bounded by
    ``close_timeout_s`` per phase (flush, then undeclare and close).
    """

    def __init__(self, config: zenoh.Config | None, vehicle: str, *,
                 config_provider: Callable[[], Any] | None = None,
                 queue_size: int = DEFAULT_QUEUE_SIZE,
                 validate: bool = False,
                 priority: zenoh.Priority = zenoh.Priority.DATA,
                 express: bool = False,
                 close_timeout_s: float = DEFAULT_CLOSE_TIMEOUT_S) -> None:
        if isinstance(config, str) and isinstance(vehicle, zenoh.Config):  # tolerate (vehicle, config)
            config, vehicle = vehicle, config
        self.vehicle = validate_vehicle(vehicle)
        if isinstance(queue_size, bool) or not isinstance(queue_size, int) or queue_size < 1:
            raise ValueError(f"queue_size must be a positive integer, got {queue_size!r}")
        if not (close_timeout_s > 0):
            raise ValueError(f"close_timeout_s must be positive, got {close_timeout_s!r}")
        self.keys = {t: telemetry_key(vehicle, t) for t in TOPICS}
        self.config_key = config_key(vehicle)
        self.alive_key = alive_key(vehicle)
        self._config_provider = config_provider
        self._validate = bool(validate)
        self._maxsize = queue_size
        self._close_timeout_s = float(close_timeout_s)

        self._cond = threading.Condition(threading.Lock())
        self._queue: collections.deque[tuple[str, Any]] = collections.deque()
        self._published = dict.fromkeys(TOPICS, 0)
        self._dropped = dict.fromkeys(TOPICS, 0)
        self._errors = dict.fromkeys(TOPICS, 0)
        self._closing = False   # publish() refuses new messages
        self._abandon = False   # the drain thread stops without flushing
        self._closed = False
        self._close_lock = threading.Lock()

        self._session = None
        self._publishers: dict[str, Any] = {}
        self._queryable = None
        self._token = None
        if config is None:
            config = load_zenoh_config()
        try:
            self._session = zenoh.open(config)
            for t in TOPICS:
                self._publishers[t] = self._session.declare_publisher(
                    self.keys[t],
                    encoding=zenoh.Encoding.APPLICATION_JSON.with_schema(schema_name(t)),
                    congestion_control=zenoh.CongestionControl.DROP,
                    priority=priority,
                    express=express,
                )
            self._queryable = self._session.declare_queryable(self.config_key, self._on_query, complete=True)
            self._token = self._session.liveliness().declare_token(self.alive_key)
        except BaseException:
            self._teardown()
            raise
        self._thread = threading.Thread(target=self._drain, name=f"minmpc-telemetry-{vehicle}", daemon=True)
        self._thread.start()
        log.info("zenoh telemetry for %s: session %s, keys minmpc/%s/{telemetry/*,config,alive}",
                 vehicle, self._session.zid(), vehicle)

    # -- context manager
    def __enter__(self) -> TelemetryPublisher:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- hot path
    def publish(self, topic: str, payload: Mapping[str, Any]) -> bool:
        """Queue one payload (``t_s``, ``step`` and the topic's fields) for ``topic``; never blocks.

        Returns False if an older message was dropped to make room, or if the
        publisher is closed (the message is then dropped and counted).
        Raises ValueError only for an unknown topic.
        """
        if topic not in self._dropped:
            raise ValueError(f"unknown telemetry topic {topic!r}, expected one of {', '.join(TOPICS)}")
        with self._cond:
            if self._closing:
                self._dropped[topic] += 1
                return False
            full = len(self._queue) >= self._maxsize
            if full:
                old_topic, _ = self._queue.popleft()
                self._dropped[old_topic] += 1
            self._queue.append((topic, payload))
            self._cond.notify()
        return not full

    def publish_many(self, items: Iterable[tuple[str, Mapping[str, Any]]]) -> int:
        """Queue several (topic, payload) at once — one lock and one wake-up of the drain thread for a
        step's topics, instead of one per topic; never blocks.  Returns how many were dropped (older
        messages pushed out to make room, or all of them if the publisher is closed).  Raises
        ValueError for an unknown topic before queueing any."""
        items = list(items)
        for topic, _ in items:
            if topic not in self._dropped:
                raise ValueError(f"unknown telemetry topic {topic!r}, expected one of {', '.join(TOPICS)}")
        dropped = 0
        with self._cond:
            if self._closing:
                for topic, _ in items:
                    self._dropped[topic] += 1
                return len(items)
            for item in items:
                if len(self._queue) >= self._maxsize:
                    old_topic, _ = self._queue.popleft()
                    self._dropped[old_topic] += 1
                    dropped += 1
                self._queue.append(item)
            self._cond.notify()
        return dropped

    # -- drain thread
    def _put(self, topic: str, data: bytes) -> None:
        self._publishers[topic].put(data)

    def _drain(self) -> None:
        warned: set[str] = set()
        while True:
            with self._cond:
                while not self._queue and not self._closing:
                    self._cond.wait()
                if self._abandon or not self._queue:
                    return
                topic, payload = self._queue.popleft()
            try:
                self._put(topic, encode(topic, payload, validate=self._validate))
            except Exception as e:  # noqa: BLE001 - a bad payload or a closed session must not kill the thread
                with self._cond:
                    self._errors[topic] += 1
                if topic not in warned:
                    warned.add(topic)
                    log.warning("telemetry %s not published: %s (further errors on this topic logged at debug)",
                                topic, e)
                else:
                    log.debug("telemetry %s not published: %s", topic, e)
            else:
                with self._cond:
                    self._published[topic] += 1

    # -- queryable
    def _on_query(self, query: zenoh.Query) -> None:
        try:
            with query:
                try:
                    params = self._config_provider() if self._config_provider is not None else {}
                    body = config_json(params)
                except Exception as e:  # noqa: BLE001
                    log.warning("config query %s failed: %s", query.selector, e)
                    query.reply_err(f"minmpc config provider failed: {e}")
                    return
                query.reply(self.config_key, body, encoding=zenoh.Encoding.APPLICATION_JSON)
        except Exception as e:  # noqa: BLE001 - never raise into Zenoh's thread
            log.warning("cannot answer config query: %s", e)

    # -- status
    def stats(self) -> dict[str, Any]:
        """``{"published": {topic: n}, "dropped": {topic: n}, "errors": {topic: n}, "queued": n}``."""
        with self._cond:
            return {"published": dict(self._published), "dropped": dict(self._dropped),
                    "errors": dict(self._errors), "queued": len(self._queue)}

    def has_subscribers(self, topic: str) -> bool:
        """Whether a subscriber matching ``topic``'s key is currently known (False once closed)."""
        pub = self._publishers.get(topic)
        if pub is None or self._closed:
            return False
        try:
            return bool(pub.matching_status)
        except Exception:  # noqa: BLE001
            return False

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def session(self) -> zenoh.Session | None:
        return self._session

    # -- shutdown
    def close(self, timeout_s: float | None = None) -> None:
        """Flush what is queued, undeclare everything and close the session; idempotent.

        Each phase (flush, Zenoh teardown) waits at most ``timeout_s`` (default
        ``close_timeout_s``); messages still queued when the flush times out are
        counted as dropped.
        """
        with self._close_lock:
            if self._closed:
                return
            self._closed = True
        timeout = self._close_timeout_s if timeout_s is None else float(timeout_s)
        with self._cond:
            self._closing = True
            self._cond.notify_all()
        self._thread.join(timeout)
        with self._cond:
            self._abandon = True
            left = list(self._queue)
            self._queue.clear()
            for topic, _ in left:
                self._dropped[topic] += 1
            self._cond.notify_all()
        if self._thread.is_alive():
            log.warning("telemetry drain thread still busy after %.1f s; %d queued messages dropped",
                        timeout, len(left))
        closer = threading.Thread(target=self._teardown, name=f"minmpc-telemetry-close-{self.vehicle}",
                                  daemon=True)
        closer.start()
        closer.join(timeout)
        if closer.is_alive():
            log.warning("zenoh session of %s did not close within %.1f s; leaving it to the runtime",
                        self.vehicle, timeout)
        else:
            log.info("zenoh telemetry for %s closed: %s", self.vehicle, self._summary())

    def _summary(self) -> str:
        s = self.stats()
        return (f"{sum(s['published'].values())} published, {sum(s['dropped'].values())} dropped, "
                f"{sum(s['errors'].values())} errors")

    def _teardown(self) -> None:
        for name, obj in (("liveliness token", self._token), ("queryable", self._queryable),
                          *((f"publisher {t}", p) for t, p in self._publishers.items())):
            if obj is None:
                continue
            try:
                obj.undeclare()
            except Exception as e:  # noqa: BLE001
                log.debug("undeclaring %s: %s", name, e)
        if self._session is not None:
            try:
                self._session.close()
            except Exception as e:  # noqa: BLE001
                log.warning("closing zenoh session: %s", e)


def wait_for_subscribers(pub: TelemetryPublisher, topics: Iterable[str] = TOPICS, timeout_s: float = 10.0) -> bool:
    """Poll until every topic in ``topics`` has a matching subscriber; False on timeout."""
    deadline = time.monotonic() + timeout_s
    topics = list(topics)
    while time.monotonic() < deadline:
        if all(pub.has_subscribers(t) for t in topics):
            return True
        time.sleep(0.01)
    return False


__all__ = [
    "DEFAULT_CLOSE_TIMEOUT_S",
    "DEFAULT_QUEUE_SIZE",
    "TelemetryPublisher",
    "add_zenoh_arguments",
    "check_zenoh_config",
    "config_json",
    "default_config_text",
    "is_loopback_endpoint",
    "load_zenoh_config",
    "wait_for_subscribers",
    "zenoh_config_from_args",
]
