/* The Python extension of the csm kernel: argument parsing, buffers and the GIL around the pure C calls of
 * csm_kernel.c, and the wire and record formatting the server's fast paths use.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "kernel/csm_kernel.h"
#include "kernel/csm_plan.h"

/* ---- Python entry points ------------------------------------------------------------------------------
 * plan: int64 buffer [n, n_axes, axd, axi, n_groups, gi, gstart, groups, domain, max_corners, max_entries,
 * drives, width (0: the robot's terms), payload stage (0: none)] (pointers as integers, into arrays the
 * caller keeps alive). */

/* Whether a buffer holds float64: format "d", little-endian or native (the same on supported hosts). */
static int is_f64(const Py_buffer *b) {
    const char *f = b->format;
    if (f && (f[0] == '<' || f[0] == '=' || f[0] == '@')) f++;
    return b->itemsize == 8 && f && strcmp(f, "d") == 0;
}

static int get_f64(PyObject *o, Py_buffer *b, const char *name) {
    if (PyObject_GetBuffer(o, b, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0) return -1;
    if (!is_f64(b)) {
        PyBuffer_Release(b);
        PyErr_Format(PyExc_TypeError, "%s must be a C-contiguous float64 buffer", name);
        return -1;
    }
    return 0;
}

/* The plan header, or NULL with an exception set. */
static const int64_t *get_plan(PyObject *o, Py_buffer *pl) {
    if (PyObject_GetBuffer(o, pl, PyBUF_C_CONTIGUOUS) < 0) return NULL;
    if (pl->len < 14 * 8) {
        PyBuffer_Release(pl);
        PyErr_SetString(PyExc_ValueError, "plan too short");
        return NULL;
    }
    return (const int64_t *)pl->buf;
}

/* The packed width of a plan: h[12] when set (a plan of the kinematic terms), else the robot's terms'. */
static int64_t plan_width(const int64_t *h) {
    int64_t n = h[0], tri = n * (n + 1) / 2;
    return h[12] > 0 ? h[12] : n + tri + n * tri;
}

static int plan_packed(const int64_t *h, int64_t b, const double *q, double *out, int64_t *bad_state,
                       int64_t *bad_axis) {
    return csm_packed(b, h[0], q, (const double *)h[8], h[1], (const double *)h[2], (const int64_t *)h[3], h[4],
                      (const int64_t *)h[5], (const int64_t *)h[6], (const uint64_t *)h[7], h[9], h[10], out,
                      plan_width(h), bad_state, bad_axis);
}

/* The robot's torques; with a payload (h[13]: the 18 values of csm_payload_torque, the plan's groups then also
 * filling the kinematic entries after the robot's), the payload's too. */
static int plan_torque(const int64_t *h, int64_t b, int64_t stride, const double *q, const double *qd,
                       const double *qdd, int rigid, double *tau, int64_t *bad_state, int64_t *bad_axis) {
    int64_t n = h[0], own = n + n * (n + 1) / 2 * (n + 1);
    if (h[13] ? h[12] != own + 6 * n + 9 : h[12] != 0) return 3; /* torques only from a table's own plan */
    if (h[13])
        return csm_torque_payload(b, h[0], stride, q, qd, qdd, (const double *)h[8], h[1], (const double *)h[2],
                                  (const int64_t *)h[3], h[4], (const int64_t *)h[5], (const int64_t *)h[6],
                                  (const uint64_t *)h[7], h[9], h[10], (const double *)h[11], rigid,
                                  (const double *)h[13], tau, bad_state, bad_axis);
    return csm_torque(b, h[0], stride, q, qd, qdd, (const double *)h[8], h[1], (const double *)h[2],
                      (const int64_t *)h[3], h[4], (const int64_t *)h[5], (const int64_t *)h[6],
                      (const uint64_t *)h[7], h[9], h[10], (const double *)h[11], rigid, tau, bad_state, bad_axis);
}

/* Copy a one-dimensional contiguous float64 buffer of n finite values into dst; 0 when it is anything else. */
static int take_state(PyObject *o, int64_t n, double *dst) {
    if (!PyObject_CheckBuffer(o)) return 0;
    Py_buffer b;
    if (PyObject_GetBuffer(o, &b, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0) {
        PyErr_Clear();
        return 0;
    }
    int ok = is_f64(&b) && b.len == 8 * n && b.ndim == 1;
    if (ok) {
        memcpy(dst, b.buf, (size_t)(8 * n));
        for (int64_t i = 0; i < n && ok; i++) ok = isfinite(dst[i]);
    }
    PyBuffer_Release(&b);
    return ok;
}

static PyObject *result(int rc, int64_t bad_state, int64_t bad_axis) {
    if (rc == 0) Py_RETURN_NONE;
    if (rc == 2) return PyErr_NoMemory();
    return Py_BuildValue("(iLL)", rc, (long long)bad_state, (long long)bad_axis);
}

/* The arguments of a (plan, x, y, z, out, rigid) call: the plan header, and in b[0..4) four float64 buffers of
 * one size, a multiple of n, the last writable; or NULL with an exception set and nothing held. */
static const int64_t *get_plan_and_states(PyObject *const *args, Py_ssize_t nargs, const char *usage, Py_buffer *pl,
                                          Py_buffer *b, const char *const *names) {
    if (nargs != 6) {
        PyErr_SetString(PyExc_TypeError, usage);
        return NULL;
    }
    const int64_t *h = get_plan(args[0], pl);
    if (!h) return NULL;
    int held = 0;
    for (; held < 4; held++)
        if (get_f64(args[1 + held], &b[held], names[held]) < 0) break;
    if (held == 4 && (h[0] <= 0 || b[3].readonly || b[0].len != b[1].len || b[0].len != b[2].len ||
                      b[0].len != b[3].len || (b[0].len / 8) % h[0])) {
        PyErr_Format(PyExc_ValueError, "%s, %s, %s, %s must have the same size, a multiple of n, and %s be writable",
                     names[0], names[1], names[2], names[3], names[3]);
    } else if (held == 4) {
        return h;
    }
    while (held > 0) PyBuffer_Release(&b[--held]);
    PyBuffer_Release(pl);
    return NULL;
}

static PyObject *release_all(Py_buffer *pl, Py_buffer *b, PyObject *res) {
    for (int i = 3; i >= 0; i--) PyBuffer_Release(&b[i]);
    PyBuffer_Release(pl);
    return res;
}

/* torque(plan, q, qd, qdd, tau, rigid) -> None, or (code, bad_state, bad_axis) */
static PyObject *py_torque(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    static const char *names[4] = {"q", "qd", "qdd", "tau"};
    Py_buffer pl, b[4];
    const int64_t *h = get_plan_and_states(args, nargs, "torque(plan, q, qd, qdd, tau, rigid)", &pl, b, names);
    if (!h) return NULL;
    int rigid = PyObject_IsTrue(args[5]);
    int64_t n = h[0], batch = (int64_t)(b[0].len / 8) / n, bad_state = 0, bad_axis = 0;
    int rc;
    Py_BEGIN_ALLOW_THREADS
    rc = plan_torque(h, batch, n, b[0].buf, b[1].buf, b[2].buf, rigid, b[3].buf, &bad_state, &bad_axis);
    Py_END_ALLOW_THREADS
    return release_all(&pl, b, result(rc, bad_state, bad_axis));
}

/* accel(plan, q, qd, tau, qdd, rigid) -> None, or (code, bad_state, bad_axis): csm_accel_ws */
static PyObject *py_accel(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    static const char *names[4] = {"q", "qd", "tau", "qdd"};
    Py_buffer pl, b[4];
    const int64_t *h = get_plan_and_states(args, nargs, "accel(plan, q, qd, tau, qdd, rigid)", &pl, b, names);
    if (!h) return NULL;
    if (h[13] || h[12]) {
        PyErr_SetString(PyExc_ValueError, "accel: only the plan of a table's own terms");
        return release_all(&pl, b, NULL);
    }
    int rigid = PyObject_IsTrue(args[5]);
    int64_t n = h[0], batch = (int64_t)(b[0].len / 8) / n, bad_state = 0, bad_axis = 0;
    size_t bytes = csm_work_bytes(n, h[1], (const int64_t *)h[3], h[9], h[10]);
    void *work = malloc(bytes ? bytes : 8);
    if (!work) return release_all(&pl, b, PyErr_NoMemory());
    int rc;
    Py_BEGIN_ALLOW_THREADS
    rc = csm_accel_ws(batch, n, b[0].buf, b[1].buf, b[2].buf, (const double *)h[8], h[1], (const double *)h[2],
                      (const int64_t *)h[3], h[4], (const int64_t *)h[5], (const int64_t *)h[6], (const uint64_t *)h[7],
                      h[9], h[10], (const double *)h[11], rigid, b[3].buf, &bad_state, &bad_axis, work);
    Py_END_ALLOW_THREADS
    free(work);
    return release_all(&pl, b, result(rc, bad_state, bad_axis));
}

/* torque_rows(plan, states, tau, rigid) -> None, or (code, bad_state, bad_axis); states (B, 3, n) */
static PyObject *py_torque_rows(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 4) {
        PyErr_SetString(PyExc_TypeError, "torque_rows(plan, states, tau, rigid)");
        return NULL;
    }
    Py_buffer pl, st, tau;
    const int64_t *h = get_plan(args[0], &pl);
    if (!h) return NULL;
    if (get_f64(args[1], &st, "states") < 0) {
        PyBuffer_Release(&pl);
        return NULL;
    }
    if (get_f64(args[2], &tau, "tau") < 0) {
        PyBuffer_Release(&st);
        PyBuffer_Release(&pl);
        return NULL;
    }
    int rigid = PyObject_IsTrue(args[3]);
    int64_t n = h[0], bad_state = 0, bad_axis = 0;
    int rc = -1;
    if (n <= 0 || (st.len / 8) % (3 * n) || tau.len * 3 != st.len) {
        PyErr_SetString(PyExc_ValueError, "states must be (B, 3, n) and tau (B, n)");
    } else {
        int64_t b = (int64_t)(st.len / 8) / (3 * n);
        const double *base = (const double *)st.buf;
        Py_BEGIN_ALLOW_THREADS
        rc = plan_torque(h, b, 3 * n, base, base + n, base + 2 * n, rigid, tau.buf, &bad_state, &bad_axis);
        Py_END_ALLOW_THREADS
    }
    PyBuffer_Release(&tau);
    PyBuffer_Release(&st);
    PyBuffer_Release(&pl);
    if (rc < 0) return NULL;
    return result(rc, bad_state, bad_axis);
}

/* torque_wire(plan, head, payload) -> bytes or None.
 * payload: a one-state binary torque query as it arrives (LEB128 count 3n, then 3n little-endian doubles).
 * Returns head (bytes) followed by tau as n little-endian doubles, or None when the payload is anything else,
 * not finite, or out of a table range: the caller's general path then names the problem. */
static PyObject *py_torque_wire(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 3 || !PyBytes_Check(args[1])) {
        PyErr_SetString(PyExc_TypeError, "torque_wire(plan, head: bytes, payload)");
        return NULL;
    }
    Py_buffer pl, raw;
    const int64_t *h = get_plan(args[0], &pl);
    if (!h) return NULL;
    if (PyObject_GetBuffer(args[2], &raw, PyBUF_C_CONTIGUOUS) < 0) {
        PyBuffer_Release(&pl);
        return NULL;
    }
    PyObject *res = NULL;
    int64_t n = h[0];
    const unsigned char *b = (const unsigned char *)raw.buf;
    if (n <= 0 || n > MAX_AXES || 3 * n >= 0x80 || raw.len != 1 + 24 * n || b[0] != 3 * n) goto none;
    double st[3 * MAX_AXES], tau[MAX_AXES];
    memcpy(st, b + 1, sizeof(double) * (size_t)(3 * n)); /* the doubles are unaligned in the payload */
    for (int64_t i = 0; i < 3 * n; i++)
        if (!isfinite(st[i])) goto none;
    int64_t bad_state = 0, bad_axis = 0;
    int rc = plan_torque(h, 1, 3 * n, st, st + n, st + 2 * n, 0, tau, &bad_state, &bad_axis);
    if (rc == 2) {
        res = PyErr_NoMemory();
        goto done;
    }
    if (rc) goto none;
    Py_ssize_t hl = PyBytes_GET_SIZE(args[1]), tl = (Py_ssize_t)(sizeof(double) * (size_t)n);
    res = PyBytes_FromStringAndSize(NULL, hl + tl);
    if (res) {
        memcpy(PyBytes_AS_STRING(res), PyBytes_AS_STRING(args[1]), (size_t)hl);
        memcpy(PyBytes_AS_STRING(res) + hl, tau, (size_t)tl);
    }
    goto done;
none:
    Py_INCREF(Py_None);
    res = Py_None;
done:
    PyBuffer_Release(&raw);
    PyBuffer_Release(&pl);
    return res;
}

/* pack_state(n, q[, qd[, qdd]]) -> bytes or None: a one-state binary query of k = 1..3 vectors (count kn,
 * then the vectors: q, qd, qdd for torque, q, qd, tau for accel, ...), when each argument is a
 * one-dimensional contiguous float64 buffer of n finite values; None otherwise, for the caller's general
 * path to convert or name the problem. */
static PyObject *py_pack_state(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs < 2 || nargs > 4) {
        PyErr_SetString(PyExc_TypeError, "pack_state(n, q[, qd[, qdd]])");
        return NULL;
    }
    long long n = PyLong_AsLongLong(args[0]);
    if (n == -1 && PyErr_Occurred()) return NULL;
    int k = (int)nargs - 1;
    if (n <= 0 || k * n >= 0x80) Py_RETURN_NONE;
    double st[3 * 42];
    for (int i = 0; i < k; i++)
        if (!take_state(args[1 + i], n, st + i * n)) Py_RETURN_NONE;
    char out[1 + 24 * 42];
    out[0] = (char)(k * n);
    memcpy(out + 1, st, (size_t)(8 * k * n));
    return PyBytes_FromStringAndSize(out, (Py_ssize_t)(1 + 8 * k * n));
}

/* reply_tau(body, head, n) -> bytearray of n doubles, or None: the tau of a one-state torque reply, when body
 * is bytes that are exactly head (the encoded checksum and count) followed by n doubles. */
static PyObject *py_reply_tau(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 3) {
        PyErr_SetString(PyExc_TypeError, "reply_tau(body, head, n)");
        return NULL;
    }
    long long n = PyLong_AsLongLong(args[2]);
    if (n == -1 && PyErr_Occurred()) return NULL;
    if (!PyBytes_Check(args[0]) || !PyBytes_Check(args[1]) || n <= 0) Py_RETURN_NONE;
    Py_ssize_t hl = PyBytes_GET_SIZE(args[1]);
    const char *b = PyBytes_AS_STRING(args[0]);
    if (PyBytes_GET_SIZE(args[0]) != hl + 8 * n || memcmp(b, PyBytes_AS_STRING(args[1]), (size_t)hl) != 0)
        Py_RETURN_NONE;
    for (long long i = 0; i < n; i++) { /* a NaN from any server is the general path's error to report */
        double x;
        memcpy(&x, b + hl + 8 * i, 8);
        if (!isfinite(x)) Py_RETURN_NONE;
    }
    return PyByteArray_FromStringAndSize(b + hl, (Py_ssize_t)(8 * n));
}

/* A finite double as JSON, exactly: 16 significant digits when they read back as x (so 0.1 stays 0.1), else
 * 17, which always do; ".0" is added to whole numbers so that they read back as floats. Returns the length
 * written (at most 26). */
static int json_double(char *out, double x) {
    int len = snprintf(out, 32, "%.16g", x);
    if (strtod(out, NULL) != x) len = snprintf(out, 32, "%.17g", x);
    if (!strpbrk(out, ".e")) {
        memcpy(out + len, ".0", 3);
        len += 2;
    }
    return len;
}

static char *json_row(char *o, const char *open, const unsigned char *src, int64_t n, const char *close) {
    o += sprintf(o, "%s", open);
    for (int64_t i = 0; i < n; i++) {
        double x;
        memcpy(&x, src + 8 * i, 8);
        if (i) *o++ = ',';
        o += json_double(o, x);
    }
    return o + sprintf(o, "%s", close);
}

/* torque_record(prefix, payload, reply, head, n, received_ns, replied_ns) -> bytes: the JSON record of a
 * one-state binary torque query (payload: count, q, qd, qdd) and its reply (head bytes, then tau), as the
 * recorder writes it. prefix is everything before the value of "request". The numbers are formatted with the
 * GIL released, so that the query threads are not held up by the recorder. */
static PyObject *py_torque_record(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 7 || !PyBytes_Check(args[0]) || !PyBytes_Check(args[1]) || !PyBytes_Check(args[2])) {
        PyErr_SetString(PyExc_TypeError, "torque_record(prefix: bytes, payload: bytes, reply: bytes, head, n, "
                                         "received_ns, replied_ns)");
        return NULL;
    }
    long long head = PyLong_AsLongLong(args[3]), n = PyLong_AsLongLong(args[4]);
    long long received = PyLong_AsLongLong(args[5]), replied = PyLong_AsLongLong(args[6]);
    if (PyErr_Occurred()) return NULL;
    const unsigned char *pay = (const unsigned char *)PyBytes_AS_STRING(args[1]);
    const unsigned char *rep = (const unsigned char *)PyBytes_AS_STRING(args[2]);
    if (n <= 0 || n > MAX_AXES || head < 0 || PyBytes_GET_SIZE(args[1]) != 1 + 24 * n ||
        PyBytes_GET_SIZE(args[2]) != head + 8 * n) {
        PyErr_SetString(PyExc_ValueError, "payload or reply is not one state of n joints");
        return NULL;
    }
    for (long long i = 0; i < 4 * n; i++) { /* JSON has no NaN or infinity: refuse rather than write one */
        double x;
        memcpy(&x, i < 3 * n ? pay + 1 + 8 * i : rep + head + 8 * (i - 3 * n), 8);
        if (!isfinite(x)) {
            PyErr_SetString(PyExc_ValueError, "a value of the record is not finite");
            return NULL;
        }
    }
    Py_ssize_t plen = PyBytes_GET_SIZE(args[0]);
    size_t cap = (size_t)plen + (size_t)n * 4 * 34 + 512;
    char *buf = (char *)malloc(cap);
    if (!buf) return PyErr_NoMemory();
    char *o = buf;
    memcpy(o, PyBytes_AS_STRING(args[0]), (size_t)plen);
    o += plen;
    Py_BEGIN_ALLOW_THREADS
    /* the record layout's flat arrays, each with its shape beside it */
    o = json_row(o, "{\"q\":[", pay + 1, n, "]");
    o += sprintf(o, ",\"q_shape\":[%lld],", n);
    o = json_row(o, "\"qd\":[", pay + 1 + 8 * n, n, "]");
    o += sprintf(o, ",\"qd_shape\":[%lld],", n);
    o = json_row(o, "\"qdd\":[", pay + 1 + 16 * n, n, "]");
    o += sprintf(o, ",\"qdd_shape\":[%lld],\"rigid\":false},", n);
    o = json_row(o, "\"reply\":{\"tau\":[", rep + head, n, "]");
    o += sprintf(o, ",\"tau_shape\":[%lld]},", n);
    o += sprintf(o, "\"received_ns\":%lld,\"replied_ns\":%lld,\"latency_us\":", received, replied);
    o += json_double(o, (double)(replied - received) / 1e3);
    *o++ = '}';
    Py_END_ALLOW_THREADS
    PyObject *res = PyBytes_FromStringAndSize(buf, (Py_ssize_t)(o - buf));
    free(buf);
    return res;
}

/* torque_one(plan, q, qd, qdd, rigid) -> bytearray of n doubles, or None when any argument is not a finite
 * float64 vector of n, or a position is outside an "error" axis: the caller's general path names it. */
static PyObject *py_torque_one(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 5) {
        PyErr_SetString(PyExc_TypeError, "torque_one(plan, q, qd, qdd, rigid)");
        return NULL;
    }
    Py_buffer pl;
    const int64_t *h = get_plan(args[0], &pl);
    if (!h) return NULL;
    int64_t n = h[0];
    double st[3 * MAX_AXES], tau[MAX_AXES];
    int ok = n > 0 && n <= MAX_AXES;
    for (int k = 0; k < 3 && ok; k++) ok = take_state(args[1 + k], n, st + k * n);
    int rc = 1;
    if (ok) {
        int64_t bad_state = 0, bad_axis = 0;
        rc = plan_torque(h, 1, n, st, st + n, st + 2 * n, PyObject_IsTrue(args[4]), tau, &bad_state, &bad_axis);
    }
    PyBuffer_Release(&pl);
    if (rc == 2) return PyErr_NoMemory();
    if (rc) Py_RETURN_NONE;
    return PyByteArray_FromStringAndSize((const char *)tau, (Py_ssize_t)(sizeof(double) * (size_t)n));
}

/* spd_solve(a, x) -> None, or the index of the first state whose matrix is not positive definite.
 * a: (B, n, n) float64, x: (B, n) float64, right-hand sides on entry, solutions on return. */
static PyObject *py_spd_solve(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 2) {
        PyErr_SetString(PyExc_TypeError, "spd_solve(a, x)");
        return NULL;
    }
    Py_buffer a, x;
    if (get_f64(args[0], &a, "a") < 0) return NULL;
    if (get_f64(args[1], &x, "x") < 0) {
        PyBuffer_Release(&a);
        return NULL;
    }
    PyObject *res = NULL;
    if (x.readonly || x.ndim != 2 || a.ndim != 3 || a.shape[0] != x.shape[0] || a.shape[1] != x.shape[1] ||
        a.shape[2] != x.shape[1]) {
        PyErr_SetString(PyExc_ValueError, "spd_solve: expected a (B, n, n) and a writable x (B, n)");
        goto done;
    }
    int64_t b = x.shape[0], n = x.shape[1], bad = -1;
    double *work = (double *)malloc(sizeof(double) * (size_t)(n * n > 0 ? n * n : 1));
    if (!work) {
        res = PyErr_NoMemory();
        goto done;
    }
    Py_BEGIN_ALLOW_THREADS
    for (int64_t s = 0; s < b; s++) {
        if (csm_spd_solve(n, (const double *)a.buf + s * n * n, (double *)x.buf + s * n, work)) {
            bad = s;
            break;
        }
    }
    Py_END_ALLOW_THREADS
    free(work);
    if (bad >= 0) {
        res = PyLong_FromLongLong((long long)bad);
    } else {
        Py_INCREF(Py_None);
        res = Py_None;
    }
done:
    PyBuffer_Release(&x);
    PyBuffer_Release(&a);
    return res;
}

/* packed(plan, q, out) -> None, or (code, bad_state, bad_axis) */
static PyObject *py_packed(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 3) {
        PyErr_SetString(PyExc_TypeError, "packed(plan, q, out)");
        return NULL;
    }
    Py_buffer pl, q, out;
    const int64_t *h = get_plan(args[0], &pl);
    if (!h) return NULL;
    if (get_f64(args[1], &q, "q") < 0) {
        PyBuffer_Release(&pl);
        return NULL;
    }
    if (get_f64(args[2], &out, "out") < 0) {
        PyBuffer_Release(&q);
        PyBuffer_Release(&pl);
        return NULL;
    }
    int64_t n = h[0], width = plan_width(h);
    int64_t b = n > 0 ? (int64_t)(q.len / 8) / n : 0, bad_state = 0, bad_axis = 0;
    int rc = 0;
    if (n <= 0 || (q.len / 8) % n || out.len / 8 != b * width) {
        PyErr_SetString(PyExc_ValueError, "q must be (B, n) and out (B, width)");
        rc = -1;
    } else {
        Py_BEGIN_ALLOW_THREADS
        rc = plan_packed(h, b, q.buf, out.buf, &bad_state, &bad_axis);
        Py_END_ALLOW_THREADS
    }
    PyBuffer_Release(&out);
    PyBuffer_Release(&q);
    PyBuffer_Release(&pl);
    if (rc < 0) return NULL;
    return result(rc, bad_state, bad_axis);
}

/* One state's packed coefficients [G, triu(J), triu(C_1..C_n)] as full G (n), J (n x n) and C (n x n x n),
 * written with memcpy so that the destinations may be unaligned (a reply's bytes). */
static void expand_row(const double *pr, int64_t n, char *g, char *j, char *c) {
    int64_t tri = n * (n + 1) / 2;
    memcpy(g, pr, sizeof(double) * (size_t)n);
    const double *jp = pr + n, *cp = pr + n + tri;
    int64_t p = 0;
    for (int64_t a = 0; a < n; a++)
        for (int64_t b = a; b < n; b++, p++) {
            memcpy(j + 8 * (a * n + b), jp + p, 8);
            memcpy(j + 8 * (b * n + a), jp + p, 8);
        }
    for (int64_t i = 0; i < n; i++) {
        const double *ci = cp + i * tri;
        char *co = c + 8 * i * n * n;
        p = 0;
        for (int64_t a = 0; a < n; a++)
            for (int64_t b = a; b < n; b++, p++) {
                memcpy(co + 8 * (a * n + b), ci + p, 8);
                memcpy(co + 8 * (b * n + a), ci + p, 8);
            }
    }
}

static char *put_leb128(char *o, uint64_t v) {
    do {
        unsigned char byte = v & 0x7F;
        v >>= 7;
        *o++ = (char)(v ? byte | 0x80 : byte);
    } while (v);
    return o;
}

static size_t leb128_size(uint64_t v) {
    size_t k = 1;
    while (v >>= 7) k++;
    return k;
}

/* expand(packed, G, J, C) -> None: packed (B, width) into G (B, n), J (B, n, n), C (B, n, n, n). */
static PyObject *py_expand(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 4) {
        PyErr_SetString(PyExc_TypeError, "expand(packed, G, J, C)");
        return NULL;
    }
    Py_buffer b[4];
    int got = 0;
    for (; got < 4; got++) {
        int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (got ? PyBUF_WRITABLE : 0);
        if (PyObject_GetBuffer(args[got], &b[got], flags) < 0) break;
        if (!is_f64(&b[got])) {
            PyBuffer_Release(&b[got]);
            PyErr_SetString(PyExc_TypeError, "expand takes C-contiguous float64 buffers");
            break;
        }
    }
    PyObject *res = NULL;
    if (got == 4) {
        int64_t gl = b[1].len / 8;
        /* n from the sizes: G has B n values, the packed rows B (n + n(n+1)/2 (n+1)) */
        int64_t n = 0, rows = 0;
        for (int64_t m = 1; m <= 4096 && !n; m++) {
            int64_t w = m + m * (m + 1) / 2 * (m + 1);
            if (gl % m == 0 && b[0].len / 8 == gl / m * w && b[2].len / 8 == gl * m && b[3].len / 8 == gl * m * m) {
                n = m;
                rows = gl / m;
            }
        }
        if (!n) {
            PyErr_SetString(PyExc_ValueError, "expand: sizes are not (B, width), (B, n), (B, n, n), (B, n, n, n)");
        } else {
            int64_t width = n + n * (n + 1) / 2 * (n + 1);
            Py_BEGIN_ALLOW_THREADS
            for (int64_t r = 0; r < rows; r++)
                expand_row((const double *)b[0].buf + r * width, n, (char *)b[1].buf + 8 * r * n,
                           (char *)b[2].buf + 8 * r * n * n, (char *)b[3].buf + 8 * r * n * n * n);
            Py_END_ALLOW_THREADS
            Py_INCREF(Py_None);
            res = Py_None;
        }
    }
    for (int k = 0; k < got; k++) PyBuffer_Release(&b[k]);
    return res;
}

/* terms_reply(plan, head, q) -> bytes, or (code, bad_state, bad_axis): the binary terms reply of states q
 * (B, n): head (the encoded checksum), then G, J, C and drives as float64 sequences, evaluated and written
 * with the GIL released. */
static PyObject *py_terms_reply(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 3 || !PyBytes_Check(args[1])) {
        PyErr_SetString(PyExc_TypeError, "terms_reply(plan, head: bytes, q)");
        return NULL;
    }
    Py_buffer pl, q;
    const int64_t *h = get_plan(args[0], &pl);
    if (!h) return NULL;
    if (get_f64(args[2], &q, "q") < 0) {
        PyBuffer_Release(&pl);
        return NULL;
    }
    int64_t n = h[0], tri = n * (n + 1) / 2, width = n + tri + n * tri;
    PyObject *res = NULL;
    if (n <= 0 || q.len == 0 || (q.len / 8) % n) {
        PyErr_SetString(PyExc_ValueError, "q must be (B, n)");
        goto done;
    }
    int64_t b = (int64_t)(q.len / 8) / n, bad_state = 0, bad_axis = 0;
    uint64_t counts[4] = {(uint64_t)(n * b), (uint64_t)(n * n * b), (uint64_t)(n * n * n * b), (uint64_t)(4 * n)};
    Py_ssize_t hl = PyBytes_GET_SIZE(args[1]);
    size_t size = (size_t)hl;
    for (int k = 0; k < 4; k++) size += leb128_size(counts[k]) + 8 * counts[k];
    res = PyBytes_FromStringAndSize(NULL, (Py_ssize_t)size);
    double *pk = (double *)malloc(sizeof(double) * (size_t)(CSM_BLOCK * width));
    if (!res || !pk) {
        Py_XDECREF(res);
        free(pk);
        res = PyErr_NoMemory();
        goto done;
    }
    char *o = PyBytes_AS_STRING(res);
    memcpy(o, PyBytes_AS_STRING(args[1]), (size_t)hl);
    int rc = 0;
    Py_BEGIN_ALLOW_THREADS
    char *g = o + hl, *j, *c;
    g = put_leb128(g, counts[0]);
    j = put_leb128(g + 8 * counts[0], counts[1]);
    c = put_leb128(j + 8 * counts[1], counts[2]);
    char *d = put_leb128(c + 8 * counts[2], counts[3]);
    memcpy(d, (const double *)h[11], sizeof(double) * (size_t)(4 * n));
    for (int64_t s0 = 0; s0 < b && rc == 0; s0 += CSM_BLOCK) {
        int64_t m = b - s0 < CSM_BLOCK ? b - s0 : CSM_BLOCK;
        rc = csm_packed(m, n, (const double *)q.buf + s0 * n, (const double *)h[8], h[1], (const double *)h[2],
                        (const int64_t *)h[3], h[4], (const int64_t *)h[5], (const int64_t *)h[6],
                        (const uint64_t *)h[7], h[9], h[10], pk, width, &bad_state, &bad_axis);
        if (rc) {
            bad_state += s0;
            break;
        }
        for (int64_t r = 0; r < m; r++) {
            int64_t s = s0 + r;
            expand_row(pk + r * width, n, g + 8 * s * n, j + 8 * s * n * n, c + 8 * s * n * n * n);
        }
    }
    Py_END_ALLOW_THREADS
    free(pk);
    if (rc) {
        Py_DECREF(res);
        res = rc == 2 ? PyErr_NoMemory() : Py_BuildValue("(iLL)", rc, (long long)bad_state, (long long)bad_axis);
    }
done:
    PyBuffer_Release(&q);
    PyBuffer_Release(&pl);
    return res;
}

/* json_array(buffer) -> bytes: a float64 buffer (C-contiguous, any shape, possibly unaligned) as nested JSON
 * lists, each number exact (see json_double), formatted with the GIL released; ValueError for NaN or
 * infinity, which JSON does not have. */
static PyObject *py_json_array(PyObject *self, PyObject *arg) {
    (void)self;
    Py_buffer b;
    if (PyObject_GetBuffer(arg, &b, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | PyBUF_ND) < 0) return NULL;
    if (!is_f64(&b) || b.ndim > 32) {
        PyBuffer_Release(&b);
        PyErr_SetString(PyExc_TypeError, "json_array takes a C-contiguous float64 buffer of at most 32 dimensions");
        return NULL;
    }
    int nd = b.ndim;
    int64_t total = (int64_t)(b.len / 8), block[33];
    block[nd] = 1;
    for (int k = nd - 1; k >= 0; k--) block[k] = block[k + 1] * (int64_t)b.shape[k];
    if (total == 0) {
        PyBuffer_Release(&b);
        PyErr_SetString(PyExc_ValueError, "json_array takes a non-empty buffer");
        return NULL;
    }
    size_t cap = (size_t)total * 28 + 4 * (size_t)nd + 64;
    for (int k = 0; k < nd; k++) cap += 2 * (size_t)(total / block[k + 1]);
    /* formatted straight into the result, whose pages are first touched with the GIL released, then shrunk */
    PyObject *res = PyBytes_FromStringAndSize(NULL, (Py_ssize_t)cap);
    if (!res) {
        PyBuffer_Release(&b);
        return NULL;
    }
    char *out = PyBytes_AS_STRING(res), *o = out;
    int finite = 1;
    const unsigned char *src = (const unsigned char *)b.buf;
    Py_BEGIN_ALLOW_THREADS
    for (int64_t i = 0; i < total && finite; i++) {
        for (int k = 0; k < nd; k++)
            if (i % block[k] == 0) *o++ = '[';
        double x;
        memcpy(&x, src + 8 * i, 8);
        if (!isfinite(x)) {
            finite = 0;
            break;
        }
        o += json_double(o, x);
        for (int k = nd - 1; k >= 0; k--)
            if ((i + 1) % block[k] == 0) *o++ = ']';
        if (i + 1 < total) *o++ = ',';
    }
    Py_END_ALLOW_THREADS
    PyBuffer_Release(&b);
    if (!finite) {
        Py_DECREF(res);
        PyErr_SetString(PyExc_ValueError, "Out of range float values are not JSON compliant");
        return NULL;
    }
    if (_PyBytes_Resize(&res, (Py_ssize_t)(o - out)) < 0) return NULL;
    return res;
}

/* plan_layout(blob) -> (n, n_axes, robot, joints, (domain, bounds, drives, axd, axi offsets), groups): the plan
 * validated by csm_plan_parse, with each group as (quantity, E, d, nrows, nnz, offsets of axes, entries,
 * factors, colptr, rowidx, vals); ValueError naming what is wrong. */
static PyObject *py_plan_layout(PyObject *self, PyObject *arg) {
    (void)self;
    Py_buffer b;
    if (PyObject_GetBuffer(arg, &b, PyBUF_C_CONTIGUOUS) < 0) return NULL;
    csm_plan p;
    char err[512];
    int rc;
    Py_BEGIN_ALLOW_THREADS rc = csm_plan_parse(b.buf, (size_t)b.len, &p, err, sizeof err);
    Py_END_ALLOW_THREADS
    PyBuffer_Release(&b);
    if (rc == -2) return PyErr_NoMemory();
    if (rc) {
        PyErr_SetString(PyExc_ValueError, err);
        return NULL;
    }
    PyObject *joints = PyTuple_New(p.n), *groups = PyList_New(p.n_groups), *res = NULL;
    if (!joints || !groups) goto out;
    for (int64_t j = 0; j < p.n; j++) {
        PyObject *name = PyUnicode_DecodeUTF8(p.joints[j], (Py_ssize_t)strlen(p.joints[j]), "strict");
        if (!name) goto out;
        PyTuple_SET_ITEM(joints, j, name);
    }
    for (int64_t g = 0; g < p.n_groups; g++) {
        const csm_plan_group *gr = p.groups + g;
        PyObject *t = Py_BuildValue("(LLLLLLLLLLL)", (long long)gr->quantity, (long long)gr->e, (long long)gr->d,
                                    (long long)gr->nrows, (long long)gr->nnz, (long long)gr->off_axes,
                                    (long long)gr->off_entries, (long long)gr->off_factors,
                                    (long long)gr->off_colptr, (long long)gr->off_rowidx, (long long)gr->off_vals);
        if (!t) goto out;
        PyList_SET_ITEM(groups, g, t);
    }
    res = Py_BuildValue("(LLs#O(LLLLLL)O)", (long long)p.n, (long long)p.n_axes, p.robot,
                        (Py_ssize_t)strlen(p.robot), joints, (long long)p.off_domain, (long long)p.off_bounds,
                        (long long)p.off_drives, (long long)p.off_axd, (long long)p.off_axi,
                        (long long)(p.payload ? p.off_payload : -1), groups);
out:
    Py_XDECREF(joints);
    Py_XDECREF(groups);
    csm_plan_release(&p);
    return res;
}

/* work_bytes(n, n_axes, maxp, max_corners, max_entries) -> the bytes of the workspace one call of a plan with
 * payload and unit gravity terms needs (csm_work_bytes_loaded), which csm_plan_parse bounds by MAX_WORK_BYTES. */
static PyObject *py_work_bytes(PyObject *self, PyObject *args) {
    (void)self;
    long long n, n_axes, maxp, max_corners, max_entries;
    if (!PyArg_ParseTuple(args, "LLLLL", &n, &n_axes, &maxp, &max_corners, &max_entries)) return NULL;
    if (n < 1 || n > CSM_MAX_JOINTS || n_axes < 0 || n_axes > MAX_AXES || maxp < 1 || maxp > CSM_MAX_POINTS ||
        max_corners < 1 || max_corners > INT32_MAX || max_entries < 1 || max_entries > INT32_MAX) {
        PyErr_SetString(PyExc_ValueError, "work_bytes: n 1 to 1024, n_axes 0 to 32, maxp 1 to 64, max_corners and "
                                          "max_entries 1 to 2^31 - 1");
        return NULL;
    }
    int64_t axi[5 * MAX_AXES] = {0};
    for (long long a = 0; a < n_axes; a++) axi[5 * a + 2] = maxp;
    return PyLong_FromSize_t(csm_work_bytes_loaded(n, n_axes, axi, max_corners, max_entries));
}

static PyMethodDef methods[] = {
    {"plan_layout", (PyCFunction)py_plan_layout, METH_O, "plan_layout(blob)"},
    {"work_bytes", (PyCFunction)py_work_bytes, METH_VARARGS, "work_bytes(n, n_axes, maxp, max_corners, max_entries)"},
    {"expand", (PyCFunction)(void (*)(void))py_expand, METH_FASTCALL, "expand(packed, G, J, C)"},
    {"terms_reply", (PyCFunction)(void (*)(void))py_terms_reply, METH_FASTCALL, "terms_reply(plan, head, q)"},
    {"json_array", (PyCFunction)py_json_array, METH_O, "json_array(buffer)"},
    {"torque", (PyCFunction)(void (*)(void))py_torque, METH_FASTCALL, "torque(plan, q, qd, qdd, tau, rigid)"},
    {"packed", (PyCFunction)(void (*)(void))py_packed, METH_FASTCALL, "packed(plan, q, out)"},
    {"torque_wire", (PyCFunction)(void (*)(void))py_torque_wire, METH_FASTCALL, "torque_wire(plan, head, payload)"},
    {"pack_state", (PyCFunction)(void (*)(void))py_pack_state, METH_FASTCALL, "pack_state(n, q[, qd[, qdd]])"},
    {"torque_record", (PyCFunction)(void (*)(void))py_torque_record, METH_FASTCALL,
     "torque_record(prefix, payload, reply, head, n, received_ns, replied_ns)"},
    {"reply_tau", (PyCFunction)(void (*)(void))py_reply_tau, METH_FASTCALL, "reply_tau(body, head, n)"},
    {"spd_solve", (PyCFunction)(void (*)(void))py_spd_solve, METH_FASTCALL, "spd_solve(a, x)"},
    {"accel", (PyCFunction)(void (*)(void))py_accel, METH_FASTCALL, "accel(plan, q, qd, tau, qdd, rigid)"},
    {"torque_one", (PyCFunction)(void (*)(void))py_torque_one, METH_FASTCALL, "torque_one(plan, q, qd, qdd, rigid)"},
    {"torque_rows", (PyCFunction)(void (*)(void))py_torque_rows, METH_FASTCALL,
     "torque_rows(plan, states, tau, rigid)"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_kernel", "Compiled csm table evaluation.", -1,
                                    methods, NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit__kernel(void) {
    PyObject *m = PyModule_Create(&module);
    if (m && PyModule_AddObject(m, "MAX_WORK_BYTES", PyLong_FromSize_t(CSM_MAX_WORK_BYTES)) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
