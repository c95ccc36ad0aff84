/* libcsm's own tests: the golden cases bit for bit, no allocation during evaluation, concurrent readers, and
 * clear errors. Usage: test_table TABLE EXPECTED (EXPECTED: cases with their outputs, from Python's Table). */
#include <pthread.h>
#include <sched.h>
#include <stdatomic.h>
#include <sys/stat.h>
#include <unistd.h>
#include <stdint.h>
#include <time.h>

#include "cases.h"

#if defined(__SANITIZE_ADDRESS__) || defined(__SANITIZE_THREAD__)
#define CSM_SANITIZED 1
#elif defined(__has_feature)
#if __has_feature(address_sanitizer) || __has_feature(thread_sanitizer)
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

/* ---- crafted plans, as an attacker writes them: sections walked from the layout of csm_plan.h, sha256 re-signed */

void csm_sha256(const void *data, size_t len, unsigned char digest[32]); /* libcsm's own (csm_plan.c) */

static unsigned char *read_all(const char *path, size_t *len) {
    FILE *f = fopen(path, "rb");
    if (!f) return NULL;
    fseek(f, 0, SEEK_END);
    long size = ftell(f);
    fseek(f, 0, SEEK_SET);
    unsigned char *raw = malloc((size_t)size + 64);
    *len = fread(raw, 1, (size_t)size, f);
    fclose(f);
    return raw;
}

static int64_t i64(const unsigned char *p) {
    int64_t v;
    memcpy(&v, p, 8);
    return v;
}

static size_t pad8(size_t bytes) { return (bytes + 7) & ~(size_t)7; }

/* A table file of `raw` (len bytes) with its plan replaced by `plan` (plan_len bytes), at a fresh temporary path. */
static void write_with_plan(char *path, const unsigned char *raw, size_t len, const unsigned char *plan, size_t plan_len) {
    uint64_t header, old_len;
    memcpy(&header, raw, 8);
    memcpy(&old_len, raw + 8 + header + 8, 8);
    strcpy(path, "/tmp/csm_test_table_XXXXXX");
    FILE *o = fdopen(mkstemp(path), "wb");
    fwrite(raw, 1, 8 + header, o);
    fwrite(plan, 1, plan_len, o);
    fwrite(raw + 8 + header + old_len, 1, len - 8 - header - old_len, o);
    fclose(o);
}

static void resign(unsigned char *plan, size_t plan_len) {
    uint64_t size = plan_len;
    memcpy(plan + 8, &size, 8);
    csm_sha256(plan + 48, plan_len - 48, plan + 16);
}

/* The first group's offsets: its header, and its colptr, rowidx and vals sections [bytes from the plan's start]. */
typedef struct {
    size_t header, colptr, rowidx, vals, end;
    int64_t e, nnz;
} group_at;

static group_at first_group(const unsigned char *plan) {
    int64_t n = i64(plan + 48), n_axes = i64(plan + 56), names = i64(plan + 72), flags = i64(plan + 88);
    size_t at = 112 + (size_t)names + 8 * (size_t)(2 * n + 2 * n + 4 * n + 2 * n_axes + 5 * n_axes) + (flags ? 160 : 0);
    group_at g;
    g.header = at;
    g.e = i64(plan + at + 8);
    int64_t d = i64(plan + at + 16), nrows = i64(plan + at + 24);
    g.nnz = i64(plan + at + 32);
    at += 64 + 8 * (size_t)d + 8 * (size_t)g.e + pad8(4 * (size_t)(nrows * (d + 1)));
    g.colptr = at;
    g.rowidx = at + pad8(4 * (size_t)(g.e + 1));
    g.vals = g.rowidx + pad8(4 * (size_t)g.nnz);
    g.end = g.vals + 8 * (size_t)g.nnz;
    return g;
}

/* Issue: one column given a second coefficient on a row it already has, re-signed, was accepted; the kernel adds
 * both where the samples have one, so torques were wrong (PUMA joint 2: 738.75 and 754.17 N m for 31.64). */
static void duplicate_coefficient(const char *path) {
    size_t len;
    unsigned char *raw = read_all(path, &len);
    uint64_t header, plan_len;
    memcpy(&header, raw, 8);
    memcpy(&plan_len, raw + 8 + header + 8, 8);
    const unsigned char *plan = raw + 8 + header;
    group_at g = first_group(plan);
    int32_t colptr[64];
    CHECK(g.e < 63 && g.nnz >= 1, "first group: %lld entries, %lld coefficients", (long long)g.e, (long long)g.nnz);
    memcpy(colptr, plan + g.colptr, 4 * (size_t)(g.e + 1));
    /* entry 0's first coefficient, given again before it with another value */
    int32_t row;
    memcpy(&row, plan + g.rowidx, 4);
    size_t out_len = g.vals + pad8(4 * (size_t)(g.nnz + 1)) - pad8(4 * (size_t)g.nnz) + 8 * (size_t)(g.nnz + 1) +
                     (plan_len - g.end);
    unsigned char *crafted = calloc(1, out_len);
    memcpy(crafted, plan, g.rowidx);
    int64_t nnz = g.nnz + 1;
    memcpy(crafted + g.header + 32, &nnz, 8);
    for (int64_t i = 1; i <= g.e; i++) colptr[i]++;
    memcpy(crafted + g.colptr, colptr, 4 * (size_t)(g.e + 1));
    memcpy(crafted + g.rowidx, &row, 4);
    memcpy(crafted + g.rowidx + 4, plan + g.rowidx, 4 * (size_t)g.nnz);
    size_t vals = g.rowidx + pad8(4 * (size_t)nnz);
    double extra = 700.0;
    memcpy(crafted + vals, &extra, 8);
    memcpy(crafted + vals + 8, plan + g.vals, 8 * (size_t)g.nnz);
    memcpy(crafted + vals + 8 * (size_t)nnz, plan + g.end, plan_len - g.end);
    resign(crafted, out_len);
    char copy[64], err[512];
    write_with_plan(copy, raw, len, crafted, out_len);
    csm_table *bad = csm_table_open(copy, err, sizeof err);
    CHECK(!bad && strstr(err, "repeats row") && strstr(err, "each at most once"), "a duplicated coefficient: %s",
          bad ? "opened" : err);
    csm_table_close(bad);
    remove(copy);
    /* positive control: the same walk and re-signing of the unchanged plan opens */
    memcpy(crafted, plan, plan_len);
    resign(crafted, plan_len);
    write_with_plan(copy, raw, len, crafted, plan_len);
    bad = csm_table_open(copy, err, sizeof err);
    CHECK(bad, "the re-signed plan itself: %s", err);
    csm_table_close(bad);
    remove(copy);
    free(crafted);
    free(raw);
}

/* A plan of n joints, no axes and no groups: 20 KB for 300 joints. Issue: such a plan made csm_table_open allocate
 * and zero (2 x packed width x readers) workspaces: 258 MB for 100 joints, 2.0 GB for 200, 6.8 GB for 300. */
static size_t wide_plan(int64_t n, unsigned char *out) {
    size_t at = 112;
    memcpy(out, "CSMPLAN1", 8);
    int64_t head[8] = {n, 0, 0, 0, 1, 0, 0, 0};
    char *names = (char *)out + at;
    size_t k = (size_t)sprintf(names, "wide") + 1;
    for (int64_t j = 0; j < n; j++) k += (size_t)sprintf(names + k, "j%lld", (long long)j) + 1;
    head[3] = (int64_t)pad8(k);
    memset(names + k, 0, pad8(k) - k);
    memcpy(out + 48, head, sizeof head);
    at += pad8(k);
    for (int64_t j = 0; j < 4 * n; j++) { /* domain and bounds: [-1, 1] */
        double lim[1] = {j % 2 ? 1.0 : -1.0};
        memcpy(out + at, lim, 8);
        at += 8;
    }
    memset(out + at, 0, 32 * (size_t)n); /* drives */
    at += 32 * (size_t)n;
    resign(out, at);
    return at;
}

static long peak_rss_kb(void) {
    FILE *f = fopen("/proc/self/status", "r");
    char line[256];
    long kb = -1;
    while (f && fgets(line, sizeof line, f))
        if (!strncmp(line, "VmHWM:", 6)) kb = atol(line + 6);
    if (f) fclose(f);
    return kb;
}

static void hostile_sizes(const char *path) {
    size_t len;
    unsigned char *raw = read_all(path, &len);
    unsigned char *plan = calloc(1, 1 << 20);
    char copy[64], err[512];
    /* 127 joints: accepted, and nothing is allocated for workspaces until a call needs one */
    size_t plan_len = wide_plan(127, plan);
    write_with_plan(copy, raw, len, plan, plan_len);
    long before = peak_rss_kb();
    csm_table *t = csm_table_open_readers(copy, 4, err, sizeof err);
    long grown = peak_rss_kb() - before;
    CHECK(t, "127 joints: %s", err);
    CHECK(grown < 16 * 1024, "opening a 127-joint plan with 4 readers grew the peak RSS by %ld KB", grown);
    CHECK(csm_table_workspace_bytes(t) <= ((size_t)64 << 20) + 8192, "workspace of %zu bytes",
          csm_table_workspace_bytes(t));
    if (t) {
        double *q = calloc(127 * 3, sizeof(double)), tau[127];
        int rc = csm_table_torque(t, 1, q, q + 127, q + 254, tau, err, sizeof err);
        CHECK(rc == CSM_OK && tau[0] == 0.0, "a state of the 127-joint plan: %d %s", rc, err);
        free(q);
    }
    csm_table_close(t);
    if (grown < 16 * 1024) { /* workspaces are not made at open (else 4096 of them would exhaust the memory) */
        before = peak_rss_kb();
        t = csm_table_open_readers(copy, 4096, err, sizeof err);
        grown = peak_rss_kb() - before;
        CHECK(t && grown < 16 * 1024, "4096 readers of the 127-joint plan grew the peak RSS by %ld KB", grown);
        csm_table_close(t);
    }
    remove(copy);
    /* 128 and 300 joints: refused by name, at once */
    for (int64_t n = 128; n <= 300; n += 172) {
        plan_len = wide_plan(n, plan);
        write_with_plan(copy, raw, len, plan, plan_len);
        before = peak_rss_kb();
        t = csm_table_open(copy, err, sizeof err);
        grown = peak_rss_kb() - before;
        CHECK(!t && strstr(err, "joints") && strstr(err, "expected at most the kernel's workspace of 64 MiB"),
              "%lld joints: %s", (long long)n, t ? "opened" : err);
        CHECK(grown < 16 * 1024, "refusing %lld joints grew the peak RSS by %ld KB", (long long)n, grown);
        csm_table_close(t);
        remove(copy);
    }
    free(plan);
    free(raw);
}

/* Paths that are not table files: a directory made open malloc LONG_MAX + 8 bytes (ftell of a directory), and a
 * FIFO would block open for as long as no one writes to it. */
static void hostile_paths(const char *path) {
    char err[512], fifo[64];
    strcpy(fifo, "/tmp/csm_test_fifo_XXXXXX");
    int fd = mkstemp(fifo);
    close(fd);
    remove(fifo);
    CHECK(mkfifo(fifo, 0600) == 0, "mkfifo");
    const char *dir = "/tmp", *dev = "/dev/null";
    const char *paths[3] = {dir, dev, fifo};
    for (int i = 0; i < 3; i++) {
        csm_table *t = csm_table_open(paths[i], err, sizeof err);
        CHECK(!t && strstr(err, "not a regular file"), "%s: %s", paths[i], t ? "opened" : err);
        csm_table_close(t);
    }
    remove(fifo);
    csm_table *good = csm_table_open(path, err, sizeof err); /* positive control: a regular file opens */
    CHECK(good, "%s: %s", path, err);
    csm_table_close(good);
}

/* Issue: tau aliasing qdd was off by up to 165 N m, aliasing qd by 343 N m. Every output that overlaps an input or
 * another output is refused, and nothing is written. */
static void aliasing(const csm_table *t) {
    int n = csm_table_dof(t);
    char err[256];
    double buf[4096], q[64], qd[64], qdd[64], out[4096];
    for (int i = 0; i < 4096; i++) buf[i] = 0.01 * (i % 17);
    memcpy(q, buf, sizeof q);
    memcpy(qd, buf + 1, sizeof qd);
    memcpy(qdd, buf + 2, sizeof qdd);
    double *b = buf;
    struct {
        const char *what;
        int rc;
    } cases[16];
    int k = 0;
#define ALIAS(call, name) cases[k].rc = (call), cases[k++].what = name
    ALIAS(csm_table_torque(t, 2, q, qd, b, b, err, sizeof err), "tau = qdd");
    ALIAS(csm_table_torque(t, 2, q, b, qdd, b, err, sizeof err), "tau = qd");
    ALIAS(csm_table_rigid_torque(t, 2, b, qd, qdd, b + 1, err, sizeof err), "tau inside q");
    ALIAS(csm_table_accel(t, 2, q, qd, b, b, err, sizeof err), "qdd = tau");
    ALIAS(csm_table_rigid_accel(t, 2, q, b + n, qdd, b, err, sizeof err), "qdd overlaps qd");
    ALIAS(csm_table_terms(t, 2, q, out, out + 2 * n - 1, out + 64, err, sizeof err), "G overlaps J");
    ALIAS(csm_table_terms(t, 2, q, NULL, out, out + 2 * n * n - 1, err, sizeof err), "J overlaps C");
    ALIAS(csm_table_terms(t, 2, b, NULL, NULL, b + 2 * n - 1, err, sizeof err), "C overlaps q");
    ALIAS(csm_table_inertia(t, 2, b, b + 3, err, sizeof err), "J overlaps q");
    ALIAS(csm_table_gravity(t, 2, b, b, err, sizeof err), "G = q");
    ALIAS(csm_table_coriolis(t, 2, q, b, b, err, sizeof err), "h = qd");
    ALIAS(csm_table_friction(t, 2, b, b, err, sizeof err), "friction = qd");
#undef ALIAS
    for (int i = 0; i < k; i++) CHECK(cases[i].rc == CSM_EINVAL, "%s: %d", cases[i].what, cases[i].rc);
    CHECK(csm_table_friction(t, 2, b, b + 2 * n - 1, err, sizeof err) == CSM_EINVAL && strstr(err, "friction overlaps qd") &&
              strstr(err, "must not share memory"),
          "the message names both arrays: %s", err);
    for (int i = 0; i < 4096; i++) CHECK(buf[i] == 0.01 * (i % 17), "a refused call wrote buf[%d]", i);
    csm_payload *none = NULL;
    CHECK(csm_table_prepare(t, NULL, NULL, &none, err, sizeof err) == CSM_OK, "prepare: %s", err);
    CHECK(csm_table_payload_torque(t, 1, q, qd, b, none, 0, b, err, sizeof err) == CSM_EINVAL, "payload tau = qdd");
    csm_payload_release(none);
    /* positive controls: adjacent arrays, inputs that share memory (q = qd = qdd), and an empty batch */
    CHECK(csm_table_torque(t, 2, b, b, b, b + 2 * n, err, sizeof err) == CSM_OK, "adjacent: %s", err);
    CHECK(csm_table_terms(t, 1, q, out, out + n, out + n + n * n, err, sizeof err) == CSM_OK, "terms adjacent: %s", err);
    CHECK(csm_table_torque(t, 0, b, b, b, b, err, sizeof err) == CSM_OK, "an empty batch overlaps nothing: %s", err);
}

/* Issue: csm_payload was a public struct checked only by its table pointer; {table = t, gravity = 1} on a table
 * without a gravity basis overflowed the heap in eval_block (304 bytes, ASan). Now opaque: prepared by one open
 * table, for it alone. */
static void payload_handles(const char *path) {
    char err[256];
    csm_table *a = csm_table_open(path, err, sizeof err), *b = csm_table_open(path, err, sizeof err);
    int n = csm_table_dof(a);
    double q[64] = {0}, tau[64], plain[64];
    csm_payload *pa = NULL;
    CHECK(csm_table_prepare(a, NULL, NULL, &pa, err, sizeof err) == CSM_OK && pa, "prepare: %s", err);
    CHECK(csm_table_payload_torque(a, 1, q, q, q, pa, 0, tau, err, sizeof err) == CSM_OK, "its own table: %s", err);
    csm_table_torque(a, 1, q, q, q, plain, err, sizeof err);
    CHECK(!memcmp(tau, plain, sizeof(double) * (size_t)n), "no payload and the table's gravity is the plain torque");
    int rc = csm_table_payload_torque(b, 1, q, q, q, pa, 0, tau, err, sizeof err);
    CHECK(rc == CSM_EINVAL && strstr(err, "prepared for another table"), "another table's payload: %d %s", rc, err);
    /* the old public layout, filled by hand as the issue did: refused without reading past anything */
    struct {
        const csm_table *table;
        int payload, gravity;
        double stage[18], g[3];
    } forged = {a, 0, 1, {0}, {0.0, 0.0, -9.81}};
    rc = csm_table_payload_torque(a, 1, q, q, q, (const csm_payload *)&forged, 0, tau, err, sizeof err);
    CHECK(rc == CSM_EINVAL && strstr(err, "not a prepared payload"), "a hand-filled payload: %d %s", rc, err);
    rc = csm_table_payload_torque(a, 1, q, q, q, NULL, 0, tau, err, sizeof err);
    CHECK(rc == CSM_EINVAL && strstr(err, "payload is NULL"), "NULL payload: %d %s", rc, err);
    CHECK(csm_table_prepare(a, NULL, NULL, NULL, err, sizeof err) == CSM_EINVAL, "prepare into NULL");
    /* a table closed and another opened, at the same address or not: the payload is stale */
    const void *was = (const void *)a;
    csm_table_close(a);
    csm_table *c = csm_table_open(path, err, sizeof err);
    rc = csm_table_payload_torque(c, 1, q, q, q, pa, 0, tau, err, sizeof err);
    CHECK(rc == CSM_EINVAL && strstr(err, "or for one since closed"), "a payload of a closed table (reopened %s): %d %s",
          (const void *)c == was ? "at its address" : "elsewhere", rc, err);
    csm_payload_release(pa); /* after its table was closed: fine */
    csm_payload_release(NULL);
    csm_table_close(b);
    csm_table_close(c);
    /* a handle that is not an open table */
    static uint64_t junk[64];
    rc = csm_table_torque((const csm_table *)junk, 1, q, q, q, tau, err, sizeof err);
    CHECK(rc == CSM_EINVAL && strstr(err, "is not an open table"), "a bogus table handle: %d %s", rc, err);
    CHECK(csm_table_dof((const csm_table *)junk) == 0, "dof of a bogus handle");
    csm_table_close((csm_table *)junk); /* refused: not freed */
}

typedef struct {
    const csm_table *t;
    size_t b;
    const double *q;
    double *tau;
    atomic_int started, done;
    int rc;
} long_call_t;

static void *long_call(void *arg) {
    long_call_t *c = (long_call_t *)arg;
    char err[256];
    atomic_store(&c->started, 1);
    c->rc = csm_table_torque(c->t, c->b, c->q, c->q, c->q, c->tau, err, sizeof err);
    atomic_store(&c->done, 1);
    return NULL;
}

static void *close_it(void *arg) {
    csm_table_close((csm_table *)arg);
    return NULL;
}

/* Closing a table while another thread evaluates it: close waits for the call, which finishes with the right
 * values; a call that starts while close waits is refused. Without the wait the call
 * reads freed memory (ASan). */
static void close_while_evaluating(const char *path) {
    char err[256];
    size_t b = 400000;
    int n = 2;
    double *q = malloc(sizeof(double) * b * (size_t)n), *tau = malloc(sizeof(double) * b * (size_t)n),
           *want = malloc(sizeof(double) * b * (size_t)n);
    for (size_t i = 0; i < b * (size_t)n; i++) q[i] = 0.0002 * (double)(i % 1000); /* inside every joint's range */
    csm_table *t = csm_table_open(path, err, sizeof err);
    CHECK(csm_table_dof(t) == n, "a 2-joint table");
    csm_table_torque(t, b, q, q, q, want, err, sizeof err);
    long_call_t c = {t, b, q, tau, 0, 0, -1};
    pthread_t worker, closer;
    pthread_create(&worker, NULL, long_call, &c);
    while (!atomic_load(&c.started)) sched_yield();
    struct timespec pause = {0, 2000000};
    nanosleep(&pause, NULL);
    int refused = 0, seen = 0;
    /* No second close from another thread here: one that starts after the first has freed the table reads
     * freed memory, as any use after close does, and ThreadSanitizer rightly reports the two as unordered. */
    if (!atomic_load(&c.done)) {
        pthread_create(&closer, NULL, close_it, t);
        /* close is now waiting for the worker's call, which holds the table for a good while yet */
        for (int i = 0; i < 2000 && !refused && !atomic_load(&c.done); i++) {
            int rc = csm_table_torque(t, 0, q, q, q, tau, err, sizeof err);
            seen++;
            refused = rc == CSM_EINVAL && strstr(err, "being closed") != NULL;
            if (!refused) nanosleep(&(struct timespec){0, 100000}, NULL);
        }
        pthread_join(closer, NULL);
    } else {
        csm_table_close(t);
    }
    pthread_join(worker, NULL);
    CHECK(c.rc == CSM_OK && !memcmp(tau, want, sizeof(double) * b * (size_t)n),
          "the call in flight during close: rc %d, %s", c.rc, c.rc ? "" : "values differ");
    CHECK(refused, "a call while close waited was not refused (%d tries)", seen);
    free(q);
    free(tau);
    free(want);
}

/* Issue: a payload inertia of 1e308 was accepted by libcsm and made the server fail (LinAlgError). Every payload of
 * PAYLOADS (tests/data/payloads.expected: Python's Payload on each) gets Python's verdict: refused word for word,
 * or accepted (then refused only because this table has no payload terms). */
static void payload_verdicts(const csm_table *t, const char *path) {
    FILE *f = fopen(path, "r");
    CHECK(f, "cannot open %s", path);
    if (!f) return;
    char word[64], said[512], err[512];
    int cases = 0, refused = 0;
    double v[10];
    while (fscanf(f, "%63s", word) == 1 && !strcmp(word, "payload") && !read_doubles(f, v, 10)) {
        if (fscanf(f, " %511[^\n]", said) != 1) break;
        cases++;
        csm_payload *p = NULL;
        int rc = csm_table_prepare(t, v, NULL, &p, err, sizeof err);
        if (!strcmp(said, "ok")) {
            CHECK(rc == CSM_EINVAL && strstr(err, "has no payload terms"), "case %d: Python accepts, libcsm says %s",
                  cases, err);
        } else {
            refused++;
            CHECK(rc == CSM_EINVAL && !strcmp(err, said), "case %d: Python says '%s', libcsm '%s'", cases, said,
                  rc ? err : "ok");
        }
        CHECK(p == NULL, "case %d: a refused payload was handed out", cases);
    }
    fclose(f);
    CHECK(cases >= 16 && refused >= 10, "only %d payload cases (%d refused)", cases, refused);
}

int main(int argc, char **argv) {
    if (argc != 3 && argc != 4) {
        fprintf(stderr, "usage: test_table TABLE EXPECTED [PAYLOADS]\n");
        return 2;
    }
    char err[256];
    /* the golden bits are the interpreter's: a generated kernel in this user's cache must not serve here */
    setenv("CSM_KERNEL", "interpreted", 1);
    csm_table *t = csm_table_open(argv[1], err, sizeof err);
    CHECK(t, "open: %s", err);
    if (!t) return 1;
    CHECK(!strcmp(csm_table_evaluator(t), "interpreted") &&
              !strcmp(csm_table_evaluator_reason(t), "interpreter: CSM_KERNEL=interpreted"),
          "evaluator %s: %s", csm_table_evaluator(t), csm_table_evaluator_reason(t));
    CHECK(!csm_table_evaluator(NULL) && !csm_table_evaluator_reason(NULL), "a NULL table has no evaluator");
    golden(t, argv[2]);
    no_allocation(t);
    concurrent(argv[1]);
    errors(t, argv[1]);
    aliasing(t);
    payload_handles(argv[1]);
    close_while_evaluating(argv[1]);
    duplicate_coefficient(argv[1]);
    hostile_sizes(argv[1]);
    hostile_paths(argv[1]);
    if (argc == 4) payload_verdicts(t, argv[3]);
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
    printf("libcsm: %d golden cases bit for bit, no allocation, concurrent readers, errors, aliasing, payload handles, "
           "close while evaluating, crafted plans, hostile sizes and paths: ok\n",
           n_cases);
    return 0;
}
