/* The csm evaluation kernel, pure C: table evaluation (packed coefficients, torques) and the Cholesky solve
 * of forward dynamics. Used by the Python extension (client/_kernel.c); the plan arrays it reads are made by
 * client/_compiled.py, which documents their layout.
 *
 * Return codes: 0 success; 1 a position outside an axis whose policy is "error" (*bad_state, *bad_axis
 * set); 2 out of memory; 3 more axes than MAX_AXES; 4 a position outside a joint's domain (*bad_state,
 * *bad_axis = the joint); 5 a result that is not finite (*bad_state set); 6 a mass matrix that is not
 * positive definite.
 */
#ifndef CSM_KERNEL_H
#define CSM_KERNEL_H

#include <stddef.h>
#include <stdint.h>

/* Most axes one table may have, as the kernel's fixed-size buffers hold them. */
#define MAX_AXES 32
/* States evaluated together: a caller that evaluates a batch block by block uses blocks of this size. */
#define CSM_BLOCK 8

/* Packed coefficients [G, triu(J), triu(C_1..C_n)] of B states at q (B, n): out (B, width). Groups of the
 * lagrangian representation (no C groups; J groups marked, csm_kernel.c) give C_i as the Christoffel symbols of
 * J, 1/2 (d_k J_ij + d_j J_ik - d_i J_jk); the torque and accel calls take the velocity terms straight from J's
 * coefficients, c = Jdot qd - 1/2 grad_q(qd^T J qd), and need no C_i. */
int csm_packed(int64_t b, int64_t n, const double *q, const double *domain, int64_t n_axes, const double *axd,
               const int64_t *axi, int64_t n_groups, const int64_t *gi, const int64_t *gstart,
               const uint64_t *groups, int64_t max_corners, int64_t max_entries, double *out,
               int64_t width, int64_t *bad_state, int64_t *bad_axis);

/* tau (B, n) = G + J qdd + [qd^T C_i qd]_i, then minus armature * qdd (rigid) or plus friction; state s reads
 * q, qd, qdd at s * stride. drives: armature, viscous, coulomb_pos, coulomb_neg, n each. */
int csm_torque(int64_t b, int64_t n, int64_t stride, const double *q, const double *qd, const double *qdd,
               const double *domain, int64_t n_axes, const double *axd, const int64_t *axi, int64_t n_groups,
               const int64_t *gi, const int64_t *gstart, const uint64_t *groups, int64_t max_corners,
               int64_t max_entries, const double *drives, int64_t rigid, double *tau, int64_t *bad_state,
               int64_t *bad_axis);

/* Workspace one *_ws call needs [bytes], for a table's n, axes and largest group sizes (0 if n_axes > MAX_AXES).
 * A caller that holds one per thread evaluates with no allocation and no lock. */
size_t csm_work_bytes(int64_t n, int64_t n_axes, const int64_t *axi, int64_t max_corners, int64_t max_entries);
/* The most workspace one call may need [bytes]: csm_plan_parse refuses a plan that needs more (the packed terms of
 * a block of states grow as n^3: 127 joints fit, 128 do not), and the Python evaluator leaves such a table to
 * numpy. Real robots need kilobytes: the PUMA 560 43 KiB, a UR5 58 KiB. */
#define CSM_MAX_WORK_BYTES ((size_t)64 << 20)
/* Where a workspace (csm_work_bytes or csm_work_bytes_loaded long) keeps the packed terms of a block of states:
 * csm_packed_ws never uses that block itself, so its output may be there (CSM_BLOCK rows of its width). */
double *csm_work_packed(void *work, int64_t n_axes, const int64_t *axi, int64_t max_corners, int64_t max_entries);

/* csm_packed and csm_torque in the caller's workspace (8-byte aligned, csm_work_bytes long): they never
 * allocate, and never return 2. */
int csm_packed_ws(int64_t b, int64_t n, const double *q, const double *domain, int64_t n_axes, const double *axd,
                  const int64_t *axi, int64_t n_groups, const int64_t *gi, const int64_t *gstart,
                  const uint64_t *groups, int64_t max_corners, int64_t max_entries, double *out,
                  int64_t width, int64_t *bad_state, int64_t *bad_axis, void *work);
int csm_torque_ws(int64_t b, int64_t n, int64_t stride, const double *q, const double *qd, const double *qdd,
                  const double *domain, int64_t n_axes, const double *axd, const int64_t *axi, int64_t n_groups,
                  const int64_t *gi, const int64_t *gstart, const uint64_t *groups, int64_t max_corners,
                  int64_t max_entries, const double *drives, int64_t rigid, double *tau, int64_t *bad_state,
                  int64_t *bad_axis, void *work);

/* Forward dynamics qdd (B, n) = J^-1 (tau - G - h [- friction]) from one evaluation of every group, J minus the
 * rotor inertia when rigid, solved by Cholesky. Returns 0; 1, 4 as csm_torque; 5 with *bad_axis the stage that
 * overflowed (0 G + h + friction, 1 tau - G - h - friction, 2 qdd); 6 for a mass matrix that is not positive
 * definite. Never allocates. */
int csm_accel_ws(int64_t b, int64_t n, const double *q, const double *qd, const double *tau, const double *domain,
                 int64_t n_axes, const double *axd, const int64_t *axi, int64_t n_groups, const int64_t *gi,
                 const int64_t *gstart, const uint64_t *groups, int64_t max_corners, int64_t max_entries,
                 const double *drives, int64_t rigid, double *qdd, int64_t *bad_state, int64_t *bad_axis,
                 void *work);

/* Solve A x = b for one symmetric positive-definite n x n matrix A (row-major, lower triangle read) by
 * Cholesky; work holds n*n doubles; x holds b on entry and the solution on return. Returns 0 or 6. */
int csm_spd_solve(int64_t n, const double *a, double *x, double *work);

/* csm_torque with a payload: the plan's groups also fill the 6 n + 9 kinematic entries of the payload joint's
 * frame F, after the robot's [G, J, C] (entry offset n + n (n + 1) / 2 (n + 1)): its Jacobian (6, n) in F, then its
 * orientation in the base (3, 3), row-major. stage: 18 values: the joint k, its motion (0 revolute, 1 prismatic),
 * its unit axis in F (3), the payload's 10 inertial parameters in the body's frame [m, m c (3), Ixx, Ixy, Iyy, Ixz,
 * Iyz, Izz] and the gravity vector in the base (3). The payload's torques come from Newton-Euler on its one body
 * (client/_rigid.py is the reference); friction and rotor inertia are the robot's alone. */
int csm_torque_payload(int64_t b, int64_t n, int64_t stride, const double *q, const double *qd, const double *qdd,
                       const double *domain, int64_t n_axes, const double *axd, const int64_t *axi, int64_t n_groups,
                       const int64_t *gi, const int64_t *gstart, const uint64_t *groups, int64_t max_corners,
                       int64_t max_entries, const double *drives, int64_t rigid, const double *stage, double *tau,
                       int64_t *bad_state, int64_t *bad_axis);

/* csm_torque_payload for libcsm, in the caller's workspace (csm_work_bytes_loaded long, 8-byte aligned), states
 * (B, n): the plan's groups fill the robot's entries, then the 6 n + 9 kinematic entries, then G per unit gravity
 * vector along base x, y and z (n each). stage: the payload's 18 values, or NULL for none; gravity: 3 values
 * [m/s^2], G then from the unit entries, or NULL for the robot's own G. Never allocates. */
int csm_torque_loaded_ws(int64_t b, int64_t n, const double *q, const double *qd, const double *qdd,
                         const double *domain, int64_t n_axes, const double *axd, const int64_t *axi,
                         int64_t n_groups, const int64_t *gi, const int64_t *gstart, const uint64_t *groups,
                         int64_t max_corners, int64_t max_entries, const double *drives, int64_t rigid,
                         const double *stage, const double *gravity, double *tau, int64_t *bad_state,
                         int64_t *bad_axis, void *work);
size_t csm_work_bytes_loaded(int64_t n, int64_t n_axes, const int64_t *axi, int64_t max_corners,
                             int64_t max_entries);

#endif
