/* The csm evaluation kernel: the same arithmetic as client/interpolation.py and client/table.py (which stay
 * the reference), in one call per batch. Pure C, no Python: the Python extension (_kernel.c) calls it, and
 * so can any native program. See csm_kernel.h for the calls.
 *
 * Every array is C-contiguous. Thread-safe: the *_ws calls use only the caller's workspace (csm_work_bytes of
 * it, one per concurrent caller) and allocate nothing; csm_packed and csm_torque allocate one per call.
 */
#include "csm_kernel.h"

#include <math.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#define RULE_LINEAR 0
#define RULE_HARMONIC 1
#define RULE_POLYNOMIAL 2
#define EXTRAP_ERROR 0
#define EXTRAP_CLAMP 1
#define EXTRAP_EXTEND 2

static const double TWO_PI = 6.283185307179586476925286766559;

/* Harmonic basis values m = m0 .. while 2m - 1 < n, by the recurrence from (cos, sin) of m0 - 1 = (c, sn) and
 * of the angle (c1, s1): w[2m - 1] = cos(m x), w[2m] = sin(m x). */
static void harmonic_terms(double c1, double s1, double c, double sn, int64_t m0, int64_t n, int64_t *idx, double *w) {
    for (int64_t m = m0; 2 * m - 1 < n; m++) {
        double cm = c * c1 - sn * s1, sm = sn * c1 + c * s1;
        c = cm;
        sn = sm;
        idx[2 * m - 1] = 2 * m - 1;
        w[2 * m - 1] = c;
        idx[2 * m] = 2 * m;
        w[2 * m] = sn;
    }
}

/* Axis description, one per distinct axis: doubles [lower, upper], ints [joint, rule, points, periodic,
 * extrapolate]. Writes the axis's weights for one coordinate: for linear axes the two nodes around x and
 * their weights, for harmonic and polynomial axes the basis values of the coefficient form (the plan stores
 * those groups as coefficients). Returns 0, or 1 when x is outside an axis whose policy is "error". */
static int axis_weights(const double *ad, const int64_t *ai, double x, int64_t *idx, double *w, int64_t *k) {
    double lower = ad[0], upper = ad[1];
    int64_t rule = ai[1], n = ai[2], periodic = ai[3], extrap = ai[4];
    double t;
    if (periodic) {
        double u = fmod(x - lower, TWO_PI);
        if (u < 0) u += TWO_PI;
        t = u * ((double)n / TWO_PI);
        /* the reduced angle, as the numpy reference sees it: results do not drift with |x| */
        x = lower + u;
    } else {
        double span = upper - lower;
        if (extrap != EXTRAP_EXTEND) {
            double slack = 1e-9 * (span > 1.0 ? span : 1.0);
            if (x < lower - slack || x > upper + slack) {
                if (extrap == EXTRAP_ERROR) return 1;
            }
            if (x < lower) x = lower;
            if (x > upper) x = upper;
        }
        t = (x - lower) * ((double)(n - 1) / span);
    }
    if (rule == RULE_LINEAR) {
        double fl = floor(t);
        int64_t i = (int64_t)fl;
        double f;
        int64_t j;
        if (periodic) {
            f = t - fl;
            i %= n;
            if (i < 0) i += n;
            j = (i + 1) % n;
        } else {
            if (i < 0) i = 0;
            if (i > n - 2) i = n - 2;
            f = t - (double)i;
            j = i + 1;
        }
        idx[0] = i;
        w[0] = 1.0 - f;
        idx[1] = j;
        w[1] = f;
        *k = 2;
        return 0;
    }
    if (rule == RULE_HARMONIC) {
        /* trigonometric basis [1, cos x, sin x, cos 2x, sin 2x, ...] of the coefficient form */
        idx[0] = 0;
        w[0] = 1.0;
        harmonic_terms(cos(x), sin(x), 1.0, 0.0, 1, n, idx, w);
        *k = n;
        return 0;
    }
    /* polynomial basis [1, t, t^2, ...] in the node coordinate t */
    double pw = 1.0;
    for (int64_t m = 0; m < n; m++) {
        idx[m] = m;
        w[m] = pw;
        pw *= t;
    }
    *k = n;
    return 0;
}

/* A harmonic axis on the same joint, from the same lower bound, as an earlier one has the same basis values
 * (the same reduced angle, the same recurrence). src[a] is that earlier axis, or -1: a property of the axes,
 * found once per call. */
static void harmonic_sources(const double *axd, const int64_t *axi, int64_t n_axes, int64_t *src) {
    for (int64_t a = 0; a < n_axes; a++) {
        src[a] = -1;
        if (axi[5 * a + 1] != RULE_HARMONIC) continue;
        for (int64_t b = 0; b < a && src[a] < 0; b++)
            if (axi[5 * b] == axi[5 * a] && axi[5 * b + 1] == RULE_HARMONIC && axd[2 * b] == axd[2 * a] &&
                (axi[5 * b + 2] >= axi[5 * a + 2] || axi[5 * b + 2] >= 3)) /* a first harmonic to go on from */
                src[a] = b;
    }
}

/* Axis a's weights from those of its source b: copied, then the recurrence goes on where a has more points.
 * No sine or cosine, and the same bits. */
static void harmonic_copy(const int64_t *axi, int64_t a, int64_t b, int64_t *widx, double *ww, int64_t *wk,
                          int64_t maxp) {
    int64_t np = axi[5 * a + 2], nb = axi[5 * b + 2], k = np < nb ? np : nb;
    const double *from = ww + b * maxp;
    int64_t *idx = widx + a * maxp;
    double *w = ww + a * maxp;
    for (int64_t i = 0; i < k; i++) {
        idx[i] = i;
        w[i] = from[i];
    }
    if (np > nb) harmonic_terms(from[1], from[2], from[nb - 2], from[nb - 1], (nb - 1) / 2 + 1, np, idx, w);
    wk[a] = np;
}

#define BLOCK CSM_BLOCK
#define CHUNK 8

/* Scratch for one block of states. */
typedef struct {
    int64_t *idx;  /* corners: flat sample index, [block][max_corners] */
    double *w;     /* corners: weight, [block][max_corners]; or basis products, [rows][block] */
    double *sum;   /* [block][max_entries] */
    int64_t *widx; /* axis weights: node index, [block][n_axes][maxp] */
    double *ww;    /* axis weights: weight, [block][n_axes][maxp] */
    double *wt;    /* the same, state-minor for a block: [n_axes][maxp][BLOCK] */
    int64_t *wk;   /* axis weights: count, [block][n_axes] */
    int64_t maxp;  /* largest point count of any axis */
    int64_t n_axes;
    int64_t block; /* states per block: 1, or BLOCK */
    /* lagrangian groups (below), one state at a time: each row's basis product P, its derivative along qd D
     * and its weight S in qd^T M qd, [3][max_corners]; the axis weights' derivatives dw and dw * qd of the
     * joint, [2][n_axes][maxp] (a block: [3][max_corners][BLOCK], [2][n_axes][maxp][BLOCK]); the weights qd_i qd_j of qd^T M qd (doubled off the diagonal), [tri] (the
     * pairs of the caller, which fills them only after eval_block) */
    double *lrows, *ldw, *lud, *lpairs;
} scratch_t;

/* CSM_NO_TARGET_CLONES: none, for ThreadSanitizer, whose runtime is not up when the loader runs the resolver */
#if defined(__GNUC__) && !defined(__clang__) && __GNUC__ >= 12 && defined(__x86_64__) && defined(__linux__) && \
    !defined(CSM_NO_TARGET_CLONES)
#if defined(__has_attribute) && __has_attribute(target_clones)
/* one build for any x86-64, with a version for AVX2 and FMA picked at load time where the CPU has them */
#define WIDE __attribute__((target_clones("arch=x86-64-v3", "default")))
#endif
#endif
#ifndef WIDE
#define WIDE
#endif

/* sum[i] = sum over the corners p of cw[p] * v[ci[p] * e + i], for i < e: entries in chunks held in registers
 * across all corners, rather than a read-modify-write of the sums for every corner. */
#define CORNER_SUMS(NAME, T, ATTR)                                                                            \
    ATTR static void NAME(const T *v, int64_t e, const int64_t *ci, const double *cw, int64_t count, double *sum) { \
        int64_t i = 0;                                                                                        \
        for (; i + CHUNK <= e; i += CHUNK) {                                                                  \
            double acc[CHUNK] = {0.0};                                                                        \
            for (int64_t p = 0; p < count; p++) {                                                             \
                const T *row = v + ci[p] * e + i;                                                             \
                double wp = cw[p];                                                                            \
                for (int k = 0; k < CHUNK; k++) acc[k] += wp * (double)row[k];                                \
            }                                                                                                 \
            for (int k = 0; k < CHUNK; k++) sum[i + k] = acc[k];                                              \
        }                                                                                                     \
        for (; i < e; i++) {                                                                                  \
            double acc = 0.0;                                                                                 \
            for (int64_t p = 0; p < count; p++) acc += cw[p] * (double)v[ci[p] * e + i];                     \
            sum[i] = acc;                                                                                     \
        }                                                                                                     \
    }
/* AVX2 only for float32 rows: with float64 rows it measured slower here (1.29-1.37 times rnea in batches,
 * against 1.00-1.14 without), and faster with float32 (0.83-0.88, against 1.02-1.12) */
CORNER_SUMS(corner_sums_f64, double, )
CORNER_SUMS(corner_sums_f32, float, WIDE)

static void corners(const int64_t *h, int64_t d, const int64_t *points, const int64_t *widx, const double *ww,
                    const int64_t *wk, int64_t maxp, int64_t *cidx, double *cw, int64_t *count_out) {
    int64_t count = 1;
    cidx[0] = 0;
    cw[0] = 1.0;
    for (int64_t c = 0; c < d; c++) {
        int64_t a = h[3 + c], k = wk[a], np = points[a];
        const int64_t *ia = widx + a * maxp;
        const double *wa = ww + a * maxp;
        /* expand in place, last first, so that unread entries are never overwritten */
        for (int64_t p = count - 1; p >= 0; p--) {
            int64_t base = cidx[p] * np;
            double wb = cw[p];
            for (int64_t m = k - 1; m >= 0; m--) {
                cidx[p * k + m] = base + ia[m];
                cw[p * k + m] = wb * wa[m];
            }
        }
        count *= k;
    }
    *count_out = count;
}

/* ---- the lagrangian representation ----------------------------------------------------------------------
 * A plan of this representation (CSM_PLAN_LAGRANGIAN) stores no C groups: the velocity terms come from J's own
 * coefficients, c = Mdot qd - 1/2 grad_q(qd^T M qd), and C_i, when asked for, are the Christoffel symbols
 * C_ijk = 1/2 (d_k M_ij + d_j M_ik - d_i M_jk). A J group marked lagrangian (groups + 7 g: same = 1 on a
 * coefficient group) evaluates, besides its entries:
 *   - with velocities (torques, accel), into the C slot of the packed row: Mdot (tri, at n + tri) and the
 *     gradient g = grad_q(qd^T M qd) (n, at n + 2 tri), from one pass over its coefficients (m_e += c P_r,
 *     mdot_e += c D_r, S_r += c w_e), D_r = sum_k qd_k d_k P_r carried forward along each row's factors and
 *     g_k = sum_r S_r d_k P_r backward over the rows' shared prefixes (reverse mode on the prefix tree);
 *   - without (terms), d_k M_e into C slot k * tri + e, which lagrangian_christoffel then turns into C_i.
 * client/_lagrange.py is the reference. The derivative of an axis's basis is in the same basis: d cos(mx) =
 * -m sin(mx), d sin(mx) = m cos(mx); d t^m / dx = m t^(m-1) (N - 1) / span in the node coordinate t. */

/* The derivatives of a group's axis weights for one state (w: its weights, [n_axes][maxp]), and the same times
 * the velocity of each axis's joint (qds NULL: not needed). */
static void lagrangian_weights(const int64_t *h, int64_t d, const double *axd, const int64_t *axi, int64_t maxp,
                               const double *w, const double *qds, double *dw, double *ud) {
    for (int64_t c = 0; c < d; c++) {
        int64_t a = h[3 + c], np = axi[5 * a + 2];
        const double *wa = w + a * maxp;
        double *da = dw + a * maxp, *ua = ud + a * maxp;
        da[0] = 0.0;
        if (axi[5 * a + 1] == RULE_HARMONIC) {
            for (int64_t k = 1; 2 * k < np; k++) {
                da[2 * k - 1] = -(double)k * wa[2 * k];
                da[2 * k] = (double)k * wa[2 * k - 1];
            }
        } else {
            double scale = (double)(np - 1) / (axd[2 * a + 1] - axd[2 * a]);
            for (int64_t k = 1; k < np; k++) da[k] = (double)k * wa[k - 1] * scale;
        }
        if (qds) {
            double v = qds[axi[5 * a]];
            for (int64_t k = 0; k < np; k++) ua[k] = da[k] * v;
        }
    }
}

/* One lagrangian J group for state s: its entries into row (offset + entries), and with velocities qds Mdot and
 * g into row + n + tri, else d_k M_e into row + n + tri + k * tri. */
static void lagrangian_group(const int64_t *h, const uint64_t *gp, int64_t n, const double *axd, const int64_t *axi,
                             const double *wt, const double *qds, double *row, scratch_t *sc, int64_t max_corners) {
    int64_t offset = h[0], e = h[1], d = h[2], nrows = h[3 + d], maxp = sc->maxp, tri = n * (n + 1) / 2;
    const double *v = (const double *)gp[0];
    const int64_t *ent = (const int64_t *)gp[1];
    const int32_t *factors = (const int32_t *)gp[2], *colptr = (const int32_t *)gp[3], *rowidx = (const int32_t *)gp[4];
    double *pr = sc->lrows, *dr = pr + max_corners, *sr = dr + max_corners, *dw = sc->ldw, *ud = sc->lud;
    int64_t joint[MAX_AXES];
    for (int64_t c = 0; c < d; c++) joint[c] = axi[5 * h[3 + c]];
    lagrangian_weights(h, d, axd, axi, maxp, wt, qds, dw, ud);
    /* each row's product, as eval_block forms it (the same bits), and with velocities its derivative along qd */
    double p[MAX_AXES + 1], dp[MAX_AXES + 1];
    p[0] = 1.0;
    dp[0] = 0.0;
    if (d == 0)
        for (int64_t r = 0; r < nrows; r++) pr[r] = 1.0, dr[r] = sr[r] = 0.0;
    else if (qds)
        for (int64_t r = 0; r < nrows; r++) {
            /* the inner prefixes kept, the last factor in registers: most rows differ from the one before
             * in their last factor alone */
            const int32_t *f = factors + r * (d + 1);
            for (int64_t c = f[0]; c < d - 1; c++) {
                double w = wt[f[1 + c]];
                p[c + 1] = p[c] * w;
                dp[c + 1] = dp[c] * w + p[c] * ud[f[1 + c]];
            }
            double w = wt[f[d]];
            pr[r] = p[d - 1] * w;
            dr[r] = dp[d - 1] * w + p[d - 1] * ud[f[d]];
            sr[r] = 0.0;
        }
    else
        for (int64_t r = 0; r < nrows; r++) {
            const int32_t *f = factors + r * (d + 1);
            for (int64_t c = f[0]; c < d - 1; c++) p[c + 1] = p[c] * wt[f[1 + c]];
            pr[r] = p[d - 1] * wt[f[d]];
        }
    double *slot = row + n + tri;
    if (qds) {
        double *mdot = slot, *g = slot + tri;
        for (int64_t i = 0; i < e; i++) {
            /* the same four interleaved sums as the stored representation's entries */
            double a0 = 0.0, a1 = 0.0, a2 = 0.0, a3 = 0.0, b0 = 0.0, b1 = 0.0, b2 = 0.0, b3 = 0.0;
            double we = sc->lpairs[ent[i]];
            int32_t k = colptr[i], k1 = colptr[i + 1];
            for (; k + 4 <= k1; k += 4) {
                int32_t r0 = rowidx[k], r1 = rowidx[k + 1], r2 = rowidx[k + 2], r3 = rowidx[k + 3];
                double c0 = v[k], c1 = v[k + 1], c2 = v[k + 2], c3 = v[k + 3];
                a0 += c0 * pr[r0];
                a1 += c1 * pr[r1];
                a2 += c2 * pr[r2];
                a3 += c3 * pr[r3];
                b0 += c0 * dr[r0];
                b1 += c1 * dr[r1];
                b2 += c2 * dr[r2];
                b3 += c3 * dr[r3];
                sr[r0] += c0 * we;
                sr[r1] += c1 * we;
                sr[r2] += c2 * we;
                sr[r3] += c3 * we;
            }
            for (; k < k1; k++) {
                int32_t r = rowidx[k];
                a0 += v[k] * pr[r];
                b0 += v[k] * dr[r];
                sr[r] += v[k] * we;
            }
            row[offset + ent[i]] = (a0 + a1) + (a2 + a3);
            mdot[ent[i]] = (b0 + b1) + (b2 + b3);
        }
        /* g_k = sum_r S_r d_k P_r, backward over the rows: adj[c] is the weight of the open node at depth c of
         * the prefix tree (the sum over its finished rows of S_r times their factors below it); a node closes
         * when the row before no longer shares it, and gives its joint adj * (its prefix) * dw */
        if (d == 0) return;
        /* the leaf and its parent's weight in registers (gl: the last axis's share of g; al: adj[d - 1]), the
         * inner nodes' shares by depth (gd), added to g at the end */
        double adj[MAX_AXES + 1], gd[MAX_AXES], gl = 0.0, al = 0.0;
        for (int64_t c = 0; c <= d; c++) adj[c] = 0.0;
        for (int64_t c = 0; c < d; c++) gd[c] = 0.0;
        p[0] = 1.0;
        for (int64_t r = nrows - 1; r >= 0; r--) {
            const int32_t *f = factors + r * (d + 1);
            int64_t from = r == nrows - 1 ? 0 : factors[(r + 1) * (d + 1)];
            for (int64_t c = from; c < d - 1; c++) p[c + 1] = p[c] * wt[f[1 + c]];
            double sv = sr[r];
            int32_t a = f[d];
            gl += sv * p[d - 1] * dw[a];
            al += sv * wt[a];
            int64_t stop = r ? f[0] : 0;
            if (stop < d - 1) { /* the leaf's parent closes, and maybe nodes above it */
                adj[d - 1] = al;
                al = 0.0;
                for (int64_t c = d - 1; c > stop; c--) {
                    int32_t b = f[c];
                    gd[c - 1] += adj[c] * p[c - 1] * dw[b];
                    adj[c - 1] += adj[c] * wt[b];
                    adj[c] = 0.0;
                }
            }
        }
        gd[d - 1] += gl;
        for (int64_t c = 0; c < d; c++) g[joint[c]] += gd[c];
        return;
    }
    for (int64_t i = 0; i < e; i++) {
        double a0 = 0.0, a1 = 0.0, a2 = 0.0, a3 = 0.0;
        int32_t k = colptr[i], k1 = colptr[i + 1];
        for (; k + 4 <= k1; k += 4) {
            a0 += v[k] * pr[rowidx[k]];
            a1 += v[k + 1] * pr[rowidx[k + 1]];
            a2 += v[k + 2] * pr[rowidx[k + 2]];
            a3 += v[k + 3] * pr[rowidx[k + 3]];
        }
        for (; k < k1; k++) a0 += v[k] * pr[rowidx[k]];
        row[offset + ent[i]] = (a0 + a1) + (a2 + a3);
        /* d_k M_e: each coefficient times its row's product with one factor replaced by its derivative */
        for (k = colptr[i]; k < k1; k++) {
            const int32_t *f = factors + (int64_t)rowidx[k] * (d + 1);
            double pre[MAX_AXES + 1], suf = v[k];
            pre[0] = 1.0;
            for (int64_t c = 0; c < d; c++) pre[c + 1] = pre[c] * wt[f[1 + c]];
            for (int64_t c = d - 1; c >= 0; c--) {
                slot[joint[c] * tri + ent[i]] += suf * pre[c] * dw[f[1 + c]];
                suf *= wt[f[1 + c]];
            }
        }
    }
}

/* lagrangian_group with velocities for a full block of states at once, state-minor (x[.][s]), from the block's
 * state-minor weights sc->wt: the same operations in the same order for each state, so that a state has the same
 * bits alone and in a batch. Lanes past m have weights 1 and velocity 0; their results are never read. */
WIDE static void lagrangian_block(const int64_t *h, const uint64_t *gp, int64_t m, int64_t n, const double *axd,
                                  const int64_t *axi, const double *qd, int64_t qstride, double *out, int64_t width,
                                  scratch_t *sc, int64_t max_corners) {
    int64_t offset = h[0], e = h[1], d = h[2], nrows = h[3 + d], maxp = sc->maxp, tri = n * (n + 1) / 2;
    const double *v = (const double *)gp[0];
    const int64_t *ent = (const int64_t *)gp[1];
    const int32_t *factors = (const int32_t *)gp[2], *colptr = (const int32_t *)gp[3], *rowidx = (const int32_t *)gp[4];
    double *restrict pr = sc->lrows, *restrict dr = pr + max_corners * BLOCK, *restrict sr = dr + max_corners * BLOCK;
    double *restrict dw = sc->ldw, *restrict ud = sc->lud;
    const double *restrict wt = sc->wt;
    int64_t joint[MAX_AXES];
    double qv[MAX_AXES][BLOCK];
    for (int64_t c = 0; c < d; c++) {
        int64_t a = h[3 + c], np = axi[5 * a + 2];
        joint[c] = axi[5 * a];
        for (int s = 0; s < BLOCK; s++) qv[c][s] = s < m ? qd[s * qstride + joint[c]] : 0.0;
        const double *wa = wt + a * maxp * BLOCK;
        double *da = dw + a * maxp * BLOCK, *ua = ud + a * maxp * BLOCK;
        for (int s = 0; s < BLOCK; s++) da[s] = 0.0;
        if (axi[5 * a + 1] == RULE_HARMONIC) {
            for (int64_t k = 1; 2 * k < np; k++)
                for (int s = 0; s < BLOCK; s++) {
                    da[(2 * k - 1) * BLOCK + s] = -(double)k * wa[2 * k * BLOCK + s];
                    da[2 * k * BLOCK + s] = (double)k * wa[(2 * k - 1) * BLOCK + s];
                }
        } else {
            double scale = (double)(np - 1) / (axd[2 * a + 1] - axd[2 * a]);
            for (int64_t k = 1; k < np; k++)
                for (int s = 0; s < BLOCK; s++) da[k * BLOCK + s] = (double)k * wa[(k - 1) * BLOCK + s] * scale;
        }
        for (int64_t k = 0; k < np; k++)
            for (int s = 0; s < BLOCK; s++) ua[k * BLOCK + s] = da[k * BLOCK + s] * qv[c][s];
    }
    double p[(MAX_AXES + 1) * BLOCK], dp[(MAX_AXES + 1) * BLOCK];
    for (int s = 0; s < BLOCK; s++) p[s] = 1.0, dp[s] = 0.0;
    for (int64_t r = 0; r < nrows; r++) {
        double *pr_r = pr + r * BLOCK, *dr_r = dr + r * BLOCK, *sr_r = sr + r * BLOCK;
        if (d == 0) {
            for (int s = 0; s < BLOCK; s++) pr_r[s] = 1.0, dr_r[s] = sr_r[s] = 0.0;
            continue;
        }
        const int32_t *f = factors + r * (d + 1);
        for (int64_t c = f[0]; c < d - 1; c++) {
            const double *w = wt + (int64_t)f[1 + c] * BLOCK, *u = ud + (int64_t)f[1 + c] * BLOCK;
            for (int s = 0; s < BLOCK; s++) {
                double wv = w[s];
                p[(c + 1) * BLOCK + s] = p[c * BLOCK + s] * wv;
                dp[(c + 1) * BLOCK + s] = dp[c * BLOCK + s] * wv + p[c * BLOCK + s] * u[s];
            }
        }
        const double *w = wt + (int64_t)f[d] * BLOCK, *u = ud + (int64_t)f[d] * BLOCK;
        const double *pl = p + (d - 1) * BLOCK, *dpl = dp + (d - 1) * BLOCK;
        for (int s = 0; s < BLOCK; s++) {
            pr_r[s] = pl[s] * w[s];
            dr_r[s] = dpl[s] * w[s] + pl[s] * u[s];
            sr_r[s] = 0.0;
        }
    }
    for (int64_t i = 0; i < e; i++) {
        int64_t ii = 0, q0 = ent[i];
        while (q0 >= n - ii) q0 -= n - ii, ii++; /* the packed entry's row and column */
        int64_t jj = ii + q0;
        double we[BLOCK];
        for (int s = 0; s < BLOCK; s++)
            we[s] = s < m ? qd[s * qstride + ii] * qd[s * qstride + jj] * (ii == jj ? 1.0 : 2.0) : 0.0;
        double a0[BLOCK] = {0.0}, a1[BLOCK] = {0.0}, a2[BLOCK] = {0.0}, a3[BLOCK] = {0.0};
        double b0[BLOCK] = {0.0}, b1[BLOCK] = {0.0}, b2[BLOCK] = {0.0}, b3[BLOCK] = {0.0};
        int32_t k = colptr[i], k1 = colptr[i + 1];
        for (; k + 4 <= k1; k += 4) {
            int64_t r0 = (int64_t)rowidx[k] * BLOCK, r1 = (int64_t)rowidx[k + 1] * BLOCK;
            int64_t r2 = (int64_t)rowidx[k + 2] * BLOCK, r3 = (int64_t)rowidx[k + 3] * BLOCK;
            double c0 = v[k], c1 = v[k + 1], c2 = v[k + 2], c3 = v[k + 3];
            for (int s = 0; s < BLOCK; s++) {
                a0[s] += c0 * pr[r0 + s];
                a1[s] += c1 * pr[r1 + s];
                a2[s] += c2 * pr[r2 + s];
                a3[s] += c3 * pr[r3 + s];
                b0[s] += c0 * dr[r0 + s];
                b1[s] += c1 * dr[r1 + s];
                b2[s] += c2 * dr[r2 + s];
                b3[s] += c3 * dr[r3 + s];
                sr[r0 + s] += c0 * we[s];
                sr[r1 + s] += c1 * we[s];
                sr[r2 + s] += c2 * we[s];
                sr[r3 + s] += c3 * we[s];
            }
        }
        for (; k < k1; k++) {
            int64_t r = (int64_t)rowidx[k] * BLOCK;
            double c = v[k];
            for (int s = 0; s < BLOCK; s++) {
                a0[s] += c * pr[r + s];
                b0[s] += c * dr[r + s];
                sr[r + s] += c * we[s];
            }
        }
        for (int64_t s = 0; s < m; s++) {
            out[s * width + offset + ent[i]] = (a0[s] + a1[s]) + (a2[s] + a3[s]);
            out[s * width + n + tri + ent[i]] = (b0[s] + b1[s]) + (b2[s] + b3[s]);
        }
    }
    if (d == 0) return;
    double adj[(MAX_AXES + 1) * BLOCK], gd[MAX_AXES * BLOCK], gl[BLOCK], al[BLOCK];
    for (int64_t c = 0; c < (d + 1) * BLOCK; c++) adj[c] = 0.0;
    for (int64_t c = 0; c < d * BLOCK; c++) gd[c] = 0.0;
    for (int s = 0; s < BLOCK; s++) gl[s] = al[s] = 0.0, p[s] = 1.0;
    for (int64_t r = nrows - 1; r >= 0; r--) {
        const int32_t *f = factors + r * (d + 1);
        int64_t from = r == nrows - 1 ? 0 : factors[(r + 1) * (d + 1)];
        for (int64_t c = from; c < d - 1; c++) {
            const double *w = wt + (int64_t)f[1 + c] * BLOCK;
            for (int s = 0; s < BLOCK; s++) p[(c + 1) * BLOCK + s] = p[c * BLOCK + s] * w[s];
        }
        const double *sv = sr + r * BLOCK, *w = wt + (int64_t)f[d] * BLOCK, *da = dw + (int64_t)f[d] * BLOCK;
        const double *pl = p + (d - 1) * BLOCK;
        for (int s = 0; s < BLOCK; s++) {
            gl[s] += sv[s] * pl[s] * da[s];
            al[s] += sv[s] * w[s];
        }
        int64_t stop = r ? f[0] : 0;
        if (stop < d - 1) {
            for (int s = 0; s < BLOCK; s++) adj[(d - 1) * BLOCK + s] = al[s], al[s] = 0.0;
            for (int64_t c = d - 1; c > stop; c--) {
                const double *wb = wt + (int64_t)f[c] * BLOCK, *db = dw + (int64_t)f[c] * BLOCK;
                for (int s = 0; s < BLOCK; s++) {
                    gd[(c - 1) * BLOCK + s] += adj[c * BLOCK + s] * p[(c - 1) * BLOCK + s] * db[s];
                    adj[(c - 1) * BLOCK + s] += adj[c * BLOCK + s] * wb[s];
                    adj[c * BLOCK + s] = 0.0;
                }
            }
        }
    }
    for (int s = 0; s < BLOCK; s++) gd[(d - 1) * BLOCK + s] += gl[s];
    for (int64_t c = 0; c < d; c++)
        for (int64_t s = 0; s < m; s++) out[s * width + n + 2 * tri + joint[c]] += gd[c * BLOCK + s];
}

/* The C slot of a packed row (n tri values, d_k M_e at k * tri + e) into C_i, in place: C_i[j][k] at
 * i * tri + e(j, k). C_i[jk], C_j[ik] and C_k[ij] need only d_i M_jk, d_j M_ik and d_k M_ij, which sit where
 * they go, so each unordered triple i <= j <= k is turned at once. */
static void lagrangian_christoffel(int64_t n, double *slot) {
    int64_t tri = n * (n + 1) / 2;
#define PK(a, b) ((a) * n - (a) * ((a) - 1) / 2 + (b) - (a)) /* e(a, b) for a <= b */
    for (int64_t i = 0; i < n; i++)
        for (int64_t j = i; j < n; j++)
            for (int64_t k = j; k < n; k++) {
                double *xi = slot + i * tri + PK(j, k), *xj = slot + j * tri + PK(i, k), *xk = slot + k * tri + PK(i, j);
                double di = *xi, dj = *xj, dk = *xk;
                *xi = 0.5 * (dk + dj - di);
                *xj = 0.5 * (dk + di - dj);
                *xk = 0.5 * (dj + di - dk);
            }
#undef PK
}

/* ts += Mdot qd - 1/2 g from a packed row whose C slot a lagrangian plan filled with Mdot and g. */
static void lagrangian_velocity(int64_t n, const double *pr, const double *qds, double *ts) {
    int64_t tri = n * (n + 1) / 2, p = 0;
    const double *mdot = pr + n + tri, *g = mdot + tri;
    for (int64_t i = 0; i < n; i++)
        for (int64_t j = i; j < n; j++, p++) {
            ts[i] += mdot[p] * qds[j];
            if (j != i) ts[j] += mdot[p] * qds[i];
        }
    for (int64_t i = 0; i < n; i++) ts[i] -= 0.5 * g[i];
}

/* Whether any group is a lagrangian J group. */
static int lagrangian_plan(int64_t n_groups, const uint64_t *groups) {
    for (int64_t g = 0; g < n_groups; g++)
        if (groups[7 * g + 2] && groups[7 * g + 6]) return 1;
    return 0;
}

/* Packed coefficients of states q[0..m) (m <= BLOCK) into out[m][width].
 * gi + gstart[g]: ints [offset, E, d, axis_0, ..., axis_{d-1}, nrows] of group g.
 * groups + 7 g: [values, entries, factors, colptr, rowidx, single, same]: pointers (factors, colptr and rowidx
 * int32, entries int64), then two flags. Multilinear groups (factors = 0) sum the sample values at their
 * corners; single is 1 when those values are float32 (stored so, to halve the memory a lookup reads), and same
 * is 1 when the group before is multilinear on the same axes, whose corners it reuses. On a coefficient group,
 * same = 1 marks a lagrangian J group (see lagrangian_group): with qd given, it also leaves Mdot and
 * grad(qd^T M qd) in the C slot; without, d_k M, which become C_i (Christoffel) once every group is done. The others hold sparse
 * coefficients by entry (CSC): entry i has coefficients values[colptr[i] .. colptr[i + 1]) of the basis
 * products rowidx[...]; basis product r is the product of the axis weights at factors[r * (d + 1) + 1 ...],
 * and factors[r * (d + 1)] counts the leading factors it shares with row r - 1. */
WIDE static int eval_block(int64_t m, int64_t n, const double *q, const double *domain, int64_t n_axes,
                      const double *axd, const int64_t *axi,
                      int64_t n_groups, const int64_t *gi, const int64_t *gstart, const uint64_t *groups,
                      const int64_t *points, int64_t max_corners,
                      int64_t max_entries, double *out, int64_t width, scratch_t *sc, int64_t *bad_state,
                      int64_t *bad_axis, const double *qd, int64_t qstride) {
    int64_t maxp = sc->maxp, ws = n_axes * maxp, src[MAX_AXES];
    int lagrangian = 0; /* whether a lagrangian group left d_k M in the C slot (no velocities given) */
    harmonic_sources(axd, axi, n_axes, src);
    for (int64_t s = 0; s < m; s++) {
        /* every joint within its validity domain (bounds with slack; +-inf where unbounded) */
        for (int64_t j = 0; j < n; j++) {
            double x = q[s * n + j];
            if (!(x >= domain[2 * j] && x <= domain[2 * j + 1])) {
                *bad_state = s;
                *bad_axis = j;
                return 4;
            }
        }
        memset(out + s * width, 0, sizeof(double) * (size_t)width);
        for (int64_t a = 0; a < n_axes; a++) {
            if (src[a] >= 0) {
                harmonic_copy(axi, a, src[a], sc->widx + s * ws, sc->ww + s * ws, sc->wk + s * n_axes, maxp);
                continue;
            }
            if (axis_weights(axd + 2 * a, axi + 5 * a, q[s * n + axi[a * 5]], sc->widx + s * ws + a * maxp,
                             sc->ww + s * ws + a * maxp, sc->wk + s * n_axes + a)) {
                *bad_state = s;
                *bad_axis = a;
                return 1;
            }
        }
    }
    if (sc->block > 1) { /* state-minor weights, so that a basis product is formed for the block in one pass;
                            lanes past m get ones, whose products are finite and never read */
        for (int64_t a = 0; a < n_axes; a++)
            for (int64_t k = 0; k < maxp; k++) {
                double *dst = sc->wt + (a * maxp + k) * BLOCK;
                for (int64_t s = 0; s < BLOCK; s++)
                    dst[s] = s < m && k < sc->wk[s * n_axes + a] ? sc->ww[s * ws + a * maxp + k] : 1.0;
            }
    }
    int64_t count = 1;
    for (int64_t g = 0; g < n_groups; g++) {
        const int64_t *h = gi + gstart[g];
        int64_t offset = h[0], e = h[1], d = h[2];
        const uint64_t *gp = groups + 7 * g;
        const double *v = (const double *)gp[0];
        const int64_t *ent = (const int64_t *)gp[1];
        const int32_t *factors = (const int32_t *)gp[2];
        if (factors && gp[6]) { /* a lagrangian J group: a block of states at once, or one at a time */
            if (qd && sc->block > 1) {
                lagrangian_block(h, gp, m, n, axd, axi, qd, qstride, out, width, sc, max_corners);
                continue;
            }
            for (int64_t s = 0; s < m; s++) {
                const double *qds = qd ? qd + s * qstride : NULL;
                if (qds) {
                    int64_t p = 0;
                    for (int64_t i = 0; i < n; i++)
                        for (int64_t j = i; j < n; j++, p++) sc->lpairs[p] = qds[i] * qds[j] * (i == j ? 1.0 : 2.0);
                }
                lagrangian_group(h, gp, n, axd, axi, sc->ww + s * ws, qds, out + s * width, sc, max_corners);
            }
            lagrangian |= !qd;
            continue;
        }
        if (factors) {
            /* coefficient form, sparse: first each row's basis product (the product of its d axis weights, at
             * the flat scratch indices factors[r * d ...]) for every state of the block, bp[r * BLOCK + s];
             * then each entry, a dot product of its coefficients with the basis products of their rows
             * (column-major, so that the sums stay in registers) */
            const int32_t *colptr = (const int32_t *)gp[3], *rowidx = (const int32_t *)gp[4];
            int64_t nrows = h[3 + d];
            double *bp = sc->w;
            /* rows come in lexicographic order of their factors, each row [shared, f_0 .. f_{d-1}]: a row reuses
             * the partial products of the `shared` leading factors it has in common with the row before. A
             * product starts from 1.0 (exact), so a state gets the same bits alone and in a block. */
            if (sc->block == 1) {
                /* the same prefix reuse for one state: the same products, in the same order */
                const double *wt = sc->ww;
                double prefix[MAX_AXES + 1];
                prefix[0] = 1.0;
                for (int64_t r = 0; r < nrows; r++) {
                    const int32_t *f = factors + r * (d + 1);
                    for (int64_t c = f[0]; c < d; c++) prefix[c + 1] = prefix[c] * wt[f[1 + c]];
                    bp[r] = prefix[d];
                }
            } else {
                double prefix[(MAX_AXES + 1) * BLOCK];
                for (int s = 0; s < BLOCK; s++) prefix[s] = 1.0;
                for (int64_t r = 0; r < nrows; r++) {
                    const int32_t *f = factors + r * (d + 1);
                    for (int64_t c = f[0]; c < d; c++) {
                        const double *w = sc->wt + (int64_t)f[1 + c] * BLOCK;
                        double *dst = prefix + (c + 1) * BLOCK;
                        const double *src = prefix + c * BLOCK;
                        for (int s = 0; s < BLOCK; s++) dst[s] = src[s] * w[s];
                    }
                    double *row = bp + r * BLOCK;
                    const double *last = prefix + d * BLOCK;
                    for (int s = 0; s < BLOCK; s++) row[s] = last[s];
                }
            }
            if (sc->block == 1) {
                for (int64_t i = 0; i < e; i++) {
                    double a0 = 0.0, a1 = 0.0, a2 = 0.0, a3 = 0.0;
                    int32_t k = colptr[i], k1 = colptr[i + 1];
                    for (; k + 4 <= k1; k += 4) {
                        a0 += v[k] * bp[rowidx[k]];
                        a1 += v[k + 1] * bp[rowidx[k + 1]];
                        a2 += v[k + 2] * bp[rowidx[k + 2]];
                        a3 += v[k + 3] * bp[rowidx[k + 3]];
                    }
                    for (; k < k1; k++) a0 += v[k] * bp[rowidx[k]];
                    out[offset + ent[i]] = (a0 + a1) + (a2 + a3);
                }
            } else {
                /* the same four interleaved sums as one state, in the same order, so that a state gives the
                 * same bits alone and in a batch */
                for (int64_t i = 0; i < e; i++) {
                    double a0[BLOCK] = {0.0}, a1[BLOCK] = {0.0}, a2[BLOCK] = {0.0}, a3[BLOCK] = {0.0};
                    int32_t k = colptr[i], k1 = colptr[i + 1];
                    for (; k + 4 <= k1; k += 4) {
                        const double *r0 = bp + (int64_t)rowidx[k] * BLOCK, *r1 = bp + (int64_t)rowidx[k + 1] * BLOCK;
                        const double *r2 = bp + (int64_t)rowidx[k + 2] * BLOCK, *r3 = bp + (int64_t)rowidx[k + 3] * BLOCK;
                        double c0 = v[k], c1 = v[k + 1], c2 = v[k + 2], c3 = v[k + 3];
                        for (int s = 0; s < BLOCK; s++) {
                            a0[s] += c0 * r0[s];
                            a1[s] += c1 * r1[s];
                            a2[s] += c2 * r2[s];
                            a3[s] += c3 * r3[s];
                        }
                    }
                    for (; k < k1; k++) {
                        const double *row = bp + (int64_t)rowidx[k] * BLOCK;
                        double c = v[k];
                        for (int s = 0; s < BLOCK; s++) a0[s] += c * row[s];
                    }
                    for (int64_t s = 0; s < m; s++) out[s * width + offset + ent[i]] = (a0[s] + a1[s]) + (a2[s] + a3[s]);
                }
            }
            continue; /* written in place: the scatter below is for multilinear groups */
        } else {
            if (!gp[6]) /* else the previous group had these axes: its corners are still in the scratch */
                for (int64_t s = 0; s < m; s++)
                    corners(h, d, points, sc->widx + s * ws, sc->ww + s * ws, sc->wk + s * n_axes, maxp,
                            sc->idx + s * max_corners, sc->w + s * max_corners, &count);
            for (int64_t s = 0; s < m; s++) {
                double *sum = sc->sum + s * max_entries;
                const int64_t *ci = sc->idx + s * max_corners;
                const double *cw = sc->w + s * max_corners;
                if (gp[5])
                    corner_sums_f32((const float *)gp[0], e, ci, cw, count, sum);
                else
                    corner_sums_f64(v, e, ci, cw, count, sum);
            }
        }
        for (int64_t s = 0; s < m; s++)
            for (int64_t i = 0; i < e; i++) out[s * width + offset + ent[i]] = sc->sum[s * max_entries + i];
    }
    if (lagrangian) {
        int64_t tri = n * (n + 1) / 2;
        for (int64_t s = 0; s < m; s++) lagrangian_christoffel(n, out + s * width + n + tri);
    }
    return 0;
}

static int64_t max_points(int64_t n_axes, const int64_t *points) {
    int64_t maxp = 1;
    for (int64_t a = 0; a < n_axes; a++)
        if (points[a] > maxp) maxp = points[a];
    return maxp;
}

/* Carve the scratch of a full block out of work (csm_work_bytes of it, 8-byte aligned). */
static void scratch_init(scratch_t *sc, void *work, int64_t b, int64_t n, int64_t n_axes, const int64_t *points,
                         int64_t max_corners, int64_t max_entries, int64_t extra, double **pk, double **pairs,
                         double **qb) {
    int64_t maxp = max_points(n_axes, points), na = n_axes > 0 ? n_axes : 1;
    int64_t tri = n * (n + 1) / 2, width = n + tri + n * tri + extra;
    char *p = (char *)work;
    sc->maxp = maxp;
    sc->n_axes = n_axes;
    sc->block = b > 1 ? BLOCK : 1; /* a batch's last block may hold fewer states, in scratch of full width */
    sc->idx = (int64_t *)p;
    p += sizeof(int64_t) * (size_t)(BLOCK * max_corners);
    sc->w = (double *)p;
    p += sizeof(double) * (size_t)(BLOCK * max_corners);
    sc->sum = (double *)p;
    p += sizeof(double) * (size_t)(BLOCK * max_entries);
    sc->widx = (int64_t *)p;
    p += sizeof(int64_t) * (size_t)(BLOCK * na * maxp);
    sc->ww = (double *)p;
    p += sizeof(double) * (size_t)(BLOCK * na * maxp);
    sc->wt = (double *)p;
    p += sizeof(double) * (size_t)(BLOCK * na * maxp);
    sc->wk = (int64_t *)p;
    p += sizeof(int64_t) * (size_t)(BLOCK * na);
    *pk = (double *)p;
    p += sizeof(double) * (size_t)(BLOCK * width);
    *pairs = (double *)p;
    p += sizeof(double) * (size_t)tri;
    *qb = (double *)p; /* BLOCK n, then the 2 n^2 of a mass matrix and its factor (accel) */
    p += sizeof(double) * (size_t)(BLOCK * n + 2 * n * n);
    sc->lrows = (double *)p; /* then the lagrangian groups' scratch, for a block */
    p += sizeof(double) * (size_t)(3 * BLOCK * max_corners);
    sc->ldw = (double *)p;
    p += sizeof(double) * (size_t)(BLOCK * na * maxp);
    sc->lud = (double *)p;
    sc->lpairs = *pairs; /* eval_block is done with it before the velocity terms take it */
}

static size_t work_bytes(int64_t n, int64_t n_axes, const int64_t *axi, int64_t max_corners, int64_t max_entries,
                         int64_t extra) {
    int64_t points[MAX_AXES];
    if (n_axes > MAX_AXES) return 0;
    for (int64_t a = 0; a < n_axes; a++) points[a] = axi[a * 5 + 2];
    int64_t maxp = max_points(n_axes, points), na = n_axes > 0 ? n_axes : 1;
    int64_t tri = n * (n + 1) / 2, width = n + tri + n * tri + extra;
    int64_t words = 2 * BLOCK * max_corners + BLOCK * max_entries + 3 * BLOCK * na * maxp + BLOCK * na +
                    BLOCK * width + tri + BLOCK * n + 2 * n * n;
    words += 3 * BLOCK * max_corners + 2 * BLOCK * na * maxp; /* lagrangian groups */
    return sizeof(double) * (size_t)words;
}

double *csm_work_packed(void *work, int64_t n_axes, const int64_t *axi, int64_t max_corners, int64_t max_entries) {
    /* scratch_init's layout up to the packed block */
    int64_t points[MAX_AXES];
    if (n_axes > MAX_AXES) return NULL;
    for (int64_t a = 0; a < n_axes; a++) points[a] = axi[a * 5 + 2];
    int64_t maxp = max_points(n_axes, points), na = n_axes > 0 ? n_axes : 1;
    int64_t words = 2 * BLOCK * max_corners + BLOCK * max_entries + 3 * BLOCK * na * maxp + BLOCK * na;
    return (double *)((char *)work + sizeof(double) * (size_t)words);
}

size_t csm_work_bytes(int64_t n, int64_t n_axes, const int64_t *axi, int64_t max_corners, int64_t max_entries) {
    return work_bytes(n, n_axes, axi, max_corners, max_entries, 0);
}

size_t csm_work_bytes_loaded(int64_t n, int64_t n_axes, const int64_t *axi, int64_t max_corners,
                             int64_t max_entries) {
    return work_bytes(n, n_axes, axi, max_corners, max_entries, 9 * n + 9);
}

int csm_packed_ws(int64_t b, int64_t n, const double *q, const double *domain, int64_t n_axes, const double *axd,
                  const int64_t *axi, int64_t n_groups, const int64_t *gi, const int64_t *gstart,
                  const uint64_t *groups, int64_t max_corners, int64_t max_entries, double *out,
                  int64_t width, int64_t *bad_state, int64_t *bad_axis, void *work) {
    if (n_axes > MAX_AXES) return 3;
    int64_t points[MAX_AXES];
    for (int64_t a = 0; a < n_axes; a++) points[a] = axi[a * 5 + 2];
    scratch_t sc;
    double *pk, *pairs, *qb;
    scratch_init(&sc, work, b, n, n_axes, points, max_corners, max_entries, 0, &pk, &pairs, &qb);
    int rc = 0;
    for (int64_t s0 = 0; s0 < b && rc == 0; s0 += BLOCK) {
        int64_t m = b - s0 < BLOCK ? b - s0 : BLOCK;
        rc = eval_block(m, n, q + s0 * n, domain, n_axes, axd, axi, n_groups, gi, gstart, groups, points,
                        max_corners, max_entries, out + s0 * width, width, &sc, bad_state, bad_axis, NULL, 0);
        if (rc) {
            *bad_state += s0;
            break;
        }
        for (int64_t r = 0; r < m && rc == 0; r++)
            for (int64_t i = 0; i < width; i++)
                if (!isfinite(out[(s0 + r) * width + i])) {
                    *bad_state = s0 + r;
                    rc = 5;
                    break;
                }
    }
    return rc;
}

int csm_packed(int64_t b, int64_t n, const double *q, const double *domain, int64_t n_axes, const double *axd,
               const int64_t *axi, int64_t n_groups, const int64_t *gi, const int64_t *gstart,
               const uint64_t *groups, int64_t max_corners, int64_t max_entries, double *out,
               int64_t width, int64_t *bad_state, int64_t *bad_axis) {
    if (n_axes > MAX_AXES) return 3;
    void *work = malloc(csm_work_bytes(n, n_axes, axi, max_corners, max_entries));
    if (!work) return 2;
    int rc = csm_packed_ws(b, n, q, domain, n_axes, axd, axi, n_groups, gi, gstart, groups, max_corners,
                           max_entries, out, width, bad_state, bad_axis, work);
    free(work);
    return rc;
}

/* tau (B, n) = G + J qdd + [qd^T C_i qd]_i, then minus armature * qdd (rigid) or plus friction.
 * State s reads q + s * stride, qd + s * stride, qdd + s * stride: stride n for separate (B, n) arrays, 3 n for
 * interleaved (B, 3, n) rows [q, qd, qdd] as they arrive on the wire. */
static void payload_block(int64_t m, int64_t n, int64_t stride, const double *q, const double *qd,
                          const double *qdd, const double *kin, int64_t width, const double *stage, double *tau);

/* csm_torque_ws over packed rows of width: with a stage the payload's torques from the kinematic entries after
 * the robot's, with a gravity vector G from the unit gravity entries after those (instead of the robot's G). */
static int torque_impl(int64_t b, int64_t n, int64_t stride, const double *q, const double *qd, const double *qdd,
                       const double *domain, int64_t n_axes, const double *axd, const int64_t *axi, int64_t n_groups,
                       const int64_t *gi, const int64_t *gstart, const uint64_t *groups, int64_t max_corners,
                       int64_t max_entries, const double *drives, int64_t rigid, int64_t width, const double *stage,
                       const double *gravity, double *tau, int64_t *bad_state, int64_t *bad_axis, void *work) {
    if (n_axes > MAX_AXES) return 3;
    int64_t tri = n * (n + 1) / 2, own = n + tri + n * tri, gbase = own + 6 * n + 9;
    int64_t points[MAX_AXES];
    for (int64_t a = 0; a < n_axes; a++) points[a] = axi[a * 5 + 2];
    scratch_t sc;
    double *pk, *pairs, *qb;
    scratch_init(&sc, work, b, n, n_axes, points, max_corners, max_entries, width - own, &pk, &pairs, &qb);
    int rc = 0, lagrangian = lagrangian_plan(n_groups, groups);
    const double *arm = drives, *visc = drives + n, *cpos = drives + 2 * n, *cneg = drives + 3 * n;
    for (int64_t s0 = 0; s0 < b && rc == 0; s0 += BLOCK) {
        int64_t m = b - s0 < BLOCK ? b - s0 : BLOCK;
        const double *qblock = q + s0 * stride;
        if (stride != n) { /* gather the block's positions into (m, n) */
            for (int64_t r = 0; r < m; r++) memcpy(qb + r * n, q + (s0 + r) * stride, sizeof(double) * (size_t)n);
            qblock = qb;
        }
        rc = eval_block(m, n, qblock, domain, n_axes, axd, axi, n_groups, gi, gstart, groups, points,
                        max_corners, max_entries, pk, width, &sc, bad_state, bad_axis,
                        lagrangian ? qd + s0 * stride : NULL, stride);
        if (rc) {
            *bad_state += s0;
            break;
        }
        for (int64_t r = 0; r < m; r++) {
            int64_t s = s0 + r;
            const double *qds = qd + s * stride, *qdds = qdd + s * stride, *pr = pk + r * width;
            int64_t p = 0;
            for (int64_t i = 0; i < n; i++)
                for (int64_t j = i; j < n; j++, p++) pairs[p] = qds[i] * qds[j] * (i == j ? 1.0 : 2.0);
            double *ts = tau + s * n;
            if (gravity) {
                const double *gx = pr + gbase, *gy = gx + n, *gz = gy + n;
                for (int64_t i = 0; i < n; i++) ts[i] = gravity[0] * gx[i] + gravity[1] * gy[i] + gravity[2] * gz[i];
            } else {
                for (int64_t i = 0; i < n; i++) ts[i] = pr[i];
            }
            p = 0;
            const double *jp = pr + n;
            for (int64_t i = 0; i < n; i++)
                for (int64_t j = i; j < n; j++, p++) {
                    ts[i] += jp[p] * qdds[j];
                    if (j != i) ts[j] += jp[p] * qdds[i];
                }
            if (lagrangian) {
                lagrangian_velocity(n, pr, qds, ts);
                continue;
            }
            const double *cp = pr + n + tri;
            for (int64_t i = 0; i < n; i++) {
                double acc = 0.0;
                const double *ci = cp + i * tri;
                for (int64_t k = 0; k < tri; k++) acc += ci[k] * pairs[k];
                ts[i] += acc;
            }
        }
        if (stage)
            payload_block(m, n, stride, q + s0 * stride, qd + s0 * stride, qdd + s0 * stride, pk + own, width, stage,
                          tau + s0 * n);
        for (int64_t r = 0; r < m; r++) {
            int64_t s = s0 + r;
            const double *qds = qd + s * stride, *qdds = qdd + s * stride;
            double *ts = tau + s * n;
            for (int64_t i = 0; i < n; i++) {
                if (rigid) {
                    ts[i] -= arm[i] * qdds[i];
                } else {
                    double v = qds[i];
                    ts[i] += visc[i] * v + (v > 0 ? cpos[i] : (v < 0 ? cneg[i] : 0.0));
                }
                if (!isfinite(ts[i]) && rc == 0) { /* overflow: an error that names the state, never a NaN */
                    *bad_state = s;
                    rc = 5;
                }
            }
            if (rc) break;
        }
    }
    return rc;
}

int csm_torque_ws(int64_t b, int64_t n, int64_t stride, const double *q, const double *qd, const double *qdd,
                  const double *domain, int64_t n_axes, const double *axd, const int64_t *axi, int64_t n_groups,
                  const int64_t *gi, const int64_t *gstart, const uint64_t *groups, int64_t max_corners,
                  int64_t max_entries, const double *drives, int64_t rigid, double *tau, int64_t *bad_state,
                  int64_t *bad_axis, void *work) {
    int64_t tri = n * (n + 1) / 2;
    return torque_impl(b, n, stride, q, qd, qdd, domain, n_axes, axd, axi, n_groups, gi, gstart, groups, max_corners,
                       max_entries, drives, rigid, n + tri + n * tri, NULL, NULL, tau, bad_state, bad_axis, work);
}

int csm_torque_payload(int64_t b, int64_t n, int64_t stride, const double *q, const double *qd, const double *qdd,
                       const double *domain, int64_t n_axes, const double *axd, const int64_t *axi, int64_t n_groups,
                       const int64_t *gi, const int64_t *gstart, const uint64_t *groups, int64_t max_corners,
                       int64_t max_entries, const double *drives, int64_t rigid, const double *stage, double *tau,
                       int64_t *bad_state, int64_t *bad_axis) {
    if (n_axes > MAX_AXES) return 3;
    void *work = malloc(work_bytes(n, n_axes, axi, max_corners, max_entries, 6 * n + 9));
    if (!work) return 2;
    int64_t tri = n * (n + 1) / 2;
    int rc = torque_impl(b, n, stride, q, qd, qdd, domain, n_axes, axd, axi, n_groups, gi, gstart, groups,
                         max_corners, max_entries, drives, rigid, n + tri + n * tri + 6 * n + 9, stage, NULL, tau,
                         bad_state, bad_axis, work);
    free(work);
    return rc;
}

int csm_torque_loaded_ws(int64_t b, int64_t n, const double *q, const double *qd, const double *qdd,
                         const double *domain, int64_t n_axes, const double *axd, const int64_t *axi,
                         int64_t n_groups, const int64_t *gi, const int64_t *gstart, const uint64_t *groups,
                         int64_t max_corners, int64_t max_entries, const double *drives, int64_t rigid,
                         const double *stage, const double *gravity, double *tau, int64_t *bad_state,
                         int64_t *bad_axis, void *work) {
    int64_t tri = n * (n + 1) / 2;
    return torque_impl(b, n, n, q, qd, qdd, domain, n_axes, axd, axi, n_groups, gi, gstart, groups, max_corners,
                       max_entries, drives, rigid, n + tri + n * tri + 9 * n + 9, stage, gravity, tau, bad_state,
                       bad_axis, work);
}

/* Forward dynamics of B states: one evaluation of every group gives G, J and C; then rest = tau - (G + h
 * [+ friction]) and J (minus the rotor inertia when rigid) solved by Cholesky. Code 5 sets *bad_axis to the
 * stage that overflowed: 0 G + h + friction, 1 tau - G - h - friction, 2 qdd. */
int csm_accel_ws(int64_t b, int64_t n, const double *q, const double *qd, const double *tau, const double *domain,
                 int64_t n_axes, const double *axd, const int64_t *axi, int64_t n_groups, const int64_t *gi,
                 const int64_t *gstart, const uint64_t *groups, int64_t max_corners, int64_t max_entries,
                 const double *drives, int64_t rigid, double *qdd, int64_t *bad_state, int64_t *bad_axis,
                 void *work) {
    if (n_axes > MAX_AXES) return 3;
    int64_t tri = n * (n + 1) / 2, width = n + tri + n * tri;
    int64_t points[MAX_AXES];
    for (int64_t a = 0; a < n_axes; a++) points[a] = axi[a * 5 + 2];
    scratch_t sc;
    double *pk, *pairs, *qb;
    scratch_init(&sc, work, b, n, n_axes, points, max_corners, max_entries, 0, &pk, &pairs, &qb);
    double *jm = qb + BLOCK * n, *chol = jm + n * n;
    const double *arm = drives, *visc = drives + n, *cpos = drives + 2 * n, *cneg = drives + 3 * n;
    int lagrangian = lagrangian_plan(n_groups, groups);
    for (int64_t s0 = 0; s0 < b; s0 += BLOCK) {
        int64_t m = b - s0 < BLOCK ? b - s0 : BLOCK;
        int rc = eval_block(m, n, q + s0 * n, domain, n_axes, axd, axi, n_groups, gi, gstart, groups, points,
                            max_corners, max_entries, pk, width, &sc, bad_state, bad_axis,
                            lagrangian ? qd + s0 * n : NULL, n);
        if (rc) {
            *bad_state += s0;
            return rc;
        }
        for (int64_t r = 0; r < m; r++) {
            int64_t s = s0 + r;
            const double *qds = qd + s * n, *taus = tau + s * n, *pr = pk + r * width;
            double *out = qdd + s * n;
            int64_t p = 0;
            for (int64_t i = 0; i < n; i++)
                for (int64_t j = i; j < n; j++, p++) pairs[p] = qds[i] * qds[j] * (i == j ? 1.0 : 2.0);
            const double *cp = pr + n + tri;
            if (lagrangian) { /* h, into the solve's output until known */
                for (int64_t i = 0; i < n; i++) out[i] = 0.0;
                lagrangian_velocity(n, pr, qds, out);
            }
            for (int64_t i = 0; i < n; i++) {
                double acc = 0.0, v = qds[i];
                const double *ci = cp + i * tri;
                if (lagrangian)
                    acc = out[i];
                else
                    for (int64_t k = 0; k < tri; k++) acc += ci[k] * pairs[k];
                double known = pr[i] + acc; /* G + h */
                if (!rigid) known += visc[i] * v + (v > 0 ? cpos[i] : (v < 0 ? cneg[i] : 0.0));
                out[i] = taus[i] - known;
                if (!isfinite(known) || !isfinite(out[i])) {
                    *bad_state = s;
                    *bad_axis = isfinite(known) ? 1 : 0;
                    return 5;
                }
            }
            p = 0;
            const double *jp = pr + n;
            for (int64_t i = 0; i < n; i++)
                for (int64_t j = i; j < n; j++, p++) jm[i * n + j] = jm[j * n + i] = jp[p];
            if (rigid)
                for (int64_t i = 0; i < n; i++) jm[i * n + i] -= arm[i];
            if (csm_spd_solve(n, jm, out, chol)) {
                *bad_state = s;
                return 6;
            }
            for (int64_t i = 0; i < n; i++)
                if (!isfinite(out[i])) {
                    *bad_state = s;
                    *bad_axis = 2;
                    return 5;
                }
        }
    }
    return 0;
}

int csm_torque(int64_t b, int64_t n, int64_t stride, const double *q, const double *qd, const double *qdd,
               const double *domain, int64_t n_axes, const double *axd, const int64_t *axi, int64_t n_groups,
               const int64_t *gi, const int64_t *gstart, const uint64_t *groups, int64_t max_corners,
               int64_t max_entries, const double *drives, int64_t rigid, double *tau, int64_t *bad_state,
               int64_t *bad_axis) {
    if (n_axes > MAX_AXES) return 3;
    void *work = malloc(csm_work_bytes(n, n_axes, axi, max_corners, max_entries));
    if (!work) return 2;
    int rc = csm_torque_ws(b, n, stride, q, qd, qdd, domain, n_axes, axd, axi, n_groups, gi, gstart, groups,
                           max_corners, max_entries, drives, rigid, tau, bad_state, bad_axis, work);
    free(work);
    return rc;
}

/* Solve A x = b for one symmetric positive-definite n x n matrix A (row-major; only its lower triangle is
 * read), by Cholesky, A = L L^T. work holds n*n doubles for L; x holds b on entry and the solution on return.
 * Returns 0, or 6 when A is not positive definite (a pivot is not > 0, or not finite). */
int csm_spd_solve(int64_t n, const double *a, double *x, double *work) {
    double *l = work;
    for (int64_t i = 0; i < n; i++) {
        for (int64_t j = 0; j <= i; j++) {
            double s = a[i * n + j];
            for (int64_t k = 0; k < j; k++) s -= l[i * n + k] * l[j * n + k];
            if (i == j) {
                if (!(s > 0.0) || !isfinite(s)) return 6;
                l[i * n + i] = sqrt(s);
            } else {
                l[i * n + j] = s / l[j * n + j];
            }
        }
    }
    for (int64_t i = 0; i < n; i++) { /* L y = b */
        double s = x[i];
        for (int64_t k = 0; k < i; k++) s -= l[i * n + k] * x[k];
        x[i] = s / l[i * n + i];
    }
    for (int64_t i = n - 1; i >= 0; i--) { /* L^T x = y */
        double s = x[i];
        for (int64_t k = i + 1; k < n; k++) s -= l[k * n + i] * x[k];
        x[i] = s / l[i * n + i];
    }
    return 0;
}


/* ---- payload ------------------------------------------------------------------------------------------
 * The payload's torques for a block of m <= BLOCK states, state-minor (x[c][s]: component c of state s) so
 * that each step is one loop over the block's states. client/_rigid.py is the reference. */

#define FOR_S for (int64_t s = 0; s < m; s++)

/* out = a x b for 3-vectors of the block. */
static inline void cross_b(int64_t m, double (*restrict a)[BLOCK], double (*restrict b)[BLOCK],
                           double (*restrict out)[BLOCK]) {
    FOR_S {
        out[0][s] = a[1][s] * b[2][s] - a[2][s] * b[1][s];
        out[1][s] = a[2][s] * b[0][s] - a[0][s] * b[2][s];
        out[2][s] = a[0][s] * b[1][s] - a[1][s] * b[0][s];
    }
}

/* out = R^T x, or R x when !transpose, for rotations rot[9][s] (row-major). */
static inline void rotate_b(int64_t m, double (*restrict rot)[BLOCK], double (*restrict x)[BLOCK],
                            double (*restrict out)[BLOCK], int transpose) {
    for (int i = 0; i < 3; i++) FOR_S {
            double acc = 0.0;
            for (int j = 0; j < 3; j++) acc += (transpose ? rot[j * 3 + i][s] : rot[i * 3 + j][s]) * x[j][s];
            out[i][s] = acc;
        }
}

/* I x for the body of parameters p = [m, h (3), Ixx, Ixy, Iyy, Ixz, Iyz, Izz] about its frame's origin:
 * [m lin - h x ang, I ang + h x lin]. */
static inline void inertia_b(int64_t m, const double *restrict p, double (*restrict x)[BLOCK],
                             double (*restrict out)[BLOCK]) {
    FOR_S {
        double l0 = x[0][s], l1 = x[1][s], l2 = x[2][s], w0 = x[3][s], w1 = x[4][s], w2 = x[5][s];
        out[0][s] = p[0] * l0 - (p[2] * w2 - p[3] * w1);
        out[1][s] = p[0] * l1 - (p[3] * w0 - p[1] * w2);
        out[2][s] = p[0] * l2 - (p[1] * w1 - p[2] * w0);
        out[3][s] = p[4] * w0 + p[5] * w1 + p[7] * w2 + (p[2] * l2 - p[3] * l1);
        out[4][s] = p[5] * w0 + p[6] * w1 + p[8] * w2 + (p[3] * l0 - p[1] * l2);
        out[5][s] = p[7] * w0 + p[8] * w1 + p[9] * w2 + (p[1] * l1 - p[2] * l0);
    }
}

static inline __attribute__((always_inline)) void payload_impl(int64_t m, int64_t n, int64_t stride,
                                                                const double *q, const double *qd,
                                                                const double *qdd, const double *kin,
                                                                int64_t width, const double *stage, double *tau) {
    int64_t k = (int64_t)stage[0];
    int prismatic = stage[1] != 0.0;
    const double *u = stage + 2, *par = stage + 5, *g = stage + 15;
    double v[6][BLOCK], a[6][BLOCK], col[6][BLOCK], kj[6][BLOCK], dd[BLOCK], t[3][BLOCK];
    for (int r = 0; r < 6; r++) FOR_S v[r][s] = a[r][s] = 0.0;
    for (int64_t j = 0; j < n; j++) { /* v: what joint j's axis is fixed to, before adding joint j */
        FOR_S dd[s] = qdd[s * stride + j];
        for (int r = 0; r < 6; r++) FOR_S {
                kj[r][s] = kin[s * width + r * n + j];
                col[r][s] = kj[r][s] * qd[s * stride + j];
            }
        /* a += v x col = [w x col_lin + v_lin x col_ang, w x col_ang] */
        cross_b(m, v + 3, col, t);
        for (int i = 0; i < 3; i++) FOR_S a[i][s] += t[i][s];
        cross_b(m, v, col + 3, t);
        for (int i = 0; i < 3; i++) FOR_S a[i][s] += t[i][s];
        cross_b(m, v + 3, col + 3, t);
        for (int i = 0; i < 3; i++) FOR_S a[3 + i][s] += t[i][s];
        for (int r = 0; r < 6; r++) FOR_S {
                a[r][s] += kj[r][s] * dd[s];
                v[r][s] += col[r][s];
            }
    }
    for (int i = 0; i < 3; i++) FOR_S {
            const double *kr = kin + s * width + 6 * n;
            a[i][s] -= kr[i] * g[0] + kr[3 + i] * g[1] + kr[6 + i] * g[2];
        }
    /* joint k's motion: the body's frame in F is (rot, p); R = c I + s [u]x + (1 - c) u u^T */
    double rot[9][BLOCK], p[3][BLOCK];
    FOR_S {
        double x = q[s * stride + k];
        if (prismatic) {
            for (int i = 0; i < 9; i++) rot[i][s] = (i % 4 == 0) ? 1.0 : 0.0;
            for (int i = 0; i < 3; i++) p[i][s] = u[i] * x;
        } else {
            double sn = sin(x), cs = cos(x), c1 = 1.0 - cs;
            rot[0][s] = cs + c1 * u[0] * u[0];
            rot[1][s] = c1 * u[0] * u[1] - sn * u[2];
            rot[2][s] = c1 * u[0] * u[2] + sn * u[1];
            rot[3][s] = c1 * u[1] * u[0] + sn * u[2];
            rot[4][s] = cs + c1 * u[1] * u[1];
            rot[5][s] = c1 * u[1] * u[2] - sn * u[0];
            rot[6][s] = c1 * u[2] * u[0] - sn * u[1];
            rot[7][s] = c1 * u[2] * u[1] + sn * u[0];
            rot[8][s] = cs + c1 * u[2] * u[2];
            for (int i = 0; i < 3; i++) p[i][s] = 0.0;
        }
    }
    /* into the body's frame: R^T (lin - p x ang), R^T ang */
    double vb[6][BLOCK], ab[6][BLOCK], lin[3][BLOCK];
    double(*src[2])[BLOCK] = {v, a};
    double(*dst[2])[BLOCK] = {vb, ab};
    for (int z = 0; z < 2; z++) {
        cross_b(m, p, src[z] + 3, t);
        for (int i = 0; i < 3; i++) FOR_S lin[i][s] = src[z][i][s] - t[i][s];
        rotate_b(m, rot, lin, dst[z], 1);
        rotate_b(m, rot, src[z] + 3, dst[z] + 3, 1);
    }
    double mom[6][BLOCK], f[6][BLOCK], fb[6][BLOCK];
    inertia_b(m, par, vb, mom);
    inertia_b(m, par, ab, f);
    /* f += v x* (I v) = [w x mom_lin, w x mom_ang + v_lin x mom_lin] */
    cross_b(m, vb + 3, mom, t);
    for (int i = 0; i < 3; i++) FOR_S f[i][s] += t[i][s];
    cross_b(m, vb + 3, mom + 3, t);
    for (int i = 0; i < 3; i++) FOR_S f[3 + i][s] += t[i][s];
    cross_b(m, vb, mom, t);
    for (int i = 0; i < 3; i++) FOR_S f[3 + i][s] += t[i][s];
    /* back into F: R f, R tau + p x R f */
    rotate_b(m, rot, f, fb, 0);
    rotate_b(m, rot, f + 3, fb + 3, 0);
    cross_b(m, p, fb, t);
    for (int i = 0; i < 3; i++) FOR_S fb[3 + i][s] += t[i][s];
    for (int64_t j = 0; j < n; j++) FOR_S {
            double acc = 0.0;
            for (int r = 0; r < 6; r++) acc += kin[s * width + r * n + j] * fb[r][s];
            tau[s * n + j] += acc;
        }
}

/* payload_impl with m known to the compiler for one state (scalar code) and for a full block (vector code). */
static void payload_one(int64_t n, int64_t stride, const double *q, const double *qd, const double *qdd,
                        const double *kin, int64_t width, const double *stage, double *tau) {
    payload_impl(1, n, stride, q, qd, qdd, kin, width, stage, tau);
}

WIDE static void payload_full(int64_t n, int64_t stride, const double *q, const double *qd, const double *qdd,
                              const double *kin, int64_t width, const double *stage, double *tau) {
    payload_impl(BLOCK, n, stride, q, qd, qdd, kin, width, stage, tau);
}

static void payload_block(int64_t m, int64_t n, int64_t stride, const double *q, const double *qd,
                          const double *qdd, const double *kin, int64_t width, const double *stage, double *tau) {
    if (m == 1)
        payload_one(n, stride, q, qd, qdd, kin, width, stage, tau);
    else if (m == BLOCK)
        payload_full(n, stride, q, qd, qdd, kin, width, stage, tau);
    else
        payload_impl(m, n, stride, q, qd, qdd, kin, width, stage, tau);
}
