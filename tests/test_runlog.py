"""MCAP run log: round trip, schema validation, CSV export, cut files."""

from __future__ import annotations

import copy
import csv
import json
import logging
import re

import pytest
from mcap.reader import make_reader

from minmpc.proto.logschema import (
    NO_OBSTACLES_CLEARANCE_M,
    LogSchemaError,
    load_schema,
    validate_step,
    validate_summary,
)
from minmpc.service.runlog import (
    STEP_TOPIC,
    SUMMARY_TOPIC,
    RunLogWriter,
    example_step,
    example_summary,
    export_csv,
    flatten,
    read_metadata,
    read_steps,
    read_summary,
    step_columns,
)

N = 200


def write_log(path, n=N, summary=True, **kw):
    steps = [example_step(k) for k in range(n)]
    with RunLogWriter(path, metadata={"scenario": "example", "pilot": "synthetic"}, **kw) as w:
        for s in steps:
            w.write_step(s)
        if summary:
            w.write_summary(example_summary(n))
    return steps


def test_examples_are_valid():
    validate_step(example_step(0))
    validate_step(example_step(96))
    validate_summary(example_summary())
    s = example_summary()
    del s["pilot_metrics"], s["follow"]  # optional
    validate_summary(s)


def test_schema_files_are_well_formed():
    import jsonschema

    for kind, title in (("step", "minmpc.Step"), ("summary", "minmpc.Summary")):
        schema = load_schema(kind)
        jsonschema.Draft202012Validator.check_schema(schema)
        assert schema["title"] == title
        assert schema["properties"]["schema_version"]["const"] == 1
        assert schema["additionalProperties"] is False
        assert "v1" in schema["$id"]
    # every field of the example is in the schema and vice versa
    assert set(load_schema("step")["properties"]) == set(example_step(0))


def test_round_trip(tmp_path):
    path = tmp_path / "run.mcap"
    steps = write_log(path)
    assert list(read_steps(path)) == steps  # exact float round trip through JSON
    assert read_summary(path) == example_summary(N)


def test_mcap_records(tmp_path):
    path = tmp_path / "run.mcap"
    steps = write_log(path)
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        assert reader.get_header().profile == ""
        summary = reader.get_summary()
        schemas = {s.name: s for s in summary.schemas.values()}
        assert schemas["minmpc.Step"].encoding == "jsonschema"
        assert json.loads(schemas["minmpc.Step"].data) == load_schema("step")
        assert json.loads(schemas["minmpc.Summary"].data) == load_schema("summary")
        channels = {c.topic: c for c in summary.channels.values()}
        assert channels[STEP_TOPIC].message_encoding == "json"
        assert summary.statistics.channel_message_counts[channels[STEP_TOPIC].id] == N
        assert summary.statistics.channel_message_counts[channels[SUMMARY_TOPIC].id] == 1
        msgs = [m for _, c, m in reader.iter_messages(topics=[STEP_TOPIC])]
    assert [m.log_time for m in msgs] == [round(s["t_s"] * 1e9) for s in steps]
    assert all(m.publish_time == m.log_time for m in msgs)
    assert [m.sequence for m in msgs] == list(range(N))


def test_metadata(tmp_path):
    path = tmp_path / "run.mcap"
    write_log(path)
    meta = read_metadata(path)
    assert meta["scenario"] == "example"
    assert meta["pilot"] == "synthetic"
    assert meta["schema_version"] == "1"
    assert "minmpc_version" in meta and "created_utc" in meta
    with pytest.raises(TypeError):
        RunLogWriter(tmp_path / "bad.mcap", metadata={"steps": 3})


def test_close_idempotent_and_write_after_close(tmp_path):
    path = tmp_path / "run.mcap"
    w = RunLogWriter(path)
    w.write_step(example_step(0))
    w.close()
    size = path.stat().st_size
    w.close()
    with w:
        pass
    assert w.closed and path.stat().st_size == size
    with pytest.raises(RuntimeError):
        w.write_step(example_step(1))
    assert list(read_steps(path)) == [example_step(0)]
    assert read_summary(path) is None


def test_summary_only_once(tmp_path):
    with RunLogWriter(tmp_path / "run.mcap") as w:
        w.write_summary(example_summary())
        with pytest.raises(RuntimeError):
            w.write_summary(example_summary())


def test_exception_inside_with_still_finishes_file(tmp_path):
    path = tmp_path / "run.mcap"
    with pytest.raises(KeyError):
        with RunLogWriter(path) as w:
            for k in range(10):
                w.write_step(example_step(k))
            raise KeyError("boom")
    assert len(list(read_steps(path))) == 10


def test_numpy_and_tuples_accepted(tmp_path):
    np = pytest.importorskip("numpy")
    msg = example_step(3)
    msg["pos_m"] = np.array(msg["pos_m"])
    msg["euler_rad"] = tuple(msg["euler_rad"])
    msg["solver"]["qp_iter"] = np.int64(4)
    path = tmp_path / "run.mcap"
    with RunLogWriter(path) as w:
        w.write_step(msg)
    (back,) = read_steps(path)
    expect = example_step(3)
    expect["solver"]["qp_iter"] = 4
    assert back == expect


# -- validation ------------------------------------------------------------------------------------
def _mutated(fn):
    msg = example_step(5)
    fn(msg)
    return msg


BAD_STEPS = [
    ("missing top field", lambda m: m.pop("deviation_m"), "deviation_m"),
    ("missing nested field", lambda m: m["solver"].pop("qp_iter"), "solver.qp_iter"),
    ("wrong type", lambda m: m.__setitem__("t_s", "0.1"), "t_s"),
    ("int must be int", lambda m: m.__setitem__("step", 1.5), "step"),
    ("bool is not a number", lambda m: m["blend"].__setitem__("lambda", True), "blend.lambda"),
    ("wrong element type", lambda m: m["pos_m"].__setitem__(1, None), "pos_m[1]"),
    ("array too short", lambda m: m["pilot"]["omega_khz"].pop(), "pilot.omega_khz"),
    ("array too long", lambda m: m["tau_nm"].append(0.0), "tau_nm"),
    ("bad enum", lambda m: m["solver"].__setitem__("qp_status", "fine"), "solver.qp_status"),
    ("bad const", lambda m: m.__setitem__("schema_version", 2), "schema_version"),
    ("extra field", lambda m: m["mi"].__setitem__("yaw_rad", 0.0), "mi.yaw_rad"),
    ("lambda out of range", lambda m: m["blend"].__setitem__("lambda", 1.5), "blend.lambda"),
    ("nan", lambda m: m["vel_body_mps"].__setitem__(2, float("nan")), "vel_body_mps[2]"),
    ("collided not bool", lambda m: m.__setitem__("collided", 0), "collided"),
    ("missing hold flag", lambda m: m["blend"].pop("lambda_held"), "blend.lambda_held"),
    ("hold flag not bool", lambda m: m["blend"].__setitem__("lambda_held", 1), "blend.lambda_held"),
]


@pytest.mark.parametrize("name,mutate,field", BAD_STEPS, ids=[b[0] for b in BAD_STEPS])
def test_validate_step_rejects(name, mutate, field):
    msg = _mutated(mutate)
    with pytest.raises(LogSchemaError, match=re.escape(field)) as e:
        validate_step(msg)
    assert e.value.path == field


@pytest.mark.parametrize("name,mutate,field", BAD_STEPS, ids=[b[0] for b in BAD_STEPS])
def test_writer_rejects(tmp_path, name, mutate, field):
    path = tmp_path / "run.mcap"
    with RunLogWriter(path) as w:
        w.write_step(example_step(0))
        with pytest.raises(LogSchemaError, match=re.escape(field)):
            w.write_step(_mutated(mutate))
        w.write_step(example_step(1))  # a rejected message leaves the log usable
    assert [s["step"] for s in read_steps(path)] == [0, 1]


def test_several_errors_reported():
    msg = example_step(0)
    del msg["t_s"], msg["step"]
    msg["solver"]["qp_status"] = "x"
    with pytest.raises(LogSchemaError) as e:
        validate_step(msg)
    paths = [p for p, _ in e.value.errors]
    assert set(paths) == {"t_s", "step", "solver.qp_status"} and len(paths) == 3


def test_validate_false_skips_schema_but_not_json(tmp_path):
    path = tmp_path / "run.mcap"
    with RunLogWriter(path, validate=False) as w:
        w.write_step(_mutated(lambda m: m["solver"].__setitem__("qp_status", "fine")))
        with pytest.raises(LogSchemaError, match=re.escape("pos_m[0]")):
            w.write_step(_mutated(lambda m: m["pos_m"].__setitem__(0, float("inf"))))
        with pytest.raises(LogSchemaError, match="pos_m"):
            w.write_step(_mutated(lambda m: m["pos_m"].pop()), validate=True)
    assert len(list(read_steps(path))) == 1


def test_validate_summary_rejects():
    for mutate, field in [
        (lambda d: d.pop("rti_ms"), "rti_ms"),
        (lambda d: d["rti_ms"].pop("p99"), "rti_ms.p99"),
        (lambda d: d.__setitem__("mode", "hitl"), "mode"),
        (lambda d: d.__setitem__("extra", 1.0), "extra"),
        (lambda d: d["pilot_metrics"].__setitem__("name", "x"), "pilot_metrics.name"),
        (lambda d: d["qp_iter"].__setitem__("max", 7.5), "qp_iter.max"),
        (lambda d: d.__setitem__("blend", "yes"), "blend"),
        (lambda d: d["bounds"].pop("tau_max_nm"), "bounds.tau_max_nm"),
        (lambda d: d["bounds"].__setitem__("rotor_at_bound_fraction", 1.5), "bounds.rotor_at_bound_fraction"),
        (lambda d: d["lambda_initial_hold"].__setitem__("steps", 4.5), "lambda_initial_hold.steps"),
        (lambda d: d.__setitem__("lambda_min", "none"), "lambda_min"),
        (lambda d: d["follow"]["by_boundary_distance"][0].__setitem__("correlation", 1.5),
         "follow.by_boundary_distance[0].correlation"),
        (lambda d: d["follow"]["by_boundary_distance"][1].pop("steps"), "follow.by_boundary_distance[1].steps"),
        (lambda d: d["follow"]["by_boundary_distance"][0].__setitem__("magnitude_ratio", float("nan")),
         "follow.by_boundary_distance[0].magnitude_ratio"),
    ]:
        d = example_summary()
        mutate(d)
        with pytest.raises(LogSchemaError, match=re.escape(field)) as e:
            validate_summary(d)
        assert e.value.path == field


# -- CSV -------------------------------------------------------------------------------------------
def test_flatten():
    flat = flatten(example_step(7))
    assert flat["pos_m_0"] == example_step(7)["pos_m"][0]
    assert flat["pilot_roll_rad"] == example_step(7)["pilot"]["roll_rad"]
    assert flat["mi_omega_khz_3"] == example_step(7)["mi"]["omega_khz"][3]
    assert flat["solver_qp_status"] == "ok"
    assert "pos_m" not in flat and "pilot" not in flat
    assert len(flat) == 2 + 1 + 3 * 5 + 4 * 2 + 1 + 6 * 2 + 5 + 7 + 2 + 4  # schema_version..collided, safety
    assert flat["blend_lambda_held"] is False  # (step 7: only the example's step 0 is held)
    with pytest.raises(ValueError, match="twice"):
        flatten({"a_b": 1, "a": {"b": 2}})


def test_export_csv(tmp_path):
    path = tmp_path / "run.mcap"
    steps = write_log(path)
    out = export_csv(path, tmp_path / "csv")
    assert out == [tmp_path / "csv" / "steps.csv", tmp_path / "csv" / "summary.csv"]
    with open(out[0], newline="") as f:
        rows = list(csv.DictReader(f))
        f.seek(0)
        header = f.readline().strip().split(",")
    assert header == step_columns()
    assert header[:5] == ["schema_version", "t_s", "step", "pos_m_0", "pos_m_1"]
    assert {"pilot_roll_rad", "pilot_omega_khz_3", "blend_lambda", "solver_qp_status", "collided"} <= set(header)
    assert len(rows) == N
    for row, s in zip(rows, steps):
        flat = flatten(s)
        for k, v in flat.items():
            if isinstance(v, bool):
                assert row[k] == str(int(v))
            elif isinstance(v, float):
                assert float(row[k]) == v  # exact
            else:
                assert row[k] == str(v)
    assert float(rows[0]["clearance_m"]) == NO_OBSTACLES_CLEARANCE_M

    with open(out[1], newline="") as f:
        (srow,) = list(csv.DictReader(f))
    flat = flatten(example_summary(N))
    assert list(srow) == list(flat)
    assert srow["rti_ms_p99"] == str(flat["rti_ms_p99"])
    assert srow["pilot_metrics_max_deviation_m"] == "0.3"
    assert srow["blend"] == "1" and srow["mode"] == "inproc"


def test_export_csv_without_summary(tmp_path):
    path = tmp_path / "run.mcap"
    write_log(path, n=3, summary=False)
    out = export_csv(path, tmp_path / "csv")
    assert out == [tmp_path / "csv" / "steps.csv"]
    assert not (tmp_path / "csv" / "summary.csv").exists()
    assert len(out[0].read_text().splitlines()) == 4


# -- cut files -------------------------------------------------------------------------------------
@pytest.mark.parametrize("fraction", [0.6, 0.3])
def test_truncated_file(tmp_path, caplog, fraction):
    path = tmp_path / "run.mcap"
    steps = write_log(path, chunk_size=16 * 1024)
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * fraction)])
    with caplog.at_level(logging.WARNING, logger="minmpc.service.runlog"):
        got = list(read_steps(cut))
    assert 0 < len(got) < len(steps)
    assert got == steps[: len(got)]
    assert any("cut" in r.message or "incomplete" in r.message for r in caplog.records)
    assert read_summary(cut) is None
    assert read_metadata(cut)["scenario"] == "example"
    csvs = export_csv(cut, tmp_path / "csv")
    assert len(csvs[0].read_text().splitlines()) == len(got) + 1


def test_file_cut_in_its_summary_section(tmp_path):
    path = tmp_path / "run.mcap"
    steps = write_log(path, chunk_size=16 * 1024)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[:-10])  # footer gone, every chunk intact
    assert list(read_steps(cut)) == steps
    assert read_summary(cut) == example_summary(N)


def test_cut_file_while_writing_is_readable(tmp_path):
    """What a SIGKILL leaves: the file as it is on disk while the writer is still open."""
    path = tmp_path / "run.mcap"
    steps = [example_step(k) for k in range(N)]
    w = RunLogWriter(path, chunk_size=16 * 1024, metadata={"scenario": "live"})
    try:
        for s in steps:
            w.write_step(s)
        snapshot = tmp_path / "snap.mcap"
        snapshot.write_bytes(path.read_bytes())  # another process's view
    finally:
        w.close()
    got = list(read_steps(snapshot))
    assert 0 < len(got) < N
    assert got == steps[: len(got)]
    assert read_metadata(snapshot)["scenario"] == "live"
    # a file cut right after opening still has its metadata and no steps
    w2 = RunLogWriter(tmp_path / "empty.mcap", metadata={"scenario": "none"})
    try:
        snap2 = tmp_path / "snap2.mcap"
        snap2.write_bytes((tmp_path / "empty.mcap").read_bytes())
    finally:
        w2.close()
    assert list(read_steps(snap2)) == []
    assert read_metadata(snap2)["scenario"] == "none"


def test_flush_every_steps(tmp_path):
    path = tmp_path / "run.mcap"
    steps = [example_step(k) for k in range(50)]
    with RunLogWriter(path, flush_every_steps=10) as w:
        for s in steps[:25]:
            w.write_step(s)
        snapshot = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(snapshot)
    assert list(read_steps(cut)) == steps[:20]


def test_writer_args(tmp_path):
    with pytest.raises(ValueError):
        RunLogWriter(tmp_path / "a.mcap", compression="bz2")
    with pytest.raises(ValueError):
        RunLogWriter(tmp_path / "b.mcap", chunk_size=0)
    for comp in ("lz4", "none"):
        p = tmp_path / f"{comp}.mcap"
        steps = write_log(p, n=20, compression=comp)
        assert list(read_steps(p)) == steps


def test_example_step_is_independent():
    a = example_step(4)
    b = copy.deepcopy(a)
    a["pos_m"][0] = 99.0
    assert example_step(4) == b
