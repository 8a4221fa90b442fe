"""Tests of the RTI machinery (minmpc/ocp.py) on the mixed-initiative OCP (Problem 1, eq 2).

Carlos, Franchi, Oriolo (RA-L 2021): direct multiple shooting, N = 50 intervals
of 15 ms, one RK4 step each, scaled variables, a real-time iteration per sample
(preparation / feedback split, initial-value embedding), HPIPM for the QP,
fallback to the previous solution's stage-1 input on failure (Section IV.D).

The reference optimum is computed by IPOPT on an NLP built here from the OCP's
ingredients (scaled discrete dynamics, bounds, least-squares cost), not by
calling the RTI code.  Every numeric tolerance carries a comment with its
reason.  Run with ``pytest -s`` to see the measured IPOPT-vs-RTI differences.
"""

from __future__ import annotations

import inspect
import math

import casadi as ca
import numpy as np
import pytest

from minmpc.model import NU, NX, QuadrotorModel, StateIndex, hover_state
from minmpc.ocp import FailureCounters, OcpSettings, QpPath, RtiOcp, SettingsLocked, SolveStatus
from minmpc.service.controller import MiSettings, MixedInitiativeController, mi_cost

MODEL = QuadrotorModel()
P = MODEL.params
N = 50
DT = 0.015
OMEGA_HOV = P.omega_hover_khz  # 0.0655 kHz
TAU_MAX = 0.1285  # N*m, Table II, typed again so the test does not trust the defaults
OMEGA_MAX = 0.09  # kHz, Table II
OM = np.arange(StateIndex.OMEGA.start, StateIndex.OMEGA.stop)

# HPIPM stops when its stationarity / equality / inequality / complementarity
# residuals are below qp_tol = 1e-6 in the scaled variables (O(1) magnitudes),
# so a bound can be "violated" by at most that much in scaled units.
QP_TOL = 1e-6


def make_controller(**ocp_changes) -> MixedInitiativeController:
    # deadline_s = inf: the wall clock must not turn an OK step into an OVERRUN
    # on a loaded CI machine; the overrun test sets its own deadline.
    settings = MiSettings(ocp=OcpSettings(**{"deadline_s": math.inf, **ocp_changes}))
    return MixedInitiativeController(MODEL, settings).build()


@pytest.fixture(scope="module")
def ctrl() -> MixedInitiativeController:
    return make_controller()


@pytest.fixture(scope="module")
def ctrl_hpipm() -> MixedInitiativeController:
    """HPIPM on every step (no Riccati fast path): the tests of the QP plumbing and its faults."""
    return make_controller(qp_fast_path=False)


@pytest.fixture()
def clean(ctrl_hpipm):
    """The HPIPM-only controller with fresh failure counters (the counters are not locked)."""
    ctrl_hpipm.ocp.counters = FailureCounters()
    yield ctrl_hpipm
    ctrl_hpipm.ocp.counters = FailureCounters()


def displaced_state() -> np.ndarray:
    """Near hover, 0.1 m from the origin, small attitude, velocity, rates and rotor offsets."""
    xi = hover_state(P, pos_m=np.array([0.1, -0.05, 0.08]))
    xi[StateIndex.EULER] = (0.03, -0.02, 0.05)
    xi[StateIndex.VEL_BODY] = (0.1, -0.05, 0.02)
    xi[StateIndex.RATE_BODY] = (0.05, -0.03, 0.02)
    xi[OM] += (0.001, -0.001, 0.0005, 0.0)
    return xi


def helix_arc() -> np.ndarray:
    """Reference positions t_k .. t_k+N on a short helix arc (radius 0.2 m, 0.8 rad/s, 0.05 m/s climb)."""
    t = np.arange(N + 1) * DT
    return np.stack([0.2 * np.cos(0.8 * t), 0.2 * np.sin(0.8 * t), 0.05 * t], axis=1)


def pilot_nu() -> np.ndarray:
    """A pilot νʳ: small tilt and slightly uneven rotor speeds around Ω_hov (rad, rad, kHz x4)."""
    return np.array([0.05, -0.04, *(OMEGA_HOV * np.array([1.01, 0.99, 1.0, 1.0]))])


def hover_nu() -> np.ndarray:
    return np.array([0.0, 0.0, *([OMEGA_HOV] * 4)])


def converge_sqp(c: MixedInitiativeController, xi, lam, eta, nu, max_iter=200, step_tol=1e-10):
    """Full-step Gauss-Newton SQP: prepare()+feedback() at a frozen state and references, no shift()."""
    c.initialize(xi)
    prev = c.ocp._w.copy()
    for k in range(max_iter):
        c.prepare()
        r = c.feedback(xi, lam, eta, nu)
        assert r.status is SolveStatus.OK, (k, r.status)
        step = float(np.max(np.abs(c.ocp._w - prev)))
        prev = c.ocp._w.copy()
        if step < step_tol:
            return prev, k + 1, step
    raise AssertionError(f"SQP did not converge in {max_iter} iterations (last step {step:.3e})")


# ----------------------------------------------------------------------------- reference NLP (IPOPT)


@pytest.fixture(scope="module")
def ipopt_reference(ctrl):
    """Problem 1 as an exact-Hessian NLP: the same scaled variables, dynamics, bounds and cost, solved by IPOPT.

    Rebuilt from the ingredients: ``ocp._F_scaled`` (x̃+ = F̃(x̃, ũ)), the
    selection matrices ``ocp._cx/_cu/_cxN`` and the bounds ``ocp._lbw/_ubw``;
    the weights and references are parameters so that one solver serves every case.
    """
    ocp = ctrl.ocp
    ny, nyN = ocp._cx.shape[0], ocp._cxN.shape[0]
    w = ca.MX.sym("w", ocp._nw)
    ws, wt = ca.MX.sym("ws", ny), ca.MX.sym("wt", nyN)
    yref, yN = ca.MX.sym("yref", ny, N), ca.MX.sym("yN", nyN)
    X = [w[ocp._ix[i].tolist()] for i in range(N + 1)]
    U = [w[ocp._iu[i].tolist()] for i in range(N)]
    Cx, Cu, CN = ca.DM(ocp._cx), ca.DM(ocp._cu), ca.DM(ocp._cxN)
    f = 0
    for i in range(N):
        r = Cx @ X[i] + Cu @ U[i] - yref[:, i]
        f += 0.5 * ca.sum1(ws * r * r)
    rN = CN @ X[N] - yN
    f += 0.5 * ca.sum1(wt * rN * rN)
    g = ca.vertcat(*[X[i + 1] - ocp._F_scaled(X[i], U[i]) for i in range(N)])
    p = ca.vertcat(ws, wt, ca.vec(yref), yN)
    opts = {"ipopt.tol": 1e-12, "ipopt.acceptable_iter": 0, "ipopt.constr_viol_tol": 1e-12,
            "ipopt.compl_inf_tol": 1e-12, "ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": False}
    solver = ca.nlpsol("mi_reference", "ipopt", {"x": w, "f": f, "g": g, "p": p}, opts)

    def solve(xi, lam, eta, nu):
        ws_v, wt_v = ctrl.weights(lam)
        yref_v, yN_v = ctrl.references(eta, nu)
        x0 = np.asarray(xi, float) / ocp.scaling.x
        lbw, ubw = ocp._lbw.copy(), ocp._ubw.copy()
        lbw[ocp._ix[0]] = x0  # eq (2b): x̃0 fixed to the measured state
        ubw[ocp._ix[0]] = x0
        # an initial guess independent of the RTI iterate: hover torques, every stage at x0
        guess = np.zeros(ocp._nw)
        guess[ocp._ix] = x0
        guess[ocp._iu] = P.tau_hover_nm / P.tau_max_nm
        sol = solver(x0=guess, p=np.concatenate([ws_v, wt_v, yref_v.ravel(), yN_v]),
                     lbx=lbw, ubx=ubw, lbg=0.0, ubg=0.0)
        assert solver.stats()["success"], solver.stats()["return_status"]
        return np.asarray(sol["x"]).ravel(), float(sol["f"]), (ws_v, wt_v, yref_v, yN_v)

    return solve


IPOPT_CASES = {
    # name: (state, λ, η reference, νʳ)
    "helix_lam0.5": (displaced_state, 0.5, helix_arc, pilot_nu),
    "helix_lam0.9": (displaced_state, 0.9, helix_arc, pilot_nu),
    # 0.5 m step at λ = 0.1: 21 torque bounds active, so the comparison also
    # covers HPIPM's and IPOPT's handling of active bounds (with the 44 ms rotor
    # a 1 m step has the undamped full-step SQP cycle instead of converging)
    "step_active_tau": (lambda: hover_state(P), 0.1, lambda: np.tile([0.5, 0.0, 0.0], (N + 1, 1)), hover_nu),
}


@pytest.mark.parametrize("case", list(IPOPT_CASES))
def test_rti_converges_to_ipopt_optimum(ctrl, ipopt_reference, case):
    mk_x, lam, mk_eta, mk_nu = IPOPT_CASES[case]
    xi, eta, nu = mk_x(), mk_eta(), mk_nu()
    w_rti, iters, last_step = converge_sqp(ctrl, xi, lam, eta, nu)
    w_ip, f_ip, (ws, wt, yref, yN) = ipopt_reference(xi, lam, eta, nu)
    f_rti = ctrl.ocp.objective(yref, yN, ws, wt, w=w_rti)
    dw = float(np.max(np.abs(w_rti - w_ip)))
    df = abs(f_rti - f_ip) / abs(f_ip)
    n_active = int(np.sum(np.abs(np.abs(w_rti[ctrl.ocp._iu]) - 1.0) < 1e-5))
    print(f"\n[{case}] SQP iterations {iters} (last step {last_step:.1e}), active torque bounds {n_active}: "
          f"max|w_RTI - w_IPOPT| = {dw:.3e} (scaled), |Δf|/f = {df:.3e}, f = {f_ip:.6f}")
    # A full-step Gauss-Newton SQP and IPOPT's exact-Hessian interior point
    # share the KKT point of the same NLP; the RTI fixed point is that point up
    # to HPIPM's tolerances (residuals <= 1e-6, scaled, all O(1) variables).
    # Measured: 5e-10 / 5e-11 (no bound active) and 3e-7 (21 torque bounds active).
    assert dw < 1e-6
    # Objective: with no bound active the cost is stationary along the feasible
    # set, so its error is second order in dw; with active bounds it is first
    # order in the bound gap HPIPM leaves (complementarity <= 1e-6).  Both stay
    # far below 1e-8 relative (measured 2e-15 .. 2e-13 on costs of 4e2 .. 5e4).
    assert df < 1e-8
    # ocp.objective agrees with the independently written IPOPT objective at the
    # same point: same formula, only floating-point summation order differs.
    assert ctrl.ocp.objective(yref, yN, ws, wt, w=w_ip) == pytest.approx(f_ip, rel=1e-12)
    # the fixed point satisfies the nonlinear dynamics (not only their linearization):
    # at convergence the step is < 1e-10 and HPIPM's equality residual is <= 1e-6
    X, U = w_rti[ctrl.ocp._ix], w_rti[ctrl.ocp._iu]
    defect = max(float(np.max(np.abs(X[i + 1] - np.asarray(ctrl.ocp._F_scaled(X[i], U[i])).ravel())))
                 for i in range(N))
    assert defect < 1e-6
    assert np.all(w_rti >= ctrl.ocp._lbw - QP_TOL) and np.all(w_rti <= ctrl.ocp._ubw + QP_TOL)
    if case == "step_active_tau":
        assert n_active > 10  # the case really exercises the torque bounds


# ----------------------------------------------------------------------------- preparation / feedback


def test_prepare_depends_only_on_the_iterate_and_feedback_embeds_the_state(ctrl_hpipm):
    ctrl = ctrl_hpipm
    ocp = ctrl.ocp
    assert list(inspect.signature(ocp.prepare).parameters) == []  # prepare() cannot see the state
    lam, eta, nu = 0.5, np.tile([0.05, 0.0, 0.02], (N + 1, 1)), np.array([0.02, -0.01, *([OMEGA_HOV] * 4)])
    xa = hover_state(P)
    xa[0], xa[6] = 0.03, 0.05
    xb = xa.copy()
    xb[1] -= 0.04
    xb[StateIndex.ROLL] = 0.02
    xb[8] = -0.03
    xb[OM] += 0.001
    xc = 0.5 * (xa + xb)
    ctrl.initialize(xa)
    for _ in range(3):  # a non-trivial iterate
        ctrl.prepare()
        ctrl.feedback(xa, lam, eta, nu)
        ctrl.shift()
    w_bar = ocp._w.copy()
    ctrl.prepare()
    A0, lba0 = ca.DM(ocp._A), ca.DM(ocp._lba)

    results = {}
    for name, x in (("a", xa), ("b", xb), ("c", xc)):
        ocp._w = w_bar.copy()  # rewind to the same prepared data: only the feedback runs again
        ocp._prepared = True
        r = ctrl.feedback(x, lam, eta, nu)
        assert r.status is SolveStatus.OK
        # feedback never touches the prepared linearization
        assert float(ca.mmax(ca.fabs(ocp._A - A0))) == 0.0 and float(ca.mmax(ca.fabs(ocp._lba - lba0))) == 0.0
        # eq (2b) by initial-value embedding: x̃0 enters the QP as lbx = ubx, a
        # two-sided bound HPIPM's interior point holds to far below its 1e-6
        # tolerances (measured 4e-11 with the 44 ms rotor's stiffer A_i, 1e-16
        # with the slow one); 1e-9 is 25x that and 1e6x below any wrong embedding.
        np.testing.assert_allclose(r.x_pred[0], x, rtol=0, atol=1e-9)
        # the new iterate satisfies the *prepared* linearized dynamics A w = lba
        # to HPIPM's equality tolerance res_b_max = 1e-6 (measured 1e-15)
        res = np.asarray(A0 @ ca.DM(ocp._w)).ravel() - np.asarray(lba0).ravel()
        assert np.max(np.abs(res)) < QP_TOL
        results[name] = (r.tau_nm.copy(), ocp._w.copy())

    (ta, wa), (tb, wb), (_, wc) = results["a"], results["b"], results["c"]
    assert np.max(np.abs(ta - tb)) > 1e-3  # different states -> clearly different commands (N*m)
    # With one fixed linearization the QP is a parametric QP in x̃0; with no
    # bound active its solution is affine in x̃0, so the midpoint state gives the
    # midpoint solution.  Each solve is accurate to HPIPM's 1e-6 (measured 1e-11).
    assert not np.any(np.abs(np.abs(wa[ocp._iu]) - 1) < 1e-3) and not np.any(np.abs(np.abs(wb[ocp._iu]) - 1) < 1e-3)
    assert np.max(np.abs(wc - 0.5 * (wa + wb))) < QP_TOL

    # preparing again at the same iterate reproduces the same data bit for bit
    ocp._w = w_bar.copy()
    ctrl.prepare()
    assert float(ca.mmax(ca.fabs(ocp._A - A0))) == 0.0 and float(ca.mmax(ca.fabs(ocp._lba - lba0))) == 0.0


def test_feedback_prepares_when_needed(ctrl):
    """feedback() without a preceding prepare() prepares itself and gives the same answer."""
    xi, lam, eta, nu = displaced_state(), 0.5, helix_arc(), pilot_nu()
    ctrl.initialize(xi)
    r1 = ctrl.feedback(xi, lam, eta, nu)  # implicit prepare
    ctrl.initialize(xi)
    ctrl.prepare()
    r2 = ctrl.feedback(xi, lam, eta, nu)
    assert r1.status is r2.status is SolveStatus.OK
    assert r1.prep_s > 0.0
    # same data, same deterministic solver: identical up to nothing at all
    np.testing.assert_array_equal(r1.tau_nm, r2.tau_nm)


def test_shift_moves_the_iterate_one_stage(ctrl):
    xi = displaced_state()
    ctrl.initialize(xi)
    ctrl.prepare()
    ctrl.feedback(xi, 0.5, helix_arc(), pilot_nu())
    X, U = ctrl.ocp.predicted_states(), ctrl.ocp.predicted_inputs()
    ctrl.shift()
    X2, U2 = ctrl.ocp.predicted_states(), ctrl.ocp.predicted_inputs()
    np.testing.assert_array_equal(X2[:-1], X[1:])
    np.testing.assert_array_equal(X2[-1], X[-1])
    np.testing.assert_array_equal(U2[:-1], U[1:])
    np.testing.assert_array_equal(U2[-1], U[-1])


# ----------------------------------------------------------------------------- constraints


def closed_loop(c, xi0, lam, eta_m, nu, steps=100):
    """Plant: eq (9) with 4 RK4 substeps per 15 ms (finer than the controller's 1)."""
    plant = MODEL.discrete(DT, 4)
    xi = np.asarray(xi0, float).copy()
    c.initialize(xi)
    log = []
    for _ in range(steps):
        c.prepare()
        r = c.feedback(xi, lam, np.tile(eta_m, (N + 1, 1)), nu)
        log.append(r)
        xi = np.asarray(plant(xi, r.tau_nm)).ravel()
        c.shift()
    return xi, log


def check_bounds(log):
    for r in log:
        assert r.status is SolveStatus.OK
        assert np.all(np.isfinite(r.tau_nm)) and np.all(np.isfinite(r.x_pred)) and np.all(np.isfinite(r.u_pred))
        # applied command: clipped, so exactly inside Table II's ±0.1285 N*m
        assert np.all(np.abs(r.tau_nm) <= TAU_MAX)
        # QP solution: HPIPM may sit up to qp_tol (scaled) outside a bound
        assert np.all(np.abs(r.u_pred) <= TAU_MAX * (1 + QP_TOL))
        om = r.x_pred[1:, OM]  # stage 0 is the measurement, not a decision variable
        assert np.all(om >= 0.0 - OMEGA_MAX * QP_TOL) and np.all(om <= OMEGA_MAX * (1 + QP_TOL))


def test_closed_loop_step_respects_torque_bounds(ctrl):
    """1 m step in x at λ = 0.1 (task dominates): the torques saturate, the bounds hold."""
    target = np.array([1.0, 0.0, 0.0])
    xi, log = closed_loop(ctrl, hover_state(P), 0.1, target, hover_nu())
    check_bounds(log)
    u_max = max(float(np.max(np.abs(r.u_pred))) for r in log)
    n_sat = sum(int(np.sum(np.abs(r.tau_nm) >= TAU_MAX * (1 - 1e-6))) for r in log)
    print(f"\n[step] max|u_pred|/tau_max - 1 = {u_max / TAU_MAX - 1:.2e}, saturated applied torques {n_sat}, "
          f"final position {xi[StateIndex.POS]}")
    assert u_max >= TAU_MAX * (1 - 1e-6)  # the torque bound is active: the test is not vacuous
    assert n_sat > 0
    # after 1.5 s the vehicle has arrived (measured 1.016 m): 0.1 m is a loose "it went there" check
    assert np.linalg.norm(xi[StateIndex.POS] - target) < 0.1


@pytest.mark.parametrize("omega0_khz, omega_ref_khz, active", [
    (0.0895, 0.10, "upper"),  # pilot asks for more than Ω̄ with the rotors already near it
    # a νʳ below the bound (an out-of-range pilot input): with νʳ = 0 the hover
    # input reference keeps Ω ~2e-5 kHz off zero, so the bound would not be active
    (0.005, -0.01, "lower"),
])
def test_closed_loop_respects_rotor_speed_bounds(ctrl, omega0_khz, omega_ref_khz, active):
    xi0 = hover_state(P)
    xi0[OM] = omega0_khz
    nu = np.array([0.0, 0.0, *([omega_ref_khz] * 4)])
    _, log = closed_loop(ctrl, xi0, 0.99, np.zeros(3), nu, steps=60)
    check_bounds(log)
    om = np.concatenate([r.x_pred[1:, OM].ravel() for r in log])
    print(f"\n[{active}] predicted Ω in [{om.min():.3e}, {om.max():.6f}] kHz")
    # the bound in question is active somewhere (within 1e-5 scaled): not vacuous
    if active == "upper":
        assert om.max() >= OMEGA_MAX * (1 - 1e-5)
    else:
        assert om.min() <= OMEGA_MAX * 1e-5


# ----------------------------------------------------------------------------- fallback (IV.D)


class FakeQp:
    """Stands in for the HPIPM conic: returns a given primal and reports a given success flag."""

    def __init__(self, nw, value=np.nan, success=True):
        self.nw, self.value, self.success, self.calls = nw, value, success, 0

    def __call__(self, **kwargs):
        self.calls += 1
        return {"x": ca.DM.ones(self.nw) * self.value}

    def stats(self):
        return {"success": self.success, "iter_count": 0, "return_status": 7}


def raise_qp(**kwargs):
    raise RuntimeError("injected HPIPM failure")


def warm_up(c, xi, steps=3):
    lam, eta, nu = 0.5, helix_arc(), pilot_nu()
    c.initialize(xi)
    for _ in range(steps):
        c.prepare()
        assert c.feedback(xi, lam, eta, nu).status is SolveStatus.OK
        c.shift()
    return lam, eta, nu


@pytest.mark.parametrize("failure, status", [
    ("raise", SolveStatus.QP_FAILED),
    ("unsuccessful", SolveStatus.QP_FAILED),
    ("nan", SolveStatus.NAN),
])
def test_fallback_applies_previous_stage1_input(clean, monkeypatch, failure, status):
    c = clean
    ocp = c.ocp
    xi = displaced_state()
    lam, eta, nu = warm_up(c, xi)
    fake = {"raise": raise_qp, "unsuccessful": FakeQp(ocp._nw, value=0.3, success=False),
            "nan": FakeQp(ocp._nw, value=np.nan, success=True)}[failure]
    monkeypatch.setattr(ocp, "_qp", fake)
    assert ocp.settings.max_consecutive_failures == 3

    for k in range(1, 3):  # two failures: fallbacks, no re-initialization yet
        expected = ocp.predicted_inputs()[0].copy()  # the shifted guess' stage 0 = previous stage 1
        X_before = ocp.predicted_states().copy()
        ocp.prepare()
        r = c.feedback(xi, lam, eta, nu)
        assert r.status is status
        np.testing.assert_array_equal(r.tau_nm, expected)  # applied as is (it lies inside the bounds)
        assert np.all(np.isfinite(r.tau_nm)) and np.all(np.isfinite(r.x_pred)) and np.all(np.isfinite(r.u_pred))
        np.testing.assert_array_equal(r.x_pred, X_before)  # a failed solve leaves the iterate alone
        cnt = ocp.counters
        assert cnt.consecutive == k and cnt.reinitializations == 0 and cnt.overruns == 0
        if status is SolveStatus.NAN:
            assert cnt.nan_solutions == k and cnt.qp_failures == 0
        else:
            assert cnt.qp_failures == k and cnt.nan_solutions == 0
        assert cnt.solver_failures == k
        c.shift()  # the loop keeps shifting: the next fallback is the stage after

    # third consecutive failure: fallback applied, then the guess restarts from the measured state
    expected = ocp.predicted_inputs()[0].copy()
    xi_now = xi.copy()
    xi_now[0] += 0.01
    ocp.prepare()
    r = c.feedback(xi_now, lam, eta, nu)
    assert r.status is status
    np.testing.assert_array_equal(r.tau_nm, expected)
    assert ocp.counters.reinitializations == 1 and ocp.counters.consecutive == 0
    assert ocp.counters.solver_failures == 3
    # re-initialized guess: every stage is the current state, every input the hover torque;
    # 1e-15 allows the divide-by-0.09 and multiply-back of the rotor speeds
    np.testing.assert_allclose(r.x_pred, np.tile(xi_now, (N + 1, 1)), rtol=0, atol=1e-15)
    np.testing.assert_allclose(r.u_pred, P.tau_hover_nm, rtol=0, atol=1e-15)

    # the real solver again: the loop recovers and the consecutive count stays at zero
    monkeypatch.undo()
    ocp.prepare()
    r = c.feedback(xi_now, lam, eta, nu)
    assert r.status is SolveStatus.OK
    assert ocp.counters.consecutive == 0 and ocp.counters.solver_failures == 3


def test_fallback_never_returns_nan_even_from_a_nan_guess(clean, monkeypatch):
    """If the guess itself were non-finite the command falls back to the hover torque, never NaN."""
    c = clean
    ocp = c.ocp
    xi = displaced_state()
    lam, eta, nu = warm_up(c, xi, steps=1)
    ocp._w[ocp._iu[0]] = np.nan  # corrupt the stage-0 input of the guess
    monkeypatch.setattr(ocp, "_qp", raise_qp)
    r = c.feedback(xi, lam, eta, nu)
    assert r.status is SolveStatus.QP_FAILED
    np.testing.assert_array_equal(r.tau_nm, np.full(NU, P.tau_hover_nm))
    c.initialize(xi)  # leave a clean iterate for the next test


@pytest.fixture(scope="module")
def ctrl_overrun() -> MixedInitiativeController:
    return make_controller(deadline_s=1e-9)  # no RTI step fits in 1 ns


def test_overrun_applies_the_late_plan_at_the_stage_it_ends_in_and_never_reinitializes(ctrl_overrun):
    """A late step is still solved from the newest state: its plan, at the stage the step actually ends in
    (⌈(prep + feedback)/Δt⌉ − 1, at least 1), is applied and kept as the next guess; overruns are no
    solver failures and never re-initialize the guess.  (The old rule applied the previous plan's stage 1
    step after step and threw the late plan away every third step: the vehicle fell.)"""
    c = ctrl_overrun
    ocp = c.ocp
    xi = displaced_state()
    lam, eta, nu = 0.5, helix_arc(), pilot_nu()
    c.initialize(xi)
    stale = ocp.predicted_inputs()[0].copy()
    applied = []
    for k in range(1, 8):
        prep = c.prepare()
        r = c.feedback(xi, lam, eta, nu, prep_s=prep)
        assert r.status is SolveStatus.OVERRUN
        j = max(math.ceil(r.total_s / DT) - 1, 1)
        assert j == 1  # a step of ~1 ms against the 1 ns test deadline ends inside the first period
        # the late plan's stage-j input, scaled back to N·m (the iterate holds ũ = τ / τ̄)
        np.testing.assert_allclose(r.tau_nm, r.u_pred[j], rtol=0, atol=1e-15)
        np.testing.assert_allclose(r.x_pred[0], xi, rtol=0, atol=1e-12)  # the late plan is the iterate
        assert ocp.counters.overruns == k and ocp.counters.consecutive == 0
        assert ocp.counters.solver_failures == 0 and ocp.counters.reinitializations == 0
        assert ocp.counters.late_stage_max == 1
        applied.append(r.tau_nm.copy())
        c.shift()
    # not the same stale input again and again: every step applied its own late plan
    assert all(np.max(np.abs(a - stale)) > 1e-4 for a in applied)


# ----------------------------------------------------------------------------- settings and inputs


@pytest.mark.parametrize("field, value", [
    ("horizon_steps", 0), ("horizon_steps", 2.5), ("horizon_steps", -3),
    ("dt_s", 0.0), ("dt_s", -0.015), ("dt_s", math.nan), ("dt_s", math.inf),
    ("qp_max_iter", 0), ("qp_max_iter", 10.0),
    ("qp_tol", 0.0), ("qp_tol", -1e-6), ("qp_tol", math.nan),
    ("qp_mode", "fast"),
    ("deadline_s", 0.0), ("deadline_s", -1.0), ("deadline_s", math.nan),
    ("max_consecutive_failures", 0), ("max_consecutive_failures", 1.5),
    ("inject_delay_s", -0.001), ("inject_delay_s", math.inf), ("inject_delay_s", 2.0),
])
def test_ocp_settings_validation(field, value):
    with pytest.raises(ValueError, match=f"OcpSettings.{field}"):
        OcpSettings(**{field: value})


def test_ocp_settings_accept_valid_values():
    s = OcpSettings(horizon_steps=10, dt_s=0.01, qp_max_iter=5, qp_tol=1e-8, qp_mode="robust", jit=False,
                    qp_fast_path=False, deadline_s=math.inf, max_consecutive_failures=1)
    assert s.horizon_steps == 10 and s.deadline_s == math.inf
    defaults = OcpSettings()
    assert (defaults.horizon_steps, defaults.dt_s, defaults.qp_tol) == (50, 0.015, 1e-6)  # paper: N = 50, Δt = 15 ms


def test_settings_locked_after_build(ctrl):
    ocp = ctrl.ocp
    before = ocp.settings
    with pytest.raises(SettingsLocked, match="after build"):
        ocp.settings = OcpSettings(horizon_steps=10)
    with pytest.raises(SettingsLocked, match="after build"):
        ocp.model = QuadrotorModel(P.replace(mass_kg=2.0))
    with pytest.raises(SettingsLocked, match="after build"):
        ocp.cost = mi_cost()
    assert ocp.settings is before
    assert issubclass(SettingsLocked, RuntimeError)
    # replace_settings describes a rebuilt OCP without touching this one
    assert ocp.replace_settings(horizon_steps=10).horizon_steps == 10 and ocp.settings.horizon_steps == N
    # before build() the settings may still change
    fresh = RtiOcp(MODEL, mi_cost())
    fresh.settings = OcpSettings(horizon_steps=10)
    assert fresh.settings.horizon_steps == 10


def test_unbuilt_and_uninitialized_use_is_refused():
    ocp = RtiOcp(MODEL, mi_cost(), OcpSettings(horizon_steps=3, jit=False, qp_fast_path=False))
    with pytest.raises(RuntimeError, match="build"):
        ocp.initialize(hover_state(P))
    ocp.build()
    with pytest.raises(RuntimeError, match="initialize"):
        ocp.prepare()


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_state_is_refused(ctrl, bad):
    xi = displaced_state()
    ctrl.initialize(xi)
    xi_bad = xi.copy()
    xi_bad[7] = bad
    with pytest.raises(ValueError, match="NaN or Inf"):
        ctrl.feedback(xi_bad, 0.5, helix_arc(), pilot_nu())
    ws, wt = ctrl.weights(0.5)
    yref, yN = ctrl.references(helix_arc(), pilot_nu())
    with pytest.raises(ValueError, match="NaN or Inf"):
        ctrl.ocp.feedback(xi_bad, yref, yN, ws, wt)


# ----------------------------------------------------------------------------- sizes


def test_qp_sizes_match_the_paper(ctrl):
    ocp = ctrl.ocp
    assert ocp._nw == N * (NX + NU) + NX == 1016  # "1016 optimization variables" for N = 50
    assert ocp._ix.shape == (N + 1, NX) and ocp._iu.shape == (N, NU)
    # w = [x̃0, ũ0, x̃1, ũ1, ..., x̃N]: the index arrays tile 0..1015 exactly once
    np.testing.assert_array_equal(np.sort(np.concatenate([ocp._ix.ravel(), ocp._iu.ravel()])), np.arange(1016))
    assert ocp._iu[0, 0] == NX and ocp._ix[1, 0] == NX + NU
    assert (ocp._A_sp.size1(), ocp._A_sp.size2()) == (N * NX, 1016)  # 800 dynamics equalities
    assert (ocp._H_sp.size1(), ocp._H_sp.size2()) == (1016, 1016)
    assert ocp.cost.ny == 20 and ocp.cost.ny_terminal == 16
    # bounds: Ω̃ in [0, 1] at stages 1..N, ũ in [-1, 1], everything else free, x̃0 free until feedback fixes it
    lb, ub = ocp._lbw, ocp._ubw
    assert np.all(lb[ocp._ix[1:][:, OM]] == 0.0) and np.all(ub[ocp._ix[1:][:, OM]] == 1.0)
    assert np.all(lb[ocp._iu] == -1.0) and np.all(ub[ocp._iu] == 1.0)
    assert np.isneginf(lb[ocp._ix[0]]).all() and np.isposinf(ub[ocp._ix[0]]).all()
    n_bounded = np.sum(np.isfinite(lb))
    assert n_bounded == N * 4 + N * 4  # 200 rotor speeds + 200 torques
    np.testing.assert_allclose(ocp.scaling.x[OM], OMEGA_MAX, rtol=0, atol=0)
    np.testing.assert_allclose(ocp.scaling.u, TAU_MAX, rtol=0, atol=0)


# ----------------------------------------------------------------------------- the tube's rows (minmpc.safety)


@pytest.mark.parametrize("stride, tube_qp_tol", [(1, 1e-8), (1, 1e-6), (10, 1e-6)])
@pytest.mark.parametrize("slack_weight", [0.0, 1e4])
def test_tube_rows_qp_matches_ipopt_on_the_same_qp(slack_weight, stride, tube_qp_tol):
    """The QP with the tube's rows, hard (slack_weight 0) or with the solver's exact L1 penalty (1e4 per m)
    (OcpSettings.safety mode "tube", RtiOcp.set_tube_rows) against IPOPT on the same QP, built here from the
    OCP's ingredients: the dynamics' linearization at the prepared iterate (rti_prep), the cost's Hessian
    and gradient, the boxes with x̃0 fixed, and the rows as general constraints with the bounds the feedback
    phase used.  A strong pilot tilt (0.35 rad, λ = 0.9) pulls the
    plan 0.03 m sideways from a reference held at the start, against rows of r_c = 0.01 m, so they bind
    (and at the L1 weight 1e4 the pull is worth more than keeping them: the soft rows give way).  For the
    soft rows IPOPT gets explicit slacks σ ≥ 0 on both sides, priced at the same weight.  At the box-only
    QPs' tolerance (1e-8) and at the rows' default (SafetySettings.tube_qp_tol, 1e-6); on every stage (the
    interior point takes those) and on every 10th (SafetySettings.row_stride's default: the active-set
    method settles them, the path compared here)."""
    from minmpc.riccati import IpmSettings
    from minmpc.safety import SafetySettings, TubeRows

    # (a first step, cold: on the strided rows the active-set method is given the factorizations a warm start
    # saves it, so that its solution is the one compared)
    ipm = IpmSettings() if stride == 1 else IpmSettings(active_set_factorizations=30, active_set_solves=50)
    c = make_controller(safety=SafetySettings(mode="tube", slack_weight=slack_weight, tube_qp_tol=tube_qp_tol),
                        ipm=ipm)
    ocp = c.ocp
    assert ocp.tube_rows_enabled
    xi = hover_state(P, pos_m=np.zeros(3))
    eta = np.zeros((N + 1, 3))
    nu = np.array([0.35, 0.0, *([OMEGA_HOV] * 4)])
    c.initialize(xi)
    c.prepare()
    w_lin = ocp._w.copy()
    frame = np.zeros((N + 1, 3, 3))
    frame[1:] = np.eye(3)[[1, 0, 2]] * np.array([1.0, 1.0, -1.0])[:, None]  # n = +y, e1 = +x, e2 = -z (right-handed)
    stages = np.unique(np.r_[np.arange(stride, N + 1, stride), N])
    rows = TubeRows(frame=frame, ref_pos_m=eta, stages=stages, radius_m=0.01, radial_fraction=0.8)
    ocp.set_tube_rows(rows)
    r = c.feedback(xi, 0.9, eta, nu)
    # every stage: the interior point; every 10th, hard: the active-set method; soft and pulled 3 r_c past
    # them, its priced rows do not settle in 30 factorizations and the interior point takes it (both compared)
    want = "active-set" if stride > 1 and slack_weight == 0.0 else "ipm"
    assert r.status is SolveStatus.OK and r.qp_path.value == want
    assert r.tube_rows == stages.size and r.tube_active > 0
    w = ocp._w.copy()
    # the reference QP
    yref, yN = c.references(eta, nu)
    ws, wt = c.weights(0.9)
    H, g = ocp._hessian_gradient(yref, yN, ws, wt)
    A, lba = ocp._prep_fn(w_lin)
    lbw, ubw = ocp._lbw.copy(), ocp._ubw.copy()
    x0 = xi / ocp.scaling.x
    lbw[ocp._ix[0]] = ubw[ocp._ix[0]] = x0
    G = np.zeros((stages.size * 3, ocp._nw))
    for k, i in enumerate(stages):
        G[3 * k:3 * k + 3, ocp._ix[i][0:3]] = ocp._Cg[i, :, 0:3]
    lg, ug = ocp._lg[stages].ravel(), ocp._ug[stages].ravel()
    m = len(lg)
    x = ca.SX.sym("x", ocp._nw)  # sparse matrices throughout: IPOPT then takes well under a second
    sl, su = ca.SX.sym("sl", m), ca.SX.sym("su", m)  # the soft rows' slacks (fixed at 0 for hard rows)
    Gx = ca.mtimes(ca.sparsify(ca.DM(G)), x)
    nlp = {"x": ca.vertcat(x, sl, su),
           "f": 0.5 * ca.dot(x, ca.mtimes(ca.DM(H), x)) + ca.dot(ca.DM(g), x) + slack_weight * ca.sum1(sl + su),
           "g": ca.vertcat(ca.mtimes(ca.DM(A), x), Gx + sl, Gx - su)}
    lbg = np.r_[np.asarray(ca.DM(lba)).ravel(), lg, np.full(m, -np.inf)]
    ubg = np.r_[np.asarray(ca.DM(lba)).ravel(), np.full(m, np.inf), ug]
    s_hi = np.inf if slack_weight > 0 else 0.0
    solver = ca.nlpsol("qp_ref", "ipopt", nlp, {"ipopt.print_level": 0, "print_time": False, "ipopt.tol": 1e-12,
                                                  "ipopt.hessian_constant": "yes", "ipopt.jac_c_constant": "yes",
                                                  "ipopt.jac_d_constant": "yes"})
    ref = np.asarray(solver(x0=np.r_[w_lin, np.zeros(2 * m)], lbx=np.r_[lbw, np.zeros(2 * m)],
                            ubx=np.r_[ubw, np.full(2 * m, s_hi)], lbg=lbg, ubg=ubg)["x"]).ravel()[:ocp._nw]
    assert solver.stats()["success"]
    diff = float(np.abs(w - ref).max())
    print(f"tube-row QP vs IPOPT at tol {tube_qp_tol:g}: max |dw| = {diff:.2e} (scaled); rows met {r.tube_active}")
    # both stop at KKT residuals of tube_qp_tol (ours) and 1e-12 (IPOPT's) in scaled units; the solution of a
    # well-conditioned convex QP moves by about the residual times the inverse Hessian's norm: 1e3 x the
    # tolerance leaves room for the latter (measured 2e-6 at 1e-6) while a row dropped or misplaced moves the
    # plan by its 0.02 m (0.02 scaled), 20x more than the bound at 1e-6
    assert diff < 1e3 * tube_qp_tol
    dev = rows.deviation_m(ocp.predicted_states()[:, 0:3])
    if slack_weight == 0.0:
        # the rows hold in the plan (to the interior point's tolerance), and the binding one is met
        # (met to the slack residual: the tolerance, or 1e-7 m, what the flights' books count as met)
        met = max(10 * tube_qp_tol, 1e-7)
        assert np.all(np.abs(dev) <= rows.half_width_m + met) and r.tube_slack_m < met
        assert float(dev[:, 0].max()) == pytest.approx(0.8 * 0.01, abs=met)
    else:
        # soft: the pull is worth more than the weight, the plan breaks its rows, and says by how much
        assert r.tube_slack_m == pytest.approx(float((np.abs(dev) - rows.half_width_m).max()), rel=1e-12)
        assert r.tube_slack_m > 1e-3


def test_a_tube_step_after_one_that_met_its_rows_is_factorized_in_the_preparation():
    """The rows solver's active set (the boxes' shifted multipliers and the rows' of their stages) is
    factorized in the preparation when the previous step met a row: a step whose active set stays then
    costs the feedback phase no factorization, and commands what the same step factorized in its feedback
    does (rows set after prepare_weights, so that nothing could be prepared for them)."""
    from minmpc.safety import SafetySettings, TubeRows

    xi = hover_state(P, pos_m=np.zeros(3))
    eta = np.zeros((N + 1, 3))
    nu = np.array([0.1, 0.0, *([OMEGA_HOV] * 4)])  # a pilot tilt that pulls the plan past rows of r_c = 0.03 m
    frame = np.zeros((N + 1, 3, 3))
    frame[1:] = np.eye(3)[[1, 0, 2]] * np.array([1.0, 1.0, -1.0])[:, None]  # n = +y, e1 = +x, e2 = -z
    rows = TubeRows(frame=frame, ref_pos_m=eta, stages=np.arange(10, N + 1, 10), radius_m=0.03,
                    radial_fraction=0.8)
    runs = {}
    for prepared in (True, False):
        c = make_controller(safety=SafetySettings(mode="tube", slack_weight=1e4))
        c.initialize(xi)
        runs[prepared] = []
        for k in range(4):
            c.prepare()
            if prepared:
                c.ocp.set_tube_rows(rows)
                c.prepare_weights(0.9)
            else:
                c.prepare_weights(0.9)
                c.ocp.set_tube_rows(rows)
            runs[prepared].append(c.feedback(xi, 0.9, eta, nu))
            c.shift()
    for k, (a, b) in enumerate(zip(runs[True], runs[False])):
        print(f"step {k}: prepared {a.qp_path.value} {a.qp_iter} factorizations, {a.tube_active} rows met; "
              f"in the feedback {b.qp_path.value} {b.qp_iter}; max |dtau| {np.abs(a.tau_nm - b.tau_nm).max():.1e}")
        assert a.status is SolveStatus.OK and b.status is SolveStatus.OK and a.tube_active > 0
        # one working set's equality QP, factorized in either phase: the same solution to rounding
        np.testing.assert_allclose(a.tau_nm, b.tau_nm, rtol=0, atol=1e-9 * TAU_MAX)
    # the first step met its rows cold; the next ones kept its active set and were factorized ahead
    assert all(r.qp_path is QpPath.ACTIVE_SET and r.qp_iter == 0 for r in runs[True][1:])
    assert all(r.qp_path is QpPath.ACTIVE_SET and r.qp_iter >= 1 for r in runs[False][1:])


def test_a_step_without_rows_in_tube_mode_is_the_paper_step_bit_for_bit():
    """Rows cleared (set_tube_rows(None)) or never set: the step is the blend-only OCP's, bit for bit."""
    from minmpc.safety import SafetySettings

    paper = make_controller()
    tube = make_controller(safety=SafetySettings(mode="tube"))
    xi = displaced_state()
    out = []
    for c, clear in ((paper, False), (tube, True)):
        c.initialize(xi)
        res = []
        for k in range(5):
            c.prepare()
            if clear:
                c.ocp.set_tube_rows(None)
            res.append(c.feedback(xi, 0.7, helix_arc(), pilot_nu()))
            c.shift()
        out.append(res)
    for a, b in zip(*out):
        np.testing.assert_array_equal(a.tau_nm, b.tau_nm)
        np.testing.assert_array_equal(a.x_pred, b.x_pred)
        assert b.tube_rows == 0 and b.tube_slack_m == 0.0


def test_no_tube_rows_on_the_step_after_an_overrun():
    """A late plan flies from a later stage than it planned to start at: rows holding it at their bound would
    turn that timing error into the next step's relaxation, so the step after an overrun poses none."""
    from minmpc.safety import SafetySettings, tube_halfspaces

    c = make_controller(safety=SafetySettings(mode="tube", activation_fraction=0.0), deadline_s=1e-9)
    xi = displaced_state()
    c.initialize(xi)
    c.prepare()
    rows = tube_halfspaces(c.predicted_positions(), helix_arc(), 0.175, c.settings.ocp.safety)
    assert rows.active  # (the plan sits 0.1 m off the arc: rows on every 10th stage)
    c.ocp.set_tube_rows(rows)
    r = c.feedback(xi, 0.5, helix_arc(), pilot_nu())
    assert r.status is SolveStatus.OVERRUN and r.tube_rows == N // 10  # a deadline of 1 ns: every step is late
    c.shift()
    c.prepare()
    c.ocp.set_tube_rows(tube_halfspaces(c.predicted_positions(), helix_arc(), 0.175, c.settings.ocp.safety))
    r = c.feedback(xi, 0.5, helix_arc(), pilot_nu())
    assert r.tube_rows == 0 and c.counters.tube_skipped_late == 1
