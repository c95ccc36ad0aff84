/* Segmented tables, pure C: validation and the interpreter of the pass over segments (csm_segments.h). */
#include "csm_segments.h"

#include <math.h>
#include <stddef.h>
#include <string.h>

#define MAX_W (6 + CSM_SEG_MAX_M)
#define MAX_TRI (MAX_W * (MAX_W + 1) / 2)
#define MAX_TIP (12 + 6 * CSM_SEG_MAX_M)

const char *csm_seg_strerror(int code) {
  switch (code) {
    case CSM_SEG_OK: return "ok";
    case CSM_SEG_ENULL: return "a required array or the table is null";
    case CSM_SEG_ECOUNT: return "joint count, segment count or a segment's joint count out of range";
    case CSM_SEG_ECOVER: return "segments do not cover the joints in order";
    case CSM_SEG_EAXIS: return "an axis of unknown kind, bad point count, non-finite lower or scale not > 0";
    case CSM_SEG_EWIDTH: return "a block's width is wrong for its segment, or a block present where not allowed";
    case CSM_SEG_ESOURCE: return "a sign not -1, 0 or 1, or a source outside the stored entries";
    case CSM_SEG_EGROUP: return "a group's axis, entry, row or coefficient count out of range";
    case CSM_SEG_EJOINT: return "a group's joint outside its segment or repeated";
    case CSM_SEG_EENTRY: return "a group's entry outside the stored entries";
    case CSM_SEG_EDIGIT: return "a digit outside its axis's basis";
    case CSM_SEG_ECOLPTR: return "colptr does not start at 0, decreases, or does not end at nnz";
    case CSM_SEG_EROWIDX: return "a rowidx outside the group's rows";
    case CSM_SEG_ENONFINITE: return "a coefficient, the base rotation or the gravity vector is not finite";
    case CSM_SEG_ESTATE: return "a state or gravity vector is not finite";
    default: return "unknown error code";
  }
}

static int fail(csm_seg_where *w, int code, int32_t seg, int32_t blk, int32_t grp, int32_t idx) {
  if (w) {
    w->segment = seg;
    w->block = blk;
    w->group = grp;
    w->index = idx;
  }
  return code;
}

static int check_block(const csm_seg_table *t, const csm_seg_segment *sg, int32_t s, int32_t bi,
                       const csm_seg_block *b, csm_seg_where *where) {
  if (b->width == 0) {
    if (b->stored != 0 || b->n_groups != 0) return fail(where, CSM_SEG_EWIDTH, s, bi, -1, -1);
    return CSM_SEG_OK;
  }
  if (b->stored < 0 || b->stored > b->width || b->n_groups < 0) return fail(where, CSM_SEG_ECOUNT, s, bi, -1, -1);
  if (!b->source || !b->sign || (b->n_groups > 0 && !b->groups)) return fail(where, CSM_SEG_ENULL, s, bi, -1, -1);
  for (int32_t e = 0; e < b->width; e++) {
    if (b->sign[e] < -1 || b->sign[e] > 1) return fail(where, CSM_SEG_ESOURCE, s, bi, -1, e);
    if (b->sign[e] != 0 && (b->source[e] < 0 || b->source[e] >= b->stored))
      return fail(where, CSM_SEG_ESOURCE, s, bi, -1, e);
  }
  for (int32_t g = 0; g < b->n_groups; g++) {
    const csm_seg_group *gr = &b->groups[g];
    if (gr->d < 0 || gr->d > sg->m || gr->n_entries < 0 || gr->n_entries > b->stored || gr->n_rows < 1 ||
        gr->n_rows > CSM_SEG_MAX_ROWS || gr->nnz < 0)
      return fail(where, CSM_SEG_EGROUP, s, bi, g, -1);
    if ((gr->d > 0 && (!gr->joints || !gr->digits)) || !gr->colptr || (gr->n_entries > 0 && !gr->entries) ||
        (gr->nnz > 0 && (!gr->rowidx || !gr->vals)))
      return fail(where, CSM_SEG_ENULL, s, bi, g, -1);
    for (int32_t c = 0; c < gr->d; c++) {
      int32_t j = gr->joints[c];
      if (j < sg->first || j >= sg->first + sg->m) return fail(where, CSM_SEG_EJOINT, s, bi, g, c);
      for (int32_t k = 0; k < c; k++)
        if (gr->joints[k] == j) return fail(where, CSM_SEG_EJOINT, s, bi, g, c);
    }
    for (int32_t i = 0; i < gr->n_entries; i++)
      if (gr->entries[i] < 0 || gr->entries[i] >= b->stored) return fail(where, CSM_SEG_EENTRY, s, bi, g, i);
    for (int32_t r = 0; r < gr->n_rows; r++)
      for (int32_t c = 0; c < gr->d; c++) {
        int32_t dg = gr->digits[r * gr->d + c];
        if (dg < 0 || dg >= t->axis_points[gr->joints[c]])
          return fail(where, CSM_SEG_EDIGIT, s, bi, g, r * gr->d + c);
      }
    if (gr->colptr[0] != 0) return fail(where, CSM_SEG_ECOLPTR, s, bi, g, 0);
    for (int32_t i = 0; i < gr->n_entries; i++)
      if (gr->colptr[i + 1] < gr->colptr[i]) return fail(where, CSM_SEG_ECOLPTR, s, bi, g, i + 1);
    if (gr->colptr[gr->n_entries] != gr->nnz) return fail(where, CSM_SEG_ECOLPTR, s, bi, g, gr->n_entries);
    for (int32_t k = 0; k < gr->nnz; k++) {
      if (gr->rowidx[k] < 0 || gr->rowidx[k] >= gr->n_rows) return fail(where, CSM_SEG_EROWIDX, s, bi, g, k);
      if (!isfinite(gr->vals[k])) return fail(where, CSM_SEG_ENONFINITE, s, bi, g, k);
    }
  }
  return CSM_SEG_OK;
}

int csm_seg_validate(const csm_seg_table *t, csm_seg_where *where) {
  if (where) where->segment = where->block = where->group = where->index = -1;
  if (!t) return fail(where, CSM_SEG_ENULL, -1, -1, -1, -1);
  if (t->n < 1 || t->n > CSM_SEG_MAX_JOINTS || t->n_segments < 1 || t->n_segments > t->n)
    return fail(where, CSM_SEG_ECOUNT, -1, -1, -1, -1);
  if (!t->axis_kind || !t->axis_points || !t->axis_lower || !t->axis_scale || !t->segments)
    return fail(where, CSM_SEG_ENULL, -1, -1, -1, -1);
  for (int32_t j = 0; j < t->n; j++) {
    int32_t k = t->axis_kind[j], p = t->axis_points[j];
    if (k < 0 || k > 2 || p < 1 || p > CSM_SEG_MAX_POINTS || (k == 0 && p % 2 == 0))
      return fail(where, CSM_SEG_EAXIS, -1, -1, -1, j);
    if (k != 0 && (!isfinite(t->axis_lower[j]) || !isfinite(t->axis_scale[j]) || !(t->axis_scale[j] > 0)))
      return fail(where, CSM_SEG_EAXIS, -1, -1, -1, j);
  }
  for (int i = 0; i < 9; i++)
    if (!isfinite(t->base_rotation[i])) return fail(where, CSM_SEG_ENONFINITE, -1, -1, -1, i);
  for (int i = 0; i < 3; i++)
    if (!isfinite(t->gravity[i])) return fail(where, CSM_SEG_ENONFINITE, -1, -1, -1, 9 + i);
  int32_t next = 0;
  for (int32_t s = 0; s < t->n_segments; s++) {
    const csm_seg_segment *sg = &t->segments[s];
    if (sg->m < 1 || sg->m > CSM_SEG_MAX_M) return fail(where, CSM_SEG_ECOUNT, s, -1, -1, -1);
    if (sg->first != next || sg->first + sg->m > t->n) return fail(where, CSM_SEG_ECOVER, s, -1, -1, -1);
    next += sg->m;
    const int32_t w = 6 + sg->m;
    const int last = s == t->n_segments - 1;
    if (sg->mass.width != w * (w + 1) / 2) return fail(where, CSM_SEG_EWIDTH, s, 0, -1, -1);
    if (sg->tip.width != (last ? 0 : 12 + 6 * sg->m)) return fail(where, CSM_SEG_EWIDTH, s, 1, -1, -1);
    if (sg->coupling.width != 0 && (s != 0 || sg->coupling.width != 3 * sg->m))
      return fail(where, CSM_SEG_EWIDTH, s, 2, -1, -1);
    const csm_seg_block *blocks[3] = {&sg->mass, &sg->tip, &sg->coupling};
    for (int32_t bi = 0; bi < 3; bi++) {
      int err = check_block(t, sg, s, bi, blocks[bi], where);
      if (err) return err;
    }
  }
  if (next != t->n) return fail(where, CSM_SEG_ECOVER, t->n_segments - 1, -1, -1, -1);
  return CSM_SEG_OK;
}

/* ---- evaluation ---- */

typedef struct {
  double b[CSM_SEG_MAX_JOINTS][CSM_SEG_MAX_POINTS];
  double db[CSM_SEG_MAX_JOINTS][CSM_SEG_MAX_POINTS];
} basis_t;

static void basis(const csm_seg_table *t, const double *q, basis_t *bs) {
  for (int32_t j = 0; j < t->n; j++) {
    const int32_t p = t->axis_points[j];
    double *b = bs->b[j], *db = bs->db[j];
    b[0] = 1.0;
    db[0] = 0.0;
    if (t->axis_kind[j] == 0) {
      if (p < 3) continue;
      const double c1 = cos(q[j]), s1 = sin(q[j]);
      double c = c1, s = s1;
      for (int32_t k = 1; 2 * k < p; k++) {
        b[2 * k - 1] = c;
        b[2 * k] = s;
        db[2 * k - 1] = -k * s;
        db[2 * k] = k * c;
        const double cn = c * c1 - s * s1, sn = s * c1 + c * s1;
        c = cn;
        s = sn;
      }
    } else {
      const double scale = t->axis_scale[j], lower = t->axis_lower[j];
      double x = q[j];
      if (t->axis_kind[j] == 1) {
        const double upper = lower + (p - 1) / scale;
        if (x < lower) x = lower;
        if (x > upper) x = upper;
      }
      const double tt = (x - lower) * scale;
      for (int32_t k = 1; k < p; k++) {
        b[k] = b[k - 1] * tt;
        db[k] = k * b[k - 1] * scale;
      }
    }
  }
}

/* A block's stored values u (stored) at the state's basis. */
static void block_values(const csm_seg_block *blk, const basis_t *bs, double *u) {
  double rows[CSM_SEG_MAX_ROWS];
  for (int32_t i = 0; i < blk->stored; i++) u[i] = 0.0;
  for (int32_t g = 0; g < blk->n_groups; g++) {
    const csm_seg_group *gr = &blk->groups[g];
    const int32_t d = gr->d;
    for (int32_t r = 0; r < gr->n_rows; r++) {
      double prod = 1.0;
      const int32_t *dg = gr->digits + (ptrdiff_t)r * d;
      for (int32_t c = 0; c < d; c++) prod *= bs->b[gr->joints[c]][dg[c]];
      rows[r] = prod;
    }
    for (int32_t i = 0; i < gr->n_entries; i++) {
      double acc = 0.0;
      for (int32_t k = gr->colptr[i]; k < gr->colptr[i + 1]; k++) acc += gr->vals[k] * rows[gr->rowidx[k]];
      u[gr->entries[i]] += acc;
    }
  }
}

/* The mass block's stored values u, their derivative along qd (ud), and the gradient of sum_u W_u u(q) along
 * the segment's joints (grad, m; the weights W per stored value). */
static void mass_values(const csm_seg_segment *sg, const basis_t *bs, const double *qd, const double *W,
                        double *u, double *ud, double *grad) {
  const csm_seg_block *blk = &sg->mass;
  double rows[CSM_SEG_MAX_ROWS], drows[CSM_SEG_MAX_ROWS], srows[CSM_SEG_MAX_ROWS];
  double dp[CSM_SEG_MAX_ROWS][CSM_SEG_MAX_M];
  for (int32_t i = 0; i < blk->stored; i++) u[i] = ud[i] = 0.0;
  for (int32_t c = 0; c < sg->m; c++) grad[c] = 0.0;
  for (int32_t g = 0; g < blk->n_groups; g++) {
    const csm_seg_group *gr = &blk->groups[g];
    const int32_t d = gr->d;
    double qdl[CSM_SEG_MAX_M];
    const double *bj[CSM_SEG_MAX_M], *dbj[CSM_SEG_MAX_M];
    for (int32_t c = 0; c < d; c++) {
      qdl[c] = qd[gr->joints[c] - sg->first];
      bj[c] = bs->b[gr->joints[c]];
      dbj[c] = bs->db[gr->joints[c]];
    }
    if (d == 1) { /* the common small cases unrolled */
      const double q0 = qdl[0], *b0 = bj[0], *d0 = dbj[0];
      for (int32_t r = 0; r < gr->n_rows; r++) {
        const int32_t k0 = gr->digits[r];
        rows[r] = b0[k0];
        dp[r][0] = d0[k0];
        drows[r] = q0 * d0[k0];
        srows[r] = 0.0;
      }
    } else if (d == 2) {
      const double q0 = qdl[0], q1 = qdl[1], *b0 = bj[0], *b1 = bj[1], *d0 = dbj[0], *d1 = dbj[1];
      for (int32_t r = 0; r < gr->n_rows; r++) {
        const int32_t k0 = gr->digits[2 * r], k1 = gr->digits[2 * r + 1];
        const double x0 = d0[k0] * b1[k1], x1 = b0[k0] * d1[k1];
        rows[r] = b0[k0] * b1[k1];
        dp[r][0] = x0;
        dp[r][1] = x1;
        drows[r] = q0 * x0 + q1 * x1;
        srows[r] = 0.0;
      }
    } else {
      for (int32_t r = 0; r < gr->n_rows; r++) {
        const int32_t *dg = gr->digits + (ptrdiff_t)r * d;
        double f[CSM_SEG_MAX_M], pre[CSM_SEG_MAX_M + 1];
        pre[0] = 1.0;
        for (int32_t c = 0; c < d; c++) {
          f[c] = bj[c][dg[c]];
          pre[c + 1] = pre[c] * f[c];
        }
        rows[r] = pre[d];
        double suf = 1.0, dsum = 0.0;
        for (int32_t c = d - 1; c >= 0; c--) {
          const double v = pre[c] * suf * dbj[c][dg[c]];
          dp[r][c] = v;
          dsum += qdl[c] * v;
          suf *= f[c];
        }
        drows[r] = dsum;
        srows[r] = 0.0;
      }
    }
    for (int32_t i = 0; i < gr->n_entries; i++) {
      const int32_t e = gr->entries[i];
      const double we = W[e];
      double acc = 0.0, dacc = 0.0;
      for (int32_t k = gr->colptr[i]; k < gr->colptr[i + 1]; k++) {
        const double v = gr->vals[k];
        const int32_t r = gr->rowidx[k];
        acc += v * rows[r];
        dacc += v * drows[r];
        srows[r] += v * we;
      }
      u[e] += acc;
      ud[e] += dacc;
    }
    for (int32_t c = 0; c < d; c++) {
      double acc = 0.0;
      for (int32_t r = 0; r < gr->n_rows; r++) acc += srows[r] * dp[r][c];
      grad[gr->joints[c] - sg->first] += acc;
    }
  }
}

static void mcross(const double *v, const double *m, double *o) {
  o[0] = v[4] * m[2] - v[5] * m[1] + v[1] * m[5] - v[2] * m[4];
  o[1] = v[5] * m[0] - v[3] * m[2] + v[2] * m[3] - v[0] * m[5];
  o[2] = v[3] * m[1] - v[4] * m[0] + v[0] * m[4] - v[1] * m[3];
  o[3] = v[4] * m[5] - v[5] * m[4];
  o[4] = v[5] * m[3] - v[3] * m[5];
  o[5] = v[3] * m[4] - v[4] * m[3];
}

static void fcross(const double *v, const double *f, double *o) {
  o[0] = v[4] * f[2] - v[5] * f[1];
  o[1] = v[5] * f[0] - v[3] * f[2];
  o[2] = v[3] * f[1] - v[4] * f[0];
  o[3] = v[4] * f[5] - v[5] * f[4] + v[1] * f[2] - v[2] * f[1];
  o[4] = v[5] * f[3] - v[3] * f[5] + v[2] * f[0] - v[0] * f[2];
  o[5] = v[3] * f[4] - v[4] * f[3] + v[0] * f[1] - v[1] * f[0];
}

/* a motion in the parent frame expressed in the child frame at (R, p) */
static void to_child(const double *R, const double *p, const double *m, double *o) {
  const double l[3] = {m[0] - (p[1] * m[5] - p[2] * m[4]), m[1] - (p[2] * m[3] - p[0] * m[5]),
                       m[2] - (p[0] * m[4] - p[1] * m[3])};
  for (int i = 0; i < 3; i++) {
    o[i] = R[i] * l[0] + R[3 + i] * l[1] + R[6 + i] * l[2];
    o[3 + i] = R[i] * m[3] + R[3 + i] * m[4] + R[6 + i] * m[5];
  }
}

/* a force in the child frame at (R, p) expressed in the parent frame (X^T f) */
static void to_parent(const double *R, const double *p, const double *f, double *o) {
  for (int i = 0; i < 3; i++) {
    o[i] = R[3 * i] * f[0] + R[3 * i + 1] * f[1] + R[3 * i + 2] * f[2];
    o[3 + i] = R[3 * i] * f[3] + R[3 * i + 1] * f[4] + R[3 * i + 2] * f[5];
  }
  o[3] += p[1] * o[2] - p[2] * o[1];
  o[4] += p[2] * o[0] - p[0] * o[2];
  o[5] += p[0] * o[1] - p[1] * o[0];
}

/* a block's entries (width) from its stored values */
static void expand(const csm_seg_block *blk, const double *u, double *out) {
  for (int32_t e = 0; e < blk->width; e++) {
    const int32_t s = blk->sign[e];
    out[e] = s == 0 ? 0.0 : (s > 0 ? u[blk->source[e]] : -u[blk->source[e]]);
  }
}

static void one_state(const csm_seg_table *t, const double *q, const double *qd, const double *qdd,
                      const double *g, double *tau) {
  basis_t bs;
  basis(t, q, &bs);
  double v[CSM_SEG_MAX_JOINTS + 1][6], a[CSM_SEG_MAX_JOINTS + 1][6];
  double tip[CSM_SEG_MAX_JOINTS][MAX_TIP];
  double u[MAX_TIP > MAX_TRI ? MAX_TIP : MAX_TRI];
  const double *R0 = t->base_rotation;
  for (int i = 0; i < 6; i++) v[0][i] = a[0][i] = 0.0;
  for (int i = 0; i < 3; i++) a[0][i] = -(R0[i] * g[0] + R0[3 + i] * g[1] + R0[6 + i] * g[2]);
  /* forward */
  for (int32_t s = 0; s + 1 < t->n_segments; s++) {
    const csm_seg_segment *sg = &t->segments[s];
    const int32_t m = sg->m;
    const double *sqd = qd + sg->first, *sqdd = qdd + sg->first;
    block_values(&sg->tip, &bs, u);
    expand(&sg->tip, u, tip[s]);
    const double *R = tip[s], *p = tip[s] + 9, *K = tip[s] + 12;
    double w[6] = {0}, jd[6] = {0}, col[6], tmp[6];
    for (int32_t c = 0; c < m; c++) {
      for (int r = 0; r < 6; r++) col[r] = K[r * m + c] * sqd[c];
      mcross(w, col, tmp);
      for (int r = 0; r < 6; r++) {
        jd[r] += tmp[r];
        w[r] += col[r];
      }
    }
    to_child(R, p, v[s], tmp);
    for (int r = 0; r < 6; r++) v[s + 1][r] = tmp[r] + w[r];
    to_child(R, p, a[s], tmp);
    mcross(v[s + 1], w, col);
    for (int r = 0; r < 6; r++) {
      double kq = 0.0;
      for (int32_t c = 0; c < m; c++) kq += K[r * m + c] * sqdd[c];
      a[s + 1][r] = tmp[r] + kq + jd[r] + col[r];
    }
  }
  /* backward */
  double f[6] = {0};
  for (int32_t s = t->n_segments - 1; s >= 0; s--) {
    const csm_seg_segment *sg = &t->segments[s];
    const int32_t m = sg->m, w = 6 + m;
    const double *sqd = qd + sg->first, *sqdd = qdd + sg->first;
    double nu[MAX_W], nud[MAX_W], W[MAX_TRI], ud[MAX_TRI], grad[CSM_SEG_MAX_M];
    double M[MAX_W][MAX_W], Md[MAX_W][MAX_W], out[MAX_W];
    for (int i = 0; i < 6; i++) {
      nu[i] = v[s][i];
      nud[i] = a[s][i];
    }
    for (int32_t c = 0; c < m; c++) {
      nu[6 + c] = sqd[c];
      nud[6 + c] = sqdd[c];
    }
    const csm_seg_block *mb = &sg->mass;
    for (int32_t i = 0; i < mb->stored; i++) W[i] = 0.0;
    int32_t e = 0;
    for (int32_t i = 0; i < w; i++)
      for (int32_t k = i; k < w; k++, e++)
        if (mb->sign[e] != 0) W[mb->source[e]] += mb->sign[e] * (i == k ? 1.0 : 2.0) * nu[i] * nu[k];
    mass_values(sg, &bs, sqd, W, u, ud, grad);
    e = 0;
    for (int32_t i = 0; i < w; i++)
      for (int32_t k = i; k < w; k++, e++) {
        const int32_t sn = mb->sign[e];
        double x = 0.0, xd = 0.0;
        if (sn != 0) {
          x = sn > 0 ? u[mb->source[e]] : -u[mb->source[e]];
          xd = sn > 0 ? ud[mb->source[e]] : -ud[mb->source[e]];
        }
        M[i][k] = M[k][i] = x;
        Md[i][k] = Md[k][i] = xd;
      }
    if (sg->coupling.width) {
      double cu[3 * CSM_SEG_MAX_M], cpl[3 * CSM_SEG_MAX_M];
      block_values(&sg->coupling, &bs, cu);
      expand(&sg->coupling, cu, cpl);
      for (int32_t r = 0; r < m; r++)
        for (int c = 0; c < 3; c++) M[6 + r][c] = cpl[3 * r + c];
    }
    for (int32_t i = 0; i < w; i++) {
      double acc = 0.0;
      for (int32_t k = 0; k < w; k++) acc += M[i][k] * nud[k] + Md[i][k] * nu[k];
      out[i] = acc;
    }
    for (int32_t c = 0; c < m; c++) out[6 + c] -= 0.5 * grad[c];
    double mom[6], tmp[6];
    for (int i = 0; i < 6; i++) {
      double acc = 0.0;
      for (int32_t k = 0; k < w; k++) acc += M[i][k] * nu[k];
      mom[i] = acc;
    }
    fcross(nu, mom, tmp);
    for (int i = 0; i < 6; i++) out[i] += tmp[i];
    if (s + 1 < t->n_segments) {
      const double *R = tip[s], *p = tip[s] + 9, *K = tip[s] + 12;
      to_parent(R, p, f, tmp);
      for (int i = 0; i < 6; i++) out[i] += tmp[i];
      for (int32_t c = 0; c < m; c++) {
        double acc = 0.0;
        for (int r = 0; r < 6; r++) acc += K[r * m + c] * f[r];
        out[6 + c] += acc;
      }
    }
    for (int32_t c = 0; c < m; c++) tau[sg->first + c] = out[6 + c];
    for (int i = 0; i < 6; i++) f[i] = out[i];
  }
}

static int finite_state(int32_t n, const double *q, const double *qd, const double *qdd, const double *g,
                        int32_t *bad) {
  for (int32_t j = 0; j < n; j++) {
    int32_t at = -1;
    if (!isfinite(q[j])) at = j;
    else if (!isfinite(qd[j])) at = n + j;
    else if (!isfinite(qdd[j])) at = 2 * n + j;
    if (at >= 0) {
      if (bad) *bad = at;
      return 0;
    }
  }
  for (int i = 0; i < 3; i++)
    if (!isfinite(g[i])) {
      if (bad) *bad = 3 * n + i;
      return 0;
    }
  return 1;
}

int csm_seg_rigid_torque(const csm_seg_table *t, const double *q, const double *qd, const double *qdd,
                         const double *gravity, double *tau, int32_t *bad) {
  if (!t || !q || !qd || !qdd || !tau) return CSM_SEG_ENULL;
  const double *g = gravity ? gravity : t->gravity;
  if (!finite_state(t->n, q, qd, qdd, g, bad)) return CSM_SEG_ESTATE;
  one_state(t, q, qd, qdd, g, tau);
  return CSM_SEG_OK;
}

int csm_seg_rigid_torque_batch(const csm_seg_table *t, int64_t count, const double *q, const double *qd,
                               const double *qdd, const double *gravity, double *tau, int64_t *bad_state,
                               int32_t *bad) {
  if (!t || (count > 0 && (!q || !qd || !qdd || !tau))) return CSM_SEG_ENULL;
  const double *g = gravity ? gravity : t->gravity;
  const int64_t n = t->n;
  for (int64_t s = 0; s < count; s++) {
    if (!finite_state(t->n, q + s * n, qd + s * n, qdd + s * n, g, bad)) {
      if (bad_state) *bad_state = s;
      return CSM_SEG_ESTATE;
    }
    one_state(t, q + s * n, qd + s * n, qdd + s * n, g, tau + s * n);
  }
  return CSM_SEG_OK;
}
