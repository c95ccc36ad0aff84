/* The smallest C use of libcsm: open a table, then the torque and the mass matrix at one state.
 * Usage: table_eval TABLE [q_1 ... q_n]  (velocities 0.1 rad/s, accelerations 0.2 rad/s^2) */
#include <stdio.h>
#include <stdlib.h>

#include <csm.h>

int main(int argc, char **argv) {
    if (argc < 2) {
        fprintf(stderr, "usage: table_eval TABLE [q_1 ... q_n]\n");
        return 2;
    }
    char err[512];
    csm_table *t = csm_table_open(argv[1], err, sizeof err);
    if (!t) {
        fprintf(stderr, "%s\n", err);
        return 1;
    }
    int n = csm_table_dof(t);
    double *q = calloc((size_t)n, sizeof *q), *qd = calloc((size_t)n, sizeof *q), *qdd = calloc((size_t)n, sizeof *q);
    double *tau = calloc((size_t)n, sizeof *q), *j = calloc((size_t)(n * n), sizeof *q);
    for (int i = 0; i < n; i++) {
        q[i] = i + 2 < argc ? atof(argv[i + 2]) : 0.0;
        qd[i] = 0.1;
        qdd[i] = 0.2;
    }
    int rc = csm_table_torque(t, 1, q, qd, qdd, tau, err, sizeof err);
    if (rc == CSM_OK) rc = csm_table_inertia(t, 1, q, j, err, sizeof err);
    if (rc != CSM_OK) {
        fprintf(stderr, "%s: %s\n", csm_strerror(rc), err);
    } else {
        printf("%s, %d joints\n", csm_table_robot(t), n);
        for (int i = 0; i < n; i++) printf("  %-12s tau = %12.6f N m   J[i][i] = %10.6f kg m^2\n", csm_table_joint_name(t, i), tau[i], j[i * n + i]);
    }
    free(q), free(qd), free(qdd), free(tau), free(j);
    csm_table_close(t);
    return rc == CSM_OK ? 0 : 1;
}
