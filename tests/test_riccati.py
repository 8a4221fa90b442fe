"""The Riccati fast path (minmpc.riccati) against CasADi, a dense KKT solve and HPIPM.

Tolerances:
* linearization, compiled C vs CasADi's own evaluation of the same expression graph:
  rounding only (-O3 may reassociate), 1e-12 on O(1..100) entries;
* Riccati vs a dense KKT solve of the same equality-constrained QP (1016 unknowns, 816
  equalities, numpy LAPACK): both are direct methods; the KKT matrix's condition number
  is ~1e8 here, so 1e-8 in the scaled variables (O(1)) is the honest bound;
* Riccati vs HPIPM when no bound is active: HPIPM stops at its 1e-6 residual tolerance
  in scaled units, so 1e-5 on the iterate.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from minmpc.inproc import ClosedLoop, RunOptions
from minmpc.model import QuadrotorModel, QuadrotorParams, StateIndex, hover_state
from minmpc.ocp import OcpSettings, QpPath, SolveStatus
from minmpc.riccati import RiccatiStatus
from minmpc.service.controller import MiSettings, MixedInitiativeController
from minmpc.sim.scenario import builtin_scenario, load_scenario

MODEL = QuadrotorModel()
P = QuadrotorParams()
N = 50
NX, NU = 16, 4
DT = 0.015


def _controller(fast: bool, qp_solver: str = "ipm") -> MixedInitiativeController:
    return MixedInitiativeController(MODEL, MiSettings(ocp=OcpSettings(deadline_s=math.inf, qp_fast_path=fast,
                                                                       qp_solver=qp_solver))).build()


@pytest.fixture(scope="module")
def pair():
    return _controller(True), _controller(False)


def _state() -> np.ndarray:
    """Near the reference's start, slightly off in every state: no bound becomes active."""
    xi = hover_state(P, pos_m=np.array([0.19, 0.01, 1.005]))
    xi[StateIndex.EULER] = (0.01, -0.01, 0.02)
    xi[StateIndex.VEL_BODY] = (0.02, 0.1, 0.01)
    xi[StateIndex.RATE_BODY] = (0.02, -0.01, 0.01)
    xi[StateIndex.OMEGA] += (0.0002, -0.0002, 0.0001, 0.0)
    return xi


def _refs():
    t = np.arange(N + 1) * DT
    eta = np.stack([0.2 * np.cos(0.8 * t), 0.2 * np.sin(0.8 * t), 1.0 + 0.05 * t], axis=1)
    nu = np.array([0.05, -0.04, *(P.omega_hover_khz * np.array([1.01, 0.99, 1.0, 1.0]))])
    return 0.6, eta, nu


def _warm(c: MixedInitiativeController, steps: int = 3) -> None:
    """A non-trivial iterate: a few RTI steps at the same state."""
    lam, eta, nu = _refs()
    c.initialize(_state())
    for _ in range(steps):
        c.prepare()
        c.feedback(_state(), lam, eta, nu)
        c.shift()


def test_compiled_linearization_equals_casadi(pair):
    fast, _ = pair
    ocp = fast.ocp
    _warm(fast)
    ocp.prepare()
    w = ocp._w
    worst = 0.0
    for i in (0, 1, 17, N - 1):
        x, u = w[ocp._ix[i]], w[ocp._iu[i]]
        F, J = (np.asarray(v) for v in ocp._F_lin(x, u))
        A, B = J[:, :NX], J[:, NX:]
        c = F.ravel() - A @ x - B @ u
        for got, want in ((ocp._fast.A[i], A), (ocp._fast.B[i], B), (ocp._fast.c[i], c)):
            worst = max(worst, float(np.max(np.abs(got - want))))
    print(f"compiled vs CasADi linearization: max |diff| = {worst:.2e}")
    assert worst < 1e-12


def _kkt_solution(ocp, xi, yref, yterm, W, WN) -> np.ndarray:
    """The equality-constrained QP of the current linearization, solved as one dense KKT system."""
    nw = ocp._nw
    Q, S, R, QN = ocp._cost_hessian(W, WN)
    q, r, qN = ocp._cost_gradients(yref, yterm, W, WN)
    H = np.zeros((nw, nw))
    g = np.zeros(nw)
    for i in range(N):
        ix, iu = ocp._ix[i], ocp._iu[i]
        H[np.ix_(ix, ix)] = Q
        H[np.ix_(ix, iu)] = S
        H[np.ix_(iu, ix)] = S.T
        H[np.ix_(iu, iu)] = R
        g[ix], g[iu] = q[i], r[i]
    H[np.ix_(ocp._ix[N], ocp._ix[N])] = QN
    g[ocp._ix[N]] = qN
    rows = []
    rhs = []
    E0 = np.zeros((NX, nw))
    E0[:, ocp._ix[0]] = np.eye(NX)
    rows.append(E0)
    rhs.append(ocp._scale_x(xi))
    for i in range(N):
        Ei = np.zeros((NX, nw))
        Ei[:, ocp._ix[i]] = ocp._fast.A[i]
        Ei[:, ocp._iu[i]] = ocp._fast.B[i]
        Ei[:, ocp._ix[i + 1]] = -np.eye(NX)
        rows.append(Ei)
        rhs.append(-ocp._fast.c[i])
    E = np.vstack(rows)
    m = E.shape[0]
    K = np.block([[H, E.T], [E, np.zeros((m, m))]])
    sol = np.linalg.solve(K, np.concatenate([-g, np.concatenate(rhs)]))
    return sol[:nw]


def test_riccati_solves_the_equality_qp_exactly_and_matches_hpipm(pair):
    fast, slow = pair
    lam, eta, nu = _refs()
    _warm(fast)
    _warm(slow)
    slow.ocp._w = fast.ocp._w.copy()  # the same iterate going in: only the QP solvers differ
    xi = _state()
    yref, yterm = fast.references(eta, nu)
    W, WN = fast.weights(lam)
    fast.prepare()
    r_fast = fast.feedback(xi, lam, eta, nu)
    assert r_fast.qp_path is QpPath.RICCATI and r_fast.status is SolveStatus.OK and r_fast.qp_iter == 0
    w_kkt = _kkt_solution(fast.ocp, xi, yref, yterm, W, WN)
    d_kkt = float(np.max(np.abs(fast.ocp._w - w_kkt)))
    slow.prepare()
    r_slow = slow.feedback(xi, lam, eta, nu)
    assert r_slow.qp_path is QpPath.HPIPM and r_slow.qp_iter > 0
    d_hpipm = float(np.max(np.abs(fast.ocp._w - slow.ocp._w)))
    print(f"Riccati vs dense KKT: {d_kkt:.2e}; vs HPIPM: {d_hpipm:.2e} (scaled)")
    assert d_kkt < 1e-8
    assert d_hpipm < 1e-5
    np.testing.assert_allclose(r_fast.tau_nm, r_slow.tau_nm, rtol=0, atol=1e-5 * P.tau_max_nm)


@pytest.mark.parametrize("qp_solver", ["hpipm", "ipm"])
def test_an_active_bound_hands_the_step_over(pair, qp_solver):
    """A torque box that the unconstrained solution violates: with ``qp_solver="hpipm"`` HPIPM solves, with
    the same result as HPIPM alone; with ``"ipm"`` the interior point does, within 1e-5 of HPIPM (which stops
    at its 1e-6 residual tolerance, as above; tests/test_boxqp.py compares with a tight HPIPM)."""
    fast, slow = pair
    if qp_solver == "hpipm":
        fast = _controller(True, "hpipm")
    lam, eta, nu = _refs()
    _warm(fast)
    _warm(slow)
    slow.ocp._w = fast.ocp._w.copy()
    xi = _state()
    hover = np.full(NU, P.tau_hover_nm)
    box = (np.tile(hover - 0.001, (N, 1)), np.tile(hover + 0.001, (N, 1)))  # ±1 mN·m: binds at once
    before = fast.ocp.counters.fast_path_fallbacks
    fast.prepare()
    slow.prepare()
    r_fast = fast.feedback(xi, lam, eta, nu, tau_box_nm=box)
    r_slow = slow.feedback(xi, lam, eta, nu, tau_box_nm=box)
    assert fast.ocp.counters.fast_path_fallbacks == before + 1
    assert np.all(np.abs(r_fast.tau_nm - hover) <= 0.001 + 1e-6 * P.tau_max_nm)
    assert np.all(np.abs(r_slow.tau_nm - hover) <= 0.001 + 1e-6 * P.tau_max_nm)
    if qp_solver == "hpipm":
        assert r_fast.qp_path is QpPath.HPIPM
        np.testing.assert_array_equal(fast.ocp._w, slow.ocp._w)  # the same HPIPM call on the same data
    else:
        assert r_fast.qp_path is QpPath.IPM and fast.ocp.counters.ipm_solves >= 1
        assert float(np.max(np.abs(fast.ocp._w - slow.ocp._w))) < 1e-5


@pytest.mark.parametrize("part, status", [("factorize", RiccatiStatus.NOT_CONVEX),
                                          ("solve_factored", RiccatiStatus.NON_FINITE)])
def test_a_failed_fast_path_falls_back_to_hpipm(pair, monkeypatch, part, status):
    fast, slow = pair
    lam, eta, nu = _refs()
    _warm(fast)
    _warm(slow)
    slow.ocp._w = fast.ocp._w.copy()
    monkeypatch.setattr(fast.ocp._fast, part, lambda *a, **k: status)
    fast.prepare()
    slow.prepare()
    r = fast.feedback(_state(), lam, eta, nu)
    r_ref = slow.feedback(_state(), lam, eta, nu)
    assert r.status is SolveStatus.OK and r.qp_path is QpPath.HPIPM
    np.testing.assert_array_equal(r.tau_nm, r_ref.tau_nm)


def test_factorizing_in_the_preparation_gives_the_same_step_bit_for_bit(pair):
    """prepare_weights moves the matrix recursion before the state arrives; nothing else changes."""
    fast, _ = pair
    lam, eta, nu = _refs()
    _warm(fast)
    w0 = fast.ocp.iterate()
    late0 = fast.ocp.late_factorizations
    fast.prepare()
    r_late = fast.feedback(_state(), lam, eta, nu)  # factorized inside the feedback phase
    w_late = fast.ocp.iterate()
    assert fast.ocp.late_factorizations == late0 + 1
    fast.ocp.restore_iterate(w0)
    fast.prepare()
    fast.prepare_weights(lam)
    assert fast.ocp._fast.factorized
    r_early = fast.feedback(_state(), lam, eta, nu)
    assert fast.ocp.late_factorizations == late0 + 1  # not again
    assert r_early.qp_path is QpPath.RICCATI
    np.testing.assert_array_equal(r_early.tau_nm, r_late.tau_nm)
    np.testing.assert_array_equal(fast.ocp.iterate(), w_late)


def test_a_lambda_changed_after_the_preparation_is_factorized_again(pair):
    """The service's pilot-loss cap lowers λ in the feedback phase: the factors of the prepared λ are not used."""
    fast, _ = pair
    lam, eta, nu = _refs()
    _warm(fast)
    w0 = fast.ocp.iterate()
    fast.prepare()
    fast.prepare_weights(lam)
    late0 = fast.ocp.late_factorizations
    r_capped = fast.feedback(_state(), 0.3, eta, nu)
    assert fast.ocp.late_factorizations == late0 + 1
    fast.ocp.restore_iterate(w0)
    fast.prepare()
    fast.prepare_weights(0.3)
    r_ref = fast.feedback(_state(), 0.3, eta, nu)
    np.testing.assert_array_equal(r_capped.tau_nm, r_ref.tau_nm)
    fast.ocp.restore_iterate(w0)
    fast.prepare()
    assert not np.array_equal(fast.feedback(_state(), lam, eta, nu).tau_nm, r_capped.tau_nm)  # λ matters


def test_the_two_parts_refuse_to_run_out_of_order(pair):
    fast, _ = pair
    _warm(fast)
    rs = fast.ocp._fast
    fast.prepare()
    assert not rs.factorized  # a new linearization drops the old factors
    z = np.zeros
    with pytest.raises(RuntimeError, match=r"solve_factored\(\) before factorize\(\)"):
        rs.solve_factored(z((N, NX)), z((N, NU)), z(NX), z(NX), fast.ocp._lbw, fast.ocp._ubw, z(fast.ocp._nw))
    with pytest.raises(RuntimeError, match=r"prepare_weights\(\) before prepare\(\)"):
        fast.ocp.shift()
        fast.prepare_weights(0.5)


def test_fast_path_needs_jit():
    with pytest.raises(ValueError, match="OcpSettings.qp_fast_path needs jit=True"):
        OcpSettings(jit=False)


@pytest.mark.slow
@pytest.mark.parametrize("scenario", ["helix-novice", "helix-experienced"])
def test_closed_loop_is_unchanged_by_the_fast_path(scenario):
    """The issue's criterion for any QP shortcut: the closed loop within 1e-4 m over the shipped scenarios."""
    sc = load_scenario(builtin_scenario(scenario))
    runs = {}
    for fast in (True, False):
        mi = MiSettings(ocp=dataclasses.replace(OcpSettings(), deadline_s=math.inf, qp_fast_path=fast))
        loop = ClosedLoop(sc, RunOptions(deadline_s=math.inf), mi_settings=mi)
        runs[fast] = (loop.run(None), loop.controller.ocp.counters.fast_path_fallbacks)
    (a, fallbacks), (b, _) = runs[True], runs[False]
    dp = max(float(np.linalg.norm(ra.xi[0:3] - rb.xi[0:3])) for ra, rb in zip(a.records, b.records))
    dlam = max(abs(ra.lam - rb.lam) for ra, rb in zip(a.records, b.records))
    share = np.mean([ra.qp_iter == 0 for ra in a.records])
    print(f"\n{scenario}: fast path vs HPIPM over {len(a.records)} steps: max |Δp| = {dp:.2e} m, "
          f"max |Δλ| = {dlam:.2e}; {100 * share:.1f} % of steps solved by Riccati, {fallbacks} handed to HPIPM")
    assert len(a.records) == len(b.records) == 1333
    assert dp < 1e-4 and dlam < 1e-4
