"""The safety layer beyond the paper's blending: its one setting and the tube's linearized rows.

The paper keeps the vehicle in the working-condition ball B = {p : ‖p − pʳ‖ ≤ r}
only through the PH blender (eqs 5-8): the pilot's weight λ shrinks as the
previous plan nears the boundary, but never to 0 (Table II: λ = 0.149 at the
edge), and nothing in Problem 1 forbids leaving B.  :class:`SafetySettings`
selects what is added (``mode``, :class:`SafetyMode`):

* ``blend-only`` — the paper: the blending alone (the reproduction uses it;
  nothing below runs, the controller is bit for bit the paper-faithful one);
* ``tube`` — the ball as a constraint of the NMPC, linearized in the
  preparation phase as three rows per stage (:func:`tube_halfspaces`), plus
  the λ taper of :func:`minmpc.service.blender.edge_taper`;
* ``taper`` — the λ taper alone (no constraint).

Beside the mode, ``pilot_lookahead`` (:class:`PilotLookahead`) says what the
NMPC assumes the pilot does over its horizon: ``hold`` (the paper's
Assumption 1, the default: νʳ held constant) or ``extrapolate`` (the input's
recent rate carried on, :mod:`minmpc.service.lookahead`), so that eq 5's
prediction, and with it λ, sees where a moving stick is going.

The linearization: with p̂_i the previous plan's position at stage i
(shifted, the same prediction eq 5 reads) and pʳ_i the reference, the first
row is the first-order expansion of ‖p_i − pʳ_i‖ at p̂_i, along

    n_i = (p̂_i − pʳ_i) / ‖p̂_i − pʳ_i‖,

exact along n_i and blind sideways (the norm is convex: its linearization
underestimates it, the half-space contains the ball, and a plan can leave the
ball along it).  So two more rows bound the sideways components, along e1_i
and e2_i completing the frame: |n_i'd| ≤ a, |e_j'd| ≤ ℓ for d = p_i − pʳ_i,
a = ``radial_fraction`` · r_c, ℓ = r_c √((1 − radial_fraction²)/2),
r_c = ``tube_radius_fraction`` · r.  The box's corners lie on the sphere of
radius r_c: every point the rows admit is inside that ball (an inner
approximation).  The rows are posed only on steps where some stage's
predicted deviation exceeds ``activation_fraction`` · r (steps far from the
boundary stay on the Riccati fast path), and then on every ``row_stride``-th
stage and the last (stage 0 is the measured state): rows on consecutive stages
are state constraints of high relative degree (torque → rotor speed → attitude
→ position) whose multipliers alternate in sign along an active arc, which the
active-set method cannot settle; ten stages (0.15 s) apart they are nearly
independent.  docs/controller.md has the softening, the stride and what is
guaranteed.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np

__all__ = ["PILOT_LOOKAHEADS", "SAFETY_MODES", "TUBE_ROWS_PER_STAGE", "PilotLookahead", "SafetyMode", "SafetySettings",
           "TubeRows", "tube_halfspaces"]

_NO_DIRECTION_M = 1e-9
"""A predicted deviation this small has no direction to linearize along: that stage gets no row, m."""


class SafetyMode(enum.Enum):
    """What keeps the vehicle in B besides the blending (module docstring)."""

    BLEND_ONLY = "blend-only"
    TUBE = "tube"
    TAPER = "taper"

    @property
    def tube_rows(self) -> bool:
        """The NMPC carries the tube's half-space rows."""
        return self is SafetyMode.TUBE

    @property
    def taper(self) -> bool:
        """λ is tapered to 0 as d_max reaches r (:func:`minmpc.service.blender.edge_taper`)."""
        return self in (SafetyMode.TUBE, SafetyMode.TAPER)


SAFETY_MODES: tuple[str, ...] = tuple(m.value for m in SafetyMode)


class PilotLookahead(enum.Enum):
    """What the NMPC assumes the pilot's νʳ does over its horizon (module docstring)."""

    HOLD = "hold"
    EXTRAPOLATE = "extrapolate"


PILOT_LOOKAHEADS: tuple[str, ...] = tuple(m.value for m in PilotLookahead)


@dataclass(frozen=True)
class SafetySettings:
    """The safety layer's one setting (``[safety]`` in a scenario; ``OcpSettings.safety``).

    ``mode`` a :class:`SafetyMode` or its name (``"blend-only"`` default,
    ``"tube"``, ``"taper"``); ``tube_radius_fraction`` r_c / r in (0, 1], the
    radius the rows ask for, inside r to leave room for the linearization and
    the model mismatch (default 0.9); ``activation_fraction`` in [0, 1): a stage
    gets a row when its predicted deviation exceeds this fraction of r
    (default 0.6); ``taper_start_fraction`` in [0, 1): the λ taper starts at
    d_max = this fraction of r and reaches 0 at r (default 0.6); ``radial_fraction``
    in (0, 1): a / r_c, the rows' half-width along the linearization's direction
    (the sideways ones follow, module docstring; default 0.8); ``slack_weight``
    ≥ 0: the rows' exact L1 penalty in the compiled QP solver, scaled cost per
    metre of violation (default 1e4: measured, above a binding row's multiplier
    in the flights of docs/controller.md, so a feasible QP keeps its rows hard);
    0 makes the rows hard and relaxes them to the linearized free response
    instead (:meth:`minmpc.ocp.RtiOcp.set_tube_rows`); ``tube_qp_tol`` in
    (0, 1e-3]: the KKT tolerance the compiled interior point solves a QP with
    rows to, scaled units as :attr:`minmpc.riccati.IpmSettings.tol` (which the
    box-only QPs keep; default 1e-6: measured on bounds-stick-steps, 8.9
    iterations and 15 of 971 QPs ending in a breakdown against 9.8 and 112 at
    1e-8, the flight the same to 1 mm, docs/controller.md); ``tube_rows_rho`` > 0
    the penalty by which the compiled active-set method holds a tube row it
    has in its working set (scaled units, as
    :attr:`minmpc.riccati.IpmSettings.active_set_rho`, which the boxes keep at
    1e6; default 1e8: each of its vector solves meets a held row about 100x
    closer than at 1e6, and its rounding floor, ~1e-8, lies under
    ``tube_qp_tol``; measured on bounds-stick-steps, docs/performance.md);
    ``row_stride`` an
    integer >= 1: the rows go on stages row_stride, 2 row_stride, ... and N
    (default 10, measured: docs/controller.md; 1 is every stage);
    ``pilot_lookahead`` a :class:`PilotLookahead` or its name (``"hold"``
    default, the paper; ``"extrapolate"``); with ``extrapolate``,
    ``lookahead_rate_filter_s`` > 0 the time constant of the first-order filter
    on the input's step-to-step rate (s, default 0.5) and
    ``lookahead_extrapolate_s`` > 0 how far ahead that rate is carried on,
    the input held after it (s, default 0.5; :mod:`minmpc.service.lookahead`).
    The defaults are the measured setting that took least from the gentle
    pilots; no setting measured is better than ``hold`` (docs/controller.md).
    """

    mode: SafetyMode | str = SafetyMode.BLEND_ONLY
    tube_radius_fraction: float = 0.9
    activation_fraction: float = 0.6
    taper_start_fraction: float = 0.6
    radial_fraction: float = 0.8
    slack_weight: float = 1e4
    tube_qp_tol: float = 1e-6
    tube_rows_rho: float = 1e8
    row_stride: int = 10
    pilot_lookahead: PilotLookahead | str = PilotLookahead.HOLD
    lookahead_rate_filter_s: float = 0.5
    lookahead_extrapolate_s: float = 0.5

    def __post_init__(self) -> None:
        for name, kind in (("mode", SafetyMode), ("pilot_lookahead", PilotLookahead)):
            v = getattr(self, name)  # the enum, or its name
            names = tuple(m.value for m in kind)
            if isinstance(v, str) and v in names:
                object.__setattr__(self, name, kind(v))
            elif not isinstance(v, kind):
                raise ValueError(f"SafetySettings.{name} must be one of {', '.join(names)}, got {v!r}")
        for name in ("lookahead_rate_filter_s", "lookahead_extrapolate_s"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"SafetySettings.{name} must be a positive number of seconds, got {v!r}")
        _check_fraction(self, "tube_radius_fraction", False, 1.0, True)
        _check_fraction(self, "activation_fraction", True, 1.0, False)
        _check_fraction(self, "taper_start_fraction", True, 1.0, False)
        _check_fraction(self, "radial_fraction", False, 1.0, False)
        _check_finite(self, "slack_weight", True)
        _check_finite(self, "tube_rows_rho", False)
        k = self.row_stride
        if isinstance(k, bool) or not isinstance(k, int) or k < 1:
            raise ValueError(f"SafetySettings.row_stride must be an integer >= 1, got {k!r}")
        t = self.tube_qp_tol
        if isinstance(t, bool) or not isinstance(t, (int, float)) or not (math.isfinite(t) and 0.0 < t <= 1e-3):
            raise ValueError(f"SafetySettings.tube_qp_tol must lie in (0, 1e-3], got {t!r}")
        if self.activation_fraction >= self.tube_radius_fraction:
            raise ValueError(f"SafetySettings.activation_fraction ({self.activation_fraction!r}) must be below "
                             f"tube_radius_fraction ({self.tube_radius_fraction!r}): a row must be posed before "
                             f"the prediction reaches the radius it asks for")


def _check_fraction(s: SafetySettings, name: str, lo_closed: bool, hi: float, hi_closed: bool) -> None:
    """A ValueError naming ``name`` unless the field is a number in the interval from 0 to ``hi``."""
    v = getattr(s, name)
    ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
    ok = ok and (v >= 0.0 if lo_closed else v > 0.0) and (v <= hi if hi_closed else v < hi)
    if not ok:
        rng = f"{'[' if lo_closed else '('}0, {hi:g}{']' if hi_closed else ')'}"
        raise ValueError(f"SafetySettings.{name} must lie in {rng}, got {v!r}")


def _check_finite(s: SafetySettings, name: str, zero_ok: bool) -> None:
    """A ValueError naming ``name`` unless the field is a finite number >= 0 (``zero_ok``) or > 0."""
    v = getattr(s, name)
    ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
    if not (ok and (v >= 0.0 if zero_ok else v > 0.0)):
        raise ValueError(f"SafetySettings.{name} must be a finite number {'>=' if zero_ok else '>'} 0, got {v!r}")


TUBE_ROWS_PER_STAGE = 3
"""Rows per stage: |e_j'(p_i − pʳ_i)| ≤ r_c along the stage's frame (n_i, e1_i, e2_i)."""


@dataclass(frozen=True)
class TubeRows:
    """The tube's rows for one step: |e_ij'(p_i − pʳ_i)| ≤ ``radius_m`` for j = 0, 1, 2 on ``stages``.

    ``frame`` (N+1, 3, 3): row j of ``frame[i]`` is e_ij in {I}, e_i0 = n_i the linearization's
    direction, e_i1 and e_i2 completing a right-handed orthonormal frame (zero where no row is
    posed); ``ref_pos_m`` (N+1, 3) pʳ_i; ``stages`` (M,) the stages with rows (ascending, ≥ 1);
    ``radius_m`` r_c.  Row 0's upper side is the ball's linearization; rows 1 and 2 bound the
    plan's sideways motion, where the half-space alone would let it go anywhere (a box of half-width
    r_c in the frame: it contains the ball, its corners √3 r_c out).
    """

    frame: np.ndarray
    ref_pos_m: np.ndarray
    stages: np.ndarray
    radius_m: float
    radial_fraction: float = 1.0

    @property
    def half_width_m(self) -> np.ndarray:
        """(a, ℓ, ℓ) m: |n'd| ≤ a = ``radial_fraction`` · r_c, |e_j'd| ≤ ℓ = r_c √((1 − radial_fraction²) / 2),
        so that every corner (±a, ±ℓ, ±ℓ) lies on the sphere of radius r_c."""
        a = self.radial_fraction * self.radius_m
        lat = self.radius_m * math.sqrt(max(1.0 - self.radial_fraction ** 2, 0.0) / 2.0)
        return np.array([a, lat, lat])

    @property
    def active(self) -> bool:
        return self.stages.size > 0

    @property
    def normal(self) -> np.ndarray:
        """n_i (N+1, 3), the linearization's directions."""
        return self.frame[:, 0, :]

    def deviation_m(self, pos_m: np.ndarray) -> np.ndarray:
        """e_ij'(p_i − pʳ_i) of positions ``pos_m`` (N+1, 3) on the rows' stages, (M, 3) m."""
        s = self.stages
        return np.einsum("ijk,ik->ij", self.frame[s], np.asarray(pos_m, float)[s] - self.ref_pos_m[s])


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise a × b of (M, 3) arrays (np.cross's axis handling costs ~15 µs a call at this size)."""
    return np.stack([a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1], a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2],
                     a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]], axis=1)


def tube_halfspaces(pred_pos_m: np.ndarray, ref_pos_m: np.ndarray, radius_m: float,
                    settings: SafetySettings) -> TubeRows:
    """The linearized tube rows (module docstring) from the previous plan's positions.

    ``pred_pos_m`` (N+1, 3) p̂_i, the shifted previous solution (row i at t_{k+i}); ``ref_pos_m``
    (N+1, 3) pʳ_i; ``radius_m`` r of the blender (m, > 0).  When some stage i ≥ 1 has
    ‖p̂_i − pʳ_i‖ > ``settings.activation_fraction`` · r, rows on the stages ``settings.row_stride``,
    2 ``row_stride``, ... and N, asking for ``settings.tube_radius_fraction`` · r.
    """
    pred = np.asarray(pred_pos_m, float)
    ref = np.asarray(ref_pos_m, float)
    if pred.ndim != 2 or pred.shape[1] != 3 or pred.shape != ref.shape:
        raise ValueError(f"tube_halfspaces: pred_pos_m and ref_pos_m must both be (N+1, 3), got {pred.shape} "
                         f"and {ref.shape}")
    dev = pred - ref
    dist = np.sqrt(np.einsum("ij,ij->i", dev, dev))  # (a step's prep: einsum, not linalg.norm, at 51 rows)
    if not math.isfinite(float(dist.sum())):  # (a NaN or Inf anywhere in either, at one reduction's cost)
        raise ValueError("tube_halfspaces: positions must be finite")
    if not (math.isfinite(radius_m) and radius_m > 0):
        raise ValueError(f"tube_halfspaces: radius_m must be > 0, got {radius_m!r}")
    on = np.zeros(dist.shape, bool)
    if float(dist[1:].max()) > settings.activation_fraction * radius_m:
        # along the whole horizon then: rows only where the previous plan came near would leave the
        # others free to swing out in this plan (and the next step would find them out, beyond help)
        on[settings.row_stride::settings.row_stride] = True
        on[-1] = True
        on &= dist > _NO_DIRECTION_M
    on[0] = False  # stage 0 is the measured state: nothing left to constrain
    stages = np.flatnonzero(on)
    frame = np.zeros((dev.shape[0], 3, 3))
    n = dev[stages] / dist[stages, None]
    # e1 ⟂ n from the axis n is least aligned with (never parallel), e2 = n × e1
    axis = np.eye(3)[np.argmin(np.abs(n), axis=1)]
    e1 = _cross(n, axis)
    e1 /= np.sqrt(np.einsum("ij,ij->i", e1, e1))[:, None]
    frame[stages, 0] = n
    frame[stages, 1] = e1
    frame[stages, 2] = _cross(n, e1)
    return TubeRows(frame=frame, ref_pos_m=ref.copy(), stages=stages,
                    radius_m=settings.tube_radius_fraction * radius_m, radial_fraction=settings.radial_fraction)
