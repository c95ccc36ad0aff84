/* libcsm's generated kernels: a table's own straight-line C (client/codegen.py), compiled by the Python client
 * into this user's cache, loaded here after the same checks the Python client makes.
 *
 * libcsm does not compile: the generator is Python. `open_table` in Python (and `csm-tablegen codegen --cache
 * TABLE`) compiles a table's kernel into the cache and records it under the sha256 its stored plan states
 * (plan-<sha256>.json: the library's file name, its sha256 and the plan digest it was generated from), only
 * when that stored plan is exactly the plan the kernel was generated from. Here: the cache directory must be a
 * directory owned by this user with no access for others, below directories that are root's or this user's and
 * writable by no one else (or sticky), opened once; the record and the library, opened through it, must be
 * regular files (not links) of this user's, with no access for others; the library's bytes must have the recorded
 * sha256, and those very bytes are loaded (from an anonymous memory file, so a file swapped after the check is
 * never loaded). Nothing that comes with a table is loaded: a table is data. Anything else -- no record, a check
 * that fails, a CPU the kernel is not built for -- leaves the interpreter serving, and says why. */
#define _GNU_SOURCE
#include <dlfcn.h>
#include <errno.h>
#include <fcntl.h>
#include <pwd.h>
#include <stdarg.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/mman.h>
#include <sys/stat.h>
#include <unistd.h>

#include "csm_plan.h"
#include "generated.h"

#define MAX_RECORD 4096
#define MAX_LIBRARY (256u << 20)

static void say(char *reason, size_t len, const char *fmt, ...) {
    va_list ap;
    va_start(ap, fmt);
    vsnprintf(reason, len, fmt, ap);
    va_end(ap);
}

/* CSM_KERNEL as the Python client reads it: generated, interpreted, numpy; anything else is auto. */
int csm_generated_mode(void) {
    const char *v = getenv("CSM_KERNEL");
    if (!v) return CSM_GEN_AUTO;
    char low[16];
    size_t k = 0;
    while (*v == ' ' || *v == '\t') v++;
    for (; *v && k < sizeof low - 1; v++) low[k++] = (char)(*v >= 'A' && *v <= 'Z' ? *v + 32 : *v);
    while (k && (low[k - 1] == ' ' || low[k - 1] == '\t' || low[k - 1] == '\n')) k--;
    low[k] = 0;
    if (!strcmp(low, "generated")) return CSM_GEN_GENERATED;
    if (!strcmp(low, "interpreted")) return CSM_GEN_INTERPRETED;
    if (!strcmp(low, "numpy")) return CSM_GEN_NUMPY;
    if (k && strcmp(low, "auto")) /* the Python client refuses it; a library says so at each open, and goes on */
        fprintf(stderr, "csm: CSM_KERNEL=\"%s\" is not auto, generated, interpreted or numpy: auto\n", low);
    return CSM_GEN_AUTO;
}

/* The cache directory as client/_generated.py's cache_dir() names it: CSM_CACHE_DIR, else an absolute
 * XDG_CACHE_HOME's csm/kernels, else ~/.cache/csm/kernels with HOME when it is absolute, else this user's home
 * from the password database (getpwuid_r: another thread may be reading it). */
static int cache_dir(char *out, size_t len) {
    const char *explicit_dir = getenv("CSM_CACHE_DIR");
    if (explicit_dir && *explicit_dir) return snprintf(out, len, "%s", explicit_dir) < (int)len ? 0 : -1;
    const char *xdg = getenv("XDG_CACHE_HOME");
    if (xdg && xdg[0] == '/') return snprintf(out, len, "%s/csm/kernels", xdg) < (int)len ? 0 : -1;
    const char *home = getenv("HOME");
    if (home && home[0] == '/') return snprintf(out, len, "%s/.cache/csm/kernels", home) < (int)len ? 0 : -1;
    char buf[16384];
    struct passwd pw, *found = NULL;
    if (getpwuid_r(geteuid(), &pw, buf, sizeof buf, &found) != 0 || !found || !pw.pw_dir || pw.pw_dir[0] != '/')
        return -1;
    return snprintf(out, len, "%s/.cache/csm/kernels", pw.pw_dir) < (int)len ? 0 : -1;
}

/* The cache directory opened: 0 and its descriptor, or -1 with the reason. It must be this user's with no access
 * for others, and every directory above it root's or this user's and writable by no one else, or sticky (where
 * only an entry's owner may rename it): a parent another user owns or may write lets them swap the directory after
 * its check. Each component of its resolved path is opened below the one checked before, without following a
 * link, so the descriptor holds the directory checked; the record and the library are opened through it. */
static int open_cache(const char *dir, int *out, char *reason, size_t rlen) {
    char real[4096];
    if (!realpath(dir, real)) {
        say(reason, rlen, "no generated kernel in the cache %s (%s): open the table from Python, or run "
                          "csm-tablegen codegen --cache TABLE",
            dir, strerror(errno));
        return -1;
    }
    const int flags = O_RDONLY | O_DIRECTORY | O_NOFOLLOW | O_CLOEXEC;
    int fd = open("/", flags);
    if (fd < 0) {
        say(reason, rlen, "cache directory %s: /: %s", real, strerror(errno));
        return -1;
    }
    size_t at = 0, end = strlen(real);
    for (;;) {
        struct stat st;
        /* real[0..at) is the directory fd holds ("/" when at is 0 or 1) */
        char here[4096];
        snprintf(here, sizeof here, "%.*s", at > 1 ? (int)at : 1, real);
        int last = at >= end || (at <= 1 && end <= 1);
        if (fstat(fd, &st) != 0) {
            say(reason, rlen, "cache directory %s: %s", here, strerror(errno));
            break;
        }
        if (st.st_uid != geteuid() && (last || st.st_uid != 0)) {
            say(reason, rlen, "cache directory %s is owned by uid %u, not %s (%u)", here, (unsigned)st.st_uid,
                last ? "this user" : "root or this user", (unsigned)geteuid());
            break;
        }
        if (last && (st.st_mode & 077)) {
            say(reason, rlen, "cache directory %s has mode %04o, expected 0700", here, (unsigned)(st.st_mode & 07777));
            break;
        }
        if (!last && (st.st_mode & 022) && !(st.st_mode & S_ISVTX)) {
            say(reason, rlen, "cache directory %s: %s has mode %04o: others may write it, and it is not sticky", real,
                here, (unsigned)(st.st_mode & 07777));
            break;
        }
        if (last) {
            *out = fd;
            return 0;
        }
        size_t from = at + 1, to = from;
        while (to < end && real[to] != '/') to++;
        char name[4096];
        snprintf(name, sizeof name, "%.*s", (int)(to - from), real + from);
        int next = openat(fd, name, flags);
        if (next < 0) {
            if (errno == ELOOP || errno == ENOTDIR)
                say(reason, rlen, "cache directory %s is not a directory (a symbolic link or a file)", real);
            else
                say(reason, rlen, "cache directory %s: %.*s: %s", real, (int)to, real, strerror(errno));
            break;
        }
        close(fd);
        fd = next;
        at = to;
    }
    close(fd);
    return -1;
}

/* A cache file's bytes, read once through one descriptor: a regular file (not a link) of this user's, closed to
 * others, of at most max bytes. Returns 0, or -1 with the reason. */
static int private_file(int dir, const char *name, const char *path, size_t max, char **data, size_t *size,
                        char *reason, size_t rlen) {
    int fd = openat(dir, name, O_RDONLY | O_NOFOLLOW | O_CLOEXEC | O_NONBLOCK);
    if (fd < 0) {
        say(reason, rlen, "%s: %s", path, strerror(errno));
        return -1;
    }
    struct stat st;
    int rc = -1;
    if (fstat(fd, &st) != 0)
        say(reason, rlen, "%s: %s", path, strerror(errno));
    else if (!S_ISREG(st.st_mode))
        say(reason, rlen, "%s is not a regular file", path);
    else if (st.st_uid != geteuid())
        say(reason, rlen, "%s is owned by uid %u, not this user (%u)", path, (unsigned)st.st_uid, (unsigned)geteuid());
    else if (st.st_mode & 077)
        say(reason, rlen, "%s has mode %04o, expected 0600", path, (unsigned)(st.st_mode & 07777));
    else if ((size_t)st.st_size > max)
        say(reason, rlen, "%s: %lld bytes, more than a cache file has (%zu)", path, (long long)st.st_size, max);
    else {
        size_t n = (size_t)st.st_size, got = 0;
        char *buf = (char *)malloc(n + 1);
        if (!buf) {
            say(reason, rlen, "%s: out of memory", path);
        } else {
            while (got < n) {
                ssize_t r = read(fd, buf + got, n - got);
                if (r < 0 && errno == EINTR) continue;
                if (r <= 0) break;
                got += (size_t)r;
            }
            if (got != n) {
                say(reason, rlen, "%s: read %zu of %zu bytes", path, got, n);
                free(buf);
            } else {
                buf[n] = 0;
                *data = buf;
                *size = n;
                rc = 0;
            }
        }
    }
    close(fd);
    return rc;
}

/* The string value of "key" in the record json.dumps wrote (flat, string values of [0-9a-z.]): 0, or -1. */
static int field(const char *json, const char *key, char *out, size_t len) {
    char pat[40];
    snprintf(pat, sizeof pat, "\"%s\": \"", key);
    const char *a = strstr(json, pat);
    if (!a || strstr(a + 1, pat)) return -1; /* absent, or given twice */
    a += strlen(pat);
    size_t k = 0;
    for (; a[k] && a[k] != '"'; k++) {
        char c = a[k];
        if (!((c >= '0' && c <= '9') || (c >= 'a' && c <= 'z') || c == '.') || k + 1 >= len) return -1;
        out[k] = c;
    }
    if (a[k] != '"') return -1;
    out[k] = 0;
    return 0;
}

static void hex(const uint8_t *b, size_t n, char *out) {
    static const char d[] = "0123456789abcdef";
    for (size_t i = 0; i < n; i++) {
        out[2 * i] = d[b[i] >> 4];
        out[2 * i + 1] = d[b[i] & 15];
    }
    out[2 * n] = 0;
}

/* Whether name is a cache library's: 40 hex digits and ".so" (no directory, no "..") */
static int library_name(const char *name) {
    size_t n = strlen(name);
    if (n != 43 || strcmp(name + 40, ".so")) return 0;
    for (size_t i = 0; i < 40; i++)
        if (!((name[i] >= '0' && name[i] <= '9') || (name[i] >= 'a' && name[i] <= 'f'))) return 0;
    return 1;
}

static uint64_t le(const uint8_t *b, int bytes) {
    uint64_t v = 0;
    for (int i = bytes - 1; i >= 0; i--) v = v << 8 | b[i];
    return v;
}

/* Whether the bytes are a 64-bit little-endian ELF shared object whose program headers and loadable segments lie
 * within them (0), or -1 with the reason: the loader maps a segment past the end of a truncated file, and touching
 * that page is SIGBUS. */
static int check_elf(const uint8_t *b, size_t n, const char *path, char *reason, size_t rlen) {
    if (n < 64 || memcmp(b, "\x7f" "ELF\x02\x01\x01", 7) || le(b + 16, 2) != 3) {
        say(reason, rlen, "%s is not a 64-bit little-endian ELF shared object (%zu bytes)", path, n);
        return -1;
    }
    uint64_t phoff = le(b + 32, 8), phentsize = le(b + 54, 2), phnum = le(b + 56, 2);
    if (phentsize != 56 || !phnum || phoff > n || phnum * 56 > n - phoff) {
        say(reason, rlen, "%s: its program headers are not within its %zu bytes", path, n);
        return -1;
    }
    for (uint64_t k = 0; k < phnum; k++) {
        const uint8_t *h = b + phoff + 56 * k;
        if (le(h, 4) != 1) continue; /* PT_LOAD */
        uint64_t offset = le(h + 8, 8), filesz = le(h + 32, 8);
        if (offset > n || filesz > n - offset) {
            say(reason, rlen, "%s: a segment of %llu bytes at %llu is past its end (%zu bytes)", path,
                (unsigned long long)filesz, (unsigned long long)offset, n);
            return -1;
        }
    }
    return 0;
}

void csm_generated_close(csm_generated *g) {
    if (!g) return;
    if (g->handle) dlclose(g->handle);
    if (g->fd >= 0) close(g->fd); /* after dlclose: the loader knows the library by its /proc path */
    free(g);
}

csm_generated *csm_generated_open(const uint8_t plan_sha256[32], int64_t joints, char *reason, size_t rlen) {
    char dir[4096], path[4200], sha[65], want[65], lib_name[64], lib_sha[65], digest[65];
    hex(plan_sha256, 32, want);
    if (cache_dir(dir, sizeof dir)) {
        say(reason, rlen, "no cache directory (neither CSM_CACHE_DIR, XDG_CACHE_HOME nor HOME is set)");
        return NULL;
    }
    int dfd = -1;
    if (open_cache(dir, &dfd, reason, rlen)) return NULL;
    char rec_name[80];
    snprintf(rec_name, sizeof rec_name, "plan-%s.json", want);
    snprintf(path, sizeof path, "%s/%s", dir, rec_name);
    char *rec = NULL, *lib = NULL;
    size_t rec_len = 0, lib_len = 0;
    csm_generated *g = NULL;
    struct stat st;
    if (fstatat(dfd, rec_name, &st, AT_SYMLINK_NOFOLLOW) != 0) {
        say(reason, rlen, "no generated kernel in the cache for this table's plan: open the table from Python, or "
                          "run csm-tablegen codegen --cache TABLE");
        goto out;
    }
    if (private_file(dfd, rec_name, path, MAX_RECORD, &rec, &rec_len, reason, rlen)) goto out;
    if (field(rec, "plan_sha256", sha, sizeof sha) || strcmp(sha, want) || field(rec, "library", lib_name, sizeof lib_name) ||
        !library_name(lib_name) || field(rec, "sha256", lib_sha, sizeof lib_sha) || strlen(lib_sha) != 64 ||
        field(rec, "digest", digest, sizeof digest) || strlen(digest) != 64) {
        say(reason, rlen, "%s is not a kernel record for this plan", path);
        goto out;
    }
    snprintf(path, sizeof path, "%s/%s", dir, lib_name);
    if (private_file(dfd, lib_name, path, MAX_LIBRARY, &lib, &lib_len, reason, rlen)) goto out;
    uint8_t got[32];
    char got_hex[65];
    csm_sha256(lib, lib_len, got);
    hex(got, 32, got_hex);
    if (strcmp(got_hex, lib_sha)) {
        say(reason, rlen, "%s: sha256 %s is not the recorded %s", path, got_hex, lib_sha);
        goto out;
    }
    if (check_elf((const uint8_t *)lib, lib_len, path, reason, rlen)) goto out;
    g = (csm_generated *)calloc(1, sizeof *g);
    if (!g) {
        say(reason, rlen, "out of memory");
        goto out;
    }
    g->fd = memfd_create("csm-kernel", MFD_CLOEXEC);
    if (g->fd < 0) {
        say(reason, rlen, "memfd_create: %s", strerror(errno));
        goto fail;
    }
    for (size_t done = 0; done < lib_len;) {
        ssize_t w = write(g->fd, lib + done, lib_len - done);
        if (w < 0 && errno == EINTR) continue;
        if (w <= 0) {
            say(reason, rlen, "memfd write: %s", strerror(errno));
            goto fail;
        }
        done += (size_t)w;
    }
    char proc[64];
    snprintf(proc, sizeof proc, "/proc/self/fd/%d", g->fd);
    g->handle = dlopen(proc, RTLD_NOW | RTLD_LOCAL);
    if (!g->handle) {
        const char *e = dlerror();
        say(reason, rlen, "%s: %s", path, e ? e : "dlopen failed");
        goto fail;
    }
    const char *(*dig)(void) = (const char *(*)(void))dlsym(g->handle, "csm_gen_digest");
    int (*usable)(void) = (int (*)(void))dlsym(g->handle, "csm_gen_usable");
    int64_t (*gen_joints)(void) = (int64_t (*)(void))dlsym(g->handle, "csm_gen_joints");
    const char *(*gen_plan)(void) = (const char *(*)(void))dlsym(g->handle, "csm_gen_plan_sha256");
    g->torque = (csm_gen_torque_fn)dlsym(g->handle, "csm_gen_torque");
    g->inertia = (csm_gen_term_fn)dlsym(g->handle, "csm_gen_inertia");
    g->gravity = (csm_gen_term_fn)dlsym(g->handle, "csm_gen_gravity");
    g->coriolis = (csm_gen_coriolis_fn)dlsym(g->handle, "csm_gen_coriolis");
    g->accel = (csm_gen_accel_fn)dlsym(g->handle, "csm_gen_accel");
    if (!dig || !usable || !gen_joints || !gen_plan || !g->torque || !g->inertia || !g->gravity || !g->coriolis ||
        !g->accel) {
        say(reason, rlen, "%s is not a generated kernel of this version", path);
        goto fail;
    }
    if (strcmp(dig(), digest)) {
        say(reason, rlen, "%s was generated from another plan", path);
        goto fail;
    }
    /* The record is not the only link between table and library: the library names the stored plan it was
     * generated for and its joints, which must be this table's (a kernel of other joints writes past tau). */
    if (gen_joints() != joints || strcmp(gen_plan(), want)) {
        say(reason, rlen, "%s was generated for %lld joints and stored plan %.64s, not this table's %lld and %s", path,
            (long long)gen_joints(), *gen_plan() ? gen_plan() : "none", (long long)joints, want);
        goto fail;
    }
    if (!usable()) {
        say(reason, rlen, "this CPU has no AVX2 and FMA, which the generated kernel is built for");
        goto fail;
    }
    say(reason, rlen, "generated kernel, loaded from the cache (%s)", lib_name);
    goto out;
fail:
    csm_generated_close(g);
    g = NULL;
out:
    close(dfd);
    free(rec);
    free(lib);
    return g;
}
