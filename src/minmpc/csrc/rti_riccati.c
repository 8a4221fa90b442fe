/*
 * RTI fast path: linearization at the guess and a Riccati solve of the
 * equality-constrained LQ problem (minmpc.riccati).
 *
 * Compiled together with the CasADi-generated C of the one-stage
 * linearization `rti_lin(x̃, ũ) -> (F̃, ∂F̃/∂[x̃; ũ])` (prepended by
 * minmpc.riccati before compiling), so that no data crosses into Python
 * between the stages.  NX, NU are #defined there too.
 *
 * Layouts (all double, row-major unless said):
 *   w      the iterate [x0, u0, x1, u1, ..., xN], length N (NX + NU) + NX
 *   A      N x NX x NX,  B  N x NX x NU,  c  N x NX   (x_{i+1} = A_i x_i + B_i u_i + c_i)
 *   Q      NX x NX, S NX x NU (cross term x' S u), R NU x NU, QN NX x NX: the cost's Hessian blocks
 *   q      N x NX,  r  N x NU,  qN  NX: the cost's gradient (linear) terms per stage
 * Every buffer is the caller's: the functions are reentrant.
 */

#include <math.h>
#include <string.h>

#define NZ (NX + NU)
/* Rows of a matrix product accumulated at once: RB x NX accumulators stay in registers (2 x 16 doubles:
 * 8 AVX2 registers), where one row at a time is bound by the FMA latency; each entry still sums its
 * terms in the order m = 0, 1, ... (measured: the factorization 75 -> 37 us, the vector solve 14 -> 9 us). */
#define RB 2
#if NX % RB
#error "NX must be a multiple of RB"
#endif

/* CasADi's work sizes of rti_lin, for the caller to allocate iw (casadi_int) and w (double). */
int mpc_lin_work(long long *sz_iw, long long *sz_w) {
    casadi_int a, r, iw, w;
    if (rti_lin_work(&a, &r, &iw, &w)) return 1;
    if (a > 2 || r > 2) return 2; /* rti_lin has two inputs and two outputs */
    *sz_iw = (long long)iw;
    *sz_w = (long long)w;
    return 0;
}

/* Linearize every stage at the iterate w: A_i, B_i and c_i = F(x̄_i, ū_i) − A_i x̄_i − B_i ū_i; and *defect, the
   iterate's largest shooting defect max_i |F(x̄_i, ū_i) − x̄_{i+1}|∞ (F is at hand here). */
int mpc_lin(int N, const double *w, double *A, double *B, double *c, casadi_int *iw, double *work, double *defect) {
    double F[NX], J[NX * NZ];
    double worst = 0.0;
    const casadi_real *arg[2];
    casadi_real *res[2];
    for (int i = 0; i < N; ++i) {
        const double *x = w + i * NZ, *u = x + NX;
        arg[0] = x;
        arg[1] = u;
        res[0] = F;
        res[1] = J;
        if (rti_lin(arg, res, iw, work, 0)) return 1;
        double *Ai = A + i * NX * NX, *Bi = B + i * NX * NU, *ci = c + i * NX;
        const double *xnext = w + (i + 1) * NZ;
        for (int r = 0; r < NX; ++r) {
            double d = fabs(F[r] - xnext[r]);
            if (d > worst || d != d) worst = d; /* (a NaN, once in, stays: there is no guess to trust) */
            double acc = F[r];
            for (int k = 0; k < NX; ++k) { /* J is column-major: J[r + NX * col] */
                Ai[r * NX + k] = J[r + NX * k];
                acc -= J[r + NX * k] * x[k];
            }
            for (int k = 0; k < NU; ++k) {
                Bi[r * NU + k] = J[r + NX * (NX + k)];
                acc -= J[r + NX * (NX + k)] * u[k];
            }
            ci[r] = acc;
        }
    }
    *defect = worst;
    return 0;
}

/*
 * The LQ problem
 *   minimize  Σ_i ½[x;u]'[Q S; S' R][x;u] + q_i'x + r_i'u  +  ½ x_N'QN x_N + qN'x_N
 *   subject to x_0 = x0, x_{i+1} = A_i x_i + B_i u_i + c_i
 * is solved by the Riccati recursion in two parts, as RTI splits its work:
 *
 *   mpc_factor (preparation phase: needs only the linearization and the
 *     Hessian blocks, both known before the state and the pilot's input
 *     arrive) — the matrix recursion P_i, the Cholesky factor L_i of
 *     Huu_i = R + B_i' P_{i+1} B_i, Hux_i = S' + B_i' P_{i+1} A_i and the
 *     feedback gains K_i = −Huu_i⁻¹ Hux_i; O(N nx³);
 *   mpc_solve (feedback phase: the gradients, which carry the pilot's νʳ,
 *     and x0) — the vector recursion p_i, k_i = −Huu_i⁻¹ hu_i and the
 *     forward pass, then the bound check; O(N nx²).
 *
 * Stored per stage: P (N+1) x NX x NX (P_N = QN), L N x NU x NU, Hux N x NU x NX,
 * K N x NU x NX; k N x NU is workspace of mpc_solve.
 */

/* In-place Cholesky of a symmetric NU x NU matrix (lower factor); 1 if not positive definite. */
static int chol(double *L) {
    for (int j = 0; j < NU; ++j) {
        double d = L[j * NU + j];
        for (int k = 0; k < j; ++k) d -= L[j * NU + k] * L[j * NU + k];
        if (!(d > 0.0)) return 1;
        d = sqrt(d);
        L[j * NU + j] = d;
        for (int i = j + 1; i < NU; ++i) {
            double s = L[i * NU + j];
            for (int k = 0; k < j; ++k) s -= L[i * NU + k] * L[j * NU + k];
            L[i * NU + j] = s / d;
        }
    }
    return 0;
}

/* Solve (L L') X = Bm for the NU x m matrix Bm (row-major, overwritten by X).  A vector (m = 1, the vector
 * recursion's k_i) by scalar substitution; the gains' m = NX columns over whole rows, contiguous in the
 * columns so that they vectorize (column by column each scalar substitution waits on the one before),
 * each entry's terms in the same order either way. */
static void chol_solve(const double *L, double *Bm, int m) {
    if (m == 1) {
        double y[NU];
        for (int i = 0; i < NU; ++i) {
            double s = Bm[i];
            for (int k = 0; k < i; ++k) s -= L[i * NU + k] * y[k];
            y[i] = s / L[i * NU + i];
        }
        for (int i = NU - 1; i >= 0; --i) {
            double s = y[i];
            for (int k = i + 1; k < NU; ++k) s -= L[k * NU + i] * Bm[k];
            y[i] = s / L[i * NU + i];
            Bm[i] = y[i];
        }
        return;
    }
    for (int i = 0; i < NU; ++i) { /* forward: L Y = Bm */
        double *yi = Bm + i * m;
        for (int k = 0; k < i; ++k) {
            const double lik = L[i * NU + k], *yk = Bm + k * m;
            for (int c = 0; c < m; ++c) yi[c] -= lik * yk[c];
        }
        const double d = L[i * NU + i];
        for (int c = 0; c < m; ++c) yi[c] /= d;
    }
    for (int i = NU - 1; i >= 0; --i) { /* backward: L' X = Y */
        double *xi = Bm + i * m;
        for (int k = i + 1; k < NU; ++k) {
            const double lki = L[k * NU + i], *xk = Bm + k * m;
            for (int c = 0; c < m; ++c) xi[c] -= lki * xk[c];
        }
        const double d = L[i * NU + i];
        for (int c = 0; c < m; ++c) xi[c] /= d;
    }
}

/* The matrix part of the recursion for the Hessian blocks plus an optional diagonal: sig (N+1) x NZ
 * in the layout of w (stage N: its first NX entries), or NULL, and optional dense stage additions
 * Hd (N+1) x NZ x NZ ([x; u] of each stage, stage N: its NX x NX corner), or NULL.  The interior
 * point and the active-set method of rti_ipm.c add their barrier / penalty terms there: boxes on
 * the diagonal, general rows d as λ/s d d'.
 * Stages top..0 are computed (top = N: all of them); below N the recursion starts from the stored
 * P_{top+1}, valid when nothing of stages > top changed since it was computed — the active-set
 * method's changes are mostly in the first stages, where the new input acts. */
static int factor_core(int N, int top, const double *A, const double *B, const double *Q, const double *S,
                       const double *R, const double *QN, const double *sig, const double *Hd, double *P,
                       double *Lst, double *Huxst, double *K) {
    double PA[NX * NX], PB[NX * NU], Pn[NX * NX], Pt[NX * NX], L[NU * NU], Hux[NU * NX], Kt[NU * NX];
    if (top >= N) {
        top = N - 1;
        memcpy(Pn, QN, sizeof Pn);
        if (sig)
            for (int a = 0; a < NX; ++a) Pn[a * NX + a] += sig[N * NZ + a];
        if (Hd)
            for (int a = 0; a < NX; ++a)
                for (int b = 0; b < NX; ++b) Pn[a * NX + b] += Hd[N * NZ * NZ + a * NZ + b];
        memcpy(P + N * NX * NX, Pn, sizeof Pn);
    } else {
        memcpy(Pn, P + (top + 1) * NX * NX, sizeof Pn);
    }
    for (int i = top; i >= 0; --i) {
        const double *Ai = A + i * NX * NX, *Bi = B + i * NX * NU;
        /* PA = Pn A, PB = Pn B: RB rows at a time, accumulators in registers */
        for (int a = 0; a < NX; a += RB) {
            double acc[RB][NX], accb[RB][NU];
            for (int r = 0; r < RB; ++r) {
                for (int b = 0; b < NX; ++b) acc[r][b] = 0.0;
                for (int b = 0; b < NU; ++b) accb[r][b] = 0.0;
            }
            for (int m = 0; m < NX; ++m) {
                const double *Am = Ai + m * NX, *Bm = Bi + m * NU;
                for (int r = 0; r < RB; ++r) {
                    const double p = Pn[(a + r) * NX + m];
                    for (int b = 0; b < NX; ++b) acc[r][b] += p * Am[b];
                    for (int b = 0; b < NU; ++b) accb[r][b] += p * Bm[b];
                }
            }
            for (int r = 0; r < RB; ++r) {
                memcpy(PA + (a + r) * NX, acc[r], sizeof acc[r]);
                memcpy(PB + (a + r) * NU, accb[r], sizeof accb[r]);
            }
        }
        /* Pt = Q + A' PA (rows a, a+1 of A' = columns of A) */
        for (int a = 0; a < NX; a += RB) {
            double acc[RB][NX];
            for (int r = 0; r < RB; ++r)
                for (int b = 0; b < NX; ++b) acc[r][b] = Q[(a + r) * NX + b];
            if (sig)
                for (int r = 0; r < RB; ++r) acc[r][a + r] += sig[i * NZ + a + r];
            if (Hd)
                for (int r = 0; r < RB; ++r)
                    for (int b = 0; b < NX; ++b) acc[r][b] += Hd[i * NZ * NZ + (a + r) * NZ + b];
            for (int m = 0; m < NX; ++m) {
                const double *PAm = PA + m * NX;
                for (int r = 0; r < RB; ++r) {
                    const double x = Ai[m * NX + a + r];
                    for (int b = 0; b < NX; ++b) acc[r][b] += x * PAm[b];
                }
            }
            for (int r = 0; r < RB; ++r) memcpy(Pt + (a + r) * NX, acc[r], sizeof acc[r]);
        }
        /* Huu = R + B'PB, Hux = S' + B'PA */
        {
            double acc[NU][NX], accb[NU][NU];
            for (int a = 0; a < NU; ++a) {
                for (int b = 0; b < NX; ++b) acc[a][b] = S[b * NU + a];
                for (int b = 0; b < NU; ++b) accb[a][b] = R[a * NU + b];
                if (sig) accb[a][a] += sig[i * NZ + NX + a];
                if (Hd) {
                    const double *Hu = Hd + i * NZ * NZ + (NX + a) * NZ; /* row NX + a: [u_a x-part, u-part] */
                    for (int b = 0; b < NX; ++b) acc[a][b] += Hu[b];
                    for (int b = 0; b < NU; ++b) accb[a][b] += Hu[NX + b];
                }
            }
            for (int m = 0; m < NX; ++m) {
                const double *PAm = PA + m * NX, *PBm = PB + m * NU;
                for (int a = 0; a < NU; ++a) {
                    const double x = Bi[m * NU + a];
                    for (int b = 0; b < NX; ++b) acc[a][b] += x * PAm[b];
                    for (int b = 0; b < NU; ++b) accb[a][b] += x * PBm[b];
                }
            }
            memcpy(Hux, acc, sizeof Hux);
            memcpy(L, accb, sizeof L);
        }
        for (int a = 0; a < NU; ++a)
            for (int b = a + 1; b < NU; ++b) L[a * NU + b] = L[b * NU + a] = 0.5 * (L[a * NU + b] + L[b * NU + a]);
        if (chol(L)) return 2;
        memcpy(Kt, Hux, sizeof Kt);
        chol_solve(L, Kt, NX);
        for (int a = 0; a < NU * NX; ++a) Kt[a] = -Kt[a];
        /* Pt += Hux' K */
        for (int a = 0; a < NX; ++a)
            for (int m = 0; m < NU; ++m) {
                const double h = Hux[m * NX + a];
                for (int b = 0; b < NX; ++b) Pt[a * NX + b] += h * Kt[m * NX + b];
            }
        for (int a = 0; a < NX; ++a)
            for (int b = 0; b < a; ++b) Pt[a * NX + b] = Pt[b * NX + a];
        memcpy(Pn, Pt, sizeof Pn);
        memcpy(P + i * NX * NX, Pt, sizeof Pt);
        memcpy(Lst + i * NU * NU, L, sizeof L);
        memcpy(Huxst + i * NU * NX, Hux, sizeof Hux);
        memcpy(K + i * NU * NX, Kt, sizeof Kt);
    }
    return 0;
}

/* The matrix part of the recursion.  Returns 0, or 2 if some Huu_i is not positive definite. */
int mpc_factor(int N, const double *A, const double *B, const double *Q, const double *S, const double *R,
               const double *QN, double *P, double *Lst, double *Huxst, double *K) {
    return factor_core(N, N, A, B, Q, S, R, QN, NULL, NULL, P, Lst, Huxst, K);
}

/*
 * The vector part and the forward pass with the factors of mpc_factor; the
 * solution goes into w_out.  Then every entry of w_out but x0 is checked
 * against [lbw, ubw].
 * Returns 0 (solved, inside the bounds), 1 (solved, some bound violated: the
 * caller solves the inequality-constrained QP instead), 3 (a non-finite value).
 */
/* The vector part and the forward pass alone.  The gradients are read with strides (q_i = q + i qs,
 * r_i = r + i rs), so that the interior point can pass one in the layout of w. */
static void lq_solve(int N, const double *A, const double *B, const double *c, const double *P,
                     const double *Lst, const double *Huxst, const double *K, const double *q, int qs,
                     const double *r, int rs, const double *qN, const double *x0, double *k, double *w_out) {
    double p[NX], v[NX], hu[NU];
    memcpy(p, qN, sizeof p);
    for (int i = N - 1; i >= 0; --i) {
        const double *Ai = A + i * NX * NX, *Bi = B + i * NX * NU, *ci = c + i * NX;
        const double *Pn = P + (i + 1) * NX * NX, *L = Lst + i * NU * NU, *Hux = Huxst + i * NU * NX;
        /* v = P c + p  (P symmetric: column m of P is row m) */
        memcpy(v, p, sizeof v);
        for (int m = 0; m < NX; ++m) {
            const double cm = ci[m], *Pm = Pn + m * NX;
            for (int a = 0; a < NX; ++a) v[a] += Pm[a] * cm;
        }
        for (int a = 0; a < NU; ++a) hu[a] = r[i * rs + a];
        for (int m = 0; m < NX; ++m)
            for (int a = 0; a < NU; ++a) hu[a] += Bi[m * NU + a] * v[m];
        double *ki = k + i * NU;
        memcpy(ki, hu, sizeof hu);
        chol_solve(L, ki, 1);
        for (int a = 0; a < NU; ++a) ki[a] = -ki[a];
        for (int a = 0; a < NX; ++a) p[a] = q[i * qs + a];
        for (int m = 0; m < NX; ++m) {
            const double vm = v[m], *Am = Ai + m * NX;
            for (int a = 0; a < NX; ++a) p[a] += Am[a] * vm;
        }
        for (int m = 0; m < NU; ++m) {
            const double km = ki[m], *Hm = Hux + m * NX;
            for (int a = 0; a < NX; ++a) p[a] += Hm[a] * km;
        }
    }
    double x[NX], xn[NX];
    memcpy(x, x0, sizeof x);
    for (int i = 0; i < N; ++i) {
        const double *Ai = A + i * NX * NX, *Bi = B + i * NX * NU, *ci = c + i * NX;
        const double *Ki = K + i * NU * NX, *ki = k + i * NU;
        double *wx = w_out + i * NZ, *wu = wx + NX;
        memcpy(wx, x, sizeof x);
        for (int a = 0; a < NU; ++a) wu[a] = ki[a];
        for (int b = 0; b < NX; ++b)
            for (int a = 0; a < NU; ++a) wu[a] += Ki[a * NX + b] * x[b];
        for (int a = 0; a < NX; ++a) xn[a] = ci[a];
        for (int b = 0; b < NX; ++b)
            for (int a = 0; a < NX; ++a) xn[a] += Ai[a * NX + b] * x[b];
        for (int b = 0; b < NU; ++b)
            for (int a = 0; a < NX; ++a) xn[a] += Bi[a * NU + b] * wu[b];
        memcpy(x, xn, sizeof x);
    }
    memcpy(w_out + N * NZ, x, sizeof x);
}

int mpc_solve(int N, const double *A, const double *B, const double *c, const double *P, const double *Lst,
              const double *Huxst, const double *K, const double *q, const double *r, const double *qN,
              const double *x0, const double *lbw, const double *ubw, double *k, double *w_out) {
    lq_solve(N, A, B, c, P, Lst, Huxst, K, q, NX, r, NU, qN, x0, k, w_out);
    const int nw = N * NZ + NX;
    int violated = 0;
    for (int j = 0; j < nw; ++j) {
        if (!isfinite(w_out[j])) return 3;
        if (j >= NX && (w_out[j] < lbw[j] || w_out[j] > ubw[j])) violated = 1;
    }
    return violated;
}
