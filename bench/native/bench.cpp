// libcsm and Pinocchio's C++ algorithms, side by side in one process, on the same states. csm evaluates the
// rigid body (no rotor inertia, no friction), as rnea, crba and aba do.
// Usage: bench_native TABLE URDF ROUNDS [GENERATED.so]. Prints one JSON object per measure: ns per state for
// one state at a time and for a batch of 1000, csm against its Pinocchio counterpart, and the largest
// disagreement. With a generated kernel (client/codegen.py, built by python -m bench.native), its torque is
// timed too, in the same rounds: each round times libcsm, the generated kernel and Pinocchio in turn, in
// wall-clock time and in the thread's own CPU time (which a loaded machine's other processes do not add to).
#include <dlfcn.h>
#include <time.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <functional>
#include <random>
#include <string>
#include <vector>

#include <pinocchio/algorithm/aba.hpp>
#include <pinocchio/algorithm/crba.hpp>
#include <pinocchio/algorithm/rnea.hpp>
#include <pinocchio/parsers/urdf.hpp>

#include "csm.h"

using Clock = std::chrono::steady_clock;

template <class F>
static double best_ns(int rounds, int calls, F f) {  // the median round, ns per call
    std::vector<double> r;
    for (int k = 0; k < rounds; k++) {
        auto t0 = Clock::now();
        for (int i = 0; i < calls; i++) f(i);
        r.push_back(std::chrono::duration<double, std::nano>(Clock::now() - t0).count() / calls);
    }
    std::sort(r.begin(), r.end());
    return r[r.size() / 2];
}

static double thread_ns() {
    timespec ts;
    clock_gettime(CLOCK_THREAD_CPUTIME_ID, &ts);
    return ts.tv_sec * 1e9 + ts.tv_nsec;
}

struct Timed {
    double wall, cpu;  // the median round, ns per call
};

// Each round times every candidate in turn (interleaved), so that a change in the machine's load falls on all.
static std::vector<Timed> interleaved(int rounds, int calls, const std::vector<std::function<void(int)>> &fs) {
    std::vector<std::vector<double>> wall(fs.size()), cpu(fs.size());
    for (int k = 0; k < rounds; k++)
        for (size_t c = 0; c < fs.size(); c++) {
            auto t0 = Clock::now();
            double c0 = thread_ns();
            for (int i = 0; i < calls; i++) fs[c](i);
            cpu[c].push_back((thread_ns() - c0) / calls);
            wall[c].push_back(std::chrono::duration<double, std::nano>(Clock::now() - t0).count() / calls);
        }
    std::vector<Timed> out;
    for (size_t c = 0; c < fs.size(); c++) {
        std::sort(wall[c].begin(), wall[c].end());
        std::sort(cpu[c].begin(), cpu[c].end());
        out.push_back({wall[c][rounds / 2], cpu[c][rounds / 2]});
    }
    return out;
}

typedef int (*gen_torque_fn)(int64_t, int64_t, const double *, const double *, const double *, int, double *,
                             int64_t *);

int main(int argc, char **argv) {
    if (argc < 4) return 2;
    char err[512];
    csm_table *t = csm_table_open(argv[1], err, sizeof err);
    if (!t) {
        std::fprintf(stderr, "%s\n", err);
        return 1;
    }
    pinocchio::Model model;
    pinocchio::urdf::buildModel(argv[2], model);
    pinocchio::Data data(model);
    const int rounds = std::atoi(argv[3]), n = csm_table_dof(t), B = 1000;
    if (model.nv != n) {
        std::fprintf(stderr, "model has %d joints, table %d\n", (int)model.nv, n);
        return 1;
    }
    std::mt19937_64 rng(1);
    std::vector<double> q(B * n), qd(B * n), qdd(B * n), tau(B * n), out(B * n), jm(B * n * n);
    for (int s = 0; s < B; s++)
        for (int j = 0; j < n; j++) {
            double lo, hi;
            csm_table_range(t, j, &lo, &hi);
            lo = std::max(lo, std::max(-3.0, (double)model.lowerPositionLimit[j]));
            hi = std::min(hi, std::min(3.0, (double)model.upperPositionLimit[j]));
            q[s * n + j] = std::uniform_real_distribution<double>(lo, hi)(rng);
            qd[s * n + j] = std::normal_distribution<double>(0, 1)(rng);
            qdd[s * n + j] = std::normal_distribution<double>(0, 1)(rng);
        }
    using V = Eigen::Map<const Eigen::VectorXd>;
    auto qv = [&](const std::vector<double> &x, int s) { return V(x.data() + s * n, n); };
    // agreement first: the same robot, to round-off
    double worst = 0;
    csm_table_rigid_torque(t, B, q.data(), qd.data(), qdd.data(), tau.data(), err, sizeof err);
    for (int s = 0; s < B; s++) {
        const Eigen::VectorXd &r = pinocchio::rnea(model, data, qv(q, s), qv(qd, s), qv(qdd, s));
        for (int j = 0; j < n; j++) worst = std::max(worst, std::abs(r[j] - tau[s * n + j]));
    }
    const int calls = 20000;
    volatile double sink = 0;
    auto row = [&](const char *what, double csm_one, double pin_one, double csm_batch, double pin_batch, double diff) {
        std::printf("{\"measure\": \"%s\", \"dof\": %d, \"csm_one_ns\": %.1f, \"pin_one_ns\": %.1f, "
                    "\"csm_batch_ns\": %.1f, \"pin_batch_ns\": %.1f, \"max_abs_diff\": %.3g}\n",
                    what, n, csm_one, pin_one, csm_batch, pin_batch, diff);
    };
    double c1 = best_ns(rounds, calls, [&](int i) {
        int s = i % B;
        csm_table_rigid_torque(t, 1, &q[s * n], &qd[s * n], &qdd[s * n], &out[0], err, sizeof err);
        sink = sink + out[0];
    });
    double p1 = best_ns(rounds, calls, [&](int i) {
        int s = i % B;
        sink = sink + pinocchio::rnea(model, data, qv(q, s), qv(qd, s), qv(qdd, s))[0];
    });
    double cb = best_ns(rounds, 20, [&](int) { csm_table_rigid_torque(t, B, q.data(), qd.data(), qdd.data(), tau.data(), err, sizeof err); }) / B;
    double pb = best_ns(rounds, 20, [&](int) {
        for (int s = 0; s < B; s++) sink = sink + pinocchio::rnea(model, data, qv(q, s), qv(qd, s), qv(qdd, s))[0];
    }) / B;
    row("torque vs rnea", c1, p1, cb, pb, worst);
    if (argc > 4) {  // the generated kernel, interleaved with libcsm and rnea, wall and thread CPU time
        void *h = dlopen(argv[4], RTLD_NOW | RTLD_LOCAL);
        gen_torque_fn gen = h ? (gen_torque_fn)dlsym(h, "csm_gen_torque") : nullptr;
        if (!gen) {
            std::fprintf(stderr, "%s\n", dlerror());
            return 1;
        }
        int64_t bad[2];
        std::vector<double> gt(B * n);
        double gworst = 0, lworst = 0;
        gen(B, n, q.data(), qd.data(), qdd.data(), 1, gt.data(), bad);
        for (int s = 0; s < B; s++) {
            const Eigen::VectorXd &r = pinocchio::rnea(model, data, qv(q, s), qv(qd, s), qv(qdd, s));
            for (int j = 0; j < n; j++) {
                gworst = std::max(gworst, std::abs(r[j] - gt[s * n + j]));
                lworst = std::max(lworst, std::abs(tau[s * n + j] - gt[s * n + j]));
            }
        }
        auto one = interleaved(rounds, calls, {
            [&](int i) {
                int s = i % B;
                csm_table_rigid_torque(t, 1, &q[s * n], &qd[s * n], &qdd[s * n], &out[0], err, sizeof err);
                sink = sink + out[0];
            },
            [&](int i) {
                int s = i % B;
                gen(1, n, &q[s * n], &qd[s * n], &qdd[s * n], 1, &out[0], bad);
                sink = sink + out[0];
            },
            [&](int i) {
                int s = i % B;
                sink = sink + pinocchio::rnea(model, data, qv(q, s), qv(qd, s), qv(qdd, s))[0];
            },
        });
        auto batch = interleaved(rounds, 20, {
            [&](int) { csm_table_rigid_torque(t, B, q.data(), qd.data(), qdd.data(), tau.data(), err, sizeof err); },
            [&](int) { gen(B, n, q.data(), qd.data(), qdd.data(), 1, gt.data(), bad); },
            [&](int) {
                for (int s = 0; s < B; s++) sink = sink + pinocchio::rnea(model, data, qv(q, s), qv(qd, s), qv(qdd, s))[0];
            },
        });
        std::printf("{\"generated\": \"torque vs rnea\", \"dof\": %d, \"max_abs_diff\": %.3g, "
                    "\"vs_libcsm\": %.3g", n, gworst, lworst);
        const char *names[3] = {"csm", "gen", "pin"};
        for (int c = 0; c < 3; c++)
            std::printf(", \"%s_one_wall_ns\": %.1f, \"%s_one_cpu_ns\": %.1f, \"%s_batch_wall_ns\": %.1f, "
                        "\"%s_batch_cpu_ns\": %.1f",
                        names[c], one[c].wall, names[c], one[c].cpu, names[c], batch[c].wall / B, names[c],
                        batch[c].cpu / B);
        std::printf("}\n");
    }
    // the mass matrix
    double wj = 0;
    csm_table_inertia(t, B, q.data(), jm.data(), err, sizeof err);
    for (int s = 0; s < B; s += 10) {
        pinocchio::crba(model, data, qv(q, s));
        data.M.triangularView<Eigen::StrictlyLower>() = data.M.transpose().triangularView<Eigen::StrictlyLower>();
        for (int a = 0; a < n * n; a++) wj = std::max(wj, std::abs(data.M(a / n, a % n) - jm[s * n * n + a]));
    }
    c1 = best_ns(rounds, calls, [&](int i) {
        int s = i % B;
        csm_table_inertia(t, 1, &q[s * n], &jm[0], err, sizeof err);
        sink = sink + jm[0];
    });
    p1 = best_ns(rounds, calls, [&](int i) { sink = sink + pinocchio::crba(model, data, qv(q, i % B))(0, 0); });
    cb = best_ns(rounds, 20, [&](int) { csm_table_inertia(t, B, q.data(), jm.data(), err, sizeof err); }) / B;
    pb = best_ns(rounds, 20, [&](int) {
        for (int s = 0; s < B; s++) sink = sink + pinocchio::crba(model, data, qv(q, s))(0, 0);
    }) / B;
    row("inertia vs crba", c1, p1, cb, pb, wj);
    // forward dynamics, from the torques above
    double wa = 0;
    csm_table_rigid_accel(t, B, q.data(), qd.data(), tau.data(), out.data(), err, sizeof err);
    for (int s = 0; s < B; s += 10) {
        const Eigen::VectorXd &a = pinocchio::aba(model, data, qv(q, s), qv(qd, s), qv(tau, s));
        for (int j = 0; j < n; j++) wa = std::max(wa, std::abs(a[j] - out[s * n + j]));
    }
    c1 = best_ns(rounds, calls / 4, [&](int i) {
        int s = i % B;
        csm_table_rigid_accel(t, 1, &q[s * n], &qd[s * n], &tau[s * n], &out[0], err, sizeof err);
        sink = sink + out[0];
    });
    p1 = best_ns(rounds, calls / 4, [&](int i) {
        int s = i % B;
        sink = sink + pinocchio::aba(model, data, qv(q, s), qv(qd, s), qv(tau, s))[0];
    });
    cb = best_ns(rounds, 10, [&](int) { csm_table_rigid_accel(t, B, q.data(), qd.data(), tau.data(), out.data(), err, sizeof err); }) / B;
    pb = best_ns(rounds, 10, [&](int) {
        for (int s = 0; s < B; s++) sink = sink + pinocchio::aba(model, data, qv(q, s), qv(qd, s), qv(tau, s))[0];
    }) / B;
    row("accel vs aba", c1, p1, cb, pb, wa);
    std::printf("{\"coefficients\": %zu}\n", csm_table_coefficients(t));
    csm_table_close(t);
    return sink == 12345.678 ? 3 : 0;
}
