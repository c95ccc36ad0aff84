/* libcsm's own tests: the golden cases bit for bit, no allocation during evaluation, concurrent readers, and
 * clear errors. Usage: test_table TABLE EXPECTED (EXPECTED: cases with their outputs, from Python's Table). */
#include <pthread.h>
#include <stdatomic.h>
#include <stdint.h>

#include "cases.h"

#if defined(__SANITIZE_ADDRESS__)
#define CSM_SANITIZED 1
#elif defined(__has_feature)
#if __has_feature(address_sanitizer)
#define CSM_SANITIZED 1
#endif
#endif

#ifndef CSM_SANITIZED
/* Count allocations: every call of the allocator while `counting` is set. */
extern void *__libc_malloc(size_t);
extern void *__libc_calloc(size_t, size_t);
extern void *__libc_realloc(void *, size_t);
extern void *__libc_memalign(size_t, size_t);
static atomic_int counting;
static atomic_long allocations;
void *malloc(size_t s) {
    if (atomic_load(&counting)) atomic_fetch_add(&allocations, 1);
    return __libc_malloc(s);
}
void *calloc(size_t a, size_t b) {
    if (atomic_load(&counting)) atomic_fetch_add(&allocations, 1);
    return __libc_calloc(a, b);
}
void *realloc(void *p, size_t s) {
    if (atomic_load(&counting)) atomic_fetch_add(&allocations, 1);
    return __libc_realloc(p, s);
}
void *aligned_alloc(size_t a, size_t s) {
    if (atomic_load(&counting)) atomic_fetch_add(&allocations, 1);
    return __libc_memalign(a, s);
}
#endif

static int failures;
#define CHECK(cond, ...)                                  \
    do {                                                  \
        if (!(cond)) {                                    \
            failures++;                                   \
            fprintf(stderr, "FAIL %s:%d: ", __FILE__, __LINE__); \
            fprintf(stderr, __VA_ARGS__);                 \
            fprintf(stderr, "\n");                        \
        }                                                 \
    } while (0)

typedef struct {
    const kind_t *k;
    size_t b;
    double *in[3], *want[3];
} case_t;

static case_t cases[64];
static int n_cases;

static void golden(const csm_table *t, const char *path) {
    FILE *f = fopen(path, "r");
    CHECK(f, "cannot open %s", path);
    if (!f) return;
    int n = csm_table_dof(t);
    char name[64];
    size_t b;
    while (n_cases < 64 && fscanf(f, "%63s %zu", name, &b) == 2) {
        case_t *c = &cases[n_cases++];
        c->k = find_kind(name);
        c->b = b;
        CHECK(c->k, "unknown kind %s", name);
        if (!c->k) break;
        for (int i = 0; i < c->k->inputs; i++) {
            size_t m = b * per_state(c->k->in_size[i], n);
            c->in[i] = malloc(sizeof(double) * m);
            CHECK(!read_doubles(f, c->in[i], m), "bad input %s", name);
        }
        for (int i = 0; i < c->k->outputs; i++) {
            size_t m = b * per_state(c->k->out_size[i], n);
            c->want[i] = malloc(sizeof(double) * m);
            CHECK(!read_doubles(f, c->want[i], m), "bad output %s", name);
        }
    }
    fclose(f);
    CHECK(n_cases >= 9, "only %d golden cases", n_cases);
    char err[256];
    for (int ci = 0; ci < n_cases; ci++) {
        case_t *c = &cases[ci];
        double *out[3] = {0};
        for (int i = 0; i < c->k->outputs; i++) out[i] = malloc(sizeof(double) * c->b * per_state(c->k->out_size[i], n));
        int rc = run_case(t, c->k, c->b, c->in, out, err, sizeof err);
        CHECK(rc == 0, "%s: %s", c->k->name, err);
        for (int i = 0; i < c->k->outputs && rc == 0; i++) {
            size_t m = c->b * per_state(c->k->out_size[i], n);
            CHECK(memcmp(out[i], c->want[i], sizeof(double) * m) == 0, "%s output %d differs from Python's bits",
                  c->k->name, i);
        }
        for (int i = 0; i < 3; i++) free(out[i]);
    }
}

static void no_allocation(const csm_table *t) {
#ifdef CSM_SANITIZED
    (void)t; /* the sanitizer owns the allocator: counted in the plain build */
    return;
#else
    int n = csm_table_dof(t);
    char err[256];
    double *out[3];
    for (int i = 0; i < 3; i++) out[i] = malloc(sizeof(double) * 64 * (size_t)(n * n * n));
    atomic_store(&allocations, 0);
    atomic_store(&counting, 1);
    int rc = 0;
    for (int round = 0; round < 100; round++)
        for (int ci = 0; ci < n_cases; ci++) rc |= run_case(t, cases[ci].k, cases[ci].b, cases[ci].in, out, err, sizeof err);
    atomic_store(&counting, 0);
    CHECK(rc == 0, "evaluation failed: %s", err);
    CHECK(atomic_load(&allocations) == 0, "%ld allocations during %d evaluations", atomic_load(&allocations),
          100 * n_cases);
    /* the counter is live: an allocation while counting is seen */
    atomic_store(&counting, 1);
    void *volatile probe = malloc(16);
    atomic_store(&counting, 0);
    free(probe);
    CHECK(atomic_load(&allocations) == 1, "the allocation counter missed a malloc");
    for (int i = 0; i < 3; i++) free(out[i]);
#endif
}

typedef struct {
    const csm_table *t;
    const case_t *c;
    int bad;
} worker_t;

static void *work(void *arg) {
    worker_t *w = (worker_t *)arg;
    int n = csm_table_dof(w->t);
    size_t m = w->c->b * (size_t)n;
    double *tau = malloc(sizeof(double) * m);
    char err[256];
    for (int i = 0; i < 20000; i++) {
        if (csm_table_torque(w->t, w->c->b, w->c->in[0], w->c->in[1], w->c->in[2], tau, err, sizeof err) ||
            memcmp(tau, w->c->want[0], sizeof(double) * m))
            w->bad++;
    }
    free(tau);
    return NULL;
}

static void concurrent(const char *path) {
    char err[256];
    csm_table *t = csm_table_open_readers(path, 4, err, sizeof err);
    CHECK(t, "%s", err);
    if (!t) return;
    const case_t *c = NULL;
    for (int ci = 0; ci < n_cases; ci++)
        if (!strcmp(cases[ci].k->name, "torque")) c = &cases[ci];
    CHECK(c, "no torque case");
    if (!c) return;
    pthread_t th[4];
    worker_t w[4];
    for (int i = 0; i < 4; i++) {
        w[i] = (worker_t){t, c, 0};
        pthread_create(&th[i], NULL, work, &w[i]);
    }
    int bad = 0;
    for (int i = 0; i < 4; i++) {
        pthread_join(th[i], NULL);
        bad += w[i].bad;
    }
    CHECK(bad == 0, "%d of 80000 concurrent evaluations differ", bad);
    CHECK(csm_table_pool_misses(t) == 0, "%zu calls found the pool of 4 busy with 4 threads", csm_table_pool_misses(t));
    csm_table_close(t);
    /* more threads than workspaces: still right, the extra callers allocate */
    t = csm_table_open_readers(path, 1, err, sizeof err);
    for (int i = 0; i < 4; i++) {
        w[i] = (worker_t){t, c, 0};
        pthread_create(&th[i], NULL, work, &w[i]);
    }
    bad = 0;
    for (int i = 0; i < 4; i++) {
        pthread_join(th[i], NULL);
        bad += w[i].bad;
    }
    CHECK(bad == 0, "%d of 80000 evaluations with a busy pool differ", bad);
    csm_table_close(t);
}

static void errors(const csm_table *t, const char *path) {
    int n = csm_table_dof(t);
    char err[256];
    double q[64] = {0}, qd[64] = {0}, qdd[64] = {0}, tau[64];
    q[0] = NAN;
    int rc = csm_table_torque(t, 1, q, qd, qdd, tau, err, sizeof err);
    CHECK(rc == CSM_EINVAL && strstr(err, "q[0, 0]") && strstr(err, "expected a finite number"), "NaN: %d %s", rc, err);
    q[0] = 0;
    rc = csm_table_torque(t, 1, NULL, qd, qdd, tau, err, sizeof err);
    CHECK(rc == CSM_EINVAL && strstr(err, "q is NULL"), "NULL: %d %s", rc, err);
    rc = csm_table_torque(NULL, 1, q, qd, qdd, tau, err, sizeof err);
    CHECK(rc == CSM_EINVAL, "NULL table: %d", rc);
    double lo, hi;
    for (int j = 0; j < n; j++) {
        csm_table_range(t, j, &lo, &hi);
        if (isfinite(hi)) {
            q[j] = hi + 1.0;
            rc = csm_table_torque(t, 1, q, qd, qdd, tau, err, sizeof err);
            CHECK(rc == CSM_ERANGE && strstr(err, "outside table range") && strstr(err, csm_table_joint_name(t, j)),
                  "range: %d %s", rc, err);
            q[j] = 0;
        }
    }
    qd[0] = 1e200;
    rc = csm_table_torque(t, 1, q, qd, qdd, tau, err, sizeof err);
    CHECK(rc == CSM_ERESULT && strstr(err, "not finite"), "overflow: %d %s", rc, err);
    CHECK(csm_table_open("/nonexistent/table.csm", err, sizeof err) == NULL && strstr(err, "cannot open"), "missing file: %s", err);
    /* a corrupt copy: every bit flip in the plan is refused */
    FILE *f = fopen(path, "rb");
    fseek(f, 0, SEEK_END);
    long size = ftell(f);
    fseek(f, 0, SEEK_SET);
    unsigned char *raw = malloc((size_t)size);
    CHECK(fread(raw, 1, (size_t)size, f) == (size_t)size, "read");
    fclose(f);
    uint64_t header;
    memcpy(&header, raw, 8);
    char copy[] = "/tmp/csm_test_table_XXXXXX";
    uint64_t plan_len;
    memcpy(&plan_len, raw + 8 + header + 8, 8);
    int refused = 0, tries = 0;
    for (long at = 8 + (long)header; at < 8 + (long)header + (long)plan_len; at += 7, tries++) {
        raw[at] ^= 0x10;
        int fd = mkstemp(copy);
        FILE *o = fdopen(fd, "wb");
        fwrite(raw, 1, (size_t)size, o);
        fclose(o);
        csm_table *bad = csm_table_open(copy, err, sizeof err);
        refused += bad == NULL && strstr(err, "plan") != NULL;
        csm_table_close(bad);
        remove(copy);
        strcpy(copy, "/tmp/csm_test_table_XXXXXX");
        raw[at] ^= 0x10;
    }
    CHECK(refused == tries && tries > 100, "%d of %d corrupt copies refused", refused, tries);
    free(raw);
}

int main(int argc, char **argv) {
    if (argc != 3) {
        fprintf(stderr, "usage: test_table TABLE EXPECTED\n");
        return 2;
    }
    char err[256];
    csm_table *t = csm_table_open(argv[1], err, sizeof err);
    CHECK(t, "open: %s", err);
    if (!t) return 1;
    golden(t, argv[2]);
    no_allocation(t);
    concurrent(argv[1]);
    errors(t, argv[1]);
    csm_table_close(t);
    for (int ci = 0; ci < n_cases; ci++)
        for (int i = 0; i < 3; i++) {
            free(cases[ci].in[i]);
            free(cases[ci].want[i]);
        }
    if (failures) {
        fprintf(stderr, "%d failures\n", failures);
        return 1;
    }
    printf("libcsm: %d golden cases bit for bit, no allocation, concurrent readers, errors: ok\n", n_cases);
    return 0;
}
