"""The MAVLink-tunable parameter table (service/params.py)."""

from __future__ import annotations

import math

import pytest

from minmpc.service import params as params_mod
from minmpc.service.blender import BlenderSettings
from minmpc.service.params import PARAMS, ParamSpec, ParamStatus, ParamTable

REQUIRED = {
    # name: (kind, default)
    "MI_NB": ("int", 10),
    "MI_R": ("real", 0.175),
    "MI_MU1": ("real", 0.99),
    "MI_MU2": ("real", 0.3),
    "MI_THETA2": ("real", 55.0),
    "MI_ZETA": ("real", 1e-13),
    "MI_LAMBDA0": ("real", 0.5),
    "MI_LAMBDA0_STEPS": ("int", 3),
    "MI_MAX_TILT": ("real", 25.0),
    "COM_RC_LOSS_T": ("real", 0.5),
    "MI_NO_BLEND": ("int", 0),
    "MI_NOBLEND_LAM": ("real", 0.9999),
    "MI_DEADLINE_MS": ("real", 15.0),
}


def test_specs_names_kinds_defaults():
    by_name = {s.name: s for s in PARAMS}
    assert len(by_name) == len(PARAMS)
    for name, (kind, default) in REQUIRED.items():
        s = by_name[name]
        assert s.kind == kind
        assert s.default == default
        assert s.doc
    for s in PARAMS:
        assert 1 <= len(s.name) <= 16 and s.name.isascii()
        assert s.range_error(s.default) is None


def test_module_docstring_documents_every_parameter():
    for s in PARAMS:
        assert s.name in params_mod.__doc__


def test_defaults_match_blender_settings():
    t = ParamTable()
    assert t.blender_settings() == BlenderSettings()
    assert t.version == 0
    assert t.count == len(PARAMS) == len(t)
    assert list(t) == [s.name for s in PARAMS]
    assert [t.index(n) for n in t] == list(range(t.count))
    assert all(t.name_at(i) == n for i, n in enumerate(t))
    d = t.as_dict()
    assert list(d) == list(t)
    assert isinstance(d["MI_NB"], int) and isinstance(d["MI_R"], float)
    assert t.max_tilt_rad == pytest.approx(math.radians(25.0))
    assert t.input_timeout_s == 0.5 and t.deadline_s == pytest.approx(0.015)
    assert t.no_blend is False and t.no_blend_lambda == 0.9999


def test_unknown_name_and_index():
    t = ParamTable()
    r = t.set("NOPE", 1.0)
    assert r.status is ParamStatus.UNKNOWN and not r.accepted and r.value is None
    with pytest.raises(KeyError):
        t.get("NOPE")
    with pytest.raises(KeyError):
        t.index("NOPE")
    with pytest.raises(IndexError):
        t.name_at(t.count)
    with pytest.raises(IndexError):
        t.name_at(-1)
    assert "mi_r" not in t and "MI_R" in t  # case-sensitive, as MAVLink


def test_accepted_change_bumps_version():
    t = ParamTable()
    r = t.set("MI_R", 0.2)
    assert r.accepted and r.changed and r.value == 0.2 and r.message == ""
    assert t.get("MI_R") == 0.2 and t.version == 1
    assert t.blender_settings().radius_m == 0.2
    r = t.set("MI_R", 0.2)  # same value: accepted, not a change
    assert r.accepted and not r.changed and t.version == 1
    assert t.set("MI_NB", 20.0).value == 20 and isinstance(t.get("MI_NB"), int)
    assert t.version == 2
    assert t.blender_settings().virtual_horizon == 20
    assert t.set("MI_LAMBDA0_STEPS", 10).accepted and t.version == 3
    assert t.blender_settings().lambda_initial_hold_steps == 10


@pytest.mark.parametrize("name, value, fragment", [
    ("MI_MU1", 1.5, "< 1"),
    ("MI_MU1", 1.0, "< 1"),
    ("MI_MU1", 0.0, ">= 0.866"),
    ("MI_MU1", 0.8, ">= 0.866"),  # the least lambda sqrt(1 - mu1^2) would stay above 0.5
    ("MI_MU2", 1e38, "< 1"),  # legal before: the blender never acted (lambda mean 0.9996)
    ("MI_MU2", 1.0, "< 1"),
    ("MI_THETA2", 2e4, "<= 10000"),
    ("MI_R", -1.0, "> 0"),
    ("MI_R", 2.5, "<= 2"),
    ("MI_NB", 60, "<= 50"),
    ("MI_NB", -1, ">= 0"),
    ("MI_NB", 10.5, "integer"),
    ("MI_LAMBDA0_STEPS", 0, ">= 1"),
    ("MI_LAMBDA0_STEPS", 201, "<= 200"),
    ("MI_LAMBDA0_STEPS", 2.5, "integer"),
    ("MI_NO_BLEND", 2, "<= 1"),
    ("MI_ZETA", 1.5, "<= 1"),
    ("MI_MAX_TILT", 60.0, "< 60"),
    ("COM_RC_LOSS_T", 0.01, ">= 0.05"),
    ("MI_DEADLINE_MS", 0.0, "> 0"),
    ("MI_MU2", math.nan, "finite"),
    ("MI_THETA2", math.inf, "finite"),
    ("MI_THETA2", 1e300, "float32"),
    ("MI_R", True, "number"),
    ("MI_R", "0.2", "number"),
])
def test_out_of_range_keeps_old_value(name, value, fragment):
    t = ParamTable()
    old = t.get(name)
    r = t.set(name, value)
    assert r.status is ParamStatus.OUT_OF_RANGE
    assert fragment in r.message and name in r.message
    assert r.value == old and t.get(name) == old and t.version == 0


def test_inconsistent_with_horizon_and_blender():
    t = ParamTable(horizon_steps=20)
    r = t.set("MI_NB", 30)
    assert r.status is ParamStatus.INCONSISTENT and "N=20" in r.message
    assert t.get("MI_NB") == 10 and t.version == 0
    assert t.set("MI_NB", 20).accepted
    # in (0, 1) but below the blender's lambda clamp
    r = t.set("MI_LAMBDA0", 1e-20)
    assert r.status is ParamStatus.INCONSISTENT and t.get("MI_LAMBDA0") == 0.5


@pytest.mark.parametrize("name, value, edge, steeper", [
    ("MI_R", 0.05, "0.518", True),       # a small tube with Table II's slow curve: lambda 0.52 at its edge
    ("MI_THETA2", 1.0, "0.913", False),  # a curve too flat to drop near the edge
    ("MI_MU2", 0.9, "0.737", True),      # the blender would start acting too late
])
def test_blending_that_no_longer_protects_the_tube_is_inconsistent(name, value, edge, steeper):
    """Each value is in its own range, but together with the rest the PH index would leave the
    pilot more than half the weight at the tube's edge (LAMBDA_AT_EDGE_MAX = 0.5; Table II: 0.149)."""
    t = ParamTable()
    r = t.set(name, value)
    assert r.status is ParamStatus.INCONSISTENT, r
    assert f"lambda = {edge} at the tube's edge" in r.message and "<= 0.5" in r.message
    assert t.version == 0
    if steeper:  # a steeper curve makes the same value meaningful again: θ2 = 400 1/m gives λ 0.14-0.15 there
        assert t.set("MI_THETA2", 400.0).accepted and t.set(name, value).accepted


def test_construction_overrides_and_consistency():
    t = ParamTable(horizon_steps=5, values={"MI_NB": 3, "MI_R": 0.3})
    assert t.get("MI_NB") == 3 and t.get("MI_R") == 0.3 and t.version == 0
    with pytest.raises(ValueError, match="horizon N=5"):
        ParamTable(horizon_steps=5)
    with pytest.raises(ValueError, match="MI_MU1"):
        ParamTable(values={"MI_MU1": 2.0})
    with pytest.raises(ValueError):
        ParamTable(values={"NOPE": 1.0})
    with pytest.raises(ValueError):
        ParamTable(horizon_steps=0)


def test_reset():
    t = ParamTable()
    t.set("MI_R", 0.3)
    t.set("MI_NB", 5)
    t.reset("MI_R")
    assert t.get("MI_R") == 0.175 and t.get("MI_NB") == 5
    v = t.version
    t.reset()
    assert t.as_dict() == ParamTable().as_dict() and t.version == v + 1


def test_spec_validation():
    with pytest.raises(ValueError):
        ParamSpec("X" * 17, 0, 0, 1, "int", "", "too long")
    with pytest.raises(ValueError):
        ParamSpec("X", 0, 0, 1, "bool", "", "bad kind")
    with pytest.raises(ValueError):
        ParamSpec("X", 2, 0, 1, "int", "", "default out of range")
    assert ParamSpec("X", 0.5, 0, 1, "real", "", "", min_exclusive=True).range_text() == "(0, 1]"


def test_one_field_parameter_table_both_ways():
    """BLENDER_PARAMS is the one field <-> MI_* table: it covers every key a scenario's [blender] may set, each
    name is a parameter, and a table's values come back as the same BlenderSettings fields."""
    from minmpc.service.params import BLENDER_PARAMS
    from minmpc.sim.scenario import BLENDER_KEYS

    assert tuple(BLENDER_PARAMS) == BLENDER_KEYS
    assert set(BLENDER_PARAMS.values()) <= {p.name for p in PARAMS}
    t = ParamTable(horizon_steps=50)
    wanted = {"radius_m": 0.3, "virtual_horizon": 7, "mu1": 0.95, "lambda_initial_hold_steps": 4}
    for field, value in wanted.items():
        assert t.set(BLENDER_PARAMS[field], value).accepted
    b = t.blender_settings()
    assert {f: getattr(b, f) for f in wanted} == wanted
    assert isinstance(b.virtual_horizon, int) and isinstance(b.lambda_initial_hold_steps, int)
