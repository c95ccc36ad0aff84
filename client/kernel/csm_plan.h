/* The compiled plan of a csm table (format version 3 and later): the coefficient form of the robot's own terms,
 * and of its kinematic terms and G per unit gravity vector when it has them (payloads and gravity vectors), as
 * the kernel (csm_kernel.h) evaluates them, stored in the table file as the tensor "plan" at the start of the data
 * buffer. Pure C. Python (client/_compiled.py) writes it; this reads and validates it, for the Python extension
 * and for libcsm alike.
 *
 * Layout, all little-endian, every section 8-byte aligned (i32 sections are zero-padded to 8 bytes):
 *
 *   0    magic "CSMPLAN1"
 *   8    u64 size: bytes of the whole plan, a multiple of 8
 *   16   sha256 of bytes [48, size)
 *   48   i64 n (joints), n_axes, n_groups, names_bytes, maxp, flags, 0, 0
 *        flags: bit 0 (CSM_PLAN_PAYLOAD) a payload section; bit 1 (CSM_PLAN_LAGRANGIAN) the lagrangian
 *        representation: no C groups (C is formed from J's coefficients, below), and n >= 2
 *   112  names: the robot, then each joint, each NUL-terminated; zero-padded to names_bytes
 *        f64 domain[n][2]   each joint's valid positions, range slack included (-inf/inf: unbounded)
 *        f64 bounds[n][2]   the same without slack, for messages
 *        f64 drives[4][n]   armature, viscous, coulomb_pos, coulomb_neg
 *        f64 axd[n_axes][2] axis lower, upper
 *        i64 axi[n_axes][5] axis joint, rule (1 harmonic, 2 polynomial), points, periodic, extrapolate
 *        f64 payload[20]    with flags 1 only: the payload joint, its motion (0 revolute, 1 prismatic), its unit
 *                           axis in F (3), the payload link's placement in the joint's frame, rotation (9,
 *                           row-major) and translation (3) [m], and the table's gravity (3) [m/s^2]
 *        then each group:
 *          i64 quantity (0 G, 1 J, 2 C; 3 K, the kinematic terms of the payload joint's frame F, with flags 1;
 *              4, 5, 6 G per unit gravity vector along base x, y, z), E, d, nrows, nnz, 0, 0, 0
 *          i64 axes[d]             indices into the axes above, distinct
 *          i64 entries[E]          strictly increasing, below the quantity's packed size
 *          i32 factors[nrows][d+1] [shared, axes[c] * maxp + digit ...], rows strictly increasing
 *          i32 colptr[E + 1]       0 = colptr[0] <= ... <= colptr[E] = nnz
 *          i32 rowidx[nnz]         below nrows; within each entry strictly increasing (the kernel adds an entry's
 *                                  coefficients, so a row given twice would count twice)
 *          f64 vals[nnz]           finite, |v| <= CSM_MAX_VALUE
 *
 * The lagrangian representation (format version 5 and later; "representation": "lagrangian" in the table's
 * header). The velocity terms come from the mass matrix: c(q, qd) = Mdot qd - 1/2 grad_q(qd^T M qd), and C_i,
 * when asked for, are the Christoffel symbols C_ijk = 1/2 (d_k M_ij + d_j M_ik - d_i M_jk). J's groups are
 * stored as in the stored representation; every axis's basis has its derivative in the same basis
 * (harmonic: d cos(mx) = -m sin(mx), d sin(mx) = m cos(mx); polynomial: d t^m / dx = m t^(m-1) (N - 1) / span),
 * so d_k M_e is a sum over the same coefficients. The kernel's lagrangian groups (csm_kernel.c) evaluate it.
 * G and the kinematic and unit gravity terms are as in the stored representation.
 *
 * A plan whose evaluation needs a workspace of more than CSM_MAX_WORK_BYTES per call (csm_kernel.h: the packed
 * terms of 128 joints and more, or groups of very many rows) is refused.
 */
#ifndef CSM_PLAN_H
#define CSM_PLAN_H

#include <stddef.h>
#include <stdint.h>

#define CSM_PLAN_MAGIC "CSMPLAN1"
#define CSM_PLAN_HEADER 112
#define CSM_MAX_JOINTS 1024
#define CSM_MAX_GROUPS 65536
#define CSM_MAX_POINTS 64
#define CSM_MAX_VALUE 1e100
#define CSM_PLAN_PAYLOAD 1
#define CSM_PLAN_LAGRANGIAN 2
#define CSM_PAYLOAD_VALUES 20
#define CSM_QUANTITIES 7
#define CSM_KINEMATICS 3

typedef struct {
    int64_t quantity, e, d, nrows, nnz;
    const int64_t *axes, *entries;
    const int32_t *factors, *colptr, *rowidx;
    const double *vals;
    /* offsets of the sections above from the plan's start [bytes] */
    int64_t off_axes, off_entries, off_factors, off_colptr, off_rowidx, off_vals;
} csm_plan_group;

typedef struct {
    int64_t n, n_axes, n_groups, maxp, size;
    int64_t max_rows, max_entries; /* largest nrows and E of any group (at least 1) */
    int64_t lagrangian;            /* 1: the lagrangian representation (CSM_PLAN_LAGRANGIAN), C from J */
    const char *robot;
    const char **joints; /* n names */
    const double *domain, *bounds, *drives, *axd;
    const int64_t *axi;
    const double *payload; /* CSM_PAYLOAD_VALUES, or NULL */
    int64_t off_domain, off_bounds, off_drives, off_axd, off_axi, off_payload; /* [bytes] */
    csm_plan_group *groups;
} csm_plan;

/* Validate a plan of len bytes at blob (8-byte aligned) and describe it in *out, whose pointers point into
 * blob. Returns 0; or -1 with a message in err (naming the bad field and what was expected), or -2 when out of
 * memory. On success free with csm_plan_release. */
int csm_plan_parse(const void *blob, size_t len, csm_plan *out, char *err, size_t err_len);
void csm_plan_release(csm_plan *p);

/* SHA-256 of len bytes into digest[32]. */
void csm_sha256(const void *data, size_t len, uint8_t digest[32]);

#endif
