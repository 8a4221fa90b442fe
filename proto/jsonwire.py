"""Strict, compact JSON for the wire (Zenoh telemetry) and the step log (MCAP), by orjson.

One encoder for both: compact UTF-8, NumPy arrays and scalars accepted as they
are (no ``tolist()`` per field), and never a NaN or an infinity — JSON has
neither, and orjson would silently write ``null`` for them, so :func:`dumps`
looks again whenever ``null`` appears and raises :class:`NonFiniteError`
naming every offending path (a real ``None`` passes).  orjson encodes the
step's seven telemetry payloads in about a tenth of the standard library's
time, which matters because they are encoded at the controller rate.
"""

from __future__ import annotations

from typing import Any

import orjson

from minmpc.proto.logschema import non_finite_paths

_OPTIONS = orjson.OPT_SERIALIZE_NUMPY | orjson.OPT_NON_STR_KEYS


class NonFiniteError(ValueError):
    """A NaN or an infinity in a payload; ``paths`` lists (path, reason) for each."""

    def __init__(self, paths: list[tuple[str, str]]) -> None:
        self.paths = paths
        super().__init__("; ".join(f"{p or '<root>'}: {why}" for p, why in paths))


def _default(obj: Any) -> Any:
    tolist = getattr(obj, "tolist", None)  # a NumPy array orjson does not take as is (not C-contiguous, …)
    if callable(tolist):
        return tolist()
    raise TypeError(f"object of type {type(obj).__name__} is not JSON serializable")


def dumps(obj: Any) -> bytes:
    """Compact UTF-8 JSON of ``obj`` (mappings with string keys, lists, tuples, numbers, strings, None,
    booleans, NumPy arrays and scalars).  Raises :class:`NonFiniteError` for NaN or infinite numbers
    and ``TypeError`` for anything else that JSON cannot hold."""
    try:
        data = orjson.dumps(obj, default=_default, option=_OPTIONS)
    except orjson.JSONEncodeError as exc:
        raise TypeError(str(exc)) from None
    if b"null" in data:  # a None, or a NaN / inf that orjson wrote as null
        bad = non_finite_paths(obj)
        if bad:
            raise NonFiniteError(bad)
    return data
