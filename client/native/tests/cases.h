/* The evaluation cases the tests share: each kind's inputs and outputs, in units of doubles per state. A case
 * is written as whitespace-separated tokens: the kind, the batch B, then each input array (B x its size, as
 * C99 hexadecimal floats, which Python's float.hex writes), then, in expected files, each output array. */
#ifndef CSM_TEST_CASES_H
#define CSM_TEST_CASES_H

#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "csm.h"

typedef struct {
    const char *name;
    int inputs, outputs;
    int in_size[3], out_size[3]; /* powers of n: 1 = n, 2 = n*n, 3 = n*n*n */
} kind_t;

static const kind_t KINDS[] = {
    {"torque", 3, 1, {1, 1, 1}, {1}},      {"rigid_torque", 3, 1, {1, 1, 1}, {1}},
    {"terms", 1, 3, {1}, {1, 2, 3}},       {"inertia", 1, 1, {1}, {2}},
    {"gravity", 1, 1, {1}, {1}},           {"coriolis", 2, 1, {1, 1}, {1}},
    {"friction", 1, 1, {1}, {1}},          {"accel", 3, 1, {1, 1, 1}, {1}},
    {"rigid_accel", 3, 1, {1, 1, 1}, {1}},
};

static inline const kind_t *find_kind(const char *name) {
    for (size_t k = 0; k < sizeof KINDS / sizeof *KINDS; k++)
        if (strcmp(KINDS[k].name, name) == 0) return &KINDS[k];
    return NULL;
}

static inline size_t per_state(int power, int n) { return power == 1 ? (size_t)n : power == 2 ? (size_t)(n * n) : (size_t)(n * n * n); }

/* Read count doubles; 0 on success. */
static inline int read_doubles(FILE *f, double *out, size_t count) {
    char tok[64];
    for (size_t i = 0; i < count; i++) {
        if (fscanf(f, "%63s", tok) != 1) return -1;
        char *end;
        out[i] = strtod(tok, &end);
        if (*end) return -1;
    }
    return 0;
}

/* Evaluate one case; in and out are arrays of the kind's sizes for batch states. */
static inline int run_case(const csm_table *t, const kind_t *k, size_t b, double **in, double **out, char *err, size_t len) {
    const char *name = k->name;
    if (!strcmp(name, "torque")) return csm_table_torque(t, b, in[0], in[1], in[2], out[0], err, len);
    if (!strcmp(name, "rigid_torque")) return csm_table_rigid_torque(t, b, in[0], in[1], in[2], out[0], err, len);
    if (!strcmp(name, "terms")) return csm_table_terms(t, b, in[0], out[0], out[1], out[2], err, len);
    if (!strcmp(name, "inertia")) return csm_table_inertia(t, b, in[0], out[0], err, len);
    if (!strcmp(name, "gravity")) return csm_table_gravity(t, b, in[0], out[0], err, len);
    if (!strcmp(name, "coriolis")) return csm_table_coriolis(t, b, in[0], in[1], out[0], err, len);
    if (!strcmp(name, "friction")) return csm_table_friction(t, b, in[0], out[0], err, len);
    if (!strcmp(name, "accel")) return csm_table_accel(t, b, in[0], in[1], in[2], out[0], err, len);
    if (!strcmp(name, "rigid_accel")) return csm_table_rigid_accel(t, b, in[0], in[1], in[2], out[0], err, len);
    return CSM_EINVAL;
}

#endif
