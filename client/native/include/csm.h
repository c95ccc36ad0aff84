/* csm: CSM table dynamics for native controllers, in process (csm_table) and over Zenoh (csm_client).
 *
 * Units: positions [rad or m], velocities [rad/s or m/s], accelerations [rad/s^2 or m/s^2], torques [N m]
 * (forces [N] for prismatic joints), inertias [kg m^2]. Arrays are row-major: a batch of B states of an
 * n-joint robot is B * n doubles, state after state; J is B * n * n, C is B * n * n * n (C[s][i][j][k], the
 * velocity torque of joint i being qd^T C_i qd).
 *
 * Every call that can fail returns 0 (CSM_OK) or an error code, and writes a message naming the bad value and
 * what was expected into err (err_len bytes, NUL-terminated; err may be NULL). Calls on one csm_table are
 * safe from any number of threads at once and take no lock; evaluation allocates nothing once each concurrent
 * caller has made its first call (see csm_table_open_readers).
 *
 * Outputs of the csm_table_* calls must not share memory with their inputs or with each other: tau may not be
 * qdd, nor J overlap C. Such a call is refused with CSM_EINVAL naming the two arrays, and writes nothing.
 */
#ifndef CSM_H
#define CSM_H

#include <stddef.h>

#ifdef __cplusplus
extern "C" {
#endif

#define CSM_VERSION "0.3.0"

enum {
    CSM_OK = 0,
    CSM_EINVAL = 1,    /* a bad argument: a null pointer, a non-finite input, a bad option */
    CSM_ERANGE = 2,    /* a position outside the table's range */
    CSM_ERESULT = 3,   /* a result that is not finite (float64 overflow) */
    CSM_ESINGULAR = 4, /* a mass matrix that is not positive definite (accel) */
    CSM_EFORMAT = 5,   /* a file that is not a valid csm table of format version 3 with a compiled plan */
    CSM_EIO = 6,       /* a file that cannot be read */
    CSM_ENOMEM = 7,    /* out of memory */
    CSM_ETIMEOUT = 8,  /* no reply within the timeout (client) */
    CSM_ESERVER = 9,   /* the server refused the query, or its reply is malformed (client) */
    CSM_ECHECKSUM = 10, /* a reply from a table other than the one csm_client_checksum names (client) */
    CSM_ECONNECT = 11, /* the Zenoh session cannot be opened, or the configuration is invalid (client) */
    CSM_EAMBIGUOUS = 12, /* the robot is served with more than one table and the client pinned none (client) */
};

/* The name of an error code, e.g. "CSM_ERANGE". */
const char *csm_strerror(int code);

/* ---- In process: a table file ---------------------------------------------------------------------------- */

typedef struct csm_table csm_table;

/* Open a table file (format version 3, exact mode) read-only: it is read once into private memory and its
 * compiled plan validated (sha256, then every structural invariant, and a workspace of at most 64 MiB per call:
 * 127 joints at most, fewer with very large groups). NULL on error, with the message in err. It allocates the file
 * and the plan's index, no workspace. */
csm_table *csm_table_open(const char *path, char *err, size_t err_len);
/* As csm_table_open, with a pool of workspaces for `readers` concurrent callers (csm_table_open: twice the CPUs,
 * at least 4; 1 to 4096). Each is allocated by the first call that needs it and kept until close
 * (csm_table_workspace_bytes each): a controller that must not allocate in its loop makes one call first, from
 * each thread that calls concurrently. A caller beyond the pool allocates a workspace for its call. */
csm_table *csm_table_open_readers(const char *path, int readers, char *err, size_t err_len);
/* csm_table_open_readers (readers 0: csm_table_open's pool), returning the error code: CSM_OK with *out set, or
 * CSM_EIO (the file cannot be read: missing, unreadable, not a regular file; the message names the path and the
 * system's reason), CSM_EFORMAT (not a valid table), CSM_EINVAL or CSM_ENOMEM, with *out NULL and the message in
 * err. */
int csm_table_load(const char *path, int readers, csm_table **out, char *err, size_t err_len);
/* Close a table and free it. Calls in flight on other threads are waited for: the table is freed once they have
 * returned, and a call that starts while close waits is refused (CSM_EINVAL, "being closed"), as is a second
 * csm_table_close meanwhile, which returns at once. A call that starts after csm_table_close returned uses freed
 * memory, which is undefined, as for any freed pointer; calls refuse with CSM_EINVAL a handle whose memory no
 * longer says it is an open table (freed and not yet reused, or never a table), and closing one twice is then a
 * no-op, but neither can be relied on. Prepared payloads stay valid handles, refused by every other table. */
void csm_table_close(csm_table *t);

int csm_table_dof(const csm_table *t);
const char *csm_table_robot(const csm_table *t);
/* The table's checksum, "sha256:<64 hex>", as its header states it (what servers name the table by; libcsm checks
 * the plan's own sha256, not this one), or NULL if the header states none. Valid until csm_table_close. */
const char *csm_table_checksum(const csm_table *t);
/* Joint i's name (0 <= i < dof), or NULL. */
const char *csm_table_joint_name(const csm_table *t, int i);
/* Joint i's valid positions [rad or m]; -inf/inf where unbounded (a periodic revolute joint). */
int csm_table_range(const csm_table *t, int i, double *lower, double *upper);
/* Drive parameters of joint i: rotor inertia [kg m^2], viscous [N m s/rad], Coulomb for qd > 0 and qd < 0 [N m]. */
int csm_table_drive(const csm_table *t, int i, double *armature, double *viscous, double *coulomb_pos,
                    double *coulomb_neg);
/* Stored coefficients the table evaluates; workspaces in its pool. */
size_t csm_table_coefficients(const csm_table *t);
int csm_table_readers(const csm_table *t);
/* Calls that allocated a workspace because the pool was busy, since open. */
size_t csm_table_pool_misses(const csm_table *t);
/* The bytes of one workspace (what each concurrent caller's first call allocates). */
size_t csm_table_workspace_bytes(const csm_table *t);
/* Which evaluator serves the table's own torques (csm_table_torque, csm_table_rigid_torque, and csm_table_torque_with
 * without a payload or gravity vector): "generated" (the table's own straight-line C, client/codegen.py) or
 * "interpreted"; and why, in words. csm_table_open loads the generated kernel from this user's cache, which the
 * Python client fills (open_table, or `csm-tablegen codegen --cache TABLE`; libcsm does not compile), after
 * checking the cache directory (this user's, 0700), the record and the library (regular files of this user's,
 * 0600) and the library's recorded sha256; else the interpreter serves. CSM_KERNEL=interpreted (or numpy)
 * keeps the interpreter; CSM_KERNEL=generated loads a kernel beyond the size bound too. The two agree to
 * round-off, with the same errors. csm_table_inertia, csm_table_gravity, csm_table_coriolis and the accel calls use
 * the same kernel; the others (terms, friction, payloads and gravity vectors) use the interpreter. */
const char *csm_table_evaluator(const csm_table *t);
const char *csm_table_evaluator_reason(const csm_table *t);

/* tau = G + J qdd + [qd^T C_i qd]_i + friction(qd), J with the rotor inertia: B states. */
int csm_table_torque(const csm_table *t, size_t batch, const double *q, const double *qd, const double *qdd,
                     double *tau, char *err, size_t err_len);
/* The rigid body alone: no rotor inertia, no friction. */
int csm_table_rigid_torque(const csm_table *t, size_t batch, const double *q, const double *qd,
                           const double *qdd, double *tau, char *err, size_t err_len);
/* A payload and a gravity vector, checked and moved into the payload joint's frame once (csm_table_prepare), for
 * any number of csm_table_payload_torque calls: a controller prepares again only when they change. Opaque: made by
 * csm_table_prepare for one open table, freed by csm_payload_release. */
typedef struct csm_payload csm_payload;

/* The bounds of a payload's values, as Python's Payload has them: beyond them no payload is physical. */
#define CSM_PAYLOAD_MAX_MASS 1e6    /* [kg] */
#define CSM_PAYLOAD_MAX_COM 1e3     /* each coordinate of the centre of mass [m] */
#define CSM_PAYLOAD_MAX_INERTIA 1e9 /* each of Ixx .. Izz [kg m^2] */

/* Prepare a payload and a gravity vector for table t, into *out (NULL on error). payload: NULL for none, or 10
 * values, m [kg], cx, cy, cz [m], Ixx, Ixy, Ixz, Iyy, Iyz, Izz [kg m^2] in the payload link's frame, the inertia
 * about the centre of mass (the wire's order): any physical body within the bounds above, or CSM_EINVAL naming the
 * value or condition that failed, as Python's Payload words it. gravity: NULL for the table's, or 3 finite values
 * [m/s^2] in the base frame. A payload needs a table built with --payload-link, a gravity vector one with a gravity
 * basis (exact tables do). Thread-safe; the payload is read-only afterwards, so threads may share it. */
int csm_table_prepare(const csm_table *t, const double *payload, const double *gravity, csm_payload **out,
                      char *err, size_t err_len);
/* Free a prepared payload (NULL: nothing). Once no call uses it; before or after its table is closed. */
void csm_payload_release(csm_payload *payload);
/* csm_table_torque (rigid: csm_table_rigid_torque) with a prepared payload and gravity vector for every state.
 * CSM_EINVAL for a payload prepared for another table, or for a table since closed (even one reopened at the same
 * address), and for one that is not a prepared payload, where its memory shows it (released, or never one). */
int csm_table_payload_torque(const csm_table *t, size_t batch, const double *q, const double *qd, const double *qdd,
                             const csm_payload *payload, int rigid, double *tau, char *err, size_t err_len);
/* G (B n), J (B n n) and C (B n n n); any of them may be NULL. */
int csm_table_terms(const csm_table *t, size_t batch, const double *q, double *g, double *j, double *c,
                    char *err, size_t err_len);
/* The mass matrix J with the rotor inertia (B n n). */
int csm_table_inertia(const csm_table *t, size_t batch, const double *q, double *j, char *err, size_t err_len);
/* The gravity torque G (B n). */
int csm_table_gravity(const csm_table *t, size_t batch, const double *q, double *g, char *err, size_t err_len);
/* The velocity torque h = [qd^T C_i qd]_i (B n). */
int csm_table_coriolis(const csm_table *t, size_t batch, const double *q, const double *qd, double *h,
                       char *err, size_t err_len);
/* The drives' friction torque at qd (B n). */
int csm_table_friction(const csm_table *t, size_t batch, const double *qd, double *f, char *err, size_t err_len);
/* Forward dynamics qdd = J^-1 (tau - G - h - friction), J factored by Cholesky (B n). */
int csm_table_accel(const csm_table *t, size_t batch, const double *q, const double *qd, const double *tau,
                    double *qdd, char *err, size_t err_len);
/* The rigid body alone: J without rotor inertia, no friction. */
int csm_table_rigid_accel(const csm_table *t, size_t batch, const double *q, const double *qd, const double *tau,
                          double *qdd, char *err, size_t err_len);

/* ---- Over Zenoh: the csm service --------------------------------------------------------------------------- */
/* In libcsm_client (CMake: csm::client; pkg-config: add -lcsm_client). One csm_client is used by one thread at a
 * time; open one per thread for concurrent queries.
 *
 * Every reply is checked whole before any output is written: each count against the bytes that follow and what
 * was asked, every value finite (a NaN or infinity is CSM_ESERVER, naming it), and its table's checksum against
 * csm_client_checksum(). A reply from another table is never CSM_OK.
 *
 * Which table: the client follows the servers' liveliness tokens (csm/live/<robot>/<dof>/<checksum hex>/<server
 * id>/<host>-<pid>), as Python's Client does. While live servers serve the robot with more than one table, an
 * unpinned client refuses every query, and its open, with CSM_EAMBIGUOUS naming the tables and their servers; a
 * pinned client asks every server and takes the reply of its own table. While the tokens name one table, an
 * unpinned client expects that one the same way, and refuses (CSM_ECHECKSUM) a reply from a table no live token
 * names: a queryable that declares no token cannot answer for the robot. When the only table changes (a SIGHUP
 * reload, or a restart onto another file), an unpinned client refuses the first reply from the new table with
 * CSM_ECHECKSUM naming both, and from then on reports and takes the new one (if its dof is the same); a pinned
 * client refuses every reply from another table. Servers that declare no token at all are taken as before.
 *
 * Errors of the calls: CSM_EINVAL (bad arguments), CSM_ETIMEOUT (no server reachable, or no reply within the
 * timeout: a silent or slow server, or a router's "Timeout"), CSM_ESERVER (the server refused the query, with its
 * message; or a malformed or non-finite reply), CSM_ECHECKSUM, CSM_EAMBIGUOUS, CSM_ENOMEM (no memory for the
 * query). */

typedef struct csm_client csm_client;

/* Connect to the csm service for `robot`. endpoint: e.g. "tcp/10.0.0.2:7447", or NULL to rely on the
 * configuration; zenoh_config_or_null: a Zenoh JSON5 configuration file (TLS, access control, mode), or NULL
 * for a client-mode session with multicast scouting off; mode: "client" or "peer" (NULL: client, or the
 * configuration's); checksum: the table every reply must come from, "sha256:<64 lowercase hex>" (NULL: any);
 * timeout_s: per query [s], and how long to wait for a server at open. It waits for a server, reads the
 * servers' tokens, and asks for the table's dof and checksum before returning. Returns CSM_OK with *out set, or
 * the error code (CSM_EINVAL, CSM_ECONNECT, CSM_ETIMEOUT, CSM_ESERVER, CSM_ECHECKSUM: the server's table is not
 * the pinned one, CSM_EAMBIGUOUS) with *out NULL and the message in err. */
int csm_client_connect(const char *robot, const char *endpoint, const char *zenoh_config_or_null, const char *mode,
                       const char *checksum, double timeout_s, csm_client **out, char *err, size_t err_len);
/* csm_client_connect without the mode or a pinned checksum: NULL on error, with the message in err. */
csm_client *csm_client_open(const char *robot, const char *endpoint, const char *zenoh_config_or_null,
                            double timeout_s, char *err, size_t err_len);
/* csm_client_connect, returning the client, or NULL on error (csm_client_connect also gives the code). */
csm_client *csm_client_open_ex(const char *robot, const char *endpoint, const char *zenoh_config_or_null,
                               const char *mode, const char *checksum, double timeout_s, char *err,
                               size_t err_len);
void csm_client_close(csm_client *c);
int csm_client_dof(const csm_client *c);
/* The table of the replies the client takes, "sha256:<hex>". The pointer is valid until csm_client_close; an
 * unpinned client's string changes in place when it follows a new table (see above). */
const char *csm_client_checksum(const csm_client *c);

int csm_client_torque(csm_client *c, size_t batch, const double *q, const double *qd, const double *qdd,
                      double *tau, char *err, size_t err_len);
int csm_client_rigid_torque(csm_client *c, size_t batch, const double *q, const double *qd, const double *qdd,
                            double *tau, char *err, size_t err_len);
/* g, j or cc may be NULL. */
int csm_client_terms(csm_client *c, size_t batch, const double *q, double *g, double *j, double *cc, char *err,
                     size_t err_len);
int csm_client_inertia(csm_client *c, size_t batch, const double *q, double *j, char *err, size_t err_len);
int csm_client_gravity(csm_client *c, size_t batch, const double *q, double *g, char *err, size_t err_len);
int csm_client_coriolis(csm_client *c, size_t batch, const double *q, const double *qd, double *h, char *err,
                        size_t err_len);
int csm_client_friction(csm_client *c, size_t batch, const double *qd, double *f, char *err, size_t err_len);
int csm_client_accel(csm_client *c, size_t batch, const double *q, const double *qd, const double *tau,
                     double *qdd, char *err, size_t err_len);
int csm_client_rigid_accel(csm_client *c, size_t batch, const double *q, const double *qd, const double *tau,
                           double *qdd, char *err, size_t err_len);

/* ---- A deadline: a controller never goes without an answer ---------------------------------------------------
 * With a deadline set, csm_client_torque and csm_client_rigid_torque wait at most deadline_s [s] for the server's
 * reply; a reply that is later, or missing (the query ended without one, or could not be sent), is answered from
 * the local table t in process, with csm_table_torque or csm_table_rigid_torque: the server's table, so the same
 * bits. A csm server's refusal (CSM_ESERVER, e.g. a position out of range) is returned as it is, and a reply that
 * came in time is checked as always. t must be the table the client takes replies from (csm_client_checksum): any
 * other is refused with CSM_ECHECKSUM naming both; and if the servers' table changes later (a reload), the client
 * stops answering from t and waits for the server as without a deadline. While several tables are live (a pinned
 * client asking every server), queries wait as without one. t is the caller's: it must stay open while the client
 * may use it. deadline_s: > 0 and at most the client's timeout; 0 with t NULL turns the deadline off. Outputs may
 * not share memory with inputs for a local answer (csm_table_torque refuses that, CSM_EINVAL). Defined below, in
 * this header: a program that calls it links libcsm and libcsm_client (CMake: csm::client). */
static inline int csm_client_set_deadline(csm_client *c, double deadline_s, const csm_table *t, char *err,
                                          size_t err_len);
/* Which answered the torque calls since the deadline was set: counts[0] the server, counts[1] the local table, of
 * which counts[2] because no reply came within the deadline and counts[3] because the query ended without one.
 * Returns CSM_EINVAL for a NULL argument. */
int csm_client_answers(const csm_client *c, unsigned long long counts[4]);
/* 1 if the last torque call was answered from the local table, 0 if by the server, -1 before any or for NULL. */
int csm_client_last_local(const csm_client *c);

/* What csm_client_set_deadline hands to the client library, which does not link libcsm: the table, its checksum
 * and dof, and the two evaluation calls (the client is libcsm_client, a Rust library; the table is libcsm's). */
typedef int (*csm_torque_fn)(const csm_table *t, size_t batch, const double *q, const double *qd, const double *qdd,
                             double *tau, char *err, size_t err_len);
int csm_client_set_local(csm_client *c, double deadline_s, const csm_table *t, const char *checksum, int dof,
                         csm_torque_fn torque, csm_torque_fn rigid_torque, char *err, size_t err_len);

static inline int csm_client_set_deadline(csm_client *c, double deadline_s, const csm_table *t, char *err,
                                          size_t err_len) {
    return csm_client_set_local(c, deadline_s, t, t ? csm_table_checksum(t) : NULL, t ? csm_table_dof(t) : 0,
                                csm_table_torque, csm_table_rigid_torque, err, err_len);
}

#ifdef __cplusplus
}
#endif

#endif
