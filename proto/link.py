"""MAVLink 2 over UDP on loopback, with minmpc's dialect.

One small link class used by the simulator, the service and the pilot bridge
(pymavlink's ``mavutil`` only loads dialects from its own package, and we
want explicit timeouts, loopback-only addresses and counted rejections).

URLs, as pymavlink and MAVProxy write them:

* ``udpin:127.0.0.1:PORT`` — bind PORT and answer whoever sent the last
  valid frame (a server: the service's ground-station link, the simulator);
* ``udpout:127.0.0.1:PORT`` — send to PORT from an ephemeral port (a client).
  Only datagrams *from* 127.0.0.1:PORT are read; anything else that reaches
  the ephemeral port is dropped unparsed and counted as ``other_peer``.

Whom a udpin link answers (``peer_mode``):

* ``"latest"`` (default) — the sender of the last valid frame (``peer``);
* ``"sticky"`` — the sender of the first valid frame, as long as it is alive:
  while it has sent a valid frame within the last :data:`PEER_TAKEOVER_S`
  seconds, datagrams from any other address are dropped and counted as
  ``other_peer`` (unparsed, unless the header names the peer's own
  system/component id: a restarted peer on a new port takes over at once);
  after that silence the next valid frame from anyone makes its sender the
  peer (the simulator: a stray sender can neither redirect its state nor
  command it);
* ``"recent"`` — every address that sent a valid frame within the last
  :data:`PEER_RECENT_S` seconds (and always the latest one): several ground
  stations at once, and a stray sender of a valid frame cannot take the
  telemetry away from the real one (the service's ground-station link).

One receive call reads at most :data:`MAX_DATAGRAMS_PER_PUMP` datagrams from
the socket, so a flood cannot keep a caller inside ``recv`` (the rest waits in
the socket buffer, which the kernel bounds).

Only loopback hosts are accepted unless ``allow_remote=True`` is passed
explicitly (docs/sitl.md explains when that is appropriate).

:meth:`MavlinkUdp.batch` sends the frames of one instant as one datagram
(several MAVLink frames back to back, as PX4 does; every MAVLink parser
reads them in turn): one system call and one wake-up of the receiver instead
of one per frame, which is most of what a frame costs on loopback.  A batch
never exceeds :data:`MAX_BATCH_BYTES` (more frames start another datagram).

MAVLink 2 signing is layered on by :class:`minmpc.service.signing.LinkSigning`
(it replaces ``mav`` and sets ``peer_filter``); frames its policy refuses are
counted here as ``signature`` rejections, not as bad frames.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import ipaddress
import logging
import math
import select
import socket
import time
from dataclasses import dataclass
from collections.abc import Iterator
from typing import Callable

from minmpc.proto import mavlink_minmpc as mavlink

log = logging.getLogger(__name__)

MAX_DATAGRAM = 65535
# pymavlink's decode raises MAVError("Invalid signature") for a frame its signing
# policy refuses; robust parsing turns it into BAD_DATA with that reason.
SIGNATURE_REJECTED = "Invalid signature"
PEER_MODES = ("latest", "sticky", "recent")
PEER_RECENT_S = 5.0
"""peer_mode "recent": answer every address heard from within this many seconds."""
PEER_TAKEOVER_S = 2.0
"""peer_mode "sticky": another address may become the peer after the peer was silent this long."""
MAX_DATAGRAMS_PER_PUMP = 256
"""Datagrams read per receive call at most (bounded work under a flood)."""
MAX_BATCH_BYTES = 1200
"""A batched datagram stays below this: safely inside a 1280-byte IPv6 / typical 1500-byte Ethernet MTU
for the day a link leaves loopback (a MAVLink 2 frame is at most 280 bytes)."""


@dataclass(frozen=True)
class ReceiveBudget:
    """How much one receive call may read and parse: a flood waits in the kernel's socket buffer (and
    what does not fit there is dropped by the kernel) instead of stalling the caller's loop.

    * ``max_datagram_bytes``: a longer datagram is counted (``rejected.oversize``) and never parsed
      (a MAVLink 2 frame is at most 280 bytes; our own batches stay below 1200);
    * ``max_datagrams``, ``max_bytes``, ``max_frames``: per call, reading stops at the first reached.
    The defaults are generous (a link to a process of our own); the service's ground-station link uses
    :data:`GCS_RECEIVE_BUDGET`.
    """

    max_datagram_bytes: int = 65535
    max_datagrams: int = 256
    max_bytes: int = 1 << 24
    max_frames: int = 1 << 16

    def __post_init__(self) -> None:
        for name in ("max_datagram_bytes", "max_datagrams", "max_bytes", "max_frames"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"ReceiveBudget.{name} must be an integer >= 1, got {v!r}")


GCS_RECEIVE_BUDGET = ReceiveBudget(max_datagram_bytes=2048, max_datagrams=32, max_bytes=8192, max_frames=32)
"""The ground-station port's budget per receive call: 32 datagrams or 8 kB or 32 frames, none larger than
2 kB — a joystick at 50 Hz sends one 30-byte frame a step, a ground station's burst of requests a few dozen;
80 datagrams of 64 kB packed with valid frames had stalled the loop for 1.5 s (docs/reliability.md).  The
loop's per-period time budget is checked between messages, so one call's parsing is its granularity:
128 frames a call made a poll overrun its 2 ms by 2.5 ms of parsing under a flood (5.1 ms of CPU); 32 frames
parse in about 0.6 ms."""


class LinkError(ValueError):
    """A link URL or option is unusable."""


class LinkTimeout(TimeoutError):
    """No matching message arrived in time."""


@dataclass(frozen=True)
class LinkUrl:
    mode: str  # "udpin" | "udpout"
    host: str
    port: int

    @classmethod
    def parse(cls, url: str, allow_remote: bool = False) -> "LinkUrl":
        try:
            mode, host, port_s = url.split(":")
            port = int(port_s)
        except ValueError:
            raise LinkError(f"link URL must look like udpin:127.0.0.1:14550, got {url!r}") from None
        if mode not in ("udpin", "udpout"):
            raise LinkError(f"link URL mode must be udpin or udpout, got {mode!r} in {url!r}")
        if not (0 <= port <= 65535) or (mode == "udpout" and port == 0):
            raise LinkError(f"link URL port out of range in {url!r}")
        try:
            addr = ipaddress.ip_address(host)
        except ValueError:
            raise LinkError(f"link URL host must be an IP address, got {host!r} in {url!r}") from None
        if not addr.is_loopback and not allow_remote:
            raise LinkError(f"{url!r} is not a loopback address: links are loopback only (127.0.0.1, localhost; "
                            "from Python, allow_remote=True opens other hosts)")
        return cls(mode, host, port)

    def __str__(self) -> str:
        return f"{self.mode}:{self.host}:{self.port}"


@dataclass
class LinkCounters:
    """Frames received and what was rejected, by reason."""

    frames_ok: int = 0
    bad_frames: int = 0
    datagrams: int = 0
    rejected: collections.Counter = dataclasses.field(default_factory=collections.Counter)

    def reject(self, reason: str) -> None:
        self.rejected[reason] += 1


def _header_ids(data: bytes) -> tuple[int, int] | None:
    """(system, component) id in the header of the datagram's first frame (None: not a frame start)."""
    if len(data) >= 7 and data[0] == mavlink.PROTOCOL_MARKER_V2:
        return data[5], data[6]
    if len(data) >= 5 and data[0] == mavlink.PROTOCOL_MARKER_V1:
        return data[3], data[4]
    return None


class _Sink:
    """File-like target for pymavlink's MAVLink.send (we send ourselves)."""

    def __init__(self, link: "MavlinkUdp") -> None:
        self._link = link

    def write(self, data: bytes) -> int:
        self._link._send_bytes(data)
        return len(data)


class MavlinkUdp:
    """A MAVLink 2 endpoint.  ``recv`` never blocks longer than its timeout."""

    def __init__(self, url: str, *, source_system: int = 1, source_component: int = 1,
                 allow_remote: bool = False, peer_mode: str = "latest",
                 budget: ReceiveBudget = ReceiveBudget()) -> None:
        self.url = LinkUrl.parse(url, allow_remote)
        self.budget = budget
        if peer_mode not in PEER_MODES:
            raise LinkError(f"peer_mode must be one of {', '.join(PEER_MODES)}, got {peer_mode!r}")
        self.peer_mode = peer_mode
        self._peers: dict[tuple[str, int], float] = {}  # peer_mode "recent": address -> last valid frame
        self._peer_t = -math.inf  # monotonic time of the peer's last valid frame (udpin)
        self._peer_ids: tuple[int, int] | None = None  # its (system, component) id
        if not (1 <= source_system <= 255 and 0 <= source_component <= 255):
            raise LinkError("source_system must be 1..255 and source_component 0..255")
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        if self.url.mode == "udpin":
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self.sock.bind((self.url.host, self.url.port))
            self.peer: tuple[str, int] | None = None
        else:
            if ipaddress.ip_address(self.url.host).is_loopback:
                self.sock.bind(("127.0.0.1", 0))
            # else (allow_remote): the kernel binds the socket at its first send,
            # with the source address its routing table picks for that host
            self.peer = (self.url.host, self.url.port)
        self.mav = mavlink.MAVLink(_Sink(self), srcSystem=source_system, srcComponent=source_component)
        self.mav.robust_parsing = True
        self.counters = LinkCounters()
        # udpin: only a message this accepts makes its sender the peer (None: any valid frame)
        self.peer_filter: Callable[[mavlink.MAVLink_message], bool] | None = None
        self._queue: collections.deque = collections.deque()
        self._batch: bytearray | None = None  # inside batch(): the frames not sent yet
        self.closed = False

    @property
    def queued(self) -> int:
        """Messages read and parsed, not yet returned by :meth:`recv` (0: the next call reads the socket)."""
        return len(self._queue)

    @property
    def local_port(self) -> int:
        return self.sock.getsockname()[1]

    def peers(self) -> list[tuple[str, int]]:
        """The addresses a send goes to (peer_mode "recent": all heard within PEER_RECENT_S)."""
        if self.peer is None:
            return []
        if self.peer_mode != "recent":
            return [self.peer]
        now = time.monotonic()
        for a in [a for a, t in self._peers.items() if now - t > PEER_RECENT_S and a != self.peer]:
            del self._peers[a]
        return [self.peer, *(a for a in self._peers if a != self.peer)]

    @contextlib.contextmanager
    def batch(self) -> Iterator[None]:
        """Frames sent inside the ``with`` block leave as one datagram at its end (nested: the outermost)."""
        if self._batch is not None:
            yield
            return
        self._batch = bytearray()
        try:
            yield
        finally:
            data, self._batch = bytes(self._batch), None
            if data:
                self._sendto_peers(data)

    def _send_bytes(self, data: bytes) -> None:
        b = self._batch
        if b is None:
            self._sendto_peers(data)
            return
        if b and len(b) + len(data) > MAX_BATCH_BYTES:
            self._sendto_peers(bytes(b))
            b.clear()
        b += data

    def _sendto_peers(self, data: bytes) -> None:
        for peer in self.peers():  # udpin with nobody talking to us yet: nothing to answer
            try:
                self.sock.sendto(data, peer)
            except (BlockingIOError, ConnectionRefusedError, OSError) as exc:
                # loopback UDP: a full buffer or an absent peer drops the frame, as the medium would
                log.debug("send to %s dropped: %s", peer, exc)

    def send(self, msg: "mavlink.MAVLink_message") -> None:
        self.mav.send(msg)

    def _pump(self, timeout_s: float) -> None:
        """Read what the socket holds, within :attr:`budget`, into the queue of accepted messages."""
        if self._queue:
            return
        # (a poll, timeout 0, skips select: the socket is non-blocking and recvfrom says "nothing" itself)
        if timeout_s > 0 and not select.select([self.sock], [], [], timeout_s)[0]:
            return
        b = self.budget
        n_bytes = 0
        for _ in range(min(MAX_DATAGRAMS_PER_PUMP, b.max_datagrams)):
            if n_bytes >= b.max_bytes or len(self._queue) >= b.max_frames:
                break  # the rest waits in the socket buffer for the next call
            try:
                data, addr = self.sock.recvfrom(MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                break
            except ConnectionRefusedError:
                continue
            self.counters.datagrams += 1
            if len(data) > b.max_datagram_bytes:
                self.counters.reject("oversize")  # read to free the buffer, never parsed
                continue
            n_bytes += len(data)
            guarded = self._admit(data, addr)
            if guarded is None:
                continue
            for m in self._parse_datagram(data, addr):
                self._accept(m, addr, guarded)

    def _admit(self, data: bytes, addr) -> bool | None:
        """None: a datagram from another peer, counted and never parsed; else whether the sticky peer
        guard applies to its messages (another address while the peer is alive)."""
        if self.peer is not None and addr != self.peer and self.url.mode == "udpout":
            self.counters.reject("other_peer")  # not the address we talk to: never parsed
            return None
        guarded = (self.peer_mode == "sticky" and self.peer is not None and addr != self.peer
                   and time.monotonic() - self._peer_t < PEER_TAKEOVER_S)
        if guarded and _header_ids(data) != self._peer_ids:
            self.counters.reject("other_peer")  # sticky: not the peer's ids in the header; never parsed
            return None
        return guarded

    def _parse_datagram(self, data: bytes, addr) -> list:
        """The datagram's messages; a parse error or a truncated tail is counted, and the parser starts
        the next datagram afresh (a frame never spans datagrams: a truncated tail must not swallow the
        start of the next one)."""
        try:
            msgs = self.mav.parse_buffer(data) or []
        except mavlink.MAVError as exc:
            self.counters.bad_frames += 1
            self.counters.reject("parse")
            log.debug("bad frame from %s: %s", addr, exc)
            msgs = []
        if self.mav.buf_len() > 0:
            self.counters.bad_frames += 1
            self.counters.reject("truncated")
        self.mav.buf, self.mav.buf_index = bytearray(), 0
        self.mav.expected_length = mavlink.HEADER_LEN_V1 + 2
        return msgs

    def _accept(self, m, addr, guarded: bool) -> None:
        """Queue one parsed message, or count why not; a udpin link learns its peer from it."""
        if m.get_type() == "BAD_DATA":
            if getattr(m, "reason", None) == SIGNATURE_REJECTED:
                self.counters.reject("signature")  # intact frame refused by the signing policy
                return
            self.counters.bad_frames += 1
            self.counters.reject("bad_data")
            return
        if isinstance(m, mavlink.MAVLink_unknown):
            # no CRC extra for an unknown id: the bytes are unverified
            self.counters.bad_frames += 1
            self.counters.reject("unknown_msgid")
            return
        ids = (m.get_srcSystem(), m.get_srcComponent())
        if guarded and ids != self._peer_ids:
            self.counters.reject("other_peer")  # sticky: someone else while the peer is alive
            return
        self.counters.frames_ok += 1
        if self.url.mode == "udpin" and (self.peer_filter is None or self.peer_filter(m)):
            if self.peer != addr:
                log.debug("udpin %s: peer %s (%d/%d)", self.url, addr, *ids)
            self.peer, self._peer_ids = addr, ids
            self._peer_t = time.monotonic()
            if self.peer_mode == "recent":
                self._peers[addr] = self._peer_t
        self._queue.append(m)

    def recv(self, timeout_s: float = 0.0, types: tuple[str, ...] | None = None):
        """The next message (optionally of one of ``types``), or None after ``timeout_s`` s."""
        deadline = time.monotonic() + timeout_s
        while True:
            self._pump(deadline - time.monotonic())
            while self._queue:
                m = self._queue.popleft()
                if types is None or m.get_type() in types:
                    return m
            if time.monotonic() >= deadline:
                return None

    def recv_match(self, types: tuple[str, ...], timeout_s: float):
        """Like :meth:`recv` but raises :class:`LinkTimeout` naming what was awaited."""
        m = self.recv(timeout_s, types)
        if m is None:
            raise LinkTimeout(f"no {'/'.join(types)} on {self.url} within {timeout_s:g} s")
        return m

    def close(self) -> None:
        if not self.closed:
            self.sock.close()
            self.closed = True

    def __enter__(self) -> "MavlinkUdp":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
