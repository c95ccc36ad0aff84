// The C++ twin of bench/closed_loop.py: a computed-torque controller on MuJoCo at 1 kHz, paced in wall time, fed
// forward by the csm server over Zenoh (libcsm's client), optionally with a deadline and the table in process.
//
//   closed_loop MODEL.mjb TABLE.csm ENDPOINT SECONDS REFERENCE [DEADLINE_S [sleep|spin]] [--gravity GX GY GZ]
//       [--block TICKS]
//
// MODEL.mjb: the MuJoCo model bench/closed_loop.py builds (the URDF without meshes, the table's armature and
// viscous damping, Euler steps of 1 ms), saved with mujoco.mj_saveModel; the Coulomb friction is added here with
// csm's law from the table's drives, as the Python example's CoulombFriction does. REFERENCE: four lines of n
// numbers, the centre [rad], amplitude [rad], frequency [Hz] and phase [rad] of q_ref = c + a sin(2 pi f t + p).
// DEADLINE_S: 0 for none. sleep|spin: pace by sleeping until the next tick, or by spinning on the clock.
// --gravity: the model's gravity vector [m/s^2] in the base frame, when it is not the table's. libcsm's client sends
// no gravity vector, so the server's torque (the table's gravity) is corrected in process by the difference of the
// gravity torques, G(q; g) - G(q; g_table), both from the table (csm_table_prepare): exact, as G is linear in g.
// --block TICKS: after every TICKS ticks print "pause" and wait for a line on stdin before the next tick, the
// pacing starting again then (a baseline measured in between, under the same load; the simulation is unchanged).
// Prints one JSON line: round trips [us] (p50, p99, p99.9, max), replies later than 1 ms, who answered, and the
// tracking error RMS and max [rad].
#include <mujoco/mujoco.h>

#include <algorithm>
#include <cerrno>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <fstream>
#include <string>
#include <thread>
#include <vector>

#include "csm.hpp"

static std::vector<double> coulomb_pos, coulomb_neg;

// csm's Coulomb law as a passive force: -Tc+ while qd > 0, -Tc- while qd < 0, 0 at rest [N m]
static void coulomb(const mjModel *m, mjData *d) {
    for (int i = 0; i < m->nv; i++) {
        double v = d->qvel[i];
        d->qfrc_passive[i] -= v > 0 ? coulomb_pos[i] : v < 0 ? coulomb_neg[i] : 0.0;
    }
}

static double percentile(std::vector<double> v, double p) {
    std::sort(v.begin(), v.end());
    double pos = p / 100.0 * static_cast<double>(v.size() - 1);  // numpy's linear interpolation
    std::size_t lo = static_cast<std::size_t>(pos);
    std::size_t hi = std::min(lo + 1, v.size() - 1);
    return v[lo] + (v[hi] - v[lo]) * (pos - static_cast<double>(lo));
}

// A whole argument as a finite double (atof took "abc" for 0).
static bool number(const char *text, double *out) {
    char *end = nullptr;
    errno = 0;
    double v = std::strtod(text, &end);
    if (end == text || *end != '\0' || errno == ERANGE || !std::isfinite(v)) return false;
    *out = v;
    return true;
}

int main(int argc, char **argv) {
    const char *usage =
        "usage: closed_loop MODEL.mjb TABLE.csm ENDPOINT SECONDS REFERENCE [DEADLINE_S [sleep|spin]] "
        "[--gravity GX GY GZ] [--block TICKS]\n";
    if (argc < 6) {
        std::fprintf(stderr, "%s", usage);
        return 2;
    }
    double seconds = 0;
    if (!number(argv[4], &seconds) || seconds <= 0) {
        std::fprintf(stderr, "closed_loop: SECONDS=%s is not a positive number\n%s", argv[4], usage);
        return 2;
    }
    double deadline = 0.0;
    bool spin = false, tilted = false;
    double gravity[3] = {0, 0, 0};
    long block = 0;
    for (int i = 6, positional = 0; i < argc; i++) {
        if (std::strcmp(argv[i], "--gravity") == 0 && i + 3 < argc) {
            for (int k = 0; k < 3; k++, i++) {
                if (!number(argv[i + 1], &gravity[k])) {
                    std::fprintf(stderr, "closed_loop: --gravity component %s is not a number\n", argv[i + 1]);
                    return 2;
                }
            }
            tilted = true;
        } else if (std::strcmp(argv[i], "--block") == 0 && i + 1 < argc) {
            block = std::atol(argv[++i]);
        } else if (positional == 0 && argv[i][0] != '-') {
            if (!number(argv[i], &deadline) || deadline < 0) {
                std::fprintf(stderr, "closed_loop: DEADLINE_S=%s is not a number >= 0\n%s", argv[i], usage);
                return 2;
            }
            positional++;
        } else if (positional == 1 && (std::strcmp(argv[i], "spin") == 0 || std::strcmp(argv[i], "sleep") == 0)) {
            spin = std::strcmp(argv[i], "spin") == 0;
            positional++;
        } else {
            std::fprintf(stderr, "closed_loop: unexpected argument %s\n%s", argv[i], usage);
            return 2;
        }
    }
    char err[1000];
    mjModel *m = mj_loadModel(argv[1], nullptr);
    if (!m) {
        std::fprintf(stderr, "cannot load MuJoCo model %s\n", argv[1]);
        return 2;
    }
    for (int k = 0; tilted && k < 3; k++) {  // the correction is for the gravity the physics has, no other
        if (std::fabs(gravity[k] - m->opt.gravity[k]) > 1e-9 * (1 + std::fabs(gravity[k]))) {
            std::fprintf(stderr, "closed_loop: --gravity %g %g %g is not the model's gravity %g %g %g\n", gravity[0],
                         gravity[1], gravity[2], m->opt.gravity[0], m->opt.gravity[1], m->opt.gravity[2]);
            mj_deleteModel(m);
            return 2;
        }
    }
    try {
        csm::Table table(argv[2]);
        const int n = static_cast<int>(table.dof());
        if (m->nv != n) {
            std::fprintf(stderr, "the model has %ld degrees of freedom, the table %d\n", static_cast<long>(m->nv), n);
            return 2;
        }
        csm::Client client(table.robot(), argv[3], "", 1.0, "client");
        if (deadline > 0) client.set_deadline(deadline, &table);
        coulomb_pos.resize(n);
        coulomb_neg.resize(n);
        for (int i = 0; i < n; i++) {
            double arm, visc;
            csm_table_drive(table.get(), i, &arm, &visc, &coulomb_pos[i], &coulomb_neg[i]);
        }
        mjcb_passive = coulomb;
        csm::Payload tilt(nullptr);
        if (tilted) tilt = table.prepare(nullptr, gravity);
        std::vector<double> g_tilt(n), g_table(n), zero(n, 0.0);
        // tau for gravity g from the server's tau for the table's: + G(q; g) - G(q; g_table), in process
        auto regravitate = [&](const std::vector<double> &q, std::vector<double> &tau) {
            if (!tilted) return;
            table.torque(q, zero, zero, g_tilt, tilt, true);
            table.gravity(q, g_table);
            for (int i = 0; i < n; i++) tau[i] += g_tilt[i] - g_table[i];
        };
        std::vector<double> ref[4];
        std::ifstream in(argv[5]);
        for (auto &r : ref) {
            r.resize(n);
            for (auto &x : r) in >> x;
        }
        if (!in) {
            std::fprintf(stderr, "cannot read the reference %s: 4 lines of %d numbers\n", argv[5], n);
            return 2;
        }
        const double dt = m->opt.timestep, kp = std::pow(2 * M_PI * 5.0, 2), kd = 2 * 1.0 * 2 * M_PI * 5.0;
        auto reference = [&](double t, double *q, double *qd, double *qdd) {
            for (int i = 0; i < n; i++) {
                double w = 2 * M_PI * ref[2][i], s = std::sin(w * t + ref[3][i]), c = std::cos(w * t + ref[3][i]);
                q[i] = ref[0][i] + ref[1][i] * s;
                qd[i] = ref[1][i] * w * c;
                qdd[i] = -ref[1][i] * w * w * s;
            }
        };
        mjData *d = mj_makeData(m);
        std::vector<double> qr(n), qdr(n), qddr(n), q(n), qd(n), a(n), tau(n);
        reference(0.0, d->qpos, d->qvel, qddr.data());
        mj_forward(m, d);
        std::copy(d->qpos, d->qpos + n, q.begin());
        std::copy(d->qvel, d->qvel + n, qd.begin());
        for (int k = 0; k < 20; k++) client.torque(q, qd, qddr, tau);  // open the path
        const long steps = std::lround(seconds / dt);
        std::vector<double> rtt;
        rtt.reserve(static_cast<std::size_t>(steps));
        double sq = 0, worst = 0;
        long late_ticks = 0, local = 0;
        using clock = std::chrono::steady_clock;
        const auto period = std::chrono::nanoseconds(static_cast<long>(dt * 1e9));
        auto next = clock::now();
        for (long k = 0; k < steps; k++) {
            std::copy(d->qpos, d->qpos + n, q.begin());
            std::copy(d->qvel, d->qvel + n, qd.begin());
            reference(static_cast<double>(k) * dt, qr.data(), qdr.data(), qddr.data());
            for (int i = 0; i < n; i++) {
                double e = qr[i] - q[i];
                a[i] = qddr[i] + kp * e + kd * (qdr[i] - qd[i]);
                sq += e * e;
                worst = std::max(worst, std::fabs(e));
            }
            auto t0 = clock::now();  // until the torque is in hand: under --gravity, its correction too (~2 us)
            client.torque(q, qd, a, tau);
            regravitate(q, tau);
            rtt.push_back(std::chrono::duration<double, std::micro>(clock::now() - t0).count());
            local += client.last_local();
            std::copy(tau.begin(), tau.end(), d->qfrc_applied);
            mj_step(m, d);
            next += period;
            if (clock::now() > next) {  // overran: the next tick starts now, as a controller that skips one
                late_ticks++;
                next = clock::now();
            } else if (spin) {
                while (clock::now() < next) {
                }
            } else {
                std::this_thread::sleep_until(next);
            }
            if (block > 0 && (k + 1) % block == 0 && k + 1 < steps) {
                std::printf("pause\n");
                std::fflush(stdout);
                char line[64];
                if (!std::fgets(line, sizeof line, stdin)) {
                    std::fprintf(stderr, "closed_loop: stdin closed during a pause\n");
                    return 1;
                }
                next = clock::now();
            }
        }
        long missed = std::count_if(rtt.begin(), rtt.end(), [](double us) { return us > 1000.0; });
        auto ans = client.answers();
        std::printf("{\"n\": %zu, \"p50_us\": %.1f, \"p99_us\": %.1f, \"p99.9_us\": %.1f, \"max_us\": %.1f, \"missed\": %ld, "
                    "\"late_ticks\": %ld, \"pacing\": \"%s\", \"deadline_s\": %g, \"gravity\": [%.17g, %.17g, %.17g], \"answers\": {\"server\": %llu, "
                    "\"local\": %llu, \"late\": %llu, \"missing\": %llu}, \"rms_rad\": %.17g, \"max_rad\": %.17g}\n",
                    rtt.size(), percentile(rtt, 50), percentile(rtt, 99), percentile(rtt, 99.9),
                    *std::max_element(rtt.begin(), rtt.end()), missed, late_ticks, spin ? "spin" : "sleep", deadline,
                    m->opt.gravity[0], m->opt.gravity[1], m->opt.gravity[2],
                    ans.server, ans.local, ans.late, ans.missing, std::sqrt(sq / static_cast<double>(steps * n)), worst);
        (void)local;
        mj_deleteData(d);
    } catch (const csm::Error &e) {
        std::snprintf(err, sizeof err, "%s", e.what());
        std::fprintf(stderr, "%s\n", err);
        mj_deleteModel(m);
        return 1;
    }
    mj_deleteModel(m);
    return 0;
}
