"""MAVLink 2 frames packed straight from field values, byte for byte as pymavlink packs them.

pymavlink's send path (``MAVLink.send(mav.attitude_encode(...))``) builds a
message object, a header object and a bytearray, and strips the payload's
trailing zeros one byte at a time in Python: about 12 µs a frame on this
machine, 6–7 frames per controller step.  :class:`FrameEncoder` packs the same
frame from the generated class's own metadata (wire field order, array
lengths, ``crc_extra``: all generated from the dialect XML) with one
precompiled :class:`struct.Struct` and fastcrc's X.25 CRC.

Only unsigned frames are packed here.  :meth:`FrameEncoder.send` falls back to
pymavlink's path whenever that path would do more than pack: signing
(``mav.signing.sign_outgoing``), a ``send_callback``, or a ``MAVLink`` subclass
whose ``send`` adds rules (:class:`minmpc.service.signing.LinkSigning`).
Sequence numbers and the link's packet/byte counters advance exactly as
pymavlink's ``send`` advances them, so the two paths can be mixed on one link.

Fields are given in the XML's order (the order of the generated ``*_encode``
methods), arrays as sequences of exactly their length; char arrays (strings)
are not supported (no hot message has one).
"""

from __future__ import annotations

import functools
import operator
import struct
from typing import Any

from fastcrc.crc16 import mcrf4xx

from minmpc.proto import mavlink_minmpc as mavlink

__all__ = ["FrameEncoder", "frame_encoder"]

_HEADER = struct.Struct("<BBBBBBBHB")  # STX, len, incompat, compat, seq, sysid, compid, msgid (24 bit)
_CRC = struct.Struct("<H")
_STX_V2 = 253


class FrameEncoder:
    """Packs frames of one message type; build once per type (:func:`frame_encoder`), call per frame."""

    def __init__(self, msg_cls: type[mavlink.MAVLink_message]) -> None:
        names = list(msg_cls.fieldnames)
        wire = list(msg_cls.ordered_fieldnames)
        chars = [n for n, t in zip(names, msg_cls.fieldtypes) if t == "char"]
        if chars:
            raise ValueError(f"FrameEncoder: {msg_cls.msgname} has char fields ({', '.join(chars)}), "
                             "which are not supported")
        self.msg_cls = msg_cls
        self.msgname: str = msg_cls.msgname
        self.n_fields = len(names)
        # for each field on the wire: its position among the arguments and its array length (0: scalar)
        self._plan = tuple((names.index(w), int(n)) for w, n in zip(wire, msg_cls.array_lengths))
        self._arrays = tuple((names[i], n) for i, n in self._plan if n)
        self._pick = operator.itemgetter(*(i for i, _ in self._plan)) if not self._arrays else None
        self._payload = msg_cls.unpacker  # the generated Struct, in wire order
        self._crc_extra = bytes([msg_cls.crc_extra])
        self._id_lo = msg_cls.id & 0xFFFF
        self._id_hi = msg_cls.id >> 16

    def _wire_values(self, fields: tuple) -> tuple | list:
        if len(fields) != self.n_fields:
            raise TypeError(f"{self.msgname}: {self.n_fields} fields expected, got {len(fields)}")
        if self._pick is not None:
            v = self._pick(fields)
            return v if isinstance(v, tuple) else (v,)
        out: list = []
        for i, n in self._plan:
            if n:
                a = fields[i]
                if len(a) != n:
                    raise ValueError(f"{self.msgname}.{self.msg_cls.fieldnames[i]}: {n} values expected, "
                                     f"got {len(a)}")
                out.extend(a)
            else:
                out.append(fields[i])
        return out

    def frame(self, mav: mavlink.MAVLink, *fields: Any) -> bytes:
        """The unsigned MAVLink 2 frame with ``mav``'s current sequence number and ids (seq not advanced)."""
        payload = self._payload.pack(*self._wire_values(fields)).rstrip(b"\0") or b"\0"
        head = _HEADER.pack(_STX_V2, len(payload), 0, 0, mav.seq, mav.srcSystem, mav.srcComponent,
                            self._id_lo, self._id_hi)
        body = head + payload
        return body + _CRC.pack(mcrf4xx(body[1:] + self._crc_extra, 0xFFFF))

    def message(self, *fields: Any) -> mavlink.MAVLink_message:
        """The same as pymavlink's message object (the fallback path, and for tests)."""
        if len(fields) != self.n_fields:
            raise TypeError(f"{self.msgname}: {self.n_fields} fields expected, got {len(fields)}")
        return self.msg_cls(*fields)

    def send(self, mav: mavlink.MAVLink, *fields: Any) -> None:
        """What ``mav.send(self.message(*fields))`` does: write the frame to ``mav.file``, advance seq and counters."""
        if mav.signing.sign_outgoing or mav.send_callback is not None or type(mav).send is not _PLAIN_SEND:
            mav.send(self.message(*fields))
            return
        buf = self.frame(mav, *fields)
        mav.file.write(buf)
        mav.seq = (mav.seq + 1) % 256
        mav.total_packets_sent += 1
        mav.total_bytes_sent += len(buf)


_PLAIN_SEND = mavlink.MAVLink.send


@functools.cache
def frame_encoder(msg_cls: type[mavlink.MAVLink_message]) -> FrameEncoder:
    """The (shared, immutable) encoder of ``msg_cls``."""
    return FrameEncoder(msg_cls)
