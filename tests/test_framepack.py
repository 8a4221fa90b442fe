"""``proto.framepack`` against pymavlink, the second implementation: the same bytes for every message.

Exact byte equality is the only tolerance that makes sense here: both paths
pack the same values with the same ``struct`` formats, so any difference is a
wrong field order, array, trimming, header or CRC.
"""

from __future__ import annotations

import inspect

import numpy as np
import pytest

from minmpc.proto import mavlink_minmpc as mavlink
from minmpc.proto.framepack import FrameEncoder, frame_encoder
from minmpc.proto.link import MavlinkUdp
from minmpc.service.signing import LinkSigning

INT_RANGES = {
    "uint8_t": (0, 2**8 - 1), "int8_t": (-(2**7), 2**7 - 1),
    "uint16_t": (0, 2**16 - 1), "int16_t": (-(2**15), 2**15 - 1),
    "uint32_t": (0, 2**32 - 1), "int32_t": (-(2**31), 2**31 - 1),
    "uint64_t": (0, 2**64 - 1), "int64_t": (-(2**63), 2**63 - 1),
}
HOT = ["ATTITUDE", "LOCAL_POSITION_NED", "MINMPC_ROTOR_SPEED", "MINMPC_BLEND", "MINMPC_SOLVER",
       "HIL_ACTUATOR_CONTROLS", "ODOMETRY", "MANUAL_CONTROL", "SYS_STATUS", "HEARTBEAT"]


def _classes() -> list[type]:
    return [c for _, c in inspect.getmembers(mavlink, inspect.isclass)
            if issubclass(c, mavlink.MAVLink_message) and c is not mavlink.MAVLink_message
            and getattr(c, "msgname", None) and "char" not in c.fieldtypes]


def _values(cls: type, rng: np.random.Generator, zero: bool = False) -> list:
    alen = dict(zip(cls.ordered_fieldnames, cls.array_lengths))
    out = []
    for name, ftype in zip(cls.fieldnames, cls.fieldtypes):
        def one():
            if zero:
                return 0.0 if ftype in ("float", "double") else 0
            if ftype in ("float", "double"):
                return float(rng.normal(0.0, 100.0))
            lo, hi = INT_RANGES[ftype]
            return int(rng.integers(lo, hi, endpoint=True, dtype=np.uint64 if ftype == "uint64_t" else np.int64))
        n = alen[name]
        out.append([one() for _ in range(n)] if n else one())
    return out


def test_every_message_without_strings_is_covered():
    names = {c.msgname for c in _classes()}
    assert set(HOT) <= names
    assert len(names) > 150  # the whole of common.xml plus minmpc.xml, not a hand-picked few


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_frames_equal_pymavlink_for_every_message(seed):
    rng = np.random.default_rng(seed)
    mav = mavlink.MAVLink(None, srcSystem=int(rng.integers(1, 256)), srcComponent=int(rng.integers(0, 256)))
    for cls in _classes():
        mav.seq = int(rng.integers(0, 256))
        vals = _values(cls, rng)
        enc = FrameEncoder(cls)
        assert enc.frame(mav, *vals) == cls(*vals).pack(mav), cls.msgname


def test_all_zero_payload_trims_to_one_byte_as_pymavlink():
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    for cls in _classes():
        vals = _values(cls, np.random.default_rng(0), zero=True)
        got = FrameEncoder(cls).frame(mav, *vals)
        assert got == cls(*vals).pack(mav), cls.msgname
        assert got[1] == 1  # payload length byte: one zero byte is kept


def test_frames_parse_back_with_pymavlink():
    rng = np.random.default_rng(5)
    tx = mavlink.MAVLink(None, srcSystem=7, srcComponent=3)
    rx = mavlink.MAVLink(None)
    for name in HOT:
        cls = getattr(mavlink, f"MAVLink_{name.lower()}_message")
        vals = _values(cls, rng)
        m = rx.parse_char(frame_encoder(cls).frame(tx, *vals))
        assert m is not None and m.get_type() == name
        assert m.get_srcSystem() == 7 and m.get_srcComponent() == 3


class _Capture:
    def __init__(self) -> None:
        self.frames: list[bytes] = []

    def write(self, data: bytes) -> int:
        self.frames.append(bytes(data))
        return len(data)


def test_send_advances_seq_and_counters_like_pymavlink_and_the_paths_mix():
    rng = np.random.default_rng(9)
    fast, slow = _Capture(), _Capture()
    a = mavlink.MAVLink(fast, srcSystem=1, srcComponent=1)
    b = mavlink.MAVLink(slow, srcSystem=1, srcComponent=1)
    a.seq = b.seq = 250  # across the wrap at 256
    for i in range(12):
        cls = getattr(mavlink, f"MAVLink_{HOT[i % len(HOT)].lower()}_message")
        vals = _values(cls, rng)
        if i % 3 == 0:
            a.send(cls(*vals))  # pymavlink's own path on the same link in between
        else:
            frame_encoder(cls).send(a, *vals)
        b.send(cls(*vals))
    assert fast.frames == slow.frames
    assert (a.seq, a.total_packets_sent, a.total_bytes_sent) == (b.seq, b.total_packets_sent, b.total_bytes_sent)
    assert a.seq == (250 + 12) % 256


def test_signed_links_take_pymavlink_path_and_stay_signed(tmp_path):
    key = bytes(range(1, 33))
    ts = 1_000_000.0
    links = [MavlinkUdp("udpin:127.0.0.1:0", source_system=1, source_component=1) for _ in range(2)]
    try:
        caps = []
        for link in links:
            LinkSigning(key, wall_clock=lambda: ts).install(link)
            cap = _Capture()
            link.mav.file = cap
            caps.append(cap)
        vals = _values(mavlink.MAVLink_attitude_message, np.random.default_rng(3))
        frame_encoder(mavlink.MAVLink_attitude_message).send(links[0].mav, *vals)
        links[1].mav.send(mavlink.MAVLink_attitude_message(*vals))
        assert caps[0].frames == caps[1].frames
        frame = caps[0].frames[0]
        assert frame[2] & mavlink.MAVLINK_IFLAG_SIGNED  # incompat flags: signed
        assert len(frame) == 12 + frame[1] + 13  # header + payload + CRC + 13-byte signature
    finally:
        for link in links:
            link.close()


def test_send_callback_takes_pymavlink_path():
    seen = []
    cap = _Capture()
    mav = mavlink.MAVLink(cap, srcSystem=1, srcComponent=1)
    mav.set_send_callback(lambda m: seen.append(m.get_type()))
    frame_encoder(mavlink.MAVLink_heartbeat_message).send(mav, 2, 3, 0, 0, 4, 3)
    assert seen == ["HEARTBEAT"] and len(cap.frames) == 1


def test_wrong_field_counts_and_array_lengths_are_refused():
    enc = frame_encoder(mavlink.MAVLink_minmpc_rotor_speed_message)
    mav = mavlink.MAVLink(None)
    with pytest.raises(TypeError, match=r"MINMPC_ROTOR_SPEED: 3 fields expected, got 2"):
        enc.frame(mav, 0, [1.0] * 4)
    with pytest.raises(ValueError, match=r"MINMPC_ROTOR_SPEED\.tau_nm: 4 values expected, got 3"):
        enc.frame(mav, 0, [1.0] * 4, [0.0] * 3)
    with pytest.raises(TypeError, match=r"ATTITUDE: 7 fields expected, got 6"):
        frame_encoder(mavlink.MAVLink_attitude_message).frame(mav, *range(6))


def test_messages_with_strings_are_refused():
    with pytest.raises(ValueError, match=r"STATUSTEXT has char fields \(text\)"):
        FrameEncoder(mavlink.MAVLink_statustext_message)
