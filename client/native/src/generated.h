/* libcsm's loader of generated kernels (generated.c). */
#ifndef CSM_GENERATED_H
#define CSM_GENERATED_H

#include <stddef.h>
#include <stdint.h>

/* client/_generated.py's MAX_COEFFICIENTS: larger tables stay with the interpreter unless CSM_KERNEL=generated */
#define CSM_GEN_MAX_COEFFICIENTS 20000

enum { CSM_GEN_AUTO, CSM_GEN_GENERATED, CSM_GEN_INTERPRETED, CSM_GEN_NUMPY };

typedef int (*csm_gen_torque_fn)(int64_t b, int64_t stride, const double *q, const double *qd, const double *qdd,
                                 int rigid, double *tau, int64_t *bad);

/* inertia (b, n, n) and gravity (b, n) */
typedef int (*csm_gen_term_fn)(int64_t b, const double *q, double *out, int64_t *bad);
typedef int (*csm_gen_coriolis_fn)(int64_t b, const double *q, const double *qd, double *h, int64_t *bad);
typedef int (*csm_gen_accel_fn)(int64_t b, const double *q, const double *qd, const double *tau, int rigid,
                                double *qdd, int64_t *bad);

typedef struct {
    void *handle;
    int fd;
    csm_gen_torque_fn torque;
    csm_gen_term_fn inertia, gravity;
    csm_gen_coriolis_fn coriolis;
    csm_gen_accel_fn accel;
} csm_generated;

int csm_generated_mode(void);
/* The kernel recorded in this user's cache for a stored plan of this sha256 and joints, checked (the library must
 * name this stored plan and these joints) and loaded; or NULL, with the reason the interpreter serves. */
csm_generated *csm_generated_open(const uint8_t plan_sha256[32], int64_t joints, char *reason, size_t reason_len);
void csm_generated_close(csm_generated *g);

#endif
