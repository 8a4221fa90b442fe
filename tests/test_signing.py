"""MAVLink 2 message signing on the ground-station link (service/signing.py, service/gcs.py, --signing-key-file).

Peers are pymavlink MAVLink objects (inside MavlinkUdp) with ``mav.signing`` set up
by hand, as a signing ground station's library would be.
"""

from __future__ import annotations

import hashlib
import json
import logging
import signal
import subprocess
import sys
import time

import pytest

from minmpc.model import QuadrotorParams, hover_state
from minmpc.pilot import StickMapping
from minmpc.proto import mavlink_minmpc as mavlink
from minmpc.proto.link import MavlinkUdp
from minmpc.service.gcs import ArmEvent, GroundStationLink, ManualInputEvent, ParamChangedEvent
from minmpc.service.params import ParamTable
from minmpc.service.signing import (
    ALLOWED_UNSIGNED,
    LinkSigning,
    SigningKeyError,
    load_signing_key,
    signing_timestamp,
)

KEY = hashlib.sha256(b"minmpc signing test key").digest()
KEY_HEX = KEY.hex()
WRONG_KEY = hashlib.sha256(b"not the key").digest()
QUIET_S = 0.15

ARM = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
BLEND = {"lambda": 0.75, "d_res_m": 0.05, "d_max_m": 0.05, "d_sat_m": 0.04}
SOLVER = {"prep_us": 2000, "feedback_us": 1500, "qp_status": "ok", "qp_iter": 7, "failures": 0, "overruns": 0}


def _publish(gcs: GroundStationLink) -> list[str]:
    return gcs.publish(0.0, hover_state(QuadrotorParams()), BLEND, SOLVER, armed=False, step=0, force_all=True)


class FakeClock:
    def __init__(self, t: float = 100.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def _setup_signing(mav, key: bytes, *, link_id: int = 0, timestamp: int | None = None) -> None:
    s = mav.signing
    s.secret_key = key
    s.link_id = link_id
    s.sign_outgoing = True
    s.timestamp = signing_timestamp() if timestamp is None else timestamp
    s.allow_unsigned_callback = lambda _mav, _msg_id: False


def _peer(port: int, key: bytes | None, sysid: int, compid: int, **kw) -> MavlinkUdp:
    p = MavlinkUdp(f"udpout:127.0.0.1:{port}", source_system=sysid, source_component=compid)
    if key is not None:
        _setup_signing(p.mav, key, **kw)
    return p


def _heartbeat(mav) -> None:
    mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)


def _drain(link: MavlinkUdp, quiet_s: float = QUIET_S) -> list:
    out = []
    while (m := link.recv(quiet_s)) is not None:
        out.append(m)
    return out


def _types(msgs) -> list[str]:
    return [m.get_type() for m in msgs]


def _sig_timestamp(msg) -> int:
    buf = bytes(msg.get_msgbuf())
    return int.from_bytes(buf[-12:-6], "little")


class Rig:
    """A signing GroundStationLink and a ground station with the right key (255/190), connected."""

    def __init__(self, key: bytes = KEY) -> None:
        self.clock = FakeClock()
        self.params = ParamTable()
        self.gcs = GroundStationLink("udpin:127.0.0.1:0", self.params, StickMapping(QuadrotorParams()),
                                     clock=self.clock, signing_key=key)
        self.good = _peer(self.gcs.port, KEY, 255, 190)
        self.others: list[MavlinkUdp] = []
        _heartbeat(self.good.mav)
        assert self.gcs.poll(1.0) == []
        assert self.gcs.connected

    def peer(self, key: bytes | None, sysid: int = 254, compid: int = 191, **kw) -> MavlinkUdp:
        p = _peer(self.gcs.port, key, sysid, compid, **kw)
        self.others.append(p)
        return p

    def exchange(self, peer: MavlinkUdp, send, timeout_s: float = 0.5) -> list:
        """``peer`` sends; the link handles what arrives (a rejected frame: waits out ``timeout_s``)."""
        send(peer.mav)
        return self.gcs.poll(timeout_s)

    def close(self) -> None:
        for p in (self.good, *self.others):
            p.close()
        self.gcs.close()


@pytest.fixture
def rig():
    r = Rig()
    yield r
    r.close()


# ---------------------------------------------------------------------- the right key


def test_signed_peer_arms_sets_a_parameter_and_flies(rig):
    events = rig.exchange(rig.good, lambda m: m.command_long_send(1, 1, ARM, 0, 1, 0, 0, 0, 0, 0, 0))
    assert events == [ArmEvent(True)] and rig.gcs.armed
    (ack,) = [m for m in _drain(rig.good) if m.get_type() == "COMMAND_ACK"]
    assert (ack.command, ack.result) == (ARM, mavlink.MAV_RESULT_ACCEPTED)
    assert ack.get_signed()

    events = rig.exchange(rig.good, lambda m: m.param_set_send(1, 1, b"MI_R", 0.2, mavlink.MAV_PARAM_TYPE_REAL32))
    assert events == [ParamChangedEvent("MI_R", 0.2)] and rig.params.get("MI_R") == 0.2
    (pv,) = [m for m in _drain(rig.good) if m.get_type() == "PARAM_VALUE"]
    assert pv.param_id == "MI_R" and pv.get_signed()

    before = rig.gcs.sticks()
    events = rig.exchange(rig.good, lambda m: m.manual_control_send(1, 500, -300, 700, 0, 0))
    assert len(events) == 1 and isinstance(events[0], ManualInputEvent)
    s = rig.gcs.sticks()
    assert s != before and (s.pitch, s.roll, s.thrust) == pytest.approx((0.5, -0.3, 0.7))

    c = rig.gcs.counters()
    assert c["signing"]["accepted"] == 4  # the heartbeat and three requests
    assert c["signing"]["rejected"] == {"unsigned": 0, "bad_signature": 0, "replay": 0}
    assert c["link"]["rejected"].get("signature", 0) == 0


# ---------------------------------------------------------------------- wrong key, no key


@pytest.mark.parametrize("key, reason", [(WRONG_KEY, "bad_signature"), (None, "unsigned")],
                         ids=["wrong-key", "no-key"])
def test_wrong_key_and_unsigned_peers_are_rejected_and_counted(rig, key, reason):
    bad = rig.peer(key)
    good_port = rig.good.local_port

    # their HEARTBEAT is seen (allow-listed) but does not make them the peer
    assert rig.exchange(bad, _heartbeat) == []
    c = rig.gcs.counters()
    assert c["received"]["HEARTBEAT"] == 2
    assert c["signing"]["allowed_unsigned"] == {"HEARTBEAT": 1}
    assert rig.gcs.link.peer == ("127.0.0.1", good_port)

    sticks = rig.gcs.sticks()
    attempts = [
        lambda m: m.command_long_send(1, 1, ARM, 0, 1, 0, 0, 0, 0, 0, 0),
        lambda m: m.command_int_send(1, 1, 0, ARM, 0, 0, 1, 0, 0, 0, 0, 0, 0),
        lambda m: m.param_set_send(1, 1, b"MI_R", 0.3, mavlink.MAV_PARAM_TYPE_REAL32),
        lambda m: m.param_request_list_send(1, 1),
        lambda m: m.param_request_read_send(1, 1, b"MI_R", -1),
        lambda m: m.manual_control_send(1, 900, 900, 900, 0, 0),
        lambda m: m.rc_channels_override_send(1, 1, 2000, 1000, 1900, 1500, 0, 0, 0, 0),
        lambda m: m.timesync_send(0, 123),
    ]
    for send in attempts:
        assert rig.exchange(bad, send, 0.1) == []
    assert not rig.gcs.armed
    assert rig.params.get("MI_R") == 0.175
    assert rig.gcs.sticks() == sticks and rig.gcs.input_source is None

    # nothing answered: not to them (never the peer), not to the signed ground station either
    assert _drain(bad) == []
    answered = _types(_drain(rig.good))
    assert not {"COMMAND_ACK", "PARAM_VALUE", "TIMESYNC", "STATUSTEXT"} & set(answered)
    assert rig.gcs.link.peer == ("127.0.0.1", good_port)

    n = len(attempts)
    c = rig.gcs.counters()
    assert c["rejected"][reason] == n
    assert c["signing"]["rejected"] == {"unsigned": 0, "bad_signature": 0, "replay": 0, reason: n}
    assert c["link"]["rejected"]["signature"] == n
    assert c["link"]["bad_frames"] == 0  # intact frames: not counted as corruption
    assert "COMMAND_LONG" not in c["received"] and "MANUAL_CONTROL" not in c["received"]

    # the right key still works afterwards
    assert rig.exchange(rig.good, lambda m: m.command_long_send(1, 1, ARM, 0, 1, 0, 0, 0, 0, 0, 0)) == \
        [ArmEvent(True)]


def test_keyless_ground_station_alone_gets_nothing():
    params = ParamTable()
    with GroundStationLink("udpin:127.0.0.1:0", params, StickMapping(QuadrotorParams()),
                           signing_key=KEY) as gcs, _peer(gcs.port, None, 255, 190) as keyless:
        _heartbeat(keyless.mav)
        assert gcs.poll(0.5) == []
        assert gcs.counters()["received"] == {"HEARTBEAT": 1}
        assert not gcs.connected  # an unsigned HEARTBEAT does not make a peer
        assert gcs.tick() is True
        keyless.mav.command_long_send(1, 1, ARM, 0, 1, 0, 0, 0, 0, 0, 0)
        assert gcs.poll(0.3) == []
        assert _drain(keyless) == []


def test_unsigned_mavlink1_frame_is_rejected(rig):
    bad = rig.peer(None)
    frame = bad.mav.command_long_encode(1, 1, ARM, 0, 1, 0, 0, 0, 0, 0, 0).pack(bad.mav, force_mavlink1=True)
    assert frame[0] == mavlink.PROTOCOL_MARKER_V1
    bad.sock.sendto(frame, bad.peer)
    assert rig.gcs.poll(0.5) == []
    assert rig.gcs.counters()["rejected"]["unsigned"] == 1 and not rig.gcs.armed


# ---------------------------------------------------------------------- replay


def test_replayed_signed_frame_is_rejected(rig):
    m = rig.good.mav
    captured = m.manual_control_encode(1, 500, 0, 600, 0, 0).pack(m)  # the exact signed bytes
    m.seq = (m.seq + 1) % 256
    rig.good.sock.sendto(captured, rig.good.peer)
    assert len(rig.gcs.poll(0.5)) == 1 and rig.gcs.sticks().pitch == pytest.approx(0.5)

    assert len(rig.exchange(rig.good, lambda mm: mm.manual_control_send(1, -500, 0, 400, 0, 0))) == 1
    assert rig.gcs.sticks().pitch == pytest.approx(-0.5)

    rig.good.sock.sendto(captured, rig.good.peer)  # an attacker resends what it saw
    assert rig.gcs.poll(0.5) == []
    assert rig.gcs.sticks().pitch == pytest.approx(-0.5)
    c = rig.gcs.counters()
    assert c["rejected"]["replay"] == 1 and c["signing"]["rejected"]["replay"] == 1
    assert c["received"]["MANUAL_CONTROL"] == 2


def test_new_stream_more_than_a_minute_old_is_a_replay(rig):
    late = rig.peer(KEY, sysid=253, timestamp=signing_timestamp(time.time() - 120))
    assert rig.exchange(late, lambda m: m.command_long_send(1, 1, ARM, 0, 1, 0, 0, 0, 0, 0, 0)) == []
    assert rig.gcs.counters()["rejected"]["replay"] == 1 and not rig.gcs.armed
    recent = rig.peer(KEY, sysid=252, timestamp=signing_timestamp(time.time() - 30))
    assert rig.exchange(recent, lambda m: m.command_long_send(1, 1, ARM, 0, 1, 0, 0, 0, 0, 0, 0)) == \
        [ArmEvent(True)]


def test_forged_frame_does_not_block_the_stream(rig):
    """A wrongly signed frame claiming the ground station's stream with a far-future timestamp must not
    move that stream's timestamp (pymavlink's stock check_signature records it before checking)."""
    forger = rig.peer(WRONG_KEY, sysid=255, compid=190, timestamp=(1 << 48) - 100)
    assert rig.exchange(forger, lambda m: m.manual_control_send(1, 900, 0, 900, 0, 0)) == []
    assert rig.gcs.counters()["rejected"]["bad_signature"] == 1
    events = rig.exchange(rig.good, lambda m: m.manual_control_send(1, 200, 0, 500, 0, 0))
    assert len(events) == 1 and rig.gcs.sticks().pitch == pytest.approx(0.2)


# ---------------------------------------------------------------------- what the service sends


def test_outgoing_frames_are_signed_with_a_wall_clock_timestamp(rig):
    assert rig.gcs.tick()
    (hb,) = _drain(rig.good)  # the good peer's parser only passes validly signed frames
    assert hb.get_type() == "HEARTBEAT" and hb.get_signed() and hb.get_link_id() == 0
    assert hb.get_header().incompat_flags & mavlink.MAVLINK_IFLAG_SIGNED
    assert abs(_sig_timestamp(hb) - signing_timestamp()) < 5 * 100_000  # 10 µs units since 2015-01-01

    sent = _publish(rig.gcs)
    got = _drain(rig.good)
    assert _types(got) == sent and all(m.get_signed() for m in got)
    stamps = [_sig_timestamp(m) for m in [hb, *got]]
    assert stamps == sorted(stamps) and len(set(stamps)) == len(stamps)  # strictly increasing

    # pymavlink without a key decodes signed frames as usual, without checking them: get_signed() is False
    keyless = mavlink.MAVLink(None)
    keyless.robust_parsing = True
    (plain,) = keyless.parse_buffer(bytes(hb.get_msgbuf()))
    assert plain.get_type() == "HEARTBEAT" and not plain.get_signed()
    assert plain.type == mavlink.MAV_TYPE_QUADROTOR
    # with another key they are refused
    other = mavlink.MAVLink(None)
    other.robust_parsing = True
    _setup_signing(other, WRONG_KEY)
    (refused,) = other.parse_buffer(bytes(hb.get_msgbuf()))
    assert refused.get_type() == "BAD_DATA" and refused.reason == "Invalid signature"


def test_restarted_service_is_not_taken_for_a_replay():
    verifier = mavlink.MAVLink(None)  # one ground-station parser that sees both service runs
    verifier.robust_parsing = True
    _setup_signing(verifier, KEY)
    stamps = []
    for _run in range(2):
        r = Rig()
        try:
            for _ in range(100):
                r.gcs.send_heartbeat()
            frames = _drain(r.good)
            assert len(frames) == 100
            for f in frames:
                (m,) = verifier.parse_buffer(bytes(f.get_msgbuf()))
                assert m.get_type() == "HEARTBEAT" and m.get_signed()
            stamps.append((_sig_timestamp(frames[0]), _sig_timestamp(frames[-1])))
        finally:
            r.close()
    assert stamps[1][0] > stamps[0][1]


def test_sys_status_counts_signature_rejections(rig):
    bad = rig.peer(None)
    for _ in range(3):
        rig.exchange(bad, lambda m: m.command_long_send(1, 1, ARM, 0, 1, 0, 0, 0, 0, 0, 0), 0.1)
    _publish(rig.gcs)
    (ss,) = [m for m in _drain(rig.good) if m.get_type() == "SYS_STATUS"]
    assert ss.errors_count4 == 3 and ss.errors_comm == 0 and ss.drop_rate_comm == 0


def test_without_a_key_nothing_changes():
    params = ParamTable()
    with GroundStationLink("udpin:127.0.0.1:0", params, StickMapping(QuadrotorParams())) as gcs, \
            _peer(gcs.port, None, 255, 190) as p:
        assert gcs.signing is None and gcs.counters()["signing"] is None
        p.mav.command_long_send(1, 1, ARM, 0, 1, 0, 0, 0, 0, 0, 0)
        assert gcs.poll(0.5) == [ArmEvent(True)]
        (ack,) = [m for m in _drain(p) if m.get_type() == "COMMAND_ACK"]
        assert not ack.get_header().incompat_flags & mavlink.MAVLINK_IFLAG_SIGNED


# ---------------------------------------------------------------------- the key stays secret


def _assert_no_key(text: str) -> None:
    assert KEY_HEX not in text and KEY_HEX.upper() not in text
    assert repr(KEY) not in text and str(list(KEY)) not in text


def test_key_never_in_logs_counters_or_config(rig, caplog, tmp_path):
    caplog.set_level(logging.DEBUG)
    kf = tmp_path / "key.hex"
    kf.write_text(KEY_HEX + "\n")
    kf.chmod(0o644)
    assert load_signing_key(kf) == KEY  # warns about the mode, naming the file only
    wrong, keyless = rig.peer(WRONG_KEY, sysid=250), rig.peer(None, sysid=251)
    for p in (wrong, keyless):
        _heartbeat(p.mav)
        for _ in range(5):
            p.mav.command_long_send(1, 1, ARM, 0, 1, 0, 0, 0, 0, 0, 0)
    m = rig.good.mav
    frame = m.manual_control_encode(1, 100, 0, 500, 0, 0).pack(m)
    for _ in range(3):
        rig.good.sock.sendto(frame, rig.good.peer)
    rig.exchange(rig.good, lambda mm: mm.param_set_send(1, 1, b"MI_R", 0.25, mavlink.MAV_PARAM_TYPE_REAL32))
    rig.gcs.poll(0.3)
    rig.clock.t += 2.0
    keyless.mav.command_long_send(1, 1, ARM, 0, 1, 0, 0, 0, 0, 0, 0)
    rig.gcs.poll(0.3)
    rig.gcs.tick()

    c = rig.gcs.counters()
    assert c["signing"]["rejected"] == {"unsigned": 6, "bad_signature": 5, "replay": 2}
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert "rejected COMMAND_LONG from 251/191: not signed" in warnings
    assert "rejected COMMAND_LONG from 250/191: bad signature (wrong key or altered frame)" in warnings
    assert any(w.startswith("rejected MANUAL_CONTROL from 255/190: timestamp not newer") for w in warnings)
    # rate-limited: one warning per reason per second, then a count of what was suppressed
    assert sum("not signed" in w for w in warnings) == 2
    assert any(w.endswith("not signed (4 similar suppressed)") for w in warnings)
    assert any("key.hex" in w and "chmod 600" in w for w in warnings)

    _assert_no_key(caplog.text)
    _assert_no_key(json.dumps(c))
    _assert_no_key(repr(c) + repr(rig.gcs.signing) + repr(rig.gcs.link.mav.signing))
    _assert_no_key(json.dumps(rig.params.as_dict()))
    assert not any("SIGN" in name for name in rig.params.as_dict())
    with pytest.raises(TypeError):
        import pickle

        pickle.dumps(rig.gcs.signing)


def test_bad_key_bytes_are_refused_without_showing_them():
    params, mapping = ParamTable(), StickMapping(QuadrotorParams())
    for bad in (KEY[:31], KEY + b"x", bytes(32), KEY_HEX.encode()):
        with pytest.raises(SigningKeyError) as ei:
            GroundStationLink("udpin:127.0.0.1:0", params, mapping, signing_key=bad)
        _assert_no_key(str(ei.value))
        assert bad.hex() not in str(ei.value)


# ---------------------------------------------------------------------- the key file


def test_load_signing_key_accepts_64_hex_characters(tmp_path):
    for i, text in enumerate([KEY_HEX, KEY_HEX + "\n", f"  {KEY_HEX.upper()}\r\n\n"]):
        f = tmp_path / f"k{i}"
        f.write_text(text)
        assert load_signing_key(f) == KEY
        assert load_signing_key(str(f)) == KEY


@pytest.mark.parametrize("content, match", [
    (b"", "expected 64 hexadecimal characters.*found 0 bytes"),
    (KEY_HEX[:-1].encode(), "found 63 bytes"),
    ((KEY_HEX + "ab").encode(), "found 66 bytes"),
    (("g" + KEY_HEX[1:]).encode(), "not hexadecimal"),
    ((KEY_HEX[:32] + " " + KEY_HEX[32:]).encode(), "found 65 bytes"),
    (b"correct horse battery staple", "expected 64 hexadecimal characters"),
    (b"0" * 64, "all-zero key"),
    (b"\xff" * 64, "not hexadecimal"),
    ((KEY_HEX + "\n" + KEY_HEX).encode(), "found 129 bytes"),
], ids=["empty", "short", "long", "non-hex", "inner-space", "passphrase", "all-zero", "binary", "two-lines"])
def test_bad_key_file_is_refused_without_showing_it(tmp_path, content, match):
    f = tmp_path / "signing.key"
    f.write_bytes(content)
    with pytest.raises(SigningKeyError, match=match) as ei:
        load_signing_key(f)
    msg = str(ei.value)
    assert isinstance(ei.value, ValueError)
    assert str(f) in msg
    if content.strip():
        assert content.strip().decode("latin-1") not in msg
    for part in (KEY_HEX[:16], KEY_HEX[-16:], "horse"):
        assert part not in msg


def test_missing_or_odd_key_file(tmp_path):
    with pytest.raises(SigningKeyError, match="cannot read it"):
        load_signing_key(tmp_path / "absent")
    with pytest.raises(SigningKeyError, match="not a regular file"):
        load_signing_key(tmp_path)
    big = tmp_path / "big"
    big.write_bytes(b"a" * 10000)
    with pytest.raises(SigningKeyError, match="10000 bytes"):
        load_signing_key(big)


def test_send_timestamp_follows_the_wall_clock():
    wall = [1.7e9]
    s = LinkSigning(KEY, wall_clock=lambda: wall[0])
    with MavlinkUdp("udpin:127.0.0.1:0") as link:
        s.install(link)
        hb = lambda: link.mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, 0, 0, 0, 0)  # noqa: E731
        assert link.mav.signing.timestamp == signing_timestamp(wall[0])
        link.send(hb())  # no peer: the frame is built (and signed), then dropped
        assert link.mav.signing.timestamp == signing_timestamp(wall[0]) + 1
        wall[0] += 120.0  # an idle minute or two: the next frame is stamped with the wall clock, not behind it
        link.send(hb())
        assert link.mav.signing.timestamp == signing_timestamp(wall[0]) + 1
        before = link.mav.signing.timestamp
        wall[0] -= 1000.0  # the wall clock steps back: timestamps still increase
        link.send(hb())
        assert link.mav.signing.timestamp == before + 1


def test_link_signing_defaults():
    s = LinkSigning(KEY)
    assert s.allow_unsigned == ALLOWED_UNSIGNED == {mavlink.MAVLINK_MSG_ID_HEARTBEAT,
                                                    mavlink.MAVLINK_MSG_ID_RADIO_STATUS}
    assert "HEARTBEAT" in repr(s) and KEY_HEX not in repr(s)
    assert signing_timestamp(1420070400.0) == 0
    assert signing_timestamp(1420070401.5) == 150_000


# ---------------------------------------------------------------------- the real service process


def _start_service(tmp_path, key_file, gcs_port: int, sim_port: int):
    out = (tmp_path / "svc.out").open("w")
    err = (tmp_path / "svc.err").open("w")
    proc = subprocess.Popen(
        [sys.executable, "-m", "minmpc", "service", "--scenario", "helix-novice",
         "--gcs", f"udpin:127.0.0.1:{gcs_port}", "--sim", f"udpout:127.0.0.1:{sim_port}", "--no-zenoh",
         "--signing-key-file", str(key_file), "-vv"],
        stdout=out, stderr=err, stdin=subprocess.DEVNULL)
    return proc, out, err


def test_service_process_with_a_signing_key(tmp_path):
    from minmpc.sitl import free_port

    key_file = tmp_path / "key.hex"
    key_file.write_text(KEY_HEX + "\n")
    key_file.chmod(0o600)
    gcs_port, sim_port = free_port(), free_port()
    proc, out, err = _start_service(tmp_path, key_file, gcs_port, sim_port)
    good = _peer(gcs_port, KEY, 255, 190)
    keyless = _peer(gcs_port, None, 254, 190)
    try:
        deadline = time.monotonic() + 60
        hb = None
        while hb is None and time.monotonic() < deadline:
            assert proc.poll() is None, (tmp_path / "svc.err").read_text()
            _heartbeat(good.mav)
            hb = good.recv(0.5, ("HEARTBEAT",))
        assert hb is not None, "no HEARTBEAT from the service"
        assert hb.get_signed() and hb.get_srcSystem() == 1

        good.mav.command_long_send(1, 1, ARM, 0, 1, 0, 0, 0, 0, 0, 0)
        ack = good.recv_match(("COMMAND_ACK",), 5.0)
        assert (ack.command, ack.result) == (ARM, mavlink.MAV_RESULT_ACCEPTED) and ack.get_signed()

        # the keyless peer's disarm gets nothing, and changes nothing
        _heartbeat(keyless.mav)
        keyless.mav.command_long_send(1, 1, ARM, 0, 0, 0, 0, 0, 0, 0, 0)
        assert keyless.recv(2.0) is None
        t_end = time.monotonic() + 2.5
        seen = []
        while time.monotonic() < t_end:
            m = good.recv(0.2)
            if m is not None:
                seen.append(m)
        assert "COMMAND_ACK" not in _types(seen)
        beats = [m for m in seen if m.get_type() == "HEARTBEAT"]
        assert beats and all(m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED for m in beats)
    finally:
        good.close()
        keyless.close()
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
        try:
            rc = proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()
            raise
        out.close()
        err.close()
    stdout, stderr = (tmp_path / "svc.out").read_text(), (tmp_path / "svc.err").read_text()
    assert rc == 0, stderr
    _assert_no_key(stdout + stderr)
    assert "rejected COMMAND_LONG from 254/190: not signed" in stderr
    assert "MAVLink 2 signing on" in stderr


def test_service_process_refuses_a_bad_key_file(tmp_path):
    key_file = tmp_path / "key.hex"
    key_file.write_text(KEY_HEX[:40] + "\n")
    r = subprocess.run([sys.executable, "-m", "minmpc", "service", "--no-zenoh", "--gcs", "udpin:127.0.0.1:0",
                        "--signing-key-file", str(key_file)], capture_output=True, text=True, timeout=120,
                       stdin=subprocess.DEVNULL)
    assert r.returncode == 2
    assert str(key_file) in r.stderr and "expected 64 hexadecimal characters" in r.stderr
    assert KEY_HEX[:40] not in r.stdout + r.stderr
