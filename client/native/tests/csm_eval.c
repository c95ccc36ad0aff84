/* csm_eval TABLE: evaluate cases read from stdin (see cases.h) and print each result: "ok", then each output
 * array as hexadecimal floats on a line; or "error <code name> <message>". Exit 2 when the table cannot be
 * opened ("<code name>: <message>" on stderr). On stderr first: "evaluator <name>: <reason>". */
#include "cases.h"

int main(int argc, char **argv) {
    if (argc != 2) {
        fprintf(stderr, "usage: csm_eval TABLE < cases\n");
        return 2;
    }
    char err[512];
    csm_table *t = NULL;
    int open_rc = csm_table_load(argv[1], 0, &t, err, sizeof err);
    if (open_rc != CSM_OK) {
        fprintf(stderr, "%s: %s\n", csm_strerror(open_rc), err);
        return 2;
    }
    fprintf(stderr, "evaluator %s: %s\n", csm_table_evaluator(t), csm_table_evaluator_reason(t));
    int n = csm_table_dof(t);
    char name[64];
    size_t b;
    while (fscanf(stdin, "%63s %zu", name, &b) == 2) {
        if (!strcmp(name, "payload_torque")) { /* payload (10, NaN mass: none), gravity (3, NaN: none), rigid */
            double opt[14], *st = malloc(sizeof(double) * (3 * b * (size_t)n + 1)), *tau = malloc(sizeof(double) * (b * (size_t)n + 1));
            if (read_doubles(stdin, opt, 14) || read_doubles(stdin, st, 3 * b * (size_t)n)) {
                fprintf(stderr, "bad payload_torque case\n");
                return 2;
            }
            csm_payload *pl = NULL;
            int rc = csm_table_prepare(t, isnan(opt[0]) ? NULL : opt, isnan(opt[10]) ? NULL : opt + 10, &pl, err, sizeof err);
            if (!rc) rc = csm_table_payload_torque(t, b, st, st + b * n, st + 2 * b * n, pl, opt[13] != 0.0, tau, err, sizeof err);
            csm_payload_release(pl);
            if (rc) {
                printf("error %s %s\n", csm_strerror(rc), err);
            } else {
                printf("ok\n");
                for (size_t j = 0; j < b * (size_t)n; j++) printf(j ? " %a" : "%a", tau[j]);
                printf("\n");
            }
            free(st);
            free(tau);
            continue;
        }
        const kind_t *k = find_kind(name);
        if (!k || b > 1000000) {
            fprintf(stderr, "bad case %s %zu\n", name, b);
            return 2;
        }
        double *in[3] = {0}, *out[3] = {0};
        for (int i = 0; i < k->inputs; i++) {
            in[i] = malloc(sizeof(double) * (b * per_state(k->in_size[i], n) + 1));
            if (read_doubles(stdin, in[i], b * per_state(k->in_size[i], n))) {
                fprintf(stderr, "bad input of %s\n", name);
                return 2;
            }
        }
        for (int i = 0; i < k->outputs; i++) out[i] = malloc(sizeof(double) * (b * per_state(k->out_size[i], n) + 1));
        int rc = run_case(t, k, b, in, out, err, sizeof err);
        if (rc) {
            printf("error %s %s\n", csm_strerror(rc), err);
        } else {
            printf("ok\n");
            for (int i = 0; i < k->outputs; i++) {
                size_t m = b * per_state(k->out_size[i], n);
                for (size_t j = 0; j < m; j++) printf(j ? " %a" : "%a", out[i][j]);
                printf("\n");
            }
        }
        for (int i = 0; i < 3; i++) {
            free(in[i]);
            free(out[i]);
        }
    }
    csm_table_close(t);
    return 0;
}
