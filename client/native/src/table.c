/* libcsm, in process: open a table file, validate its compiled plan, and evaluate it with the shared kernel
 * (client/kernel/csm_kernel.c). Evaluation takes a workspace from the table's pool, each allocated by the first call that
 * leases it and kept until close: after that no allocation, and no lock. */
#include <errno.h>
#include <fcntl.h>
#include <math.h>
#include <stdarg.h>
#include <stdatomic.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/stat.h>
#include <time.h>
#include <unistd.h>

#include "csm.h"
#include "csm_kernel.h"
#include "csm_plan.h"
#include "generated.h"

#define MAX_HEADER (100u * 1024u * 1024u)
#define CSM_PI 3.14159265358979323846

/* One set of kernel inputs: the table's axes and a subset of its groups. */
typedef struct {
    int64_t n_groups;
    int64_t *gi, *gstart;
    uint64_t *groups;
} subplan;

/* ALL: the robot's own terms; WITH_PAYLOAD: and the kinematic terms; WITH_GRAVITY: J, C and G per unit gravity
 * vector (not the robot's G); LOADED: J, C, the kinematic terms and G per unit gravity vector. */
enum { ALL = 0, ONLY_G, ONLY_J, ONLY_C, WITH_PAYLOAD, WITH_GRAVITY, LOADED, SUBPLANS };

/* What the first word of an open table and of a prepared payload hold: a handle that is neither (closed, released,
 * or not one at all) is refused where the memory still says so. */
#define TABLE_MAGIC 0x454c4241544d5343ull   /* "CSMTABLE" */
#define PAYLOAD_MAGIC 0x44414f4c594150ull  /* "PAYLOAD" */

struct csm_table {
    atomic_uint_least64_t magic; /* TABLE_MAGIC while open */
    uint64_t serial;             /* unique to this open: what a prepared payload is matched against */
    atomic_int active;           /* calls in flight, which csm_table_close waits for */
    atomic_int closing;          /* set by csm_table_close: a call that starts now is refused */
    void *file; /* the whole file, 8-byte aligned */
    size_t file_len;
    char checksum[72]; /* the header's "sha256:<64 hex>", or empty (csm_table_checksum) */
    csm_plan plan;
    subplan sub[SUBPLANS];
    int64_t n, tri, width, max_corners, max_entries;
    size_t coefficients, scratch_bytes;
    int kinematic, unit_gravity; /* whether the plan holds the kinematic terms, and G per unit gravity vector */
    /* workspaces: kernel scratch, then a block of zero accelerations (coriolis) */
    int readers;
    size_t work_bytes;
    char **slots;      /* readers workspaces, NULL until a call first leases the slot; slot k is touched only by
                        * the holder of busy[k] */
    atomic_flag *busy;
    atomic_size_t misses;
    csm_generated *gen;          /* the table's generated kernel (its robot's own torque), or NULL */
    char evaluator_reason[600]; /* csm_table_evaluator_reason */
};

/* A payload and gravity vector prepared for one open table (csm_table_prepare). */
struct csm_payload {
    uint64_t magic;  /* PAYLOAD_MAGIC until released */
    uint64_t serial; /* the table's */
    int payload, gravity; /* whether it holds a payload, and a gravity vector other than the table's */
    double stage[18], g[3];
};

static atomic_uint_least64_t serials = 1;

/* The table's checksum as its header states it: the metadata's "checksum" key, which appears in the header as
 * the escaped text \"checksum\": \"sha256:<64 hex>\" (the metadata is a JSON string within the header's JSON,
 * so a value that merely contains those words is escaped twice and cannot match). Exactly one match, or empty. */
static void header_checksum(const char *h, size_t len, char out[72]) {
    static const char key[] = "\\\"checksum\\\": \\\"sha256:";
    const size_t klen = sizeof key - 1;
    int found = 0;
    out[0] = 0;
    for (size_t i = 0; i + klen + 66 <= len; i++) {
        if (memcmp(h + i, key, klen) != 0) continue;
        const char *d = h + i + klen;
        int hex = 1;
        for (int k = 0; k < 64; k++) hex &= (d[k] >= '0' && d[k] <= '9') || (d[k] >= 'a' && d[k] <= 'f');
        if (!hex || d[64] != '\\' || d[65] != '"' || found++) {
            out[0] = 0;
            return;
        }
        memcpy(out, "sha256:", 7);
        memcpy(out + 7, d, 64);
        out[71] = 0;
    }
}

static const char *NAMES[] = {"CSM_OK", "CSM_EINVAL", "CSM_ERANGE", "CSM_ERESULT", "CSM_ESINGULAR", "CSM_EFORMAT",
                              "CSM_EIO", "CSM_ENOMEM", "CSM_ETIMEOUT", "CSM_ESERVER", "CSM_ECHECKSUM", "CSM_ECONNECT",
                              "CSM_EAMBIGUOUS"};

const char *csm_strerror(int code) {
    if (code < 0 || code >= (int)(sizeof NAMES / sizeof *NAMES)) return "CSM_EUNKNOWN";
    return NAMES[code];
}

static int fail(int code, char *err, size_t err_len, const char *fmt, ...) {
    if (err && err_len) {
        va_list ap;
        va_start(ap, fmt);
        vsnprintf(err, err_len, fmt, ap);
        va_end(ap);
    }
    return code;
}

static void subplan_free(subplan *s) {
    free(s->gi);
    free(s->gstart);
    free(s->groups);
}

/* Whether a group of this quantity code belongs to a subplan. A lagrangian plan has no C: its velocity terms
 * come from J's groups, so ONLY_C (coriolis) is J's groups, which the kernel then evaluates for h. */
static int in_subplan(int which, int64_t quantity, int64_t lagrangian) {
    if (which == ONLY_C && lagrangian) return quantity == 1;
    switch (which) {
    case ALL: return quantity <= 2;
    case WITH_PAYLOAD: return quantity <= CSM_KINEMATICS;
    case WITH_GRAVITY: return quantity == 1 || quantity == 2 || quantity > CSM_KINEMATICS;
    case LOADED: return quantity >= 1;
    default: return quantity == which - 1;
    }
}

/* The kernel inputs of one subplan's groups. */
static int subplan_build(subplan *s, const csm_plan *p, int which) {
    int64_t n = p->n, tri = n * (n + 1) / 2, own = n + tri + n * tri, count = 0, ints = 1;
    int64_t offsets[CSM_QUANTITIES] = {0, n, n + tri, own, own + 6 * n + 9, own + 7 * n + 9, own + 8 * n + 9};
    for (int64_t g = 0; g < p->n_groups; g++)
        if (in_subplan(which, p->groups[g].quantity, p->lagrangian)) {
            count++;
            ints += 4 + p->groups[g].d;
        }
    s->n_groups = count;
    s->gi = (int64_t *)calloc((size_t)ints, sizeof(int64_t));
    s->gstart = (int64_t *)calloc((size_t)(count + 1), sizeof(int64_t));
    s->groups = (uint64_t *)calloc((size_t)(7 * (count + 1)), sizeof(uint64_t));
    if (!s->gi || !s->gstart || !s->groups) return -1;
    int64_t at = 0, k = 0;
    for (int64_t g = 0; g < p->n_groups; g++) {
        const csm_plan_group *gr = p->groups + g;
        if (!in_subplan(which, gr->quantity, p->lagrangian)) continue;
        s->gstart[k] = at;
        s->gi[at++] = offsets[gr->quantity];
        s->gi[at++] = gr->e;
        s->gi[at++] = gr->d;
        for (int64_t c = 0; c < gr->d; c++) s->gi[at++] = gr->axes[c];
        s->gi[at++] = gr->nrows;
        uint64_t *gp = s->groups + 7 * k;
        gp[0] = (uint64_t)(uintptr_t)gr->vals;
        gp[1] = (uint64_t)(uintptr_t)gr->entries;
        gp[2] = (uint64_t)(uintptr_t)gr->factors; /* never null: the mark of a coefficient group */
        gp[3] = (uint64_t)(uintptr_t)gr->colptr;
        gp[4] = (uint64_t)(uintptr_t)gr->rowidx;
        gp[5] = 0; /* float64 */
        /* on a coefficient group: a lagrangian J group, which also gives the velocity terms (C, or Jdot qd and
         * grad(qd^T J qd)); not for inertia, which needs J's values alone */
        gp[6] = p->lagrangian && gr->quantity == 1 && which != ONLY_J;
        k++;
    }
    return 0;
}

/* Per-call buffers beyond the kernel's scratch [doubles]: a block of zero accelerations (coriolis). The packed
 * terms of a block (terms, inertia, gravity) go in the kernel's own packed block (csm_work_packed). */
static size_t work_extra(int64_t n) { return (size_t)(CSM_BLOCK * n); }

static void table_free(csm_table *t) {
    csm_generated_close(t->gen);
    for (int k = 0; k < SUBPLANS; k++) subplan_free(&t->sub[k]);
    csm_plan_release(&t->plan);
    free(t->file);
    if (t->slots)
        for (int k = 0; k < t->readers; k++) free(t->slots[k]);
    free(t->slots);
    free((void *)t->busy);
    free(t);
}

void csm_table_close(csm_table *t) {
    if (!t || atomic_load_explicit(&t->magic, memory_order_relaxed) != TABLE_MAGIC) return;
    /* Calls in flight finish first; one that starts from here on is refused (see enter). Of two threads closing
     * one table at once, the second returns here and the first frees it. */
    if (atomic_exchange(&t->closing, 1)) return;
    while (atomic_load(&t->active) > 0) {
        struct timespec pause = {0, 100000};
        nanosleep(&pause, NULL);
    }
    atomic_store_explicit(&t->magic, 0, memory_order_relaxed);
    table_free(t);
}

static int read_file(const char *path, void **out, size_t *len, char *err, size_t err_len) {
    /* non-blocking, so that a FIFO is refused rather than waited on; a directory or a device has no size to read */
    int fd = open(path, O_RDONLY | O_CLOEXEC | O_NONBLOCK);
    if (fd < 0) return fail(CSM_EIO, err, err_len, "%s: cannot open table file: %s", path, strerror(errno));
    struct stat st;
    if (fstat(fd, &st) != 0 || !S_ISREG(st.st_mode)) {
        close(fd);
        return fail(CSM_EIO, err, err_len, "%s: not a regular file, expected a table file", path);
    }
    size_t size = (size_t)st.st_size;
    /* 8-byte aligned: the plan's sections are read in place */
    void *buf = size < SIZE_MAX - 8 ? malloc(size + 8) : NULL;
    if (!buf) {
        close(fd);
        return fail(CSM_ENOMEM, err, err_len, "%s: %zu bytes: out of memory", path, size);
    }
    size_t got = 0;
    while (got < size) {
        ssize_t r = read(fd, (char *)buf + got, size - got);
        if (r < 0 && errno == EINTR) continue;
        if (r <= 0) break;
        got += (size_t)r;
    }
    close(fd);
    if (got != size) {
        free(buf);
        return fail(CSM_EIO, err, err_len, "%s: read %zu of %zu bytes", path, got, size);
    }
    *out = buf;
    *len = size;
    return 0;
}

/* The table's generated kernel from this user's cache, as CSM_KERNEL says (generated.c), else the interpreter;
 * evaluator_reason says which, and why. */
static void attach_generated(csm_table *t, const uint8_t *plan_sha256) {
    int mode = csm_generated_mode();
    char why[500];
    if (mode == CSM_GEN_INTERPRETED || mode == CSM_GEN_NUMPY) {
        snprintf(t->evaluator_reason, sizeof t->evaluator_reason, "interpreter: CSM_KERNEL=%s",
                 mode == CSM_GEN_NUMPY ? "numpy (libcsm has no numpy evaluator)" : "interpreted");
        return;
    }
    if (mode == CSM_GEN_AUTO && t->coefficients > CSM_GEN_MAX_COEFFICIENTS) {
        snprintf(t->evaluator_reason, sizeof t->evaluator_reason,
                 "interpreter: %zu coefficients, more than the generated kernel's bound of %d (CSM_KERNEL=generated "
                 "loads one anyway)",
                 t->coefficients, CSM_GEN_MAX_COEFFICIENTS);
        return;
    }
    t->gen = csm_generated_open(plan_sha256, t->n, why, sizeof why);
    snprintf(t->evaluator_reason, sizeof t->evaluator_reason, "%s%s", t->gen ? "" : "interpreter: ", why);
}

static int default_readers(void) {
    long cpus = sysconf(_SC_NPROCESSORS_ONLN);
    return cpus > 2 ? (int)(2 * cpus) : 4;
}

csm_table *csm_table_open(const char *path, char *err, size_t err_len) {
    return csm_table_open_readers(path, default_readers(), err, err_len);
}

static csm_table *table_open(const char *path, int readers, int *code, char *err, size_t err_len);

csm_table *csm_table_open_readers(const char *path, int readers, char *err, size_t err_len) {
    int code;
    return table_open(path, readers, &code, err, err_len);
}

int csm_table_load(const char *path, int readers, csm_table **out, char *err, size_t err_len) {
    if (!out) return fail(CSM_EINVAL, err, err_len, "out is NULL, expected where to store the table");
    int code = CSM_OK;
    *out = table_open(path, readers ? readers : default_readers(), &code, err, err_len);
    return *out ? CSM_OK : code;
}

/* The open of csm_table_load: NULL with the error code in *code (a file that cannot be read is CSM_EIO, one that is
 * not a valid table CSM_EFORMAT). */
static csm_table *table_open(const char *path, int readers, int *code, char *err, size_t err_len) {
    if (!path) {
        *code = fail(CSM_EINVAL, err, err_len, "path is NULL, expected a table file");
        return NULL;
    }
    if (readers < 1 || readers > 4096) {
        *code = fail(CSM_EINVAL, err, err_len, "readers = %d, expected 1 to 4096", readers);
        return NULL;
    }
    csm_table *t = (csm_table *)calloc(1, sizeof *t);
    if (!t) {
        *code = fail(CSM_ENOMEM, err, err_len, "out of memory");
        return NULL;
    }
    atomic_init(&t->magic, 0);
    atomic_init(&t->active, 0);
    atomic_init(&t->closing, 0);
    atomic_init(&t->misses, 0);
    if ((*code = read_file(path, &t->file, &t->file_len, err, err_len))) goto fail;
    const uint8_t *b = (const uint8_t *)t->file;
    uint64_t header = 0;
    if (t->file_len < 8) {
        *code = fail(CSM_EFORMAT, err, err_len, "%s: %zu bytes, too short for a table header", path, t->file_len);
        goto fail;
    }
    memcpy(&header, b, 8);
    if (header > t->file_len - 8 || header > MAX_HEADER || header % 8) {
        *code = fail(CSM_EFORMAT, err, err_len, "%s: header length %llu, expected a multiple of 8 within the file (%zu bytes)",
             path, (unsigned long long)header, t->file_len);
        goto fail;
    }
    if (memchr(b + 8, 0, (size_t)header)) {
        *code = fail(CSM_EFORMAT, err, err_len, "%s: header holds a NUL byte, expected JSON text", path);
        goto fail;
    }
    size_t start = 8 + (size_t)header;
    header_checksum((const char *)b + 8, (size_t)header, t->checksum);
    if (t->file_len - start < 16 || memcmp(b + start, CSM_PLAN_MAGIC, 8) != 0) {
        *code = fail(CSM_EFORMAT, err, err_len,
             "%s: no compiled plan at the start of the data buffer; libcsm reads exact tables of format version 3 "
             "and later (rebuild the table with tablegen build, or add a plan with tablegen plan)",
             path);
        goto fail;
    }
    uint64_t plan_len;
    memcpy(&plan_len, b + start + 8, 8);
    if (plan_len > t->file_len - start) {
        *code = fail(CSM_EFORMAT, err, err_len, "%s: table plan of %llu bytes runs past the end of the file", path,
             (unsigned long long)plan_len);
        goto fail;
    }
    char perr[400];
    int rc = csm_plan_parse(b + start, (size_t)plan_len, &t->plan, perr, sizeof perr);
    if (rc) {
        *code = fail(rc == -2 ? CSM_ENOMEM : CSM_EFORMAT, err, err_len, "%s: %s", path, rc == -2 ? "out of memory" : perr);
        goto fail;
    }
    int64_t n = t->plan.n;
    t->n = n;
    t->tri = n * (n + 1) / 2;
    t->width = n + t->tri + n * t->tri;
    t->max_corners = t->plan.max_rows;
    t->max_entries = t->plan.max_entries;
    for (int64_t g = 0; g < t->plan.n_groups; g++) {
        int64_t code = t->plan.groups[g].quantity;
        if (code <= 2) t->coefficients += (size_t)t->plan.groups[g].nnz;
        t->kinematic |= code == CSM_KINEMATICS;
        t->unit_gravity |= code > CSM_KINEMATICS;
    }
    for (int k = 0; k < SUBPLANS; k++)
        if (subplan_build(&t->sub[k], &t->plan, k)) {
            *code = fail(CSM_ENOMEM, err, err_len, "out of memory");
            goto fail;
        }
    /* csm_plan_parse bounds this by CSM_MAX_WORK_BYTES; nothing is allocated for it until a call needs it */
    t->scratch_bytes = (t->kinematic || t->unit_gravity ? csm_work_bytes_loaded : csm_work_bytes)(
        n, t->plan.n_axes, t->plan.axi, t->max_corners, t->max_entries);
    t->work_bytes = t->scratch_bytes + sizeof(double) * work_extra(n);
    t->work_bytes = (t->work_bytes + 63) & ~(size_t)63;
    t->readers = readers;
    t->slots = (char **)calloc((size_t)readers, sizeof(char *));
    t->busy = (atomic_flag *)calloc((size_t)readers, sizeof(atomic_flag));
    if (!t->slots || !t->busy) {
        *code = fail(CSM_ENOMEM, err, err_len, "out of memory for a pool of %d workspaces", readers);
        goto fail;
    }
    for (int k = 0; k < readers; k++) atomic_flag_clear(&t->busy[k]);
    attach_generated(t, b + start + 16); /* the sha256 the stored plan states, which csm_plan_parse checked */
    t->serial = atomic_fetch_add(&serials, 1);
    atomic_store(&t->magic, TABLE_MAGIC);
    return t;
fail:
    table_free(t);
    return NULL;
}

/* Whether t is an open table, as far as its memory tells: NULL, a closed table (until its memory is reused) and a
 * pointer to anything else are not. */
static int is_open(const csm_table *t) {
    return t && atomic_load_explicit(&((csm_table *)t)->magic, memory_order_relaxed) == TABLE_MAGIC;
}

int csm_table_dof(const csm_table *t) { return is_open(t) ? (int)t->n : 0; }
const char *csm_table_robot(const csm_table *t) { return is_open(t) ? t->plan.robot : NULL; }
const char *csm_table_checksum(const csm_table *t) { return is_open(t) && t->checksum[0] ? t->checksum : NULL; }
const char *csm_table_joint_name(const csm_table *t, int i) {
    return is_open(t) && i >= 0 && i < t->n ? t->plan.joints[i] : NULL;
}
int csm_table_range(const csm_table *t, int i, double *lower, double *upper) {
    if (!is_open(t) || i < 0 || i >= t->n) return CSM_EINVAL;
    if (lower) *lower = t->plan.bounds[2 * i];
    if (upper) *upper = t->plan.bounds[2 * i + 1];
    return CSM_OK;
}
int csm_table_drive(const csm_table *t, int i, double *armature, double *viscous, double *coulomb_pos,
                    double *coulomb_neg) {
    if (!is_open(t) || i < 0 || i >= t->n) return CSM_EINVAL;
    const double *d = t->plan.drives;
    if (armature) *armature = d[i];
    if (viscous) *viscous = d[t->n + i];
    if (coulomb_pos) *coulomb_pos = d[2 * t->n + i];
    if (coulomb_neg) *coulomb_neg = d[3 * t->n + i];
    return CSM_OK;
}
size_t csm_table_coefficients(const csm_table *t) { return is_open(t) ? t->coefficients : 0; }
int csm_table_readers(const csm_table *t) { return is_open(t) ? t->readers : 0; }
size_t csm_table_pool_misses(const csm_table *t) { return is_open(t) ? atomic_load(&((csm_table *)t)->misses) : 0; }
size_t csm_table_workspace_bytes(const csm_table *t) { return is_open(t) ? t->work_bytes : 0; }
const char *csm_table_evaluator(const csm_table *t) {
    return !is_open(t) ? NULL : t->gen ? "generated" : "interpreted";
}
const char *csm_table_evaluator_reason(const csm_table *t) { return is_open(t) ? t->evaluator_reason : NULL; }

/* ---- evaluation ------------------------------------------------------------------------------------------ */

typedef struct {
    char *mem;
    int slot; /* -1: allocated for this call */
} lease;

static int acquire(const csm_table *tc, lease *l) {
    csm_table *t = (csm_table *)tc;
    for (int k = 0; k < t->readers; k++)
        if (!atomic_flag_test_and_set_explicit(&t->busy[k], memory_order_acquire)) {
            if (!t->slots[k]) { /* the slot's first lease: its workspace, kept until close */
                t->slots[k] = (char *)aligned_alloc(64, t->work_bytes);
                if (!t->slots[k]) {
                    atomic_flag_clear_explicit(&t->busy[k], memory_order_release);
                    return -1;
                }
            }
            l->slot = k;
            l->mem = t->slots[k];
            return 0;
        }
    atomic_fetch_add(&t->misses, 1);
    l->slot = -1;
    l->mem = (char *)aligned_alloc(64, t->work_bytes);
    return l->mem ? 0 : -1;
}

/* Where a lease's buffers start beyond the kernel's scratch. */
static double *extra(const csm_table *t, const lease *l) {
    return (double *)(l->mem + t->scratch_bytes);
}

/* A call's hold on its table, taken before it reads anything of it: refused for a handle that is not an open table,
 * and for a table being closed, whose csm_table_close waits for the calls that hold it. */
static int enter(const csm_table *tc, char *err, size_t err_len) {
    csm_table *t = (csm_table *)tc;
    if (!t) return fail(CSM_EINVAL, err, err_len, "table is NULL");
    if (!is_open(t))
        return fail(CSM_EINVAL, err, err_len, "table %p is not an open table (closed, or not from csm_table_open)",
                    (const void *)t);
    atomic_fetch_add(&t->active, 1);
    if (atomic_load(&t->closing)) {
        atomic_fetch_sub(&t->active, 1);
        return fail(CSM_EINVAL, err, err_len, "table is being closed by another thread");
    }
    return CSM_OK;
}

static void leave(const csm_table *t) { atomic_fetch_sub(&((csm_table *)t)->active, 1); }

/* The end of a call that began (begin returned CSM_OK): its workspace back, its hold on the table released. */
static void finish(const csm_table *tc, lease *l) {
    csm_table *t = (csm_table *)tc;
    if (l->mem) {
        if (l->slot >= 0)
            atomic_flag_clear_explicit(&t->busy[l->slot], memory_order_release);
        else
            free(l->mem);
    }
    leave(t);
}

static int check_args(const csm_table *t, size_t batch, const double *const *in, const char *const *names, int k,
                      char *err, size_t err_len) {
    if (batch > (size_t)INT64_MAX / (size_t)(t->n * t->n * t->n + 1))
        return fail(CSM_EINVAL, err, err_len, "batch of %zu states is too large", batch);
    for (int a = 0; a < k; a++) {
        if (!in[a]) return fail(CSM_EINVAL, err, err_len, "%s is NULL, expected %zu x %lld doubles", names[a], batch, (long long)t->n);
        for (size_t s = 0; s < batch; s++)
            for (int64_t j = 0; j < t->n; j++) {
                double x = in[a][s * (size_t)t->n + (size_t)j];
                if (!isfinite(x))
                    return fail(CSM_EINVAL, err, err_len, "%s[%zu, %lld] (joint '%s') is %g, expected a finite number",
                                names[a], s, (long long)j, t->plan.joints[j], x);
            }
    }
    return CSM_OK;
}

/* An output of a call: where, doubles per state (a power of n), and its name for messages. */
typedef struct {
    const void *p;
    int power;
    const char *name;
} output;

/* The bytes of batch states of n^power doubles, saturated: arrays that large cannot exist. */
static size_t span(const csm_table *t, size_t batch, int power) {
    size_t per = sizeof(double) * (size_t)(power == 1 ? t->n : power == 2 ? t->n * t->n : t->n * t->n * t->n);
    return batch > SIZE_MAX / per ? SIZE_MAX : batch * per;
}

static int overlap(const void *a, size_t la, const void *b, size_t lb) {
    if (!a || !b || !la || !lb) return 0;
    uintptr_t ua = (uintptr_t)a, ub = (uintptr_t)b;
    return ua <= ub ? ub - ua < la : ua - ub < lb;
}

/* Outputs are written while inputs are still read (tau of joint i before qdd of joint j > i, say), so an output that
 * shares memory with an input or another output would give wrong values: refused, as csm.h says. */
static int check_disjoint(const csm_table *t, size_t batch, const double *const *in, const char *const *names, int k,
                          const output *out, int m, char *err, size_t err_len) {
    for (int o = 0; o < m; o++) {
        size_t lo = span(t, batch, out[o].power);
        for (int a = 0; a < k; a++)
            if (overlap(out[o].p, lo, in[a], span(t, batch, 1)))
                return fail(CSM_EINVAL, err, err_len,
                            "%s overlaps %s: an output must not share memory with an input or another output",
                            out[o].name, names[a]);
        for (int b = 0; b < o; b++)
            if (overlap(out[o].p, lo, out[b].p, span(t, batch, out[b].power)))
                return fail(CSM_EINVAL, err, err_len,
                            "%s overlaps %s: an output must not share memory with an input or another output",
                            out[o].name, out[b].name);
    }
    return CSM_OK;
}

/* A call's common start: a hold on the table, its inputs checked, its outputs (the first one at least, when
 * `required`) not NULL and disjoint from the inputs and each other, and a workspace leased when `work`. Returns
 * CSM_OK, after which the call ends with finish(); l->mem is NULL for an empty batch, which has nothing to do. */
static int begin(const csm_table *t, size_t batch, const double *const *in, const char *const *names, int k,
                 const output *out, int m, int required, int work, lease *l, char *err, size_t err_len) {
    l->mem = NULL;
    int rc = enter(t, err, err_len);
    if (rc) return rc;
    rc = check_args(t, batch, in, names, k, err, err_len);
    if (!rc && required && !out[0].p) rc = fail(CSM_EINVAL, err, err_len, "the output is NULL");
    if (!rc) rc = check_disjoint(t, batch, in, names, k, out, m, err, err_len);
    if (!rc && work && batch > 0 && acquire(t, l)) rc = fail(CSM_ENOMEM, err, err_len, "out of memory for a workspace");
    if (rc) leave(t);
    return rc;
}

/* The kernel's error as the Python Table words it. */
static int kernel_error(const csm_table *t, int rc, size_t batch, int64_t state, int64_t axis, const double *q,
                        const char *what, char *err, size_t err_len) {
    char where[48] = "";
    if (batch > 1) snprintf(where, sizeof where, " (state %lld)", (long long)state);
    if (rc == 1) {
        const int64_t *ai = t->plan.axi + 5 * axis;
        const double *ad = t->plan.axd + 2 * axis;
        return fail(CSM_ERANGE, err, err_len, "joint '%s' q=%.6g outside table range [%.6g, %.6g]%s",
                    t->plan.joints[ai[0]], q[state * t->n + ai[0]], ad[0], ad[1], where);
    }
    if (rc == 4)
        return fail(CSM_ERANGE, err, err_len, "joint '%s' q=%.6g outside table range [%.6g, %.6g]%s",
                    t->plan.joints[axis], q[state * t->n + axis], t->plan.bounds[2 * axis],
                    t->plan.bounds[2 * axis + 1], where);
    if (rc == 5)
        return fail(CSM_ERESULT, err, err_len,
                    "state %lld: %s is not finite (float64 overflow); its velocities or accelerations are too large "
                    "for this robot",
                    (long long)state, what);
    if (rc == 6) return fail(CSM_ESINGULAR, err, err_len, "state %lld: the mass matrix is not positive definite", (long long)state);
    return fail(CSM_ENOMEM, err, err_len, "kernel failed with code %d", rc);
}

/* Whether a prepared payload is one for this open table; else the error. */
static int check_payload(const csm_table *t, const csm_payload *pl, char *err, size_t err_len) {
    if (!pl) return fail(CSM_EINVAL, err, err_len, "payload is NULL, expected one from csm_table_prepare");
    if (pl->magic != PAYLOAD_MAGIC)
        return fail(CSM_EINVAL, err, err_len,
                    "payload %p is not a prepared payload (released, or not from csm_table_prepare)", (const void *)pl);
    if (pl->serial != t->serial)
        return fail(CSM_EINVAL, err, err_len,
                    "payload was prepared for another table, or for one since closed; prepare it for this one "
                    "(csm_table_prepare)");
    /* prepare refused these for this table; checked again because evaluation would read past the packed terms */
    if ((pl->payload && !t->kinematic) || (pl->gravity && !t->unit_gravity))
        return fail(CSM_EINVAL, err, err_len, "payload needs terms this table's plan does not have");
    return CSM_OK;
}

/* Torques of one subplan; with a prepared payload or gravity vector (pl, or NULL), of the subplan they need. */
static int torque_of(const csm_table *t, int which, size_t batch, const double *q, const double *qd,
                     const double *qdd, int rigid, const csm_payload *pl, double *tau, void *work, int64_t *bs,
                     int64_t *ba) {
    const csm_plan *p = &t->plan;
    if (pl && (pl->payload || pl->gravity)) {
        const subplan *s = &t->sub[pl->payload ? (pl->gravity ? LOADED : WITH_PAYLOAD) : WITH_GRAVITY];
        return csm_torque_loaded_ws((int64_t)batch, t->n, q, qd, qdd, p->domain, p->n_axes, p->axd, p->axi,
                                    s->n_groups, s->gi, s->gstart, s->groups, t->max_corners, t->max_entries,
                                    p->drives, rigid, pl->payload ? pl->stage : NULL, pl->gravity ? pl->g : NULL,
                                    tau, bs, ba, work);
    }
    if (which == ALL && t->gen) { /* the same checks, codes and (state, axis) as the interpreter's */
        int64_t bad[2] = {0, 0};
        int rc = t->gen->torque((int64_t)batch, t->n, q, qd, qdd, rigid, tau, bad);
        *bs = bad[0];
        *ba = bad[1];
        return rc;
    }
    const subplan *s = &t->sub[which];
    return csm_torque_ws((int64_t)batch, t->n, t->n, q, qd, qdd, p->domain, p->n_axes, p->axd, p->axi, s->n_groups,
                         s->gi, s->gstart, s->groups, t->max_corners, t->max_entries, p->drives, rigid, tau, bs, ba,
                         work);
}

static int packed_of(const csm_table *t, int which, size_t batch, const double *q, double *out, void *work,
                     int64_t *bs, int64_t *ba) {
    const csm_plan *p = &t->plan;
    const subplan *s = &t->sub[which];
    return csm_packed_ws((int64_t)batch, t->n, q, p->domain, p->n_axes, p->axd, p->axi, s->n_groups, s->gi, s->gstart,
                         s->groups, t->max_corners, t->max_entries, out, t->width, bs, ba, work);
}

static int torque_call(const csm_table *t, int which, size_t batch, const double *q, const double *qd,
                       const double *qdd, int rigid, const csm_payload *pl, int with_payload, double *tau,
                       const char *what, char *err, size_t err_len) {
    const double *in[3] = {q, qd, qdd};
    static const char *names[3] = {"q", "qd", "qdd"};
    output out[1] = {{tau, 1, "tau"}};
    lease l;
    int rc = begin(t, batch, in, names, 3, out, 1, 1, 1, &l, err, err_len);
    if (rc) return rc;
    if (with_payload) rc = check_payload(t, pl, err, err_len);
    int64_t bs = 0, ba = 0;
    int krc = rc || !l.mem ? 0 : torque_of(t, which, batch, q, qd, qdd, rigid, pl, tau, l.mem, &bs, &ba);
    if (krc) rc = kernel_error(t, krc, batch, bs, ba, q, what, err, err_len);
    finish(t, &l);
    return rc;
}

int csm_table_torque(const csm_table *t, size_t batch, const double *q, const double *qd, const double *qdd,
                     double *tau, char *err, size_t err_len) {
    return torque_call(t, ALL, batch, q, qd, qdd, 0, NULL, 0, tau, "tau", err, err_len);
}

int csm_table_rigid_torque(const csm_table *t, size_t batch, const double *q, const double *qd,
                           const double *qdd, double *tau, char *err, size_t err_len) {
    return torque_call(t, ALL, batch, q, qd, qdd, 1, NULL, 0, tau, "tau", err, err_len);
}

/* ---- payloads and gravity vectors ---------------------------------------------------------------------- */

/* Eigenvalues of a symmetric 3 x 3 matrix, ascending (the trigonometric method). */
static void eigenvalues3(const double *a, double *ev) {
    double p1 = a[1] * a[1] + a[2] * a[2] + a[5] * a[5], q = (a[0] + a[4] + a[8]) / 3.0;
    if (p1 == 0.0) {
        ev[0] = a[0], ev[1] = a[4], ev[2] = a[8];
    } else {
        double p2 = (a[0] - q) * (a[0] - q) + (a[4] - q) * (a[4] - q) + (a[8] - q) * (a[8] - q) + 2.0 * p1;
        double p = sqrt(p2 / 6.0), bm[9];
        for (int i = 0; i < 9; i++) bm[i] = (a[i] - (i % 4 == 0 ? q : 0.0)) / p;
        double r = (bm[0] * (bm[4] * bm[8] - bm[5] * bm[7]) - bm[1] * (bm[3] * bm[8] - bm[5] * bm[6]) +
                    bm[2] * (bm[3] * bm[7] - bm[4] * bm[6])) /
                   2.0;
        double phi = r <= -1.0 ? CSM_PI / 3.0 : (r >= 1.0 ? 0.0 : acos(r) / 3.0);
        ev[2] = q + 2.0 * p * cos(phi);
        ev[0] = q + 2.0 * p * cos(phi + 2.0 * CSM_PI / 3.0);
        ev[1] = 3.0 * q - ev[0] - ev[2];
    }
    for (int i = 0; i < 2; i++) /* sort */
        for (int j = 0; j < 2 - i; j++)
            if (ev[j] > ev[j + 1]) {
                double x = ev[j];
                ev[j] = ev[j + 1];
                ev[j + 1] = x;
            }
}

/* Whether a payload in the link's frame (m, c (3), Ixx, Ixy, Ixz, Iyy, Iyz, Izz) is a physical body within the bounds,
 * as client/payload.py's Payload checks it; or an error naming the value or condition that failed. */
static int payload_check(const double *pl, char *err, size_t err_len) {
    /* client/payload.py's checks, in its order and its words: tests/data/payloads.expected holds both to them */
    static const char *names[10] = {"mass",        "com[0]",      "com[1]",      "com[2]",      "inertia Ixx",
                                    "inertia Ixy", "inertia Ixz", "inertia Iyy", "inertia Iyz", "inertia Izz"};
    for (int i = 0; i < 10; i++)
        if (!isfinite(pl[i])) {
            if (isnan(pl[i])) /* "nan" whatever its sign bit, as Python prints it */
                return fail(CSM_EINVAL, err, err_len, "payload %s is nan, expected a finite number", names[i]);
            return fail(CSM_EINVAL, err, err_len, "payload %s is %g, expected a finite number", names[i], pl[i]);
        }
    double m = pl[0];
    if (m < 0) return fail(CSM_EINVAL, err, err_len, "payload mass %g kg < 0", m);
    /* beyond these bounds no payload is physical, and its arithmetic overflows */
    if (m > CSM_PAYLOAD_MAX_MASS)
        return fail(CSM_EINVAL, err, err_len, "payload mass %g kg, expected at most %g kg", m, CSM_PAYLOAD_MAX_MASS);
    for (int i = 0; i < 3; i++)
        if (fabs(pl[1 + i]) > CSM_PAYLOAD_MAX_COM)
            return fail(CSM_EINVAL, err, err_len, "payload com[%d] is %g m, expected a magnitude of at most %g m", i,
                        pl[1 + i], CSM_PAYLOAD_MAX_COM);
    static const char *inertia[6] = {"Ixx", "Ixy", "Ixz", "Iyy", "Iyz", "Izz"};
    for (int i = 0; i < 6; i++)
        if (fabs(pl[4 + i]) > CSM_PAYLOAD_MAX_INERTIA)
            return fail(CSM_EINVAL, err, err_len,
                        "payload inertia %s is %g kg m^2, expected a magnitude of at most %g kg m^2", inertia[i],
                        pl[4 + i], CSM_PAYLOAD_MAX_INERTIA);
    double ic[9] = {pl[4], pl[5], pl[6], pl[5], pl[7], pl[8], pl[6], pl[8], pl[9]}, ev[3];
    eigenvalues3(ic, ev);
    double tol = 1e-12 * fmax(1.0, fmax(fabs(ev[0]), fabs(ev[2])));
    if (ev[0] < -tol)
        return fail(CSM_EINVAL, err, err_len, "payload inertia has eigenvalue %.6g < 0; expected positive semi-definite",
                    ev[0]);
    if (ev[0] + ev[1] < ev[2] - tol)
        return fail(CSM_EINVAL, err, err_len,
                    "payload principal moments %.6g, %.6g, %.6g break the triangle inequality (%.6g + %.6g < %.6g); no "
                    "rigid body has them",
                    ev[0], ev[1], ev[2], ev[0], ev[1], ev[2]);
    return CSM_OK;
}

/* The kernel's 18 payload values from a checked payload and a gravity vector, as client/payload.py's
 * inertial_parameters. */
static int payload_stage(const csm_table *t, const double *pl, const double *g, double *stage, char *err,
                         size_t err_len) {
    double m = pl[0], ic[9] = {pl[4], pl[5], pl[6], pl[5], pl[7], pl[8], pl[6], pl[8], pl[9]};
    const double *sec = t->plan.payload, *rot = sec + 5, *tr = sec + 14;
    double c[3], ir[9], io[9];
    for (int i = 0; i < 3; i++) c[i] = rot[3 * i] * pl[1] + rot[3 * i + 1] * pl[2] + rot[3 * i + 2] * pl[3] + tr[i];
    for (int i = 0; i < 3; i++) /* R Ic R^T */
        for (int j = 0; j < 3; j++) {
            double acc = 0.0;
            for (int k = 0; k < 3; k++)
                for (int l = 0; l < 3; l++) acc += rot[3 * i + k] * ic[3 * k + l] * rot[3 * j + l];
            ir[3 * i + j] = acc;
        }
    double cc = c[0] * c[0] + c[1] * c[1] + c[2] * c[2];
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++) io[3 * i + j] = ir[3 * i + j] + m * ((i == j ? cc : 0.0) - c[i] * c[j]);
    double par[10] = {m, m * c[0], m * c[1], m * c[2], io[0], io[1], io[4], io[2], io[5], io[8]};
    for (int i = 0; i < 10; i++)
        if (!isfinite(par[i]))
            return fail(CSM_EINVAL, err, err_len,
                        "payload mass %g kg: its inertial parameters overflow float64; expected a payload of a physical "
                        "size",
                        m);
    stage[0] = sec[0];
    stage[1] = sec[1];
    for (int i = 0; i < 3; i++) stage[2 + i] = sec[2 + i];
    for (int i = 0; i < 10; i++) stage[5 + i] = par[i];
    for (int i = 0; i < 3; i++) stage[15 + i] = g ? g[i] : sec[17 + i];
    return CSM_OK;
}

int csm_table_prepare(const csm_table *t, const double *payload, const double *gravity, csm_payload **out,
                      char *err, size_t err_len) {
    if (!out) return fail(CSM_EINVAL, err, err_len, "the output is NULL, expected where to put the prepared payload");
    *out = NULL;
    int rc = enter(t, err, err_len);
    if (rc) return rc;
    csm_payload p = {PAYLOAD_MAGIC, t->serial, payload != NULL, gravity != NULL, {0}, {0}};
    /* the payload itself first, as Python's Payload is checked before any table sees it */
    if (payload && (rc = payload_check(payload, err, err_len)) != CSM_OK) {
        leave(t);
        return rc;
    }
    if (payload && !t->kinematic)
        rc = fail(CSM_EINVAL, err, err_len,
                  "table of '%s' has no payload terms in its plan; rebuild it with tablegen build --payload-link",
                  t->plan.robot);
    else if (gravity && !t->unit_gravity)
        rc = fail(CSM_EINVAL, err, err_len,
                  "table of '%s' has no gravity basis in its plan; rebuild it to give a gravity vector", t->plan.robot);
    else if (gravity && !(isfinite(gravity[0]) && isfinite(gravity[1]) && isfinite(gravity[2])))
        rc = fail(CSM_EINVAL, err, err_len, "gravity [%g, %g, %g] must be 3 finite numbers [m/s^2]", gravity[0],
                  gravity[1], gravity[2]);
    else if (payload)
        rc = payload_stage(t, payload, gravity, p.stage, err, err_len);
    leave(t);
    if (rc) return rc;
    if (gravity) memcpy(p.g, gravity, sizeof p.g);
    csm_payload *held = (csm_payload *)malloc(sizeof *held);
    if (!held) return fail(CSM_ENOMEM, err, err_len, "out of memory for a prepared payload");
    *held = p;
    *out = held;
    return CSM_OK;
}

void csm_payload_release(csm_payload *p) {
    if (!p || p->magic != PAYLOAD_MAGIC) return; /* NULL, or released already (while its memory says so) */
    p->magic = 0;
    free(p);
}

int csm_table_payload_torque(const csm_table *t, size_t batch, const double *q, const double *qd, const double *qdd,
                             const csm_payload *pl, int rigid, double *tau, char *err, size_t err_len) {
    return torque_call(t, ALL, batch, q, qd, qdd, rigid, pl, 1, tau, "tau", err, err_len);
}

/* Packed coefficients of one subplan, block by block into the workspace's packed block, each block handed to emit. */
typedef void (*emit_fn)(const csm_table *t, const double *packed, size_t state, void *ctx);

static int packed_call(const csm_table *t, int which, size_t batch, const double *q, const output *out, int m,
                       int required, emit_fn emit, void *ctx, char *err, size_t err_len) {
    const double *in[1] = {q};
    static const char *names[1] = {"q"};
    lease l;
    int rc = begin(t, batch, in, names, 1, out, m, required, 1, &l, err, err_len);
    if (rc) return rc;
    if (!l.mem) {
        finish(t, &l);
        return CSM_OK;
    }
    /* inertia and gravity from the generated kernel: the same checks, codes and (state, axis) as the interpreter's */
    csm_gen_term_fn gen = !t->gen ? NULL : which == ONLY_J ? t->gen->inertia : which == ONLY_G ? t->gen->gravity : NULL;
    if (gen) {
        int64_t bad[2] = {0, 0};
        rc = gen((int64_t)batch, q, (double *)out[0].p, bad);
        if (rc) rc = kernel_error(t, rc, batch, bad[0], bad[1], q, "a model term", err, err_len);
        finish(t, &l);
        return rc;
    }
    const csm_plan *p = &t->plan;
    double *pk = csm_work_packed(l.mem, p->n_axes, p->axi, t->max_corners, t->max_entries);
    int64_t bs = 0, ba = 0;
    for (size_t s0 = 0; s0 < batch && rc == 0; s0 += CSM_BLOCK) {
        size_t k = batch - s0 < CSM_BLOCK ? batch - s0 : CSM_BLOCK;
        rc = packed_of(t, which, k, q + s0 * (size_t)t->n, pk, l.mem, &bs, &ba);
        if (rc) {
            bs += (int64_t)s0;
            break;
        }
        for (size_t r = 0; r < k; r++) emit(t, pk + r * (size_t)t->width, s0 + r, ctx);
    }
    if (rc) rc = kernel_error(t, rc, batch, bs, ba, q, "a model term", err, err_len);
    finish(t, &l);
    return rc;
}

typedef struct {
    double *g, *j, *c;
} terms_out;

static void unpack_j(const csm_table *t, const double *jp, double *j) {
    int64_t n = t->n, p = 0;
    for (int64_t a = 0; a < n; a++)
        for (int64_t b = a; b < n; b++, p++) j[a * n + b] = j[b * n + a] = jp[p];
}

static void emit_terms(const csm_table *t, const double *pk, size_t s, void *ctx) {
    terms_out *o = (terms_out *)ctx;
    int64_t n = t->n, tri = t->tri;
    if (o->g) memcpy(o->g + s * (size_t)n, pk, sizeof(double) * (size_t)n);
    if (o->j) unpack_j(t, pk + n, o->j + s * (size_t)(n * n));
    if (o->c)
        for (int64_t i = 0; i < n; i++) unpack_j(t, pk + n + tri + i * tri, o->c + s * (size_t)(n * n * n) + i * n * n);
}

int csm_table_terms(const csm_table *t, size_t batch, const double *q, double *g, double *j, double *c,
                    char *err, size_t err_len) {
    terms_out o = {g, j, c};
    output out[3] = {{g, 1, "G"}, {j, 2, "J"}, {c, 3, "C"}};
    return packed_call(t, ALL, batch, q, out, 3, 0, emit_terms, &o, err, err_len);
}

int csm_table_inertia(const csm_table *t, size_t batch, const double *q, double *j, char *err, size_t err_len) {
    terms_out o = {NULL, j, NULL};
    output out[1] = {{j, 2, "J"}};
    return packed_call(t, ONLY_J, batch, q, out, 1, 1, emit_terms, &o, err, err_len);
}

int csm_table_gravity(const csm_table *t, size_t batch, const double *q, double *g, char *err, size_t err_len) {
    terms_out o = {g, NULL, NULL};
    output out[1] = {{g, 1, "G"}};
    return packed_call(t, ONLY_G, batch, q, out, 1, 1, emit_terms, &o, err, err_len);
}

int csm_table_coriolis(const csm_table *t, size_t batch, const double *q, const double *qd, double *h,
                       char *err, size_t err_len) {
    const double *in[2] = {q, qd};
    static const char *names[2] = {"q", "qd"};
    output out[1] = {{h, 1, "h"}};
    lease l;
    int rc = begin(t, batch, in, names, 2, out, 1, 1, 1, &l, err, err_len);
    if (rc) return rc;
    if (!l.mem) {
        finish(t, &l);
        return CSM_OK;
    }
    if (t->gen) { /* the generated kernel's h: the same checks, codes and (state, axis) as the interpreter's */
        int64_t bad[2] = {0, 0};
        rc = t->gen->coriolis((int64_t)batch, q, qd, h, bad);
        if (rc) rc = kernel_error(t, rc, batch, bad[0], bad[1], q, "tau", err, err_len);
        finish(t, &l);
        return rc;
    }
    /* C's groups alone, rigid, at qdd = 0: h, block by block with a block of zero accelerations */
    double *zero = extra(t, &l);
    memset(zero, 0, sizeof(double) * (size_t)(CSM_BLOCK * t->n));
    int64_t bs = 0, ba = 0;
    for (size_t s0 = 0; s0 < batch && rc == 0; s0 += CSM_BLOCK) {
        size_t m = batch - s0 < CSM_BLOCK ? batch - s0 : CSM_BLOCK;
        rc = torque_of(t, ONLY_C, m, q + s0 * (size_t)t->n, qd + s0 * (size_t)t->n, zero, 1, NULL,
                       h + s0 * (size_t)t->n, l.mem, &bs, &ba);
        if (rc) bs += (int64_t)s0;
    }
    if (rc) rc = kernel_error(t, rc, batch, bs, ba, q, "tau", err, err_len);
    finish(t, &l);
    return rc;
}

int csm_table_friction(const csm_table *t, size_t batch, const double *qd, double *f, char *err, size_t err_len) {
    const double *in[1] = {qd};
    static const char *names[1] = {"qd"};
    output out[1] = {{f, 1, "friction"}};
    lease l;
    int rc = begin(t, batch, in, names, 1, out, 1, 1, 0, &l, err, err_len);
    if (rc) return rc;
    const double *d = t->plan.drives;
    int64_t n = t->n;
    for (size_t s = 0; s < batch; s++)
        for (int64_t i = 0; i < n; i++) {
            double v = qd[s * (size_t)n + (size_t)i];
            f[s * (size_t)n + (size_t)i] = d[n + i] * v + (v > 0 ? d[2 * n + i] : (v < 0 ? d[3 * n + i] : 0.0));
        }
    finish(t, &l);
    return CSM_OK;
}

static int accel_call(const csm_table *t, size_t batch, const double *q, const double *qd, const double *tau,
                      int rigid, double *qdd, char *err, size_t err_len) {
    const double *in[3] = {q, qd, tau};
    static const char *names[3] = {"q", "qd", "tau"};
    output out[1] = {{qdd, 1, "qdd"}};
    lease l;
    int rc = begin(t, batch, in, names, 3, out, 1, 1, 1, &l, err, err_len);
    if (rc) return rc;
    if (!l.mem) {
        finish(t, &l);
        return CSM_OK;
    }
    const csm_plan *p = &t->plan;
    const subplan *s = &t->sub[ALL];
    int64_t bs = 0, ba = 0;
    if (t->gen) { /* the same checks, codes, (state, stage) and so errors as the interpreter's */
        int64_t bad[2] = {0, 0};
        rc = t->gen->accel((int64_t)batch, q, qd, tau, rigid, qdd, bad);
        bs = bad[0];
        ba = bad[1];
    } else
        rc = csm_accel_ws((int64_t)batch, t->n, q, qd, tau, p->domain, p->n_axes, p->axd, p->axi, s->n_groups, s->gi,
                      s->gstart, s->groups, t->max_corners, t->max_entries, p->drives, rigid, qdd, &bs, &ba, l.mem);
    if (rc == 5) {
        static const char *what[3] = {"G + h + friction", "tau - G - h - friction", "qdd"};
        rc = kernel_error(t, rc, batch, bs, 0, q, what[ba >= 0 && ba < 3 ? ba : 0], err, err_len);
    } else if (rc) {
        rc = kernel_error(t, rc, batch, bs, ba, q, "qdd", err, err_len);
    }
    finish(t, &l);
    return rc;
}

int csm_table_accel(const csm_table *t, size_t batch, const double *q, const double *qd, const double *tau,
                    double *qdd, char *err, size_t err_len) {
    return accel_call(t, batch, q, qd, tau, 0, qdd, err, err_len);
}

int csm_table_rigid_accel(const csm_table *t, size_t batch, const double *q, const double *qd, const double *tau,
                          double *qdd, char *err, size_t err_len) {
    return accel_call(t, batch, q, qd, tau, 1, qdd, err, err_len);
}
