/*
 * The RTI QP with its inequality constraints: a primal-dual interior point
 * whose Newton systems are solved by the Riccati recursion (HPIPM's method,
 * Frison & Diehl 2020; Mehrotra's predictor-corrector, Rao, Wright & Rawlings
 * 1998 for the Riccati form).  Appended to rti_riccati.c by minmpc.riccati:
 * it uses factor_core, lq_solve, NX, NU and NZ from there.  In the RTI a
 * warm-started active-set method (mpc_pdas, at the end of this file) goes
 * first and hands over to this interior point only the QPs it does not settle
 * in a few factorizations; both report the same KKT residuals.
 *
 * The QP (scaled variables, w = [x0, u0, x1, u1, ..., xN] as in rti_riccati.c):
 *   minimize   Σ_i ½ z_i'H z_i + g_i'z_i + ½ x_N'QN x_N + qN'x_N,   z_i = [x_i; u_i], H = [Q S; S' R]
 *   subject to x_0 = x0,  x_{i+1} = A_i x_i + B_i u_i + c_i,
 *              lbw_j ≤ w_j ≤ ubw_j  for every j past x0 whose bound is finite.
 *
 * Inequality rows.  Each finite bound is one row  s = σ (d'z − b) ≥ 0  with
 * sign σ = +1 (lower bound b = lbw_j) or −1 (upper bound b = ubw_j), slack s
 * and multiplier λ ≥ 0; for a box row d is the unit vector e_j, stored as the
 * index j.  The three places a row enters — its value d'z (row_dot), its
 * Σ = λ/s in the Hessian d Σ d' (row_hess), its term in the gradient d ·
 * (row_axpy) — are each one loop over the rows; a general per-stage row
 * lg ≤ C x_i + D u_i ≤ ug (the tube constraint to come) is the same row with
 * a dense d over z_i, whose d Σ d' is a rank-one addition to stage i's
 * Hessian (factor_core's Hd) instead of a diagonal entry.  Nothing else in
 * the method changes.  (The active-set method below takes the same rows.)
 *
 * Iteration (all residuals in the scaled units of w):
 *   r_d   = H z + g − Σ σ λ d          (the gradient of the Lagrangian without the dynamics' term)
 *   r_s   = σ (d'z − b) − s             (slack residual: the start may violate the bounds)
 *   Newton on the KKT conditions with s λ = target eliminates Δs and Δλ row by row:
 *     Δs = σ d'Δz + r_s,   Δλ = (rc − λ r_s)/s − (λ/s) σ d'Δz,   rc = target − s λ,
 *   and leaves an LQ problem in Δz with Hessian H + Σ_rows (λ/s) d d', gradient
 *     r_d − Σ σ (rc − λ r_s)/s d, and the dynamics' residuals as affine terms,
 *   whose multipliers are the new co-states directly: one Riccati factorization
 *   (factor_core with the diagonal Σ) and two vector solves (lq_solve) per
 *   iteration — the predictor (target 0) and the corrector (target σ_c μ with
 *   σ_c = (μ_aff/μ)³ and Mehrotra's second-order term −Δs_aff Δλ_aff).
 *   One step length for primal and dual, 0.995 of the way to the boundary.
 *
 * Soft general rows (the tube constraint's exact penalty).  A side of a general row with an L1 weight
 * ρ > 0 (zl, zu) is softened: s = σ (d'z − b) + ξ ≥ 0 with its own slack ξ ≥ 0 (multiplier ν) and the
 * cost ρ ξ, so that the QP stays feasible whatever the row asks and, for ρ above the row's multiplier
 * of the hard QP, has the hard QP's solution where that is feasible (an exact penalty).  Stationarity
 * in ξ, ρ − λ − ν = 0, keeps 0 ≤ λ ≤ ρ.  In the Newton system ξ and ν are eliminated row by row: with
 * D = ν/ξ and e = rc_ξ/ξ − r_ξ (rc_ξ = target − ξ ν, r_ξ = ρ − λ − ν) the row enters as a hard row
 * would with λ/s replaced by λ/(s + λ/D) and (rc − λ r_s)/s by (rc − λ r_s − λ e/D)/(s + λ/D); then
 * Δξ = (Δλ + e)/D, Δs = σ d'Δz + Δξ + r_s, Δν = r_ξ − Δλ.
 *
 * Convergence, every one ≤ tol:
 *   stationarity  max_i |r_d(u_i) + B_i'π_i| and max |r_ξ|, with the co-states π from the
 *                 backward sweep that makes the x-rows of the gradient exact
 *                 (π_{N−1} = r_d(x_N), π_{i−1} = r_d(x_i) + A_i'π_i);
 *   equality      max |A_i x_i + B_i u_i + c_i − x_{i+1}| and |x_0 − x0|;
 *   inequality    max |r_s|;
 *   complementarity  max s λ and max ξ ν.
 */

#define IPM_TAU 0.995 /* fraction to the boundary */

/* Doubles and ints of work for mpc_ipm with N stages and ng general rows per stage. */
int mpc_ipm_work(int N, int ng, long long *nd, long long *ni) {
    const long long nw = (long long)N * NZ + NX, m = 2 * nw + 2 * (long long)(N + 1) * ng;
    /* sig G rd gh dz (nw each), e ((N+1) NX), pi (N NX), k (N NU), 15 arrays of m rows, Hd */
    *nd = 5 * nw + (long long)(N + 1) * NX + (long long)N * NX + (long long)N * NU + 15 * m
          + (ng ? (long long)(N + 1) * NZ * NZ : 0);
    *ni = m + 2 * (long long)(N + 1) * ng; /* row indices, then each general row's support (row_support) */
    return 0;
}

/* fmax / fmin without the library call (gcc keeps the call at -O2 for their NaN rule): the same rule, a
 * NaN argument gives the other one, so that the residuals' NaN checks see what they saw before. */
static inline double dmax(double a, double b) { return (a >= b || b != b) ? a : b; }
static inline double dmin(double a, double b) { return (a <= b || b != b) ? a : b; }

/*
 * Rows.  Row k is a box row when idx[k] = j >= 0 (d = e_j) and a general row when idx[k] = −1 − r,
 * r = i ng + g the g-th row of stage i: d = [Cg_r, Dg_r] over z_i = [x_i; u_i] (stage N: Cg_r over
 * x_N).  Cg is (N+1) x ng x NX, Dg (N+1) x ng x NU (stage N's ignored).  sup[2r], sup[2r+1]: the range
 * [lo, hi) of z_i outside which d is zero (row_support), so that a row on a few states (the tube's, on
 * the position) costs those entries: its d d' is 9 products, not 400.  Skipping zeros changes no sum.
 * The three ways a row enters:
 */
static void row_support(int N, int ng, const double *Cg, const double *Dg, int *sup) {
    for (int r = 0; r < (N + 1) * ng; ++r) {
        const int n = r / ng < N ? NZ : NX;
        int lo = n, hi = 0;
        for (int a = 0; a < n; ++a) {
            const double v = a < NX ? Cg[r * NX + a] : Dg[r * NU + a - NX];
            if (v != 0.0) {
                if (lo > a) lo = a;
                hi = a + 1;
            }
        }
        sup[2 * r] = lo < hi ? lo : 0;
        sup[2 * r + 1] = hi;
    }
}

static inline double row_dot(const int *idx, int k, int N, int ng, const double *Cg, const double *Dg,
                             const int *sup, const double *v) { /* d'v */
    if (idx[k] >= 0) return v[idx[k]];
    const int r = -idx[k] - 1, i = r / ng, lo = sup[2 * r], hi = sup[2 * r + 1];
    const double *x = v + i * NZ, *c = Cg + r * NX;
    double t = 0.0;
    for (int a = lo; a < hi && a < NX; ++a) t += c[a] * x[a];
    if (i < N)
        for (int a = lo > NX ? lo : NX; a < hi; ++a) t += Dg[r * NU + a - NX] * x[a];
    return t;
}

static inline void row_axpy(const int *idx, int k, int N, int ng, const double *Cg, const double *Dg,
                            const int *sup, double coef, double *v) { /* v += coef d */
    if (idx[k] >= 0) { v[idx[k]] += coef; return; }
    const int r = -idx[k] - 1, i = r / ng, lo = sup[2 * r], hi = sup[2 * r + 1];
    double *x = v + i * NZ;
    for (int a = lo; a < hi && a < NX; ++a) x[a] += coef * Cg[r * NX + a];
    if (i < N)
        for (int a = lo > NX ? lo : NX; a < hi; ++a) x[a] += coef * Dg[r * NU + a - NX];
}

static inline void row_hess(const int *idx, int k, int N, int ng, const double *Cg, const double *Dg,
                            const int *sup, double coef, double *sig, double *Hd) { /* the Hessian += coef d d' */
    if (idx[k] >= 0) { sig[idx[k]] += coef; return; }
    const int r = -idx[k] - 1, i = r / ng, lo = sup[2 * r], hi = sup[2 * r + 1];
    double d[NZ];
    memcpy(d, Cg + r * NX, NX * sizeof(double));
    if (i < N) memcpy(d + NX, Dg + r * NU, NU * sizeof(double));
    double *H = Hd + i * NZ * NZ;
    for (int a = lo; a < hi; ++a)
        for (int b = lo; b < hi; ++b) H[a * NZ + b] += coef * d[a] * d[b];
}

/* Zero the blocks of Hd the general rows write (their supports' squares): the rest stays zero. */
static void hess_rows_clear(int N, int ng, const int *sup, double *Hd) {
    for (int r = 0; r < (N + 1) * ng; ++r) {
        const int lo = sup[2 * r], hi = sup[2 * r + 1];
        double *H = Hd + (r / ng) * NZ * NZ;
        for (int a = lo; a < hi; ++a)
            for (int b = lo; b < hi; ++b) H[a * NZ + b] = 0.0;
    }
}

/* Where row k's multiplier is kept in lam: boxes at [0, nw) lower, [nw, 2 nw) upper; general rows at
 * 2 nw + [0, (N+1) ng) lower, 2 nw + (N+1) ng + [...) upper. */
static inline int row_lam(const int *idx, int k, double sg, int nw, int ngt) {
    if (idx[k] >= 0) return (sg > 0 ? 0 : nw) + idx[k];
    return 2 * nw + (sg > 0 ? 0 : ngt) + (-idx[k] - 1);
}

/* y[a] += Σ_m M[a ld + m] x[m] for a < rows, m < cols, summed over m in the outer loop so that the rows
 * accumulate independently (a row's dot product alone is bound by the FMA latency). */
static inline void mv_acc(const double *M, int rows, int cols, int ld, const double *x, double *y) {
    for (int m = 0; m < cols; ++m) {
        const double xm = x[m];
        for (int a = 0; a < rows; ++a) y[a] += M[a * ld + m] * xm;
    }
}

/* y[a] += Σ_m M[m ld + a] x[m]: the transposed product, contiguous in a. */
static inline void mtv_acc(const double *M, int rows, int cols, int ld, const double *x, double *y) {
    for (int m = 0; m < rows; ++m) {
        const double xm = x[m], *Mm = M + m * ld;
        for (int a = 0; a < cols; ++a) y[a] += Mm[a] * xm;
    }
}

/* Cost gradient H z + g in the layout of w. */
static void cost_gradient(int N, const double *Q, const double *S, const double *R, const double *QN,
                          const double *q, const double *r, const double *qN, const double *z, double *G) {
    for (int i = 0; i < N; ++i) {
        const double *x = z + i * NZ, *u = x + NX;
        double *gx = G + i * NZ, *gu = gx + NX;
        memcpy(gx, q + i * NX, NX * sizeof(double));
        memcpy(gu, r + i * NU, NU * sizeof(double));
        mv_acc(Q, NX, NX, NX, x, gx);
        mv_acc(S, NX, NU, NU, u, gx);
        mtv_acc(S, NX, NU, NU, x, gu);
        mv_acc(R, NU, NU, NU, u, gu);
    }
    memcpy(G + N * NZ, qN, NX * sizeof(double));
    mv_acc(QN, NX, NX, NX, z + N * NZ, G + N * NZ);
}

/* Dynamics residuals e_0 = x0 − z_x0, e_{i+1} = A_i x_i + B_i u_i + c_i − x_{i+1}; returns max |e|. */
static double dyn_residual(int N, const double *A, const double *B, const double *c, const double *x0,
                           const double *z, double *e) {
    double mx = 0.0;
    for (int a = 0; a < NX; ++a) {
        e[a] = x0[a] - z[a];
        mx = dmax(mx, fabs(e[a]));
    }
    for (int i = 0; i < N; ++i) {
        const double *x = z + i * NZ, *u = x + NX, *xn = z + (i + 1) * NZ;
        double *ei = e + (i + 1) * NX;
        for (int a = 0; a < NX; ++a) ei[a] = c[i * NX + a] - xn[a];
        mv_acc(A + i * NX * NX, NX, NX, NX, x, ei);
        mv_acc(B + i * NX * NU, NX, NU, NU, u, ei);
        for (int a = 0; a < NX; ++a) mx = dmax(mx, fabs(ei[a]));
    }
    return mx;
}

/* The stationarity residual (header): co-states by the backward sweep over the x-rows of rd. */
static double stat_residual(int N, const double *A, const double *B, const double *rd, double *pi) {
    double mx = 0.0, hu[NU];
    memcpy(pi + (N - 1) * NX, rd + N * NZ, NX * sizeof(double));
    for (int i = N - 1; i >= 0; --i) {
        const double *pii = pi + i * NX;
        memcpy(hu, rd + i * NZ + NX, sizeof hu);
        mtv_acc(B + i * NX * NU, NX, NU, NU, pii, hu);
        for (int a = 0; a < NU; ++a) mx = dmax(mx, fabs(hu[a]));
        if (i > 0) {
            double *pn = pi + (i - 1) * NX;
            memcpy(pn, rd + i * NZ, NX * sizeof(double));
            mtv_acc(A + i * NX * NX, NX, NX, NX, pii, pn);
        }
    }
    return mx;
}

/* Largest α ≤ 1 keeping v + α dv ≥ (1 − IPM_TAU) v on every row. */
static double max_step(int m, const double *v, const double *dv, double alpha) {
    for (int k = 0; k < m; ++k)
        if (dv[k] < 0.0) alpha = dmin(alpha, -IPM_TAU * v[k] / dv[k]);
    return alpha;
}

/* Both solvers' stats: [factorizations or iterations, the four KKT residuals, their own figure (μ / vector
 * solves), the largest soft-row slack ξ]. */
static void put_stats(double *stats, int count, double st, double eq, double in, double cp, double own,
                      double xi_max) {
    stats[0] = count;
    stats[1] = st;
    stats[2] = eq;
    stats[3] = in;
    stats[4] = cp;
    stats[5] = own;
    stats[6] = xi_max;
}

/* One step length for every variable: the largest α ≤ 1 keeping s, λ (and ξ, ν of the soft sides, which
 * are 0 with zero steps on the hard ones) strictly positive, by the fraction to the boundary. */
static double step_length(int m, int nsoft, const double *s, const double *ds, const double *l, const double *dl,
                          const double *xi, const double *dxi, const double *nu, const double *dnu) {
    double alpha = max_step(m, s, ds, 1.0);
    alpha = max_step(m, l, dl, alpha);
    if (nsoft) {
        alpha = max_step(m, xi, dxi, alpha);
        alpha = max_step(m, nu, dnu, alpha);
    }
    return alpha;
}

/*
 * opt:   [tol, max_iter, warm_dual, mu0, s_floor]
 *   warm_dual = 1 starts the multipliers from lam (clipped below at mu0 / s),
 *   else λ = mu0 / s; the slacks start at max(σ (d'z − b), s_floor) from the primal guess in w.
 * w:     in, the primal guess (its x0 part is replaced by x0); out, the solution.
 * lam:   2 nw, multipliers of the lower bounds at [0, nw) and the upper at [nw, 2 nw) (0 where
 *        no bound), then the general rows' (row_lam); in with warm_dual, out always.
 * zl, zu: (N+1) ng, the L1 weights of the general rows' lower and upper sides: > 0 soft, 0 hard.
 * P, Lst, Huxst, K: factor storage as for mpc_factor (the caller's, apart from the fast path's).
 * stats: out, [iterations, stationarity, equality, inequality, complementarity, μ, max ξ (0: none soft)].
 * Returns 0 converged, 1 the iteration limit, 2 a reduced Hessian not positive definite,
 * 3 a non-finite value.
 */
int mpc_ipm(int N, const double *A, const double *B, const double *c, const double *Q, const double *S,
            const double *R, const double *QN, const double *q, const double *r, const double *qN,
            const double *x0, const double *lbw, const double *ubw, int ng, const double *Cg, const double *Dg,
            const double *lg, const double *ug, const double *zl, const double *zu, const double *opt,
            double *w, double *lam, double *P, double *Lst, double *Huxst, double *K, double *work, int *iwork,
            double *stats) {
    const int nw = N * NZ + NX, ngt = (N + 1) * ng;
    const double tol = opt[0], mu0 = opt[3], s_floor = opt[4];
    const int max_iter = (int)opt[1], warm_dual = opt[2] != 0.0;
    double *sig = work, *G = sig + nw, *rd = G + nw, *gh = rd + nw, *dz = gh + nw;
    double *e = dz + nw, *pi = e + (N + 1) * NX, *kk = pi + N * NX;
    const int mmax = 2 * nw + 2 * ngt;
    double *sg = kk + N * NU, *bb = sg + mmax, *s = bb + mmax, *l = s + mmax, *ds = l + mmax;
    double *dl = ds + mmax, *rs = dl + mmax, *rc = rs + mmax;
    /* the soft sides' weight (0: hard), slack ξ, multiplier ν, their steps and residuals */
    double *wt = rc + mmax, *xi = wt + mmax, *nu = xi + mmax, *dxi = nu + mmax, *dnu = dxi + mmax;
    double *rxi = dnu + mmax, *rcx = rxi + mmax, *Hd = rcx + mmax;
    int *idx = iwork, *sup = iwork + mmax;
    row_support(N, ng, Cg, Dg, sup);
    if (ng) memset(Hd, 0, (size_t)(N + 1) * NZ * NZ * sizeof(double)); /* (then only the rows' blocks change) */

    /* the rows: every finite bound past x0 (lower rows first at each index, then upper), then every
     * finite side of the general rows */
    int m = 0;
    for (int j = NX; j < nw; ++j) {
        if (isfinite(lbw[j])) { idx[m] = j; sg[m] = 1.0; bb[m] = lbw[j]; ++m; }
        if (isfinite(ubw[j])) { idx[m] = j; sg[m] = -1.0; bb[m] = ubw[j]; ++m; }
    }
    const int mbox = m;
    for (int r = 0; r < ngt; ++r) {
        if (isfinite(lg[r])) { idx[m] = -1 - r; sg[m] = 1.0; bb[m] = lg[r]; wt[m] = zl[r] > 0.0 ? zl[r] : 0.0; ++m; }
        if (isfinite(ug[r])) { idx[m] = -1 - r; sg[m] = -1.0; bb[m] = ug[r]; wt[m] = zu[r] > 0.0 ? zu[r] : 0.0; ++m; }
    }
    for (int k = 0; k < mbox; ++k) wt[k] = 0.0;
    int nsoft = 0;
    memcpy(w, x0, NX * sizeof(double));
    for (int k = 0; k < m; ++k) {
        const double v = sg[k] * (row_dot(idx, k, N, ng, Cg, Dg, sup, w) - bb[k]);
        const double lw = warm_dual ? lam[row_lam(idx, k, sg[k], nw, ngt)] : 0.0;
        xi[k] = nu[k] = dxi[k] = dnu[k] = rxi[k] = rcx[k] = 0.0;
        if (wt[k] > 0.0) {
            /* a soft side starts with its slack ξ absorbing the guess' violation, λ and ν inside (0, ρ) */
            ++nsoft;
            xi[k] = dmax(-v, 0.0) + s_floor;
            s[k] = v + xi[k];
            l[k] = dmin(dmax(lw, mu0 / s[k]), 0.5 * wt[k]);
            nu[k] = dmax(wt[k] - l[k], mu0 / xi[k]);
        } else {
            s[k] = dmax(v, s_floor);
            l[k] = dmax(lw, mu0 / s[k]);
        }
    }
    const int mpairs = m + nsoft;

    int it = 0, code = 1;
    double res_st = 0, res_eq = 0, res_in = 0, res_cp = 0, mu = 0;
    for (;; ++it) {
        /* residuals at the current iterate */
        cost_gradient(N, Q, S, R, QN, q, r, qN, w, G);
        memcpy(rd, G, nw * sizeof(double));
        res_in = 0.0, res_cp = 0.0, mu = 0.0;
        double res_xi = 0.0;
        for (int k = 0; k < m; ++k) {
            row_axpy(idx, k, N, ng, Cg, Dg, sup, -sg[k] * l[k], rd);
            rs[k] = sg[k] * (row_dot(idx, k, N, ng, Cg, Dg, sup, w) - bb[k]) + xi[k] - s[k];
            res_in = dmax(res_in, fabs(rs[k]));
            res_cp = dmax(res_cp, s[k] * l[k]);
            mu += s[k] * l[k];
            if (wt[k] > 0.0) {
                rxi[k] = wt[k] - l[k] - nu[k];
                res_xi = dmax(res_xi, fabs(rxi[k]));
                res_cp = dmax(res_cp, xi[k] * nu[k]);
                mu += xi[k] * nu[k];
            }
        }
        mu = mpairs > 0 ? mu / mpairs : 0.0;
        res_eq = dyn_residual(N, A, B, c, x0, w, e);
        res_st = dmax(stat_residual(N, A, B, rd, pi), res_xi);
        if (!(isfinite(res_st) && isfinite(res_eq) && isfinite(res_in) && isfinite(res_cp))) { code = 3; break; }
        if (res_st <= tol && res_eq <= tol && res_in <= tol && res_cp <= tol) { code = 0; break; }
        if (it >= max_iter) { code = 1; break; }

        /* the Newton system's Hessian: one factorization for both solves */
        memset(sig, 0, nw * sizeof(double));
        if (ng) hess_rows_clear(N, ng, sup, Hd);
        for (int k = 0; k < m; ++k)
            row_hess(idx, k, N, ng, Cg, Dg, sup, wt[k] > 0.0 ? l[k] / (s[k] + l[k] * xi[k] / nu[k]) : l[k] / s[k],
                     sig, Hd);
        if (factor_core(N, N, A, B, Q, S, R, QN, sig, ng ? Hd : NULL, P, Lst, Huxst, K)) { code = 2; break; }

        /* predictor (affine scaling): target s λ = 0 */
        for (int pass = 0; pass < 2; ++pass) {
            if (pass == 0) {
                for (int k = 0; k < m; ++k) {
                    rc[k] = -s[k] * l[k];
                    rcx[k] = -xi[k] * nu[k];
                }
            } else {
                /* corrector: centring σ_c μ and Mehrotra's second-order term, from the predictor's step */
                double alpha = step_length(m, nsoft, s, ds, l, dl, xi, dxi, nu, dnu);
                double mu_aff = 0.0;
                for (int k = 0; k < m; ++k) {
                    mu_aff += (s[k] + alpha * ds[k]) * (l[k] + alpha * dl[k]);
                    if (wt[k] > 0.0) mu_aff += (xi[k] + alpha * dxi[k]) * (nu[k] + alpha * dnu[k]);
                }
                mu_aff = mpairs > 0 ? mu_aff / mpairs : 0.0;
                const double ratio = mu > 0.0 ? mu_aff / mu : 0.0, sigma = ratio * ratio * ratio;
                for (int k = 0; k < m; ++k) {
                    rc[k] = sigma * mu - s[k] * l[k] - ds[k] * dl[k];
                    if (wt[k] > 0.0) rcx[k] = sigma * mu - xi[k] * nu[k] - dxi[k] * dnu[k];
                }
            }
            memcpy(gh, rd, nw * sizeof(double));
            for (int k = 0; k < m; ++k) {
                double cst;
                if (wt[k] > 0.0) {
                    const double D = nu[k] / xi[k], ek = rcx[k] / xi[k] - rxi[k];
                    cst = (rc[k] - l[k] * rs[k] - l[k] * ek / D) / (s[k] + l[k] / D);
                } else {
                    cst = (rc[k] - l[k] * rs[k]) / s[k];
                }
                row_axpy(idx, k, N, ng, Cg, Dg, sup, -sg[k] * cst, gh);
            }
            /* LQ in Δz: affine terms e_{i+1} and Δx_0 = e_0 */
            lq_solve(N, A, B, e + NX, P, Lst, Huxst, K, gh, NZ, gh + NX, NZ, gh + N * NZ, e, kk, dz);
            for (int k = 0; k < m; ++k) {
                const double dd = sg[k] * row_dot(idx, k, N, ng, Cg, Dg, sup, dz);
                if (wt[k] > 0.0) {
                    const double D = nu[k] / xi[k], ek = rcx[k] / xi[k] - rxi[k], den = s[k] + l[k] / D;
                    dl[k] = (rc[k] - l[k] * rs[k] - l[k] * ek / D) / den - l[k] / den * dd;
                    dxi[k] = (dl[k] + ek) / D;
                    dnu[k] = rxi[k] - dl[k];
                    ds[k] = dd + dxi[k] + rs[k];
                } else {
                    ds[k] = dd + rs[k];
                    dl[k] = (rc[k] - l[k] * rs[k]) / s[k] - l[k] / s[k] * dd;
                }
            }
        }
        const double alpha = step_length(m, nsoft, s, ds, l, dl, xi, dxi, nu, dnu);
        for (int j = 0; j < nw; ++j) w[j] += alpha * dz[j];
        for (int k = 0; k < m; ++k) {
            s[k] += alpha * ds[k];
            l[k] += alpha * dl[k];
            if (wt[k] > 0.0) {
                xi[k] += alpha * dxi[k];
                nu[k] += alpha * dnu[k];
            }
        }
    }
    double xi_max = 0.0;
    for (int k = 0; k < m; ++k)
        if (wt[k] > 0.0) xi_max = dmax(xi_max, xi[k]);
    memset(lam, 0, (2 * nw + 2 * ngt) * sizeof(double));
    for (int k = 0; k < m; ++k) lam[row_lam(idx, k, sg[k], nw, ngt)] = l[k];
    put_stats(stats, it, res_st, res_eq, res_in, res_cp, mu, xi_max);
    return code;
}

/*
 * A warm-started primal-dual active-set method (Hintermüller, Ito & Kunisch
 * 2002: the semismooth Newton method on the complementarity conditions) on
 * the same Riccati recursion, tried before the interior point.  In the RTI
 * the active set of one sample is nearly the active set of the last one,
 * shifted: then one or two factorizations solve the QP where the interior
 * point needs 5-10.
 *
 * Working set W (a sign per row: the lower or the upper bound held as an
 * equality).  For a fixed W the equality-constrained QP is solved by the
 * augmented Lagrangian on its rows: the factorization carries ρ on the
 * diagonal of each held entry (a general row: ρ d d'), and each vector solve
 * with the multiplier estimates λ gives  λ ← λ − σ ρ (d'z − b),  which
 * leaves the Lagrangian's stationarity exact and shrinks the rows' residual
 * by about h/(h + ρ) per solve (h the curvature along the row); the solves
 * repeat, on the same factors, until every held row is met to the
 * tolerance and its complementarity product λ |d'z − b| too.  Then:
 * every row outside W within its bound and every λ in W ≥ 0 → solved, with
 * the same residuals as the interior point reports; else W gains the
 * violated rows and loses the negative multipliers, all at once (that
 * simultaneous update is what makes it Newton's method), and factorizes
 * again.  It may cycle on a degenerate QP, so it is given few
 * factorizations, and the interior point takes the QP if they run out,
 * warm-started from the last working set's multipliers.
 *
 * Two rules keep W consistent with the dynamics, where a rotor's torque
 * τ_i drives its speed Ω_{i+1} (each input m has the bounded state it
 * drives most, pair[m], found from B).  Without them the method cycled on
 * most of the QPs it left to the interior point (bounds-stick-steps: 57 of
 * 352 bounded steps; with them 12–21).
 *   - The chain rule (chain_rule): τ_i and Ω_{i+1} are never held together
 *     while Ω_i is fixed (held, or x0), for the dynamics would then fix
 *     Ω_{i+1} twice: the held rows are dependent, or contradict each other,
 *     and the multipliers split between them at random.  Which one binds is
 *     decided by the iterate: τ_i moved to its bound moves Ω_{i+1} by
 *     B_i[n,m] times as much; if Ω_{i+1} still lies beyond its bound, the
 *     state row binds, else the input row does.
 *   - Input first: a violated Ω_{i+1} does not join W in the update in which
 *     its τ_i joins, for its violation is mostly τ_i's doing; if it is still
 *     violated with τ_i held, it joins at the next update.
 *
 * W starts as the rows with a positive shifted multiplier (the previous
 * solution's active set) and the rows the unconstrained solution violates.
 * That first W is known before the state arrives when it is the previous
 * active set alone: mpc_pdas_prepare then factorizes for it in the
 * preparation phase, and a sample whose active set did not change costs the
 * feedback phase only vector solves, as an unbounded one does.  With general
 * rows the same holds when their matrices and weights are known in the
 * preparation (the tube's are: they are linearized at the previous plan):
 * mpc_pdas_prepare takes them, and its W holds the rows with a positive
 * multiplier too.
 *
 * General rows (lg ≤ d'z ≤ ug, as for mpc_ipm) join W as boxes do, held by ρ d d' in the factorization
 * (factor_core's Hd); a soft side (weight ρ_w > 0 in zl, zu) whose multiplier would exceed ρ_w is
 * "priced" instead: violated, its multiplier fixed at ρ_w (its L1 cost's gradient), with no term in the
 * factors, until it is met again.  The chain rule and the input-first update concern boxes only.
 *
 * opt:   [tol, max_factorizations, rho, max_solves_per_factorization, prefactored, rho of the general rows]
 *        prefactored = 1: W, its multipliers and the factors are mpc_pdas_prepare's (w in is unused)
 * w:     in, the unconstrained (fast-path) solution; out, the solution when 0 is returned.
 * lam:   in, the shifted multipliers (layout of mpc_ipm); out, the solution's when 0 is returned, the last
 *        working set's (clipped at 0) when 1 is and that set's rows were met (the interior point's warm
 *        start), else unchanged.
 * stats: [factorizations, stationarity, equality, inequality, complementarity, vector solves, max ξ of
 *        the priced rows].
 * Returns 0 solved, 1 the factorizations ran out, 2 not positive definite, 3 non-finite.
 */

/* W from the multipliers (and the violations of w_free unless NULL) into act, its multipliers into mu;
 * returns the size of W. */
static int pdas_init(int nw, const double *lbw, const double *ubw, const double *lam, const double *w_free,
                     int *act, double *mu) {
    int n = 0;
    for (int j = 0; j < nw; ++j) {
        act[j] = 0;
        mu[j] = 0.0;
        if (j < NX) continue;
        if (isfinite(lbw[j]) && (lam[j] > 0.0 || (w_free && w_free[j] < lbw[j]))) { act[j] = 1; mu[j] = lam[j]; }
        else if (isfinite(ubw[j]) && (lam[nw + j] > 0.0 || (w_free && w_free[j] > ubw[j]))) {
            act[j] = -1;
            mu[j] = lam[nw + j];
        }
        n += act[j] != 0;
    }
    return n;
}

/* pair[m]: the bounded state that input m drives most (|B_0[n,m]| in scaled units, among the states with a
 * finite bound), −1 if none; state_in[n] the inverse (−1: no input drives state n most). */
static void input_pairs(const double *B, const double *lbw, const double *ubw, int *pair, int *state_in) {
    for (int n = 0; n < NX; ++n) state_in[n] = -1;
    for (int m = 0; m < NU; ++m) {
        pair[m] = -1;
        double best = 0.0;
        for (int n = 0; n < NX; ++n) {
            const int j = NZ + n; /* x_1's entries: the same bounds at every stage */
            if (!(isfinite(lbw[j]) || isfinite(ubw[j]))) continue;
            const double b = fabs(B[n * NU + m]);
            if (b > best) { best = b; pair[m] = n; }
        }
        if (pair[m] >= 0) state_in[pair[m]] = m;
    }
}

/* The chain rule (see above) on W = act with multipliers mu at the iterate w.  Returns the highest stage
 * whose rows changed, −1 if none did. */
static int chain_rule(int N, const int *pair, const double *B, const double *lbw, const double *ubw,
                      const double *w, int *act, double *mu) {
    int top = -1;
    for (int i = 0; i < N; ++i)
        for (int m = 0; m < NU; ++m) {
            const int n = pair[m];
            if (n < 0) continue;
            const int ju = i * NZ + NX + m, jn1 = (i + 1) * NZ + n, jn0 = i * NZ + n;
            if (!(act[ju] && act[jn1] && (i == 0 || act[jn0]))) continue;
            const double ub = act[ju] > 0 ? lbw[ju] : ubw[ju], xb = act[jn1] > 0 ? lbw[jn1] : ubw[jn1];
            const double xt = w[jn1] + B[(i * NX + n) * NU + m] * (ub - w[ju]);
            const int state_binds = act[jn1] * (xt - xb) < 0.0; /* (held lower: still below it; upper: above) */
            const int j = state_binds ? ju : jn1;
            act[j] = 0;
            mu[j] = 0.0;
            if (top < i + (j == jn1)) top = i + (j == jn1);
        }
    return top;
}

/* General row r's value d_r'v (stage i = r / ng: d = [Cg_r, Dg_r] over z_i), its d into v (coef d_r), its
 * coef d_r d_r' into Hd: the interior point's row functions for the row alone. */
static inline double grow_dot(int r, int N, int ng, const double *Cg, const double *Dg, const int *sup,
                              const double *v) {
    const int id = -1 - r;
    return row_dot(&id, 0, N, ng, Cg, Dg, sup, v);
}

static inline void grow_axpy(int r, int N, int ng, const double *Cg, const double *Dg, const int *sup, double coef,
                             double *v) {
    const int id = -1 - r;
    row_axpy(&id, 0, N, ng, Cg, Dg, sup, coef, v);
}

static inline int grow_lam(int r, double sg, int nw, int ngt) { /* where row r's side sg keeps its multiplier */
    const int id = -1 - r;
    return row_lam(&id, 0, sg, nw, ngt);
}

/* mpc_pdas' arrays in mpc_ipm's work, the working set among them, which mpc_pdas_prepare leaves there for
 * the feedback phase. */
typedef struct {
    double *sig, *G, *rd, *gh, *mu, *e, *pi, *kk, *mug, *Hd;
    int *act, *actg, *sup;
} PdasWork;

static PdasWork pdas_work(int N, int ng, double *work, int *iwork) {
    const int nw = N * NZ + NX, mmax = 2 * nw + 2 * (N + 1) * ng;
    PdasWork p;
    p.sig = work;
    p.G = p.sig + nw;
    p.rd = p.G + nw;
    p.gh = p.rd + nw;
    p.mu = p.gh + nw;
    p.e = p.mu + nw;
    p.pi = p.e + (N + 1) * NX;
    p.kk = p.pi + N * NX;
    p.mug = p.kk + N * NU;              /* the general rows' multipliers (>= 0 for the side held) */
    p.Hd = p.kk + N * NU + 15 * mmax;   /* (where mpc_ipm keeps it: the held rows' rho d d') */
    p.act = iwork;                      /* per entry of w: 0 free, +1 lower bound held, -1 upper bound held */
    p.actg = iwork + nw;                /* per general row: 0 free, +-1 a side held, +-2 priced (soft, violated) */
    p.sup = iwork + mmax;               /* the general rows' supports (row_support), where mpc_ipm keeps them */
    return p;
}

/* W's general rows from the multipliers lam (held, or priced at their weight) and the rows w violates
 * (w NULL: none). */
static void pdas_rows_init(int N, int ng, const double *Cg, const double *Dg, const double *lg, const double *ug,
                           const double *zl, const double *zu, const double *lam, const double *w, double tol,
                           const PdasWork *p) {
    const int nw = N * NZ + NX, ngt = (N + 1) * ng;
    for (int g = 0; g < ngt; ++g) {
        p->actg[g] = 0;
        p->mug[g] = 0.0;
        if (!(isfinite(lg[g]) || isfinite(ug[g]))) continue;
        const double ll = lam[grow_lam(g, 1.0, nw, ngt)], lu = lam[grow_lam(g, -1.0, nw, ngt)];
        const double v = w ? grow_dot(g, N, ng, Cg, Dg, p->sup, w) : 0.0;
        int a = 0;
        double m0 = 0.0;
        if (isfinite(lg[g]) && (ll > 0.0 || (w && v < lg[g] - tol))) { a = 1; m0 = ll; }
        else if (isfinite(ug[g]) && (lu > 0.0 || (w && v > ug[g] + tol))) { a = -1; m0 = lu; }
        const double wt = a > 0 ? zl[g] : zu[g];
        if (a && wt > 0.0 && m0 >= wt) { a *= 2; m0 = wt; }
        p->actg[g] = a;
        p->mug[g] = m0;
    }
}

/* Factors for W (act, actg), stages top..0 (top = N: all); the held general rows' rho d d' into Hd, whose
 * other entries are zero (cleared whole when first, else the rows' supports). */
static int pdas_factor(int N, int top, int ng, const double *A, const double *B, const double *Q, const double *S,
                       const double *R, const double *QN, const double *Cg, const double *Dg, double rho,
                       double rho_g, int first, const PdasWork *p, double *P, double *Lst, double *Huxst, double *K) {
    for (int j = 0; j < N * NZ + NX; ++j) p->sig[j] = p->act[j] ? rho : 0.0;
    if (ng) {
        if (first) memset(p->Hd, 0, (size_t)(N + 1) * NZ * NZ * sizeof(double));
        else hess_rows_clear(N, ng, p->sup, p->Hd);
        for (int g = 0; g < (N + 1) * ng; ++g)
            if (p->actg[g] == 1 || p->actg[g] == -1) {
                const int id = -1 - g;
                row_hess(&id, 0, N, ng, Cg, Dg, p->sup, rho_g, p->sig, p->Hd);
            }
    }
    return factor_core(N, top, A, B, Q, S, R, QN, p->sig, ng ? p->Hd : NULL, P, Lst, Huxst, K);
}

/* Preparation: W = the rows with a positive multiplier in lam (boxes, and the general rows of Cg, Dg with
 * their bounds lg, ug and weights zl, zu as mpc_pdas takes them; ng = 0: none), and the factors for it
 * (opt as for mpc_pdas).  mpc_pdas with opt[4] = 1 must then get the same general rows' matrices and
 * weights, and bounds finite on the same sides.  Returns the size of W (0: nothing factorized), or −2 if not
 * positive definite. */
int mpc_pdas_prepare(int N, const double *A, const double *B, const double *Q, const double *S, const double *R,
                     const double *QN, const double *lbw, const double *ubw, const double *lam, int ng,
                     const double *Cg, const double *Dg, const double *lg, const double *ug, const double *zl,
                     const double *zu, const double *opt, double *P, double *Lst, double *Huxst, double *K,
                     double *work, int *iwork) {
    const int nw = N * NZ + NX;
    const PdasWork p = pdas_work(N, ng, work, iwork);
    int n = pdas_init(nw, lbw, ubw, lam, NULL, p.act, p.mu);
    if (ng) {
        row_support(N, ng, Cg, Dg, p.sup);
        pdas_rows_init(N, ng, Cg, Dg, lg, ug, zl, zu, lam, NULL, opt[0], &p);
        for (int g = 0; g < (N + 1) * ng; ++g) n += p.actg[g] != 0;
    }
    if (n == 0) return 0;
    return pdas_factor(N, N, ng, A, B, Q, S, R, QN, Cg, Dg, opt[2], opt[5], 1, &p, P, Lst, Huxst, K) ? -2 : n;
}

int mpc_pdas(int N, const double *A, const double *B, const double *c, const double *Q, const double *S,
             const double *R, const double *QN, const double *q, const double *r, const double *qN,
             const double *x0, const double *lbw, const double *ubw, int ng, const double *Cg, const double *Dg,
             const double *lg, const double *ug, const double *zl, const double *zu, const double *opt, double *w,
             double *lam, double *P, double *Lst, double *Huxst, double *K, double *work, int *iwork,
             double *stats) {
    const int nw = N * NZ + NX, ngt = (N + 1) * ng, mmax = 2 * nw + 2 * ngt;
    const double tol = opt[0], rho = opt[2], rho_g = opt[5];
    const int max_fact = (int)opt[1], max_solves = (int)opt[3];
    int factored = opt[4] != 0.0;
    const PdasWork pw = pdas_work(N, ng, work, iwork);
    double *G = pw.G, *rd = pw.rd, *gh = pw.gh, *mu = pw.mu, *e = pw.e, *pi = pw.pi, *kk = pw.kk, *mug = pw.mug;
    int *act = pw.act, *actg = pw.actg, *sup = pw.sup;
    row_support(N, ng, Cg, Dg, sup);
    int code = 1, nfact = 0, nsolve = 0;
    int consistent = 0; /* the last working set's equality QP was solved: its multipliers mean something */
    double res_st = 0, res_eq = 0, res_in = 0, res_cp = 0, xi_max = 0;
#define GSIDE_B(r, a) ((a) > 0 ? lg[r] : ug[r])
#define GSIDE_W(r, a) ((a) > 0 ? zl[r] : zu[r])
#define GSIGN(a) ((a) > 0 ? 1.0 : -1.0)

    int pair[NU], state_in[NX];
    input_pairs(B, lbw, ubw, pair, state_in);
    if (!factored) {
        pdas_init(nw, lbw, ubw, lam, w, act, mu);
        chain_rule(N, pair, B, lbw, ubw, w, act, mu);
        /* W's general rows: the previous solution's (priced if at their weight), and the violated ones */
        pdas_rows_init(N, ng, Cg, Dg, lg, ug, zl, zu, lam, w, tol, &pw);
    }
    int first = !factored; /* (Hd is cleared whole before its first use in this call, then the rows' blocks) */
    int top = N; /* the highest stage whose rows changed since the factors were computed */
    for (;;) {
        if (!factored) {
            if (nfact >= max_fact) break;
            if (pdas_factor(N, top, ng, A, B, Q, S, R, QN, Cg, Dg, rho, rho_g, first, &pw, P, Lst, Huxst, K)) {
                code = 2;
                break;
            }
            first = 0;
            ++nfact;
        }
        factored = 0;
        double viol = 0.0, cp = 0.0;
        for (int sol = 0; sol < max_solves; ++sol) {
            /* the LQ problem in z itself: the cost's linear terms plus the held rows' −σλ − ρ b, the priced
             * rows' −σ ρ_w (their L1 cost's gradient) */
            for (int i = 0; i < N; ++i) {
                memcpy(gh + i * NZ, q + i * NX, NX * sizeof(double));
                memcpy(gh + i * NZ + NX, r + i * NU, NU * sizeof(double));
            }
            memcpy(gh + N * NZ, qN, NX * sizeof(double));
            for (int j = NX; j < nw; ++j)
                if (act[j]) gh[j] += -act[j] * mu[j] - rho * (act[j] > 0 ? lbw[j] : ubw[j]);
            for (int g = 0; g < ngt; ++g) {
                const int a = actg[g];
                if (a == 1 || a == -1) grow_axpy(g, N, ng, Cg, Dg, sup, -GSIGN(a) * mug[g] - rho_g * GSIDE_B(g, a), gh);
                else if (a) grow_axpy(g, N, ng, Cg, Dg, sup, -GSIGN(a) * mug[g], gh);
            }
            lq_solve(N, A, B, c, P, Lst, Huxst, K, gh, NZ, gh + NX, NZ, gh + N * NZ, x0, kk, w);
            ++nsolve;
            viol = 0.0, cp = 0.0;
            for (int j = NX; j < nw; ++j)
                if (act[j]) {
                    const double d = w[j] - (act[j] > 0 ? lbw[j] : ubw[j]);
                    mu[j] -= act[j] * rho * d;
                    viol = dmax(viol, fabs(d));
                    cp = dmax(cp, fabs(mu[j] * d));
                }
            for (int g = 0; g < ngt; ++g)
                if (actg[g] == 1 || actg[g] == -1) {
                    const double d = grow_dot(g, N, ng, Cg, Dg, sup, w) - GSIDE_B(g, actg[g]);
                    mug[g] -= GSIGN(actg[g]) * rho_g * d;
                    viol = dmax(viol, fabs(d));
                    cp = dmax(cp, fabs(mug[g] * d));
                }
            if (!isfinite(viol) || !isfinite(cp)) break;
            if (viol <= tol && cp <= tol) break;
        }
        if (!(isfinite(viol) && isfinite(cp))) { code = 3; break; }
        consistent = viol <= tol && cp <= tol;
        /* the active-set update: violated free rows in (inputs first), negative held multipliers out */
        int changed = 0;
        top = -1;
        int joined[NU] = {0}; /* which inputs of the stage before joined W in this update */
        for (int j = NX; j < nw; ++j) {
            const int was = act[j], comp = j % NZ;
            const int after_input = comp < NX && state_in[comp] >= 0 && joined[state_in[comp]];
            if (act[j]) {
                if (mu[j] < -tol) { act[j] = 0; mu[j] = 0.0; changed = 1; }
            } else if (after_input) {
                /* input first: the row may join at the next update */
            } else if (w[j] < lbw[j] - tol) { act[j] = 1; changed = 1; }
            else if (w[j] > ubw[j] + tol) { act[j] = -1; changed = 1; }
            if (comp >= NX) joined[comp - NX] = !was && act[j];
            if ((act[j] != 0) != (was != 0)) top = j / NZ; /* (j increases: the last change is the highest) */
        }
        const int top_chain = chain_rule(N, pair, B, lbw, ubw, w, act, mu);
        if (top_chain >= 0) { changed = 1; if (top < top_chain) top = top_chain; }
        for (int g = 0; g < ngt; ++g) {
            /* general rows: free → held when violated; held → free on a negative multiplier, → priced (a soft
             * side) above its weight; priced → held once met (its weight is then more than it needs) */
            const int was = actg[g];
            if (!(isfinite(lg[g]) || isfinite(ug[g]))) continue;
            const double v = grow_dot(g, N, ng, Cg, Dg, sup, w);
            if (was == 1 || was == -1) {
                const double wt = GSIDE_W(g, was);
                if (mug[g] < -tol) { actg[g] = 0; mug[g] = 0.0; }
                else if (wt > 0.0 && mug[g] > wt + tol) { actg[g] = 2 * was; mug[g] = wt; }
            } else if (was) {
                const int side = was / 2;
                if (GSIGN(side) * (v - GSIDE_B(g, side)) >= -tol) { actg[g] = side; mug[g] = GSIDE_W(g, side); }
            } else if (isfinite(lg[g]) && v < lg[g] - tol) { actg[g] = 1; mug[g] = 0.0; }
            else if (isfinite(ug[g]) && v > ug[g] + tol) { actg[g] = -1; mug[g] = 0.0; }
            if (actg[g] != was) {
                changed = 1;
                /* a priced row's factors do not change (no ρ d d'), but held ↔ anything does */
                if ((was == 1 || was == -1 || actg[g] == 1 || actg[g] == -1) && top < g / ng) top = g / ng;
            }
        }
        if (changed) {
            if (top < 0) factored = 1; /* only priced ↔ free changes: the same factors */
            continue;
        }
        if (viol > tol || cp > tol) break; /* the solves ran out on a fixed set: leave it to the interior point */
        /* solved: the residuals in the interior point's terms (slacks = the rows' values) */
        cost_gradient(N, Q, S, R, QN, q, r, qN, w, G);
        memcpy(rd, G, nw * sizeof(double));
        res_in = 0.0, res_cp = 0.0;
        for (int j = NX; j < nw; ++j) {
            if (act[j]) {
                rd[j] -= act[j] * mu[j];
                const double d = fabs(w[j] - (act[j] > 0 ? lbw[j] : ubw[j]));
                res_cp = dmax(res_cp, fabs(mu[j]) * d);
            }
            if (isfinite(lbw[j])) res_in = dmax(res_in, lbw[j] - w[j]);
            if (isfinite(ubw[j])) res_in = dmax(res_in, w[j] - ubw[j]);
        }
        for (int g = 0; g < ngt; ++g) {
            const int a = actg[g];
            if (!(isfinite(lg[g]) || isfinite(ug[g]))) continue;
            const double v = grow_dot(g, N, ng, Cg, Dg, sup, w);
            if (a) grow_axpy(g, N, ng, Cg, Dg, sup, -GSIGN(a) * mug[g], rd);
            if (a == 1 || a == -1) res_cp = dmax(res_cp, fabs(mug[g] * (v - GSIDE_B(g, a))));
            if (a == 2 || a == -2) {
                xi_max = dmax(xi_max, -GSIGN(a) * (v - GSIDE_B(g, a / 2))); /* the slack: priced, not a residual */
            } else {
                if (isfinite(lg[g])) res_in = dmax(res_in, lg[g] - v);
                if (isfinite(ug[g])) res_in = dmax(res_in, v - ug[g]);
            }
        }
        res_eq = dyn_residual(N, A, B, c, x0, w, e);
        res_st = stat_residual(N, A, B, rd, pi);
        code = (res_st <= tol && res_eq <= tol && res_in <= tol && res_cp <= tol) ? 0 : 1;
        break;
    }
    if (code == 0 || (code == 1 && consistent)) {
        /* (after a working set whose rows the solves could not meet, dependent or contradictory ones, the
         * multipliers are the augmented Lagrangian's runaway estimates: lam keeps its input instead) */
        memset(lam, 0, (size_t)mmax * sizeof(double));
        for (int j = NX; j < nw; ++j)
            if (act[j]) lam[(act[j] > 0 ? 0 : nw) + j] = dmax(mu[j], 0.0);
        for (int g = 0; g < ngt; ++g)
            if (actg[g]) lam[grow_lam(g, GSIGN(actg[g]), nw, ngt)] = dmax(mug[g], 0.0);
    }
#undef GSIDE_B
#undef GSIDE_W
#undef GSIGN
    put_stats(stats, nfact, res_st, res_eq, res_in, res_cp, nsolve, xi_max);
    return code;
}
