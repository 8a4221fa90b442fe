"""Tunable parameters of the service, as the MAVLink parameter protocol exposes them.

A ground station (QGroundControl's parameter editor, MAVProxy's ``param``,
MAVSDK's ``param`` plugin) lists, reads and sets these through
:class:`minmpc.service.gcs.GroundStationLink`; the control loop reads them
from the same :class:`ParamTable` and applies accepted changes at its next
step by watching :attr:`ParamTable.version`.

Parameters (name ≤ 16 characters, MAVLink's limit; order = ``param_index``):

================  ========  =======  ==============  ===================================================
name              kind      unit     range           meaning (default)
================  ========  =======  ==============  ===================================================
MI_NB             int       —        0 .. 50, ≤ N    N_b, virtual horizon of the PH blender: eq 5 compares
                                                     stages 0..N_b (default 10)
MI_R              real      m        (0, 2]          r, radius of the working-condition ball around the
                                                     reference (eqs 6-8) (default 0.175)
MI_MU1            real      —        [0.866, 1)      μ1, upper asymptote of eq 7 as a fraction of r; the
                                                     least λ is √(1 − μ1²), ≤ 0.5 needs μ1 ≥ 0.866
                                                     (default 0.99)
MI_MU2            real      —        (0, 1)          μ2, lag-phase offset of eq 7 as a fraction of r:
                                                     where the blender starts to act, inside the tube
                                                     (default 0.3)
MI_THETA2         real      1/m      (0, 1e4]        θ2, growth rate of eq 7 (default 55)
MI_ZETA           real      —        (0, 1]          ζ, Richards shape parameter of eq 7 (default 1e-13)
MI_LAMBDA0        real      —        (0, 1)          λ used before a previous solution exists
                                                     (default 0.5)
MI_LAMBDA0_STEPS  int       —        1 .. 200        steps after a (re)start of the controller with
                                                     λ = MI_LAMBDA0 (the paper's "first iterations";
                                                     200 steps = 3 s) (default 3)
MI_MAX_TILT       real      deg      (0, 60)         attitude commanded by a full roll/pitch stick
                                                     (default 25)
COM_RC_LOSS_T     real      s        [0.05, 10]      manual-input timeout: sticks older than this are
                                                     stale (PX4's name) (default 0.5)
MI_NO_BLEND       int       —        0 or 1          1: no blending, λ fixed at MI_NOBLEND_LAM (the pilot
                                                     alone through the controller) (default 0)
MI_NOBLEND_LAM    real      —        (0, 1)          the fixed λ when MI_NO_BLEND = 1 (default 0.9999)
MI_DEADLINE_MS    real      ms       (0, 1000]       RTI deadline: a step whose solver time exceeds it
                                                     counts as an overrun (default 15)
================  ========  =======  ==============  ===================================================

Validation (:meth:`ParamTable.set`):

* UNKNOWN — no parameter of that name (names are case-sensitive, as in MAVLink);
* OUT_OF_RANGE — not a finite number, not an integer for an ``int`` parameter,
  outside the range above, or (``real``) too large for the wire's float32;
* INCONSISTENT — in range on its own but not together with the rest:
  ``MI_NB`` must not exceed the controller horizon N (``horizon_steps``), and
  the blender parameters must form a valid
  :class:`~minmpc.service.blender.BlenderSettings` (e.g. MI_LAMBDA0 inside the
  blender's λ clamp [1e-12, 1 − 1e-12]; λ at the tube's edge ≤ 0.5,
  :data:`~minmpc.service.blender.LAMBDA_AT_EDGE_MAX`, so that the blending
  still protects the tube: MI_R = 0.05 with θ2 = 55 gives 0.52 and is refused).

Safety parameters (MI_R, MI_NB, MI_MU1, MI_MU2, MI_THETA2, MI_ZETA,
MI_NO_BLEND, MI_NOBLEND_LAM: the tube, the blending and its switch-off;
MI_MAX_TILT: what a full stick means; COM_RC_LOSS_T and MI_DEADLINE_MS: when
input is lost or a step is late — a 1 µs deadline would make every step an
overrun) can be read by anyone, but while the vehicle is armed a ground-station link without
signing may not change them (LOCKED, answered with the current value and a
STATUSTEXT); disarm first, or run the service with ``--signing-key-file``.

A rejected set leaves the table unchanged.  Setting a parameter to the value
it already has is ACCEPTED but does not change :attr:`ParamTable.version`.
"""

from __future__ import annotations

import enum
import math
import numbers
from dataclasses import dataclass
from typing import Iterator, Mapping

from minmpc.layout import TUBE_RADIUS_DEFAULT_M, TUBE_RADIUS_MAX_M
from minmpc.service.blender import BlenderSettings

__all__ = ["PARAMS", "ParamSetResult", "ParamSpec", "ParamStatus", "ParamTable", "PARAM_NAME_MAX"]

PARAM_NAME_MAX = 16
FLOAT32_MAX = 3.4028234663852886e38


@dataclass(frozen=True)
class ParamSpec:
    """One parameter: ``name`` (≤ 16 ASCII chars), ``default``, bounds, ``kind``, ``unit``, ``doc``.

    ``min``/``max`` are inclusive unless ``min_exclusive``/``max_exclusive``;
    ``math.inf`` means unbounded.  ``kind`` is ``"real"`` (float32 on the wire,
    MAV_PARAM_TYPE_REAL32) or ``"int"`` (MAV_PARAM_TYPE_INT32).  ``safety``: the
    parameter shapes the assistance (tube, blending, its switch-off); while the
    vehicle is armed only a signed ground-station link may change it
    (:class:`minmpc.service.gcs.GroundStationLink`, ParamStatus.LOCKED).
    """

    name: str
    default: float
    min: float
    max: float
    kind: str
    unit: str
    doc: str
    min_exclusive: bool = False
    max_exclusive: bool = False
    safety: bool = False

    def __post_init__(self) -> None:
        if not (isinstance(self.name, str) and 1 <= len(self.name) <= PARAM_NAME_MAX and self.name.isascii()
                and "\x00" not in self.name):
            raise ValueError(f"ParamSpec.name must be 1..{PARAM_NAME_MAX} ASCII characters, got {self.name!r}")
        if self.kind not in ("real", "int"):
            raise ValueError(f"ParamSpec.kind must be 'real' or 'int', got {self.kind!r}")
        if self.range_error(self.default) is not None:
            raise ValueError(f"ParamSpec {self.name}: default {self.default!r} {self.range_error(self.default)}")

    def range_text(self) -> str:
        lo = "(" if self.min_exclusive else "["
        hi = ")" if self.max_exclusive or math.isinf(self.max) else "]"
        fmt = lambda v: "inf" if math.isinf(v) else f"{v:g}"  # noqa: E731
        return f"{lo}{fmt(self.min)}, {fmt(self.max)}{hi}"

    def range_error(self, value: float) -> str | None:
        """Why ``value`` is outside this parameter's range (None if inside)."""
        if self.min_exclusive and not value > self.min:
            return f"must be > {self.min:g} (range {self.range_text()})"
        if not self.min_exclusive and not value >= self.min:
            return f"must be >= {self.min:g} (range {self.range_text()})"
        if self.max_exclusive and not value < self.max:
            return f"must be < {self.max:g} (range {self.range_text()})"
        if not self.max_exclusive and not value <= self.max:
            return f"must be <= {self.max:g} (range {self.range_text()})"
        return None


PARAMS: tuple[ParamSpec, ...] = (
    ParamSpec("MI_NB", 10, 0, 50, "int", "",
              "N_b, virtual horizon of the PH blender: eq 5 compares the predicted and reference "
              "positions at stages 0..N_b. Must not exceed the controller horizon N.", safety=True),
    ParamSpec("MI_R", TUBE_RADIUS_DEFAULT_M, 0.0, TUBE_RADIUS_MAX_M, "real", "m",
              "r, radius of the working-condition ball around the reference position (eqs 6-8). Safety "
              "parameter: MI_R, MI_NB, MI_MU1, MI_MU2, MI_THETA2, MI_ZETA, MI_NO_BLEND, MI_NOBLEND_LAM, "
              "MI_MAX_TILT, COM_RC_LOSS_T and MI_DEADLINE_MS shape the assistance, what the sticks mean and "
              "how faults are handled; while armed only a signed link may change them, and together the "
              "blender's must leave lambda <= 0.5 at the tube's edge (else INCONSISTENT).",
              min_exclusive=True, safety=True),
    ParamSpec("MI_MU1", 0.99, 0.866, 1.0, "real", "",
              "mu1, upper asymptote of the Richards saturation (eq 7) as a fraction of r. The smallest lambda "
              "the blender can give is sqrt(1 - mu1^2): below 0.866 it could never hand the controller the "
              "larger weight. Safety parameter (see MI_R).",
              min_exclusive=False, max_exclusive=True, safety=True),
    ParamSpec("MI_MU2", 0.3, 0.0, 1.0, "real", "",
              "mu2, lag-phase offset of the Richards saturation (eq 7) as a fraction of r: where the blender "
              "starts to act. It must lie inside the tube (< 1), or the blender never acts (MI_MU2 = 1e38 "
              "gave lambda 0.9996 and 6.3 % of steps outside the tube). Safety parameter (see MI_R).",
              min_exclusive=True, max_exclusive=True, safety=True),
    ParamSpec("MI_THETA2", 55.0, 0.0, 1e4, "real", "1/m",
              "theta2, growth rate of the Richards saturation (eq 7): how sharply the authority moves "
              "around mu2 r. Too small and lambda never drops near the edge (the joint check, see MI_R). "
              "Safety parameter (see MI_R).", min_exclusive=True, safety=True),
    ParamSpec("MI_ZETA", 1e-13, 0.0, 1.0, "real", "",
              "zeta, shape parameter of the Richards saturation (eq 7): 1 logistic, -> 0 Gompertz. "
              "Safety parameter (see MI_R).",
              min_exclusive=True, safety=True),
    ParamSpec("MI_LAMBDA0", 0.5, 0.0, 1.0, "real", "",
              "PH index lambda used before any previous solution exists (first iterations).",
              min_exclusive=True, max_exclusive=True),
    ParamSpec("MI_LAMBDA0_STEPS", BlenderSettings.lambda_initial_hold_steps, 1, 200, "int", "",
              "Steps after every (re)start of the controller with lambda held at MI_LAMBDA0 instead of "
              "the PH index (the first predictions are the warm start's, not a plan). Applies at the "
              "next restart or while the hold lasts."),
    ParamSpec("MI_MAX_TILT", 25.0, 0.0, 60.0, "real", "deg",
              "Roll/pitch attitude commanded by a full stick deflection.",
              min_exclusive=True, max_exclusive=True, safety=True),
    ParamSpec("COM_RC_LOSS_T", 0.5, 0.05, 10.0, "real", "s",
              "Manual-input timeout: pilot input older than this is stale (PX4's parameter name).", safety=True),
    ParamSpec("MI_NO_BLEND", 0, 0, 1, "int", "",
              "1 disables blending: lambda is fixed at MI_NOBLEND_LAM (the pilot alone through the "
              "controller); 0 blends with the PH index.", safety=True),
    ParamSpec("MI_NOBLEND_LAM", 0.9999, 0.0, 1.0, "real", "",
              "The fixed lambda used when MI_NO_BLEND = 1.", min_exclusive=True, max_exclusive=True, safety=True),
    ParamSpec("MI_DEADLINE_MS", 15.0, 0.0, 1000.0, "real", "ms",
              "RTI deadline: a step whose solver time exceeds it counts as an overrun.",
              min_exclusive=True, safety=True),
)


class ParamStatus(enum.Enum):
    ACCEPTED = "accepted"
    UNKNOWN = "unknown"
    OUT_OF_RANGE = "out_of_range"
    INCONSISTENT = "inconsistent"
    LOCKED = "locked"  # a safety parameter, armed, unsigned link (the ground-station link decides this)
    WRONG_TYPE = "wrong_type"  # PARAM_SET's param_type is not the parameter's (REAL32 vs an integer type)


@dataclass(frozen=True)
class ParamSetResult:
    """Outcome of :meth:`ParamTable.set`.

    ``value`` is what the table now holds for ``name`` (the new value if
    accepted, the old one otherwise; None for an unknown name); ``changed``
    whether the stored value changed; ``message`` says why a set was rejected
    (empty when accepted).
    """

    status: ParamStatus
    name: str
    value: float | int | None
    message: str = ""
    changed: bool = False

    @property
    def accepted(self) -> bool:
        return self.status is ParamStatus.ACCEPTED


def _is_number(v: object) -> bool:
    # bool is an int subclass; a True radius is almost surely a caller bug
    return isinstance(v, numbers.Real) and not isinstance(v, bool)


BLENDER_PARAMS: dict[str, str] = {
    "radius_m": "MI_R", "virtual_horizon": "MI_NB", "mu1": "MI_MU1", "mu2": "MI_MU2", "theta2": "MI_THETA2",
    "zeta": "MI_ZETA", "lambda_initial": "MI_LAMBDA0", "lambda_initial_hold_steps": "MI_LAMBDA0_STEPS"}
"""The :class:`BlenderSettings` field ↔ parameter names, the one table both ways: a scenario's
``[blender]`` overrides become parameters by it, and the parameters become the blender's settings."""


class ParamTable:
    """Current values of :data:`PARAMS`, validated; iteration and indices follow :data:`PARAMS`.

    ``horizon_steps`` is the controller's prediction horizon N (MI_NB ≤ N);
    ``values`` optional initial overrides (each validated like :meth:`set`;
    ValueError if one is rejected or the defaults are inconsistent with N).
    """

    def __init__(self, horizon_steps: int = 50, values: Mapping[str, float] | None = None,
                 specs: tuple[ParamSpec, ...] = PARAMS) -> None:
        if isinstance(horizon_steps, bool) or not isinstance(horizon_steps, int) or horizon_steps < 1:
            raise ValueError(f"horizon_steps must be an integer >= 1, got {horizon_steps!r}")
        names = [s.name for s in specs]
        if len(set(names)) != len(names):
            raise ValueError("parameter names must be unique")
        self.horizon_steps = horizon_steps
        self._specs = {s.name: s for s in specs}
        self._order = tuple(names)
        self._index = {n: i for i, n in enumerate(self._order)}
        self._values: dict[str, float | int] = {s.name: (int(s.default) if s.kind == "int" else float(s.default))
                                                for s in specs}
        self._version = 0
        for name, value in (values or {}).items():
            status, new, msg = self._check_value(name, value)
            if status is not ParamStatus.ACCEPTED:
                raise ValueError(f"parameter {name}: {msg}")
            self._values[name] = new
        err = self._consistency_error(self._values)
        if err is not None:
            raise ValueError(f"parameters are inconsistent: {err}")

    # ------------------------------------------------------------------ lookup

    @property
    def version(self) -> int:
        """Incremented on every accepted change (0 after construction)."""
        return self._version

    @property
    def count(self) -> int:
        return len(self._order)

    def __len__(self) -> int:
        return len(self._order)

    def __iter__(self) -> Iterator[str]:
        """Parameter names in the stable :data:`PARAMS` order (= ``param_index``)."""
        return iter(self._order)

    def __contains__(self, name: object) -> bool:
        return name in self._specs

    @property
    def names(self) -> tuple[str, ...]:
        return self._order

    def spec(self, name: str) -> ParamSpec:
        try:
            return self._specs[name]
        except KeyError:
            raise KeyError(f"unknown parameter {name!r}; known: {', '.join(self._order)}") from None

    def index(self, name: str) -> int:
        """``param_index`` of ``name`` (KeyError if unknown)."""
        self.spec(name)
        return self._index[name]

    def name_at(self, index: int) -> str:
        """Name at ``param_index`` (IndexError outside 0..count-1)."""
        if isinstance(index, bool) or not isinstance(index, int) or not (0 <= index < len(self._order)):
            raise IndexError(f"parameter index must be in 0..{len(self._order) - 1}, got {index!r}")
        return self._order[index]

    def get(self, name: str) -> float | int:
        """Current value (``int`` for int parameters, ``float`` otherwise)."""
        self.spec(name)
        return self._values[name]

    def __getitem__(self, name: str) -> float | int:
        return self.get(name)

    def items(self) -> Iterator[tuple[str, float | int]]:
        return ((n, self._values[n]) for n in self._order)

    def as_dict(self) -> dict[str, float | int]:
        """All values by name, in :data:`PARAMS` order."""
        return {n: self._values[n] for n in self._order}

    # ------------------------------------------------------------------ change

    def _check_value(self, name: str, value: object) -> tuple[ParamStatus, float | int | None, str]:
        """Type and range of one value, on its own."""
        spec = self._specs.get(name) if isinstance(name, str) else None
        if spec is None:
            return ParamStatus.UNKNOWN, None, f"unknown parameter {name!r}"
        if not _is_number(value):
            return ParamStatus.OUT_OF_RANGE, None, f"{name} must be a number, got {value!r}"
        v = float(value)
        if not math.isfinite(v):
            return ParamStatus.OUT_OF_RANGE, None, f"{name} must be finite, got {value!r}"
        if spec.kind == "int":
            if not v.is_integer():
                return ParamStatus.OUT_OF_RANGE, None, f"{name} must be an integer, got {value!r}"
            new: float | int = int(v)
        else:
            if abs(v) > FLOAT32_MAX:
                return ParamStatus.OUT_OF_RANGE, None, f"{name}={value!r} does not fit a float32"
            new = v
        err = spec.range_error(new)
        if err is not None:
            unit = f" {spec.unit}" if spec.unit else ""
            return ParamStatus.OUT_OF_RANGE, None, f"{name}={new:g}{unit} {err}"
        return ParamStatus.ACCEPTED, new, ""

    def _check(self, name: str, value: object) -> tuple[ParamStatus, float | int | None, str]:
        """:meth:`_check_value`, then consistency with the other current values."""
        status, new, msg = self._check_value(name, value)
        if status is not ParamStatus.ACCEPTED:
            return status, new, msg
        cand = dict(self._values)
        cand[name] = new
        err = self._consistency_error(cand)
        if err is not None:
            return ParamStatus.INCONSISTENT, None, f"{name}={new:g}: {err}"
        return ParamStatus.ACCEPTED, new, ""

    def _consistency_error(self, v: Mapping[str, float | int]) -> str | None:
        if "MI_NB" in v and v["MI_NB"] > self.horizon_steps:
            return f"MI_NB (N_b={v['MI_NB']}) must not exceed the controller horizon N={self.horizon_steps}"
        try:
            self._blender_settings_from(v)
        except ValueError as exc:
            return str(exc)
        return None

    def set(self, name: str, value: float) -> ParamSetResult:
        """Validate and store; see the module docstring for the outcomes.  Never raises for bad input."""
        status, new, msg = self._check(name, value)
        if status is not ParamStatus.ACCEPTED:
            old = self._values.get(name) if isinstance(name, str) else None
            return ParamSetResult(status, str(name), old, msg, False)
        changed = self._values[name] != new
        if changed:
            self._values[name] = new
            self._version += 1
        return ParamSetResult(ParamStatus.ACCEPTED, name, new, "", changed)

    def reset(self, name: str | None = None) -> None:
        """Restore the default of ``name`` (or of all parameters); bumps the version if anything changed."""
        names = self._order if name is None else (self.spec(name).name,)
        changed = False
        for n in names:
            s = self._specs[n]
            d = int(s.default) if s.kind == "int" else float(s.default)
            if self._values[n] != d:
                self._values[n] = d
                changed = True
        err = self._consistency_error(self._values)
        if err is not None:
            raise ValueError(f"defaults are inconsistent with horizon N={self.horizon_steps}: {err}")
        if changed:
            self._version += 1

    # ------------------------------------------------------------------ views

    @staticmethod
    def _blender_settings_from(v: Mapping[str, float | int]) -> BlenderSettings:
        d = BlenderSettings()
        # each field's type is its default's (int for N_b and the hold's steps)
        return BlenderSettings(**{field: type(getattr(d, field))(v.get(name, getattr(d, field)))
                                  for field, name in BLENDER_PARAMS.items()})

    def blender_settings(self) -> BlenderSettings:
        """:class:`BlenderSettings` from MI_R, MI_NB, MI_MU1, MI_MU2, MI_THETA2, MI_ZETA, MI_LAMBDA0,
        MI_LAMBDA0_STEPS (the λ clamp keeps BlenderSettings' defaults)."""
        return self._blender_settings_from(self._values)

    @property
    def max_tilt_rad(self) -> float:
        """MI_MAX_TILT in radians (for :class:`minmpc.pilot.StickMapping`)."""
        return math.radians(float(self._values["MI_MAX_TILT"]))

    @property
    def input_timeout_s(self) -> float:
        """COM_RC_LOSS_T (s)."""
        return float(self._values["COM_RC_LOSS_T"])

    @property
    def no_blend(self) -> bool:
        """MI_NO_BLEND == 1."""
        return bool(self._values["MI_NO_BLEND"])

    @property
    def no_blend_lambda(self) -> float:
        """MI_NOBLEND_LAM."""
        return float(self._values["MI_NOBLEND_LAM"])

    @property
    def deadline_s(self) -> float:
        """MI_DEADLINE_MS in seconds."""
        return float(self._values["MI_DEADLINE_MS"]) * 1e-3

    def __repr__(self) -> str:
        body = ", ".join(f"{n}={v!r}" for n, v in self.items())
        return f"ParamTable(N={self.horizon_steps}, version={self._version}, {body})"
