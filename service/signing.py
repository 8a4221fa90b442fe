"""MAVLink 2 message signing on the ground-station link (``minmpc service --signing-key-file``).

Key file.  One line of exactly 64 hexadecimal characters (upper or lower
case): the 32-byte secret key.  Leading and trailing whitespace (a final
newline) is ignored; anything else — another length, a non-hex character, a
passphrase, the all-zero key (SETUP_SIGNING's "signing off") — is a
:class:`SigningKeyError` whose message names the file but never shows what is
in it.  MAVProxy and QGroundControl derive the key from a passphrase as
SHA-256(passphrase), so ``python -c "import hashlib, sys;
print(hashlib.sha256(sys.argv[1].encode()).hexdigest())" PASSPHRASE > key.hex``
gives a file that matches ``signing key PASSPHRASE`` (docs/sitl.md).  A file
readable by group or others is used but warned about.

With a key (:class:`LinkSigning` installed on a :class:`~minmpc.proto.link.MavlinkUdp`):

* every frame sent is signed (MAVLink 2, incompat flag 0x01, link id 0);
  the signing timestamp (10 µs units since 2015-01-01 00:00 UTC) starts from
  the wall clock and, before each send, is raised to the wall clock if it fell
  behind — so a restarted service, and a peer that first hears us later, see
  timestamps that are newer than anything we sent before;
* a received frame is accepted if its signature is valid (checked first, in
  constant time) *and* its timestamp is newer than the last accepted one of
  its stream (link id, sysid, compid) — or, for a stream not seen yet, at most
  one minute behind our timestamp.  Only an accepted frame updates the stream's
  timestamp and ours (MAVLink's signing guide; pymavlink's own
  ``check_signature`` records the timestamp of a frame *before* checking its
  signature, which lets anyone without the key block a stream, and keeps a
  table entry for every forged stream: it is replaced here);
* everything else is rejected, by reason: ``unsigned`` (no signature, or a
  MAVLink 1 frame), ``bad_signature`` (wrong key or altered frame),
  ``replay`` (a valid signature with an old timestamp: a resent frame);
* except the messages of :data:`ALLOWED_UNSIGNED` — HEARTBEAT (so that a
  ground station without the key is still seen, and counted) and RADIO_STATUS
  (telemetry radios cannot sign; MAVLink's guide says to accept it) — which
  are let through unsigned (or wrongly signed), counted in
  ``allowed_unsigned``.  They stay unauthenticated: ``get_signed()`` is False,
  they never make their sender the link's peer (nothing is sent to a
  ground station until it has sent a valid signed frame), and
  :class:`~minmpc.service.gcs.GroundStationLink` acts on no unsigned message.

SETUP_SIGNING is never acted on: the key comes from the file only.  The key
is held in this object and pymavlink's ``MAVLinkSigning`` (neither repr shows
it) and is never logged, counted or sent.
"""

from __future__ import annotations

import collections
import hashlib
import hmac
import logging
import os
import re
import stat
import time
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Iterable, Optional

from minmpc.proto import mavlink_minmpc as mavlink

if TYPE_CHECKING:
    from minmpc.proto.link import MavlinkUdp

log = logging.getLogger(__name__)

__all__ = [
    "ALLOWED_UNSIGNED", "KEY_LEN", "LinkSigning", "NEW_STREAM_MAX_LAG", "REJECT_REASONS", "SIGNING_EPOCH_UNIX_S",
    "SigningKeyError", "load_signing_key", "signing_timestamp",
]

KEY_LEN = 32
SIGNING_EPOCH_UNIX_S = 1420070400  # 2015-01-01T00:00:00Z
TIMESTAMP_UNITS_PER_S = 100_000  # 10 µs
TIMESTAMP_MAX = (1 << 48) - 1
NEW_STREAM_MAX_LAG = 6_000_000  # one minute, as MAVLink's guide (and pymavlink) have it
MAX_KEY_FILE_BYTES = 4096

ALLOWED_UNSIGNED: frozenset[int] = frozenset({mavlink.MAVLINK_MSG_ID_HEARTBEAT, mavlink.MAVLINK_MSG_ID_RADIO_STATUS})
"""Message ids accepted without a valid signature (see the module docstring)."""

REJECT_REASONS = ("unsigned", "bad_signature", "replay")
REASON_TEXT = {
    "unsigned": "not signed",
    "bad_signature": "bad signature (wrong key or altered frame)",
    "replay": "timestamp not newer than the stream's last (replayed or stale frame)",
}

_HEX64 = re.compile(rb"[0-9A-Fa-f]{64}")


class SigningKeyError(ValueError):
    """The signing key (file) is unusable.  The message never contains the key or the file's content."""


def load_signing_key(path: str | os.PathLike) -> bytes:
    """The 32-byte key in ``path`` (64 hex characters, surrounding whitespace ignored)."""
    p = Path(path)
    try:
        st = p.stat()
        if not stat.S_ISREG(st.st_mode):
            raise SigningKeyError(f"signing key file {p}: not a regular file")
        if st.st_size > MAX_KEY_FILE_BYTES:
            raise SigningKeyError(f"signing key file {p}: {st.st_size} bytes, expected 64 hexadecimal characters")
        raw = p.read_bytes()
    except OSError as exc:
        raise SigningKeyError(f"signing key file {p}: cannot read it ({exc.strerror or type(exc).__name__})") from None
    text = raw.strip()
    if len(text) != 2 * KEY_LEN:
        raise SigningKeyError(f"signing key file {p}: expected 64 hexadecimal characters (a 32-byte key), "
                              f"found {len(text)} bytes after stripping whitespace")
    if not _HEX64.fullmatch(text):
        raise SigningKeyError(f"signing key file {p}: not hexadecimal (expected 64 characters 0-9, a-f)")
    key = bytes.fromhex(text.decode("ascii"))
    if not any(key):
        raise SigningKeyError(f"signing key file {p}: the all-zero key means 'signing off' in MAVLink; "
                              "use a random key")
    if os.name == "posix" and st.st_mode & (stat.S_IRWXG | stat.S_IRWXO):
        log.warning("signing key file %s is accessible by group/others (mode %03o); chmod 600 it", p,
                    stat.S_IMODE(st.st_mode))
    return key


def signing_timestamp(unix_s: float | None = None) -> int:
    """MAVLink's signing timestamp for ``unix_s`` (default now): 10 µs units since 2015-01-01 UTC, 48 bits."""
    now = time.time() if unix_s is None else float(unix_s)
    return min(max(int((now - SIGNING_EPOCH_UNIX_S) * TIMESTAMP_UNITS_PER_S), 0), TIMESTAMP_MAX)


def _frame_source(msgbuf) -> tuple[int, int]:
    if len(msgbuf) >= 7 and msgbuf[0] == mavlink.PROTOCOL_MARKER_V2:
        return msgbuf[5], msgbuf[6]
    if len(msgbuf) >= 5:
        return msgbuf[3], msgbuf[4]
    return 0, 0


def _msg_name(msg_id: int) -> str:
    cls = mavlink.mavlink_map.get(msg_id)
    return cls.msgname if cls is not None else f"id {msg_id}"


class _SigningMAVLink(mavlink.MAVLink):
    """The generated MAVLink class with :class:`LinkSigning`'s send and receive rules."""

    def __init__(self, file, srcSystem: int, srcComponent: int, policy: "LinkSigning") -> None:
        super().__init__(file, srcSystem=srcSystem, srcComponent=srcComponent)
        self._policy = policy
        self._verdict: str | None = None
        self._src = (0, 0)

    def send(self, mavmsg, force_mavlink1: bool = False) -> None:
        self.signing.timestamp = max(self.signing.timestamp, self._policy.now())
        super().send(mavmsg, force_mavlink1=force_mavlink1)

    def decode(self, msgbuf):
        self._verdict = None
        self._src = _frame_source(msgbuf)
        return super().decode(msgbuf)

    def check_signature(self, msgbuf, srcSystem: int, srcComponent: int) -> bool:
        self._verdict = self._policy._verify(self.signing, msgbuf, srcSystem, srcComponent)
        return self._verdict == "ok"


class LinkSigning:
    """Key, policy and counters of one signed link (see the module docstring).

    ``on_reject(reason, message_name, src_system, src_component)`` is called for
    every rejected frame (from inside the link's ``recv``).  ``wall_clock``
    (Unix seconds) drives the signing timestamp.  ``repr`` never shows the key.
    """

    __slots__ = ("_key", "link_id", "allow_unsigned", "_wall", "on_reject", "accepted", "rejected",
                 "allowed_unsigned", "mav")

    def __init__(self, key: bytes, *, link_id: int = 0, allow_unsigned: Iterable[int] = ALLOWED_UNSIGNED,
                 wall_clock: Callable[[], float] = time.time,
                 on_reject: Optional[Callable[[str, str, int, int], None]] = None) -> None:
        if not isinstance(key, (bytes, bytearray)) or len(key) != KEY_LEN:
            raise SigningKeyError(f"a signing key is {KEY_LEN} bytes")
        if not any(key):
            raise SigningKeyError("the all-zero signing key means 'signing off' in MAVLink")
        if not (0 <= link_id <= 255):
            raise ValueError("link_id must be 0..255")
        self._key = bytes(key)
        self.link_id = link_id
        self.allow_unsigned = frozenset(int(i) for i in allow_unsigned)
        self._wall = wall_clock
        self.on_reject = on_reject
        self.accepted = 0  # frames with a valid signature and a fresh timestamp
        self.rejected: collections.Counter = collections.Counter()  # by reason
        self.allowed_unsigned: collections.Counter = collections.Counter()  # by message name
        self.mav: _SigningMAVLink | None = None

    def __repr__(self) -> str:
        names = sorted(_msg_name(i) for i in self.allow_unsigned)
        return (f"LinkSigning(link_id={self.link_id}, allow_unsigned={names}, accepted={self.accepted}, "
                f"rejected={dict(self.rejected)})")

    def __reduce__(self):
        raise TypeError("LinkSigning holds a secret key and is not picklable")

    def now(self) -> int:
        """The wall clock as a signing timestamp."""
        return signing_timestamp(self._wall())

    def install(self, link: "MavlinkUdp") -> None:
        """Sign what ``link`` sends and check what it receives (call before any traffic)."""
        old = link.mav
        mav = _SigningMAVLink(old.file, old.srcSystem, old.srcComponent, self)
        mav.robust_parsing = old.robust_parsing
        mav.seq = old.seq
        s = mav.signing
        s.secret_key = self._key
        s.link_id = self.link_id
        s.sign_outgoing = True
        s.timestamp = self.now()
        s.allow_unsigned_callback = self._allow_unsigned
        link.mav = mav
        link.peer_filter = lambda m: m.get_signed()  # unauthenticated frames never become the peer
        self.mav = mav
        log.info("MAVLink 2 signing on %s (link id %d): all frames sent are signed; accepted unsigned: %s",
                 link.url, self.link_id, ", ".join(sorted(_msg_name(i) for i in self.allow_unsigned)) or "none")

    @property
    def rejected_total(self) -> int:
        return sum(self.rejected.values())

    def counters(self) -> dict:
        """``accepted`` signed frames, ``rejected`` by reason (all three reasons present),
        ``allowed_unsigned`` by message name, and the outgoing ``timestamp``."""
        return {
            "accepted": self.accepted,
            "rejected": {r: self.rejected.get(r, 0) for r in REJECT_REASONS},
            "allowed_unsigned": dict(self.allowed_unsigned),
            "link_id": self.link_id,
            "timestamp": None if self.mav is None else self.mav.signing.timestamp,
        }

    # ------------------------------------------------------------------ receive rules

    def _verify(self, signing, msgbuf, src_system: int, src_component: int) -> str:
        """"ok", "bad_signature" or "replay" for a signed frame (``msgbuf`` ends with the 13-byte block)."""
        expected = hashlib.sha256(self._key + bytes(msgbuf[:-6])).digest()[:6]
        if not hmac.compare_digest(expected, bytes(msgbuf[-6:])):
            return "bad_signature"
        link_id = msgbuf[-13]
        ts = int.from_bytes(bytes(msgbuf[-12:-6]), "little")
        stream = (link_id, src_system, src_component)
        now = max(signing.timestamp, self.now())
        last = signing.stream_timestamps.get(stream)
        if last is not None:
            if ts <= last:
                return "replay"
        elif ts + NEW_STREAM_MAX_LAG < now:
            return "replay"  # a new stream more than a minute old: stale or replayed
        signing.stream_timestamps[stream] = ts
        signing.timestamp = max(now, ts)
        self.accepted += 1
        return "ok"

    def _allow_unsigned(self, mav: _SigningMAVLink, msg_id: int) -> bool:
        """pymavlink's allow_unsigned_callback: called for unsigned frames and for rejected signed ones."""
        reason = mav._verdict or "unsigned"
        name = _msg_name(msg_id)
        if msg_id in self.allow_unsigned:
            self.allowed_unsigned[name] += 1
            return True
        self.rejected[reason] += 1
        if self.on_reject is not None:
            self.on_reject(reason, name, *mav._src)
        return False
