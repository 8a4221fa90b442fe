"""The RTI QP in compiled C: linearization, the Riccati fast path, and the bounded QP's solvers.

The RTI QP (:mod:`minmpc.ocp`) is a linear-quadratic OCP with box bounds on
the inputs (ũ ∈ [−1, 1]) and on the rotor speeds of stages 1..N.  In flight
those bounds are almost never active (the helix scenarios: Ω ≤ 0.067 kHz of
0.09, |τ| ≤ 0.090 N·m of 0.1285).  A convex QP whose *unconstrained*
minimizer (equalities only) satisfies every bound has that minimizer as its
solution, with zero bound multipliers — so the fast path solves the
equality-constrained problem exactly by the Riccati recursion, checks every
bound, and hands the step over only when one is violated.  No tolerance
is traded: the Riccati solution is the QP's exact solution (to rounding),
where an interior point stops at its tolerance.

A step with a bound active goes to :meth:`RiccatiSolver.solve_bounded`
(``csrc/rti_ipm.c``, on the same recursion with the bounds' terms on the
stage Hessians' diagonal): a warm-started primal-dual active-set method,
whose first factorization — for the previous solution's active set — can be
done in the preparation phase (:meth:`RiccatiSolver.prepare_active_set`),
then if it does not settle a Mehrotra interior point; both to KKT residuals
≤ :attr:`IpmSettings.tol` (1e-8, scaled).  HPIPM through CasADi stays in
:mod:`minmpc.ocp` as the reference and the last resort.

:class:`RiccatiSolver` owns one compiled library per dynamics (the CasADi C
code of the one-stage linearization, ``csrc/rti_riccati.c`` and
``csrc/rti_ipm.c``, built with :data:`FLAGS` and cached by :mod:`minmpc.jitcache`) and
preallocated buffers, so a step creates no Python objects beyond a few NumPy
views:

* :meth:`linearize` (preparation phase) — ``A_i`` (16×16), ``B_i`` (16×4),
  ``c_i`` (16,) of x̃_{i+1} = A_i x̃_i + B_i ũ_i + c_i at the iterate, i = 0..N−1,
  in scaled units;
* :meth:`factorize` (preparation phase, once the weights — λ — are known) —
  the matrix part of the Riccati recursion for the cost's Hessian blocks:
  P_i, the Cholesky factors of Huu_i and the gains K_i, O(N nx³);
* :meth:`solve_factored` (feedback phase) — the vector part for the cost's
  gradients (they carry the pilot's νʳ) and the measured x̃_0, the forward
  pass and the bound check, O(N nx²); returns a :class:`RiccatiStatus`;
* :meth:`solve` — both, for a cost known only in the feedback phase;
* :meth:`prepare_active_set` / :meth:`solve_bounded` — the QP with its bounds
  (above), the multipliers left in :attr:`RiccatiSolver.lam`.

The calls keep the GIL (``ctypes.PyDLL``): they are shorter than a thread
switch would cost.  Each instance's buffers are its own, so two controllers
in one process (the MI controller and the pilot emulator) never share state.
"""

from __future__ import annotations

import ctypes
import enum
import logging
import math
from dataclasses import dataclass
from importlib import resources

import casadi as ca
import numpy as np

from .jitcache import compiled_library, generate_c

log = logging.getLogger(__name__)

FLAGS: tuple[str, ...] = ("-O2", "-march=native", "-funroll-loops")
"""Fixed sizes (NX, NU #defined) and the native instruction set let gcc vectorize the 16×16 products.
Measured with gcc 12 on this Xeon (AVX-512), the factorization took 90 µs with these flags, 123 µs
without ``-funroll-loops`` and 380 µs with ``-O3`` (which unrolls and versions the fixed-size loops
into slower code)."""


class RiccatiStatus(enum.Enum):
    SOLVED = 0            # the unconstrained minimizer satisfies every bound: it is the QP's solution
    BOUND_VIOLATED = 1    # some bound is active: the inequality-constrained QP must be solved
    NOT_CONVEX = 2        # a reduced Hessian Huu was not positive definite (cannot happen for a PD cost)
    NON_FINITE = 3        # NaN or Inf in the solution


class IpmStatus(enum.Enum):
    """Outcome of :meth:`RiccatiSolver.solve_bounded` (the codes of ``mpc_ipm`` in csrc/rti_ipm.c)."""

    SOLVED = 0            # every KKT residual at or below the tolerance
    MAX_ITER = 1          # the iteration limit came first (the iterate is the last one, not a solution)
    NOT_CONVEX = 2        # a reduced Hessian of a Newton system was not positive definite
    NON_FINITE = 3        # NaN or Inf in a residual


@dataclass(frozen=True)
class IpmSettings:
    """The bounded QP's compiled solvers (csrc/rti_ipm.c): the interior point and the active-set method before it.

    ``tol`` bounds every KKT residual at the solution, in the scaled units of w: stationarity
    (the Lagrangian's gradient), the dynamics, the bounds' slack equations and the
    complementarity products s·λ; ``max_iter`` Newton iterations (each one Riccati
    factorization and two solves); ``warm_dual`` starts the multipliers from the previous
    solution's (shifted) instead of ``mu0 / s``; ``mu0`` the barrier parameter the
    multipliers start from; ``s_floor`` the smallest starting slack (a guess on or beyond a
    bound starts that far inside it).

    Before the interior point, a warm-started primal-dual active-set method (csrc/rti_ipm.c)
    is given ``active_set_factorizations`` factorizations (0: never tried): it starts from the
    previous solution's active set, holds its rows by an augmented Lagrangian with penalty
    ``active_set_rho`` (scaled units) and at most ``active_set_solves`` vector solves per
    factorization, and hands the QP to the interior point if it has not met ``tol`` by then.
    Measured on bounds-stick-steps (before the chain rule and the input-first update of
    csrc/rti_ipm.c): ρ = 1e6 left 57 of 352 bounded steps to the interior point, 1e7 74 (its
    rounding, ρ·1e-16 relative, puts a floor near 1e-8 under the stationarity residual), 1e8
    most of them; they cycled between a torque bound τ_i and the rotor-speed bound Ω_{i+1} it
    drives.  With the two rules, 22 at 4 factorizations, 16 at 6, 12 at 8: 4 stays the
    default, since a QP the method has not settled by then costs the interior point's
    iterations on top.
    """

    tol: float = 1e-8
    max_iter: int = 50
    warm_dual: bool = True
    mu0: float = 1e-2
    s_floor: float = 1e-2
    active_set_factorizations: int = 4
    active_set_rho: float = 1e6
    active_set_solves: int = 12
    active_set_rho_rows: float = 1e6

    def __post_init__(self) -> None:
        if not (math.isfinite(self.tol) and self.tol > 0):
            raise ValueError(f"IpmSettings.tol must be positive, got {self.tol!r}")
        if isinstance(self.max_iter, bool) or not (isinstance(self.max_iter, int) and self.max_iter >= 1):
            raise ValueError(f"IpmSettings.max_iter must be an integer >= 1, got {self.max_iter!r}")
        if not isinstance(self.warm_dual, bool):
            raise ValueError(f"IpmSettings.warm_dual must be a bool, got {self.warm_dual!r}")
        if not (math.isfinite(self.mu0) and self.mu0 > 0):
            raise ValueError(f"IpmSettings.mu0 must be positive, got {self.mu0!r}")
        if not (math.isfinite(self.s_floor) and self.s_floor > 0):
            raise ValueError(f"IpmSettings.s_floor must be positive, got {self.s_floor!r}")
        for name in ("active_set_factorizations", "active_set_solves"):
            v = getattr(self, name)
            if isinstance(v, bool) or not (isinstance(v, int) and v >= 0):
                raise ValueError(f"IpmSettings.{name} must be an integer >= 0, got {v!r}")
        if self.active_set_solves < 1:
            raise ValueError(f"IpmSettings.active_set_solves must be >= 1, got {self.active_set_solves!r}")
        for name in ("active_set_rho", "active_set_rho_rows"):
            v = getattr(self, name)
            if isinstance(v, bool) or not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"IpmSettings.{name} must be positive, got {v!r}")


@dataclass(frozen=True)
class BoundedQpResult:
    """One bounded solve: ``status``, ``iterations`` (factorizations: the interior point's Newton
    iterations plus the active-set method's), the final KKT residuals (scaled, max norms):
    ``stationarity``, ``equality`` (dynamics and x0), ``inequality`` (slack equations, or the
    bounds' violation for the active-set method), ``complementarity`` (max s·λ); ``method``
    which solved it, ``"active-set"`` or ``"ipm"``; ``max_slack`` the largest slack ξ of a soft
    general row at the solution (its violation in the row's scaled units; 0 when no row is soft
    or none is violated)."""

    status: IpmStatus
    iterations: int
    stationarity: float
    equality: float
    inequality: float
    complementarity: float
    method: str = "ipm"
    active_set_iterations: int = 0
    max_slack: float = 0.0


def _source(lin: ca.Function, nx: int, nu: int) -> str:
    csrc = resources.files("minmpc").joinpath("csrc")
    body = csrc.joinpath("rti_riccati.c").read_text()
    ipm = csrc.joinpath("rti_ipm.c").read_text()  # uses rti_riccati.c's static helpers: one translation unit
    return f"{generate_c(lin)}\n#define NX {nx}\n#define NU {nu}\n{body}\n{ipm}"


class RiccatiSolver:
    """Compiled linearization + Riccati solve for ``horizon_steps`` stages of ``lin`` (module docstring).

    ``lin(x̃ (nx,), ũ (nu,)) -> (F̃ (nx,), ∂F̃/∂[x̃; ũ] (nx, nx+nu) dense)`` is the scaled one-stage
    linearization; it must be named ``rti_lin`` (the C code calls it by that name).
    """

    def __init__(self, lin: ca.Function, horizon_steps: int, nx: int, nu: int, general_rows: int = 0) -> None:
        if lin.name() != "rti_lin":
            raise ValueError(f"the linearization must be named 'rti_lin', got {lin.name()!r}")
        if isinstance(general_rows, bool) or not (isinstance(general_rows, int) and general_rows >= 0):
            raise ValueError(f"general_rows must be an integer >= 0, got {general_rows!r}")
        self.N, self.nx, self.nu = int(horizon_steps), int(nx), int(nu)
        self.ng = general_rows
        path = compiled_library("rti_riccati", _source(lin, nx, nu), FLAGS)
        self._lib_path = str(path)  # (the code's identity: the cache names a library by its source's hash)
        # PyDLL keeps the GIL during the calls (0.05-0.3 ms): with CDLL a telemetry thread took the GIL
        # meanwhile and each call waited for it back (measured in the service: linearization 0.06 -> 0.22 ms)
        self._lib = ctypes.PyDLL(str(path))
        lp = ctypes.POINTER(ctypes.c_longlong)
        self._lib.mpc_lin_work.argtypes = [lp, lp]
        # Buffers go in as plain addresses (c_void_p from ndarray.ctypes.data): ctypes converts an int in
        # ~0.1 us where a POINTER(c_double) from data_as costs ~1.5 us, and a call takes up to 24 of them.
        vp = ctypes.c_void_p
        self._lib.mpc_lin.argtypes = [ctypes.c_int] + [vp] * 7
        self._lib.mpc_factor.argtypes = [ctypes.c_int] + [vp] * 10
        self._lib.mpc_solve.argtypes = [ctypes.c_int] + [vp] * 15
        self._lib.mpc_ipm_work.argtypes = [ctypes.c_int, ctypes.c_int, lp, lp]
        self._lib.mpc_ipm.argtypes = [ctypes.c_int] + [vp] * 13 + [ctypes.c_int] + [vp] * 16
        self._lib.mpc_pdas.argtypes = [ctypes.c_int] + [vp] * 13 + [ctypes.c_int] + [vp] * 16
        self._lib.mpc_pdas_prepare.argtypes = [ctypes.c_int] + [vp] * 9 + [ctypes.c_int] + [vp] * 13
        for f in (self._lib.mpc_lin_work, self._lib.mpc_lin, self._lib.mpc_factor, self._lib.mpc_solve,
                  self._lib.mpc_ipm_work, self._lib.mpc_ipm, self._lib.mpc_pdas,
                  self._lib.mpc_pdas_prepare):
            f.restype = ctypes.c_int
        sz_iw, sz_w = ctypes.c_longlong(), ctypes.c_longlong()
        if self._lib.mpc_lin_work(ctypes.byref(sz_iw), ctypes.byref(sz_w)) != 0:
            raise RuntimeError("rti_lin has an unexpected signature")
        N = self.N
        self.A = np.zeros((N, nx, nx))
        self.B = np.zeros((N, nx, nu))
        self.c = np.zeros((N, nx))
        self.P = np.zeros((N + 1, nx, nx))
        self.L = np.zeros((N, nu, nu))
        self.Hux = np.zeros((N, nu, nx))
        self.K = np.zeros((N, nu, nx))
        self.k = np.zeros((N, nu))
        self._iw = np.zeros(max(int(sz_iw.value), 1), dtype=np.int64)
        self._work = np.zeros(max(int(sz_w.value), 1))
        self._linearized = False
        self._factorized = False
        # the interior point's own factors and workspace: the fast path's factors stay valid beside it
        nd, ni = ctypes.c_longlong(), ctypes.c_longlong()
        self._lib.mpc_ipm_work(N, self.ng, ctypes.byref(nd), ctypes.byref(ni))
        self._ipm_P = np.zeros((N + 1, nx, nx))
        self._ipm_L = np.zeros((N, nu, nu))
        self._ipm_Hux = np.zeros((N, nu, nx))
        self._ipm_K = np.zeros((N, nu, nx))
        self._ipm_work = np.zeros(int(nd.value))
        self._ipm_iwork = np.zeros(int(ni.value), dtype=np.intc)
        self._ipm_stats = np.zeros(7)
        self._ipm_opt = np.zeros(6)  # (mpc_ipm reads the first five)
        self._w_as = np.zeros(N * (nx + nu) + nx)
        self._held = 0  # rows of the active set factorized by prepare_active_set for this linearization
        n_lam = self._n_lam = 2 * (N * (nx + nu) + nx) + 2 * (N + 1) * self.ng
        self._lam_warm = np.zeros(n_lam)
        self.lam = np.zeros(n_lam)
        """The last :meth:`solve_bounded`'s multipliers: lower bounds of w at [0, nw), upper at [nw, 2 nw),
        then the general rows' lower sides (N+1, ng) and upper sides (N+1, ng), flattened."""
        self._no_rows = np.zeros(1)  # stands in for the general rows' arrays when there are none
        self._zero_weights = np.zeros((N + 1, self.ng))  # every general row hard
        self._rows_in: tuple[np.ndarray, ...] = ()  # the last call's rows, alive while the C code reads them
        self._rows_ptr: tuple[int, ...] = ()  # their addresses
        self._held_rows: tuple[np.ndarray, ...] | None = None  # the rows prepare_active_set factorized for

        def ptr(a: np.ndarray) -> int:
            return a.ctypes.data

        self._ptr = ptr
        self._defect = np.zeros(1)  # mpc_lin's largest shooting defect of the last linearization
        self._p_lin = (ptr(self.A), ptr(self.B), ptr(self.c), ptr(self._iw), ptr(self._work), ptr(self._defect))
        self._p_fac_lin = (ptr(self.A), ptr(self.B))
        self._p_fac_out = (ptr(self.P), ptr(self.L), ptr(self.Hux), ptr(self.K))
        self._p_sol = (ptr(self.A), ptr(self.B), ptr(self.c), ptr(self.P), ptr(self.L), ptr(self.Hux),
                       ptr(self.K))
        self._p_ipm_fac = (ptr(self._ipm_P), ptr(self._ipm_L), ptr(self._ipm_Hux), ptr(self._ipm_K),
                           ptr(self._ipm_work), ptr(self._ipm_iwork), ptr(self._ipm_stats))

    def linearize(self, w: np.ndarray) -> None:
        """Preparation: A_i, B_i, c_i at the iterate ``w`` (N (nx+nu) + nx,) scaled; fills :attr:`A`,
        :attr:`B`, :attr:`c` and :attr:`defect`."""
        w = np.ascontiguousarray(w, dtype=float)
        self._factorized = False  # the factors belong to the previous linearization
        self._held = 0
        if self._lib.mpc_lin(self.N, self._ptr(w), *self._p_lin) != 0:
            self._linearized = False
            raise RuntimeError("rti_lin failed")
        self._linearized = True

    def linearize_like(self, other: "RiccatiSolver") -> None:
        """Preparation: take ``other``'s linearization (A_i, B_i, c_i and the defect) instead of computing it
        again: the same iterate through the same dynamics (two solvers of one OCP, the box-only one and the
        one with general rows, linearize one guess; copying is ~15 µs where :meth:`linearize` is ~140 µs).
        ``other`` must be linearized and built from the same code (the same compiled library)."""
        if other is self:
            return
        if not other._linearized:
            raise RuntimeError("RiccatiSolver.linearize_like(): the other solver is not linearized")
        if other._lib_path != self._lib_path or (other.N, other.nx, other.nu) != (self.N, self.nx, self.nu):
            raise ValueError("RiccatiSolver.linearize_like(): the other solver has other dynamics or sizes")
        self._factorized = False  # the factors belong to the previous linearization
        self._held = 0
        np.copyto(self.A, other.A)
        np.copyto(self.B, other.B)
        np.copyto(self.c, other.c)
        self._defect[0] = other._defect[0]
        self._linearized = True

    @property
    def defect(self) -> float:
        """The last linearized iterate's largest shooting defect max_i ‖F(x̄_i, ū_i) − x̄_{i+1}‖∞, scaled units
        (0 for an iterate that is a trajectory of the model), computed where F is, in the linearization."""
        if not self._linearized:
            raise RuntimeError("RiccatiSolver.defect before linearize()")
        return float(self._defect[0])

    @property
    def factorized(self) -> bool:
        """True once :meth:`factorize` ran on the current linearization."""
        return self._factorized

    def factorize(self, Q: np.ndarray, S: np.ndarray, R: np.ndarray, QN: np.ndarray) -> RiccatiStatus:
        """Preparation: the matrix recursion for the cost's Hessian blocks (scaled units).

        ``Q`` (nx, nx), ``S`` (nx, nu), ``R`` (nu, nu), ``QN`` (nx, nx) of the cost
        ``Σ ½[x;u]'[Q S; S' R][x;u] + ½x_N'QN x_N`` (+ the linear terms given to
        :meth:`solve_factored`).  Returns SOLVED, or NOT_CONVEX if some reduced
        Hessian Huu_i is not positive definite (then nothing is factorized).
        """
        if not self._linearized:
            raise RuntimeError("RiccatiSolver.factorize() before linearize()")
        arrs = [np.ascontiguousarray(a, dtype=float) for a in (Q, S, R, QN)]
        code = self._lib.mpc_factor(self.N, *self._p_fac_lin, *(self._ptr(a) for a in arrs), *self._p_fac_out)
        self._factorized = code == 0
        return RiccatiStatus(code)

    def solve_factored(self, q: np.ndarray, r: np.ndarray, qN: np.ndarray, x0: np.ndarray, lbw: np.ndarray,
                       ubw: np.ndarray, w_out: np.ndarray) -> RiccatiStatus:
        """Feedback: the LQ solution for the factorized Hessian, gradients ``q`` (N, nx), ``r`` (N, nu),
        ``qN`` (nx,) and initial state ``x0`` (nx,), into ``w_out``; then the bound check against
        ``lbw``/``ubw`` (every entry of w but x0)."""
        if not self._factorized:
            raise RuntimeError("RiccatiSolver.solve_factored() before factorize()")
        arrs = [np.ascontiguousarray(a, dtype=float) for a in (q, r, qN, x0, lbw, ubw)]
        code = self._lib.mpc_solve(self.N, *self._p_sol, *(self._ptr(a) for a in arrs), self._ptr(self.k),
                                   self._ptr(w_out))
        return RiccatiStatus(code)

    def solve(self, Q: np.ndarray, S: np.ndarray, R: np.ndarray, QN: np.ndarray, q: np.ndarray, r: np.ndarray,
              qN: np.ndarray, x0: np.ndarray, lbw: np.ndarray, ubw: np.ndarray,
              w_out: np.ndarray) -> RiccatiStatus:
        """:meth:`factorize` then :meth:`solve_factored`: the whole LQ solve and the bound check.

        Cost ``Σ ½[x;u]'[Q S; S' R][x;u] + q_i'x + r_i'u + ½x_N'QN x_N + qN'x_N`` in scaled units:
        ``Q`` (nx, nx), ``S`` (nx, nu), ``R`` (nu, nu), ``QN`` (nx, nx), ``q`` (N, nx), ``r`` (N, nu),
        ``qN`` (nx,); ``lbw``/``ubw`` the bounds of every entry of w (those of x0 are not checked).
        """
        status = self.factorize(Q, S, R, QN)
        if status is not RiccatiStatus.SOLVED:
            return status
        return self.solve_factored(q, r, qN, x0, lbw, ubw, w_out)

    @property
    def active_set_prepared(self) -> int:
        """The size of the active set :meth:`prepare_active_set` factorized for (0: none)."""
        return self._held

    def prepare_active_set(self, Q: np.ndarray, S: np.ndarray, R: np.ndarray, QN: np.ndarray, lbw: np.ndarray,
                           ubw: np.ndarray, lam: np.ndarray, settings: IpmSettings = IpmSettings(),
                           rows: tuple[np.ndarray, ...] | None = None) -> int:
        """Preparation: factorize for the active set of the multipliers ``lam``, held by the
        active-set method's penalty (``settings.active_set_rho``).

        ``lam`` (2 nw,) without general rows, (2 nw + 2 (N+1) ng,) with them (:attr:`lam`'s layout);
        ``rows`` as for :meth:`solve_bounded`, required when the solver has general rows: the rows
        with a positive multiplier join the set (held, or priced at their weight).  Returns its size;
        0 (``lam`` has no active row, or a reduced Hessian was not positive definite) means nothing
        was prepared and the plain :meth:`factorize` applies.  :meth:`solve_bounded` with
        ``prepared=True`` then starts from these factors; with rows it must get the very arrays
        given here (their matrices and weights unchanged: the factors hold them; the bounds may
        move, on the same sides).
        """
        if not self._linearized:
            raise RuntimeError("RiccatiSolver.prepare_active_set() before linearize()")
        if lam.shape != (self._n_lam,):
            raise ValueError(f"prepare_active_set: lam must have shape ({self._n_lam},), got {lam.shape}")
        p_rows = self._row_pointers(rows, "prepare_active_set")
        self._set_pdas_opt(settings, prefactored=True)
        self._lam_warm[:] = lam
        arrs = [np.ascontiguousarray(a, dtype=float) for a in (Q, S, R, QN, lbw, ubw)]
        n = self._lib.mpc_pdas_prepare(self.N, self._ptr(self.A), self._ptr(self.B), *(self._ptr(a) for a in arrs),
                                       self._ptr(self._lam_warm), self.ng, *p_rows, self._ptr(self._ipm_opt),
                                       *self._p_ipm_fac[:6])
        self._held = max(int(n), 0)
        self._held_rows = self._rows_in if self._held and self.ng else None
        return self._held

    def _set_pdas_opt(self, st: IpmSettings, prefactored: bool) -> None:
        """The active-set method's options for the C code (csrc/rti_ipm.c, mpc_pdas' ``opt``)."""
        self._ipm_opt[:] = (st.tol, st.active_set_factorizations, st.active_set_rho, st.active_set_solves,
                            1.0 if prefactored else 0.0, st.active_set_rho_rows)

    def _row_pointers(self, rows: tuple[np.ndarray, ...] | None,
                      caller: str = "solve_bounded") -> tuple[int, ...]:
        """The general rows checked and made contiguous: the six addresses for the C solvers.  The arrays are
        kept alive in ``self._rows_in``; the same arrays as the last call's (a caller's own buffers, step after
        step) skip the conversions and the shape checks."""
        ng = self.ng
        if not ng:
            if rows is not None:
                raise ValueError(f"{caller}: rows given to a solver built without general rows")
            return (self._ptr(self._no_rows),) * 6
        if rows is None or len(rows) not in (4, 6):
            raise ValueError(f"{caller}: this solver has {ng} general rows per stage; pass "
                             "rows=(Cg, Dg, lg, ug) or (Cg, Dg, lg, ug, zl, zu)")
        if len(rows) == 4:
            rows = (*rows, self._zero_weights, self._zero_weights)
        prev = self._rows_in
        if not (len(prev) == 6 and all(a is b for a, b in zip(rows, prev))):
            shapes = ((self.N + 1, ng, self.nx), (self.N + 1, ng, self.nu)) + ((self.N + 1, ng),) * 4
            rows = tuple(np.ascontiguousarray(a, dtype=float) for a in rows)
            for name, a, shp in zip(("Cg", "Dg", "lg", "ug", "zl", "zu"), rows, shapes):
                if a.shape != shp:
                    raise ValueError(f"{caller}: {name} must have shape {shp}, got {a.shape}")
            self._rows_in = rows
            self._rows_ptr = tuple(self._ptr(a) for a in rows)
        rows = self._rows_in
        for name, a in zip(("zl", "zu"), rows[4:]):
            # (min >= 0 and max < inf: false for a NaN too; two reductions, the weights change step by step)
            if not (float(a.min()) >= 0.0 and float(a.max()) < math.inf):
                raise ValueError(f"{caller}: the L1 weights {name} must be finite and >= 0")
            if rows[5] is rows[4]:
                break
        return self._rows_ptr

    def solve_bounded(self, Q: np.ndarray, S: np.ndarray, R: np.ndarray, QN: np.ndarray, q: np.ndarray,
                      r: np.ndarray, qN: np.ndarray, x0: np.ndarray, lbw: np.ndarray, ubw: np.ndarray,
                      w_io: np.ndarray, settings: IpmSettings = IpmSettings(),
                      lam_in: np.ndarray | None = None, w_free: np.ndarray | None = None,
                      prepared: bool = False, rows: tuple[np.ndarray, ...] | None = None) -> BoundedQpResult:
        """The QP with its bounds: the active-set method, then if needed the interior point (csrc/rti_ipm.c).

        Cost and dynamics as for :meth:`solve`; ``lbw``/``ubw`` (nw,) the bounds of every entry of w
        (±inf: none; those of x0 are ignored, x0 is fixed).  ``w_io`` (nw,): in, the interior
        point's primal guess (any point: the slacks absorb a violated bound); out, the solution
        (or the last iterate if not SOLVED).  ``lam_in`` the multipliers of the previous solution, shifted
        (:attr:`lam`'s layout: lower bounds at [0, nw), upper at [nw, 2 nw), then with general rows
        their lower and upper sides): the active set to start
        from, and the interior point's start when ``settings.warm_dual``.  ``w_free`` (nw,) the
        unconstrained solution (the fast path's), whose violations join the starting active set;
        ``prepared`` starts instead from :meth:`prepare_active_set`'s set and factors (its
        ``lam_in`` must be the one given there); with neither the active-set method is not
        tried.  The solution's multipliers are left in :attr:`lam`.

        ``rows`` = (Cg (N+1, ng, nx), Dg (N+1, ng, nu), lg (N+1, ng), ug (N+1, ng)[, zl (N+1, ng),
        zu (N+1, ng)]): the general per-stage rows lg ≤ Cg_i x_i + Dg_i u_i ≤ ug (±inf: that side
        absent; stage N's Dg is ignored), required when the solver was built with
        ``general_rows`` > 0.  ``zl``/``zu`` (default 0: hard) soften a side with that L1 weight
        (> 0, scaled cost per scaled unit of violation): the row may then be violated at that
        price, so the QP stays feasible, and where the hard QP is feasible and the weight exceeds
        its multiplier the solution is the hard one (an exact penalty); ``max_slack`` of the
        result reports the largest violation.  Both solvers take the rows (the active-set method
        holds a row by ρ d d' and prices a soft side whose multiplier reaches its weight).  With
        ``prepared=True`` the rows must be the arrays :meth:`prepare_active_set` was given (its
        factors hold their ρ d d'; a ValueError otherwise).
        """
        if not self._linearized:
            raise RuntimeError("RiccatiSolver.solve_bounded() before linearize()")
        if w_io.dtype != np.float64 or not w_io.flags.c_contiguous:
            raise ValueError("solve_bounded: w_io must be a contiguous float64 array")
        st = settings
        ng = self.ng
        p_rows = self._row_pointers(rows)
        if prepared and ng and self._held and self._held_rows is not self._rows_in:
            raise ValueError("solve_bounded(prepared=True): the rows are not the arrays prepare_active_set "
                             "factorized for")
        if lam_in is None:
            self._lam_warm[:] = 0.0
        else:
            self._lam_warm[:] = lam_in
        arrs = [np.ascontiguousarray(a, dtype=float) for a in (Q, S, R, QN, q, r, qN, x0, lbw, ubw)]
        head = (self.N, self._ptr(self.A), self._ptr(self.B), self._ptr(self.c), *(self._ptr(a) for a in arrs),
                self._ptr(self._ipm_opt))
        s = self._ipm_stats
        n_as, code = 0, -1
        if prepared and not self._held:
            raise RuntimeError("solve_bounded(prepared=True) without a prepared active set")
        if prepared or (w_free is not None and st.active_set_factorizations > 0):
            self._set_pdas_opt(st, prefactored=prepared)
            self.lam[:] = self._lam_warm
            w_as = self._w_as
            if not prepared:
                w_as[:] = w_free
            self._held = 0  # the factors change from here on
            code = self._lib.mpc_pdas(*head[:14], ng, *p_rows, head[14], self._ptr(w_as), self._ptr(self.lam),
                                      *self._p_ipm_fac)
            n_as = int(s[0])
            if code == 0:
                w_io[:] = w_as
                return BoundedQpResult(IpmStatus.SOLVED, n_as, float(s[1]), float(s[2]), float(s[3]),
                                       float(s[4]), "active-set", n_as, float(s[6]))
        self._ipm_opt[:] = (st.tol, st.max_iter, 1.0 if st.warm_dual else 0.0, st.mu0, st.s_floor, 0.0)
        if code == 1:
            # the active-set method ran out of factorizations: its last iterate (the solution for its last
            # working set) and that set's multipliers (left in self.lam when its rows were met, else the
            # shifted ones are) are a closer start than the guess and the shifted multipliers
            # (bounds-stick-steps: 6.6 instead of 9.3 iterations on average)
            w_io[:] = self._w_as
        else:
            self.lam[:] = self._lam_warm
        code = self._lib.mpc_ipm(*head[:14], ng, *p_rows, head[14], self._ptr(w_io), self._ptr(self.lam),
                                 *self._p_ipm_fac)
        return BoundedQpResult(IpmStatus(code), n_as + int(s[0]), float(s[1]), float(s[2]), float(s[3]),
                               float(s[4]), "ipm", n_as, float(s[6]))
