/* Compiled evaluation of csm tables: the same arithmetic as client/interpolation.py and client/table.py
 * (which stay the reference), in one call per batch, with no Python per group.
 *
 * Every array is C-contiguous. Thread-safe: scratch memory is allocated per call, and the GIL is released
 * while evaluating.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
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
#define MAX_AXES 32

static const double TWO_PI = 6.283185307179586476925286766559;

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
        double c1 = cos(x), s1 = sin(x), c = 1.0, sn = 0.0;
        idx[0] = 0;
        w[0] = 1.0;
        for (int64_t m = 1; 2 * m - 1 < n; m++) {
            double cm = c * c1 - sn * s1, sm = sn * c1 + c * s1;
            c = cm;
            sn = sm;
            idx[2 * m - 1] = 2 * m - 1;
            w[2 * m - 1] = c;
            idx[2 * m] = 2 * m;
            w[2 * m] = sn;
        }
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

#define BLOCK 8
#define CHUNK 8


/* Scratch for one block of states. */
typedef struct {
    int64_t *idx;  /* corners: flat sample index, [block][max_corners] */
    double *w;     /* corners: weight, [block][max_corners]; or basis products, [rows][block] */
    double *sum;   /* [block][max_entries] */
    int64_t *widx; /* axis weights: node index, [block][n_axes][maxp] */
    double *ww;    /* axis weights: weight, [block][n_axes][maxp] */
    int64_t *wk;   /* axis weights: count, [block][n_axes] */
    int64_t maxp;  /* largest point count of any axis */
    int64_t n_axes;
    int64_t block; /* states per block: 1, or BLOCK */
} scratch_t;

static void scratch_free(scratch_t *sc) {
    if (!sc) return;
    free(sc->idx);
    free(sc->w);
    free(sc->sum);
    free(sc->widx);
    free(sc->ww);
    free(sc->wk);
    free(sc);
}

#if defined(__GNUC__) && !defined(__clang__) && __GNUC__ >= 12 && defined(__x86_64__) && defined(__linux__)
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

/* Packed coefficients of states q[0..m) (m <= BLOCK) into out[m][width].
 * gi + gstart[g]: ints [offset, E, d, axis_0, ..., axis_{d-1}, nrows] of group g.
 * groups + 7 g: [values, entries, factors, colptr, rowidx, single, same]: pointers (factors, colptr and rowidx
 * int32, entries int64), then two flags. Multilinear groups (factors = 0) sum the sample values at their
 * corners; single is 1 when those values are float32 (stored so, to halve the memory a lookup reads), and same
 * is 1 when the group before is multilinear on the same axes, whose corners it reuses. The others hold sparse
 * coefficients by entry (CSC): entry i has coefficients values[colptr[i] .. colptr[i + 1]) of the basis
 * products rowidx[...]; basis product r is the product of the axis weights at factors[r * (d + 1) + 1 ...],
 * and factors[r * (d + 1)] counts the leading factors it shares with row r - 1. */
WIDE static int eval_block(int64_t m, int64_t n, const double *q, const double *domain, int64_t n_axes,
                      const double *axd, const int64_t *axi,
                      int64_t n_groups, const int64_t *gi, const int64_t *gstart, const uint64_t *groups,
                      const int64_t *points, int64_t max_corners,
                      int64_t max_entries, double *out, int64_t width, scratch_t *sc, int64_t *bad_state,
                      int64_t *bad_axis) {
    int64_t maxp = sc->maxp, ws = n_axes * maxp;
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
            if (axis_weights(axd + 2 * a, axi + 5 * a, q[s * n + axi[a * 5]], sc->widx + s * ws + a * maxp,
                             sc->ww + s * ws + a * maxp, sc->wk + s * n_axes + a)) {
                *bad_state = s;
                *bad_axis = a;
                return 1;
            }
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
        if (factors) {
            /* coefficient form, sparse: first each row's basis product (the product of its d axis weights, at
             * the flat scratch indices factors[r * d ...]) for every state of the block, bp[r * BLOCK + s];
             * then each entry, a dot product of its coefficients with the basis products of their rows
             * (column-major, so that the sums stay in registers) */
            const int32_t *colptr = (const int32_t *)gp[3], *rowidx = (const int32_t *)gp[4];
            int64_t nrows = h[3 + d];
            double *bp = sc->w;
            /* rows come in lexicographic order of their factors, each row [shared, f_0 .. f_{d-1}]. One state:
             * rows are formed independently, which keeps them in flight together. A block: a row reuses the
             * partial products of the `shared` leading factors it has in common with the row before, which the
             * block's states keep in flight instead. */
            if (sc->block == 1) {
                const double *wt = sc->ww;
                for (int64_t r = 0; r < nrows; r++) {
                    const int32_t *f = factors + r * (d + 1) + 1;
                    double p = d ? wt[f[0]] : 1.0;
                    for (int64_t c = 1; c < d; c++) p *= wt[f[c]];
                    bp[r] = p;
                }
            } else {
                double prefix[(MAX_AXES + 1) * BLOCK];
                for (int s = 0; s < BLOCK; s++) prefix[s] = 1.0;
                for (int64_t r = 0; r < nrows; r++) {
                    const int32_t *f = factors + r * (d + 1);
                    for (int64_t c = f[0]; c < d; c++)
                        for (int64_t s = 0; s < m; s++)
                            prefix[(c + 1) * BLOCK + s] = prefix[c * BLOCK + s] * sc->ww[s * ws + f[1 + c]];
                    for (int64_t s = 0; s < m; s++) bp[r * BLOCK + s] = prefix[d * BLOCK + s];
                    for (int64_t s = m; s < BLOCK; s++) bp[r * BLOCK + s] = 0.0;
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
                    sc->sum[i] = (a0 + a1) + (a2 + a3);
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
                    for (int64_t s = 0; s < m; s++) sc->sum[s * max_entries + i] = (a0[s] + a1[s]) + (a2[s] + a3[s]);
                }
            }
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
    return 0;
}

static scratch_t *scratch_new(int64_t block, int64_t n_axes, const int64_t *points, int64_t max_corners,
                              int64_t max_entries) {
    scratch_t *sc = (scratch_t *)calloc(1, sizeof(scratch_t));
    if (!sc) return NULL;
    int64_t maxp = 1;
    for (int64_t a = 0; a < n_axes; a++)
        if (points[a] > maxp) maxp = points[a];
    sc->maxp = maxp;
    sc->n_axes = n_axes;
    block = block > 1 ? BLOCK : 1; /* a batch's last block may hold fewer states, in scratch of full width */
    sc->block = block;
    size_t na = (size_t)(n_axes > 0 ? n_axes : 1);
    sc->idx = (int64_t *)malloc(sizeof(int64_t) * (size_t)(block * max_corners));
    sc->w = (double *)malloc(sizeof(double) * (size_t)(block * max_corners));
    sc->sum = (double *)malloc(sizeof(double) * (size_t)(block * max_entries));
    sc->widx = (int64_t *)malloc(sizeof(int64_t) * (size_t)block * na * (size_t)maxp);
    sc->ww = (double *)malloc(sizeof(double) * (size_t)block * na * (size_t)maxp);
    sc->wk = (int64_t *)malloc(sizeof(int64_t) * (size_t)block * na);
    if (!sc->idx || !sc->w || !sc->sum || !sc->widx || !sc->ww || !sc->wk) {
        scratch_free(sc);
        return NULL;
    }
    return sc;
}

/* Packed coefficients [G, triu(J), triu(C_1..C_n)] of B states: out (B, width).
 * Returns 0; 1 with *bad_state, *bad_axis set for a position outside an "error" axis; 2 when out of memory. */
int csm_packed(int64_t b, int64_t n, const double *q, const double *domain, int64_t n_axes, const double *axd,
               const int64_t *axi, int64_t n_groups, const int64_t *gi, const int64_t *gstart,
               const uint64_t *groups, int64_t max_corners, int64_t max_entries, double *out,
               int64_t width, int64_t *bad_state, int64_t *bad_axis) {
    if (n_axes > MAX_AXES) return 3;
    int64_t points[MAX_AXES];
    for (int64_t a = 0; a < n_axes; a++) points[a] = axi[a * 5 + 2];
    scratch_t *sc = scratch_new(b < BLOCK ? b : BLOCK, n_axes, points, max_corners, max_entries);
    if (!sc) return 2;
    int rc = 0;
    for (int64_t s0 = 0; s0 < b && rc == 0; s0 += BLOCK) {
        int64_t m = b - s0 < BLOCK ? b - s0 : BLOCK;
        rc = eval_block(m, n, q + s0 * n, domain, n_axes, axd, axi, n_groups, gi, gstart, groups, points,
                        max_corners, max_entries, out + s0 * width, width, sc, bad_state, bad_axis);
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
    scratch_free(sc);
    return rc;
}

/* tau (B, n) = G + J qdd + [qd^T C_i qd]_i, then minus armature * qdd (rigid) or plus friction.
 * State s reads q + s * stride, qd + s * stride, qdd + s * stride: stride n for separate (B, n) arrays, 3 n for
 * interleaved (B, 3, n) rows [q, qd, qdd] as they arrive on the wire. */
int csm_torque(int64_t b, int64_t n, int64_t stride, const double *q, const double *qd, const double *qdd,
               const double *domain, int64_t n_axes,
               const double *axd, const int64_t *axi, int64_t n_groups, const int64_t *gi, const int64_t *gstart,
               const uint64_t *groups, int64_t max_corners, int64_t max_entries, const double *drives,
               int64_t rigid, double *tau, int64_t *bad_state,
               int64_t *bad_axis) {
    if (n_axes > MAX_AXES) return 3;
    int64_t tri = n * (n + 1) / 2, width = n + tri + n * tri;
    int64_t points[MAX_AXES];
    for (int64_t a = 0; a < n_axes; a++) points[a] = axi[a * 5 + 2];
    scratch_t *sc = scratch_new(b < BLOCK ? b : BLOCK, n_axes, points, max_corners, max_entries);
    double *pk = (double *)malloc(sizeof(double) * (size_t)((b < BLOCK ? b : BLOCK) * width));
    double *pairs = (double *)malloc(sizeof(double) * (size_t)tri);
    /* positions of interleaved rows, gathered block by block */
    double *qb = stride != n ? (double *)malloc(sizeof(double) * (size_t)(BLOCK * n)) : NULL;
    int rc = (sc && pk && pairs && (qb || stride == n)) ? 0 : 2;
    const double *arm = drives, *visc = drives + n, *cpos = drives + 2 * n, *cneg = drives + 3 * n;
    for (int64_t s0 = 0; s0 < b && rc == 0; s0 += BLOCK) {
        int64_t m = b - s0 < BLOCK ? b - s0 : BLOCK;
        const double *qblock = q + s0 * stride;
        if (stride != n) { /* gather the block's positions into (m, n) */
            for (int64_t r = 0; r < m; r++) memcpy(qb + r * n, q + (s0 + r) * stride, sizeof(double) * (size_t)n);
            qblock = qb;
        }
        rc = eval_block(m, n, qblock, domain, n_axes, axd, axi, n_groups, gi, gstart, groups, points,
                        max_corners, max_entries, pk, width, sc, bad_state, bad_axis);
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
            for (int64_t i = 0; i < n; i++) ts[i] = pr[i];
            p = 0;
            const double *jp = pr + n;
            for (int64_t i = 0; i < n; i++)
                for (int64_t j = i; j < n; j++, p++) {
                    ts[i] += jp[p] * qdds[j];
                    if (j != i) ts[j] += jp[p] * qdds[i];
                }
            const double *cp = pr + n + tri;
            for (int64_t i = 0; i < n; i++) {
                double acc = 0.0;
                const double *ci = cp + i * tri;
                for (int64_t k = 0; k < tri; k++) acc += ci[k] * pairs[k];
                ts[i] += acc;
            }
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
    scratch_free(sc);
    free(pk);
    free(pairs);
    free(qb);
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

/* ---- Python entry points ------------------------------------------------------------------------------
 * plan: int64 buffer [n, n_axes, axd, axi, n_groups, gi, gstart, groups, 0, max_corners, max_entries,
 * drives] (pointers as integers, into arrays the caller keeps alive). */

/* Whether a buffer holds float64: format "d", little-endian or native (the same on supported hosts). */
static int is_f64(const Py_buffer *b) {
    const char *f = b->format;
    if (f && (f[0] == '<' || f[0] == '=' || f[0] == '@')) f++;
    return b->itemsize == 8 && f && strcmp(f, "d") == 0;
}

static int get_f64(PyObject *o, Py_buffer *b, const char *name) {
    if (PyObject_GetBuffer(o, b, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0) return -1;
    if (!is_f64(b)) {
        PyBuffer_Release(b);
        PyErr_Format(PyExc_TypeError, "%s must be a C-contiguous float64 buffer", name);
        return -1;
    }
    return 0;
}

/* The plan header, or NULL with an exception set. */
static const int64_t *get_plan(PyObject *o, Py_buffer *pl) {
    if (PyObject_GetBuffer(o, pl, PyBUF_C_CONTIGUOUS) < 0) return NULL;
    if (pl->len < 12 * 8) {
        PyBuffer_Release(pl);
        PyErr_SetString(PyExc_ValueError, "plan too short");
        return NULL;
    }
    return (const int64_t *)pl->buf;
}

static int plan_torque(const int64_t *h, int64_t b, int64_t stride, const double *q, const double *qd,
                       const double *qdd, int rigid, double *tau, int64_t *bad_state, int64_t *bad_axis) {
    return csm_torque(b, h[0], stride, q, qd, qdd, (const double *)h[8], h[1], (const double *)h[2],
                      (const int64_t *)h[3], h[4],
                      (const int64_t *)h[5], (const int64_t *)h[6], (const uint64_t *)h[7], h[9], h[10],
                      (const double *)h[11], rigid, tau, bad_state, bad_axis);
}

/* Copy a one-dimensional contiguous float64 buffer of n finite values into dst; 0 when it is anything else. */
static int take_state(PyObject *o, int64_t n, double *dst) {
    if (!PyObject_CheckBuffer(o)) return 0;
    Py_buffer b;
    if (PyObject_GetBuffer(o, &b, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0) {
        PyErr_Clear();
        return 0;
    }
    int ok = is_f64(&b) && b.len == 8 * n && b.ndim == 1;
    if (ok) {
        memcpy(dst, b.buf, (size_t)(8 * n));
        for (int64_t i = 0; i < n && ok; i++) ok = isfinite(dst[i]);
    }
    PyBuffer_Release(&b);
    return ok;
}

static PyObject *result(int rc, int64_t bad_state, int64_t bad_axis) {
    if (rc == 0) Py_RETURN_NONE;
    if (rc == 2) return PyErr_NoMemory();
    return Py_BuildValue("(iLL)", rc, (long long)bad_state, (long long)bad_axis);
}

/* torque(plan, q, qd, qdd, tau, rigid) -> None, or (code, bad_state, bad_axis) */
static PyObject *py_torque(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 6) {
        PyErr_SetString(PyExc_TypeError, "torque(plan, q, qd, qdd, tau, rigid)");
        return NULL;
    }
    Py_buffer pl, q, qd, qdd, tau;
    const int64_t *h = get_plan(args[0], &pl);
    if (!h) return NULL;
    if (get_f64(args[1], &q, "q") < 0) goto fail0;
    if (get_f64(args[2], &qd, "qd") < 0) goto fail1;
    if (get_f64(args[3], &qdd, "qdd") < 0) goto fail2;
    if (get_f64(args[4], &tau, "tau") < 0) goto fail3;
    int rigid = PyObject_IsTrue(args[5]);
    int64_t n = h[0];
    if (n <= 0 || q.len != qd.len || q.len != qdd.len || q.len != tau.len || (q.len / 8) % n) {
        PyErr_SetString(PyExc_ValueError, "q, qd, qdd, tau must have the same size, a multiple of n");
        goto fail4;
    }
    int64_t b = (int64_t)(q.len / 8) / n, bad_state = 0, bad_axis = 0;
    int rc;
    Py_BEGIN_ALLOW_THREADS
    rc = plan_torque(h, b, n, q.buf, qd.buf, qdd.buf, rigid, tau.buf, &bad_state, &bad_axis);
    Py_END_ALLOW_THREADS
    PyBuffer_Release(&tau);
    PyBuffer_Release(&qdd);
    PyBuffer_Release(&qd);
    PyBuffer_Release(&q);
    PyBuffer_Release(&pl);
    return result(rc, bad_state, bad_axis);
fail4:
    PyBuffer_Release(&tau);
fail3:
    PyBuffer_Release(&qdd);
fail2:
    PyBuffer_Release(&qd);
fail1:
    PyBuffer_Release(&q);
fail0:
    PyBuffer_Release(&pl);
    return NULL;
}

/* torque_rows(plan, states, tau, rigid) -> None, or (code, bad_state, bad_axis); states (B, 3, n) */
static PyObject *py_torque_rows(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 4) {
        PyErr_SetString(PyExc_TypeError, "torque_rows(plan, states, tau, rigid)");
        return NULL;
    }
    Py_buffer pl, st, tau;
    const int64_t *h = get_plan(args[0], &pl);
    if (!h) return NULL;
    if (get_f64(args[1], &st, "states") < 0) {
        PyBuffer_Release(&pl);
        return NULL;
    }
    if (get_f64(args[2], &tau, "tau") < 0) {
        PyBuffer_Release(&st);
        PyBuffer_Release(&pl);
        return NULL;
    }
    int rigid = PyObject_IsTrue(args[3]);
    int64_t n = h[0], bad_state = 0, bad_axis = 0;
    int rc = -1;
    if (n <= 0 || (st.len / 8) % (3 * n) || tau.len * 3 != st.len) {
        PyErr_SetString(PyExc_ValueError, "states must be (B, 3, n) and tau (B, n)");
    } else {
        int64_t b = (int64_t)(st.len / 8) / (3 * n);
        const double *base = (const double *)st.buf;
        Py_BEGIN_ALLOW_THREADS
        rc = plan_torque(h, b, 3 * n, base, base + n, base + 2 * n, rigid, tau.buf, &bad_state, &bad_axis);
        Py_END_ALLOW_THREADS
    }
    PyBuffer_Release(&tau);
    PyBuffer_Release(&st);
    PyBuffer_Release(&pl);
    if (rc < 0) return NULL;
    return result(rc, bad_state, bad_axis);
}

/* torque_wire(plan, head, payload) -> bytes or None.
 * payload: a one-state binary torque query as it arrives (LEB128 count 3n, then 3n little-endian doubles).
 * Returns head (bytes) followed by tau as n little-endian doubles, or None when the payload is anything else,
 * not finite, or out of a table range: the caller's general path then names the problem. */
static PyObject *py_torque_wire(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 3 || !PyBytes_Check(args[1])) {
        PyErr_SetString(PyExc_TypeError, "torque_wire(plan, head: bytes, payload)");
        return NULL;
    }
    Py_buffer pl, raw;
    const int64_t *h = get_plan(args[0], &pl);
    if (!h) return NULL;
    if (PyObject_GetBuffer(args[2], &raw, PyBUF_C_CONTIGUOUS) < 0) {
        PyBuffer_Release(&pl);
        return NULL;
    }
    PyObject *res = NULL;
    int64_t n = h[0];
    const unsigned char *b = (const unsigned char *)raw.buf;
    if (n <= 0 || n > MAX_AXES || 3 * n >= 0x80 || raw.len != 1 + 24 * n || b[0] != 3 * n) goto none;
    double st[3 * MAX_AXES], tau[MAX_AXES];
    memcpy(st, b + 1, sizeof(double) * (size_t)(3 * n)); /* the doubles are unaligned in the payload */
    for (int64_t i = 0; i < 3 * n; i++)
        if (!isfinite(st[i])) goto none;
    int64_t bad_state = 0, bad_axis = 0;
    int rc = plan_torque(h, 1, 3 * n, st, st + n, st + 2 * n, 0, tau, &bad_state, &bad_axis);
    if (rc == 2) {
        res = PyErr_NoMemory();
        goto done;
    }
    if (rc) goto none;
    Py_ssize_t hl = PyBytes_GET_SIZE(args[1]), tl = (Py_ssize_t)(sizeof(double) * (size_t)n);
    res = PyBytes_FromStringAndSize(NULL, hl + tl);
    if (res) {
        memcpy(PyBytes_AS_STRING(res), PyBytes_AS_STRING(args[1]), (size_t)hl);
        memcpy(PyBytes_AS_STRING(res) + hl, tau, (size_t)tl);
    }
    goto done;
none:
    Py_INCREF(Py_None);
    res = Py_None;
done:
    PyBuffer_Release(&raw);
    PyBuffer_Release(&pl);
    return res;
}

/* pack_state(n, q[, qd[, qdd]]) -> bytes or None: a one-state binary query of k = 1..3 vectors (count kn,
 * then the vectors: q, qd, qdd for torque, q, qd, tau for accel, ...), when each argument is a
 * one-dimensional contiguous float64 buffer of n finite values; None otherwise, for the caller's general
 * path to convert or name the problem. */
static PyObject *py_pack_state(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs < 2 || nargs > 4) {
        PyErr_SetString(PyExc_TypeError, "pack_state(n, q[, qd[, qdd]])");
        return NULL;
    }
    long long n = PyLong_AsLongLong(args[0]);
    if (n == -1 && PyErr_Occurred()) return NULL;
    int k = (int)nargs - 1;
    if (n <= 0 || k * n >= 0x80) Py_RETURN_NONE;
    double st[3 * 42];
    for (int i = 0; i < k; i++)
        if (!take_state(args[1 + i], n, st + i * n)) Py_RETURN_NONE;
    char out[1 + 24 * 42];
    out[0] = (char)(k * n);
    memcpy(out + 1, st, (size_t)(8 * k * n));
    return PyBytes_FromStringAndSize(out, (Py_ssize_t)(1 + 8 * k * n));
}

/* reply_tau(body, head, n) -> bytearray of n doubles, or None: the tau of a one-state torque reply, when body
 * is bytes that are exactly head (the encoded checksum and count) followed by n doubles. */
static PyObject *py_reply_tau(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 3) {
        PyErr_SetString(PyExc_TypeError, "reply_tau(body, head, n)");
        return NULL;
    }
    long long n = PyLong_AsLongLong(args[2]);
    if (n == -1 && PyErr_Occurred()) return NULL;
    if (!PyBytes_Check(args[0]) || !PyBytes_Check(args[1]) || n <= 0) Py_RETURN_NONE;
    Py_ssize_t hl = PyBytes_GET_SIZE(args[1]);
    const char *b = PyBytes_AS_STRING(args[0]);
    if (PyBytes_GET_SIZE(args[0]) != hl + 8 * n || memcmp(b, PyBytes_AS_STRING(args[1]), (size_t)hl) != 0)
        Py_RETURN_NONE;
    for (long long i = 0; i < n; i++) { /* a NaN from any server is the general path's error to report */
        double x;
        memcpy(&x, b + hl + 8 * i, 8);
        if (!isfinite(x)) Py_RETURN_NONE;
    }
    return PyByteArray_FromStringAndSize(b + hl, (Py_ssize_t)(8 * n));
}

/* A finite double as JSON, exactly: 16 significant digits when they read back as x (so 0.1 stays 0.1), else
 * 17, which always do; ".0" is added to whole numbers so that they read back as floats. Returns the length
 * written (at most 26). */
static int json_double(char *out, double x) {
    int len = snprintf(out, 32, "%.16g", x);
    if (strtod(out, NULL) != x) len = snprintf(out, 32, "%.17g", x);
    if (!strpbrk(out, ".e")) {
        memcpy(out + len, ".0", 3);
        len += 2;
    }
    return len;
}

static char *json_row(char *o, const char *open, const unsigned char *src, int64_t n, const char *close) {
    o += sprintf(o, "%s", open);
    for (int64_t i = 0; i < n; i++) {
        double x;
        memcpy(&x, src + 8 * i, 8);
        if (i) *o++ = ',';
        o += json_double(o, x);
    }
    return o + sprintf(o, "%s", close);
}

/* torque_record(prefix, payload, reply, head, n, received_ns, replied_ns) -> bytes: the JSON record of a
 * one-state binary torque query (payload: count, q, qd, qdd) and its reply (head bytes, then tau), as the
 * recorder writes it. prefix is everything before the value of "request". The numbers are formatted with the
 * GIL released, so that the query threads are not held up by the recorder. */
static PyObject *py_torque_record(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 7 || !PyBytes_Check(args[0]) || !PyBytes_Check(args[1]) || !PyBytes_Check(args[2])) {
        PyErr_SetString(PyExc_TypeError, "torque_record(prefix: bytes, payload: bytes, reply: bytes, head, n, "
                                         "received_ns, replied_ns)");
        return NULL;
    }
    long long head = PyLong_AsLongLong(args[3]), n = PyLong_AsLongLong(args[4]);
    long long received = PyLong_AsLongLong(args[5]), replied = PyLong_AsLongLong(args[6]);
    if (PyErr_Occurred()) return NULL;
    const unsigned char *pay = (const unsigned char *)PyBytes_AS_STRING(args[1]);
    const unsigned char *rep = (const unsigned char *)PyBytes_AS_STRING(args[2]);
    if (n <= 0 || n > MAX_AXES || head < 0 || PyBytes_GET_SIZE(args[1]) != 1 + 24 * n ||
        PyBytes_GET_SIZE(args[2]) != head + 8 * n) {
        PyErr_SetString(PyExc_ValueError, "payload or reply is not one state of n joints");
        return NULL;
    }
    for (long long i = 0; i < 4 * n; i++) { /* JSON has no NaN or infinity: refuse rather than write one */
        double x;
        memcpy(&x, i < 3 * n ? pay + 1 + 8 * i : rep + head + 8 * (i - 3 * n), 8);
        if (!isfinite(x)) {
            PyErr_SetString(PyExc_ValueError, "a value of the record is not finite");
            return NULL;
        }
    }
    Py_ssize_t plen = PyBytes_GET_SIZE(args[0]);
    size_t cap = (size_t)plen + (size_t)n * 4 * 34 + 512;
    char *buf = (char *)malloc(cap);
    if (!buf) return PyErr_NoMemory();
    char *o = buf;
    memcpy(o, PyBytes_AS_STRING(args[0]), (size_t)plen);
    o += plen;
    Py_BEGIN_ALLOW_THREADS
    /* the record layout's flat arrays, each with its shape beside it */
    o = json_row(o, "{\"q\":[", pay + 1, n, "]");
    o += sprintf(o, ",\"q_shape\":[%lld],", n);
    o = json_row(o, "\"qd\":[", pay + 1 + 8 * n, n, "]");
    o += sprintf(o, ",\"qd_shape\":[%lld],", n);
    o = json_row(o, "\"qdd\":[", pay + 1 + 16 * n, n, "]");
    o += sprintf(o, ",\"qdd_shape\":[%lld],\"rigid\":false},", n);
    o = json_row(o, "\"reply\":{\"tau\":[", rep + head, n, "]");
    o += sprintf(o, ",\"tau_shape\":[%lld]},", n);
    o += sprintf(o, "\"received_ns\":%lld,\"replied_ns\":%lld,\"latency_us\":", received, replied);
    o += json_double(o, (double)(replied - received) / 1e3);
    *o++ = '}';
    Py_END_ALLOW_THREADS
    PyObject *res = PyBytes_FromStringAndSize(buf, (Py_ssize_t)(o - buf));
    free(buf);
    return res;
}

/* torque_one(plan, q, qd, qdd, rigid) -> bytearray of n doubles, or None when any argument is not a finite
 * float64 vector of n, or a position is outside an "error" axis: the caller's general path names it. */
static PyObject *py_torque_one(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 5) {
        PyErr_SetString(PyExc_TypeError, "torque_one(plan, q, qd, qdd, rigid)");
        return NULL;
    }
    Py_buffer pl;
    const int64_t *h = get_plan(args[0], &pl);
    if (!h) return NULL;
    int64_t n = h[0];
    double st[3 * MAX_AXES], tau[MAX_AXES];
    int ok = n > 0 && n <= MAX_AXES;
    for (int k = 0; k < 3 && ok; k++) ok = take_state(args[1 + k], n, st + k * n);
    int rc = 1;
    if (ok) {
        int64_t bad_state = 0, bad_axis = 0;
        rc = plan_torque(h, 1, n, st, st + n, st + 2 * n, PyObject_IsTrue(args[4]), tau, &bad_state, &bad_axis);
    }
    PyBuffer_Release(&pl);
    if (rc == 2) return PyErr_NoMemory();
    if (rc) Py_RETURN_NONE;
    return PyByteArray_FromStringAndSize((const char *)tau, (Py_ssize_t)(sizeof(double) * (size_t)n));
}

/* spd_solve(a, x) -> None, or the index of the first state whose matrix is not positive definite.
 * a: (B, n, n) float64, x: (B, n) float64, right-hand sides on entry, solutions on return. */
static PyObject *py_spd_solve(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 2) {
        PyErr_SetString(PyExc_TypeError, "spd_solve(a, x)");
        return NULL;
    }
    Py_buffer a, x;
    if (get_f64(args[0], &a, "a") < 0) return NULL;
    if (get_f64(args[1], &x, "x") < 0) {
        PyBuffer_Release(&a);
        return NULL;
    }
    PyObject *res = NULL;
    if (x.readonly || x.ndim != 2 || a.ndim != 3 || a.shape[0] != x.shape[0] || a.shape[1] != x.shape[1] ||
        a.shape[2] != x.shape[1]) {
        PyErr_SetString(PyExc_ValueError, "spd_solve: expected a (B, n, n) and a writable x (B, n)");
        goto done;
    }
    int64_t b = x.shape[0], n = x.shape[1], bad = -1;
    double *work = (double *)malloc(sizeof(double) * (size_t)(n * n > 0 ? n * n : 1));
    if (!work) {
        res = PyErr_NoMemory();
        goto done;
    }
    Py_BEGIN_ALLOW_THREADS
    for (int64_t s = 0; s < b; s++) {
        if (csm_spd_solve(n, (const double *)a.buf + s * n * n, (double *)x.buf + s * n, work)) {
            bad = s;
            break;
        }
    }
    Py_END_ALLOW_THREADS
    free(work);
    if (bad >= 0) {
        res = PyLong_FromLongLong((long long)bad);
    } else {
        Py_INCREF(Py_None);
        res = Py_None;
    }
done:
    PyBuffer_Release(&x);
    PyBuffer_Release(&a);
    return res;
}

/* packed(plan, q, out) -> None, or (code, bad_state, bad_axis) */
static PyObject *py_packed(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 3) {
        PyErr_SetString(PyExc_TypeError, "packed(plan, q, out)");
        return NULL;
    }
    Py_buffer pl, q, out;
    const int64_t *h = get_plan(args[0], &pl);
    if (!h) return NULL;
    if (get_f64(args[1], &q, "q") < 0) {
        PyBuffer_Release(&pl);
        return NULL;
    }
    if (get_f64(args[2], &out, "out") < 0) {
        PyBuffer_Release(&q);
        PyBuffer_Release(&pl);
        return NULL;
    }
    int64_t n = h[0], tri = n * (n + 1) / 2, width = n + tri + n * tri;
    int64_t b = n > 0 ? (int64_t)(q.len / 8) / n : 0, bad_state = 0, bad_axis = 0;
    int rc = 0;
    if (n <= 0 || (q.len / 8) % n || out.len / 8 != b * width) {
        PyErr_SetString(PyExc_ValueError, "q must be (B, n) and out (B, width)");
        rc = -1;
    } else {
        Py_BEGIN_ALLOW_THREADS
        rc = csm_packed(b, n, q.buf, (const double *)h[8], h[1], (const double *)h[2], (const int64_t *)h[3], h[4],
                        (const int64_t *)h[5], (const int64_t *)h[6], (const uint64_t *)h[7], h[9], h[10],
                        out.buf, width, &bad_state, &bad_axis);
        Py_END_ALLOW_THREADS
    }
    PyBuffer_Release(&out);
    PyBuffer_Release(&q);
    PyBuffer_Release(&pl);
    if (rc < 0) return NULL;
    return result(rc, bad_state, bad_axis);
}

/* One state's packed coefficients [G, triu(J), triu(C_1..C_n)] as full G (n), J (n x n) and C (n x n x n),
 * written with memcpy so that the destinations may be unaligned (a reply's bytes). */
static void expand_row(const double *pr, int64_t n, char *g, char *j, char *c) {
    int64_t tri = n * (n + 1) / 2;
    memcpy(g, pr, sizeof(double) * (size_t)n);
    const double *jp = pr + n, *cp = pr + n + tri;
    int64_t p = 0;
    for (int64_t a = 0; a < n; a++)
        for (int64_t b = a; b < n; b++, p++) {
            memcpy(j + 8 * (a * n + b), jp + p, 8);
            memcpy(j + 8 * (b * n + a), jp + p, 8);
        }
    for (int64_t i = 0; i < n; i++) {
        const double *ci = cp + i * tri;
        char *co = c + 8 * i * n * n;
        p = 0;
        for (int64_t a = 0; a < n; a++)
            for (int64_t b = a; b < n; b++, p++) {
                memcpy(co + 8 * (a * n + b), ci + p, 8);
                memcpy(co + 8 * (b * n + a), ci + p, 8);
            }
    }
}

static char *put_leb128(char *o, uint64_t v) {
    do {
        unsigned char byte = v & 0x7F;
        v >>= 7;
        *o++ = (char)(v ? byte | 0x80 : byte);
    } while (v);
    return o;
}

static size_t leb128_size(uint64_t v) {
    size_t k = 1;
    while (v >>= 7) k++;
    return k;
}

/* expand(packed, G, J, C) -> None: packed (B, width) into G (B, n), J (B, n, n), C (B, n, n, n). */
static PyObject *py_expand(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 4) {
        PyErr_SetString(PyExc_TypeError, "expand(packed, G, J, C)");
        return NULL;
    }
    Py_buffer b[4];
    int got = 0;
    for (; got < 4; got++) {
        int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (got ? PyBUF_WRITABLE : 0);
        if (PyObject_GetBuffer(args[got], &b[got], flags) < 0) break;
        if (!is_f64(&b[got])) {
            PyBuffer_Release(&b[got]);
            PyErr_SetString(PyExc_TypeError, "expand takes C-contiguous float64 buffers");
            break;
        }
    }
    PyObject *res = NULL;
    if (got == 4) {
        int64_t gl = b[1].len / 8;
        /* n from the sizes: G has B n values, the packed rows B (n + n(n+1)/2 (n+1)) */
        int64_t n = 0, rows = 0;
        for (int64_t m = 1; m <= 4096 && !n; m++) {
            int64_t w = m + m * (m + 1) / 2 * (m + 1);
            if (gl % m == 0 && b[0].len / 8 == gl / m * w && b[2].len / 8 == gl * m && b[3].len / 8 == gl * m * m) {
                n = m;
                rows = gl / m;
            }
        }
        if (!n) {
            PyErr_SetString(PyExc_ValueError, "expand: sizes are not (B, width), (B, n), (B, n, n), (B, n, n, n)");
        } else {
            int64_t width = n + n * (n + 1) / 2 * (n + 1);
            Py_BEGIN_ALLOW_THREADS
            for (int64_t r = 0; r < rows; r++)
                expand_row((const double *)b[0].buf + r * width, n, (char *)b[1].buf + 8 * r * n,
                           (char *)b[2].buf + 8 * r * n * n, (char *)b[3].buf + 8 * r * n * n * n);
            Py_END_ALLOW_THREADS
            Py_INCREF(Py_None);
            res = Py_None;
        }
    }
    for (int k = 0; k < got; k++) PyBuffer_Release(&b[k]);
    return res;
}

/* terms_reply(plan, head, q) -> bytes, or (code, bad_state, bad_axis): the binary terms reply of states q
 * (B, n): head (the encoded checksum), then G, J, C and drives as float64 sequences, evaluated and written
 * with the GIL released. */
static PyObject *py_terms_reply(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 3 || !PyBytes_Check(args[1])) {
        PyErr_SetString(PyExc_TypeError, "terms_reply(plan, head: bytes, q)");
        return NULL;
    }
    Py_buffer pl, q;
    const int64_t *h = get_plan(args[0], &pl);
    if (!h) return NULL;
    if (get_f64(args[2], &q, "q") < 0) {
        PyBuffer_Release(&pl);
        return NULL;
    }
    int64_t n = h[0], tri = n * (n + 1) / 2, width = n + tri + n * tri;
    PyObject *res = NULL;
    if (n <= 0 || q.len == 0 || (q.len / 8) % n) {
        PyErr_SetString(PyExc_ValueError, "q must be (B, n)");
        goto done;
    }
    int64_t b = (int64_t)(q.len / 8) / n, bad_state = 0, bad_axis = 0;
    uint64_t counts[4] = {(uint64_t)(n * b), (uint64_t)(n * n * b), (uint64_t)(n * n * n * b), (uint64_t)(4 * n)};
    Py_ssize_t hl = PyBytes_GET_SIZE(args[1]);
    size_t size = (size_t)hl;
    for (int k = 0; k < 4; k++) size += leb128_size(counts[k]) + 8 * counts[k];
    res = PyBytes_FromStringAndSize(NULL, (Py_ssize_t)size);
    double *pk = (double *)malloc(sizeof(double) * (size_t)(BLOCK * width));
    if (!res || !pk) {
        Py_XDECREF(res);
        free(pk);
        res = PyErr_NoMemory();
        goto done;
    }
    char *o = PyBytes_AS_STRING(res);
    memcpy(o, PyBytes_AS_STRING(args[1]), (size_t)hl);
    int rc = 0;
    Py_BEGIN_ALLOW_THREADS
    char *g = o + hl, *j, *c;
    g = put_leb128(g, counts[0]);
    j = put_leb128(g + 8 * counts[0], counts[1]);
    c = put_leb128(j + 8 * counts[1], counts[2]);
    char *d = put_leb128(c + 8 * counts[2], counts[3]);
    memcpy(d, (const double *)h[11], sizeof(double) * (size_t)(4 * n));
    for (int64_t s0 = 0; s0 < b && rc == 0; s0 += BLOCK) {
        int64_t m = b - s0 < BLOCK ? b - s0 : BLOCK;
        rc = csm_packed(m, n, (const double *)q.buf + s0 * n, (const double *)h[8], h[1], (const double *)h[2],
                        (const int64_t *)h[3], h[4], (const int64_t *)h[5], (const int64_t *)h[6],
                        (const uint64_t *)h[7], h[9], h[10], pk, width, &bad_state, &bad_axis);
        if (rc) {
            bad_state += s0;
            break;
        }
        for (int64_t r = 0; r < m; r++) {
            int64_t s = s0 + r;
            expand_row(pk + r * width, n, g + 8 * s * n, j + 8 * s * n * n, c + 8 * s * n * n * n);
        }
    }
    Py_END_ALLOW_THREADS
    free(pk);
    if (rc) {
        Py_DECREF(res);
        res = rc == 2 ? PyErr_NoMemory() : Py_BuildValue("(iLL)", rc, (long long)bad_state, (long long)bad_axis);
    }
done:
    PyBuffer_Release(&q);
    PyBuffer_Release(&pl);
    return res;
}

/* json_array(buffer) -> bytes: a float64 buffer (C-contiguous, any shape, possibly unaligned) as nested JSON
 * lists, each number exact (see json_double), formatted with the GIL released; ValueError for NaN or
 * infinity, which JSON does not have. */
static PyObject *py_json_array(PyObject *self, PyObject *arg) {
    (void)self;
    Py_buffer b;
    if (PyObject_GetBuffer(arg, &b, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | PyBUF_ND) < 0) return NULL;
    if (!is_f64(&b) || b.ndim > 32) {
        PyBuffer_Release(&b);
        PyErr_SetString(PyExc_TypeError, "json_array takes a C-contiguous float64 buffer of at most 32 dimensions");
        return NULL;
    }
    int nd = b.ndim;
    int64_t total = (int64_t)(b.len / 8), block[33];
    block[nd] = 1;
    for (int k = nd - 1; k >= 0; k--) block[k] = block[k + 1] * (int64_t)b.shape[k];
    if (total == 0) {
        PyBuffer_Release(&b);
        PyErr_SetString(PyExc_ValueError, "json_array takes a non-empty buffer");
        return NULL;
    }
    size_t cap = (size_t)total * 28 + 4 * (size_t)nd + 64;
    for (int k = 0; k < nd; k++) cap += 2 * (size_t)(total / block[k + 1]);
    /* formatted straight into the result, whose pages are first touched with the GIL released, then shrunk */
    PyObject *res = PyBytes_FromStringAndSize(NULL, (Py_ssize_t)cap);
    if (!res) {
        PyBuffer_Release(&b);
        return NULL;
    }
    char *out = PyBytes_AS_STRING(res), *o = out;
    int finite = 1;
    const unsigned char *src = (const unsigned char *)b.buf;
    Py_BEGIN_ALLOW_THREADS
    for (int64_t i = 0; i < total && finite; i++) {
        for (int k = 0; k < nd; k++)
            if (i % block[k] == 0) *o++ = '[';
        double x;
        memcpy(&x, src + 8 * i, 8);
        if (!isfinite(x)) {
            finite = 0;
            break;
        }
        o += json_double(o, x);
        for (int k = nd - 1; k >= 0; k--)
            if ((i + 1) % block[k] == 0) *o++ = ']';
        if (i + 1 < total) *o++ = ',';
    }
    Py_END_ALLOW_THREADS
    PyBuffer_Release(&b);
    if (!finite) {
        Py_DECREF(res);
        PyErr_SetString(PyExc_ValueError, "Out of range float values are not JSON compliant");
        return NULL;
    }
    if (_PyBytes_Resize(&res, (Py_ssize_t)(o - out)) < 0) return NULL;
    return res;
}

static PyMethodDef methods[] = {
    {"expand", (PyCFunction)(void (*)(void))py_expand, METH_FASTCALL, "expand(packed, G, J, C)"},
    {"terms_reply", (PyCFunction)(void (*)(void))py_terms_reply, METH_FASTCALL, "terms_reply(plan, head, q)"},
    {"json_array", (PyCFunction)py_json_array, METH_O, "json_array(buffer)"},
    {"torque", (PyCFunction)(void (*)(void))py_torque, METH_FASTCALL, "torque(plan, q, qd, qdd, tau, rigid)"},
    {"packed", (PyCFunction)(void (*)(void))py_packed, METH_FASTCALL, "packed(plan, q, out)"},
    {"torque_wire", (PyCFunction)(void (*)(void))py_torque_wire, METH_FASTCALL, "torque_wire(plan, head, payload)"},
    {"pack_state", (PyCFunction)(void (*)(void))py_pack_state, METH_FASTCALL, "pack_state(n, q[, qd[, qdd]])"},
    {"torque_record", (PyCFunction)(void (*)(void))py_torque_record, METH_FASTCALL,
     "torque_record(prefix, payload, reply, head, n, received_ns, replied_ns)"},
    {"reply_tau", (PyCFunction)(void (*)(void))py_reply_tau, METH_FASTCALL, "reply_tau(body, head, n)"},
    {"spd_solve", (PyCFunction)(void (*)(void))py_spd_solve, METH_FASTCALL, "spd_solve(a, x)"},
    {"torque_one", (PyCFunction)(void (*)(void))py_torque_one, METH_FASTCALL, "torque_one(plan, q, qd, qdd, rigid)"},
    {"torque_rows", (PyCFunction)(void (*)(void))py_torque_rows, METH_FASTCALL,
     "torque_rows(plan, states, tau, rigid)"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_kernel", "Compiled csm table evaluation.", -1,
                                    methods, NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit__kernel(void) { return PyModule_Create(&module); }
