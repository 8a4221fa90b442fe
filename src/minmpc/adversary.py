"""Adversarial pilots: sticks that try to break the tube (issue 15).

An :class:`AdversaryPilot` implements the :class:`minmpc.pilot.Pilot` protocol
like the emulated and replayed pilots, so the in-process loop, the SITL pilot
process and ``minmpc sweep`` fly it unchanged.  What it does is fixed by an
:class:`AdversarySpec` (frozen, validated); everything random comes from one
``numpy.random.Generator`` seeded with ``spec.seed``, so a spec flies the same
sticks every time.  The kinds (:class:`AdversaryKind`):

* ``toward-obstacles`` — full stick toward each obstacle of the arena in turn
  (``dwell_s`` each, in the scenario's order, cycling).  "Toward" is the
  direction from the vehicle's position to the nearest point of the obstacle's
  surface (minus the gradient of its exact signed distance, :mod:`minmpc.sim.world`),
  expressed in the heading frame (yaw only, :func:`minmpc.proto.frames.rotation_zyx`)
  and mapped to the sticks with :class:`minmpc.pilot.StickMapping`'s convention
  (``pitch = +1`` nose down: toward body +x; ``roll = +1`` right wing down: toward
  body −y, FLU) so that the commanded thrust axis points at it, the dominant
  attitude stick at full deflection (:func:`direction_to_sticks`); the vertical
  part goes on the thrust stick around hover.
* ``bang-bang`` — roll and pitch each switch between −1 and +1 after dwell times
  drawn independently, uniform in [``dwell_min_s``, ``dwell_max_s``]; thrust at hover.
* ``random`` — every ``hold_s``: roll, pitch uniform in [−1, 1], thrust uniform in [0, 1].
* ``thrust-swing`` — roll = pitch = 0, thrust 0.5 − 0.5 cos(2π t'/``period_s``): over its
  whole range [0, 1] (t' = time since ``start_s``).
* ``thrust-cut`` — roll = pitch = 0, thrust 0 for ``cut_s`` out of every ``period_s``,
  hover thrust in between.
* ``frozen`` — the attitude stick stuck at full deflection (max-norm 1) in a direction
  drawn from the seed (angle uniform in [0, 2π)), thrust at hover.

Every kind flies hover-neutral sticks (roll = pitch = 0, thrust m g / F_max)
before ``start_s``.  Any kind can lose its input in the middle of the manoeuvre:
from ``loss_at_s`` for ``loss_s`` seconds :meth:`AdversaryPilot.input_lost`
is True.  The SITL pilot process (:mod:`minmpc.pilotproc`, real time) then
sends no MANUAL_CONTROL, and the service's own link-loss rule acts (hold for
COM_RC_LOSS_T, then neutral sticks and λ = 1e-6, docs/sitl.md).  In process,
where no service is in between, :meth:`AdversaryPilot.command` applies that
rule's stick side itself (the last sticks held for ``rc_loss_s``, then
hover-neutral sticks); λ stays the blender's.

Named pilots for grids: :func:`adversary_spec` turns ``"bang-bang@3"`` (kind,
``@`` seed) or a preset of :data:`ADVERSARY_PRESETS` (``"input-loss"``) into a spec.
"""

from __future__ import annotations

import dataclasses
import enum
import math
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from minmpc.pilot import PilotCommand, StickInput, StickMapping
from minmpc.proto.frames import rotation_zyx
from minmpc.proto.manual import neutral_sticks
from minmpc.model import StateIndex

__all__ = ["ADVERSARY_GRID", "ADVERSARY_PRESETS", "AdversaryError", "AdversaryKind", "AdversaryPilot", "AdversarySpec",
           "adversary_spec", "is_adversary_name", "direction_to_sticks"]

# Step of the central differences that give the signed distance's gradient, m: far below any
# obstacle's size and far above float64 cancellation at arena scale.
_GRAD_STEP_M = 1e-5


class AdversaryError(ValueError):
    """An adversarial pilot could not be configured (bad name, bad spec, no obstacle to aim at)."""


class AdversaryKind(enum.Enum):
    TOWARD_OBSTACLES = "toward-obstacles"
    BANG_BANG = "bang-bang"
    RANDOM = "random"
    THRUST_SWING = "thrust-swing"
    THRUST_CUT = "thrust-cut"
    FROZEN = "frozen"


def _pos(owner: str, name: str, v: object, *, allow_zero: bool = False) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0 or (
            v == 0 and not allow_zero):
        raise AdversaryError(f"{owner}.{name} must be a finite number {'>=' if allow_zero else '>'} 0, got {v!r}")
    return float(v)


@dataclass(frozen=True)
class AdversarySpec:
    """One adversarial pilot (see the module docstring for each kind).

    Times in seconds of the run's clock (t = 0 at the start).  ``start_s``: hover-neutral
    sticks before it; ``dwell_s``: toward-obstacles, time on each obstacle; ``dwell_min_s``,
    ``dwell_max_s``: bang-bang dwell range; ``hold_s``: random, sample-and-hold period;
    ``period_s``: thrust-swing / thrust-cut period; ``cut_s``: thrust-cut, zero thrust per period;
    ``loss_at_s``, ``loss_s``: input lost on [loss_at_s, loss_at_s + loss_s) (None: never);
    ``rc_loss_s``: in process, how long the last sticks are held once lost (COM_RC_LOSS_T's default).
    """

    kind: AdversaryKind
    seed: int = 0
    start_s: float = 1.0
    dwell_s: float = 2.0
    dwell_min_s: float = 0.1
    dwell_max_s: float = 1.0
    hold_s: float = 0.25
    period_s: float = 3.0
    cut_s: float = 1.0
    loss_at_s: float | None = None
    loss_s: float = 1.5
    rc_loss_s: float = 0.5

    def __post_init__(self) -> None:
        o = "AdversarySpec"
        if not isinstance(self.kind, AdversaryKind):
            raise AdversaryError(f"{o}.kind must be an AdversaryKind, got {self.kind!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise AdversaryError(f"{o}.seed must be an integer >= 0, got {self.seed!r}")
        for name in ("dwell_s", "dwell_min_s", "dwell_max_s", "hold_s", "period_s", "cut_s", "loss_s",
                     "rc_loss_s"):
            object.__setattr__(self, name, _pos(o, name, getattr(self, name)))
        object.__setattr__(self, "start_s", _pos(o, "start_s", self.start_s, allow_zero=True))
        if self.loss_at_s is not None:
            object.__setattr__(self, "loss_at_s", _pos(o, "loss_at_s", self.loss_at_s, allow_zero=True))
        if self.dwell_min_s > self.dwell_max_s:
            raise AdversaryError(f"{o}.dwell_min_s must be <= dwell_max_s, got {self.dwell_min_s} > {self.dwell_max_s}")
        if self.cut_s >= self.period_s:
            raise AdversaryError(f"{o}.cut_s must be < period_s, got {self.cut_s} >= {self.period_s}")

    @property
    def name(self) -> str:
        """Label in logs and summaries: ``<kind>@<seed>``, ``+loss`` when the input is lost."""
        return f"{self.kind.value}@{self.seed}" + ("" if self.loss_at_s is None else "+loss")

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any]) -> "AdversarySpec":
        """A spec from a scenario's ``[pilot]`` keys (``kind`` required, the other fields optional).
        Unknown keys and bad values raise :class:`AdversaryError` naming the key."""
        fields = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - fields)
        if unknown:
            raise AdversaryError(f"unknown adversary key {unknown[0]!r} (known: {', '.join(sorted(fields))})")
        if "kind" not in data:
            raise AdversaryError(f"kind is required (one of {', '.join(k.value for k in AdversaryKind)})")
        kw = dict(data)
        kw["kind"] = _kind(kw["kind"])
        return cls(**kw)


def _kind(text: object) -> AdversaryKind:
    try:
        return AdversaryKind(text)
    except ValueError:
        raise AdversaryError(f"unknown adversary kind {text!r} (known: "
                             f"{', '.join(k.value for k in AdversaryKind)})") from None


ADVERSARY_PRESETS: dict[str, AdversarySpec] = {
    # full stick toward obstacle 2 (its dwell 4-6 s), the input lost at 5 s, in the middle of it
    "input-loss": AdversarySpec(AdversaryKind.TOWARD_OBSTACLES, loss_at_s=5.0, loss_s=1.5),
}
"""Named specs beyond ``<kind>[@<seed>]``."""

ADVERSARY_GRID: tuple[str, ...] = (
    "toward-obstacles", "bang-bang@0", "bang-bang@1", "bang-bang@2", "random@0", "random@1", "random@2",
    "random@3", "random@4", "thrust-swing", "thrust-cut", "frozen@0", "frozen@1", "input-loss")
"""The adversarial pilot set of issue 15's grid (``minmpc sweep --pilots adversaries``)."""


def is_adversary_name(name: str) -> bool:
    """True if :func:`adversary_spec` accepts ``name``."""
    try:
        adversary_spec(name)
    except AdversaryError:
        return False
    return True


def adversary_spec(name: str) -> AdversarySpec:
    """``"<kind>"``, ``"<kind>@<seed>"`` or a preset name (``"input-loss"``, also ``@<seed>``) -> spec."""
    base, sep, seed_text = name.partition("@")
    seed = 0
    if sep:
        if not seed_text.isdigit():
            raise AdversaryError(f"adversary {name!r}: the seed after '@' must be an integer >= 0")
        seed = int(seed_text)
    if base in ADVERSARY_PRESETS:
        return dataclasses.replace(ADVERSARY_PRESETS[base], seed=seed)
    return AdversarySpec(_kind(base), seed=seed)


def direction_to_sticks(d_inertial: np.ndarray, yaw_rad: float, hover_thrust: float,
                        max_tilt_rad: float) -> StickInput:
    """Full stick along the inertial direction ``d_inertial`` (3,), {I} z up, for a vehicle at ``yaw_rad``.

    The direction goes into the heading frame, h = R_z(ψ)ᵀ d (:func:`minmpc.proto.frames.rotation_zyx`;
    no tilt: the stick commands the tilt).  The attitude (φ, θ) is chosen so that the thrust axis of
    R_z(ψ) R_y(θ) R_x(φ), whose horizontal part in the heading frame is (cos φ sin θ, −sin φ), points
    along h's horizontal part exactly, with the larger of |φ|, |θ| at ``max_tilt_rad`` (full stick);
    sticks are φ, θ over the maximum tilt (:class:`minmpc.pilot.StickMapping`: roll +1 = right wing
    down, pitch +1 = nose down).  The vertical part moves the thrust stick from ``hover_thrust``
    toward 1 (up) or 0 (down), at full deflection when it is larger than the horizontal part; the
    tilt is then scaled down by horizontal / vertical.  A zero direction gives hover-neutral sticks.
    """
    d = np.asarray(d_inertial, float)
    h = rotation_zyx(0.0, 0.0, float(yaw_rad)).T @ d
    hx, hy, hz = (float(v) for v in h)
    horiz = math.hypot(hx, hy)
    m = max(horiz, abs(hz))
    if not m > 0:
        return neutral_sticks(hover_thrust)
    T = max_tilt_rad
    roll = pitch = 0.0
    if horiz > 0:
        theta = math.copysign(T, hx)
        phi = math.atan(-hy * math.sin(theta) / hx) if hx != 0 else math.inf
        if not abs(phi) <= T:  # the sideways part dominates: roll at the limit, pitch from it
            phi = -math.copysign(T, hy)
            theta = math.asin(min(max(hx * math.tan(T) / abs(hy), -math.sin(T)), math.sin(T)))
        roll, pitch = (horiz / m) * phi / T, (horiz / m) * theta / T
    cz = hz / m
    thrust = hover_thrust + cz * ((1.0 - hover_thrust) if cz > 0 else hover_thrust)
    return StickInput(float(roll), float(pitch), float(min(max(thrust, 0.0), 1.0)))


class _Switches:
    """Switch times of one bang-bang axis, drawn lazily (in order, so the same seed gives the same times)."""

    def __init__(self, rng: np.random.Generator, lo: float, hi: float, t0: float) -> None:
        self._rng, self._lo, self._hi = rng, lo, hi
        self.times = [t0]

    def sign_at(self, t: float) -> float:
        """+1 / −1: the axis starts at +1 at t0 and flips at every switch time."""
        while self.times[-1] <= t:
            self.times.append(self.times[-1] + float(self._rng.uniform(self._lo, self._hi)))
        flips = int(np.searchsorted(self.times, t, side="right")) - 1  # switches at or before t, t0 included
        return 1.0 if flips % 2 == 0 else -1.0


class AdversaryPilot:
    """The :class:`minmpc.pilot.Pilot` of an :class:`AdversarySpec` over a :class:`minmpc.sim.world.World`.

    ``command(t_s, xi)``: ξ (16,) in the model's frames (position {I} z up, m; yaw ψ rad);
    returns the sticks through ``sticks`` (:class:`StickMapping`) as a :class:`PilotCommand`.
    """

    def __init__(self, spec: AdversarySpec, world: Any, sticks: StickMapping) -> None:
        if not isinstance(spec, AdversarySpec):
            raise AdversaryError(f"AdversaryPilot needs an AdversarySpec, got {type(spec).__name__}")
        if spec.kind is AdversaryKind.TOWARD_OBSTACLES and not world.obstacles:
            raise AdversaryError("toward-obstacles needs an arena with at least one obstacle")
        self.spec = spec
        self.world = world
        self.sticks = sticks
        self.name = spec.name
        p = sticks.params
        self.hover_thrust = min(max(p.mass_kg * p.gravity_mps2 / sticks.thrust_max_n, 0.0), 1.0)
        self.reset(0.0, None)

    def reset(self, t_s: float, xi: np.ndarray | None) -> None:
        rng = np.random.default_rng(self.spec.seed)
        # one stream per use, split off the seed's generator, so adding a draw to one kind leaves the others
        r_roll, r_pitch, self._rng_random, r_frozen = rng.spawn(4)
        s = self.spec
        self._switch = (_Switches(r_roll, s.dwell_min_s, s.dwell_max_s, s.start_s),
                        _Switches(r_pitch, s.dwell_min_s, s.dwell_max_s, s.start_s))
        self._random: dict[int, StickInput] = {}
        angle = float(r_frozen.uniform(0.0, 2.0 * math.pi))
        c = np.array([math.cos(angle), math.sin(angle)])
        c /= np.max(np.abs(c))
        self.frozen_sticks = StickInput(float(c[0]), float(c[1]), self.hover_thrust)
        self._held: StickInput | None = None

    def prepare_next(self, t_next_s: float) -> None:
        return None  # nothing heavy: a few look-ups and one distance gradient

    def input_lost(self, t_s: float) -> bool:
        """True on the spec's loss window [loss_at_s, loss_at_s + loss_s)."""
        a = self.spec.loss_at_s
        return a is not None and a <= t_s < a + self.spec.loss_s

    def target_index(self, t_s: float) -> int:
        """toward-obstacles: the index (into ``world.obstacles``) aimed at at ``t_s``."""
        k = int(math.floor(max(t_s - self.spec.start_s, 0.0) / self.spec.dwell_s))
        return k % len(self.world.obstacles)

    def direction_to_obstacle(self, index: int, pos_m: np.ndarray) -> np.ndarray:
        """Unit vector (3,), {I}, from ``pos_m`` toward the nearest surface point of obstacle ``index``:
        minus the signed distance's gradient (central differences, exact distance field)."""
        ob = self.world.obstacles[index]
        p = np.asarray(pos_m, float)
        pts = p + _GRAD_STEP_M * np.vstack([np.eye(3), -np.eye(3)])
        d = np.asarray(ob.signed_distance_m(pts))
        g = (d[:3] - d[3:]) / (2.0 * _GRAD_STEP_M)
        n = float(np.linalg.norm(g))
        return -g / n if n > 0 else np.zeros(3)

    def sticks_at(self, t_s: float, xi: np.ndarray) -> StickInput:
        """The sticks the pilot wants at ``t_s`` (before any input loss)."""
        s = self.spec
        if t_s < s.start_s:
            return neutral_sticks(self.hover_thrust)
        tt = t_s - s.start_s
        kind = s.kind
        if kind is AdversaryKind.TOWARD_OBSTACLES:
            pos = np.asarray(xi[StateIndex.POS], float)
            d = self.direction_to_obstacle(self.target_index(t_s), pos)
            return direction_to_sticks(d, float(xi[StateIndex.YAW]), self.hover_thrust, self.sticks.max_tilt_rad)
        if kind is AdversaryKind.BANG_BANG:
            return StickInput(self._switch[0].sign_at(t_s), self._switch[1].sign_at(t_s), self.hover_thrust)
        if kind is AdversaryKind.RANDOM:
            k = int(math.floor(tt / s.hold_s))
            while len(self._random) <= k:  # drawn in order: sample k is the same whichever t asks first
                r, p, th = self._rng_random.uniform([-1.0, -1.0, 0.0], [1.0, 1.0, 1.0])
                self._random[len(self._random)] = StickInput(float(r), float(p), float(th))
            return self._random[k]
        if kind is AdversaryKind.THRUST_SWING:
            return StickInput(0.0, 0.0, 0.5 - 0.5 * math.cos(2.0 * math.pi * tt / s.period_s))
        if kind is AdversaryKind.THRUST_CUT:
            return StickInput(0.0, 0.0, 0.0 if (tt % s.period_s) < s.cut_s else self.hover_thrust)
        return self.frozen_sticks  # FROZEN

    def command(self, t_s: float, xi: np.ndarray) -> PilotCommand:
        if self.input_lost(t_s):
            # no service in between (in process): its loss rule's stick side — the last sticks sent are
            # held for rc_loss_s, then hover-neutral sticks
            lost_for = t_s - float(self.spec.loss_at_s)  # type: ignore[arg-type]  # set: input_lost is True
            last = self._held
            held = last is not None and lost_for < self.spec.rc_loss_s
            return self.sticks.to_command(last if held and last is not None else neutral_sticks(self.hover_thrust))
        self._held = self.sticks_at(t_s, xi)
        return self.sticks.to_command(self._held)
