"""The bounded RTI QP's compiled solvers (csrc/rti_ipm.c: warm-started active set, interior point) against HPIPM.

The QPs are recorded in the test from a closed loop on the shipped ``bounds-stick-steps``
scenario (full-stick steps and reversals: the rotor-speed and torque bounds bind on about a
quarter of the steps), flown with HPIPM as the bounded solver at a tight tolerance, so that
each recorded QP comes with HPIPM's solution.

Tolerances, and why:
* HPIPM reference at ``qp_tol`` = 1e-7, mode ``speed`` (200 iterations allowed): the tightest
  residual tolerance at which HPIPM converges on every recorded QP (at 1e-8 ``speed``, and
  ``speed_abs`` below 1e-8, it stalls at the iteration limit); its solutions are then within
  ~1.2e-7 of ours in the scaled variables (O(1)), so "within 1e-6" leaves a decade of margin.
  (At ``speed_abs`` 1e-8 HPIPM stops up to 8e-5 from the optimum: our solutions have a lower
  cost there and are feasible, which is how the reference was chosen.)
* the compiled solvers' own tolerance: every KKT residual ≤ 1e-8 (scaled), re-checked here in
  NumPy from the returned primal and multipliers with an independent implementation of the
  same definitions; 1e-10 is added for the rounding of the re-computation (entries O(10³)).
* same active set: a bound is active in a solution when the entry is within 1e-7 of it; an
  entry active in one solution must be within 1e-6 of its bound in the other (both solvers'
  errors are ≤ 1.2e-7, and the recorded QPs have inactive gaps down to ~1e-6, so a single
  threshold would compare rounding).
* closed loop, our solver vs HPIPM (default 1e-6) over the whole scenario: within 1e-4 m in
  position and 1e-4 in λ, the issue's criterion for any QP shortcut (measured: 5e-9 m).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from minmpc.inproc import ClosedLoop, RunOptions
from minmpc.model import QuadrotorModel, QuadrotorParams, StateIndex, hover_state
from minmpc.ocp import OcpSettings, QpPath, SettingsLocked, SolveStatus
from minmpc.riccati import IpmSettings, IpmStatus
from minmpc.service.controller import MiSettings, MixedInitiativeController
from minmpc.sim.scenario import builtin_scenario, load_scenario

N, NX, NU = 50, 16, 4
NZ = NX + NU
TOL = 1e-8
RECORD_STEPS = 500


@pytest.fixture(scope="module")
def recorded():
    """(controller whose compiled solver is reused, list of QPs with HPIPM's solutions at 1e-7)."""
    sc = load_scenario(builtin_scenario("bounds-stick-steps"))
    ocp_settings = dataclasses.replace(OcpSettings(), deadline_s=math.inf, qp_solver="hpipm", qp_tol=1e-7,
                                       qp_max_iter=200)
    loop = ClosedLoop(sc, RunOptions(steps=RECORD_STEPS, deadline_s=math.inf, write_log=False,
                                     stop_on_collision=False), mi_settings=MiSettings(ocp=ocp_settings))
    ocp = loop.controller.ocp
    qps = []
    inner = ocp._solve_hpipm

    def record(yref, yterm, W, WN, lbw, ubw):
        out = inner(yref, yterm, W, WN, lbw, ubw)
        W, WN = np.asarray(W, float), np.asarray(WN, float)
        qps.append(dict(hess=ocp._cost_hessian(W, WN), grads=ocp._cost_gradients(yref, yterm, W, WN),
                        lin=(ocp._fast.A.copy(), ocp._fast.B.copy(), ocp._fast.c.copy()),
                        x0=lbw[ocp._ix[0]].copy(), lbw=lbw.copy(), ubw=ubw.copy(), guess=ocp._w.copy(),
                        w_free=ocp._w_fast.copy(), status=out[0], w_ref=out[3].copy()))
        return out

    ocp._solve_hpipm = record
    loop.run(None)
    assert all(d["status"] is SolveStatus.OK for d in qps), "HPIPM did not converge at 1e-7 on a recorded QP"
    solver = MixedInitiativeController(QuadrotorModel(), MiSettings(ocp=OcpSettings(deadline_s=math.inf))).build()
    return solver, qps


def _solve(solver, d, settings: IpmSettings, active_set_first: bool):
    rs = solver.ocp._fast
    rs.A[:], rs.B[:], rs.c[:] = d["lin"]
    rs._linearized = True  # the recorded linearization stands in for linearize()
    w = d["guess"].copy()
    res = rs.solve_bounded(*d["hess"], *d["grads"], d["x0"], d["lbw"], d["ubw"], w, settings,
                           w_free=d["w_free"] if active_set_first else None)
    return res, w, rs.lam.copy()


def _active(w, d, delta):
    lo = w - d["lbw"] <= delta
    hi = d["ubw"] - w <= delta
    lo[:NX] = hi[:NX] = False  # x0 is fixed, not bounded
    return lo, hi


def _kkt_residuals(d, w, lam, extra=None):
    """Stationarity, equality, inequality (bound violation), complementarity, dual infeasibility: max norms,
    scaled (NumPy).  ``extra`` = (Cg (N+1, 1, nx), λ (N+1,)) adds one upper-sided pure-state row per stage."""
    Q, S, R, QN = d["hess"]
    q, r, qN = d["grads"]
    A, B, c = d["lin"]
    nw = N * NZ + NX
    X = np.vstack([w[i * NZ:i * NZ + NX] for i in range(N + 1)])
    U = np.vstack([w[i * NZ + NX:(i + 1) * NZ] for i in range(N)])
    g = np.zeros(nw)  # the Lagrangian's gradient without the dynamics' term
    for i in range(N):
        g[i * NZ:i * NZ + NX] = Q @ X[i] + S @ U[i] + q[i]
        g[i * NZ + NX:(i + 1) * NZ] = S.T @ X[i] + R @ U[i] + r[i]
    g[N * NZ:] = QN @ X[N] + qN
    g -= lam[:nw] - lam[nw:]
    if extra is not None:  # an upper row σ = −1: + λ c on the x-part of its stage
        Cg, lam_r = extra
        for i in range(N + 1):
            g[i * NZ:i * NZ + NX] += lam_r[i] * Cg[i, 0]
    # co-states that make the x-rows exact (x0's row belongs to the fixed initial state)
    pi = np.zeros((N, NX))
    pi[N - 1] = g[N * NZ:]
    for i in range(N - 1, 0, -1):
        pi[i - 1] = g[i * NZ:i * NZ + NX] + A[i].T @ pi[i]
    stat = max(float(np.max(np.abs(g[i * NZ + NX:(i + 1) * NZ] + B[i].T @ pi[i]))) for i in range(N))
    eq = max(float(np.max(np.abs(A[i] @ X[i] + B[i] @ U[i] + c[i] - X[i + 1]))) for i in range(N))
    eq = max(eq, float(np.max(np.abs(X[0] - d["x0"]))))
    ineq = max(float(np.max(d["lbw"][NX:] - w[NX:])), float(np.max(w[NX:] - d["ubw"][NX:])), 0.0)
    lo, hi = np.isfinite(d["lbw"]), np.isfinite(d["ubw"])
    lo[:NX] = hi[:NX] = False
    comp = max(float(np.max(lam[:nw][lo] * np.abs(w[lo] - d["lbw"][lo]))),
               float(np.max(lam[nw:][hi] * np.abs(d["ubw"][hi] - w[hi]))))
    assert not np.any(lam[:nw][~lo]) and not np.any(lam[nw:][~hi])  # no multiplier without a bound
    dual = -min(float(lam.min()), 0.0)
    return stat, eq, ineq, comp, dual


@pytest.mark.parametrize("method", ["ipm", "active-set-first"])
def test_bounded_qps_agree_with_hpipm(recorded, method):
    solver, qps = recorded
    assert len(qps) >= 50, f"only {len(qps)} bounded QPs in {RECORD_STEPS} steps"
    settings = IpmSettings(active_set_factorizations=0) if method == "ipm" else IpmSettings()
    worst_dw, worst_res, by_active_set = 0.0, 0.0, 0
    for k, d in enumerate(qps):
        res, w, lam = _solve(solver, d, settings, method != "ipm")
        assert res.status is IpmStatus.SOLVED, (k, res)
        by_active_set += res.method == "active-set"
        worst_res = max(worst_res, res.stationarity, res.equality, res.inequality, res.complementarity)
        worst_dw = max(worst_dw, float(np.max(np.abs(w - d["w_ref"]))))
        for ours, ref in zip(_active(w, d, 1e-7), _active(d["w_ref"], d, 1e-6)):
            assert not np.any(ours & ~ref), f"QP {k}: bound active in ours, inactive in HPIPM's"
        for ref, ours in zip(_active(d["w_ref"], d, 1e-7), _active(w, d, 1e-6)):
            assert not np.any(ref & ~ours), f"QP {k}: bound active in HPIPM's, inactive in ours"
        assert any(a.any() for a in _active(w, d, 1e-7)), f"QP {k}: no bound active"
    print(f"\n{method}: {len(qps)} QPs, max |w - w_hpipm| = {worst_dw:.2e}, max reported KKT residual "
          f"{worst_res:.1e}, {by_active_set} solved by the active-set method")
    assert worst_dw < 1e-6
    assert worst_res <= TOL
    if method != "ipm":
        assert by_active_set >= len(qps) // 3  # cold here (no previous active set): in flight it takes ~80 %


@pytest.mark.parametrize("method", ["ipm", "active-set-first"])
def test_kkt_residuals_rechecked_independently(recorded, method):
    solver, qps = recorded
    settings = IpmSettings(active_set_factorizations=0) if method == "ipm" else IpmSettings()
    worst = np.zeros(5)
    for d in qps[::3]:
        res, w, lam = _solve(solver, d, settings, method != "ipm")
        assert res.status is IpmStatus.SOLVED
        worst = np.maximum(worst, _kkt_residuals(d, w, lam))
    print(f"\n{method}: stationarity {worst[0]:.1e}, equality {worst[1]:.1e}, inequality {worst[2]:.1e}, "
          f"complementarity {worst[3]:.1e}, dual infeasibility {worst[4]:.1e}")
    assert np.all(worst <= TOL + 1e-10)


def test_prepared_active_set_gives_the_cold_solution(recorded):
    """The preparation phase's factorization for the previous active set is only a warm start."""
    solver, qps = recorded
    rs = solver.ocp._fast
    d = qps[len(qps) // 2]
    _, w_cold, lam_cold = _solve(solver, d, IpmSettings(), True)
    nw = N * NZ + NX
    lam_cold[:nw][w_cold - d["lbw"] > 1e-6] = 0.0  # as RtiOcp keeps them for the warm start
    lam_cold[nw:][d["ubw"] - w_cold > 1e-6] = 0.0
    rs.A[:], rs.B[:], rs.c[:] = d["lin"]
    assert rs.prepare_active_set(*d["hess"], d["lbw"], d["ubw"], lam_cold) > 0
    w = d["guess"].copy()
    res = rs.solve_bounded(*d["hess"], *d["grads"], d["x0"], d["lbw"], d["ubw"], w, IpmSettings(),
                           lam_in=lam_cold, prepared=True)
    assert res.status is IpmStatus.SOLVED and res.method == "active-set" and res.iterations == 0
    assert float(np.max(np.abs(w - w_cold))) < 1e-9
    with pytest.raises(RuntimeError, match="without a prepared active set"):
        rs.solve_bounded(*d["hess"], *d["grads"], d["x0"], d["lbw"], d["ubw"], w, IpmSettings(), prepared=True)


def _bounded_step(c: MixedInitiativeController):
    """One RTI step with a ±1 mN·m torque box around hover: the box binds at once."""
    P = QuadrotorParams()
    xi = hover_state(P, pos_m=np.array([0.19, 0.01, 1.005]))
    xi[StateIndex.VEL_BODY] = (0.02, 0.1, 0.01)
    t = np.arange(N + 1) * 0.015
    eta = np.stack([0.2 * np.cos(0.8 * t), 0.2 * np.sin(0.8 * t), 1.0 + 0.05 * t], axis=1)
    nu = np.array([0.05, -0.04, *(P.omega_hover_khz * np.array([1.01, 0.99, 1.0, 1.0]))])
    hover = np.full(NU, P.tau_hover_nm)
    box = (np.tile(hover - 0.001, (N, 1)), np.tile(hover + 0.001, (N, 1)))
    c.initialize(xi)
    c.prepare()
    return c.feedback(xi, 0.6, eta, nu, tau_box_nm=box)


def test_a_failed_bounded_solve_goes_to_hpipm_and_is_counted():
    ocp = OcpSettings(deadline_s=math.inf, ipm=IpmSettings(max_iter=1, active_set_factorizations=0))
    c = MixedInitiativeController(QuadrotorModel(), MiSettings(ocp=ocp)).build()
    r = _bounded_step(c)
    assert r.status is SolveStatus.OK and r.qp_path is QpPath.HPIPM
    assert c.ocp.counters.ipm_failures == 1 and c.ocp.counters.ipm_solves == 0
    ok = MixedInitiativeController(QuadrotorModel(), MiSettings(ocp=OcpSettings(deadline_s=math.inf))).build()
    r_ok = _bounded_step(ok)
    assert r_ok.qp_path in (QpPath.ACTIVE_SET, QpPath.IPM) and r_ok.active_bounds > 0
    assert ok.ocp.counters.ipm_failures == 0
    np.testing.assert_allclose(r.tau_nm, r_ok.tau_nm, rtol=0, atol=1e-5 * QuadrotorParams().tau_max_nm)


def test_settings_are_validated_and_locked():
    with pytest.raises(ValueError, match="OcpSettings.qp_solver"):
        OcpSettings(qp_solver="qpoases")
    with pytest.raises(ValueError, match="OcpSettings.ipm"):
        OcpSettings(ipm={"tol": 1e-8})
    for field, bad in (("tol", 0.0), ("max_iter", 0), ("warm_dual", 1), ("mu0", -1.0), ("s_floor", math.nan),
                       ("active_set_factorizations", -1), ("active_set_rho", 0.0), ("active_set_solves", 0),
                       ("active_set_rho_rows", math.inf)):
        with pytest.raises(ValueError, match=f"IpmSettings.{field}"):
            IpmSettings(**{field: bad})
    c = MixedInitiativeController(QuadrotorModel(), MiSettings(ocp=OcpSettings(deadline_s=math.inf))).build()
    with pytest.raises(SettingsLocked):
        c.ocp.settings = OcpSettings(qp_solver="hpipm")
    with pytest.raises(dataclasses.FrozenInstanceError):
        c.ocp.settings.ipm.tol = 1e-6  # type: ignore[misc]


@pytest.mark.slow
def test_closed_loop_with_the_compiled_solver_follows_hpipm():
    """bounds-stick-steps, 1333 steps, with the compiled bounded solver and with HPIPM: the same flight."""
    sc = load_scenario(builtin_scenario("bounds-stick-steps"))
    runs = {}
    for solver in ("ipm", "hpipm"):
        mi = MiSettings(ocp=dataclasses.replace(OcpSettings(), deadline_s=math.inf, qp_solver=solver))
        loop = ClosedLoop(sc, RunOptions(deadline_s=math.inf, write_log=False), mi_settings=mi)
        runs[solver] = (loop.run(None), loop.controller.ocp.counters)
    (a, ca), (b, cb) = runs["ipm"], runs["hpipm"]
    dp = max(float(np.linalg.norm(ra.xi[0:3] - rb.xi[0:3])) for ra, rb in zip(a.records, b.records))
    dlam = max(abs(ra.lam - rb.lam) for ra, rb in zip(a.records, b.records))
    print(f"\nbounds-stick-steps: max |dp| = {dp:.2e} m, max |dlam| = {dlam:.2e}; {ca.active_set_solves} steps by "
          f"the active-set method, {ca.ipm_solves} by the interior point, {cb.fast_path_fallbacks} by HPIPM")
    assert len(a.records) == len(b.records) == 1333
    assert dp < 1e-4 and dlam < 1e-4
    assert ca.active_set_solves + ca.ipm_solves >= 250 and ca.ipm_failures == 0 and ca.solver_failures == 0
    # the active-set method's chain rule and input-first update (csrc/rti_ipm.c) settle 330 of the 352
    # bounded QPs of this flight (94 %); without them it cycled on 57 (84 % settled)
    assert ca.active_set_solves >= 0.9 * (ca.active_set_solves + ca.ipm_solves)


def test_bench_reports_bounded_and_unbounded_steps_apart():
    """`minmpc bench --scenario bounds-stick-steps --json`'s figures (400 steps: the first manoeuvres)."""
    from minmpc.bench import format_report, run_bench

    r = run_bench(steps=400, scenario=builtin_scenario("bounds-stick-steps"))
    b, u = r["bounded"], r["unbounded"]
    assert b["steps"] + u["steps"] == r["steps"] == 400 and b["steps"] >= 20
    assert b["with_active_bounds"] > b["steps"] / 2  # "bounds active on most bounded steps"
    assert set(b["by_path"]) <= {"active-set", "ipm"} and u["by_path"] == {"riccati": u["steps"]}
    assert 0 < b["rti_ms"]["median"] <= b["rti_ms"]["p99"] <= b["rti_ms"]["max"]
    assert r["bounded_to_unbounded_median"] == pytest.approx(b["rti_ms"]["median"] / u["rti_ms"]["median"])
    assert r["hpipm_bounded"]["by_path"] == {"hpipm": r["hpipm_bounded"]["steps"]}
    assert r["hpipm_to_ours_bounded_median"] > 1 and set(r["targets"]) == {
        "bounded_median_le_2x_unbounded", "bounded_p99_le_3ms", "no_bounded_step_over_dt"}
    text = format_report(r)
    assert "bounded / unbounded median" in text and "not this run" in text


def test_an_undone_step_restores_the_multipliers_too():
    """iterate()/restore_iterate() (the pilot emulator's speculative solve) leave the warm start as it was."""
    c = MixedInitiativeController(QuadrotorModel(), MiSettings(ocp=OcpSettings(deadline_s=math.inf))).build()
    _bounded_step(c)
    c.shift()
    lam0 = c.ocp._lam.copy()
    assert lam0.any()  # the bounded step left its active set for the warm start
    w0 = c.ocp.iterate()
    c.prepare()
    c.feedback(c.ocp.predicted_states()[0], 0.9, np.zeros((N + 1, 3)) + [0.0, 0.0, 1.0], np.zeros(6))
    assert not np.array_equal(c.ocp._lam, lam0)
    c.ocp.restore_iterate(w0)
    np.testing.assert_array_equal(c.ocp._lam, lam0)
    c.ocp.restore_iterate(w0.copy())  # not the latest iterate() copy: no multipliers known
    assert not c.ocp._lam.any()


# ---------------------------------------------------------------- general per-stage rows (the tube to come)

def _general_solver(solver, ng):
    from minmpc.riccati import RiccatiSolver

    return RiccatiSolver(solver.ocp._lin_sx, N, NX, NU, general_rows=ng)


def _boxes_as_rows(d):
    """The QP's box bounds (Ω at stages 1..N, u at 0..N-1) as 8 general rows per stage, the boxes removed."""
    om = np.arange(StateIndex.OMEGA.start, StateIndex.OMEGA.stop)
    ng = len(om) + NU
    Cg, Dg = np.zeros((N + 1, ng, NX)), np.zeros((N + 1, ng, NU))
    lg, ug = np.full((N + 1, ng), -np.inf), np.full((N + 1, ng), np.inf)
    for i in range(N + 1):
        for g, j in enumerate(om):
            Cg[i, g, j] = 1.0
            if i >= 1:
                lg[i, g], ug[i, g] = d["lbw"][i * NZ + j], d["ubw"][i * NZ + j]
        for a in range(NU):
            Dg[i, len(om) + a, a] = 1.0
            if i < N:
                lg[i, len(om) + a], ug[i, len(om) + a] = d["lbw"][i * NZ + NX + a], d["ubw"][i * NZ + NX + a]
    free = np.full_like(d["lbw"], -np.inf), np.full_like(d["ubw"], np.inf)
    return (Cg, Dg, lg, ug), free


def test_general_rows_reproduce_the_boxes(recorded):
    """The interior point with the bounds given as general rows C x + D u ∈ [lg, ug] finds the box solution."""
    solver, qps = recorded
    gs = _general_solver(solver, 8)
    worst = 0.0
    for d in qps[::6]:
        _, w_box, _ = _solve(solver, d, IpmSettings(active_set_factorizations=0), False)
        rows, (lb, ub) = _boxes_as_rows(d)
        gs.A[:], gs.B[:], gs.c[:] = d["lin"]
        gs._linearized = True
        w = d["guess"].copy()
        res = gs.solve_bounded(*d["hess"], *d["grads"], d["x0"], lb, ub, w, IpmSettings(), rows=rows)
        assert res.status is IpmStatus.SOLVED and res.method == "ipm", res
        worst = max(worst, float(np.max(np.abs(w - w_box))))
    print(f"\ngeneral rows vs boxes: max |dw| = {worst:.1e}")
    assert worst < 1e-6  # two runs of an interior point to 1e-8 residuals on the same QP


def test_a_state_row_like_the_tube_is_met_with_kkt_residuals_below_tolerance(recorded):
    """One pure-state row per stage (a half-space on the position, the linearized tube's form) that binds."""
    solver, qps = recorded
    gs = _general_solver(solver, 1)
    d = qps[len(qps) // 2]
    _, w_box, _ = _solve(solver, d, IpmSettings(active_set_factorizations=0), False)
    n = np.array([0.6, 0.8, 0.0])  # the row n'p ≤ b, b below the box solution's largest n'p: it binds
    proj = np.array([n @ w_box[i * NZ:i * NZ + 3] for i in range(N + 1)])
    b = proj[1:].max() - 0.01
    Cg, Dg = np.zeros((N + 1, 1, NX)), np.zeros((N + 1, 1, NU))
    Cg[:, 0, :3] = n
    lg, ug = np.full((N + 1, 1), -np.inf), np.full((N + 1, 1), b)
    ug[0, 0] = np.inf  # x0 is given
    gs.A[:], gs.B[:], gs.c[:] = d["lin"]
    gs._linearized = True
    w = d["guess"].copy()
    res = gs.solve_bounded(*d["hess"], *d["grads"], d["x0"], d["lbw"], d["ubw"], w, IpmSettings(),
                           rows=(Cg, Dg, lg, ug))
    assert res.status is IpmStatus.SOLVED, res
    nw = N * NZ + NX
    lam = gs.lam
    lam_rows_up = lam[2 * nw + (N + 1):].reshape(N + 1)
    row_vals = np.array([n @ w[i * NZ:i * NZ + 3] for i in range(N + 1)])
    assert np.all(row_vals[1:] <= b + TOL) and np.any(b - row_vals[1:] <= 1e-7)  # met, and active somewhere
    assert lam_rows_up.max() > 1e-3
    # the KKT conditions re-checked in NumPy with the row's multipliers in the gradient
    dd = dict(d)
    stat, eq, ineq, comp, dual = _kkt_residuals(dd, w, lam[:2 * nw], extra=(Cg, lam_rows_up))
    comp_rows = float(np.max(lam_rows_up[1:] * np.abs(b - row_vals[1:])))
    print(f"\nstate row: stationarity {stat:.1e}, equality {eq:.1e}, bounds {ineq:.1e}, complementarity "
          f"{max(comp, comp_rows):.1e}; the row moves the solution by {np.max(np.abs(w - w_box)):.2f}")
    assert max(stat, eq, ineq, comp, comp_rows, dual) <= TOL + 1e-10


def _tube_like_row(d, w_box, margin):
    """One upper-sided row n'p ≤ b per stage (stages 1..N), b = the box solution's largest n'p − margin."""
    n = np.array([0.6, 0.8, 0.0])
    proj = np.array([n @ w_box[i * NZ:i * NZ + 3] for i in range(N + 1)])
    b = proj[1:].max() - margin
    Cg, Dg = np.zeros((N + 1, 1, NX)), np.zeros((N + 1, 1, NU))
    Cg[:, 0, :3] = n
    lg, ug = np.full((N + 1, 1), -np.inf), np.full((N + 1, 1), b)
    ug[0, 0] = np.inf  # x0 is given
    return n, b, (Cg, Dg, lg, ug)


def _solve_rows(gs, d, rows, w0=None):
    gs.A[:], gs.B[:], gs.c[:] = d["lin"]
    gs._linearized = True
    w = (d["guess"] if w0 is None else w0).copy()
    res = gs.solve_bounded(*d["hess"], *d["grads"], d["x0"], d["lbw"], d["ubw"], w, IpmSettings(), rows=rows)
    return res, w


def _hard_row(recorded, margin):
    """The tube-like row (margin below the box solution) solved hard: (solver, QP, n, b, rows, result, w,
    the largest multiplier of the row, nw)."""
    solver, qps = recorded
    gs = _general_solver(solver, 1)
    d = qps[len(qps) // 2]
    _, w_box, _ = _solve(solver, d, IpmSettings(active_set_factorizations=0), False)
    n, b, rows = _tube_like_row(d, w_box, margin)
    hard, w_hard = _solve_rows(gs, d, rows)
    nw = N * NZ + NX
    return gs, d, n, b, rows, hard, w_hard, float(gs.lam[2 * nw + (N + 1):].max()), nw


def test_a_soft_row_with_a_weight_above_its_multiplier_is_the_hard_row(recorded):
    """The L1 penalty is exact: where the hard row is feasible and the weight exceeds the row's multiplier
    the soft QP has the hard QP's solution, with no slack."""
    gs, d, n, b, rows, hard, w_hard, lam_max, nw = _hard_row(recorded, 0.01)
    assert hard.status is IpmStatus.SOLVED and lam_max > 1e-3
    weight = np.full((N + 1, 1), 10.0 * lam_max)
    soft, w_soft = _solve_rows(gs, d, (*rows, np.zeros((N + 1, 1)), weight))
    print(f"\nsoft row, weight 10x its multiplier {lam_max:.3g}: max |w_soft - w_hard| = "
          f"{np.max(np.abs(w_soft - w_hard)):.1e}, max slack {soft.max_slack:.1e}, {soft.iterations} iterations "
          f"(hard {hard.iterations})")
    assert soft.status is IpmStatus.SOLVED
    # two interior-point solutions to KKT residuals of 1e-8 (scaled) of one QP
    assert np.max(np.abs(w_soft - w_hard)) < 1e-6
    assert soft.max_slack < 1e-7
    assert float(gs.lam[2 * nw + (N + 1):].max()) == pytest.approx(lam_max, rel=1e-4)


def test_a_soft_row_below_its_multiplier_is_violated_at_its_price(recorded):
    """With a weight ρ below what the hard row needs, the violated soft row costs exactly ρ per unit: the
    solution is the one of the QP without the row and with ρ n'p added to the cost of each stage where
    the row is violated (a second, independent QP), and its multiplier is ρ there."""
    gs, d, n, b, rows, _, _, lam_max, nw = _hard_row(recorded, 0.05)
    solver = recorded[0]
    rho = 0.2 * lam_max
    soft, w_soft = _solve_rows(gs, d, (*rows, np.zeros((N + 1, 1)), np.full((N + 1, 1), rho)))
    assert soft.status is IpmStatus.SOLVED, soft
    vals = np.array([n @ w_soft[i * NZ:i * NZ + 3] for i in range(N + 1)])
    violated = vals - b > 1e-6
    violated[0] = False
    assert violated.sum() >= 2  # the price is too low to meet the row everywhere
    assert soft.max_slack == pytest.approx(float((vals[1:] - b).max()), abs=1e-7)
    lam_rows = gs.lam[2 * nw + (N + 1):]
    assert np.allclose(lam_rows[violated], rho, rtol=1e-6)  # λ = ρ where violated
    assert np.all(lam_rows <= rho * (1 + 1e-6))  # 0 ≤ λ ≤ ρ everywhere
    # the second QP: no row, ρ n'p on the violated stages' gradients, the same bounds.  Where the soft
    # row is met with slack the two QPs differ only in rows that are inactive (λ = 0), so they share the
    # solution if the active rows agree: meet or violate nowhere at the boundary (checked above: the soft
    # solution's rows are off b by more than 1e-6 or are violated)
    on_b = np.abs(vals[1:] - b) <= 1e-6
    assert not on_b.any(), "a row on its bound: the second QP would need its multiplier, pick another QP"
    q, r, qN = (np.array(a, copy=True) for a in d["grads"])
    for i in np.flatnonzero(violated):
        if i < N:
            q[i, :3] += rho * n
        else:
            qN[:3] += rho * n
    rs = solver.ocp._fast
    rs.A[:], rs.B[:], rs.c[:] = d["lin"]
    rs._linearized = True
    w_lin = d["guess"].copy()
    res = rs.solve_bounded(*d["hess"], q, r, qN, d["x0"], d["lbw"], d["ubw"], w_lin,
                           IpmSettings(active_set_factorizations=0))
    assert res.status is IpmStatus.SOLVED
    print(f"\nsoft row at 0.2x its multiplier: {int(violated.sum())} stages violated by up to "
          f"{soft.max_slack:.3g}; vs the priced QP max |dw| = {np.max(np.abs(w_soft - w_lin)):.1e}")
    assert np.max(np.abs(w_soft - w_lin)) < 1e-6  # two solutions to 1e-8 KKT residuals of one QP


def test_a_soft_row_keeps_an_infeasible_qp_solvable(recorded):
    """A row no input can meet (the position at stage 1 pushed 0.5 scaled units off where x0 and the dynamics put
    it): hard, the interior point cannot converge; soft, it solves, violates the row by what it must."""
    solver, qps = recorded
    gs = _general_solver(solver, 1)
    d = qps[len(qps) // 2]
    _, w_box, _ = _solve(solver, d, IpmSettings(active_set_factorizations=0), False)
    n = np.array([1.0, 0.0, 0.0])
    Cg, Dg = np.zeros((N + 1, 1, NX)), np.zeros((N + 1, 1, NU))
    Cg[:, 0, :3] = n
    lg, ug = np.full((N + 1, 1), -np.inf), np.full((N + 1, 1), np.inf)
    b = float(n @ w_box[NZ:NZ + 3]) - 0.5  # (in the row's scaled units, like everything in the QP)
    ug[1, 0] = b
    hard, _ = _solve_rows(gs, d, (Cg, Dg, lg, ug))
    assert hard.status is not IpmStatus.SOLVED
    soft, w = _solve_rows(gs, d, (Cg, Dg, lg, ug, np.zeros((N + 1, 1)), np.full((N + 1, 1), 1e3)))
    assert soft.status is IpmStatus.SOLVED, soft
    v = float(n @ w[NZ:NZ + 3])
    print(f"\ninfeasible row: hard {hard.status.name} after {hard.iterations} iterations; soft solved in "
          f"{soft.iterations}, violation {v - b:.3f} (slack {soft.max_slack:.3f})")
    assert v - b > 0.1 and soft.max_slack == pytest.approx(v - b, abs=1e-7)


def test_soft_row_weights_are_checked(recorded):
    solver, qps = recorded
    gs = _general_solver(solver, 1)
    d = qps[0]
    _, b, rows = _tube_like_row(d, d["guess"], 0.0)
    bad = np.full((N + 1, 1), -1.0)
    with pytest.raises(ValueError, match="L1 weights zu must be finite and >= 0"):
        _solve_rows(gs, d, (*rows, np.zeros((N + 1, 1)), bad))
    with pytest.raises(ValueError, match=r"zl must have shape \(51, 1\)"):
        _solve_rows(gs, d, (*rows, np.zeros((N, 1)), np.zeros((N + 1, 1))))


@pytest.mark.parametrize("margin,weight", [(0.01, None), (0.01, 10.0), (0.05, 0.2)],
                         ids=["hard", "soft-above-multiplier", "soft-below-multiplier"])
def test_the_active_set_method_takes_general_rows_as_the_interior_point_does(recorded, margin, weight):
    """The tube-like row hard, soft with a weight of 10x its multiplier (the hard solution) and of 0.2x (priced
    where violated): the active-set method settles each QP itself, with the interior point's solution."""
    gs, d, n, b, rows, hard, w_hard, lam_max, nw = _hard_row(recorded, margin)
    if weight is not None:
        rows = (*rows, np.zeros((N + 1, 1)), np.full((N + 1, 1), weight * lam_max))
    _, w_ipm = _solve_rows(gs, d, rows)
    lam_ipm = gs.lam[2 * nw:].copy()
    gs.A[:], gs.B[:], gs.c[:] = d["lin"]
    w = d["guess"].copy()
    # cold (no previous active set, as every recorded QP here): 5-6 factorizations, more than the 4 of
    # the default, which counts on the previous sample's active set
    res = gs.solve_bounded(*d["hess"], *d["grads"], d["x0"], d["lbw"], d["ubw"], w,
                           IpmSettings(active_set_factorizations=8), w_free=d["w_free"], rows=rows)
    print(f"\n{res.method} in {res.active_set_iterations} factorizations: max |w - w_ipm| = "
          f"{np.max(np.abs(w - w_ipm)):.1e}, max slack {res.max_slack:.3g}, rows' max |dλ| = "
          f"{np.max(np.abs(gs.lam[2 * nw:] - lam_ipm)):.1e}")
    assert res.status is IpmStatus.SOLVED and res.method == "active-set", res
    # two solutions to KKT residuals of 1e-8 (scaled) of one QP; multipliers ~300: relative 1e-6
    assert np.max(np.abs(w - w_ipm)) < 1e-6
    assert np.max(np.abs(gs.lam[2 * nw:] - lam_ipm)) < 1e-6 * max(1.0, lam_max)
    vals = np.array([n @ w[i * NZ:i * NZ + 3] for i in range(N + 1)])
    assert res.max_slack == pytest.approx(max(float((vals[1:] - b).max()), 0.0), abs=1e-7)


def test_a_second_solver_takes_the_first_ones_linearization_exactly(recorded):
    """linearize_like (the rows solver of a tube step, after the fast path's prepare()) gives the A, B, c and
    the defect linearize computes itself on the same iterate, bit for bit (a copy of the same code's output);
    an unlinearized source or a solver of other sizes is refused."""
    from minmpc.riccati import RiccatiSolver

    solver, qps = recorded
    fast = solver.ocp._fast
    d = qps[len(qps) // 2]
    gs, own = _general_solver(solver, 3), _general_solver(solver, 3)
    with pytest.raises(RuntimeError, match=r"linearize_like\(\): the other solver is not linearized"):
        gs.linearize_like(own)
    fast.linearize(d["guess"])
    own.linearize(d["guess"])
    gs.linearize_like(fast)
    for name in ("A", "B", "c"):
        assert np.array_equal(getattr(gs, name), getattr(own, name)), name
    assert gs.defect == own.defect and gs.defect > 0.0  # (a shifted guess is no trajectory: a real check)
    short = RiccatiSolver(solver.ocp._lin_sx, N - 1, NX, NU)
    with pytest.raises(ValueError, match=r"other dynamics or sizes"):
        short.linearize_like(fast)


@pytest.mark.parametrize("weight", [None, 10.0], ids=["hard", "soft-above-multiplier"])
def test_the_prepared_active_set_with_rows_gives_the_cold_solution(recorded, weight):
    """The preparation phase's factorization for the previous active set, the tube-like row held in it, is
    only a warm start: the feedback phase then needs no factorization and finds the cold solution.  The rows
    must be the arrays the factors hold."""
    gs, d, n, b, rows, hard, w_hard, lam_max, nw = _hard_row(recorded, 0.01)
    if weight is not None:
        rows = (*rows, np.zeros((N + 1, 1)), np.full((N + 1, 1), weight * lam_max))
    gs.A[:], gs.B[:], gs.c[:] = d["lin"]
    w_cold = d["guess"].copy()
    cold = gs.solve_bounded(*d["hess"], *d["grads"], d["x0"], d["lbw"], d["ubw"], w_cold,
                            IpmSettings(active_set_factorizations=8), w_free=d["w_free"], rows=rows)
    assert cold.status is IpmStatus.SOLVED and cold.method == "active-set", cold
    lam = gs.lam.copy()
    assert lam[2 * nw:].max() > 1e-3  # the row is in the active set the preparation starts from
    lam[:nw][w_cold - d["lbw"] > 1e-6] = 0.0  # as RtiOcp keeps them for the warm start
    lam[nw:2 * nw][d["ubw"] - w_cold > 1e-6] = 0.0
    assert gs.prepare_active_set(*d["hess"], d["lbw"], d["ubw"], lam, IpmSettings(), rows=rows) > 0
    w = d["guess"].copy()
    res = gs.solve_bounded(*d["hess"], *d["grads"], d["x0"], d["lbw"], d["ubw"], w, IpmSettings(),
                           lam_in=lam, prepared=True, rows=rows)
    print(f"\nprepared with the row: {res.method}, {res.iterations} factorizations in the feedback, "
          f"max |w - w_cold| = {np.max(np.abs(w - w_cold)):.1e}")
    assert res.status is IpmStatus.SOLVED and res.method == "active-set" and res.iterations == 0
    # one working set's equality QP solved twice to the tolerance 1e-8 on the rows (scaled): the solutions
    # agree to a few times that
    assert float(np.max(np.abs(w - w_cold))) < 1e-7
    assert gs.prepare_active_set(*d["hess"], d["lbw"], d["ubw"], lam, IpmSettings(), rows=rows) > 0
    copies = tuple(a.copy() for a in rows)
    with pytest.raises(ValueError, match="not the arrays prepare_active_set factorized for"):
        gs.solve_bounded(*d["hess"], *d["grads"], d["x0"], d["lbw"], d["ubw"], w, IpmSettings(),
                         lam_in=lam, prepared=True, rows=copies)
    with pytest.raises(ValueError, match=r"lam must have shape \(2134,\)"):
        gs.prepare_active_set(*d["hess"], d["lbw"], d["ubw"], lam[:2 * nw], IpmSettings(), rows=rows)
