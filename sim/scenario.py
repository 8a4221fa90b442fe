"""Scenario files: one TOML file describes one simulated run.

A scenario fixes the reference trajectory (Section IV.A.2: an offline planner's
collision-free helix), the emulated pilot, optional overrides of the blending
mechanism's parameters (Table II), the vehicle's collision sphere, the arena and
its obstacles (Fig. 3), and optional controller settings.  Frame {I} is z up,
metres, seconds (see :mod:`minmpc.model`).

Schema (``#`` marks optional keys; everything else is required)::

    name = "helix-novice"            # non-empty string
    duration_s = 20.0                # > 0
    seed = 0                         # optional int >= 0, default 0

    [reference]
    type = "helix"                   # optional: "helix" (default) | "figure8" (sim.reference.FigureEightReference:
                                     # center_m, half_length_m, half_width_m, climb_rate_mps,
                                     # angular_rate_radps, optional heading_rad, ramp_s)
    center_m = [0.0, 0.0, 1.0]       # axis through (x, y); z = start height
    radius_m = 1.0                   # > 0
    climb_rate_mps = 0.05            # finite
    angular_rate_radps = 0.35        # non-zero (sign = direction)
    phase0_rad = 0.0                 # optional, default 0
    ramp_s = 2.0                     # optional, >= 0, default 0

    [pilot]
    profile = "novice"               # "novice" | "experienced" | "replay" | "adversary"
    replay_file = "run.csv"          # required iff profile = "replay"; relative to this file's folder
    kind = "bang-bang"               # required iff profile = "adversary" (minmpc.adversary.AdversaryKind),
                                     # with its optional AdversarySpec fields (seed, start_s, dwell_s, ...)
    max_tilt_deg = 25.0              # optional, in (0, 60), default 25

    [blender]                        # optional section, every key optional; the values are only
                                     # range-checked here (service.blender validates them fully)
    radius_m = 0.175                 # tube radius r > 0
    virtual_horizon = 10             # N_b, int >= 0
    mu1 = 0.99                       # in (0, 1)
    mu2 = 0.3                        # > 0
    theta2 = 55.0                    # > 0
    zeta = 1e-13                     # in (0, 1]
    lambda_initial = 0.5             # in (0, 1)
    lambda_initial_hold_steps = 3    # steps after a (re)start with λ = lambda_initial, int >= 1

    [vehicle]                        # optional section
    radius_m = 0.3                   # collision sphere radius >= 0, default 0.3
    start_pos_m = [1.0, 0.0, 1.0]    # optional; default: the reference at t = 0

    [arena]
    min_m = [-3.0, -3.0, 0.0]        # min_m[2] is the floor
    max_m = [3.0, 3.0, 3.5]

    [[obstacles]]                    # zero or more
    type = "cylinder"                # center_xy_m, radius_m, z_min_m, z_max_m
    [[obstacles]]
    type = "box"                     # min_m, max_m

    [controller]                     # optional section
    deadline_s = 0.015               # optional, > 0; omit for no deadline

    [model]                          # optional section: the one model setting every role uses
    rotor_factor = "jm"              # "jm" (default: 1/(1000 J_m)) | "paper-literal" (1/m as eq 9 prints)

    [safety]                         # optional section: the safety layer beyond the paper (minmpc.safety)
    mode = "blend-only"              # "blend-only" (default, the paper) | "tube" | "taper"
    tube_radius_fraction = 0.9       # optional: SafetySettings' fields, validated there
    activation_fraction = 0.6
    taper_start_fraction = 0.6
    radial_fraction = 0.8
    slack_weight = 1e4               # the rows' L1 weight per metre; 0: hard rows, relaxed
    tube_qp_tol = 1e-6               # the KKT tolerance of a QP with rows (scaled)
    tube_rows_rho = 1e8              # the active-set method's penalty on a held row (scaled)
    row_stride = 10                  # rows on every 10th stage and the last; 1: every stage
    pilot_lookahead = "hold"         # "hold" (default, the paper's Assumption 1) | "extrapolate"
    lookahead_rate_filter_s = 0.5    # extrapolate: the input rate's filter time constant, s
    lookahead_extrapolate_s = 0.5    # extrapolate: how far ahead the rate is carried on, s

Unknown keys are errors (a typo must not be silently ignored).  Every error is a
:class:`ScenarioError` whose message starts with the file name and names the
field, e.g. ``helix-novice.toml: [reference].radius_m must be > 0, got -1``.

After parsing, :func:`load_scenario` checks that the reference is safe: sampled
every 10 ms over ``[0, duration_s]``, its obstacle clearance (surface distance
minus vehicle radius) and its arena clearance must both be >= the tube radius r
(``[blender].radius_m``, default :data:`DEFAULT_TUBE_RADIUS_M`), i.e. any
position inside the ball B of eq (4) is collision-free.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from minmpc.adversary import AdversarySpec
from minmpc.layout import TUBE_RADIUS_DEFAULT_M, TUBE_RADIUS_MAX_M
from minmpc.model import QuadrotorModel, QuadrotorParams, RotorFactor, ROTOR_FACTORS
from minmpc.safety import PILOT_LOOKAHEADS, SAFETY_MODES, SafetyMode, SafetySettings

from .reference import FigureEightReference, HelixReference, Reference
from .world import Arena, Box, Cylinder, Obstacle, World

__all__ = [
    "DEFAULT_TUBE_RADIUS_M", "DEFAULT_VEHICLE_RADIUS_M", "DEFAULT_MAX_TILT_DEG", "SAFETY_CHECK_DT_S",
    "BLENDER_KEYS", "PILOT_PROFILES", "SCENARIO_DIR",
    "PilotSpec", "Scenario", "ScenarioError",
    "builtin_scenario", "list_builtin_scenarios", "load_scenario",
]

logger = logging.getLogger(__name__)

DEFAULT_TUBE_RADIUS_M = TUBE_RADIUS_DEFAULT_M  # (the one definition, minmpc.layout)
"""Tube radius r of eq (3) (Table II) when ``[blender].radius_m`` is not given, m."""
DEFAULT_VEHICLE_RADIUS_M = 0.3
DEFAULT_MAX_TILT_DEG = 25.0
SAFETY_CHECK_DT_S = 0.01
"""Sampling step of the reference safety check in :func:`load_scenario`, s."""

REFERENCE_TYPES = ("helix", "figure8")
PILOT_PROFILES = ("novice", "experienced", "replay", "adversary")
BLENDER_KEYS = ("radius_m", "virtual_horizon", "mu1", "mu2", "theta2", "zeta", "lambda_initial",
                "lambda_initial_hold_steps")

SCENARIO_DIR = Path(__file__).resolve().parent / "scenarios"
"""Folder of the shipped scenarios."""


class ScenarioError(ValueError):
    """A scenario file is missing, malformed or unsafe; the message names file and field."""


# ----------------------------------------------------------------------------- results


@dataclass(frozen=True)
class PilotSpec:
    """Which pilot emulator drives the run.

    * ``profile``: one of :data:`PILOT_PROFILES`;
    * ``replay_file``: absolute path of the recorded inputs, set iff ``profile == "replay"``;
    * ``max_tilt_deg``: limit on the commanded roll/pitch, deg, in (0, 60);
    * ``adversary``: the :class:`minmpc.adversary.AdversarySpec`, set iff ``profile == "adversary"``.
    """

    profile: str
    replay_file: Path | None = None
    max_tilt_deg: float = DEFAULT_MAX_TILT_DEG
    adversary: AdversarySpec | None = None

    def __post_init__(self) -> None:
        if self.profile not in PILOT_PROFILES:
            raise ValueError(f"PilotSpec.profile must be one of {PILOT_PROFILES}, got {self.profile!r}")
        if (self.profile == "replay") != (self.replay_file is not None):
            raise ValueError("PilotSpec.replay_file must be set iff profile == 'replay'")
        if self.replay_file is not None and not isinstance(self.replay_file, Path):
            raise ValueError(f"PilotSpec.replay_file must be a pathlib.Path, got {type(self.replay_file).__name__}")
        if not (_is_number(self.max_tilt_deg) and 0 < self.max_tilt_deg < 60):
            raise ValueError(f"PilotSpec.max_tilt_deg must be in (0, 60), got {self.max_tilt_deg!r}")
        if (self.profile == "adversary") != isinstance(self.adversary, AdversarySpec):
            raise ValueError("PilotSpec.adversary must be an AdversarySpec iff profile == 'adversary'")


@dataclass(frozen=True)
class Scenario:
    """A parsed, validated scenario (see the module docstring for the file schema).

    * ``path``: absolute path of the TOML file;
    * ``duration_s``: simulated time, s;
    * ``seed``: seed for every random generator of the run;
    * ``reference``: η^r(t), frame {I};
    * ``pilot``: the pilot emulator's settings;
    * ``blender``: overrides of the blending parameters as sorted (key, value) pairs
      (keys from :data:`BLENDER_KEYS`); use :meth:`blender_overrides` for a dict;
    * ``world``: arena, obstacles and vehicle radius;
    * ``start_pos_m``: initial hover position of the vehicle, m, frame {I};
    * ``controller_deadline_s``: per-step compute deadline, s, or None for none;
    * ``rotor_factor``: the factor of eq (9)'s rotor row (:class:`minmpc.model.RotorFactor`);
      simulator, controller and pilot emulator all build their model from
      :meth:`quadrotor_params`, so they cannot disagree;
    * ``safety``: the ``[safety]`` section (:class:`minmpc.safety.SafetySettings`), None when absent
      (the controller's own setting then applies: ``blend-only`` by default).
    """

    name: str
    path: Path
    duration_s: float
    seed: int
    reference: Reference
    pilot: PilotSpec
    blender: tuple[tuple[str, float], ...]
    world: World
    start_pos_m: tuple[float, float, float]
    controller_deadline_s: float | None = None
    rotor_factor: RotorFactor = RotorFactor.JM
    safety: SafetySettings | None = None

    def __post_init__(self) -> None:
        if not (isinstance(self.name, str) and self.name):
            raise ValueError(f"Scenario.name must be a non-empty string, got {self.name!r}")
        if not (_is_number(self.duration_s) and self.duration_s > 0):
            raise ValueError(f"Scenario.duration_s must be a finite number > 0, got {self.duration_s!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"Scenario.seed must be an int >= 0, got {self.seed!r}")
        for key, _ in self.blender:
            if key not in BLENDER_KEYS:
                raise ValueError(f"Scenario.blender: unknown key {key!r} (known: {', '.join(BLENDER_KEYS)})")
        if self.controller_deadline_s is not None and not (
                _is_number(self.controller_deadline_s) and self.controller_deadline_s > 0):
            raise ValueError(f"Scenario.controller_deadline_s must be > 0 or None, got {self.controller_deadline_s!r}")
        if not isinstance(self.rotor_factor, RotorFactor):
            raise ValueError(f"Scenario.rotor_factor must be a RotorFactor, got {self.rotor_factor!r}")
        if self.safety is not None and not isinstance(self.safety, SafetySettings):
            raise ValueError(f"Scenario.safety must be a SafetySettings or None, got {self.safety!r}")

    def quadrotor_params(self) -> QuadrotorParams:
        """The vehicle's parameters for this run (Table I, with this scenario's rotor factor)."""
        return QuadrotorParams(rotor_factor=self.rotor_factor)

    def model(self, given: QuadrotorModel | None = None) -> QuadrotorModel:
        """The model every role of this run builds on: ``given`` if it agrees with
        :meth:`quadrotor_params`' rotor factor (a role handed another model is refused,
        ValueError), else a new one."""
        if given is None:
            return QuadrotorModel(self.quadrotor_params())
        if given.params.rotor_factor is not self.rotor_factor:
            raise ValueError(f"model rotor factor {given.params.rotor_factor.value!r} differs from the rotor factor "
                             f"{self.rotor_factor.value!r} of scenario {self.name!r}: the roles of one run share "
                             f"one model")
        return given

    def with_rotor_factor(self, rotor_factor: RotorFactor | None) -> "Scenario":
        """This scenario with another rotor factor (None: unchanged), e.g. a ``--rotor-factor`` option."""
        if rotor_factor is None or rotor_factor is self.rotor_factor:
            return self
        return dataclasses.replace(self, rotor_factor=rotor_factor)

    def with_safety_mode(self, mode: str | None) -> "Scenario":
        """This scenario with another safety mode (None: unchanged), e.g. a ``--safety-mode`` option: the
        ``[safety]`` section's other settings kept (defaults when it has none)."""
        if mode is None:
            return self
        base = self.safety if self.safety is not None else SafetySettings()
        return dataclasses.replace(self, safety=dataclasses.replace(base, mode=SafetyMode(mode)))

    def blender_overrides(self) -> dict[str, float]:
        """The ``[blender]`` overrides as a fresh dict (empty if none were given)."""
        return dict(self.blender)

    @property
    def tube_radius_m(self) -> float:
        """Tube radius r (eq (3)): the ``[blender].radius_m`` override or the Table II default, m."""
        return float(self.blender_overrides().get("radius_m", DEFAULT_TUBE_RADIUS_M))

    def reference_clearance_m(self, dt_s: float = SAFETY_CHECK_DT_S) -> float:
        """Minimum over t in [0, duration_s] (sampled every ``dt_s``) of the reference's
        clearance to obstacles and arena (vehicle radius already subtracted), m."""
        p = self.reference.position_m(_sample_times(self.duration_s, dt_s))
        return float(min(np.min(self.world.clearance_m(p)), np.min(self.world.arena_clearance_m(p))))


# ----------------------------------------------------------------------------- parsing helpers

_REQUIRED = object()


def _is_number(value: object) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _type_name(value: object) -> str:
    return {bool: "boolean", int: "integer", float: "float", str: "string", list: "array",
            dict: "table"}.get(type(value), type(value).__name__)


def _sample_times(duration_s: float, dt_s: float) -> np.ndarray:
    n = int(math.floor(duration_s / dt_s + 1e-9))
    t = dt_s * np.arange(n + 1)
    if t[-1] < duration_s:
        t = np.append(t, duration_s)
    return t


class _Table:
    """One TOML table with field-naming errors and unknown-key detection."""

    def __init__(self, file: str, where: str, data: dict[str, Any]) -> None:
        self.file = file
        self.where = where  # "" for the top level, else "[section]" or "[obstacles][i]"
        self.data = data
        self.used: set[str] = set()

    def loc(self, key: str) -> str:
        return f"{self.where}.{key}" if self.where else key

    def error(self, key: str | None, message: str) -> ScenarioError:
        where = self.loc(key) if key is not None else self.where
        return ScenarioError(f"{self.file}: {where} {message}")

    def raw(self, key: str, default: Any = _REQUIRED) -> Any:
        self.used.add(key)
        if key not in self.data:
            if default is _REQUIRED:
                raise self.error(key, "is required")
            return default
        return self.data[key]

    def number(self, key: str, default: Any = _REQUIRED, *, gt: float | None = None, ge: float | None = None,
               lt: float | None = None, le: float | None = None, nonzero: bool = False) -> Any:
        value = self.raw(key, default)
        if key not in self.data:
            return value
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self.error(key, f"must be a number, got {_type_name(value)} {value!r}")
        if not math.isfinite(value):
            raise self.error(key, f"must be finite, got {value!r}")
        if gt is not None and lt is not None and not gt < value < lt:
            raise self.error(key, f"must be in ({gt:g}, {lt:g}), got {value!r}")
        if gt is not None and le is not None and not gt < value <= le:
            raise self.error(key, f"must be in ({gt:g}, {le:g}], got {value!r}")
        if ge is not None and le is not None and not ge <= value <= le:
            raise self.error(key, f"must be in [{ge:g}, {le:g}], got {value!r}")
        if gt is not None and not value > gt:
            raise self.error(key, f"must be > {gt:g}, got {value!r}")
        if ge is not None and not value >= ge:
            raise self.error(key, f"must be >= {ge:g}, got {value!r}")
        if nonzero and value == 0:
            raise self.error(key, f"must be non-zero, got {value!r}")
        return float(value)

    def integer(self, key: str, default: Any = _REQUIRED, *, ge: int | None = None) -> Any:
        value = self.raw(key, default)
        if key not in self.data:
            return value
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.error(key, f"must be an integer, got {_type_name(value)} {value!r}")
        if ge is not None and value < ge:
            raise self.error(key, f"must be >= {ge}, got {value!r}")
        return value

    def string(self, key: str, default: Any = _REQUIRED, *, choices: tuple[str, ...] | None = None) -> Any:
        value = self.raw(key, default)
        if key not in self.data:
            return value
        if not isinstance(value, str):
            raise self.error(key, f"must be a string, got {_type_name(value)} {value!r}")
        if choices is not None and value not in choices:
            raise self.error(key, f"must be one of {', '.join(repr(c) for c in choices)}, got {value!r}")
        if not value:
            raise self.error(key, "must be a non-empty string")
        return value

    def vector(self, key: str, n: int, default: Any = _REQUIRED) -> Any:
        value = self.raw(key, default)
        if key not in self.data:
            return value
        if not isinstance(value, list) or len(value) != n or not all(
                not isinstance(v, bool) and isinstance(v, (int, float)) for v in value):
            raise self.error(key, f"must be an array of {n} numbers, got {_type_name(value)} {value!r}")
        if not all(math.isfinite(v) for v in value):
            raise self.error(key, f"must be finite, got {value!r}")
        return tuple(float(v) for v in value)

    def table(self, key: str, required: bool) -> "_Table | None":
        self.used.add(key)
        if key not in self.data:
            if required:
                raise ScenarioError(f"{self.file}: [{key}] section is missing")
            return None
        value = self.data[key]
        if not isinstance(value, dict):
            raise ScenarioError(f"{self.file}: [{key}] must be a table, got {_type_name(value)} {value!r}")
        return _Table(self.file, f"[{key}]", value)

    def finish(self) -> None:
        unknown = [k for k in self.data if k not in self.used]
        if unknown:
            known = ", ".join(sorted(self.used))
            raise self.error(unknown[0], f"is not a known key (known here: {known})")

    def build(self, what: Callable[[], Any]) -> Any:
        """Run a dataclass constructor, re-raising its ValueError with this table's location."""
        try:
            return what()
        except ScenarioError:
            raise
        except ValueError as exc:
            raise ScenarioError(f"{self.file}: {self.where or '(top level)'}: {exc}") from exc


def _parse_reference(t: _Table) -> Reference:
    kind = t.string("type", "helix", choices=REFERENCE_TYPES)
    if kind == "figure8":
        ref8 = t.build(lambda: FigureEightReference(
            center_m=t.vector("center_m", 3),
            half_length_m=t.number("half_length_m", gt=0),
            half_width_m=t.number("half_width_m", gt=0),
            climb_rate_mps=t.number("climb_rate_mps"),
            angular_rate_radps=t.number("angular_rate_radps", nonzero=True),
            heading_rad=t.number("heading_rad", 0.0),
            ramp_s=t.number("ramp_s", 0.0, ge=0),
        ))
        t.finish()
        return ref8
    ref = t.build(lambda: HelixReference(
        center_m=t.vector("center_m", 3),
        radius_m=t.number("radius_m", gt=0),
        climb_rate_mps=t.number("climb_rate_mps"),
        angular_rate_radps=t.number("angular_rate_radps", nonzero=True),
        phase0_rad=t.number("phase0_rad", 0.0),
        ramp_s=t.number("ramp_s", 0.0, ge=0),
    ))
    t.finish()
    return ref


def _parse_pilot(t: _Table, folder: Path) -> PilotSpec:
    profile = t.string("profile", choices=PILOT_PROFILES)
    replay_raw = t.string("replay_file", None)
    max_tilt = t.number("max_tilt_deg", DEFAULT_MAX_TILT_DEG, gt=0, lt=60)
    adversary = None
    if profile == "adversary":  # the remaining keys are the spec's; it names a bad or unknown one
        rest = {k: t.raw(k) for k in list(t.data) if k not in t.used}
        adversary = t.build(lambda: AdversarySpec.from_mapping(rest))
    t.finish()
    replay: Path | None = None
    if profile == "replay":
        if replay_raw is None:
            raise t.error("replay_file", 'is required when profile = "replay"')
        replay = (folder / replay_raw).resolve()
        if not replay.is_file():
            raise t.error("replay_file", f"not found: {replay}")
    elif replay_raw is not None:
        raise t.error("replay_file", f'is only allowed with profile = "replay" (profile is {profile!r})')
    return t.build(lambda: PilotSpec(profile=profile, replay_file=replay, max_tilt_deg=max_tilt,
                                     adversary=adversary))


def _parse_blender(t: _Table | None) -> tuple[tuple[str, float], ...]:
    if t is None:
        return ()
    values: dict[str, float] = {}
    checks: dict[str, Callable[[str], Any]] = {
        "radius_m": lambda k: t.number(k, None, gt=0, le=TUBE_RADIUS_MAX_M),
        "virtual_horizon": lambda k: t.integer(k, None, ge=0),
        "mu1": lambda k: t.number(k, None, gt=0, lt=1),
        "mu2": lambda k: t.number(k, None, gt=0),
        "theta2": lambda k: t.number(k, None, gt=0),
        "zeta": lambda k: t.number(k, None, gt=0, le=1),
        "lambda_initial": lambda k: t.number(k, None, gt=0, lt=1),
        "lambda_initial_hold_steps": lambda k: t.integer(k, None, ge=1),
    }
    for key in BLENDER_KEYS:
        value = checks[key](key)
        if value is not None:
            values[key] = value
    t.finish()
    return tuple(sorted(values.items()))


def _parse_safety(t: _Table | None) -> SafetySettings | None:
    if t is None:
        return None
    d = SafetySettings()
    mode = t.string("mode", d.mode.value, choices=SAFETY_MODES)
    lookahead = t.string("pilot_lookahead", d.pilot_lookahead.value, choices=PILOT_LOOKAHEADS)
    # the keys are SafetySettings' fields (one definition: names, defaults and ranges live there)
    numbers = {f.name: t.number(f.name, getattr(d, f.name)) for f in dataclasses.fields(SafetySettings)
               if f.name not in ("mode", "pilot_lookahead")}
    t.finish()
    return t.build(lambda: SafetySettings(mode=mode, pilot_lookahead=lookahead, **numbers))


def _parse_obstacles(top: _Table) -> tuple[Obstacle, ...]:
    raw = top.raw("obstacles", [])
    if not isinstance(raw, list) or not all(isinstance(o, dict) for o in raw):
        raise ScenarioError(f"{top.file}: [[obstacles]] must be an array of tables, got {_type_name(raw)}")
    obstacles: list[Obstacle] = []
    for i, data in enumerate(raw):
        t = _Table(top.file, f"[obstacles][{i}]", data)
        kind = t.string("type", choices=("cylinder", "box"))
        if kind == "cylinder":
            ob: Obstacle = t.build(lambda: Cylinder(
                center_xy_m=t.vector("center_xy_m", 2),
                radius_m=t.number("radius_m", gt=0),
                z_min_m=t.number("z_min_m"),
                z_max_m=t.number("z_max_m"),
            ))
        else:
            ob = t.build(lambda: Box(min_m=t.vector("min_m", 3), max_m=t.vector("max_m", 3)))
        t.finish()
        obstacles.append(ob)
    return tuple(obstacles)


def _check_reference_safety(file: str, sc: Scenario) -> None:
    """The tube of radius r around the reference must clear obstacles and arena."""
    r = sc.tube_radius_m
    world = sc.world
    t = _sample_times(sc.duration_s, SAFETY_CHECK_DT_S)
    p = sc.reference.position_m(t)
    per_obstacle = world.obstacle_clearances_m(p)  # (n_t, n_obstacles)
    bad = per_obstacle < r
    if np.any(bad):
        k = int(np.argmax(np.any(bad, axis=1)))  # first offending sample
        j = int(np.argmax(bad[k]))  # first offending obstacle at that sample
        kind = type(world.obstacles[j]).__name__.lower()
        raise ScenarioError(
            f"{file}: [obstacles][{j}] ({kind}) is too close to the reference at t={t[k]:.2f} s: "
            f"clearance {per_obstacle[k, j]:.3f} m < tube radius r={r:.3f} m (clearance = distance to the "
            f"obstacle minus vehicle radius {world.vehicle_radius_m:g} m); the reference tube must be collision-free")
    arena_c = np.asarray(world.arena_clearance_m(p))
    if np.any(arena_c < r):
        k = int(np.argmax(arena_c < r))
        raise ScenarioError(
            f"{file}: [arena] the reference comes too close to the arena boundary at t={t[k]:.2f} s: "
            f"clearance {arena_c[k]:.3f} m < tube radius r={r:.3f} m (vehicle radius {world.vehicle_radius_m:g} m)")
    check = world.check(np.asarray(sc.start_pos_m))
    if check.collided:
        raise ScenarioError(
            f"{file}: [vehicle].start_pos_m {sc.start_pos_m} collides (obstacle index {check.obstacle_index}, "
            f"-1 = arena; clearance {check.clearance_m:.3f} m)")


# ----------------------------------------------------------------------------- public API


def load_scenario(path: str | Path) -> Scenario:
    """Parse and validate a scenario TOML file (schema in the module docstring).

    Raises :class:`ScenarioError` naming the file and the offending field if the file
    is missing, is not valid TOML, breaks the schema, or if the reference tube is
    not collision-free.
    """
    p = Path(path).expanduser().resolve()
    file = p.name
    if not p.is_file():
        hint = "" if Path(path).suffix else f" (nor a built-in scenario: {', '.join(list_builtin_scenarios())})"
        raise ScenarioError(f"{p}: scenario file not found{hint}")
    try:
        with p.open("rb") as fh:
            data = tomllib.load(fh)
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ScenarioError(f"{file}: invalid TOML: {exc}") from exc

    top = _Table(file, "", data)
    name = top.string("name")
    duration_s = top.number("duration_s", gt=0)
    seed = top.integer("seed", 0, ge=0)
    reference = _parse_reference(top.table("reference", required=True))
    pilot = _parse_pilot(top.table("pilot", required=True), p.parent)
    blender = _parse_blender(top.table("blender", required=False))

    vt = top.table("vehicle", required=False) or _Table(file, "[vehicle]", {})
    vehicle_radius = vt.number("radius_m", DEFAULT_VEHICLE_RADIUS_M, ge=0)
    start_pos = vt.vector("start_pos_m", 3, None)
    vt.finish()

    at = top.table("arena", required=True)
    arena = at.build(lambda: Arena(min_m=at.vector("min_m", 3), max_m=at.vector("max_m", 3)))
    at.finish()

    obstacles = _parse_obstacles(top)

    ct = top.table("controller", required=False) or _Table(file, "[controller]", {})
    deadline = ct.number("deadline_s", None, gt=0)
    ct.finish()
    mt = top.table("model", required=False) or _Table(file, "[model]", {})
    rotor_factor = RotorFactor(mt.string("rotor_factor", RotorFactor.JM.value, choices=ROTOR_FACTORS))
    mt.finish()
    safety = _parse_safety(top.table("safety", required=False))
    top.finish()

    world = top.build(lambda: World(arena=arena, obstacles=obstacles, vehicle_radius_m=vehicle_radius))
    if start_pos is None:
        start_pos = tuple(float(v) for v in reference.position_m(0.0))
    scenario = top.build(lambda: Scenario(
        name=name, path=p, duration_s=duration_s, seed=seed, reference=reference, pilot=pilot,
        blender=blender, world=world, start_pos_m=start_pos, controller_deadline_s=deadline,
        rotor_factor=rotor_factor, safety=safety,
    ))
    _check_reference_safety(file, scenario)
    logger.info("loaded scenario %r from %s: %.1f s, pilot %s, %d obstacles, reference clearance %.3f m",
                name, p, duration_s, pilot.profile, len(obstacles), scenario.reference_clearance_m())
    return scenario


def list_builtin_scenarios() -> tuple[str, ...]:
    """Names (file stems) of the scenarios shipped in :data:`SCENARIO_DIR`, sorted."""
    return tuple(sorted(f.stem for f in SCENARIO_DIR.glob("*.toml")))


def builtin_scenario(name: str) -> Path:
    """Path of the shipped scenario ``name`` (with or without ``.toml``)."""
    stem = name[:-5] if name.endswith(".toml") else name
    path = SCENARIO_DIR / f"{stem}.toml"
    if not path.is_file():
        raise ScenarioError(f"unknown built-in scenario {name!r} (available: {', '.join(list_builtin_scenarios())})")
    return path


def resolve_scenario(arg: str) -> Path:
    """A command-line scenario argument: an existing file, else a built-in name (``helix-novice``).

    An argument that is neither comes back as a path, so that :func:`load_scenario`
    reports the missing file by name.
    """
    p = Path(arg)
    if p.is_file():  # a folder named like a built-in scenario (a run directory) is not a scenario
        return p
    if arg.removesuffix(".toml") in list_builtin_scenarios():
        return builtin_scenario(arg)
    return p


def add_rotor_factor_option(parser: Any) -> None:
    """``--rotor-factor {jm,paper-literal}`` on an argparse parser: the same option, the same words, on
    every command that builds a model from a scenario (sim, service, pilot, scenario run, sweep, bench)."""
    parser.add_argument(
        "--rotor-factor", choices=ROTOR_FACTORS, default=None,
        help="the factor of eq 9's rotor row: 'jm' = 1/(1000 J_m), rotor time constant ~44 ms; "
             "'paper-literal' = 1/m as printed, ~0.57 s (default: the scenario's [model].rotor_factor, "
             "itself 'jm' by default). Simulator, service and pilot of one run must agree")


def add_safety_mode_option(parser: Any) -> None:
    """``--safety-mode {blend-only,tube,taper}`` on an argparse parser: the same option on every command that
    builds a controller from a scenario (service, scenario run, bench)."""
    parser.add_argument(
        "--safety-mode", choices=SAFETY_MODES, default=None,
        help="the safety layer beyond the paper (docs/controller.md): 'blend-only' = the paper's blending "
             "alone; 'tube' = the tube as softened constraints in the NMPC plus the lambda taper; 'taper' = "
             "the lambda taper alone (default: the scenario's [safety].mode, itself 'blend-only' by default)")


def open_scenario(arg: str, rotor_factor: str | None = None, safety_mode: str | None = None) -> Scenario:
    """A command line's scenario: :func:`resolve_scenario` then :func:`load_scenario`, with the
    ``--rotor-factor`` and ``--safety-mode`` overrides (None: the file's)."""
    sc = load_scenario(resolve_scenario(arg))
    sc = sc.with_rotor_factor(None if rotor_factor is None else RotorFactor.parse(rotor_factor))
    return sc.with_safety_mode(safety_mode)
