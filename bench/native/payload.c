/* libcsm with a payload and a gravity vector, beside the same call without: bench_payload TABLE ROUNDS.
 * One state at a time and batches of 1000, the four cases taking turns round after round; prints one JSON
 * line per case with the fastest round [ns per state]. */
#include <stdio.h>
#include <stdlib.h>
#include <time.h>

#include "csm.h"

static double now(void) {
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return (double)t.tv_sec + 1e-9 * (double)t.tv_nsec;
}

int main(int argc, char **argv) {
    if (argc != 3) {
        fprintf(stderr, "usage: bench_payload TABLE ROUNDS\n");
        return 2;
    }
    char err[512];
    csm_table *t = csm_table_open(argv[1], err, sizeof err);
    if (!t) {
        fprintf(stderr, "%s\n", err);
        return 2;
    }
    int n = csm_table_dof(t), rounds = atoi(argv[2]);
    enum { B = 1000, ONE = 20000, BATCHES = 20 };
    double *q = malloc(sizeof(double) * B * (size_t)n), *tau = malloc(sizeof(double) * B * (size_t)n);
    srand(1);
    for (int i = 0; i < B * n; i++) q[i] = 2.0 * rand() / RAND_MAX - 1.0;
    const double payload[10] = {3.0, 0.01, 0.02, 0.05, 0.01, 0.0, 0.0, 0.01, 0.0, 0.005}; /* bench.payload's */
    const double wall[3] = {0.0, 9.81, 0.0};
    const char *names[4] = {"no payload", "payload, held", "gravity vector", "payload and gravity vector, held"};
    csm_payload *held[4];
    for (int c = 0; c < 4; c++)
        if (csm_table_prepare(t, (c & 1) ? payload : NULL, (c & 2) ? wall : NULL, &held[c], err, sizeof err)) {
            fprintf(stderr, "%s\n", err);
            return 2;
        }
    double one[4], batch[4];
    for (int c = 0; c < 4; c++) one[c] = batch[c] = 1e30;
    for (int r = 0; r < rounds; r++)
        for (int c = 0; c < 4; c++) {
            double t0 = now();
            for (int k = 0; k < ONE; k++) {
                const double *s = q + (size_t)n * (size_t)(k % B);
                if (csm_table_payload_torque(t, 1, s, s, s, held[c], 0, tau, err, sizeof err)) {
                    fprintf(stderr, "%s\n", err);
                    return 2;
                }
            }
            double dt = (now() - t0) / ONE;
            if (dt < one[c]) one[c] = dt;
            t0 = now();
            for (int k = 0; k < BATCHES; k++) csm_table_payload_torque(t, B, q, q, q, held[c], 0, tau, err, sizeof err);
            dt = (now() - t0) / BATCHES / B;
            if (dt < batch[c]) batch[c] = dt;
        }
    for (int c = 0; c < 4; c++)
        printf("{\"case\": \"%s\", \"one_ns\": %.1f, \"batch_ns\": %.1f}\n", names[c], one[c] * 1e9, batch[c] * 1e9);
    for (int c = 0; c < 4; c++) csm_payload_release(held[c]);
    free(q);
    free(tau);
    csm_table_close(t);
    return 0;
}
