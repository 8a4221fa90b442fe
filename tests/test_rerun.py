"""``minmpc rerun``: Rerun recordings of a real short run and of live loopback telemetry, read back.

The from-log recording is made from a real closed loop (120 controller steps =
1.8 s of helix-novice, in process) and read back from the ``.rrd`` file with the
SDK's chunk reader (``rerun.chunk.RrdReader``; rerun-sdk 0.41 has no
``rerun.dataframe`` any more); every check compares what the file holds with
what the MCAP log holds.

Precision of the comparisons: Rerun stores positions, quaternions and radii as
float32, so a recorded position must equal the log's float64 value rounded to
float32 exactly (``np.float32(x)``), i.e. within a relative 2**-24 ~ 6e-8 (half
an ulp) of it; scalars (λ, deviation, Ω) are float64 and must be equal; the
``sim_time`` timeline holds integer nanoseconds, ``round(t_s * 1e9)``, so within
0.5 ns of the log's times.

The live tests use Zenoh on 127.0.0.1 only (a TelemetryPublisher listening on a
free TCP port, multicast and gossip scouting off, no scouting calls); every
session is closed in ``finally``/``with`` blocks and every wait is bounded.
Everything is written under ``tmp_path``.
"""

from __future__ import annotations

import math
import os
import signal
import socket
import sys
import threading
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from helpers.telemetry_pub import Publishing
from minmpc import rerunrec as R
from minmpc.inproc import RunOptions, run_scenario_inproc
from minmpc.model import rotation_body_to_inertial
from minmpc.proto import telemetry as T
from minmpc.service.runlog import read_steps, read_summary
from minmpc.service.telemetry import TelemetryPublisher, load_zenoh_config, wait_for_subscribers
from minmpc.sim.scenario import builtin_scenario, load_scenario
from minmpc.sim.world import Box, Cylinder
from minmpc.sitl import free_port

STEPS = 120
VEHICLE = "rr1"
F32_RTOL = 2.0 ** -24  # half an ulp of float32, relative


# ----------------------------------------------------------------------------- reading .rrd files


@dataclass
class Entity:
    """What an .rrd holds for one entity path: the static components and the temporal rows.

    ``static``: component column -> its batch (a list); ``rows``: one dict per
    temporal row (timeline names -> int64 values, ns for durations; component
    columns -> their batch), in logging order (row ids).
    """

    static: dict[str, list] = field(default_factory=dict)
    rows: list[dict] = field(default_factory=list)

    def column(self, name: str) -> list:
        return [r[name] for r in self.rows if r.get(name) is not None]

    def array(self, name: str, dtype=np.float32) -> np.ndarray:
        """The rows' batches of ``name`` (each of length 1) as one array, first element of each batch."""
        return np.array([b[0] for b in self.column(name)], dtype=dtype)


def read_rrd(path: Path) -> dict[str, Entity]:
    # the test extra pins rerun-sdk >= 0.41, whose chunk API reads .rrd files back
    import pyarrow as pa
    from rerun.chunk import RrdReader

    out: dict[str, Entity] = defaultdict(Entity)
    keyed: dict[str, list[tuple[bytes, dict]]] = defaultdict(list)
    for chunk in RrdReader(path).stream():
        batch = chunk.to_record_batch()
        names = batch.schema.names
        ent = out[chunk.entity_path]
        cols = {}
        for name in names:
            col = batch.column(name)
            if pa.types.is_duration(col.type) or pa.types.is_timestamp(col.type):
                col = col.cast(pa.int64())
            cols[name] = col.to_pylist()
        row_ids = cols.pop("rerun.controls.RowId")
        if chunk.is_static:
            for name, values in cols.items():
                if values[-1] is not None:
                    ent.static[name] = values[-1]
            continue
        for i, rid in enumerate(row_ids):
            keyed[chunk.entity_path].append((rid, {name: values[i] for name, values in cols.items()}))
    for path_, rows in keyed.items():
        out[path_].rows = [r for _, r in sorted(rows, key=lambda x: x[0])]
    return dict(out)


def rotation_from_quaternion(q: np.ndarray) -> np.ndarray:
    x, y, z, w = np.asarray(q, dtype=float) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def model_rotation(euler: np.ndarray) -> np.ndarray:
    return np.array(ca.DM(rotation_body_to_inertial(ca.DM(list(map(float, euler))))))


def distance_to_polyline(points: np.ndarray, path: np.ndarray) -> np.ndarray:
    """Distance of each point (m, 3) to the polyline ``path`` (n, 3)."""
    a, b = path[:-1], path[1:]
    ab = b - a
    L2 = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-30)
    best = np.full(len(points), np.inf)
    for chunk in np.array_split(np.arange(len(points)), max(1, len(points) // 256)):
        p = points[chunk][:, None, :]
        t = np.clip(np.einsum("mij,ij->mi", p - a[None], ab) / L2, 0.0, 1.0)
        d = np.linalg.norm(p - (a[None] + t[..., None] * ab[None]), axis=-1)
        best[chunk] = d.min(axis=1)
    return best


# ----------------------------------------------------------------------------- a real run


@pytest.fixture(scope="module")
def flight(tmp_path_factory) -> Path:
    """A real 120-step helix-novice run directory (log.mcap, summary.json)."""
    out = tmp_path_factory.mktemp("rerun-flight") / "helix-novice"
    res = run_scenario_inproc(load_scenario(builtin_scenario("helix-novice")), out,
                              RunOptions(steps=STEPS, deadline_s=math.inf))
    assert res.log_path is not None and len(res.records) == STEPS
    return out


@pytest.fixture(scope="module")
def converted(flight, tmp_path_factory) -> tuple[Path, dict[str, Entity]]:
    out = tmp_path_factory.mktemp("rerun-out") / "run.rrd"
    assert R.main(["--from-log", str(flight), "--out", str(out)]) == 0
    return out, read_rrd(out)


def test_from_log_entities_and_timeline(flight, converted):
    out, data = converted
    steps = list(read_steps(flight / "log.mcap"))
    assert len(steps) == STEPS
    expected = {"/world", "/world/vehicle", "/world/vehicle/body", "/world/vehicle/body/rotors",
                "/world/vehicle/sphere", "/world/trajectory/00000", "/world/trajectory/00001",
                "/world/reference", "/world/reference/now", "/world/tube", "/world/tube/now", "/world/arena",
                "/world/goal", "/plots/lambda", "/plots/deviation_m", "/plots/tube_radius_m", "/summary",
                *(f"/world/obstacles/{i}" for i in range(5)), *(f"/plots/omega_khz/{i}" for i in range(1, 5))}
    assert expected <= set(data), sorted(expected - set(data))
    assert "/world/trajectory/00002" not in data  # 119 segments = blocks of 64 + 55

    veh = data["/world/vehicle"]
    assert len(veh.rows) == STEPS  # one vehicle sample per logged step
    t_s = np.array([s["t_s"] for s in steps])
    ns = np.array([r["sim_time"] for r in veh.rows], dtype=np.int64)
    assert np.array_equal(ns, np.rint(t_s * 1e9).astype(np.int64))
    assert np.max(np.abs(ns * 1e-9 - t_s)) <= 0.5e-9 + 1e-15
    assert (ns[0], ns[-1]) == (0, round(t_s[-1] * 1e9)) and t_s[-1] == pytest.approx((STEPS - 1) * 0.015)
    assert np.all(np.diff(ns) > 0)
    # every temporal row of the per-step entities is on sim_time, and no wall clock is recorded from a log
    for path in ("/world/vehicle", "/plots/lambda", "/plots/deviation_m", "/world/reference/now"):
        rows = data[path].rows
        assert len(rows) == STEPS and all("sim_time" in r and "log_time" not in r for r in rows), path
        assert np.array_equal([r["sim_time"] for r in rows], ns), path
    assert data["/world"].static  # the z-up view coordinates


def test_from_log_values_equal_the_log(flight, converted):
    _, data = converted
    steps = list(read_steps(flight / "log.mcap"))
    summary = read_summary(flight / "log.mcap")
    pos = np.array([s["pos_m"] for s in steps])
    ref = np.array([s["ref_pos_m"] for s in steps])
    euler = np.array([s["euler_rad"] for s in steps])
    assert np.ptp(pos, axis=0).max() > 1e-3  # the vehicle moved: the comparison is not trivially of constants

    veh = data["/world/vehicle"]
    rec_pos = veh.array("Transform3D:translation")
    assert rec_pos.dtype == np.float32 and rec_pos.shape == (STEPS, 3)
    assert np.array_equal(rec_pos, pos.astype(np.float32))  # float32 rounding of the logged value, exactly
    np.testing.assert_allclose(rec_pos.astype(float), pos, rtol=F32_RTOL, atol=0)
    quats = veh.array("Transform3D:quaternion")
    for k in (0, STEPS // 2, STEPS - 1):
        np.testing.assert_allclose(rotation_from_quaternion(quats[k]), model_rotation(euler[k]), atol=1e-6)

    lam = data["/plots/lambda"].array("Scalars:scalars", float)
    assert np.array_equal(lam, [s["blend"]["lambda"] for s in steps])  # float64: exact
    dev = data["/plots/deviation_m"].array("Scalars:scalars", float)
    assert np.array_equal(dev, [s["deviation_m"] for s in steps])
    for i in range(4):
        w = data[f"/plots/omega_khz/{i + 1}"].array("Scalars:scalars", float)
        assert np.array_equal(w, [s["omega_khz"][i] for s in steps])

    r = summary["tube_radius_m"]
    tube_r = data["/plots/tube_radius_m"]
    assert tube_r.array("Scalars:scalars", float).tolist() == [r, r]
    assert [row["sim_time"] for row in tube_r.rows] == [0, round(steps[-1]["t_s"] * 1e9)]

    # the full logged reference as one static strip; the current reference point and ball per step
    (strip,) = data["/world/reference"].static["LineStrips3D:strips"]
    assert np.array_equal(np.array(strip, dtype=np.float32), ref.astype(np.float32))
    assert np.array_equal(data["/world/reference/now"].array("Points3D:positions"), ref.astype(np.float32))
    now = data["/world/tube/now"]
    assert np.array_equal(now.array("Ellipsoids3D:centers"), ref.astype(np.float32))
    assert np.array_equal(np.array(now.static["Ellipsoids3D:half_sizes"], dtype=np.float32),
                          np.full((1, 3), r, dtype=np.float32))


def test_from_log_trail_is_the_path_flown_so_far(flight, converted):
    _, data = converted
    steps = list(read_steps(flight / "log.mcap"))
    pos32 = np.array([s["pos_m"] for s in steps]).astype(np.float32)
    ns = np.rint(np.array([s["t_s"] for s in steps]) * 1e9).astype(np.int64)
    blocks = sorted(p for p in data if p.startswith("/world/trajectory/"))
    assert blocks == ["/world/trajectory/00000", "/world/trajectory/00001"]
    verts: list[np.ndarray] = []
    for j, path in enumerate(blocks):
        rows = data[path].rows
        for row in rows:  # at step k the block's strip ends at the position of step k
            (strip,) = row["LineStrips3D:strips"]
            k = int(np.searchsorted(ns, row["sim_time"]))
            assert ns[k] == row["sim_time"]
            start = j * R.TRAIL_BLOCK
            assert np.array_equal(np.array(strip, dtype=np.float32), pos32[start:k + 1])
        (last,) = rows[-1]["LineStrips3D:strips"]
        verts.extend(np.array(last, dtype=np.float32)[(1 if j else 0):])
    assert np.array_equal(np.array(verts), pos32)  # the blocks join up to the whole path


def test_from_log_tube_and_obstacles(flight, converted):
    _, data = converted
    steps = list(read_steps(flight / "log.mcap"))
    r = read_summary(flight / "log.mcap")["tube_radius_m"]
    ref = np.array([s["ref_pos_m"] for s in steps])
    strips = data["/world/tube"].static["LineStrips3D:strips"]
    assert len(strips) >= 8 + 2  # longitudinal lines and at least the two end rings
    verts = np.concatenate([np.array(s, dtype=float) for s in strips])
    d = distance_to_polyline(verts, ref)
    # at distance r from the reference (float32 vertices; resampling chords bend inwards by < 1 %)
    assert d.max() <= r * (1 + 1e-5) and d.min() >= 0.95 * r, (d.min(), d.max(), r)

    sc = load_scenario(builtin_scenario("helix-novice"))
    assert len(sc.world.obstacles) == 5
    for i, ob in enumerate(sc.world.obstacles):
        st = data[f"/world/obstacles/{i}"].static
        if isinstance(ob, Cylinder):
            np.testing.assert_allclose(st["Cylinders3D:centers"],
                                       [[*ob.center_xy_m, 0.5 * (ob.z_min_m + ob.z_max_m)]], rtol=F32_RTOL)
            np.testing.assert_allclose(st["Cylinders3D:radii"], [ob.radius_m], rtol=F32_RTOL)
            np.testing.assert_allclose(st["Cylinders3D:lengths"], [ob.z_max_m - ob.z_min_m], rtol=F32_RTOL)
        else:
            assert isinstance(ob, Box)
            lo, hi = np.array(ob.min_m), np.array(ob.max_m)
            np.testing.assert_allclose(st["Boxes3D:centers"], [(lo + hi) / 2], rtol=1e-6, atol=1e-7)
            np.testing.assert_allclose(st["Boxes3D:half_sizes"], [(hi - lo) / 2], rtol=1e-6)
    arena = data["/world/arena"].static
    np.testing.assert_allclose(arena["Boxes3D:half_sizes"], [(np.array(sc.world.arena.max_m)
                                                             - np.array(sc.world.arena.min_m)) / 2], rtol=1e-6)
    np.testing.assert_allclose(data["/world/vehicle/sphere"].static["Ellipsoids3D:half_sizes"],
                               [[sc.world.vehicle_radius_m] * 3], rtol=1e-6)
    goal = sc.reference.position_m(np.array([sc.duration_s])).reshape(3)
    np.testing.assert_allclose(data["/world/goal"].static["Points3D:positions"], [goal], rtol=1e-6, atol=1e-7)
    (text,) = data["/summary"].static["TextDocument:text"]
    assert "helix-novice" in text and '"tube_radius_m": 0.175' in text


def test_default_out_and_mcap_path(flight, tmp_path):
    # a .mcap file is accepted as well; the default output is DIR/rerun/run.rrd next to it
    assert R.default_out(flight) == flight / "rerun" / "run.rrd"
    assert R.default_out(flight / "log.mcap") == flight / "rerun" / "run.rrd"
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(flight, copy)
    path = R.convert_log(copy / "log.mcap")
    assert path == copy / "rerun" / "run.rrd" and path.is_file()
    data = read_rrd(path)
    assert len(data["/world/vehicle"].rows) == STEPS


# ----------------------------------------------------------------------------- geometry units


def test_quaternion_is_the_models_zyx_rotation():
    rng = np.random.default_rng(1)
    eulers = np.column_stack([rng.uniform(-1.2, 1.2, 20), rng.uniform(-1.2, 1.2, 20), rng.uniform(-3.1, 3.1, 20)])
    q = R.quaternion_xyzw(eulers)
    assert q.shape == (20, 4)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, rtol=1e-12)
    for e, qi in zip(eulers, q):
        np.testing.assert_allclose(rotation_from_quaternion(qi), model_rotation(e), atol=1e-12)
    assert R.quaternion_xyzw([0.0, 0.0, 0.0]).tolist() == [0.0, 0.0, 0.0, 1.0]
    with pytest.raises(ValueError, match="shape"):
        R.quaternion_xyzw([0.0, 0.0])


def test_tube_wireframe_geometry():
    r = 0.2
    # a straight path: every vertex at r from the axis, rings perpendicular to it
    path = np.column_stack([np.linspace(0, 3, 40), np.zeros(40), np.ones(40)])
    strips = R.tube_wireframe(path, r, longitudinal=6)
    assert len(strips) >= 6 + 2
    v = np.concatenate(strips)
    np.testing.assert_allclose(np.hypot(v[:, 1], v[:, 2] - 1.0), r, rtol=1e-12)
    assert v[:, 0].min() == pytest.approx(0.0, abs=1e-12) and v[:, 0].max() == pytest.approx(3.0, abs=1e-12)
    # a hover (all points equal, or nearly): the ball as three great circles
    ball = R.tube_wireframe(np.tile([1.0, 2.0, 3.0], (10, 1)), r)
    assert len(ball) == 3
    np.testing.assert_allclose(np.linalg.norm(np.concatenate(ball) - [1.0, 2.0, 3.0], axis=1), r, rtol=1e-12)
    for bad in (np.zeros((0, 3)), np.zeros((4, 2)), np.array([[0, 0, np.nan]])):
        with pytest.raises(ValueError, match="path_m"):
            R.tube_wireframe(bad, r)
    with pytest.raises(ValueError, match="radius_m"):
        R.tube_wireframe(path, 0.0)


# ----------------------------------------------------------------------------- missing SDK, bad input


def test_missing_rerun_gives_a_clear_error(monkeypatch, flight, tmp_path, capsys):
    monkeypatch.setitem(sys.modules, "rerun", None)  # "import rerun" now raises ModuleNotFoundError
    assert issubclass(R.RerunUnavailable, ImportError)
    with pytest.raises(R.RerunUnavailable, match="pip install"):
        R.import_rerun()
    with pytest.raises(R.RerunUnavailable, match=r'pip install "minmpc\[rerun\]"'):
        R.convert_log(flight, tmp_path / "x.rrd")
    with pytest.raises(R.RerunUnavailable, match="pip install"):
        R.LiveRecorder(tmp_path / "y.rrd", ["tcp/127.0.0.1:9"], VEHICLE)
    capsys.readouterr()
    assert R.main(["--from-log", str(flight), "--out", str(tmp_path / "z.rrd")]) == 2
    err = capsys.readouterr().err
    assert "pip install" in err and "rerun" in err
    assert not any(tmp_path.iterdir())  # nothing written


def test_bad_input_exit_code_2(tmp_path, capsys, flight):
    missing = tmp_path / "nope"
    assert R.main(["--from-log", str(missing), "--out", str(tmp_path / "a.rrd")]) == 2
    assert "no such run directory" in capsys.readouterr().err
    empty = tmp_path / "empty"
    empty.mkdir()
    assert R.main(["--from-log", str(empty)]) == 2
    assert "no log.mcap" in capsys.readouterr().err
    with pytest.raises(R.RerunInputError, match="no such run directory"):
        R.convert_log(missing)
    # a cut run (log without summary record) is refused with the reader's message
    cut = tmp_path / "cut"
    cut.mkdir()
    (cut / "log.mcap").write_bytes((flight / "log.mcap").read_bytes()[:4000])
    assert R.main(["--from-log", str(cut), "--out", str(tmp_path / "cut.rrd")]) == 2
    assert "log.mcap" in capsys.readouterr().err
    # --out naming a directory
    assert R.main(["--from-log", str(flight), "--out", str(tmp_path)]) == 2
    assert "is a directory" in capsys.readouterr().err
    # option misuse
    assert R.main(["--live"]) == 2
    assert "--out" in capsys.readouterr().err
    assert R.main(["--live", "--out", str(tmp_path / "l.rrd"), "--connect", "tcp/192.0.2.1:7447"]) == 2
    assert "loopback" in capsys.readouterr().err
    assert R.main(["--live", "--out", str(tmp_path / "l.rrd"), "--duration-s", "0"]) == 2
    assert R.main(["--live", "--out", str(tmp_path / "l.rrd"), "--vehicle", "a/b"]) == 2
    assert R.main(["--from-log", str(flight), "--duration-s", "3"]) == 2
    capsys.readouterr()
    with pytest.raises(SystemExit) as ei:
        R.main([])
    assert ei.value.code == 2
    assert not (tmp_path / "l.rrd").exists()


def test_help_explains_units_and_defaults(capsys):
    with pytest.raises(SystemExit) as ei:
        R.main(["--help"])
    assert ei.value.code == 0
    out = capsys.readouterr().out
    for text in ("--from-log", "--live", "--duration-s", "sim_time", "z up", "kHz", "DIR/rerun/run.rrd",
                 "tcp/127.0.0.1:7447", "pip install"):
        assert text in out, text


# ----------------------------------------------------------------------------- live (loopback Zenoh)


def fields(topic: str, k: int) -> dict:
    """Distinct, schema-valid fields for step k."""
    if topic == "state":
        return {"pos_m": [1.0 + 0.1 * k, 2.0 - 0.05 * k, 3.0 + 0.01 * k], "euler_rad": [0.01 * k, -0.02 * k, 0.1 * k],
                "vel_body_mps": [0.0, 0.0, 0.0], "rate_body_radps": [0.0, 0.0, 0.0],
                "omega_khz": [0.05 + 0.001 * k, 0.051, 0.052, 0.053]}
    if topic == "prediction":
        return {"pos_m": [[1.0 + 0.1 * k + 0.01 * j, 2.0, 3.0 - 0.02 * j] for j in range(4)]}
    if topic == "reference":
        return {"pos_m": [[1.0 + 0.1 * k, 2.0 - 0.05 * k, 2.5 + 0.01 * k + 0.001 * j] for j in range(4)]}
    if topic == "blend":
        return {"lambda": 0.8 - 0.01 * k, "d_res_m": 0.1, "d_max_m": 0.5, "d_sat_m": 0.3}
    raise AssertionError(topic)


def payload(topic: str, k: int) -> dict:
    return T.message(topic, round(k * 0.015, 6), k, **fields(topic, k))


def _publisher() -> tuple[TelemetryPublisher, str]:
    port = free_port(socket.SOCK_STREAM)
    pub = TelemetryPublisher(load_zenoh_config(None, f"tcp/127.0.0.1:{port}", []), VEHICLE, validate=True)
    return pub, f"tcp/127.0.0.1:{port}"


class _StepCountingRecorder(R.LiveRecorder):
    """A LiveRecorder that also counts, per topic, the samples it logged with a step >= 1: what the test
    published after its warm-up (step 0), however late a warm-up sample arrives."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.logged_after_warm_up = dict.fromkeys(R.LIVE_TOPICS, 0)

    def _log(self, topic: str, msg) -> None:
        super()._log(topic, msg)
        if int(msg["step"]) >= 1:
            self.logged_after_warm_up[topic] += 1


def _warm_up(pub: TelemetryPublisher, rec: R.LiveRecorder) -> None:
    """Publish step 0 until every topic got through (matching can precede the route's last hop)."""
    assert wait_for_subscribers(pub, R.LIVE_TOPICS, timeout_s=10.0), "the recorder's subscribers never matched"
    deadline = time.monotonic() + 10.0
    while min(rec.recorded.values()) == 0 and time.monotonic() < deadline:
        for t in R.LIVE_TOPICS:
            pub.publish(t, payload(t, 0))
        time.sleep(0.05)
        rec.drain()
    assert min(rec.recorded.values()) > 0, f"warm-up: nothing on some topic: {rec.recorded}"


def test_live_recording_holds_the_published_samples(tmp_path):
    out = tmp_path / "live.rrd"
    n = 6
    pub, endpoint = _publisher()
    try:
        with _StepCountingRecorder(out, [endpoint], VEHICLE) as rec:
            _warm_up(pub, rec)
            for k in range(1, n + 1):
                for t in R.LIVE_TOPICS:
                    assert pub.publish(t, payload(t, k))
                time.sleep(0.01)
            after = rec.logged_after_warm_up
            rec.run(duration_s=30.0, until=lambda: all(after[t] >= n for t in R.LIVE_TOPICS))
            assert after == dict.fromkeys(R.LIVE_TOPICS, n)  # every published sample, once
            # and everything else it recorded was warm-up: step-0 samples, however many arrived late
            assert all(rec.recorded[t] - n >= 1 for t in R.LIVE_TOPICS), rec.recorded
            assert rec.received == rec.recorded
            assert rec.errors == dict.fromkeys(R.LIVE_TOPICS, 0) and rec.overflows == 0
        assert rec.closed
    finally:
        pub.close()

    data = read_rrd(out)
    ks = list(range(1, n + 1))
    ns = [round(round(k * 0.015, 6) * 1e9) for k in ks]

    def rows(path: str) -> list[dict]:
        got = [r for r in data[path].rows if r["step"] >= 1]
        assert [r["step"] for r in got] == ks, path
        assert [r["sim_time"] for r in got] == ns, path
        assert all(r.get("log_time") for r in got), path  # live: wall clock at logging as well
        return got

    veh = rows("/world/vehicle")
    pos = np.array([b[0] for b in (r["Transform3D:translation"] for r in veh)], dtype=np.float32)
    assert np.array_equal(pos, np.array([fields("state", k)["pos_m"] for k in ks]).astype(np.float32))
    for r, k in zip(veh, ks):
        np.testing.assert_allclose(rotation_from_quaternion(r["Transform3D:quaternion"][0]),
                                   model_rotation(fields("state", k)["euler_rad"]), atol=1e-6)
    for name, topic in (("/world/prediction", "prediction"), ("/world/reference", "reference")):
        strips = [r["LineStrips3D:strips"][0] for r in rows(name)]
        want = [np.array(fields(topic, k)["pos_m"], dtype=np.float32) for k in ks]
        assert all(np.array_equal(np.array(s, dtype=np.float32), w) for s, w in zip(strips, want)), name
    lam = [r["Scalars:scalars"][0] for r in rows("/plots/lambda")]
    assert lam == [fields("blend", k)["lambda"] for k in ks]  # float64 through JSON and Rerun: exact
    w1 = [r["Scalars:scalars"][0] for r in rows("/plots/omega_khz/1")]
    assert w1 == [fields("state", k)["omega_khz"][0] for k in ks]
    dev = [r["Scalars:scalars"][0] for r in rows("/plots/deviation_m")]
    want_dev = [float(np.linalg.norm(np.subtract(fields("state", k)["pos_m"], fields("reference", k)["pos_m"][0])))
                for k in ks]
    np.testing.assert_allclose(dev, want_dev, rtol=1e-12)
    # the trail's newest vertex is the newest state
    trail = [p for p in data if p.startswith("/world/trajectory/")]
    assert trail
    last = data[max(trail)].rows[-1]["LineStrips3D:strips"][0][-1]
    assert np.array_equal(np.array(last, dtype=np.float32), pos[-1])




def test_record_live_stops_after_its_duration(tmp_path):
    out = tmp_path / "d.rrd"
    pub, endpoint = _publisher()
    try:
        with Publishing(pub, payload, R.LIVE_TOPICS):
            t0 = time.monotonic()
            counts = R.record_live(out, connect=[endpoint], vehicle=VEHICLE, duration_s=1.5)
            elapsed = time.monotonic() - t0
    finally:
        pub.close()
    assert 1.5 <= elapsed < 8.0
    assert set(counts) == set(R.LIVE_TOPICS) and counts["state"] > 0, counts
    data = read_rrd(out)
    assert len(data["/world/vehicle"].rows) == counts["state"]
    assert len(data["/plots/lambda"].rows) == counts["blend"]
    with pytest.raises(R.RerunInputError, match="positive"):
        R.record_live(tmp_path / "e.rrd", connect=[endpoint], vehicle=VEHICLE, duration_s=-1.0)


def test_main_live_until_sigint(tmp_path, capsys):
    out = tmp_path / "sig.rrd"
    pub, endpoint = _publisher()

    def interrupt() -> None:
        deadline = time.monotonic() + 15.0
        while not out.exists() and time.monotonic() < deadline:  # the recording (and the handler) are set up
            time.sleep(0.05)
        time.sleep(1.0)
        os.kill(os.getpid(), signal.SIGINT)

    killer = threading.Thread(target=interrupt, daemon=True)
    before = signal.getsignal(signal.SIGINT)
    try:
        with Publishing(pub, payload, R.LIVE_TOPICS):
            killer.start()
            t0 = time.monotonic()
            # --duration-s only as a backstop: SIGINT must end it long before
            rc = R.main(["--live", "--connect", endpoint, "--vehicle", VEHICLE, "--out", str(out),
                         "--duration-s", "30"])
            elapsed = time.monotonic() - t0
            killer.join(5.0)
    finally:
        pub.close()
    outp = capsys.readouterr()
    assert rc == 0, outp.err
    assert elapsed < 20.0
    assert f"wrote {out}" in outp.out
    assert signal.getsignal(signal.SIGINT) is before  # the previous handler is back
    data = read_rrd(out)
    assert len(data["/world/vehicle"].rows) > 0 and len(data["/world/prediction"].rows) > 0


def test_main_live_nothing_received_exit_1(tmp_path, capsys):
    silent = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"  # nobody listens there
    out = tmp_path / "none.rrd"
    assert R.main(["--live", "--connect", silent, "--vehicle", VEHICLE, "--out", str(out),
                   "--duration-s", "0.5"]) == 1
    assert "no telemetry" in capsys.readouterr().err
    assert out.is_file()  # an empty, valid recording all the same
    assert "/world/vehicle" not in {p for p, e in read_rrd(out).items() if e.rows}
