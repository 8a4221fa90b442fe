"""The one JSON encoder of telemetry and step log (minmpc.proto.jsonwire) against the standard library."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from minmpc.proto.jsonwire import NonFiniteError, dumps


def test_same_document_as_the_standard_library():
    rng = np.random.default_rng(7)
    msg = {"t_s": 0.015, "step": 3, "pos_m": rng.normal(size=(51, 3)), "tau_nm": rng.normal(size=4)[::2],
           "lambda": np.float64(0.25), "n": np.int64(5), "flag": np.bool_(True), "name": "Ω·τ",
           "none": None, "nested": {"a": [1, 2.5, (3, 4)]}, 7: "int key"}
    want = json.loads(json.dumps(msg, default=lambda o: o.tolist()))
    got = json.loads(dumps(msg))
    assert got == want  # floats compared exactly: both print the shortest repr that round-trips
    assert b" " not in dumps({"a": [1, 2], "b": {"c": 3}})  # compact


@pytest.mark.parametrize("bad, path", [
    ({"x": math.nan}, "x"),
    ({"v": [0.0, math.inf]}, "v[1]"),
    ({"arr": np.array([[0.0, 1.0], [-np.inf, 2.0]])}, "arr[1][0]"),
    ({"deep": {"f": np.float64("nan")}}, "deep.f"),
])
def test_non_finite_values_are_refused_with_their_path(bad, path):
    with pytest.raises(NonFiniteError, match=r"is not a finite number") as info:
        dumps(bad)
    assert [p for p, _ in info.value.paths] == [path]
    assert isinstance(info.value, ValueError)


def test_a_real_none_passes():
    assert json.loads(dumps({"input_age_s": None, "s": "null"})) == {"input_age_s": None, "s": "null"}


def test_what_json_cannot_hold_is_a_type_error():
    with pytest.raises(TypeError, match="not JSON serializable"):
        dumps({"x": object()})
