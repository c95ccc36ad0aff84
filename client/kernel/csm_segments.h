/* Segmented tables, pure C: the interpreter of the Newton-Euler pass over segments of client/_segments.py.
 *
 * A serial chain of n joints is cut into segments of consecutive joints. Segment s has its base frame B_s and,
 * in it, three blocks of exact coefficients, each a vector of `width` entries, each entry a trigonometric
 * (revolute) or polynomial (prismatic) polynomial in the segment's own joints:
 *   mass      the floating-base mass matrix on [base body twist (6, linear first); the m joints], packed triu of
 *             (6 + m)^2, row by row (entry (i, j), i <= j);
 *   tip       the next base's placement in B_s, R row-major (9) then p (3) [m], then the Jacobian K (6 x m,
 *             row-major); width 12 + 6 m; absent (width 0) on the last segment, present on every other;
 *   coupling  the first segment only, optional: M_0[6:, :3] row-major (m x 3), which then replaces those
 *             entries of the mass block (whose base entries are zero): the robot's base does not move.
 * Velocity terms come from the mass matrix, h = Mdot nu - [0; 1/2 grad_q(nu^T M nu)] + [v x* (M nu)_base; 0].
 *
 * A block stores `stored` unique entries; entry e is sign[e] * stored_value[source[e]] (sign +1, -1, or 0 for an
 * entry that is identically zero, its source then ignored). The stored values are sums over coefficient groups;
 * a group has d distinct axes (joints of its segment), its E entries (indices into the stored values) and, in
 * client/_compiled.py's form, its basis products (n_rows rows of d digits, the basis index on each axis) and
 * its coefficients by entry (colptr (E + 1), rowidx (nnz) into the rows, vals (nnz)).
 *
 * Axes, one per joint: harmonic (basis 1, cos x, sin x, cos 2x, sin 2x, ... of `points` terms, points odd) or
 * polynomial (basis 1, t, t^2, ... with t = (x - lower) * scale, x clipped to the range [lower, lower +
 * (points - 1) / scale] unless `extend`).
 *
 * Evaluation uses fixed-size stack buffers sized by the limits below (about 80 KB of stack, whatever the
 * table), no allocation and no global state; tables must pass
 * csm_seg_validate first (evaluation trusts them). Units: rad or m, rad/s or m/s, N m or N, m/s^2.
 */
#ifndef CSM_SEGMENTS_H
#define CSM_SEGMENTS_H

#include <stdint.h>

#define CSM_SEG_MAX_M 4        /* joints in one segment */
#define CSM_SEG_MAX_POINTS 9   /* basis terms of one axis */
#define CSM_SEG_MAX_ROWS 729   /* basis products of one group */
#define CSM_SEG_MAX_JOINTS 64  /* joints of one chain */

enum {
  CSM_SEG_OK = 0,
  CSM_SEG_ENULL = 1,        /* a null pointer where an array or the table is required */
  CSM_SEG_ECOUNT = 2,       /* n, the segment count or a segment's joint count out of range */
  CSM_SEG_ECOVER = 3,       /* segments do not cover joints 0..n-1 in order */
  CSM_SEG_EAXIS = 4,        /* an axis of unknown kind, bad point count, non-finite lower or scale <= 0 */
  CSM_SEG_EWIDTH = 5,       /* a block's width wrong for its segment, or a tip/coupling present where not allowed */
  CSM_SEG_ESOURCE = 6,      /* a sign not in {-1, 0, 1}, or a source outside 0..stored-1 */
  CSM_SEG_EGROUP = 7,       /* a group's counts (d, entries, rows, nnz) out of range */
  CSM_SEG_EJOINT = 8,       /* a group's joint outside its segment, or repeated */
  CSM_SEG_EENTRY = 9,       /* a group's entry outside 0..stored-1 */
  CSM_SEG_EDIGIT = 10,      /* a digit outside its axis's basis */
  CSM_SEG_ECOLPTR = 11,     /* colptr not starting at 0, decreasing, or not ending at nnz */
  CSM_SEG_EROWIDX = 12,     /* a rowidx outside 0..n_rows-1 */
  CSM_SEG_ENONFINITE = 13,  /* a coefficient, the base rotation or the gravity vector not finite */
  CSM_SEG_ESTATE = 14       /* a state (q, qd, qdd or gravity) not finite; *where.index the array element */
};

/* Where csm_seg_validate found its error: segment (-1 the table), block (0 mass, 1 tip, 2 coupling, -1 none),
 * group (-1 none), index (the offending element in the array the code names, -1 none). */
typedef struct {
  int32_t segment, block, group, index;
} csm_seg_where;

typedef struct {
  int32_t d, n_entries, n_rows, nnz;
  const int32_t *joints;  /* d, global joint indices, in the segment, distinct */
  const int32_t *entries; /* n_entries, into the block's stored values */
  const int32_t *digits;  /* n_rows * d, row-major */
  const int32_t *colptr;  /* n_entries + 1 */
  const int32_t *rowidx;  /* nnz */
  const double *vals;     /* nnz */
} csm_seg_group;

typedef struct {
  int32_t width, stored, n_groups; /* width 0: absent */
  const int32_t *source, *sign;    /* width each */
  const csm_seg_group *groups;     /* n_groups */
} csm_seg_block;

typedef struct {
  int32_t first, m; /* joints first .. first + m - 1 */
  csm_seg_block mass, tip, coupling;
} csm_seg_segment;

typedef struct {
  int32_t n, n_segments;
  const int32_t *axis_kind;    /* n: 0 harmonic, 1 polynomial clipped, 2 polynomial extended */
  const int32_t *axis_points;  /* n */
  const double *axis_lower;    /* n [rad or m] (polynomial only) */
  const double *axis_scale;    /* n, (points - 1) / span [1/m] (polynomial only) */
  const csm_seg_segment *segments; /* n_segments */
  double base_rotation[9];     /* B_0 in the robot's base frame, row-major */
  double gravity[3];           /* the model's gravity in the base frame [m/s^2] */
} csm_seg_table;

/* Checks every invariant evaluation relies on; returns CSM_SEG_OK or the first error's code, *where (may be
 * null) says where. */
int csm_seg_validate(const csm_seg_table *t, csm_seg_where *where);

/* The error code's meaning, a static string. */
const char *csm_seg_strerror(int code);

/* Rigid joint torques tau (n) [N m or N] of one state; gravity (3, base frame) or null for the table's. Returns
 * CSM_SEG_OK, or CSM_SEG_ESTATE (tau untouched) for a non-finite input, *bad (may be null) its element: q's
 * 0..n-1, qd's n..2n-1, qdd's 2n..3n-1, gravity's 3n..3n+2. */
int csm_seg_rigid_torque(const csm_seg_table *t, const double *q, const double *qd, const double *qdd,
                         const double *gravity, double *tau, int32_t *bad);

/* count states, row-major (count, n) each, one after another (the same results as csm_seg_rigid_torque, bit for
 * bit); on CSM_SEG_ESTATE, *bad_state (may be null) is the bad state, the ones before it done. */
int csm_seg_rigid_torque_batch(const csm_seg_table *t, int64_t count, const double *q, const double *qd,
                               const double *qdd, const double *gravity, double *tau, int64_t *bad_state,
                               int32_t *bad);

#endif
