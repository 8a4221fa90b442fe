"""Zenoh telemetry of minmpc: key expressions and the versioned JSON payloads.

Key expressions (``<vehicle>`` is one Zenoh key chunk, see :func:`validate_vehicle`):

* ``minmpc/<vehicle>/telemetry/<topic>`` — one publication per controller step
  and topic, ``<topic>`` in :data:`TOPICS` (``state``, ``pilot``, ``command``,
  ``blend``, ``solver``, ``prediction``, ``reference``), except ``health`` (link
  states and reliability counters: 1 Hz of the wall clock and at every
  link-loss transition, also while no steps run);
* ``minmpc/<vehicle>/config`` — queryable answering the live parameters as JSON;
* ``minmpc/<vehicle>/alive`` — liveliness token, present while the service runs.

Payloads are compact UTF-8 JSON objects (Zenoh encoding
``application/json;minmpc.telemetry.<topic>``) with the envelope fields
``"schema": "minmpc.telemetry.<topic>"``, ``"version": 1``, ``"t_s"`` (simulation
time [s]) and ``"step"`` (controller step index), followed by the topic's fields,
units in the names. Positions are in the model frame (ENU, z up).

The source of truth is ``proto/schemas/telemetry.schema.json`` (JSON Schema draft
2020-12): one definition per topic under ``$defs`` and a top-level ``oneOf`` over
them (the ``schema`` constant picks the branch). :func:`encode` and
:func:`decode` validate against it; JSON has no NaN/inf, and both reject them.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from functools import cache
from importlib.resources import files
from typing import Any

import jsonschema

from minmpc.proto import jsonwire
from minmpc.proto.logschema import describe_error, non_finite_paths

SCHEMA_VERSION = 1
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
"""Where a subscriber finds a service by default: the listen endpoint of the shipped Zenoh config
(``service/zenoh-default.json5``)."""
KEY_PREFIX = "minmpc"
SCHEMA_PREFIX = "minmpc.telemetry."
TOPICS: tuple[str, ...] = ("state", "pilot", "command", "blend", "solver", "prediction", "reference", "health")
QP_STATUSES = ("ok", "qp_failed", "nan", "overrun")
SCHEMA_RESOURCE = "telemetry.schema.json"

# Characters that cannot appear in one Zenoh key chunk used as a vehicle id:
# '/' separates chunks, '*' and '$' are wildcards, '?' starts the selector
# parameters and '#' is reserved.
_FORBIDDEN_VEHICLE_CHARS = "/*$?#"


class TelemetrySchemaError(ValueError):
    """A telemetry payload does not conform to its topic's schema.

    ``topic`` is the topic, ``path`` the dotted path of the first offending field
    (``sticks.thrust``, ``pos_m[2][0]``; ``""`` for the payload itself) and
    ``errors`` the ``(path, reason)`` pairs of all of them.
    """

    def __init__(self, topic: str, errors: list[tuple[str, str]]):
        self.topic = topic
        self.errors = errors
        self.path = errors[0][0] if errors else ""
        text = "; ".join(f"{p or '<payload>'}: {r}" for p, r in errors)
        super().__init__(f"invalid {SCHEMA_PREFIX}{topic} payload: {text}")


# --------------------------------------------------------------------------- keys


def validate_vehicle(vehicle: str) -> str:
    """Return ``vehicle`` if it is usable as one Zenoh key chunk, else raise ValueError.

    It must be a non-empty string without ``/``, ``*``, ``$``, ``?``, ``#``,
    whitespace-only content, or a leading ``@`` (Zenoh's verbatim chunks).
    """
    if not isinstance(vehicle, str):
        raise ValueError(f"vehicle id must be a string, got {vehicle!r}")
    if not vehicle or not vehicle.strip():
        raise ValueError(f"vehicle id {vehicle!r} is empty")
    bad = sorted({c for c in vehicle if c in _FORBIDDEN_VEHICLE_CHARS})
    if bad:
        raise ValueError(f"vehicle id {vehicle!r} contains {''.join(bad)!r}; "
                         f"a Zenoh key chunk may not contain any of {_FORBIDDEN_VEHICLE_CHARS!r}")
    if vehicle.startswith("@"):
        raise ValueError(f"vehicle id {vehicle!r} starts with '@' (reserved for Zenoh verbatim chunks)")
    return vehicle


def validate_topic(topic: str) -> str:
    if topic not in TOPICS:
        raise ValueError(f"unknown telemetry topic {topic!r}, expected one of {', '.join(TOPICS)}")
    return topic


def telemetry_key(vehicle: str, topic: str) -> str:
    """``minmpc/<vehicle>/telemetry/<topic>``."""
    return f"{KEY_PREFIX}/{validate_vehicle(vehicle)}/telemetry/{validate_topic(topic)}"


def telemetry_wildcard(vehicle: str) -> str:
    """``minmpc/<vehicle>/telemetry/**``: every telemetry topic of one vehicle."""
    return f"{KEY_PREFIX}/{validate_vehicle(vehicle)}/telemetry/**"


def config_key(vehicle: str) -> str:
    """``minmpc/<vehicle>/config`` (queryable)."""
    return f"{KEY_PREFIX}/{validate_vehicle(vehicle)}/config"


def alive_key(vehicle: str) -> str:
    """``minmpc/<vehicle>/alive`` (liveliness token)."""
    return f"{KEY_PREFIX}/{validate_vehicle(vehicle)}/alive"


def parse_telemetry_key(key: str) -> tuple[str, str]:
    """``"minmpc/<vehicle>/telemetry/<topic>"`` -> ``(vehicle, topic)``; ValueError otherwise."""
    parts = str(key).split("/")
    if len(parts) != 4 or parts[0] != KEY_PREFIX or parts[2] != "telemetry":
        raise ValueError(f"{key!r} is not a minmpc telemetry key (minmpc/<vehicle>/telemetry/<topic>)")
    return validate_vehicle(parts[1]), validate_topic(parts[3])


def schema_name(topic: str) -> str:
    """``minmpc.telemetry.<topic>``: the payload's ``schema`` field and the Zenoh encoding schema."""
    return SCHEMA_PREFIX + validate_topic(topic)


# ------------------------------------------------------------------------ schema


@cache
def schema_bytes() -> bytes:
    """The raw bytes of ``proto/schemas/telemetry.schema.json``."""
    return (files("minmpc.proto.schemas") / SCHEMA_RESOURCE).read_bytes()


def load_schema() -> dict[str, Any]:
    """A fresh copy of the parsed telemetry schema (all topics)."""
    return json.loads(schema_bytes())


def topic_schema(topic: str) -> dict[str, Any]:
    """A standalone schema for one topic: the root document with ``$ref`` to its definition."""
    validate_topic(topic)
    root = load_schema()
    root.pop("oneOf", None)
    root["$ref"] = f"#/$defs/{topic}"
    root["title"] = schema_name(topic)
    return root


@cache
def _validator(topic: str) -> jsonschema.protocols.Validator:
    schema = topic_schema(topic)
    cls = jsonschema.validators.validator_for(schema)
    cls.check_schema(schema)
    return cls(schema)


def validate_payload(topic: str, msg: Any) -> None:
    """Raise :class:`TelemetrySchemaError` unless ``msg`` is a valid payload of ``topic``.

    ``msg`` is the decoded form (arrays as lists, as ``json.loads`` makes them).
    """
    v = _validator(validate_topic(topic))
    errors: list[tuple[str, str]] = []
    if not v.is_valid(msg):
        for err in sorted(v.iter_errors(msg), key=lambda e: (list(map(str, e.absolute_path)), str(e.validator))):
            errors.extend(describe_error(err))
    errors.extend(non_finite_paths(msg))
    errors = list(dict.fromkeys(errors))
    if errors:
        raise TelemetrySchemaError(topic, errors)


validate = validate_payload


# ------------------------------------------------------------------ encode/decode


def message(topic: str, t_s: float, step: int, **fields: Any) -> dict[str, Any]:
    """Build a full payload dict: envelope (schema, version, t_s, step) + topic fields."""
    return {"schema": schema_name(topic), "version": SCHEMA_VERSION, "t_s": t_s, "step": step, **fields}


def _reject_constant(name: str) -> Any:
    raise ValueError(f"{name} is not a finite number")


def encode(topic: str, payload: Mapping[str, Any], *, validate: bool = True) -> bytes:
    """Compact JSON bytes of ``payload`` for ``topic``.

    ``"schema"`` and ``"version"`` are filled in when ``payload`` lacks them
    (``t_s``, ``step`` and the topic fields must be there). numpy arrays and
    scalars are accepted. With ``validate=True`` (the default) the encoded form
    is checked against the topic's schema, so :func:`decode` accepts whatever
    this returns; ``validate=False`` (the publisher's hot path) only checks the
    topic name and rejects NaN/inf. Raises :class:`TelemetrySchemaError`.
    """
    name = schema_name(topic)
    msg = payload
    if "schema" not in payload or "version" not in payload:
        msg = {"schema": name, "version": SCHEMA_VERSION, **payload}
    try:
        data = jsonwire.dumps(msg)
    except jsonwire.NonFiniteError as e:
        raise TelemetrySchemaError(topic, e.paths) from None
    except TypeError as e:
        raise TelemetrySchemaError(topic, [("", str(e))]) from None
    if validate:
        validate_payload(topic, json.loads(data))
    return data


def decode(topic: str, data: bytes | bytearray | memoryview | str | Any) -> dict[str, Any]:
    """Parse and validate one payload of ``topic`` (bytes, str, or anything ``bytes()`` accepts, e.g. ZBytes)."""
    validate_topic(topic)
    if not isinstance(data, (bytes, bytearray, str)):
        data = bytes(data)
    try:
        msg = json.loads(data, parse_constant=_reject_constant)
    except (ValueError, UnicodeDecodeError) as e:
        raise TelemetrySchemaError(topic, [("", f"not valid JSON: {e}")]) from None
    validate_payload(topic, msg)
    return msg


__all__ = [
    "KEY_PREFIX",
    "QP_STATUSES",
    "SCHEMA_PREFIX",
    "SCHEMA_VERSION",
    "TOPICS",
    "TelemetrySchemaError",
    "alive_key",
    "config_key",
    "decode",
    "encode",
    "load_schema",
    "message",
    "parse_telemetry_key",
    "schema_bytes",
    "schema_name",
    "telemetry_key",
    "telemetry_wildcard",
    "topic_schema",
    "validate",
    "validate_payload",
    "validate_topic",
    "validate_vehicle",
]
