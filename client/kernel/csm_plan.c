/* Reading and validating a table's compiled plan; see csm_plan.h for the layout. Every invariant that the
 * kernel relies on is checked here, so that a crafted plan is refused rather than evaluated. */
#include "csm_plan.h"

#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "csm_kernel.h"

/* ---- SHA-256 (FIPS 180-4) ---------------------------------------------------------------------------- */

static const uint32_t K256[64] = {
    0x428a2f98, 0x71374491, 0xb5c0fbcf, 0xe9b5dba5, 0x3956c25b, 0x59f111f1, 0x923f82a4, 0xab1c5ed5,
    0xd807aa98, 0x12835b01, 0x243185be, 0x550c7dc3, 0x72be5d74, 0x80deb1fe, 0x9bdc06a7, 0xc19bf174,
    0xe49b69c1, 0xefbe4786, 0x0fc19dc6, 0x240ca1cc, 0x2de92c6f, 0x4a7484aa, 0x5cb0a9dc, 0x76f988da,
    0x983e5152, 0xa831c66d, 0xb00327c8, 0xbf597fc7, 0xc6e00bf3, 0xd5a79147, 0x06ca6351, 0x14292967,
    0x27b70a85, 0x2e1b2138, 0x4d2c6dfc, 0x53380d13, 0x650a7354, 0x766a0abb, 0x81c2c92e, 0x92722c85,
    0xa2bfe8a1, 0xa81a664b, 0xc24b8b70, 0xc76c51a3, 0xd192e819, 0xd6990624, 0xf40e3585, 0x106aa070,
    0x19a4c116, 0x1e376c08, 0x2748774c, 0x34b0bcb5, 0x391c0cb3, 0x4ed8aa4a, 0x5b9cca4f, 0x682e6ff3,
    0x748f82ee, 0x78a5636f, 0x84c87814, 0x8cc70208, 0x90befffa, 0xa4506ceb, 0xbef9a3f7, 0xc67178f2};

#define ROR(x, r) (((x) >> (r)) | ((x) << (32 - (r))))

static void sha256_block(uint32_t h[8], const uint8_t *p) {
    uint32_t w[64];
    for (int i = 0; i < 16; i++)
        w[i] = (uint32_t)p[4 * i] << 24 | (uint32_t)p[4 * i + 1] << 16 | (uint32_t)p[4 * i + 2] << 8 | p[4 * i + 3];
    for (int i = 16; i < 64; i++) {
        uint32_t s0 = ROR(w[i - 15], 7) ^ ROR(w[i - 15], 18) ^ (w[i - 15] >> 3);
        uint32_t s1 = ROR(w[i - 2], 17) ^ ROR(w[i - 2], 19) ^ (w[i - 2] >> 10);
        w[i] = w[i - 16] + s0 + w[i - 7] + s1;
    }
    uint32_t a = h[0], b = h[1], c = h[2], d = h[3], e = h[4], f = h[5], g = h[6], k = h[7];
    for (int i = 0; i < 64; i++) {
        uint32_t t1 = k + (ROR(e, 6) ^ ROR(e, 11) ^ ROR(e, 25)) + ((e & f) ^ (~e & g)) + K256[i] + w[i];
        uint32_t t2 = (ROR(a, 2) ^ ROR(a, 13) ^ ROR(a, 22)) + ((a & b) ^ (a & c) ^ (b & c));
        k = g;
        g = f;
        f = e;
        e = d + t1;
        d = c;
        c = b;
        b = a;
        a = t1 + t2;
    }
    h[0] += a;
    h[1] += b;
    h[2] += c;
    h[3] += d;
    h[4] += e;
    h[5] += f;
    h[6] += g;
    h[7] += k;
}

void csm_sha256(const void *data, size_t len, uint8_t digest[32]) {
    uint32_t h[8] = {0x6a09e667, 0xbb67ae85, 0x3c6ef372, 0xa54ff53a, 0x510e527f, 0x9b05688c, 0x1f83d9ab, 0x5be0cd19};
    const uint8_t *p = (const uint8_t *)data;
    size_t full = len / 64;
    for (size_t i = 0; i < full; i++) sha256_block(h, p + 64 * i);
    uint8_t tail[128] = {0};
    size_t rest = len - 64 * full;
    memcpy(tail, p + 64 * full, rest);
    tail[rest] = 0x80;
    size_t blocks = rest + 9 <= 64 ? 1 : 2;
    uint64_t bits = (uint64_t)len * 8;
    for (int i = 0; i < 8; i++) tail[64 * blocks - 1 - i] = (uint8_t)(bits >> (8 * i));
    for (size_t i = 0; i < blocks; i++) sha256_block(h, tail + 64 * i);
    for (int i = 0; i < 8; i++)
        for (int j = 0; j < 4; j++) digest[4 * i + j] = (uint8_t)(h[i] >> (24 - 8 * j));
}

/* ---- parsing ----------------------------------------------------------------------------------------- */

static int fail(char *err, size_t err_len, const char *fmt, ...) {
    if (err && err_len) {
        int k = snprintf(err, err_len, "table plan: ");
        if (k < 0 || (size_t)k >= err_len) return -1;
        va_list ap;
        va_start(ap, fmt);
        vsnprintf(err + k, err_len - (size_t)k, fmt, ap);
        va_end(ap);
    }
    return -1;
}

typedef struct {
    const uint8_t *base;
    int64_t size, at;
} cursor;

/* The offset of the next section of count items of itemsize bytes (padded to 8), or -1 past the end. */
static int64_t take(cursor *c, int64_t count, int64_t itemsize) {
    if (count < 0 || count > (c->size - c->at) / itemsize) return -1;
    int64_t bytes = count * itemsize, at = c->at;
    bytes = (bytes + 7) & ~(int64_t)7;
    if (bytes > c->size - c->at) return -1;
    c->at += bytes;
    return at;
}

static int64_t i64_at(const uint8_t *b, int64_t off) {
    int64_t v;
    memcpy(&v, b + off, 8);
    return v;
}

static int finite_all(const double *v, int64_t count, double bound, int64_t *bad) {
    for (int64_t i = 0; i < count; i++)
        if (!(fabs(v[i]) <= bound)) {
            *bad = i;
            return 0;
        }
    return 1;
}

static const char *QUANTITY[CSM_QUANTITIES] = {"G", "J", "C", "K", "G per unit gravity x", "G per unit gravity y",
                                               "G per unit gravity z"};

void csm_plan_release(csm_plan *p) {
    if (!p) return;
    free(p->groups);
    free((void *)p->joints);
    p->groups = NULL;
    p->joints = NULL;
}

int csm_plan_parse(const void *blob, size_t len, csm_plan *out, char *err, size_t err_len) {
    memset(out, 0, sizeof(*out));
    const uint8_t *b = (const uint8_t *)blob;
    if ((uintptr_t)blob % 8) return fail(err, err_len, "not 8-byte aligned in memory");
    if (len < CSM_PLAN_HEADER) return fail(err, err_len, "%zu bytes, expected at least %d", len, CSM_PLAN_HEADER);
    if (memcmp(b, CSM_PLAN_MAGIC, 8) != 0) return fail(err, err_len, "bad magic, expected \"%s\"", CSM_PLAN_MAGIC);
    uint64_t size;
    memcpy(&size, b + 8, 8);
    if (size != (uint64_t)len || size % 8)
        return fail(err, err_len, "size field %llu, expected the plan's %zu bytes (a multiple of 8)",
                    (unsigned long long)size, len);
    uint8_t digest[32];
    csm_sha256(b + 48, len - 48, digest);
    if (memcmp(digest, b + 16, 32) != 0) return fail(err, err_len, "sha256 does not match its contents");
    int64_t n = i64_at(b, 48), n_axes = i64_at(b, 56), n_groups = i64_at(b, 64), names_bytes = i64_at(b, 72);
    int64_t maxp = i64_at(b, 80);
    int64_t flags = i64_at(b, 88);
    if (flags & ~(int64_t)(CSM_PLAN_PAYLOAD | CSM_PLAN_LAGRANGIAN))
        return fail(err, err_len, "flags %lld, expected 0 to 3 (%d: a payload section, %d: the lagrangian representation)",
                    (long long)flags, CSM_PLAN_PAYLOAD, CSM_PLAN_LAGRANGIAN);
    int64_t lagrangian = (flags & CSM_PLAN_LAGRANGIAN) != 0;
    for (int k = 1; k < 3; k++)
        if (i64_at(b, 88 + 8 * k) != 0) return fail(err, err_len, "reserved header field %d is not 0", k);
    if (n < 1 || n > CSM_MAX_JOINTS) return fail(err, err_len, "n = %lld joints, expected 1 to %d", (long long)n, CSM_MAX_JOINTS);
    /* the kernel keeps Mdot and grad(qd^T M qd) of a lagrangian plan in the C slot: tri + n of its n tri values */
    if (lagrangian && n < 2)
        return fail(err, err_len, "n = %lld joint with the lagrangian representation, expected at least 2", (long long)n);
    {
        /* before anything is sized by n: a block of packed terms alone must fit the kernel's workspace cap */
        int64_t tri = n * (n + 1) / 2, width = n + tri + n * tri + 9 * n + 9;
        if ((size_t)width > CSM_MAX_WORK_BYTES / sizeof(double) / CSM_BLOCK)
            return fail(err, err_len,
                        "n = %lld joints: a block of %d states of their packed terms takes %.0f MiB, expected at most "
                        "the kernel's workspace of %zu MiB per call (127 joints)",
                        (long long)n, CSM_BLOCK, (double)width * sizeof(double) * CSM_BLOCK / (1 << 20),
                        CSM_MAX_WORK_BYTES >> 20);
    }
    if (n_axes < 0 || n_axes > MAX_AXES)
        return fail(err, err_len, "%lld axes, expected 0 to %d", (long long)n_axes, MAX_AXES);
    if (n_groups < 0 || n_groups > CSM_MAX_GROUPS)
        return fail(err, err_len, "%lld groups, expected 0 to %d", (long long)n_groups, CSM_MAX_GROUPS);
    if (names_bytes < 8 || names_bytes % 8 || names_bytes > 1 << 20)
        return fail(err, err_len, "names_bytes = %lld, expected a multiple of 8 from 8 to 1 MiB", (long long)names_bytes);
    cursor c = {b, (int64_t)len, CSM_PLAN_HEADER};
    int64_t off_names = take(&c, names_bytes, 1);
    if (off_names < 0) return fail(err, err_len, "names run past the end");
    out->joints = (const char **)calloc((size_t)n, sizeof(char *));
    if (!out->joints) return -2;
    {
        const char *s = (const char *)b + off_names, *end = s + names_bytes;
        for (int64_t k = 0; k <= n; k++) {
            const char *z = memchr(s, 0, (size_t)(end - s));
            if (!z || z == s) {
                csm_plan_release(out);
                return fail(err, err_len, "name %lld is missing or empty (expected the robot and %lld joints)",
                            (long long)k, (long long)n);
            }
            for (const char *p = s; p < z; p++)
                if ((unsigned char)*p < 0x20 || *p == 0x7f) {
                    csm_plan_release(out);
                    return fail(err, err_len, "name %lld has control character 0x%02x", (long long)k, (unsigned char)*p);
                }
            if (k == 0)
                out->robot = s;
            else
                out->joints[k - 1] = s;
            s = z + 1;
        }
        for (; s < end; s++)
            if (*s) {
                csm_plan_release(out);
                return fail(err, err_len, "names padding is not zero");
            }
    }
    out->off_domain = take(&c, 2 * n, 8);
    out->off_bounds = take(&c, 2 * n, 8);
    out->off_drives = take(&c, 4 * n, 8);
    out->off_axd = take(&c, 2 * n_axes, 8);
    out->off_axi = take(&c, 5 * n_axes, 8);
    out->off_payload = flags & CSM_PLAN_PAYLOAD ? take(&c, CSM_PAYLOAD_VALUES, 8) : 0;
    if (out->off_domain < 0 || out->off_bounds < 0 || out->off_drives < 0 || out->off_axd < 0 || out->off_axi < 0 ||
        out->off_payload < 0) {
        csm_plan_release(out);
        return fail(err, err_len, "joint and axis sections run past the end");
    }
    out->domain = (const double *)(b + out->off_domain);
    out->bounds = (const double *)(b + out->off_bounds);
    out->drives = (const double *)(b + out->off_drives);
    out->axd = (const double *)(b + out->off_axd);
    out->axi = (const int64_t *)(b + out->off_axi);
    out->payload = flags & CSM_PLAN_PAYLOAD ? (const double *)(b + out->off_payload) : NULL;
    out->lagrangian = lagrangian;
    int rc = 0;
#define BAD(...)                                        \
    do {                                                \
        rc = fail(err, err_len, __VA_ARGS__);           \
        goto done;                                      \
    } while (0)
    for (int64_t j = 0; j < n; j++) {
        for (int k = 0; k < 2; k++) {
            const double *d = (k ? out->bounds : out->domain) + 2 * j;
            if (isnan(d[0]) || isnan(d[1]) || !(d[0] <= d[1]) || d[0] == INFINITY || d[1] == -INFINITY)
                BAD("joint %lld %s [%g, %g], expected lower <= upper", (long long)j, k ? "bounds" : "domain", d[0], d[1]);
        }
    }
    {
        int64_t bad;
        if (!finite_all(out->drives, 4 * n, CSM_MAX_VALUE, &bad))
            BAD("drive value %lld is %g, expected a finite number", (long long)bad, out->drives[bad]);
        for (int64_t j = 0; j < 2 * n; j++)
            if (out->drives[j] < 0) BAD("drive value %lld (armature or viscous) is %g, expected >= 0", (long long)j, out->drives[j]);
    }
    if (out->payload) { /* joint, motion, axis (3), placement rotation (9) and translation (3), gravity (3) */
        const double *pl = out->payload;
        int64_t bad;
        if (!finite_all(pl, CSM_PAYLOAD_VALUES, 1e6, &bad))
            BAD("payload value %lld is %g, expected a finite number of magnitude at most 1e6", (long long)bad, pl[bad]);
        if (pl[0] != floor(pl[0]) || pl[0] < 0 || pl[0] >= (double)n)
            BAD("payload joint %g, expected an integer 0 to %lld", pl[0], (long long)(n - 1));
        if (pl[1] != 0.0 && pl[1] != 1.0) BAD("payload motion %g, expected 0 (revolute) or 1 (prismatic)", pl[1]);
        if (fabs(pl[2] * pl[2] + pl[3] * pl[3] + pl[4] * pl[4] - 1.0) > 1e-9)
            BAD("payload axis [%g, %g, %g], expected a unit vector", pl[2], pl[3], pl[4]);
        for (int i = 0; i < 3; i++)
            for (int j = 0; j < 3; j++) {
                double dot = 0.0;
                for (int k = 0; k < 3; k++) dot += pl[5 + 3 * i + k] * pl[5 + 3 * j + k];
                if (fabs(dot - (i == j)) > 1e-9) BAD("payload placement rotation is not orthonormal (rows %d, %d)", i, j);
            }
    }
    int64_t real_maxp = 1;
    for (int64_t a = 0; a < n_axes; a++) {
        const double *d = out->axd + 2 * a;
        const int64_t *i = out->axi + 5 * a;
        if (!(fabs(d[0]) <= 1e6 && fabs(d[1]) <= 1e6 && d[1] - d[0] >= 1e-6))
            BAD("axis %lld range [%g, %g], expected finite bounds, lower < upper", (long long)a, d[0], d[1]);
        if (i[0] < 0 || i[0] >= n) BAD("axis %lld joint %lld, expected 0 to %lld", (long long)a, (long long)i[0], (long long)(n - 1));
        if (i[1] != 1 && i[1] != 2)
            BAD("axis %lld rule %lld, expected 1 (harmonic) or 2 (polynomial)", (long long)a, (long long)i[1]);
        if (i[2] < 1 || i[2] > CSM_MAX_POINTS)
            BAD("axis %lld has %lld points, expected 1 to %d", (long long)a, (long long)i[2], CSM_MAX_POINTS);
        if (i[3] != (i[1] == 1)) BAD("axis %lld periodic = %lld, expected %d for its rule", (long long)a, (long long)i[3], i[1] == 1);
        if (i[1] == 1 && i[2] % 2 == 0) BAD("harmonic axis %lld has %lld points, expected an odd count", (long long)a, (long long)i[2]);
        if (i[1] == 2 && i[2] < 2) BAD("polynomial axis %lld has %lld points, expected at least 2", (long long)a, (long long)i[2]);
        if (i[4] < 0 || i[4] > 2) BAD("axis %lld extrapolate %lld, expected 0 to 2", (long long)a, (long long)i[4]);
        if (i[2] > real_maxp) real_maxp = i[2];
    }
    if (maxp != real_maxp) BAD("maxp = %lld, expected %lld (the most points of any axis)", (long long)maxp, (long long)real_maxp);
    out->n = n;
    out->n_axes = n_axes;
    out->n_groups = n_groups;
    out->maxp = maxp;
    out->size = (int64_t)len;
    out->max_rows = 1;
    out->max_entries = 1;
    out->groups = (csm_plan_group *)calloc((size_t)(n_groups ? n_groups : 1), sizeof(csm_plan_group));
    if (!out->groups) {
        rc = -2;
        goto done;
    }
    int64_t tri = n * (n + 1) / 2, own = n + tri + n * tri;
    int64_t sizes[CSM_QUANTITIES] = {n, tri, n * tri, 6 * n + 9, n, n, n};
    int64_t bases[CSM_QUANTITIES] = {0, n, n + tri, own, own + 6 * n + 9, own + 7 * n + 9, own + 8 * n + 9};
    /* which packed entries some group already fills: each must be filled once at most */
    uint8_t *used = (uint8_t *)calloc((size_t)(own + 9 * n + 9), 1);
    if (!used) {
        rc = -2;
        goto done;
    }
    for (int64_t g = 0; g < n_groups; g++) {
        csm_plan_group *gr = out->groups + g;
        int64_t h = take(&c, 8, 8);
        if (h < 0) {
            free(used);
            BAD("group %lld header runs past the end", (long long)g);
        }
        gr->quantity = i64_at(b, h);
        gr->e = i64_at(b, h + 8);
        gr->d = i64_at(b, h + 16);
        gr->nrows = i64_at(b, h + 24);
        gr->nnz = i64_at(b, h + 32);
        int ok = 1;
        for (int k = 5; k < 8; k++) ok &= i64_at(b, h + 8 * k) == 0;
#define GBAD(...)      \
    do {               \
        free(used);    \
        BAD(__VA_ARGS__); \
    } while (0)
        if (!ok) GBAD("group %lld reserved fields are not 0", (long long)g);
        if (gr->quantity < 0 || gr->quantity >= CSM_QUANTITIES)
            GBAD("group %lld quantity %lld, expected 0 (G), 1 (J), 2 (C), 3 (K) or 4 to 6 (G per unit gravity)",
                 (long long)g, (long long)gr->quantity);
        if (gr->quantity == 2 && lagrangian)
            GBAD("group %lld holds C, expected none in the lagrangian representation (C comes from J)", (long long)g);
        if (gr->quantity == CSM_KINEMATICS && !out->payload)
            GBAD("group %lld holds kinematic terms, expected none without a payload section", (long long)g);
        int64_t size = sizes[gr->quantity];
        if (gr->e < 1 || gr->e > size)
            GBAD("group %lld has %lld entries, expected 1 to %lld (packed size of %s)", (long long)g, (long long)gr->e,
                 (long long)size, QUANTITY[gr->quantity]);
        if (gr->d < 0 || gr->d > n_axes) GBAD("group %lld has %lld axes, expected 0 to %lld", (long long)g, (long long)gr->d, (long long)n_axes);
        if (gr->nnz < 0 || gr->nnz >= INT32_MAX) GBAD("group %lld nnz %lld, expected 0 to 2^31 - 2", (long long)g, (long long)gr->nnz);
        gr->off_axes = take(&c, gr->d, 8);
        if (gr->off_axes < 0) GBAD("group %lld axes run past the end", (long long)g);
        gr->axes = (const int64_t *)(b + gr->off_axes);
        int64_t rows_bound = 1;
        for (int64_t k = 0; k < gr->d; k++) {
            int64_t a = gr->axes[k];
            if (a < 0 || a >= n_axes) GBAD("group %lld axis %lld is %lld, expected 0 to %lld", (long long)g, (long long)k, (long long)a, (long long)(n_axes - 1));
            for (int64_t m = 0; m < k; m++)
                if (gr->axes[m] == a) GBAD("group %lld repeats axis %lld", (long long)g, (long long)a);
            rows_bound *= out->axi[5 * a + 2];
            if (rows_bound > INT32_MAX) rows_bound = INT32_MAX;
        }
        if (gr->nrows < 0 || gr->nrows > rows_bound)
            GBAD("group %lld has %lld rows, expected 0 to %lld (its basis products)", (long long)g, (long long)gr->nrows, (long long)rows_bound);
        gr->off_entries = take(&c, gr->e, 8);
        gr->off_factors = gr->off_entries < 0 ? -1 : take(&c, gr->nrows * (gr->d + 1), 4);
        gr->off_colptr = gr->off_factors < 0 ? -1 : take(&c, gr->e + 1, 4);
        gr->off_rowidx = gr->off_colptr < 0 ? -1 : take(&c, gr->nnz, 4);
        gr->off_vals = gr->off_rowidx < 0 ? -1 : take(&c, gr->nnz, 8);
        if (gr->off_vals < 0) GBAD("group %lld arrays run past the end", (long long)g);
        gr->entries = (const int64_t *)(b + gr->off_entries);
        gr->factors = (const int32_t *)(b + gr->off_factors);
        gr->colptr = (const int32_t *)(b + gr->off_colptr);
        gr->rowidx = (const int32_t *)(b + gr->off_rowidx);
        gr->vals = (const double *)(b + gr->off_vals);
        int64_t base = bases[gr->quantity];
        for (int64_t i = 0; i < gr->e; i++) {
            int64_t e = gr->entries[i];
            if (e < 0 || e >= size || (i && e <= gr->entries[i - 1]))
                GBAD("group %lld entry %lld is %lld, expected increasing entries below %lld", (long long)g, (long long)i,
                     (long long)e, (long long)size);
            if (used[base + e]) GBAD("group %lld entry %lld of %s is already filled by another group", (long long)g, (long long)e, QUANTITY[gr->quantity]);
            used[base + e] = 1;
        }
        int64_t d = gr->d;
        for (int64_t r = 0; r < gr->nrows; r++) {
            const int32_t *f = gr->factors + r * (d + 1), *prev = f - (d + 1);
            int64_t shared = 0, order = r == 0 ? 1 : 0;
            for (int64_t k = 0; k < d; k++) {
                int64_t a = gr->axes[k];
                if (f[1 + k] / maxp != a || f[1 + k] % maxp >= out->axi[5 * a + 2] || f[1 + k] < 0)
                    GBAD("group %lld row %lld factor %lld is %d, expected axis %lld times %lld plus a node below %lld",
                         (long long)g, (long long)r, (long long)k, f[1 + k], (long long)a, (long long)maxp,
                         (long long)out->axi[5 * a + 2]);
                if (r && !order) {
                    if (f[1 + k] == prev[1 + k])
                        shared++;
                    else
                        order = f[1 + k] > prev[1 + k] ? 1 : -1;
                }
            }
            if (order != 1) GBAD("group %lld row %lld does not follow row %lld in order", (long long)g, (long long)r, (long long)(r - 1));
            if (f[0] != shared) GBAD("group %lld row %lld shares %d leading factors, expected %lld", (long long)g, (long long)r, f[0], (long long)shared);
        }
        if (gr->colptr[0] != 0 || gr->colptr[gr->e] != gr->nnz)
            GBAD("group %lld colptr runs %d to %d, expected 0 to nnz %lld", (long long)g, gr->colptr[0], gr->colptr[gr->e], (long long)gr->nnz);
        for (int64_t i = 0; i < gr->e; i++)
            if (gr->colptr[i + 1] < gr->colptr[i]) GBAD("group %lld colptr decreases at %lld", (long long)g, (long long)i);
        for (int64_t k = 0; k < gr->nnz; k++)
            if (gr->rowidx[k] < 0 || gr->rowidx[k] >= gr->nrows)
                GBAD("group %lld rowidx[%lld] is %d, expected 0 to %lld", (long long)g, (long long)k, gr->rowidx[k], (long long)(gr->nrows - 1));
        /* The kernel adds every coefficient of an entry: a row given twice would be summed, where a reader that
         * keys coefficients by (row, entry) sees one of them. One coefficient per row, in increasing rows. */
        for (int64_t i = 0; i < gr->e; i++)
            for (int32_t k = gr->colptr[i] + 1; k < gr->colptr[i + 1]; k++)
                if (gr->rowidx[k] <= gr->rowidx[k - 1])
                    GBAD("group %lld entry %lld (%s entry %lld) %s row %d at rowidx[%d] after row %d, expected "
                         "increasing rows, each at most once",
                         (long long)g, (long long)i, QUANTITY[gr->quantity], (long long)gr->entries[i],
                         gr->rowidx[k] == gr->rowidx[k - 1] ? "repeats" : "has", gr->rowidx[k], k,
                         gr->rowidx[k - 1]);
        int64_t bad;
        if (!finite_all(gr->vals, gr->nnz, CSM_MAX_VALUE, &bad))
            GBAD("group %lld coefficient %lld is %g, expected a finite number of magnitude at most %g", (long long)g,
                 (long long)bad, gr->vals[bad], CSM_MAX_VALUE);
        if (gr->nrows > out->max_rows) out->max_rows = gr->nrows;
        if (gr->e > out->max_entries) out->max_entries = gr->e;
    }
    free(used);
    if (c.at != c.size) BAD("%lld bytes after the last group, expected none", (long long)(c.size - c.at));
    {
        size_t need = csm_work_bytes_loaded(n, n_axes, out->axi, out->max_rows, out->max_entries);
        if (need > CSM_MAX_WORK_BYTES)
            BAD("a call would need a workspace of %.1f MiB (its largest group has %lld rows, %lld entries), expected "
                "at most %zu MiB",
                (double)need / (1 << 20), (long long)out->max_rows, (long long)out->max_entries,
                CSM_MAX_WORK_BYTES >> 20);
    }
done:
    if (rc) csm_plan_release(out);
    return rc;
#undef GBAD
#undef BAD
}
