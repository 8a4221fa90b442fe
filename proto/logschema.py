"""JSON schemas of the per-step run log and the run summary, and their validation.

The schemas live next to this module in ``schemas/`` (``step.schema.json``,
``summary.schema.json``, JSON Schema draft 2020-12). They are what the MCAP run
log (:mod:`minmpc.service.runlog`) registers as its schema records, so Foxglove
and other MCAP tools can decode the JSON messages.

Conventions the schemas cannot express on their own:

* every number must be finite (JSON has no NaN/inf; :func:`validate_step` and
  :func:`validate_summary` reject them);
* ``clearance_m`` (step) and ``min_obstacle_clearance_m`` (summary) are
  :data:`NO_OBSTACLES_CLEARANCE_M` (1e9) when the scenario has no obstacles, so
  that the fields are always numbers.
"""

from __future__ import annotations

import json
import math
from functools import cache
from importlib.resources import files
from collections.abc import Mapping
from typing import Any

import jsonschema

SCHEMA_VERSION = 1
STEP_SCHEMA_NAME = "minmpc.Step"
SUMMARY_SCHEMA_NAME = "minmpc.Summary"
NO_OBSTACLES_CLEARANCE_M = 1e9
QP_STATUSES = ("ok", "qp_failed", "nan", "overrun")

_SCHEMA_FILES = {"step": "step.schema.json", "summary": "summary.schema.json"}


class LogSchemaError(ValueError):
    """A message does not conform to its schema.

    ``path`` is the dotted path of the first offending field (``pilot.omega_khz[2]``;
    ``""`` for the message itself), ``errors`` lists ``(path, reason)`` for all of them.
    """

    def __init__(self, kind: str, errors: list[tuple[str, str]]):
        self.kind = kind
        self.errors = errors
        self.path = errors[0][0] if errors else ""
        text = "; ".join(f"{p or '<message>'}: {r}" for p, r in errors)
        super().__init__(f"invalid {kind} message: {text}")


@cache
def schema_bytes(kind: str) -> bytes:
    """The raw bytes of the schema file (``kind`` is ``"step"`` or ``"summary"``)."""
    try:
        name = _SCHEMA_FILES[kind]
    except KeyError:
        raise ValueError(f"unknown schema kind {kind!r}, expected one of {sorted(_SCHEMA_FILES)}") from None
    return (files("minmpc.proto") / "schemas" / name).read_bytes()


def load_schema(kind: str) -> dict[str, Any]:
    """A fresh copy of the parsed schema (``kind`` is ``"step"`` or ``"summary"``)."""
    return json.loads(schema_bytes(kind))


def step_schema() -> dict[str, Any]:
    return load_schema("step")


def summary_schema() -> dict[str, Any]:
    return load_schema("summary")


@cache
def _validator(kind: str) -> jsonschema.protocols.Validator:
    schema = load_schema(kind)
    cls = jsonschema.validators.validator_for(schema)
    cls.check_schema(schema)
    return cls(schema)


def _fmt_path(parts) -> str:
    out = ""
    for p in parts:
        if isinstance(p, int):
            out += f"[{p}]"
        else:
            out += f".{p}" if out else str(p)
    return out


def _join(base: str, key: str) -> str:
    return f"{base}.{key}" if base else key


def describe_error(err: jsonschema.ValidationError) -> list[tuple[str, str]]:
    """(path, reason) pairs for one jsonschema error; names missing/extra keys in the path."""
    base = _fmt_path(err.absolute_path)
    if err.validator == "required" and isinstance(err.instance, dict):
        missing = [k for k in err.validator_value if k not in err.instance]
        return [(_join(base, k), "required field is missing") for k in missing]
    if err.validator == "additionalProperties" and isinstance(err.instance, dict) and err.validator_value is False:
        known = err.schema.get("properties", {})
        extra = [k for k in err.instance if k not in known]
        return [(_join(base, str(k)), "unexpected field") for k in extra]
    return [(base, err.message)]


def _non_finite(obj: Any, path: str, out: list[tuple[str, str]]) -> None:
    if isinstance(obj, float):
        if not math.isfinite(obj):
            out.append((path, f"{obj!r} is not a finite number"))
    elif isinstance(obj, Mapping):
        for k, v in obj.items():
            _non_finite(v, _join(path, str(k)), out)
    elif isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            _non_finite(v, f"{path}[{i}]", out)
    elif hasattr(obj, "tolist"):  # numpy arrays and scalars
        _non_finite(obj.tolist(), path, out)


def non_finite_paths(obj: Any) -> list[tuple[str, str]]:
    """(path, reason) for every NaN or infinite float inside ``obj``."""
    out: list[tuple[str, str]] = []
    _non_finite(obj, "", out)
    return out


def _validate(kind: str, msg: Any) -> None:
    v = _validator(kind)
    errors: list[tuple[str, str]] = []
    if not v.is_valid(msg):
        for err in sorted(v.iter_errors(msg), key=lambda e: (list(map(str, e.absolute_path)), e.validator)):
            errors.extend(describe_error(err))
    errors.extend(non_finite_paths(msg))
    errors = list(dict.fromkeys(errors))  # one jsonschema error per missing key would repeat them
    if errors:
        raise LogSchemaError(kind, errors)


def validate_step(msg: dict) -> None:
    """Raise :class:`LogSchemaError` unless ``msg`` is a valid ``minmpc.Step`` message.

    Arrays must be lists (as ``json.loads`` makes them), not tuples or numpy arrays.
    """
    _validate("step", msg)


def validate_summary(d: dict) -> None:
    """Raise :class:`LogSchemaError` unless ``d`` is a valid ``minmpc.Summary``."""
    _validate("summary", d)


__all__ = [
    "LogSchemaError",
    "NO_OBSTACLES_CLEARANCE_M",
    "QP_STATUSES",
    "SCHEMA_VERSION",
    "STEP_SCHEMA_NAME",
    "SUMMARY_SCHEMA_NAME",
    "load_schema",
    "describe_error",
    "non_finite_paths",
    "schema_bytes",
    "step_schema",
    "summary_schema",
    "validate_step",
    "validate_summary",
]
