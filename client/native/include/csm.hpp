// csm: CSM table dynamics for native controllers, C++17, header-only over the C API (csm.h).
//
// csm::Table evaluates a table file in process; csm::Client asks the csm service over Zenoh. Both have the same
// calls, shaped like ros2_control's inverse_dynamics_solver::InverseDynamicsSolver (getInertiaMatrix,
// getCoriolisVector, getGravityVector, getFrictionVector, getTorques), so a ros2_control plugin is a thin adapter
// and switching between the two is one type. Arguments are any contiguous containers of double (std::vector,
// std::array, Eigen vectors, raw csm::view); with Eigen included before this header, the value-returning calls
// return Eigen types. Errors throw csm::Error, which carries the C code.
//
// Units: [rad or m], [rad/s or m/s], [rad/s^2 or m/s^2], torques [N m or N], inertia [kg m^2].
#ifndef CSM_HPP
#define CSM_HPP

#include <cstddef>
#include <initializer_list>
#include <memory>
#include <stdexcept>
#include <string>
#include <type_traits>
#include <utility>
#include <vector>

#include "csm.h"

namespace csm {

/// A failed call: what() is the message, code() the CSM_E* code.
class Error : public std::runtime_error {
public:
    Error(int code, const std::string &message)
        : std::runtime_error(std::string(csm_strerror(code)) + ": " + message), code_(code) {}
    int code() const noexcept { return code_; }

private:
    int code_;
};

/// A read-only view of contiguous doubles (std::span<const double> for C++17).
struct view {
    const double *data;
    std::size_t size;
    view(const double *d, std::size_t n) : data(d), size(n) {}
    template <class C, class = decltype(std::declval<const C &>().data()),
              class = decltype(std::declval<const C &>().size())>
    view(const C &c) : data(c.data()), size(static_cast<std::size_t>(c.size())) {}
};

/// A writable view of contiguous doubles.
struct out_view {
    double *data;
    std::size_t size;
    out_view(double *d, std::size_t n) : data(d), size(n) {}
    template <class C, class = decltype(std::declval<C &>().data()), class = decltype(std::declval<C &>().size()),
              class = std::enable_if_t<!std::is_const<std::remove_pointer_t<decltype(std::declval<C &>().data())>>::value>>
    out_view(C &c) : data(c.data()), size(static_cast<std::size_t>(c.size())) {}
};

#ifdef EIGEN_WORLD_VERSION
using Vector = Eigen::VectorXd;
using Matrix = Eigen::MatrixXd;  // J is symmetric, so its storage order does not matter
inline Vector make_vector(std::size_t n) { return Vector::Zero(static_cast<Eigen::Index>(n)); }
inline Matrix make_matrix(std::size_t n) { return Matrix::Zero(static_cast<Eigen::Index>(n), static_cast<Eigen::Index>(n)); }
#else
using Vector = std::vector<double>;
using Matrix = std::vector<double>;  // row-major n x n
inline Vector make_vector(std::size_t n) { return Vector(n); }
inline Matrix make_matrix(std::size_t n) { return Matrix(n * n); }
#endif

namespace detail {
inline void check(int rc, const char *err) {
    if (rc != CSM_OK) throw Error(rc, err);
}
}  // namespace detail

/// The ros2_control-shaped calls, for any source of dynamics that implements the batch calls of Derived.
template <class Derived>
class Solver {
public:
    /// J(q) with the rotor inertia [kg m^2].
    Matrix getInertiaMatrix(view q) const {
        Matrix j = make_matrix(self().dof());
        inertia(q, out_view(j.data(), static_cast<std::size_t>(j.size())));
        return j;
    }
    /// h = [qd^T C_i(q) qd]_i, the Coriolis and centrifugal torque [N m].
    Vector getCoriolisVector(view q, view qd) const {
        Vector h = make_vector(self().dof());
        coriolis(q, qd, out_view(h.data(), static_cast<std::size_t>(h.size())));
        return h;
    }
    /// G(q) [N m].
    Vector getGravityVector(view q) const {
        Vector g = make_vector(self().dof());
        gravity(q, out_view(g.data(), static_cast<std::size_t>(g.size())));
        return g;
    }
    /// The drives' friction at qd [N m].
    Vector getFrictionVector(view qd) const {
        Vector f = make_vector(self().dof());
        friction(qd, out_view(f.data(), static_cast<std::size_t>(f.size())));
        return f;
    }
    /// Inverse dynamics: G + J qdd + h + friction [N m].
    Vector getTorques(view q, view qd, view qdd) const {
        Vector tau = make_vector(self().dof());
        torque(q, qd, qdd, out_view(tau.data(), static_cast<std::size_t>(tau.size())));
        return tau;
    }

    // Batches (B states, row-major, B inferred from the sizes) and results written in place: no allocation.
    void torque(view q, view qd, view qdd, out_view tau) const {
        char err[512];
        std::size_t b = batch(q, {qd, qdd}, tau, 1);
        detail::check(self().c_torque(b, q.data, qd.data, qdd.data, tau.data, err, sizeof err), err);
    }
    void inertia(view q, out_view j) const {
        char err[512];
        std::size_t b = batch(q, {}, j, self().dof());
        detail::check(self().c_inertia(b, q.data, j.data, err, sizeof err), err);
    }
    void gravity(view q, out_view g) const {
        char err[512];
        std::size_t b = batch(q, {}, g, 1);
        detail::check(self().c_gravity(b, q.data, g.data, err, sizeof err), err);
    }
    void coriolis(view q, view qd, out_view h) const {
        char err[512];
        std::size_t b = batch(q, {qd}, h, 1);
        detail::check(self().c_coriolis(b, q.data, qd.data, h.data, err, sizeof err), err);
    }
    void friction(view qd, out_view f) const {
        char err[512];
        std::size_t b = batch(qd, {}, f, 1);
        detail::check(self().c_friction(b, qd.data, f.data, err, sizeof err), err);
    }
    void accel(view q, view qd, view tau, out_view qdd) const {
        char err[512];
        std::size_t b = batch(q, {qd, tau}, qdd, 1);
        detail::check(self().c_accel(b, q.data, qd.data, tau.data, qdd.data, err, sizeof err), err);
    }
    /// G (B n), J (B n n) and C (B n n n).
    void terms(view q, out_view g, out_view j, out_view c) const {
        char err[512];
        std::size_t n = self().dof(), b = batch(q, {}, g, 1);
        if (j.size != b * n * n || c.size != b * n * n * n)
            throw Error(CSM_EINVAL, "J and C must hold B n^2 and B n^3 doubles");
        detail::check(self().c_terms(b, q.data, g.data, j.data, c.data, err, sizeof err), err);
    }
    /// Forward dynamics of one state.
    Vector getAccelerations(view q, view qd, view tau) const {
        Vector qdd = make_vector(self().dof());
        accel(q, qd, tau, out_view(qdd.data(), static_cast<std::size_t>(qdd.size())));
        return qdd;
    }

protected:
    const Derived &self() const { return static_cast<const Derived &>(*this); }
    // The batch size of inputs of B n doubles each and an output of B n * per doubles, or throw.
    std::size_t batch(view first, std::initializer_list<view> more, out_view out, std::size_t per) const {
        std::size_t n = self().dof();
        if (n == 0 || first.size % n || first.size == 0)
            throw Error(CSM_EINVAL, "an input of " + std::to_string(first.size) + " doubles, expected B x " +
                                        std::to_string(n) + " with B >= 1");
        std::size_t b = first.size / n;
        for (const view &v : more)
            if (v.size != first.size)
                throw Error(CSM_EINVAL, "inputs of " + std::to_string(first.size) + " and " + std::to_string(v.size) +
                                            " doubles, expected the same size");
        if (out.size != b * n * per)
            throw Error(CSM_EINVAL, "an output of " + std::to_string(out.size) + " doubles, expected " +
                                        std::to_string(b * n * per));
        return b;
    }
};

/// A payload and gravity vector prepared by Table::prepare (csm_payload, released when the last owner goes): valid
/// with the table that prepared it; movable, not copyable.
class Payload {
public:
    explicit Payload(csm_payload *p) : p_(p) {}
    const csm_payload *get() const noexcept { return p_.get(); }

private:
    struct Release {
        void operator()(csm_payload *p) const { csm_payload_release(p); }
    };
    std::unique_ptr<csm_payload, Release> p_;
};

/// A table file, evaluated in process. Safe to share between threads. Outputs must not overlap inputs (csm.h).
class Table : public Solver<Table> {
public:
    /// Open and validate a table file (format version 3); readers: concurrent callers (0: the default pool).
    /// Throws csm::Error with csm_table_load's code: CSM_EIO for a file that cannot be read, CSM_EFORMAT for one
    /// that is not a valid table.
    explicit Table(const std::string &path, int readers = 0) {
        char err[512];
        csm_table *t = nullptr;
        int rc = csm_table_load(path.c_str(), readers > 0 ? readers : 0, &t, err, sizeof err);
        if (rc != CSM_OK) throw Error(rc, err);
        t_.reset(t);
    }
    std::size_t dof() const { return static_cast<std::size_t>(csm_table_dof(t_.get())); }
    std::string robot() const { return csm_table_robot(t_.get()); }
    std::vector<std::string> joint_names() const {
        std::vector<std::string> names;
        for (std::size_t i = 0; i < dof(); i++) names.emplace_back(csm_table_joint_name(t_.get(), static_cast<int>(i)));
        return names;
    }
    /// Joint i's valid positions [rad or m]; +-infinity where unbounded.
    std::pair<double, double> range(std::size_t i) const {
        double lo, hi;
        if (csm_table_range(t_.get(), static_cast<int>(i), &lo, &hi)) throw Error(CSM_EINVAL, "no joint " + std::to_string(i));
        return {lo, hi};
    }
    /// The C handle, for calls this wrapper does not have.
    const csm_table *get() const { return t_.get(); }

    /// A payload and a gravity vector, checked once for any number of torque() calls on this table. payload:
    /// nullptr, or 10 values, m [kg], cx, cy, cz [m], Ixx, Ixy, Ixz, Iyy, Iyz, Izz [kg m^2] in the payload link's
    /// frame (the inertia about the centre of mass); gravity: nullptr for the table's, or 3 values [m/s^2] in the
    /// base frame.
    Payload prepare(const double *payload, const double *gravity = nullptr) const {
        char err[512];
        csm_payload *p = nullptr;
        detail::check(csm_table_prepare(t_.get(), payload, gravity, &p, err, sizeof err), err);
        return Payload(p);
    }
    /// torque() with a payload prepared by this table's prepare() for every state of the batch.
    void torque(view q, view qd, view qdd, out_view tau, const Payload &payload, bool rigid = false) const {
        char err[512];
        std::size_t b = batch(q, {qd, qdd}, tau, 1);
        detail::check(csm_table_payload_torque(t_.get(), b, q.data, qd.data, qdd.data, payload.get(), rigid ? 1 : 0,
                                               tau.data, err, sizeof err),
                      err);
    }
    using Solver<Table>::torque;

    // The C calls Solver uses.
    int c_torque(std::size_t b, const double *q, const double *qd, const double *qdd, double *tau, char *e, std::size_t l) const {
        return csm_table_torque(t_.get(), b, q, qd, qdd, tau, e, l);
    }
    int c_inertia(std::size_t b, const double *q, double *j, char *e, std::size_t l) const {
        return csm_table_inertia(t_.get(), b, q, j, e, l);
    }
    int c_gravity(std::size_t b, const double *q, double *g, char *e, std::size_t l) const {
        return csm_table_gravity(t_.get(), b, q, g, e, l);
    }
    int c_coriolis(std::size_t b, const double *q, const double *qd, double *h, char *e, std::size_t l) const {
        return csm_table_coriolis(t_.get(), b, q, qd, h, e, l);
    }
    int c_friction(std::size_t b, const double *qd, double *f, char *e, std::size_t l) const {
        return csm_table_friction(t_.get(), b, qd, f, e, l);
    }
    int c_accel(std::size_t b, const double *q, const double *qd, const double *tau, double *qdd, char *e, std::size_t l) const {
        return csm_table_accel(t_.get(), b, q, qd, tau, qdd, e, l);
    }
    int c_terms(std::size_t b, const double *q, double *g, double *j, double *c, char *e, std::size_t l) const {
        return csm_table_terms(t_.get(), b, q, g, j, c, e, l);
    }

private:
    struct Close {
        void operator()(csm_table *t) const { csm_table_close(t); }
    };
    std::unique_ptr<csm_table, Close> t_;
};

/// The csm service over Zenoh (link csm::client). One Client is used by one thread at a time. Every reply is
/// checked whole, its values finite and its table the one checksum() names (see csm.h).
class Client : public Solver<Client> {
public:
    /// Connect to the service of `robot`; endpoint: e.g. "tcp/10.0.0.2:7447" (empty: the configuration's);
    /// zenoh_config: a Zenoh JSON5 file (empty: client mode, no multicast scouting); mode: "client" or "peer"
    /// (empty: client, or the configuration's); checksum: the table every reply must come from (empty: any).
    /// Throws csm::Error with csm_client_connect's code: CSM_EAMBIGUOUS when the robot is served with several
    /// tables and no checksum is given, CSM_ETIMEOUT when no server answers, CSM_ECHECKSUM, CSM_ECONNECT, ...
    explicit Client(const std::string &robot, const std::string &endpoint = "", const std::string &zenoh_config = "",
                    double timeout_s = 1.0, const std::string &mode = "", const std::string &checksum = "") {
        char err[512];
        auto opt = [](const std::string &s) { return s.empty() ? nullptr : s.c_str(); };
        csm_client *c = nullptr;
        int rc = csm_client_connect(robot.c_str(), opt(endpoint), opt(zenoh_config), opt(mode), opt(checksum),
                                    timeout_s, &c, err, sizeof err);
        detail::check(rc, err);
        c_.reset(c);
    }
    std::size_t dof() const { return static_cast<std::size_t>(csm_client_dof(c_.get())); }
    /// The table of the replies taken, "sha256:<hex>" (an unpinned client follows a reload: see csm.h).
    std::string checksum() const { return csm_client_checksum(c_.get()); }
    csm_client *get() const { return c_.get(); }
    /// Answer torque calls whose reply is not back within deadline_s [s] from `local` in process, the same table
    /// as the server's (csm_client_set_deadline: CSM_ECHECKSUM for another). `local` must outlive the client's
    /// use of it. deadline_s 0 turns it off.
    void set_deadline(double deadline_s, const Table *local) {
        char err[512];
        detail::check(csm_client_set_deadline(c_.get(), deadline_s, local ? local->get() : nullptr, err, sizeof err),
                      err);
    }
    /// Which answered the torque calls since set_deadline (csm_client_answers).
    struct Answers {
        unsigned long long server, local, late, missing;
    };
    Answers answers() const {
        unsigned long long n[4] = {0, 0, 0, 0};
        csm_client_answers(c_.get(), n);
        return {n[0], n[1], n[2], n[3]};
    }
    /// Whether the last torque call was answered from the local table.
    bool last_local() const { return csm_client_last_local(c_.get()) == 1; }

    int c_torque(std::size_t b, const double *q, const double *qd, const double *qdd, double *tau, char *e, std::size_t l) const {
        return csm_client_torque(c_.get(), b, q, qd, qdd, tau, e, l);
    }
    int c_inertia(std::size_t b, const double *q, double *j, char *e, std::size_t l) const {
        return csm_client_inertia(c_.get(), b, q, j, e, l);
    }
    int c_gravity(std::size_t b, const double *q, double *g, char *e, std::size_t l) const {
        return csm_client_gravity(c_.get(), b, q, g, e, l);
    }
    int c_coriolis(std::size_t b, const double *q, const double *qd, double *h, char *e, std::size_t l) const {
        return csm_client_coriolis(c_.get(), b, q, qd, h, e, l);
    }
    int c_friction(std::size_t b, const double *qd, double *f, char *e, std::size_t l) const {
        return csm_client_friction(c_.get(), b, qd, f, e, l);
    }
    int c_accel(std::size_t b, const double *q, const double *qd, const double *tau, double *qdd, char *e, std::size_t l) const {
        return csm_client_accel(c_.get(), b, q, qd, tau, qdd, e, l);
    }
    int c_terms(std::size_t b, const double *q, double *g, double *j, double *c, char *e, std::size_t l) const {
        return csm_client_terms(c_.get(), b, q, g, j, c, e, l);
    }

private:
    struct Close {
        void operator()(csm_client *c) const { csm_client_close(c); }
    };
    std::unique_ptr<csm_client, Close> c_;
};

}  // namespace csm

#endif
