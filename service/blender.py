"""Predicted-healthiness (PH) blender: the blending mechanism of Section III.D (eqs 5-8).

At sampling instant t_k the blender reads the task-variable (position) prediction
of the previous NMPC solution and the current reference, and returns the PH index
λ_k ∈ (0, 1) that weighs the human cost (λ) against the robot cost (1 − λ) in
Problem 1:

* eq 5  ``d_res = max_{i=0..N_b} ‖η_{i|k-1} − η^r_{i|k}‖``  (largest residual, m);
* eq 6  ``d_max = min(d_res, r)``                            (capped at the ball radius);
* eq 7  ``d_sat = μ1 r / (1 + ζ exp(−θ2 (d_max − μ2 r)))^{1/ζ}``  (Richards curve, m);
* eq 8  ``λ = sqrt(r² − d_sat²) / r``.

Numerics. With the Table II shape parameter ζ = 1e-13 the literal form of eq 7
is useless in double precision: ``1 + ζ e`` keeps only ~3 significant digits of
``ζ e`` and the power ``1/ζ = 1e13`` then amplifies that rounding into a
relative error of ~1e-3 in d_sat. We evaluate instead

    d_sat = μ1 r · exp(−y),   y = log1p(ζ e^a) / ζ,   a = θ2 (μ2 r − d_max),

which is exact algebra. Even so, ``exp(−y)`` multiplies the relative error of y
by y itself (y ≈ e^a ≤ e^{θ2 μ2 r} ≈ 18 for Table II), so a plain double
evaluation reaches only ~1e-14. Where the platform has an extended ``long double``
(x86-64: 64-bit mantissa) the chain is carried out in it and rounded once to
double, which gives d_sat to about half an ulp; otherwise a double path with
error-free products for ``a`` is used (a few times 1e-15 worst case). For very
large ``a`` (only reachable with extreme θ2 or negative offsets) ``ζ e^a`` would
overflow; there ``log1p(ζ e^a)`` is evaluated as a softplus of ``log ζ + a``.

Eq 8 is evaluated as ``sqrt((r − d)(r + d)) / r`` (no cancellation in r² − d²)
and 1 − λ as ``s² / (1 + λ)`` with s = d/r, because for small residuals
λ rounds to 1 and ``1 − λ`` computed by subtraction would lose every digit
(Table II at d_max = 0 gives 1 − λ ≈ 1.3e-16).

Note: the caption of Fig. 2 says d_sat = μ2 r at d_max = 0; with the Table II
values eq 7 actually gives d_sat(0) ≈ 2.8e-9 m (μ2 r only sets where the curve
rises). This module implements eq 7 as printed.
"""

from __future__ import annotations

import logging
import math
import numbers
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike

from minmpc.layout import TUBE_RADIUS_DEFAULT_M, TUBE_RADIUS_MAX_M

__all__ = [
    "BlendResult",
    "Blender",
    "BlenderSettings",
    "edge_taper",
    "PhBlender",
    "one_minus_ph_index",
    "ph_index",
    "residual_distance",
    "richards_saturation",
]

logger = logging.getLogger(__name__)

# Extended precision pays off only if it has clearly more mantissa bits than
# double (x86-64 long double: 63, quad: 112); on platforms where long double is
# just double (MSVC, Apple arm64) we fall back to the compensated double path.
_EXTENDED_DTYPE: type[np.floating] | None = (
    np.longdouble if np.finfo(np.longdouble).nmant >= 60 else None
)


# --------------------------------------------------------------------------- settings


def _is_real(x: object) -> bool:
    # bool is an int subclass; a True radius is almost surely a caller bug.
    return isinstance(x, numbers.Real) and not isinstance(x, bool)


LAMBDA_AT_EDGE_MAX = 0.5
"""The most the PH index may leave the pilot at the tube's edge (d_max = r): there the automatic
controller must weigh at least as much as the pilot, or the blending no longer protects the working
condition.  Table II gives λ = 0.148 there; a legal-looking μ2 = 1e38 gave 1.0 (the assistance off,
6.3 % of steps outside B), which :class:`BlenderSettings` now refuses."""


@dataclass(frozen=True)
class BlenderSettings:
    """Parameters of the PH blender (Table II defaults).

    Attributes:
        radius_m: r, radius of the working-condition ball B around η^r (m), > 0.
        virtual_horizon: N_b, number of intervals of the virtual horizon (eq 5
            reads stages 0..N_b, i.e. N_b + 1 rows), integer >= 0 and <= N.
        mu1: μ1 ∈ (0, 1), upper asymptote of eq 7 as a fraction of r.
        mu2: μ2 > 0, lag-phase offset of eq 7 as a fraction of r.
        theta2: θ2 > 0, growth rate of eq 7 (1/m).
        zeta: ζ ∈ (0, 1], Richards shape parameter (1: logistic, → 0: Gompertz).
        lambda_initial: λ used before any previous solution exists (the paper
            uses 0.5 "during the first iterations"), strictly in (0, 1).
        lambda_initial_hold_steps: for how many steps after every (re)start of
            the controller λ is held at ``lambda_initial`` instead of eqs 5-8
            (:class:`minmpc.service.mistep.MiStep`), integer >= 1.  Eq 5 at step
            k reads solution k − 1, and the first solutions are not yet the
            plan: the controller starts from a guess (every stage at the start
            state, hover or the applied torques) and one RTI step per sample is
            one Gauss-Newton step.  Measured on the shipped helix-novice scenario
            (in process, no deadline, both rotor factors, at the start and at
            restarts at t = 3 s and 6 s mid-flight) as the largest distance over
            eq 5's rows 0..N_b between the RTI iterate and the NLP iterated to
            convergence at the same sample:
            step 0 would read the guess itself, off by up to 46 mm at a restart
            (the reference moves on while the guess stands still: λ 0.63
            instead of 0.999); solution 0 is off by up to 0.24 mm, solution 1
            by up to 0.055 mm, and from solution 2 on the error is at the level
            the RTI keeps in flight (≤ 0.011 mm at λ = 0.5; up to 0.009 mm in
            steady flight).  From rest at the start of a run, the easy case, the
            first three are off by 0.045, 0.008 and 0.005 mm.  The default, 3,
            holds steps 0-2 (45 ms at Δt = 15 ms): the first blended step reads
            solution 2, past the warm start's transient; a longer hold would
            only split the authority longer, with no better prediction.
        lambda_floor, lambda_ceil: clamp of the output λ. Eq 8 maps into (0, 1)
            mathematically, but in double precision λ rounds to exactly 1 for
            small residuals with many parameter choices; the controller needs a
            strictly interior value, so 0 < floor <= initial <= ceil < 1.
    """

    radius_m: float = TUBE_RADIUS_DEFAULT_M
    virtual_horizon: int = 10
    mu1: float = 0.99
    mu2: float = 0.3
    theta2: float = 55.0
    zeta: float = 1e-13
    lambda_initial: float = 0.5
    lambda_initial_hold_steps: int = 3
    lambda_floor: float = 1e-12
    lambda_ceil: float = 1.0 - 1e-12

    def __post_init__(self) -> None:
        def check(name: str, ok: bool, requirement: str) -> None:
            if not ok:
                raise ValueError(
                    f"BlenderSettings.{name} must {requirement}, got {getattr(self, name)!r}"
                )

        def finite(name: str) -> bool:
            value = getattr(self, name)
            return _is_real(value) and math.isfinite(value)

        def integer(name: str, least: int) -> bool:
            value = getattr(self, name)
            return isinstance(value, (int, np.integer)) and not isinstance(value, bool) and value >= least

        check("radius_m", finite("radius_m") and 0 < self.radius_m <= TUBE_RADIUS_MAX_M,
              f"be a finite number in (0, {TUBE_RADIUS_MAX_M:g}] m")
        check("virtual_horizon", integer("virtual_horizon", 0), "be an integer >= 0")
        check("mu1", finite("mu1") and 0.0 < self.mu1 < 1.0, "lie strictly inside (0, 1)")
        check("mu2", finite("mu2") and self.mu2 > 0, "be a finite number > 0")
        check("theta2", finite("theta2") and self.theta2 > 0, "be a finite number > 0")
        check("zeta", finite("zeta") and 0.0 < self.zeta <= 1.0, "lie in (0, 1]")
        check(
            "lambda_floor",
            finite("lambda_floor") and 0.0 < self.lambda_floor < 1.0,
            "lie strictly inside (0, 1)",
        )
        check(
            "lambda_ceil",
            finite("lambda_ceil") and self.lambda_floor <= self.lambda_ceil < 1.0,
            "lie in [lambda_floor, 1)",
        )
        check(
            "lambda_initial",
            finite("lambda_initial") and 0.0 < self.lambda_initial < 1.0,
            "lie strictly inside (0, 1)",
        )
        check(
            "lambda_initial",
            self.lambda_floor <= self.lambda_initial <= self.lambda_ceil,
            "lie in [lambda_floor, lambda_ceil]",
        )
        check("lambda_initial_hold_steps", integer("lambda_initial_hold_steps", 1), "be an integer >= 1")
        # Normalize numpy integers so that equality/hash/repr stay plain Python.
        object.__setattr__(self, "virtual_horizon", int(self.virtual_horizon))
        object.__setattr__(self, "lambda_initial_hold_steps", int(self.lambda_initial_hold_steps))
        edge = self.lambda_at_edge
        if not edge <= LAMBDA_AT_EDGE_MAX:
            raise ValueError(
                f"BlenderSettings (radius_m, mu1, mu2, theta2, zeta, lambda_floor) give lambda = {edge:.3g} at "
                f"the tube's edge (d_max = r), must be <= {LAMBDA_AT_EDGE_MAX:g}: there the automatic controller "
                f"must weigh at least as much as the pilot (Table II: 0.148)")

    @property
    def lambda_at_edge(self) -> float:
        """λ the blender (eqs 7-8 and the clamp) gives a prediction that reaches the tube's edge, d_max = r."""
        r = self.radius_m
        with np.errstate(over="ignore"):  # μ2 r ≫ r: e^a overflows to inf, d_sat to 0, λ to 1 (refused)
            d_sat = float(richards_saturation(r, r, self.mu1, self.mu2, self.theta2, self.zeta))
        return min(max(float(ph_index(d_sat, r)), self.lambda_floor), self.lambda_ceil)

    def validate_horizon(self, N: int) -> None:
        """Raise ValueError unless N_b <= N (the paper's requirement N_b ≤ N)."""
        if isinstance(N, bool) or not isinstance(N, (int, np.integer)) or N < 1:
            raise ValueError(f"prediction horizon N must be an integer >= 1, got {N!r}")
        if self.virtual_horizon > N:
            raise ValueError(
                f"BlenderSettings.virtual_horizon (N_b={self.virtual_horizon}) must not exceed "
                f"the prediction horizon N={N}"
            )


# --------------------------------------------------------------------------- eq 5


def _positions(name: str, value: ArrayLike, rows_needed: int) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name} must have shape (M, 3), got {arr.shape}")
    if arr.shape[0] < rows_needed:
        raise ValueError(
            f"{name} has {arr.shape[0]} rows but the virtual horizon needs "
            f"N_b + 1 = {rows_needed} rows"
        )
    if not np.all(np.isfinite(arr)):
        bad = int(np.flatnonzero(~np.all(np.isfinite(arr), axis=1))[0])
        raise ValueError(f"{name} contains non-finite values (first at row {bad})")
    return arr


def residual_distance(pred_pos_m: ArrayLike, ref_pos_m: ArrayLike, virtual_horizon: int) -> float:
    """Eq 5: largest position residual over the virtual horizon (m).

    Args:
        pred_pos_m: (M, 3) predicted positions η_{i|k-1} (m) of the previous
            solution, *already shifted by one stage* so that row i refers to the
            same time t_{k+i} as row i of ``ref_pos_m``. This is the time-aligned
            reading of eq 5: comparing the raw previous prediction η_{i|k-1}
            (time t_{k-1+i}) to η^r_{i|k} (time t_{k+i}) would measure a one-step
            lag of the reference rather than a deviation.
        ref_pos_m: (M', 3) reference positions η^r_{i|k} (m), row i at t_{k+i}.
        virtual_horizon: N_b >= 0; rows 0..N_b (N_b + 1 rows) are compared and
            any further rows are ignored. Both arrays need at least N_b + 1 rows
            (their lengths may differ).

    Returns:
        d_res = max_{i=0..N_b} ‖pred[i] − ref[i]‖₂ in metres.

    Raises:
        ValueError: on wrong shapes, too few rows, a bad N_b, or non-finite
            values anywhere in either array (a NaN/inf in a previous solution
            means the solver diverged; silently ignoring it could hand the human
            authority over a broken plan).
    """
    if isinstance(virtual_horizon, bool) or not isinstance(virtual_horizon, (int, np.integer)) \
            or virtual_horizon < 0:
        raise ValueError(f"virtual_horizon must be an integer >= 0, got {virtual_horizon!r}")
    rows = int(virtual_horizon) + 1
    pred = _positions("pred_pos_m", pred_pos_m, rows)
    ref = _positions("ref_pos_m", ref_pos_m, rows)
    return float(np.max(np.linalg.norm(pred[:rows] - ref[:rows], axis=1)))


# --------------------------------------------------------------------------- eq 7


def _check_curve_params(r: float, mu1: float, mu2: float, theta2: float, zeta: float) -> None:
    for name, value in (("r", r), ("mu1", mu1), ("mu2", mu2), ("theta2", theta2), ("zeta", zeta)):
        if not (_is_real(value) and math.isfinite(value)):
            raise ValueError(f"{name} must be a finite real number, got {value!r}")
    if r <= 0:
        raise ValueError(f"r must be > 0, got {r!r}")
    if not 0.0 < mu1 < 1.0:
        raise ValueError(f"mu1 must lie strictly inside (0, 1), got {mu1!r}")
    if mu2 <= 0:
        raise ValueError(f"mu2 must be > 0, got {mu2!r}")
    if theta2 <= 0:
        raise ValueError(f"theta2 must be > 0, got {theta2!r}")
    if not 0.0 < zeta <= 1.0:
        raise ValueError(f"zeta must lie in (0, 1], got {zeta!r}")


def _as_distance(name: str, value: ArrayLike) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {value!r}")
    if np.any(arr < 0):
        raise ValueError(f"{name} must be >= 0 (a distance), got {value!r}")
    return arr


def _scalar_or_array(arr: np.ndarray) -> float | np.ndarray:
    return float(arr) if arr.ndim == 0 else arr


def _richards_exponent(a: np.ndarray, zeta: float, a_lo: np.ndarray | None = None) -> np.ndarray:
    """y = log1p(ζ e^{a + a_lo}) / ζ in the dtype of ``a`` (a_lo: optional low part)."""
    dtype = a.dtype.type
    z = dtype(zeta)
    # Beyond this, e^a overflows; 1 below the limit keeps ζ e^a and the a_lo
    # correction finite as well.
    a_max = dtype(np.log(np.finfo(dtype).max)) - dtype(1)
    big = a > a_max
    with np.errstate(over="ignore", under="ignore"):
        e = np.exp(np.where(big, dtype(0), a))
        if a_lo is not None:
            # e^{a_lo} = 1 + a_lo to within a_lo², far below one ulp.
            e = e + e * a_lo
        y = np.log1p(z * e)
        if np.any(big):
            # log1p(ζ e^a) = softplus(t), t = log ζ + a; the |t| form avoids
            # exp overflow for t > 0 and cancellation for t < 0.
            t = np.log(z) + a
            soft = np.maximum(t, dtype(0)) + np.log1p(np.exp(-np.abs(t)))
            y = np.where(big, soft, y)
        # y / ζ may overflow to +inf for extreme inputs: exp(-inf) = 0 is the
        # correct limit of eq 7, so the overflow is harmless.
        return y / z


def _two_prod(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Dekker's error-free product: x*y = p + e exactly (no FMA in Python 3.11)."""
    p = x * y
    split = 134217729.0  # 2**27 + 1, Veltkamp splitting constant for binary64
    cx = split * x
    xh = cx - (cx - x)
    xl = x - xh
    cy = split * y
    yh = cy - (cy - y)
    yl = y - yh
    e = ((xh * yh - p) + xh * yl + xl * yh) + xl * yl
    return p, e


def _two_sum(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    s = x + y
    bb = s - x
    return s, (x - (s - bb)) + (y - bb)


def _saturation_extended(d: np.ndarray, r: float, mu1: float, mu2: float, theta2: float,
                         zeta: float, dtype: type[np.floating]) -> np.ndarray:
    """Eq 7 in ``dtype`` (wider than double) and rounded once to float64."""
    L = dtype
    a = L(theta2) * (L(mu2) * L(r) - d.astype(L))
    y = _richards_exponent(a, zeta)
    with np.errstate(under="ignore"):
        return (L(mu1) * L(r) * np.exp(-y)).astype(np.float64)


def _saturation_double(d: np.ndarray, r: float, mu1: float, mu2: float, theta2: float,
                       zeta: float) -> np.ndarray:
    """Eq 7 in float64 only, with a = θ2 (μ2 r − d) carried as hi + lo.

    Rounding a costs ~|a|·ε absolute, which exp(−y) turns into ~y·|a|·ε relative
    (≈ 50 ulp for Table II at d = 0); the error-free transforms remove that
    term, leaving exp/log1p rounding amplified by y (measured ≲ 5e-15).
    """
    d = np.asarray(d, dtype=np.float64)
    with np.errstate(over="ignore", invalid="ignore"):
        p, p_lo = _two_prod(np.float64(mu2), np.float64(r))
        s, s_lo = _two_sum(np.broadcast_to(p, d.shape), -d)
        a, a_lo = _two_prod(np.float64(theta2), s)
        a_lo = a_lo + np.float64(theta2) * (s_lo + p_lo)
        # The splitting overflows (inf/nan) only for |a| ~ 1e300, where the
        # correction is meaningless anyway.
        a_lo = np.where(np.isfinite(a_lo), a_lo, 0.0)
    y = _richards_exponent(np.asarray(a, dtype=np.float64), zeta, np.asarray(a_lo))
    with np.errstate(under="ignore"):
        return mu1 * r * np.exp(-y)


def richards_saturation(d_max_m: ArrayLike, r: float, mu1: float, mu2: float, theta2: float,
                        zeta: float) -> float | np.ndarray:
    """Eq 7: Richards-curve saturation d_sat(d_max) (m), to full double precision.

    Args:
        d_max_m: capped residual d_max (m), scalar or array, finite and >= 0
            (eq 6 keeps it in [0, r]; the curve itself is defined beyond r).
        r: ball radius (m), > 0.
        mu1, mu2, theta2, zeta: the quadruple Λ (see :class:`BlenderSettings`).

    Returns:
        d_sat (m) in [0, μ1 r): a float for scalar input, a float64 array of the
        same shape otherwise. Mathematically d_sat > 0; it underflows to 0.0
        only for extreme Λ far from Table II.

    Evaluated as μ1 r · exp(−log1p(ζ e^a)/ζ), a = θ2 (μ2 r − d_max), in extended
    precision when available (error ≈ 0.5 ulp on [0, r] for Table II), else in
    compensated double (≲ 5e-15); see the module docstring for why the literal
    formula is off by ~1e-3 at ζ = 1e-13.
    """
    _check_curve_params(r, mu1, mu2, theta2, zeta)
    d = _as_distance("d_max_m", d_max_m)
    if _EXTENDED_DTYPE is not None:
        out = _saturation_extended(d, r, mu1, mu2, theta2, zeta, _EXTENDED_DTYPE)
    else:
        out = _saturation_double(d, r, mu1, mu2, theta2, zeta)
    return _scalar_or_array(np.asarray(out, dtype=np.float64))


# --------------------------------------------------------------------------- eq 8


def _check_sat(d_sat_m: ArrayLike, r: float) -> np.ndarray:
    if not (_is_real(r) and math.isfinite(r) and r > 0):
        raise ValueError(f"r must be a finite number > 0, got {r!r}")
    d = _as_distance("d_sat_m", d_sat_m)
    if np.any(d > r):
        raise ValueError(f"d_sat_m must not exceed r={r!r}, got {d_sat_m!r}")
    return d


def ph_index(d_sat_m: ArrayLike, r: float) -> float | np.ndarray:
    """Eq 8: PH index λ = sqrt(r² − d_sat²)/r, computed as sqrt((r − d)(r + d))/r.

    Args:
        d_sat_m: saturated residual (m), scalar or array, in [0, r].
        r: ball radius (m), > 0.

    Returns:
        λ in [0, 1] (float for scalar input). It is in (0, 1) mathematically
        for d_sat ∈ (0, r), but rounds to 1.0 when d_sat/r ≲ 1e-8; use
        :func:`one_minus_ph_index` for 1 − λ and :class:`PhBlender` for a
        clamped, strictly interior value.
    """
    d = _check_sat(d_sat_m, r)
    return _scalar_or_array(np.sqrt((r - d) * (r + d)) / r)


def one_minus_ph_index(d_sat_m: ArrayLike, r: float) -> float | np.ndarray:
    """1 − λ from eq 8 without cancellation: s²/(1 + λ), s = d_sat/r.

    Args and shapes as :func:`ph_index`. Accurate to a few ulp even where λ
    itself rounds to 1 (tiny residuals), which is exactly where the robot-cost
    weight 1 − λ matters for the controller.
    """
    d = _check_sat(d_sat_m, r)
    s = d / r
    lam = np.sqrt((r - d) * (r + d)) / r
    return _scalar_or_array(s * s / (1.0 + lam))


# --------------------------------------------------------------------------- beyond the paper


def edge_taper(d_max_m: float, radius_m: float, start_fraction: float) -> float:
    """The safety layer's λ factor (``SafetySettings.mode`` ``tube`` / ``taper``; not in the paper).

    Eq 8 never gives the pilot less than about √(1 − μ1²) of the weight (Table II: λ = 0.149 at
    the edge), so a pilot pushing outwards keeps 15 % of the cost there.  The factor is 1 for
    d_max ≤ ``start_fraction`` · r and falls smoothly (a cubic smoothstep in
    s = (d_max − start r) / ((1 − start) r), continuous with its slope) to 0 at d_max = r, so λ·factor
    reaches 0 where d_max reaches r and leaves the blending untouched closer in.

    ``d_max_m`` eq 6's d_max (m, ≥ 0), ``radius_m`` r (> 0), ``start_fraction`` in [0, 1).
    """
    if not (math.isfinite(d_max_m) and d_max_m >= 0):
        raise ValueError(f"edge_taper: d_max_m must be finite and >= 0, got {d_max_m!r}")
    if not (math.isfinite(radius_m) and radius_m > 0):
        raise ValueError(f"edge_taper: radius_m must be > 0, got {radius_m!r}")
    if not (0.0 <= start_fraction < 1.0):
        raise ValueError(f"edge_taper: start_fraction must lie in [0, 1), got {start_fraction!r}")
    s = (d_max_m / radius_m - start_fraction) / (1.0 - start_fraction)
    if s <= 0.0:
        return 1.0
    if s >= 1.0:
        return 0.0
    return 1.0 - s * s * (3.0 - 2.0 * s)


# --------------------------------------------------------------------------- blender


@dataclass(frozen=True)
class BlendResult:
    """Output of one blender step (all distances in metres).

    Attributes:
        lam: λ_k ∈ [lambda_floor, lambda_ceil] ⊂ (0, 1), the human-cost weight.
        one_minus_lam: 1 − λ_k computed without cancellation (robot-cost weight),
            clamped consistently with ``lam``.
        d_res_m: eq 5 residual.
        d_max_m: eq 6, min(d_res, r).
        d_sat_m: eq 7 saturation.
    """

    lam: float
    one_minus_lam: float
    d_res_m: float
    d_max_m: float
    d_sat_m: float

    def __post_init__(self) -> None:
        for name in ("lam", "one_minus_lam", "d_res_m", "d_max_m", "d_sat_m"):
            value = getattr(self, name)
            if not (_is_real(value) and math.isfinite(value)):
                raise ValueError(f"BlendResult.{name} must be finite, got {value!r}")


@runtime_checkable
class Blender(Protocol):
    """The blender role: turns the previous prediction into the weight λ_k."""

    def step(self, pred_pos_m: ArrayLike, ref_pos_m: ArrayLike) -> BlendResult: ...

    def reset(self) -> None: ...


class PhBlender:
    """Predicted-healthiness blender (eqs 5-8) with the clamp of :class:`BlenderSettings`.

    Usage per sampling instant t_k: before any solution exists, and for the
    first ``lambda_initial_hold_steps`` steps after a (re)start, use
    :meth:`initial` (λ = lambda_initial; :class:`minmpc.service.mistep.MiStep`
    does this); afterwards call :meth:`step` with the previous solution's
    predicted positions shifted by one stage (row i at t_{k+i}) and the
    reference positions for the same times.
    """

    def __init__(self, settings: BlenderSettings | None = None) -> None:
        self.settings = settings if settings is not None else BlenderSettings()
        self._last = self.initial()
        self._steps = 0

    @property
    def last(self) -> BlendResult:
        """Result of the latest :meth:`step` (or :meth:`initial` after reset)."""
        return self._last

    @property
    def steps(self) -> int:
        """Number of :meth:`step` calls since construction or :meth:`reset`."""
        return self._steps

    def reset(self) -> None:
        """Forget all history: :attr:`last` becomes :meth:`initial`."""
        self._last = self.initial()
        self._steps = 0

    def initial(self) -> BlendResult:
        """λ = lambda_initial for the first iterations (no previous solution yet).

        The distance fields are 0.0, meaning "no residual measured", not an
        evaluation of eqs 5-7 (which would give λ ≈ 1). They are deliberately not
        NaN so that logs, telemetry and comparisons downstream stay finite.
        """
        lam = float(self.settings.lambda_initial)
        return BlendResult(lam=lam, one_minus_lam=1.0 - lam, d_res_m=0.0, d_max_m=0.0, d_sat_m=0.0)

    def step(self, pred_pos_m: ArrayLike, ref_pos_m: ArrayLike) -> BlendResult:
        """One evaluation of eqs 5-8.

        Args:
            pred_pos_m: (M, 3) positions (m) predicted by the previous solution
                (time t_{k-1}), shifted by one stage so that row i is the
                prediction for t_{k+i} (time-aligned reading of eq 5).
                M >= N_b + 1; only rows 0..N_b are used.
            ref_pos_m: (M', 3) reference positions η^r (m), row i at t_{k+i},
                M' >= N_b + 1.

        Returns:
            The :class:`BlendResult`; ``lam`` is clamped into
            [lambda_floor, lambda_ceil] and ``one_minus_lam`` into
            [1 − lambda_ceil, 1 − lambda_floor], so both stay strictly inside (0, 1).

        Raises:
            ValueError: on wrong shapes, too few rows or non-finite values.
        """
        s = self.settings
        d_res = residual_distance(pred_pos_m, ref_pos_m, s.virtual_horizon)
        d_max = min(d_res, s.radius_m)
        d_sat = float(richards_saturation(d_max, s.radius_m, s.mu1, s.mu2, s.theta2, s.zeta))
        lam_raw = float(ph_index(d_sat, s.radius_m))
        oml_raw = float(one_minus_ph_index(d_sat, s.radius_m))
        lam = min(max(lam_raw, s.lambda_floor), s.lambda_ceil)
        # Clamp 1 − λ against the same bounds as λ so that a clamped pair still
        # sums to 1 (exactly for the ceil, as 1 − ceil is exact by Sterbenz for
        # ceil >= 1/2; to one rounding for the floor).
        oml = min(max(oml_raw, 1.0 - s.lambda_ceil), 1.0 - s.lambda_floor)
        if lam != lam_raw or oml != oml_raw:
            logger.debug("PH index clamped: lambda %.17g -> %.17g, 1-lambda %.3e -> %.3e",
                         lam_raw, lam, oml_raw, oml)
        result = BlendResult(lam=lam, one_minus_lam=oml, d_res_m=d_res, d_max_m=d_max,
                             d_sat_m=d_sat)
        self._last = result
        self._steps += 1
        return result
