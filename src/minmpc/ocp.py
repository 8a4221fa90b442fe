"""Real-time iteration (RTI) for a linear-least-squares multiple-shooting OCP.

Both NMPCs of the paper share this machinery: the mixed-initiative controller
(Problem 1, eq 2) and the pilot emulator (eq 12).  They differ only in their
cost (which outputs are weighted, with what weights and references).

Transcription (paper IV.A.5 and IV.B.1)
---------------------------------------
* direct multiple shooting on N intervals of Δt, one explicit RK4 step each;
* decision variables in *scaled* units (:class:`minmpc.model.Scaling`), ordered
  ``w = [x̃0, ũ0, x̃1, ũ1, ..., x̃N]`` (length N (nx + nu) + nx: 1016 for N = 50,
  as in the paper);
* cost ``½ Σ ‖C_x x̃ᵢ + C_u ũᵢ − yʳᵢ‖²_Wᵢ + ½ ‖C_N x̃N − yʳN‖²_WN``: the residual is
  linear, so the Gauss-Newton Hessian is the exact Hessian of the cost and does
  not depend on the linearization point;
* RTI: one QP per sample.  The **preparation phase** linearizes the dynamics at
  the shifted previous solution (Jacobians Aᵢ, Bᵢ and the affine terms), which
  needs neither the newest state nor the newest references; the **feedback
  phase** fixes ``x̃0`` to the measured state (initial-value embedding), writes
  the references and weights into the QP gradient/Hessian and solves the QP;
* the QP is solved first without its bounds by a compiled Riccati recursion
  (exact; kept when it satisfies every bound), otherwise in compiled C on the
  same recursion by a warm-started active-set method and, if it does not
  settle, an interior point (``OcpSettings.qp_solver = "ipm"``,
  :mod:`minmpc.riccati`, csrc/rti_ipm.c), or by HPIPM through CasADi's
  ``conic`` plugin with the OCP structure (``"hpipm"``, the reference); the QP
  is posed in absolute variables, so its primal solution is the next iterate;
* a guess that no longer describes a trajectory of the model (its largest
  shooting defect above ``OcpSettings.resimulate_defect``, as after a tumble)
  is re-simulated before it is used (:meth:`RtiOcp.prepare`).
"""

from __future__ import annotations

import dataclasses
import enum
import logging
import math
import time
from dataclasses import dataclass
from typing import Any, Protocol, cast

import casadi as ca
import numpy as np

from .jitcache import compiled
from .riccati import BoundedQpResult, IpmSettings, IpmStatus, RiccatiSolver, RiccatiStatus
from .model import NU, NX, QuadrotorModel, Scaling, StateIndex
from .safety import TUBE_ROWS_PER_STAGE, SafetyMode, SafetySettings, TubeRows

log = logging.getLogger(__name__)


class SolveStatus(enum.Enum):
    """Outcome of one RTI step."""

    OK = "ok"
    QP_FAILED = "qp_failed"
    NAN = "nan"
    OVERRUN = "overrun"


class QpPath(enum.Enum):
    """Which solver produced a step's QP solution."""

    RICCATI = "riccati"   # the fast path: no bound active, exact Riccati solve (minmpc.riccati)
    ACTIVE_SET = "active-set"  # a bound active: the compiled warm-started active-set method (csrc/rti_ipm.c)
    IPM = "ipm"           # a bound active, the active-set method did not settle: the compiled interior point
    HPIPM = "hpipm"       # HPIPM through CasADi: the reference, or the fast path off, or a failed IPM


TUBE_RELAX_STAGES = 40
"""The tube rows' feasibility relaxation (:meth:`RtiOcp.set_tube_rows`) follows the linearized free response
on stages 1..40 (0.6 s: the torques reach the position through the rotors — time constant 0.57 s with the
paper-literal factor — the attitude and the velocity, so the early stages are all but fixed by the
measured state) and only shrinks after them, down the last ten.  Measured with the paper-literal rotors:
relaxing all 50 stages let the excess of the plan's extrapolated tail grow step after step
(bounds-stick-steps: 0.72 m); 5 kept bounds-stick-steps at 0.10-0.12 m but left a thrust cut's QPs
infeasible (74 of 695 row steps solved without the rows, 0.216 m); 40: 0.108-0.121 m on both over five
settings."""

TUBE_ACTIVE_TOL_M = 1e-6
"""A tube row counts as met (``RtiResult.tube_active``) when the plan is this close to its bound, m: the
interior point's 1e-8 (scaled; positions scale 1:1) with room, far below r = 0.175 m."""

ACTIVE_BOUND_TOL = 1e-6
"""A solution entry this close to its bound (scaled units) counts as active in ``RtiResult.active_bounds``:
above every solver's tolerance (the interior point's 1e-8, HPIPM's 1e-6 residuals), far below the bounds'
O(1) ranges."""

QP_SOLVERS = ("ipm", "hpipm")
"""``OcpSettings.qp_solver``: who solves the QPs with an active bound (the fast path hands them over)."""


TUBE_USABLE_FEASIBILITY = 1e-8
TUBE_USABLE_STATIONARITY = 1e-2
TUBE_USABLE_COMPLEMENTARITY = 1e-4

CostHessian = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]
"""The LLS cost's Hessian blocks Q (nx, nx), S (nx, nu), R (nu, nu), QN (nx, nx), scaled
(:meth:`RtiOcp._cost_hessian`; the arguments :meth:`minmpc.riccati.RiccatiSolver.factorize` takes)."""


def _safety_mode(safety: SafetySettings) -> SafetyMode:
    """``safety.mode`` as a :class:`SafetyMode`: the field also admits the mode's name, which
    ``SafetySettings.__post_init__`` converts, so past construction it is always the enum."""
    mode = safety.mode
    if not isinstance(mode, SafetyMode):
        raise RuntimeError(f"SafetySettings.mode {mode!r} was not converted to a SafetyMode")
    return mode


def _tube_iterate_usable(ipm: BoundedQpResult) -> bool:
    """An interior point with the tube's rows that stopped short of its tolerance (a
    :class:`minmpc.riccati.BoundedQpResult`) left an iterate worth flying: the dynamics, the
    boxes and the rows met to ``TUBE_USABLE_FEASIBILITY`` (scaled), stationarity within
    ``TUBE_USABLE_STATIONARITY`` and complementarity within ``TUBE_USABLE_COMPLEMENTARITY``.

    Why: near the solution of a step with a binding row, the row's λ/s d dᵀ (λ/s ~ 1e10 and more)
    dominates its stage's Hessian and the Riccati recursion's Cholesky factorization breaks down
    (NOT_CONVEX) one or two iterations before the 1e-8 tolerance: bounds-stick-steps with the
    paper-literal rotors, 209 of 1059 row steps, with residuals up to 1e-3 in stationarity and 1e-8
    in complementarity, primal feasible to 1e-15.  HPIPM, the fallback otherwise, knows no rows:
    a plan that ignores the tube is worse than a feasible plan a little short of optimal.
    """
    return (ipm.equality <= TUBE_USABLE_FEASIBILITY and ipm.inequality <= TUBE_USABLE_FEASIBILITY
            and ipm.stationarity <= TUBE_USABLE_STATIONARITY
            and ipm.complementarity <= TUBE_USABLE_COMPLEMENTARITY)


class SettingsLocked(RuntimeError):
    """A setting was changed after :meth:`RtiOcp.build`."""


@dataclass(frozen=True)
class OcpSettings:
    """Horizon, integrator and QP settings shared by both NMPCs.

    ``horizon_steps`` N; ``dt_s`` Δt (s, t_N = N Δt); ``qp_max_iter`` and
    ``qp_tol`` go to HPIPM (interior-point iterations and the stationarity /
    equality / inequality / complementarity tolerances, scaled units);
    ``jit`` compiles the linearization with the system C compiler;
    ``qp_fast_path`` (needs ``jit``) solves each QP first without its bounds by
    a compiled Riccati recursion and keeps that exact solution when it
    satisfies every bound (:mod:`minmpc.riccati`); ``qp_solver`` solves the
    steps where it does not (a bound active): ``"ipm"`` the compiled
    active-set method and interior point with ``ipm``'s settings
    (:class:`minmpc.riccati.IpmSettings`: KKT residuals below ``ipm.tol``,
    warm-started from the shifted previous solution, active set and
    multipliers; a step they fail goes to HPIPM, counted), ``"hpipm"`` HPIPM
    through CasADi (the reference);
    ``deadline_s`` an RTI step slower than this counts as an overrun
    (``math.inf`` disables the check for reproducible offline runs): its late
    solution is still computed from the newest state, so the input applied is
    the one that solution plans for the moment the step actually ends, its
    stage j = ⌈(prep + feedback) / Δt⌉ − 1 ≥ 1 (:meth:`RtiOcp.feedback`);
    never the same stale stage-1 input again and again;
    ``max_consecutive_failures`` solver failures (QP failed, NaN; an overrun is
    no failure of the solution) in a row re-initialize the guess;
    ``resimulate_defect`` (scaled units, > 0; ``math.inf`` never): when the
    guess' largest shooting defect max_i ‖F̃(x̂_i, û_i) − x̂_{i+1}‖∞ exceeds it,
    the preparation re-simulates the guess (:meth:`RtiOcp.prepare`; on the
    compiled path, ``qp_fast_path``, whose linearization it reads).  Default
    2.0: measured at most 0.83 in the adversarial flights (a thrust cut; median
    0.005-0.06), 1.1 to 3e3 every step on a vehicle tumbling at 6-10 rad/s,
    whose QPs then failed two steps in three (docs/controller.md, "A guess that
    is no trajectory");
    ``inject_delay_s`` (fault injection, tests and demonstrations only; default
    0) makes every feedback phase this much slower, as a slow machine would;
    ``safety`` the safety layer (:class:`minmpc.safety.SafetySettings`; default
    ``blend-only``, the paper): with ``mode = "tube"`` the OCP is built with
    room for the tube's three rows on any stage (:meth:`RtiOcp.set_tube_rows`; posed
    on every ``row_stride``-th and the last), which go through the compiled
    active-set method and interior point, so it needs ``qp_fast_path`` and
    ``qp_solver = "ipm"``.
    """

    horizon_steps: int = 50
    dt_s: float = 0.015
    qp_max_iter: int = 50
    qp_tol: float = 1e-6
    qp_mode: str = "speed"
    jit: bool = True
    qp_fast_path: bool = True
    qp_solver: str = "ipm"
    ipm: IpmSettings = IpmSettings()
    deadline_s: float = 0.015
    max_consecutive_failures: int = 3
    resimulate_defect: float = 2.0
    inject_delay_s: float = 0.0
    safety: SafetySettings = SafetySettings()

    def __post_init__(self) -> None:
        self._check_numbers()
        self._check_choices()

    def _check_numbers(self) -> None:
        def integer(name: str) -> bool:  # an int >= 1 (a bool is no count)
            v = getattr(self, name)
            return not isinstance(v, bool) and isinstance(v, int) and v >= 1

        for name in ("horizon_steps", "qp_max_iter", "max_consecutive_failures"):
            if not integer(name):
                raise ValueError(f"OcpSettings.{name} must be an integer >= 1, got {getattr(self, name)!r}")
        if not (math.isfinite(self.dt_s) and self.dt_s > 0):
            raise ValueError(f"OcpSettings.dt_s must be positive, got {self.dt_s!r}")
        if not (self.qp_tol > 0):
            raise ValueError(f"OcpSettings.qp_tol must be positive, got {self.qp_tol!r}")
        if not (self.deadline_s > 0):
            raise ValueError(f"OcpSettings.deadline_s must be positive (math.inf disables), got {self.deadline_s!r}")
        rd = self.resimulate_defect
        if isinstance(rd, bool) or not isinstance(rd, (int, float)) or not (rd > 0):  # (NaN fails rd > 0)
            raise ValueError(f"OcpSettings.resimulate_defect must be a positive number (math.inf: never), "
                             f"got {rd!r}")
        if not (isinstance(self.inject_delay_s, (int, float)) and math.isfinite(self.inject_delay_s)
                and 0.0 <= self.inject_delay_s <= 1.0):
            raise ValueError(f"OcpSettings.inject_delay_s must be in [0, 1] s, got {self.inject_delay_s!r}")

    def _check_choices(self) -> None:
        if self.qp_mode not in ("speed_abs", "speed", "balance", "robust"):
            raise ValueError(f"OcpSettings.qp_mode must be speed_abs, speed, balance or robust, got {self.qp_mode!r}")
        if self.qp_solver not in QP_SOLVERS:
            raise ValueError(f"OcpSettings.qp_solver must be one of {', '.join(QP_SOLVERS)}, got {self.qp_solver!r}")
        for name, kind in (("ipm", IpmSettings), ("safety", SafetySettings)):
            if not isinstance(getattr(self, name), kind):
                raise ValueError(f"OcpSettings.{name} must be a {kind.__name__}, got {getattr(self, name)!r}")
        if self.qp_fast_path and not self.jit:
            raise ValueError("OcpSettings.qp_fast_path needs jit=True (the Riccati fast path is compiled C)")
        mode = _safety_mode(self.safety)
        if mode.tube_rows and not (self.qp_fast_path and self.qp_solver == "ipm"):
            raise ValueError(f"OcpSettings.safety: mode {mode.value!r} needs qp_fast_path=True and "
                             f"qp_solver='ipm' (the tube's rows go through the compiled interior point)")


@dataclass(frozen=True)
class LsqCost:
    """Linear least-squares cost in scaled variables.

    ``cx`` (ny, nx), ``cu`` (ny, nu): stage residual ``cx x̃ + cu ũ − yʳ``;
    ``cx_terminal`` (nyN, nx): terminal residual.  Weights are diagonal and
    given per step (see :meth:`RtiOcp.feedback`).
    """

    cx: np.ndarray
    cu: np.ndarray
    cx_terminal: np.ndarray
    names: tuple[str, ...] = ()
    names_terminal: tuple[str, ...] = ()

    @property
    def ny(self) -> int:
        return self.cx.shape[0]

    @property
    def ny_terminal(self) -> int:
        return self.cx_terminal.shape[0]


@dataclass
class RtiResult:
    """One RTI step: the command and what it cost.

    ``tau_nm`` (4,) applied torques (never NaN); ``status``; ``qp_iter``;
    ``prep_s``/``feedback_s`` wall times of the two phases; ``x_pred`` (N+1, 16)
    and ``u_pred`` (N, 4) the predicted trajectory in physical units (the
    previous one when the step failed).
    """

    tau_nm: np.ndarray
    status: SolveStatus
    qp_iter: int
    prep_s: float
    feedback_s: float
    x_pred: np.ndarray
    u_pred: np.ndarray
    qp_status_code: int = 0
    qp_path: QpPath = QpPath.HPIPM
    qp_s: float = 0.0  # of feedback_s: inside the QP solver calls (Riccati C code, and HPIPM if it ran)
    factor_s: float = 0.0  # of prep_s: the Riccati factorization done in the preparation phase
    active_bounds: int = 0  # bounds the QP solution meets (within ACTIVE_BOUND_TOL, scaled); 0 on the fast path
    tube_rows: int = 0  # stages with the tube's rows this step (OcpSettings.safety, RtiOcp.set_tube_rows)
    tube_active: int = 0  # of those, met by the solution (within TUBE_ACTIVE_TOL_M)
    tube_slack_m: float = 0.0  # the most the solution's plan exceeds r_c on a row stage (the softening used), m
    plan_stage: int = 0  # the stage of the plan applied: 0 on time, j ≥ 1 a late plan flown from stage j

    @property
    def total_s(self) -> float:
        return self.prep_s + self.feedback_s


@dataclass
class FailureCounters:
    qp_failures: int = 0
    nan_solutions: int = 0
    overruns: int = 0
    reinitializations: int = 0
    resimulations: int = 0  # preparations whose guess was re-simulated (OcpSettings.resimulate_defect)
    consecutive: int = 0
    fast_path_fallbacks: int = 0  # steps the Riccati fast path handed over (a bound active, or it failed)
    active_set_solves: int = 0  # steps with a bound active solved by the compiled active-set method (ACTIVE_SET)
    ipm_solves: int = 0  # ... by the compiled interior point (QpPath.IPM)
    ipm_failures: int = 0  # interior-point solves that did not converge: HPIPM took the step
    late_stage_max: int = 0  # the latest stage of a late solution applied on an overrun (1 = one period late)
    tube_steps: int = 0  # steps with a tube half-space posed
    tube_active_steps: int = 0  # ... with one met by the solution (the constraint shaped the plan)
    tube_relaxed_steps: int = 0  # ... whose rows were relaxed to the free response to stay feasible
    tube_dropped: int = 0  # ... the interior point failed and HPIPM solved without the rows
    tube_inexact: int = 0  # ... the interior point stopped short of its tolerance at a usable iterate (kept)
    tube_skipped_late: int = 0  # steps whose rows were not posed because the step before overran

    @property
    def solver_failures(self) -> int:
        return self.qp_failures + self.nan_solutions


class Controller(Protocol):
    """The controller role as the closed loop sees it."""

    def prepare(self) -> float: ...

    def feedback(self, xi: np.ndarray, *args: object, **kwargs: object) -> RtiResult: ...


@dataclass
class _QpStep:
    """One feedback phase's QP: the fast path's status, the path that solved it, its status, iterations,
    solver code and seconds, and whether the tube rows were relaxed."""

    fast: RiccatiStatus | None = None
    path: QpPath = QpPath.HPIPM
    status: SolveStatus = SolveStatus.OK
    iterations: int = 0
    code: int = 0
    seconds: float = 0.0
    tube_relaxed: bool = False


class RtiOcp:
    """Configure -> :meth:`build` -> (:meth:`prepare`, :meth:`feedback`) per sample.

    Sizes: nx = 16, nu = 4, N = ``settings.horizon_steps``.
    """

    def __init__(self, model: QuadrotorModel, cost: LsqCost, settings: OcpSettings = OcpSettings()) -> None:
        self.model = model
        self.cost = cost
        self.settings = settings
        self.scaling = Scaling.for_params(model.params)
        self._built = False
        self.counters = FailureCounters()
        # The deadline is a run-time limit, not part of the built problem: the
        # service changes it live (parameter MI_DEADLINE_MS).
        self.deadline_s = settings.deadline_s

    def __setattr__(self, name: str, value: object) -> None:
        if name in ("model", "cost", "settings") and getattr(self, "_built", False):
            raise SettingsLocked(f"cannot change {name} after build(); create a new controller")
        super().__setattr__(name, value)

    # ------------------------------------------------------------------ build
    def build(self) -> "RtiOcp":
        s = self.settings
        N, nx, nu = s.horizon_steps, NX, NU
        p = self.model.params
        xs, us = self.scaling.x, self.scaling.u
        self._nw = N * (nx + nu) + nx
        # index arrays of x_i and u_i inside w
        self._ix = np.array([[i * (nx + nu) + j for j in range(nx)] for i in range(N + 1)])
        self._iu = np.array([[i * (nx + nu) + nx + j for j in range(nu)] for i in range(N)])
        self._pos_ix = np.ascontiguousarray(self._ix[:, StateIndex.POS])  # (N+1, 3) the positions' entries

        # scaled discrete dynamics x̃+ = F̃(x̃, ũ)
        F = self.model.discrete(s.dt_s, 1)
        xt = ca.SX.sym("xt", nx)
        ut = ca.SX.sym("ut", nu)
        Ft = ca.Function("Ft", [xt, ut], [F(xt * ca.DM(xs), ut * ca.DM(us)) / ca.DM(xs)])
        self._F_scaled = Ft

        # Per-stage linearization (F̃, ∂F̃/∂x̃, ∂F̃/∂ũ), mapped over the horizon.
        # Only this small function is compiled; the QP constraint matrix
        # [A0 B0 −I; A1 B1 −I; ...] (HPIPM's block order) is assembled from its
        # outputs with precomputed index arrays.
        z = ca.vertcat(xt, ut)
        Fz = Ft(xt, ut)
        Jz = ca.jacobian(Fz, z)
        lin_sx = ca.Function("rti_lin", [xt, ut], [Fz, ca.densify(Jz)])
        # from the on-disk cache when this exact code was compiled before
        lin = compiled(lin_sx) if s.jit else lin_sx
        self._F_lin = lin
        self._lin_sx = lin_sx  # (a RiccatiSolver with general rows is built from it: tests/test_boxqp.py)
        self._fast = RiccatiSolver(lin_sx, N, nx, nu) if s.qp_fast_path else None
        # the tube's rows: three general rows per stage, in a solver of their own (the box-only one keeps
        # the active-set method and its prepared factors for the steps without a row posed)
        ng = TUBE_ROWS_PER_STAGE
        self._rows_solver = (RiccatiSolver(lin_sx, N, nx, nu, general_rows=ng) if _safety_mode(s.safety).tube_rows
                             else None)
        self._tube_ipm = dataclasses.replace(s.ipm, tol=s.safety.tube_qp_tol,  # (the rows' QP: SafetySettings)
                                             active_set_rho_rows=s.safety.tube_rows_rho)
        self._tube: TubeRows | None = None
        self._Cg = np.zeros((N + 1, ng, nx))
        self._Dg = np.zeros((N + 1, ng, nu))
        self._lg = np.full((N + 1, ng), -np.inf)
        self._ug = np.full((N + 1, ng), np.inf)
        self._zl = np.zeros((N + 1, ng))  # the rows' L1 weights (SafetySettings.slack_weight; both sides alike)
        # the posed rows' stages alone, set by set_tube_rows (M stages): e_ij' scaled to act on w's positions,
        # the entries of w they read, e_ij'pr_i (m), the bounds of the deviations (m; relaxed when hard)
        self._tube_map = np.zeros((0, ng, 3))
        self._tube_pos_idx = np.zeros((0, 3), dtype=np.intp)
        self._tube_ref_c = np.zeros((0, ng))
        self._tube_lo_m = np.zeros(ng)  # (ng,) or (M, ng): broadcast over the stages
        self._tube_hi_m = np.zeros(ng)
        self._tube_hw_m = np.zeros(ng)
        self._rows_prepared = False  # the rows solver holds this step's factors for its active set (_factorize)
        lin_map = lin.map(N, "serial")

        # A sparsity: dense A_i, B_i blocks and −I on x_{i+1}
        rows, cols = [], []
        for i in range(N):
            for r in range(nx):
                for cidx in range(nx + nu):
                    rows.append(i * nx + r)
                    cols.append(i * (nx + nu) + cidx)
                rows.append(i * nx + r)
                cols.append((i + 1) * (nx + nu) + r)
        self._A_sp = ca.Sparsity.triplet(N * nx, self._nw, rows, cols)
        # CasADi's column-major nonzero order of A -> entries of the stacked Jacobians
        A_rows = np.array(self._A_sp.row())
        A_cols = np.array(self._A_sp.get_col())
        st = A_rows // nx
        rr = A_rows % nx
        lc = A_cols - st * (nx + nu)
        is_eye = lc >= nx + nu
        # the mapped Jacobian is (nx, N*(nx+nu)); its column-major element (r, i*(nx+nu)+c)
        src = (st * (nx + nu) + np.where(is_eye, 0, lc)) * nx + rr
        # Everything from w̄ to the QP data stays inside CasADi: converting a
        # 16,800-element DM to or from NumPy costs more than the linearization.
        wm = ca.MX.sym("w", self._nw)
        Xm = ca.horzcat(*[wm[self._ix[i].tolist()] for i in range(N)])
        Um = ca.horzcat(*[wm[self._iu[i].tolist()] for i in range(N)])
        Fv, J = lin_map(Xm, Um)
        keep = ca.DM((~is_eye).astype(float))
        a_nz = ca.vec(J)[src.tolist()] * keep - ca.DM(is_eye.astype(float))
        A_expr = ca.MX(self._A_sp, a_nz)
        Zm = ca.vertcat(Xm, Um)
        lin_part = ca.horzcat(*[J[:, i * (nx + nu):(i + 1) * (nx + nu)] @ Zm[:, i] for i in range(N)])
        lba = -ca.vec(Fv - lin_part)
        self._prep_fn = ca.Function("rti_prep", [wm], [A_expr, lba], ["w"], ["a", "lba"])

        # Hessian and gradient of the least-squares cost: Hᵢ = Cᵀ diag(W) C and
        # gᵢ = −Cᵀ (W ∘ yʳᵢ); one small CasADi function so that the 1016-variable
        # Hessian never crosses the NumPy boundary.
        c = self.cost
        self._cx, self._cu, self._cxN = (np.asarray(c.cx, float), np.asarray(c.cu, float),
                                         np.asarray(c.cx_terminal, float))
        C = ca.DM(np.hstack([self._cx, self._cu]))
        CN = ca.DM(self._cxN)
        Wsym = ca.SX.sym("W", c.ny)
        WNsym = ca.SX.sym("WN", c.ny_terminal)
        Ysym = ca.SX.sym("yref", c.ny, N)
        yNsym = ca.SX.sym("yref_N", c.ny_terminal)
        H_st = ca.mtimes([C.T, ca.diag(Wsym), C])
        H_N = ca.mtimes([CN.T, ca.diag(WNsym), CN])
        H = ca.diagcat(*([H_st] * N), H_N)
        g = ca.vertcat(*[-ca.mtimes(C.T, Wsym * Ysym[:, i]) for i in range(N)], -ca.mtimes(CN.T, WNsym * yNsym))
        self._hg_fn = ca.Function("rti_hg", [Wsym, WNsym, Ysym, yNsym], [H, g], ["W", "WN", "yref", "yref_N"],
                                  ["h", "g"])
        self._H_sp = H.sparsity()

        # dict[str, Any]: the options' values are of several types, which the stubs' Mapping[str, _GenericType] takes
        hpipm_opts: dict[str, Any] = {"iter_max": s.qp_max_iter, "res_g_max": s.qp_tol, "res_b_max": s.qp_tol,
                                      "res_d_max": s.qp_tol, "res_m_max": s.qp_tol, "mode": s.qp_mode,
                                      "warm_start": 1}
        qp_opts: dict[str, Any] = {"N": N, "nx": [nx] * (N + 1), "nu": [nu] * N + [0], "ng": [0] * (N + 1),
                                   "hpipm": hpipm_opts, "error_on_fail": False, "print_problem": False}
        self._qp = ca.conic("mi_qp", "hpipm", {"h": self._H_sp, "a": self._A_sp}, qp_opts)

        # bounds (scaled): Ω̃ in [Ω_min/Ω̄, 1] at stages 1..N, ũ in [−1, 1]
        lbw = np.full(self._nw, -np.inf)
        ubw = np.full(self._nw, np.inf)
        om = np.arange(StateIndex.OMEGA.start, StateIndex.OMEGA.stop)
        for i in range(1, N + 1):
            lbw[self._ix[i][om]] = p.omega_min_khz / p.omega_max_khz
            ubw[self._ix[i][om]] = 1.0
        for i in range(N):
            lbw[self._iu[i]] = -1.0
            ubw[self._iu[i]] = 1.0
        self._lbw, self._ubw = lbw, ubw
        # the guess' re-simulation (prepare): x̂_{i+1} = F̃(x̂_i, û_i), the rotor speeds held to their bounds (the
        # model is not valid below Ω = 0, where the drag term would run away), over the horizon in one call
        x_lo, x_hi = ca.DM(lbw[self._ix[1]]), ca.DM(ubw[self._ix[1]])
        roll_step = ca.Function("rti_roll_step", [xt, ut], [ca.fmin(ca.fmax(Ft(xt, ut), x_lo), x_hi)])
        self._roll_fn = roll_step.mapaccum("rti_roll", N)
        self._resim_warned_at = -math.inf  # re-simulations are logged once a second

        self._w = np.zeros(self._nw)
        self._w_fast = np.zeros(self._nw)  # the fast path's solution buffer
        self._w_ipm = np.zeros(self._nw)  # the interior point's solution buffer
        # the bounds' multipliers of the last solution (lower at [0, nw), upper at [nw, 2 nw)), shifted with
        # the iterate: the interior point's warm start
        self._lam = np.zeros(2 * self._nw)
        self._lam_rows_in = np.zeros(2 * self._nw + 2 * (N + 1) * ng)  # the rows solver's warm start
        self._lam_rows = np.zeros((2, N + 1, ng))  # the last tube solve's row multipliers (lower, upper sides)
        self._hess: CostHessian | None = None  # Q, S, R, QN of the current factorization
        self._fact_w: tuple[np.ndarray, np.ndarray] | None = None  # weights of the current factorization
        self.late_factorizations = 0  # feedback phases that had to factorize (weights unknown at preparation)
        self._overrun_warned_at = -math.inf  # overruns are logged once a second
        self._last_late = False  # the last feedback overran (the tube's rows wait for a step on time)
        self._factor_s = 0.0  # the last prepare_weights' time
        self._C = np.hstack([self._cx, self._cu])
        self._A: ca.DM | None = None
        self._lba: ca.DM | None = None
        self._prepared = False
        self._have_guess = False
        self._built = True
        return self

    # --------------------------------------------------------------- helpers
    @property
    def horizon_steps(self) -> int:
        return self.settings.horizon_steps

    def _scale_x(self, xi: np.ndarray) -> np.ndarray:
        return np.asarray(xi, float) / self.scaling.x

    def initialize(self, xi: np.ndarray, tau_nm: np.ndarray | None = None) -> None:
        """Guess: every stage at ``xi`` (16,), every input ``tau_nm`` (default hover torque)."""
        self._require_built()
        if tau_nm is None:
            tau_nm = np.full(NU, self.model.params.tau_hover_nm)
        xt = self._scale_x(xi)
        ut = np.asarray(tau_nm, float) / self.scaling.u
        for i in range(self.horizon_steps + 1):
            self._w[self._ix[i]] = xt
        for i in range(self.horizon_steps):
            self._w[self._iu[i]] = ut
        self._lam[:] = 0.0
        self._lam_rows[:] = 0.0
        self._last_late = False
        self._have_guess = True
        self._prepared = False

    def _require_built(self) -> None:
        if not self._built:
            raise RuntimeError("call build() before using the OCP")

    def _fast_solver(self) -> RiccatiSolver:
        """The fast path's solver; only the compiled QP path (built with ``qp_fast_path``) asks for it."""
        fs = self._fast
        if fs is None:
            raise RuntimeError("RtiOcp: the compiled QP path used on an OCP built without qp_fast_path")
        return fs

    def _tube_solver(self) -> RiccatiSolver:
        """The rows solver; only a step with tube rows posed (built with ``safety.mode = "tube"``) asks for it."""
        rs = self._rows_solver
        if rs is None:
            raise RuntimeError("RtiOcp: the tube rows' solver used on an OCP built without tube rows")
        return rs

    def _posed_tube(self) -> TubeRows:
        """This step's tube rows (:meth:`set_tube_rows`); only a step that has them asks for them."""
        tube = self._tube
        if tube is None:
            raise RuntimeError("RtiOcp: the tube rows used on a step without tube rows posed (set_tube_rows)")
        return tube

    @property
    def prepared(self) -> bool:
        """True between :meth:`prepare` and the next :meth:`feedback` (or shift / initialize)."""
        return self._prepared

    def iterate(self) -> np.ndarray:
        """A copy of the current iterate w (scaled), for :meth:`restore_iterate`.

        The bounds' multipliers (the bounded solvers' warm start) are kept beside the latest copy, so
        that restoring it restores them too and an undone step leaves no trace."""
        w = self._w.copy()
        self._snapshot = (w, self._lam.copy())
        return w

    def restore_iterate(self, w: np.ndarray) -> None:
        """Go back to an iterate from :meth:`iterate` (the next step prepares again).

        The latest :meth:`iterate` copy brings its multipliers back; any other iterate starts the
        bounded solvers without a previous active set (multipliers zero)."""
        snap = getattr(self, "_snapshot", None)
        kept = snap[1] if snap is not None and w is snap[0] else None  # the multipliers of this very copy
        w = np.asarray(w, float)
        if w.shape != self._w.shape:
            raise ValueError(f"restore_iterate: expected shape {self._w.shape}, got {w.shape}")
        self._w[:] = w
        if kept is not None:
            self._lam[:] = kept
        else:
            self._lam[:] = 0.0
            self._lam_rows[:] = 0.0
        self._prepared = False

    def predicted_states(self) -> np.ndarray:
        """Current iterate's states, physical units, shape (N+1, 16)."""
        return self._w[self._ix] * self.scaling.x

    def predicted_inputs(self) -> np.ndarray:
        """Current iterate's inputs τ N·m, shape (N, 4)."""
        return self._w[self._iu] * self.scaling.u

    def shift(self) -> None:
        """Shift the iterate one stage forward (last stage duplicated)."""
        N, nz = self.horizon_steps, NX + NU
        Z = self._w[: N * nz].reshape(N, nz)  # row i = (x_i, u_i), a view
        Z[:-1] = Z[1:].copy()
        Z[-1, :NX] = self._w[N * nz:]  # x_{N-1} <- x_N; u_{N-1} and x_N stay (the duplicated last stage)
        for half in (self._lam[: self._nw], self._lam[self._nw:]):  # the multipliers shift with their entries
            L = half[: N * nz].reshape(N, nz)
            L[:-1] = L[1:].copy()
            L[-1, :NX] = half[N * nz:]
        # (the rows' multipliers stay with their stages: rows go on fixed stages, SafetySettings.row_stride,
        # and a plan at the tube's edge meets it at the same stages step after step, the horizon's end first;
        # shifted, the last stage's moved to a stage without a row and the active-set method started wrong)
        self._prepared = False

    # ----------------------------------------------------------------- phases
    def prepare(self) -> float:
        """Preparation phase: linearize at the current iterate.  Returns seconds spent."""
        self._require_built()
        if not self._have_guess:
            raise RuntimeError("initialize() the OCP before the first prepare()")
        t0 = time.perf_counter()
        self._tube = None  # a step's tube rows are set for it after this linearization (set_tube_rows)
        self._rows_prepared = False
        if self._fast is not None:
            self._fast.linearize(self._w)
            if self.settings.resimulate_defect < math.inf:
                self._resimulate_if_inconsistent(self._fast)
            self._A = None  # CasADi's QP data are built only when the fast path hands over to HPIPM
        else:
            # cast: a Function of two outputs called positionally returns a tuple, the stubs say one DM
            self._A, self._lba = cast("tuple[ca.DM, ca.DM]", self._prep_fn(self._w))
        self._prepared = True
        return time.perf_counter() - t0

    def guess_defect(self) -> float:
        """The linearized guess' largest shooting defect max_i ‖F̃(x̂_i, û_i) − x̂_{i+1}‖∞, scaled units (0 for a
        guess that is a trajectory of the model); the compiled path's linearization computes it (after
        :meth:`prepare`)."""
        return self._fast_solver().defect

    def _resimulate_if_inconsistent(self, fs: RiccatiSolver) -> None:
        """Re-simulate a guess whose defects exceed ``settings.resimulate_defect``, and linearize it again.

        Why: RTI takes the QP's solution as the next guess whole.  Far from any solution (a vehicle
        tumbling after a stall, restarted from that state) the QPs' plans reach tens of radians and
        the next linearization, at those states, has defects of 10³ and more: the QPs it poses are
        solved by neither interior point (MAX_ITER, residuals 1e5-1e17), every failed step costs a
        whole period, and the vehicle is never caught (docs/controller.md, "A guess that is no
        trajectory").  Rolled out from its own stage 0 with its own inputs, the guess is a trajectory
        of the model again (defects only where a rotor speed was held to its bound); the inputs, the
        plan the QP chose, are kept.
        """
        d = self.guess_defect()
        if d <= self.settings.resimulate_defect:
            return
        N = self.horizon_steps
        X = np.asarray(self._roll_fn(self._w[self._ix[0]], self._w[self._iu].T))
        if not np.all(np.isfinite(X)):  # (not seen: the speeds are held to their bounds) the guess stays as it was
            log.warning("the guess' re-simulation was not finite (largest defect %.3g): the guess is kept", d)
            return
        self._w[self._ix[1:N + 1].ravel()] = X.T.ravel()
        fs.linearize(self._w)
        self.counters.resimulations += 1
        now = time.monotonic()
        if now - self._resim_warned_at >= 1.0:
            self._resim_warned_at = now
            log.warning("the guess was no trajectory of the model (largest defect %.3g, scaled): re-simulated "
                        "from its stage 0 (%d times so far)", d, self.counters.resimulations)

    @property
    def tube_rows_enabled(self) -> bool:
        """Built with the tube's rows (``OcpSettings.safety.mode = "tube"``)."""
        return self._rows_solver is not None

    def set_tube_rows(self, rows: TubeRows | None) -> float:
        """Preparation: the tube half-spaces of this step (:func:`minmpc.safety.tube_halfspaces`), or None.

        Rows n_i'(p_i − pʳ_i) ≤ r_c on ``rows.stages``; they hold for the next :meth:`feedback` only
        (every :meth:`prepare` clears them).  A step with rows gives the rows solver the fast path's
        linearization of the same iterate (preparation time, returned in seconds).  The rows are soft
        with the solver's exact L1 penalty (``SafetySettings.slack_weight`` > 0, the default): the QP
        stays feasible, and a row is
        broken only where keeping it costs more than the weight; with weight 0 they are hard and the
        feedback phase relaxes them to the linearized free response (:meth:`_tube_bounds`).  Either
        way ``RtiResult.tube_slack_m`` is the most the plan exceeds its rows.
        """
        if self._rows_solver is None:
            raise RuntimeError("set_tube_rows(): this OCP was built without tube rows (OcpSettings.safety.mode)")
        if not self._prepared:
            raise RuntimeError("set_tube_rows() before prepare()")
        t0 = time.perf_counter()
        if rows is not None and rows.normal.shape != (self.horizon_steps + 1, 3):
            raise ValueError(f"set_tube_rows: rows for N = {rows.normal.shape[0] - 1}, this OCP has "
                             f"N = {self.horizon_steps}")
        self._tube = rows if rows is not None and rows.active else None
        self._rows_prepared = False  # (factors prepared before these rows were set hold others)
        if self._tube is not None and self._last_late:
            # the last step overran: its late plan flies from a later stage than the one it planned to
            # start at, and a plan held at the rows' bound then leaves by that timing error, which the
            # next relaxation makes its new bound (helix-experienced with every feedback 40 ms slow: 1.4 m
            # and a collision with the rows against 0.24 m without); no rows until the steps are on time
            self.counters.tube_skipped_late += 1
            self._tube = None
        if self._tube is not None:
            # the same iterate the fast path linearized in prepare() (after any re-simulation): its A, B, c
            self._rows_solver.linearize_like(self._fast_solver())
            tube = self._tube
            st = tube.stages
            frame = tube.frame[st]  # (M, 3, 3)
            self._tube_map = frame * self.scaling.x[StateIndex.POS]
            self._tube_pos_idx = self._pos_ix[st]
            ref_c = self._tube_ref_c = np.einsum("ijk,ik->ij", frame, tube.ref_pos_m[st])  # e_ij'pr_i
            hw = self._tube_hw_m = tube.half_width_m
            self._Cg.fill(0.0)
            self._Cg[st, :, 0:3] = self._tube_map
            # the rows' bounds as deviations, ±hw about the reference ((3,): the same on every row stage): with
            # the exact L1 penalty (the default) they stay so; hard rows are relaxed in the feedback phase
            self._tube_lo_m = -hw
            self._tube_hi_m = hw
            self._lg.fill(-np.inf)
            self._ug.fill(np.inf)
            self._lg[st] = ref_c - hw
            self._ug[st] = ref_c + hw
            self._zl.fill(0.0)
            self._zl[st] = self.settings.safety.slack_weight
        return time.perf_counter() - t0

    def _tube_bounds(self, x0: np.ndarray) -> bool:
        """Hard rows (``SafetySettings.slack_weight`` = 0): their bounds for the measured scaled state ``x0``
        into ``_lg``/``_ug`` (as deviations, m, ``_tube_lo_m``/``_tube_hi_m``); True if relaxed.  Soft rows
        keep :meth:`set_tube_rows`' bounds (the exact L1 penalty keeps the QP feasible): False.

        The linearized free response — x_{i+1} = A_i x_i + B_i û_i + c_i from x0 with the previous plan's
        inputs û — satisfies the QP's dynamics; on stages 1..TUBE_RELAX_STAGES a row that point breaks is
        relaxed to it (the vehicle already outside, or heading out faster than the rotors can turn it
        within 0.6 s), after them by no more than the stage before.  Not a guarantee of feasibility: a QP that
        has none goes to HPIPM without the rows (``FailureCounters.tube_dropped``)."""
        if self.settings.safety.slack_weight > 0.0:
            return False
        tube, rs = self._posed_tube(), self._tube_solver()
        st = tube.stages
        hw = self._tube_hw_m
        last = int(st[-1])
        xs_pos = self.scaling.x[StateIndex.POS]
        p_free = np.zeros((self.horizon_steps + 1, 3))
        x = x0
        U = self._w[self._iu[:last]]
        for i in range(last):
            x = rs.A[i] @ x + rs.B[i] @ U[i] + rs.c[i]
            p_free[i + 1] = x[StateIndex.POS] * xs_pos
        d_free = tube.deviation_m(p_free)  # (M, 3)
        excess = np.maximum(d_free - hw, 0.0)
        excess_lo = np.maximum(-d_free - hw, 0.0)
        # beyond the first TUBE_RELAX_STAGES stages the inputs have had time to act: there the relaxation may
        # only shrink along the horizon (relaxing every stage to the free response let the excess of the
        # plan's extrapolated tail grow from step to step)
        late = st > TUBE_RELAX_STAGES
        if np.any(late):
            k = int(np.argmax(late))
            for ex in (excess, excess_lo):
                head = ex[k - 1] if k > 0 else np.zeros(ex.shape[1])
                ex[k:] = np.minimum.accumulate(np.vstack([head, ex[k:]]), axis=0)[1:]
        lo = self._tube_lo_m = -hw - excess_lo
        hi = self._tube_hi_m = hw + excess
        self._lg[st] = lo + self._tube_ref_c
        self._ug[st] = hi + self._tube_ref_c
        return bool(np.any(excess > 0.0) or np.any(excess_lo > 0.0))

    def _tube_violated(self, dev: np.ndarray) -> bool:
        """A row broken by the plan deviations ``dev`` (M, 3) m (beyond TUBE_ACTIVE_TOL_M)."""
        return bool(((dev - self._tube_hi_m) > TUBE_ACTIVE_TOL_M).any()
                    or ((self._tube_lo_m - dev) > TUBE_ACTIVE_TOL_M).any())

    def _tube_plan_deviation(self, w: np.ndarray) -> np.ndarray:
        """e_ij'(p_i − pʳ_i) of iterate ``w`` (scaled) on the posed rows' stages, (M, 3) m."""
        return np.einsum("ijk,ik->ij", self._tube_map, w[self._tube_pos_idx]) - self._tube_ref_c

    def feedback(self, xi: np.ndarray, yref: np.ndarray, yref_terminal: np.ndarray,
                 weights: np.ndarray, weights_terminal: np.ndarray, prep_s: float = 0.0,
                 tau_box_nm: tuple[np.ndarray, np.ndarray] | None = None,
                 t_start_s: float | None = None, latency_compensated_s: float = 0.0) -> RtiResult:
        """Feedback phase: embed the measured state ``xi`` (16,), solve the QP.

        ``yref`` (N, ny) and ``yref_terminal`` (nyN,) are references in scaled
        units; ``weights`` (ny,) and ``weights_terminal`` (nyN,) the diagonal
        weights, the same at every stage.  ``tau_box_nm`` = (lo, hi), each (M, 4)
        N·m with M ≤ N, tightens the torque bounds of stages 0..M−1 for this
        step only (intersected with ±τ_max; lo ≤ hi is required): the
        service's takeover slew limit.  ``latency_compensated_s`` (s, ≥ 0): ``xi`` is
        already the state predicted that far after the measurement
        (:mod:`minmpc.service.latency`), so a late step picks its stage from the
        time beyond it (``RtiResult.plan_stage``).  Returns the command to apply (the
        previous solution's stage-1 input on any failure, paper IV.D).

        ``feedback_s`` of the result runs from ``t_start_s`` (``time.perf_counter``;
        default: this call) to the result: a caller that builds the references and
        weights from the new state and input passes the time it started, so that
        the feedback phase is timed from the newest state in to the command out.
        """
        if not self._prepared:
            prep_s += self.prepare()
        t0 = time.perf_counter() if t_start_s is None else t_start_s
        xi = np.asarray(xi, float)
        fallback_u = self._w[self._iu[0]].copy()  # the shifted guess' stage 0 = previous stage 1
        if not np.all(np.isfinite(xi)):
            raise ValueError("feedback(): the measured state contains NaN or Inf")
        x0 = self._scale_x(xi)
        lbw = self._lbw.copy()
        ubw = self._ubw.copy()
        lbw[self._ix[0]] = x0
        ubw[self._ix[0]] = x0
        if tau_box_nm is not None:
            self._tighten_inputs(lbw, ubw, tau_box_nm)
        tube = self._tube
        qp = _QpStep()
        if self._fast is not None:
            self._compiled_qp(qp, x0, lbw, ubw, yref, yref_terminal, weights, weights_terminal)
        w_new, lam_new = self._take_solution(qp, yref, yref_terminal, weights, weights_terminal, lbw, ubw)
        if self.settings.inject_delay_s > 0:
            time.sleep(self.settings.inject_delay_s)  # fault injection: a slower solver (OcpSettings docstring)
        fb_s = time.perf_counter() - t0
        n_active = 0
        if qp.path is not QpPath.RICCATI and qp.status is SolveStatus.OK:
            v = w_new[NX:]
            n_active = int(np.count_nonzero((v - lbw[NX:] <= ACTIVE_BOUND_TOL) | (ubw[NX:] - v <= ACTIVE_BOUND_TOL)))
        tube_active, tube_slack, rows_at = self._tube_activity(qp, w_new)
        status = qp.status
        if status is SolveStatus.OK and prep_s + fb_s > self.deadline_s:
            status = SolveStatus.OVERRUN
        if status is SolveStatus.OK or status is SolveStatus.OVERRUN:
            self._keep_multipliers(lam_new, w_new, lbw, ubw, rows_at)
        u_apply, stage = self._command_of(status, w_new, prep_s + fb_s, fallback_u, xi,
                                          compensated_s=latency_compensated_s)
        tau = np.clip(u_apply * self.scaling.u, -self.model.params.tau_max_nm, self.model.params.tau_max_nm)
        if not np.all(np.isfinite(tau)):
            tau = np.full(NU, self.model.params.tau_hover_nm)
        x_pred = self.predicted_states()
        u_pred = self.predicted_inputs()
        self._prepared = False
        factor_s, self._factor_s = self._factor_s, 0.0
        fb_s = time.perf_counter() - t0  # (the deadline above was judged at the QP's end)
        return RtiResult(tau_nm=tau, status=status, qp_iter=qp.iterations, prep_s=prep_s, feedback_s=fb_s,
                         x_pred=x_pred, u_pred=u_pred, qp_status_code=qp.code, qp_path=qp.path, qp_s=qp.seconds,
                         factor_s=factor_s, active_bounds=n_active,
                         tube_rows=0 if tube is None else int(tube.stages.size), tube_active=tube_active,
                         tube_slack_m=tube_slack, plan_stage=stage)

    def _compiled_qp(self, qp: "_QpStep", x0: np.ndarray, lbw: np.ndarray, ubw: np.ndarray, yref: np.ndarray,
                     yref_terminal: np.ndarray, weights: np.ndarray, weights_terminal: np.ndarray) -> None:
        """The compiled solvers on the step's QP: the Riccati fast path, then (a bound or a tube row broken)
        the active-set method / interior point; the outcome into ``qp`` (HPIPM is :meth:`_take_solution`'s)."""
        tube = self._tube
        fs = self._fast_solver()
        W = np.asarray(weights, float)
        WN = np.asarray(weights_terminal, float)
        q, r, qN = self._cost_gradients(yref, yref_terminal, W, WN)
        t_qp = time.perf_counter()
        fast = None
        if not self._factorized_for(W, WN):  # λ changed since the preparation (or it did not factorize)
            self.late_factorizations += 1
            fast = self._factorize(W, WN)
        held = fast is None and (self._rows_prepared or fs.active_set_prepared > 0)
        if held:
            # the factors hold the previous active set: the bounded solver goes first, no plain solve
            fast = RiccatiStatus.BOUND_VIOLATED
        elif fast is None:
            fast = fs.solve_factored(q, r, qN, x0, lbw, ubw, self._w_fast)
        if tube is not None:
            qp.tube_relaxed = self._tube_bounds(x0)
            if fast is RiccatiStatus.SOLVED and self._tube_violated(self._tube_plan_deviation(self._w_fast)):
                fast = RiccatiStatus.BOUND_VIOLATED  # a row the unconstrained plan breaks: the rows solver
        qp.seconds = time.perf_counter() - t_qp
        qp.fast = fast
        if fast is not RiccatiStatus.SOLVED:
            self.counters.fast_path_fallbacks += 1
        if fast is RiccatiStatus.BOUND_VIOLATED and self.settings.qp_solver == "ipm":
            t_qp = time.perf_counter()
            ipm = self._solve_ipm(q, r, qN, x0, lbw, ubw, held)
            qp.seconds += time.perf_counter() - t_qp
            qp.iterations = ipm.iterations
            qp.code = ipm.status.value
            inexact = tube is not None and ipm.status is not IpmStatus.SOLVED and _tube_iterate_usable(ipm)
            if inexact:
                self.counters.tube_inexact += 1
            if ipm.status is IpmStatus.SOLVED or inexact:
                if ipm.method == "active-set":
                    qp.path = QpPath.ACTIVE_SET
                    self.counters.active_set_solves += 1
                else:
                    qp.path = QpPath.IPM
                    self.counters.ipm_solves += 1
            else:
                log.warning("bounded QP solvers: %s after %d factorizations (residuals %.1e %.1e %.1e %.1e): "
                            "HPIPM takes the step", ipm.status.name, ipm.iterations, ipm.stationarity, ipm.equality,
                            ipm.inequality, ipm.complementarity)
                self.counters.ipm_failures += 1
        if fast is not RiccatiStatus.SOLVED and qp.path is QpPath.HPIPM and self._A is None:
            # cast: a Function of two outputs called positionally returns a tuple, the stubs say one DM
            self._A, self._lba = cast("tuple[ca.DM, ca.DM]", self._prep_fn(self._w))

    def _take_solution(self, qp: "_QpStep", yref: np.ndarray, yref_terminal: np.ndarray, weights: np.ndarray,
                       weights_terminal: np.ndarray, lbw: np.ndarray,
                       ubw: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """The step's new iterate and the multipliers to keep (None: zero), from the compiled solvers, else
        HPIPM (whose multipliers are not kept: the next bounded step starts the interior point cold)."""
        if qp.fast is RiccatiStatus.SOLVED:
            qp.path = QpPath.RICCATI
            return self._w_fast.copy(), None  # no bound active: zero multipliers
        if qp.path is QpPath.IPM or qp.path is QpPath.ACTIVE_SET:
            if self._tube is not None:
                self._lam_rows[:] = self._tube_solver().lam[2 * self._nw:].reshape(self._lam_rows.shape)
            solver = self._fast_solver() if self._tube is None else self._tube_solver()
            return self._w_ipm.copy(), solver.lam[: 2 * self._nw]
        t_qp = time.perf_counter()
        qp.status, qp_iter_h, qp.code, w_new = self._solve_hpipm(yref, yref_terminal, weights, weights_terminal,
                                                                 lbw, ubw)
        qp.iterations += qp_iter_h  # (after a failed interior point: both counts)
        qp.seconds += time.perf_counter() - t_qp
        return w_new, None

    def _tube_activity(self, qp: "_QpStep", w_new: np.ndarray) -> tuple[int, float, np.ndarray | None]:
        """The tube rows' books of the step (counters) and (stages with a row active, the largest slack, m,
        which sides the solution meets: (2, M) bool, lower and upper sides of the row stages; None without
        rows or a solution)."""
        tube = self._tube
        if tube is None or qp.status is not SolveStatus.OK:
            return 0, 0.0, None
        c = self.counters
        c.tube_steps += 1
        c.tube_relaxed_steps += qp.tube_relaxed
        if qp.path is QpPath.HPIPM:
            c.tube_dropped += 1  # (the interior point failed: HPIPM's solution knows no rows)
        dev = self._tube_plan_deviation(w_new)
        at = np.stack([dev <= self._tube_lo_m + TUBE_ACTIVE_TOL_M, dev >= self._tube_hi_m - TUBE_ACTIVE_TOL_M])
        tube_active = int(np.count_nonzero(at.any(axis=0)))
        c.tube_active_steps += tube_active > 0
        return tube_active, max(0.0, float((np.abs(dev) - self._tube_hw_m).max())), at

    def _keep_multipliers(self, lam_new: np.ndarray | None, w_new: np.ndarray, lbw: np.ndarray,
                          ubw: np.ndarray, rows_at: np.ndarray | None = None) -> None:
        """The warm start's multipliers: those of the bounds the solution meets (zero without any), and of
        the tube rows' sides it meets (``rows_at``, :meth:`_tube_activity`'s; None: no rows this step)."""
        if lam_new is None:
            self._lam[:] = 0.0
            self._lam_rows[:] = 0.0
            return
        # the interior point's inactive rows carry λ ~ μ/s > 0, which would read as active to the active-set method
        self._lam[:] = lam_new
        nw = self._nw
        self._lam[:nw][w_new - lbw > ACTIVE_BOUND_TOL] = 0.0
        self._lam[nw:][ubw - w_new > ACTIVE_BOUND_TOL] = 0.0
        if rows_at is None:
            self._lam_rows[:] = 0.0  # (a step without rows: nothing to start the next rows from)
            return
        st = self._posed_tube().stages  # (the same rule for the tube's rows; off their stages none is posed)
        kept = self._lam_rows[:, st] * rows_at
        self._lam_rows[:] = 0.0
        self._lam_rows[:, st] = kept

    def _command_of(self, status: SolveStatus, w_new: np.ndarray, step_s: float, fallback_u: np.ndarray,
                    xi: np.ndarray, compensated_s: float = 0.0) -> tuple[np.ndarray, int]:
        """The input to apply (scaled) and its stage: the new plan's stage 0; late (the step over the
        deadline), the stage it plans for the instant the step ends, ``step_s`` after the state (with
        latency compensation ``step_s − compensated_s`` after the predicted state its plan starts from,
        :mod:`minmpc.service.latency`); failed, the previous plan's stage 1 (paper IV.D)."""
        self._last_late = False
        if status is SolveStatus.OK:
            self._w = w_new
            self.counters.consecutive = 0
            return self._w[self._iu[0]], 0
        if status is SolveStatus.OVERRUN:
            # Late, but computed from the newest state: a better plan than the previous one, whose stage 1
            # the old rule applied step after step (and re-initialized the guess every third step).  Apply
            # what it plans for the instant this step actually ends, and keep it as the next guess.
            self._record_failure(status)
            self.counters.consecutive = 0  # an overrun is no failure of the solution
            self._w = w_new
            if compensated_s > 0.0:  # the plan starts where the command was expected to arrive: stage 0 if it did
                j = min(int(max(step_s - compensated_s, 0.0) // self.settings.dt_s), self.horizon_steps - 1)
            else:
                j = min(max(math.ceil(step_s / self.settings.dt_s) - 1, 1), self.horizon_steps - 1)
            self._last_late = j > 0
            self.counters.late_stage_max = max(self.counters.late_stage_max, j)
            now = time.monotonic()
            if now - self._overrun_warned_at >= 1.0:  # degrading, and saying so (once a second)
                self._overrun_warned_at = now
                log.warning("RTI step took %.1f ms against the %.1f ms deadline: its plan flies from stage %d "
                            "(%d overruns so far)", 1e3 * step_s, 1e3 * self.deadline_s, j,
                            self.counters.overruns)
            return self._w[self._iu[j]], j
        self._record_failure(status)
        if self.counters.consecutive >= self.settings.max_consecutive_failures:
            log.warning("%d consecutive RTI failures: re-initializing from the current state",
                        self.counters.consecutive)
            self.initialize(xi)
            self.counters.reinitializations += 1
            self.counters.consecutive = 0
        return fallback_u, 1

    def _solve_ipm(self, q: np.ndarray, r: np.ndarray, qN: np.ndarray, x0: np.ndarray, lbw: np.ndarray,
                   ubw: np.ndarray, held: bool) -> BoundedQpResult:
        """The QP with its bounds by the compiled active-set method / interior point, into ``self._w_ipm``
        (a :class:`minmpc.riccati.BoundedQpResult`).

        Warm start: the active set from the shifted previous multipliers, factorized in the
        preparation (``held``), else with the fast path's violations (with the tube's rows: the
        boxes' shifted multipliers, the rows' of their stages and the guess' violations); for the interior point,
        the active-set method's last iterate (or the shifted previous solution, the guess) and
        the shifted multipliers (``settings.ipm.warm_dual``).
        """
        hess = self._hess
        if hess is None:
            raise RuntimeError("RtiOcp: the bounded QP solved before the cost's Hessian was factorized")
        self._w_ipm[:] = self._w
        if self._tube is not None:
            # the tube's rows: the rows solver's active-set method from the boxes' shifted multipliers and
            # the rows' of the same stages (factorized in the preparation when any was active), else also
            # the guess' violations; then if it does not settle the interior point
            held = self._rows_prepared
            lam = self._lam_rows_in if held else self._tube_lam_in()
            return self._tube_solver().solve_bounded(*hess, q, r, qN, x0, lbw, ubw, self._w_ipm,
                                                     self._tube_ipm, lam_in=lam, rows=self._tube_row_arrays(),
                                                     w_free=None if held else self._w_ipm, prepared=held)
        return self._fast_solver().solve_bounded(*hess, q, r, qN, x0, lbw, ubw, self._w_ipm,
                                                 self.settings.ipm, lam_in=self._lam,
                                                 w_free=None if held else self._w_fast, prepared=held)

    def _tube_lam_in(self) -> np.ndarray:
        """The rows solver's warm start: the boxes' shifted multipliers, then the rows' (2 nw + 2 (N+1) ng,)."""
        lam = self._lam_rows_in
        lam[: 2 * self._nw] = self._lam
        lam[2 * self._nw:] = self._lam_rows.ravel()
        return lam

    def _tube_row_arrays(self) -> tuple[np.ndarray, ...]:
        """The tube's rows as the rows solver takes them: always these arrays, so that its prepared factors
        can be checked to be theirs (Cg, Dg, lg, ug, and the L1 weights of both sides: zero for hard rows)."""
        return (self._Cg, self._Dg, self._lg, self._ug, self._zl, self._zl)

    def _solve_hpipm(self, yref: np.ndarray, yref_terminal: np.ndarray, weights: np.ndarray,
                     weights_terminal: np.ndarray, lbw: np.ndarray,
                     ubw: np.ndarray) -> tuple[SolveStatus, int, int, np.ndarray]:
        """The inequality-constrained QP by HPIPM: (status, iterations, HPIPM status code, new iterate)."""
        A, lba = self._A, self._lba
        if A is None or lba is None:
            raise RuntimeError("RtiOcp: HPIPM called before its QP data were built (prepare, _compiled_qp)")
        H, g = self._hessian_gradient(yref, yref_terminal, weights, weights_terminal)
        status, qp_iter, code = SolveStatus.OK, 0, 0
        try:
            sol = self._qp(h=H, g=g, a=A, lba=lba, uba=lba,
                           lbx=lbw, ubx=ubw, x0=self._w)
            stats = self._qp.stats()
            qp_iter = int(stats.get("iter_count", 0))
            code = int(stats.get("return_status", 0)) if isinstance(stats.get("return_status", 0), (int, float)) else 0
            w_new = np.asarray(sol["x"]).ravel()
            if not stats.get("success", False):
                status = SolveStatus.QP_FAILED
            elif not np.all(np.isfinite(w_new)):
                status = SolveStatus.NAN
        except RuntimeError as exc:  # CasADi raises RuntimeError on solver errors
            log.warning("QP solver raised: %s", exc)
            status = SolveStatus.QP_FAILED
            w_new = self._w
        return status, qp_iter, code, w_new

    def _cost_hessian(self, W: np.ndarray, WN: np.ndarray) -> CostHessian:
        """Hessian blocks Q (nx, nx), S (nx, nu), R (nu, nu), QN (nx, nx) of the LLS cost (scaled)."""
        H = self._C.T @ (W[:, None] * self._C)
        QN = self._cxN.T @ (WN[:, None] * self._cxN)
        # (contiguous blocks: each compiled solver's call would copy the views again)
        return (np.ascontiguousarray(H[:NX, :NX]), np.ascontiguousarray(H[:NX, NX:]),
                np.ascontiguousarray(H[NX:, NX:]), QN)

    def _cost_gradients(self, yref: np.ndarray, yref_terminal: np.ndarray, W: np.ndarray,
                        WN: np.ndarray) -> tuple[np.ndarray, ...]:
        """Gradients q (N, nx), r (N, nu), qN (nx,) of the LLS cost (scaled) for the references."""
        G = -(np.asarray(yref, float).reshape(self.horizon_steps, self.cost.ny) * W) @ self._C  # (N, nx + nu)
        qN = -self._cxN.T @ (WN * np.asarray(yref_terminal, float))
        return np.ascontiguousarray(G[:, :NX]), np.ascontiguousarray(G[:, NX:]), qN

    def _factorize(self, W: np.ndarray, WN: np.ndarray) -> RiccatiStatus | None:
        """Factorize for weights W, WN; None on success, else the failed status (the step goes to HPIPM)."""
        fs = self._fast_solver()
        hess = self._hess = self._cost_hessian(W, WN)
        self._rows_prepared = False
        if self.settings.qp_solver == "ipm" and self._tube is not None and (self._lam.any() or self._lam_rows.any()):
            # tube rows posed and the previous sample met some row or bound: the rows solver will take the step
            # (the fast path's plan broke a row on all but ~1 % of such steps), so its active set is what to
            # factorize, rows and all, and the fast path's factorization and solve are skipped
            if self._tube_solver().prepare_active_set(*hess, self._lbw, self._ubw, self._tube_lam_in(),
                                                      self._tube_ipm, rows=self._tube_row_arrays()):
                self._rows_prepared = True
                self._fact_w = (W.copy(), WN.copy())
                return None
        if self.settings.qp_solver == "ipm" and self._lam.any():
            # the previous sample had a bound active: factorize for its active set, shifted, so that a
            # sample whose active set stays needs only vector solves in the feedback phase
            if fs.prepare_active_set(*hess, self._lbw, self._ubw, self._lam, self.settings.ipm):
                self._fact_w = (W.copy(), WN.copy())
                return None
        status = fs.factorize(*hess)
        if status is RiccatiStatus.SOLVED:
            self._fact_w = (W.copy(), WN.copy())
            return None
        self._fact_w = None
        return status

    def _factorized_for(self, W: np.ndarray, WN: np.ndarray) -> bool:
        f, fs = self._fact_w, self._fast_solver()
        return ((fs.factorized or fs.active_set_prepared > 0 or self._rows_prepared) and f is not None
                and np.array_equal(f[0], W)
                and np.array_equal(f[1], WN))

    def prepare_weights(self, weights: np.ndarray, weights_terminal: np.ndarray) -> float:
        """Preparation, once the weights are known: factorize the fast path's Riccati recursion.

        ``weights`` (ny,), ``weights_terminal`` (nyN,) as for :meth:`feedback`.  The
        feedback phase then only runs the vector recursion (O(N nx²) instead of
        O(N nx³)); if it is called with other weights, it factorizes again
        itself (counted in :attr:`late_factorizations`).  Without the fast path
        this does nothing.  Returns seconds spent.
        """
        if not self._prepared:
            raise RuntimeError("prepare_weights() before prepare()")
        if self._fast is None:
            return 0.0
        t0 = time.perf_counter()
        self._factorize(np.array(weights, float), np.array(weights_terminal, float))
        self._factor_s = time.perf_counter() - t0
        return self._factor_s

    def _tighten_inputs(self, lbw: np.ndarray, ubw: np.ndarray, box: tuple[np.ndarray, np.ndarray]) -> None:
        lo = np.asarray(box[0], float) / self.scaling.u
        hi = np.asarray(box[1], float) / self.scaling.u
        if lo.ndim != 2 or lo.shape != hi.shape or lo.shape[1] != NU or not (1 <= lo.shape[0] <= self.horizon_steps):
            raise ValueError(f"tau_box_nm must be two (M, {NU}) arrays with 1 <= M <= {self.horizon_steps}, "
                             f"got {lo.shape} and {hi.shape}")
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(lo <= hi)):
            raise ValueError("tau_box_nm must be finite with lo <= hi")
        for i in range(lo.shape[0]):
            iu = self._iu[i]
            # clipped into ±τ_max so that the box can only tighten, and stays non-empty
            lbw[iu] = np.clip(lo[i], -1.0, 1.0)
            ubw[iu] = np.clip(hi[i], lbw[iu], 1.0)

    def set_deadline(self, deadline_s: float) -> None:
        """Change the overrun deadline (s, > 0; ``math.inf`` disables) from the next step on."""
        if not (deadline_s > 0):
            raise ValueError(f"deadline_s must be positive (math.inf disables), got {deadline_s!r}")
        self.deadline_s = deadline_s

    def _record_failure(self, status: SolveStatus) -> None:
        c = self.counters
        c.consecutive += 1
        if status is SolveStatus.QP_FAILED:
            c.qp_failures += 1
        elif status is SolveStatus.NAN:
            c.nan_solutions += 1
        elif status is SolveStatus.OVERRUN:
            c.overruns += 1

    def _hessian_gradient(self, yref: np.ndarray, yref_terminal: np.ndarray, weights: np.ndarray,
                          weights_terminal: np.ndarray) -> tuple[ca.DM, ca.DM]:
        N = self.horizon_steps
        yref = np.asarray(yref, float).reshape(N, self.cost.ny)
        return self._hg_fn(np.asarray(weights, float), np.asarray(weights_terminal, float), yref.T,
                           np.asarray(yref_terminal, float))

    def objective(self, yref: np.ndarray, yref_terminal: np.ndarray, weights: np.ndarray,
                  weights_terminal: np.ndarray, w: np.ndarray | None = None) -> float:
        """Cost of ``w`` (default the current iterate), for tests and diagnostics."""
        w = self._w if w is None else w
        N = self.horizon_steps
        X = w[self._ix]
        U = w[self._iu]
        R = X[:N] @ self._cx.T + U @ self._cu.T - np.asarray(yref).reshape(N, -1)
        Wst = np.asarray(weights, float)[None, :]
        RN = self._cxN @ X[N] - np.asarray(yref_terminal)
        return 0.5 * float(np.sum(Wst * R * R) + np.sum(np.asarray(weights_terminal) * RN * RN))

    def replace_settings(self, **changes: Any) -> OcpSettings:
        """The settings a rebuilt OCP would use; this OCP stays as built.  (``Any``: the fields' types
        differ, and ``OcpSettings.__post_init__`` checks the new values at run time.)"""
        return dataclasses.replace(self.settings, **changes)


def selection(names_all: tuple[str, ...], picked: tuple[str, ...]) -> np.ndarray:
    """Rows of the identity picking ``picked`` out of ``names_all``."""
    m = np.zeros((len(picked), len(names_all)))
    for r, n in enumerate(picked):
        m[r, names_all.index(n)] = 1.0
    return m


STATE_NAMES: tuple[str, ...] = ("x", "y", "z", "phi", "theta", "psi", "vx", "vy", "vz", "wx", "wy", "wz",
                                "omega1", "omega2", "omega3", "omega4")
INPUT_NAMES: tuple[str, ...] = ("tau1", "tau2", "tau3", "tau4")
