"""Reliability: bad input never crashes, hangs or misleads (issue "Reliability", §1).

During a running lockstep SITL scenario a seeded fuzzer (sysid/compid 77/77,
its own UDP port) sends more than 10,000 malformed and mutated datagrams to
each of the three endpoints:

* ``gcs`` — the service's ground-station port (udpin);
* ``sim`` — the simulator's port (udpin);
* ``sim_local`` — the service's simulator-link socket (its ephemeral local
  port, from ``DIR/service-ports.json``).

Frame kinds: random bytes, truncated valid frames, bad CRCs, bit-flipped valid
frames, MAVLink 1 frames, unknown message ids, several frames in one datagram,
messages for another target system / component, and CRC-valid frames with
out-of-range or non-finite fields (MANUAL_CONTROL axes beyond ±1000, thrust
< 0, all axes INT16_MAX; RC_CHANNELS_OVERRIDE outside 1000..2000 µs; arming
with NaN; PARAM_SET NaN/±Inf; HIL_ACTUATOR_CONTROLS NaN or |c| > 1 for the
current lockstep times; non-finite ODOMETRY / MINMPC_ROTOR_SPEED; spoofed
MINMPC_SIM_STATUS / MINMPC_COLLISION), a HEARTBEAT from sysid 77 too.  Nothing
it sends is legitimate input for this vehicle (no in-range control addressed
to sysid 1), so the run must be *exactly* the undisturbed one: same outcome,
every process exits normally, the step logs are identical but for the
wall-clock solver timings — and every endpoint counted what it rejected.
"""

from __future__ import annotations

import json
import math
import random
import re
import socket
import struct
import threading
import time
from pathlib import Path

import pytest

from minmpc.proto import mavlink_minmpc as mavlink
from minmpc.service.runlog import read_steps
from minmpc.sim.scenario import builtin_scenario
from minmpc.sitl import SIM_LISTENING, SitlOptions, run_scenario_sitl

STEPS = 1500  # 22.5 s of sim time: the fuzzing (from step ~67 over FUZZ_SIM_S) ends well before it
SEED = 20261213
FRAMES_PER_ENDPOINT = 10_500
FUZZ_SIM_S = 12.0  # the fuzzing is spread over this much of the run's sim time (800 steps), whatever its speed
REPLY_TIMEOUT_S = 30.0  # wall clock: no reply from the service for this long ends the fuzzing (the run is over)
ENDPOINTS = ("gcs", "sim", "sim_local")
TIMING_FIELDS = ("prep_ms", "feedback_ms", "total_ms")
PERIOD_US = 15_000
INT16_MAX = 32767
PARAM_NAMES = ("MI_NB", "MI_R", "MI_MU1", "MI_MU2", "MI_THETA2", "MI_ZETA", "MI_LAMBDA0", "MI_MAX_TILT",
               "COM_RC_LOSS_T", "MI_NO_BLEND", "MI_NOBLEND_LAM", "MI_DEADLINE_MS")


def _without_timing(msg: dict) -> dict:
    m = json.loads(json.dumps(msg))
    for k in TIMING_FIELDS:
        m["solver"].pop(k)
    return m


# ---------------------------------------------------------------------- frame generator


class FrameFuzzer:
    """Seeded malformed / mutated MAVLink datagrams (``random.Random(seed)``), sender 77/77."""

    def __init__(self, seed: int) -> None:
        self.rng = random.Random(seed)
        self.mav = mavlink.MAVLink(None, srcSystem=77, srcComponent=77)
        self.kinds: dict[str, int] = {}

    # -- CRC-valid messages whose content must be rejected (never legitimate input for sysid 1)
    def _axis_out(self) -> int:
        r = self.rng
        return r.choice([r.randint(1001, INT16_MAX - 1), r.randint(-32768, -1001)])

    def _bad_float(self) -> float:
        return self.rng.choice([math.nan, math.inf, -math.inf])

    def _t_usec(self) -> int:
        # the lockstep times of the run (and beyond): a command for the current time would be "matched"
        return self.rng.randint(0, STEPS + 5) * PERIOD_US

    def bad_message(self):
        """One message a hostile or broken peer might send, of 16 kinds (one method each)."""
        kind = self.rng.randrange(16)
        return getattr(self, f"_bad_{kind}")()

    def _bad_0(self):
        m = self.mav
        return m.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                  mavlink.MAV_STATE_ACTIVE)

    def _bad_1(self):
        """One axis out of range, the others in range."""
        r, m = self.rng, self.mav
        axes = [r.randint(-1000, 1000), r.randint(-1000, 1000), r.randint(0, 1000), r.randint(-1000, 1000)]
        i = r.randrange(4)
        axes[i] = self._axis_out() if i != 2 else r.choice([r.randint(-32768, -1), r.randint(1001, 32766)])
        return m.manual_control_encode(1, *axes, 0)

    def _bad_2(self):
        """Thrust < 0 only."""
        r, m = self.rng, self.mav
        return m.manual_control_encode(1, r.randint(-1000, 1000), r.randint(-1000, 1000),
                                       r.randint(-32768, -1), 0, 0)

    def _bad_3(self):
        """INT16_MAX on every stick axis: sets nothing."""
        r, m = self.rng, self.mav
        return m.manual_control_encode(1, INT16_MAX, INT16_MAX, INT16_MAX, r.randint(-1000, 1000), 0)

    def _bad_4(self):
        """In-range sticks for another system (or broadcast, which pilot input may not use)."""
        r, m = self.rng, self.mav
        return m.manual_control_encode(r.choice([0, *range(2, 256)]), r.randint(-1000, 1000),
                                       r.randint(-1000, 1000), r.randint(0, 1000), 0, 0)

    def _bad_5(self):
        """RC override outside 1000..2000 µs."""
        r, m = self.rng, self.mav
        ch = [r.randint(1000, 2000) for _ in range(4)]
        ch[r.randrange(4)] = r.choice([r.randint(1, 999), r.randint(2001, 65534)])
        return m.rc_channels_override_encode(1, 0, *ch, 0, 0, 0, 0)

    def _bad_6(self):
        """Arm / disarm with a non-finite or invalid param1."""
        r, m = self.rng, self.mav
        return m.command_long_encode(1, r.choice([0, 1]), mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                     r.choice([self._bad_float(), 2.0, -1.0, 0.5]), 0, 0, 0, 0, 0, 0)

    def _bad_7(self):
        """A command for another system / component."""
        r, m = self.rng, self.mav
        ts, tc = r.choice([(r.randint(2, 255), r.randint(0, 255)), (1, r.randint(2, 255))])
        return m.command_long_encode(ts, tc, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, float(r.randint(0, 1)),
                                     0, 0, 0, 0, 0, 0)

    def _bad_8(self):
        m = self.mav
        return m.command_int_encode(1, 1, 0, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, self._bad_float(),
                                    0, 0, 0, 0, 0, 0)

    def _bad_9(self):
        """Non-finite parameter values, and an unknown name."""
        r, m = self.rng, self.mav
        name = r.choice(PARAM_NAMES + ("NO_SUCH_PARAM",))
        return m.param_set_encode(1, 1, name.encode(), self._bad_float(), mavlink.MAV_PARAM_TYPE_REAL32)

    def _bad_10(self):
        """Rotor commands: NaN / Inf or |c| > 1, armed, lockstep, for a run time."""
        r, m = self.rng, self.mav
        c = [r.uniform(-1, 1) for _ in range(16)]
        i = r.randrange(4)
        c[i] = r.choice([self._bad_float(), r.uniform(1.001, 1e6), -r.uniform(1.001, 1e6)])
        return m.hil_actuator_controls_encode(self._t_usec(), c, mavlink.MAV_MODE_FLAG_SAFETY_ARMED,
                                              mavlink.HIL_ACTUATOR_CONTROLS_FLAGS_LOCKSTEP)

    def _bad_11(self):
        """Non-finite ODOMETRY."""
        r, m = self.rng, self.mav
        v = [r.uniform(-5, 5) for _ in range(10)]
        v[r.randrange(10)] = self._bad_float()
        return m.odometry_encode(self._t_usec(), mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_FRD,
                                 v[0], v[1], v[2], [1.0, 0.0, 0.0, 0.0], v[3], v[4], v[5], v[6], v[7], v[8],
                                 [math.nan] * 21, [math.nan] * 21)

    def _bad_12(self):
        """Rotor speeds with NaN, or ODOMETRY in the wrong frames."""
        r, m = self.rng, self.mav
        if r.random() < 0.5:
            om = [r.uniform(0, 5) for _ in range(4)]
            om[r.randrange(4)] = self._bad_float()
            return m.minmpc_rotor_speed_encode(self._t_usec(), om, [math.nan] * 4)
        return m.odometry_encode(self._t_usec(), mavlink.MAV_FRAME_BODY_FRD, mavlink.MAV_FRAME_LOCAL_NED,
                                 0, 0, 0, [1.0, 0.0, 0.0, 0.0], 0, 0, 0, 0, 0, 0, [math.nan] * 21,
                                 [math.nan] * 21)

    def _bad_13(self):
        """Spoofed simulator status / collision."""
        r, m = self.rng, self.mav
        if r.random() < 0.5:
            return m.minmpc_sim_status_encode(self._t_usec(), r.randint(0, STEPS), r.randint(0, 255))
        return m.minmpc_collision_encode(self._t_usec(), r.randint(-1, 5), -0.1, 0, 0, 0)

    def _bad_14(self):
        """TIMESYNC replies (ignored) and requests for another system."""
        r, m = self.rng, self.mav
        return m.param_request_list_encode(r.randint(2, 255), 1) if r.random() < 0.5 else \
            m.timesync_encode(r.randint(1, 2**62), r.randint(0, 2**62))

    def _bad_15(self):
        """An unsupported message with a non-finite field."""
        m = self.mav
        return m.set_position_target_local_ned_encode(0, 1, 1, 1, 0, self._bad_float(), 0, 0, 0, 0, 0, 0, 0, 0,
                                                      0, 0)

    def _v2(self, msg) -> bytes:
        return bytes(msg.pack(self.mav))

    def unknown_msgid_frame(self) -> bytes:
        r = self.rng
        known = set(mavlink.mavlink_map)
        while True:
            msgid = r.randint(0, (1 << 24) - 1)
            if msgid not in known:
                break
        payload = bytes(r.getrandbits(8) for _ in range(r.randint(1, 60)))
        hdr = struct.pack("<BBBBBBB", mavlink.PROTOCOL_MARKER_V2, len(payload), 0, 0, r.randint(0, 255), 77, 77)
        hdr += struct.pack("<I", msgid)[:3]
        crc = mavlink.x25crc(hdr[1:] + payload)
        crc.accumulate(bytes([r.randint(0, 255)]))  # any CRC_EXTRA: an unknown id cannot be verified
        return hdr + payload + struct.pack("<H", crc.crc)

    def datagram(self) -> bytes:
        r = self.rng
        kind = r.choices(["random", "truncated", "bad_crc", "bitflip", "v1", "unknown_msgid", "multi", "valid_bad"],
                         weights=[2, 2, 2, 2, 1, 1, 1, 4])[0]
        self.kinds[kind] = self.kinds.get(kind, 0) + 1
        if kind == "random":
            return bytes(r.getrandbits(8) for _ in range(r.randint(1, 300)))
        if kind == "truncated":
            f = self._v2(self.bad_message())
            return f[:r.randint(1, len(f) - 1)]
        if kind == "bad_crc":
            f = bytearray(self._v2(self.bad_message()))
            i = r.randrange(10, len(f))  # payload or checksum
            f[i] ^= r.randint(1, 255)
            return bytes(f)
        if kind == "bitflip":
            f = bytearray(self._v2(self.bad_message()))
            for _ in range(r.randint(1, 4)):
                f[r.randrange(len(f))] ^= 1 << r.randrange(8)
            return bytes(f)
        if kind == "v1":
            while True:
                msg = self.bad_message()
                if msg.id < 256:
                    try:
                        return bytes(msg.pack(self.mav, force_mavlink1=True))
                    except struct.error:
                        continue
        if kind == "unknown_msgid":
            return self.unknown_msgid_frame()
        if kind == "multi":  # several frames and garbage in one datagram
            parts = [self._v2(self.bad_message()) for _ in range(r.randint(2, 4))]
            parts.insert(r.randrange(len(parts) + 1), bytes(r.getrandbits(8) for _ in range(r.randint(1, 20))))
            return b"".join(parts)
        return self._v2(self.bad_message())


def test_fuzzer_is_seeded_and_sends_nothing_acceptable():
    """The generator is reproducible and no CRC-valid frame it makes is in-range input for sysid 1."""
    a, b = FrameFuzzer(SEED), FrameFuzzer(SEED)
    da = [a.datagram() for _ in range(2000)]
    assert da == [b.datagram() for _ in range(2000)]
    assert set(a.kinds) == {"random", "truncated", "bad_crc", "bitflip", "v1", "unknown_msgid", "multi", "valid_bad"}
    from minmpc.proto.manual import decode_manual_control, InputStatus, neutral_sticks

    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    for d in da:
        for m in parser.parse_buffer(d) or []:
            if m.get_type() == "MANUAL_CONTROL" and m.target == 1:
                dec = decode_manual_control(m.x, m.y, m.z, m.r, neutral_sticks(0.5))
                assert dec.status is not InputStatus.ACCEPTED
        parser.buf, parser.buf_index = bytearray(), 0
        parser.expected_length = mavlink.HEADER_LEN_V1 + 2


# ---------------------------------------------------------------------- the runs


def _sim_port(out_dir: Path) -> int:
    """The port the run's simulator bound (it listens on an ephemeral one and logs it: sitl.SIM_LISTENING)."""
    m = SIM_LISTENING.search((out_dir / "sim.log").read_text(errors="replace"))
    assert m, "the simulator has not logged its port"
    return int(m.group(1))


class _FuzzThread(threading.Thread):
    def __init__(self, out_dir: Path, children: dict, frames: dict, kinds: dict) -> None:
        super().__init__(daemon=True)
        self.out_dir = out_dir
        self.children = children
        self.sent = {e: 0 for e in ENDPOINTS}
        self.replies = 0
        self.last_reply = math.nan
        self.sim_ms = -1  # the run's sim time as the newest ATTITUDE reply says, ms
        self.sim_ms_start = self.sim_ms_end = -1  # when the fuzzing began and ended, ms of sim time
        self.duration_s = math.nan
        self.error: BaseException | None = None
        self.started_at_step: str | None = None
        self.done = threading.Event()
        self.frames = frames
        self.kinds = kinds

    def _wait_running(self) -> dict:
        """Fuzz a *running* scenario: once the service has flushed its first 67 steps to log.mcap
        (in lockstep the service waits for its first ground station, the pilot, before step 0:
        a fuzzer heard from first would be that ground station)."""
        deadline = time.monotonic() + 60
        ports = self.out_dir / "service-ports.json"
        mcap = self.out_dir / "log.mcap"
        size0 = 0
        while time.monotonic() < deadline:
            size = mcap.stat().st_size if mcap.exists() else 0
            if size0 == 0:
                size0 = size  # the header, flushed at open
            elif size > size0 + 5000 and ports.exists():
                return json.loads(ports.read_text())
            time.sleep(0.005)
        raise TimeoutError("the scenario did not start")

    def _read_replies(self, sock: socket.socket) -> None:
        """Count what the service answered the fuzzer (a ground station to it) and follow the run's sim
        time in its ATTITUDE stream (time_boot_ms), the clock the fuzzing is paced by."""
        while True:
            try:
                data, _ = sock.recvfrom(65535)
            except (BlockingIOError, ConnectionRefusedError):
                return
            self.replies += 1
            self.last_reply = time.monotonic()
            for m in self._parser.parse_buffer(data) or []:
                if m.get_type() == "ATTITUDE":
                    self.sim_ms = max(self.sim_ms, int(m.time_boot_ms))

    def run(self) -> None:
        try:
            ports = self._wait_running()
            addr = {"gcs": ("127.0.0.1", ports["gcs"]), "sim": ("127.0.0.1", _sim_port(self.out_dir)),
                    "sim_local": ("127.0.0.1", ports["sim_local"])}
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sock.bind(("127.0.0.1", 0))
            sock.setblocking(False)
            hello = mavlink.MAVLink(None, srcSystem=77, srcComponent=77)
            self._parser = mavlink.MAVLink(None)
            self._parser.robust_parsing = True
            t0 = self.last_reply = time.monotonic()
            try:
                # a HEARTBEAT first: the service streams to the fuzzer from now on, its clock with it
                hb = hello.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
                sock.sendto(bytes(hb.pack(hello)), addr["gcs"])
                while self.sim_ms < 0 and time.monotonic() - self.last_reply < REPLY_TIMEOUT_S:
                    self._read_replies(sock)
                    time.sleep(0.001)
                self.sim_ms_start = self.sim_ms
                for i in range(FRAMES_PER_ENDPOINT):
                    # paced by the run's progress: frame i once i/N of FUZZ_SIM_S of sim time has passed
                    due_ms = self.sim_ms_start + 1e3 * FUZZ_SIM_S * i / FRAMES_PER_ENDPOINT
                    self._read_replies(sock)
                    while self.sim_ms < due_ms:
                        if time.monotonic() - self.last_reply > REPLY_TIMEOUT_S:
                            raise TimeoutError(f"the service stopped answering at sim time {self.sim_ms} ms, "
                                               f"{i} of {FRAMES_PER_ENDPOINT} datagrams sent to each endpoint")
                        time.sleep(0.0005)
                        self._read_replies(sock)
                    for e in ENDPOINTS:
                        try:
                            sock.sendto(self.frames[e][i], addr[e])
                            self.sent[e] += 1
                        except (BlockingIOError, ConnectionRefusedError):
                            pass
                self.sim_ms_end = self.sim_ms
            finally:
                self.duration_s = time.monotonic() - t0
                sock.close()
        except BaseException as exc:  # reported by the test
            self.error = exc
        finally:
            self.done.set()


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    scenario = builtin_scenario("helix-novice")
    base = tmp_path_factory.mktemp("fuzz-base")
    fuzzed = tmp_path_factory.mktemp("fuzz-run")
    t0 = time.monotonic()
    s_base = run_scenario_sitl(scenario, base, SitlOptions(steps=STEPS, zenoh=False, timeout_s=120))
    t_base = time.monotonic() - t0
    holder: dict = {}
    fz = FrameFuzzer(SEED)
    frames = {e: [fz.datagram() for _ in range(FRAMES_PER_ENDPOINT)] for e in ENDPOINTS}

    def start_fuzzer(children):
        holder["children"] = children
        holder["fuzz"] = th = _FuzzThread(fuzzed, children, frames, fz.kinds)
        th.start()

    t0 = time.monotonic()
    s_fuzz = run_scenario_sitl(scenario, fuzzed, SitlOptions(steps=STEPS, zenoh=False, timeout_s=120,
                                                             on_started=start_fuzzer))
    t_fuzz = time.monotonic() - t0
    th = holder["fuzz"]
    th.done.wait(30)
    return {"base": (base, s_base, t_base), "fuzz": (fuzzed, s_fuzz, t_fuzz), "thread": th,
            "children": holder["children"]}


def test_fuzzed_run_completes_like_the_undisturbed_one(runs):
    base, s_base, _ = runs["base"]
    fuzzed, s_fuzz, t_fuzz = runs["fuzz"]
    th = runs["thread"]
    assert th.error is None, th.error
    print(f"fuzzer sent {th.sent} datagrams ({th.kinds}), got {th.replies} replies in {th.duration_s:.2f} s "
          f"(sim time {th.sim_ms_start}..{th.sim_ms_end} ms); fuzzed run {t_fuzz:.1f} s")
    # the fuzzing ran its course inside the run (it is paced by the run's own clock), whatever the
    # machine's speed; how many datagrams the kernel took is reported above, not required
    assert 0 <= th.sim_ms_start < th.sim_ms_end < STEPS * PERIOD_US / 1000, (th.sim_ms_start, th.sim_ms_end)
    assert th.sim_ms_end - th.sim_ms_start >= 1e3 * FUZZ_SIM_S * (1 - 1 / FRAMES_PER_ENDPOINT) - 15
    assert s_fuzz["outcome"] == s_base["outcome"] == "completed"
    assert s_fuzz["steps"] == s_base["steps"] == STEPS
    # every process exited normally (run_scenario_sitl raises for an early exit; check the codes too)
    for name, proc in runs["children"].items():
        assert proc.returncode == 0, f"{name} exited with {proc.returncode}"
    la = [_without_timing(m) for m in read_steps(base / "log.mcap")]
    lb = [_without_timing(m) for m in read_steps(fuzzed / "log.mcap")]
    assert len(la) == len(lb) == STEPS
    assert la == lb  # lockstep: bit-identical but for the wall-clock solver timings
    svc = (fuzzed / "service.log").read_text(errors="replace")
    assert "pilot input timeout" not in svc and "Traceback" not in svc


def _sim_link_counters(sim_log: Path) -> dict:
    m = re.search(r"link counters (\{.*\})\s*$", sim_log.read_text(errors="replace"), re.M)
    assert m, "no link counters line in sim.log"
    return json.loads(m.group(1))


def test_fuzzed_frames_were_counted_as_rejected(runs):
    fuzzed, _, _ = runs["fuzz"]
    base, _, _ = runs["base"]
    c = json.loads((fuzzed / "service-counters.json").read_text())
    gcs, gl = c["gcs"], c["gcs"]["link"]
    sim_local = c["sim_link"]
    sim = _sim_link_counters(fuzzed / "sim.log")
    base_c = json.loads((base / "service-counters.json").read_text())
    base_sim = _sim_link_counters(base / "sim.log")
    print("gcs link:", gl)
    print("gcs rejected:", gcs["rejected"], "rejected_inputs", gcs["rejected_inputs"])
    print("service sim link:", sim_local)
    print("simulator link:", sim)
    th = runs["thread"]

    def handled(link: dict) -> int:
        """Datagrams with at least one counted outcome, at most: every frame parsed (ok or bad) and every
        datagram refused unparsed.  A read datagram that produced none would leave this below ``datagrams``."""
        r = link["rejected"]
        return link["frames_ok"] + link["bad_frames"] + sum(r.get(k, 0) for k in ("oversize", "other_peer",
                                                                                 "signature"))

    # What each port read of the fuzz, against what was sent (reported: the kernel may drop datagrams that
    # do not fit a socket buffer, by design for a flood).  The simulator and the service's simulator link
    # only listen to each other, so every fuzz datagram they read is refused unparsed as another peer's,
    # and the count of those is exactly what they read of the fuzz.
    gcs_read = gl["datagrams"] - base_c["gcs"]["link"]["datagrams"]  # (the pilot's traffic is the same in both)
    sim_read = sim["rejected"].get("other_peer", 0) - base_sim["rejected"].get("other_peer", 0)
    local_read = sim_local["rejected"].get("other_peer", 0)
    print(f"read of the fuzz: gcs ~{gcs_read}, sim {sim_read}, sim_local {local_read} (sent {th.sent})")
    for name, link in (("gcs", gl), ("sim", sim), ("sim_local", sim_local)):
        assert handled(link) >= link["datagrams"], (name, link)  # none read and left uncounted
    assert sim["bad_frames"] == 0 and sim_local["bad_frames"] == 0, (sim, sim_local)  # never parsed
    assert base_c["sim_link"]["rejected"].get("other_peer", 0) == 0
    # the datagrams read beyond the undisturbed run's are the fuzz, all of them refused as another peer's
    assert sim["datagrams"] - base_sim["datagrams"] == pytest.approx(sim_read, abs=50)  # (heartbeats: 1 Hz)
    reads = {"gcs": gcs_read, "sim": sim_read, "sim_local": local_read}
    assert all(n >= FRAMES_PER_ENDPOINT // 10 for n in reads.values()), reads  # each port was under the fuzz
    # ground-station port: parse-level rejections and content rejections by reason, in proportion to what it
    # read: the floors that held for the whole fuzz read (10,500), scaled to the share of it this port read
    share = gcs_read / FRAMES_PER_ENDPOINT
    for reason in ("bad_data", "unknown_msgid"):
        assert gl["rejected"].get(reason, 0) > 100 * share, (reason, gl)
    assert gl["bad_frames"] > 3000 * share
    for reason in ("out_of_range", "no_axes", "other_target", "other_component"):
        assert gcs["rejected"].get(reason, 0) > 50 * share, (reason, gcs["rejected"])
    assert gcs["rejected"].get("unknown_param", 0) > 5 * share, gcs["rejected"]  # 1 in 13 PARAM_SETs
    assert sum(v for k, v in gcs["rejected"].items() if k.startswith("param_")) > 50 * share  # NaN / ±Inf
    assert gcs["rejected_inputs"] > 500 * share
    assert base_c["gcs"]["rejected_inputs"] == 0 and base_c["gcs"]["rejected"] == {}
    assert c["health"]["rejected_states"] == 0 and c["health"]["pilot_timeouts"] == 0


# ---------------------------------------------------------------------- the rules the run relies on


def _hb(link):
    return link.mav.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)


def _link_pair(peer_mode: str):
    from minmpc.proto.link import MavlinkUdp

    srv = MavlinkUdp("udpin:127.0.0.1:0", peer_mode=peer_mode)
    a = MavlinkUdp(f"udpout:127.0.0.1:{srv.local_port}", source_system=255, source_component=190)
    b = MavlinkUdp(f"udpout:127.0.0.1:{srv.local_port}", source_system=77, source_component=77)
    return srv, a, b


def test_sticky_peer_is_kept_while_alive_and_others_are_dropped(monkeypatch):
    from minmpc.proto import link as linkmod
    from minmpc.proto.link import MavlinkUdp

    srv, a, b = _link_pair("sticky")
    try:
        a.send(_hb(a))
        assert srv.recv(2.0) is not None and srv.peer == ("127.0.0.1", a.local_port)
        b.send(_hb(b))
        assert srv.recv(0.3) is None  # not delivered
        assert srv.peer == ("127.0.0.1", a.local_port) and srv.counters.rejected["other_peer"] == 1
        a2 = MavlinkUdp(f"udpout:127.0.0.1:{srv.local_port}", source_system=255, source_component=190)
        a2.send(_hb(a2))  # the peer restarted on a new port: same ids, it takes over at once
        assert srv.recv(2.0) is not None and srv.peer == ("127.0.0.1", a2.local_port)
        a2.close()
        a.send(_hb(a))  # (and the old port may come back: same ids)
        assert srv.recv(2.0) is not None and srv.peer == ("127.0.0.1", a.local_port)
        srv.send(_hb(srv))
        assert a.recv(2.0) is not None and b.recv(0.2) is None
        monkeypatch.setattr(linkmod, "PEER_TAKEOVER_S", 0.3)
        time.sleep(0.35)  # the peer fell silent (a restarted service): the next valid sender takes over
        b.send(_hb(b))
        assert srv.recv(2.0) is not None and srv.peer == ("127.0.0.1", b.local_port)
    finally:
        for x in (srv, a, b):
            x.close()


def test_recent_peers_all_get_what_is_sent():
    srv, a, b = _link_pair("recent")
    try:
        a.send(_hb(a))
        assert srv.recv(2.0) is not None
        b.send(_hb(b))  # a stray sender of one valid frame adds itself, it does not take over
        assert srv.recv(2.0) is not None
        assert set(srv.peers()) == {("127.0.0.1", a.local_port), ("127.0.0.1", b.local_port)}
        srv.send(_hb(srv))
        assert a.recv(2.0) is not None and b.recv(2.0) is not None
    finally:
        for x in (srv, a, b):
            x.close()


def test_udpout_reads_only_its_remote_and_a_flood_is_bounded(monkeypatch):
    from minmpc.proto import link as linkmod

    monkeypatch.setattr(linkmod, "MAX_DATAGRAMS_PER_PUMP", 10)  # the kernel buffer holds ~250 small datagrams
    srv, a, b = _link_pair("latest")
    stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        a.send(_hb(a))
        assert srv.recv(2.0) is not None
        for _ in range(25):
            stranger.sendto(bytes(_hb(a).pack(a.mav)), ("127.0.0.1", a.local_port))
        time.sleep(0.1)
        assert a.recv(0.0) is None
        assert a.counters.rejected["other_peer"] == linkmod.MAX_DATAGRAMS_PER_PUMP  # one call, bounded work
        assert a.recv(0.2) is None and a.counters.rejected["other_peer"] == 25
        srv.send(_hb(srv))
        assert a.recv(2.0) is not None  # the real remote still gets through
    finally:
        stranger.close()
        for x in (srv, a, b):
            x.close()


def test_non_finite_states_never_reach_the_controller():
    from minmpc.service.daemon import _StateAssembler

    m = mavlink.MAVLink(None, 1, 200)
    asm = _StateAssembler()
    ok_rot = m.minmpc_rotor_speed_encode(15000, [3.0] * 4, [0.0] * 4)
    for i in range(9):  # position, velocity, body rates
        v = [0.0] * 9
        v[i] = math.nan
        odo = m.odometry_encode(15000, mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_FRD, v[0], v[1], v[2],
                                [1.0, 0.0, 0.0, 0.0], v[3], v[4], v[5], v[6], v[7], v[8], [math.nan] * 21,
                                [math.nan] * 21)
        assert asm.add(odo) is None and asm.add(ok_rot) is None
    odo = m.odometry_encode(15000, mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_FRD, 0, 0, -1,
                            [1.0, 0.0, 0.0, 0.0], 0, 0, 0, 0, 0, 0, [math.nan] * 21, [math.nan] * 21)
    assert asm.add(odo) is None and asm.add(m.minmpc_rotor_speed_encode(15000, [math.inf, 3, 3, 3], [0] * 4)) is None
    assert asm.rejected == 10
