"""MAVLink 2 over UDP on loopback, with minmpc's dialect.

One small link class used by the simulator, the service and the pilot bridge
(pymavlink's ``mavutil`` only loads dialects from its own package, and we
want explicit timeouts, loopback-only addresses and counted rejections).

URLs, as pymavlink and MAVProxy write them:

* ``udpin:127.0.0.1:PORT`` — bind PORT and answer whoever sent the last
  valid frame (a server: the service's ground-station link, the simulator);
* ``udpout:127.0.0.1:PORT`` — send to PORT from an ephemeral port (a client).

Only loopback hosts are accepted unless ``allow_remote=True`` is passed
explicitly (docs/sitl.md explains when that is appropriate).

MAVLink 2 signing is layered on by :class:`minmpc.service.signing.LinkSigning`
(it replaces ``mav`` and sets ``peer_filter``); frames its policy refuses are
counted here as ``signature`` rejections, not as bad frames.
"""

from __future__ import annotations

import collections
import dataclasses
import ipaddress
import logging
import select
import socket
import time
from dataclasses import dataclass
from typing import Callable

from minmpc.proto import mavlink_minmpc as mavlink

log = logging.getLogger(__name__)

MAX_DATAGRAM = 65535
# pymavlink's decode raises MAVError("Invalid signature") for a frame its signing
# policy refuses; robust parsing turns it into BAD_DATA with that reason.
SIGNATURE_REJECTED = "Invalid signature"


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
            raise LinkError(f"{url!r} is not a loopback address; pass allow_remote=True to use other hosts")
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
                 allow_remote: bool = False) -> None:
        self.url = LinkUrl.parse(url, allow_remote)
        if not (1 <= source_system <= 255 and 0 <= source_component <= 255):
            raise LinkError("source_system must be 1..255 and source_component 0..255")
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        if self.url.mode == "udpin":
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self.sock.bind((self.url.host, self.url.port))
            self.peer: tuple[str, int] | None = None
        else:
            self.sock.bind(("127.0.0.1" if ipaddress.ip_address(self.url.host).is_loopback else "0.0.0.0", 0))
            self.peer = (self.url.host, self.url.port)
        self.mav = mavlink.MAVLink(_Sink(self), srcSystem=source_system, srcComponent=source_component)
        self.mav.robust_parsing = True
        self.counters = LinkCounters()
        # udpin: only a message this accepts makes its sender the peer (None: any valid frame)
        self.peer_filter: Callable[[mavlink.MAVLink_message], bool] | None = None
        self._queue: collections.deque = collections.deque()
        self.closed = False

    @property
    def local_port(self) -> int:
        return self.sock.getsockname()[1]

    def _send_bytes(self, data: bytes) -> None:
        if self.peer is None:
            return  # udpin with nobody talking to us yet: nothing to answer
        try:
            self.sock.sendto(data, self.peer)
        except (BlockingIOError, ConnectionRefusedError, OSError) as exc:
            # loopback UDP: a full buffer or an absent peer drops the frame, as the medium would
            log.debug("send to %s dropped: %s", self.peer, exc)

    def send(self, msg: "mavlink.MAVLink_message") -> None:
        self.mav.send(msg)

    def _pump(self, timeout_s: float) -> None:
        if self._queue:
            return
        r, _, _ = select.select([self.sock], [], [], max(timeout_s, 0.0))
        if not r:
            return
        while True:
            try:
                data, addr = self.sock.recvfrom(MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                break
            except ConnectionRefusedError:
                continue
            self.counters.datagrams += 1
            try:
                msgs = self.mav.parse_buffer(data) or []
            except mavlink.MAVError as exc:
                self.counters.bad_frames += 1
                self.counters.reject("parse")
                log.debug("bad frame from %s: %s", addr, exc)
                msgs = []
            # A frame never spans datagrams: drop a truncated tail so that it
            # cannot swallow the start of the next datagram.
            if self.mav.buf_len() > 0:
                self.counters.bad_frames += 1
                self.counters.reject("truncated")
            self.mav.buf, self.mav.buf_index = bytearray(), 0
            self.mav.expected_length = mavlink.HEADER_LEN_V1 + 2
            for m in msgs:
                if m.get_type() == "BAD_DATA":
                    if getattr(m, "reason", None) == SIGNATURE_REJECTED:
                        self.counters.reject("signature")  # intact frame refused by the signing policy
                        continue
                    self.counters.bad_frames += 1
                    self.counters.reject("bad_data")
                    continue
                if isinstance(m, mavlink.MAVLink_unknown):
                    # no CRC extra for an unknown id: the bytes are unverified
                    self.counters.bad_frames += 1
                    self.counters.reject("unknown_msgid")
                    continue
                self.counters.frames_ok += 1
                if self.url.mode == "udpin" and (self.peer_filter is None or self.peer_filter(m)):
                    self.peer = addr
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
