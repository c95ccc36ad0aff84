// A 1 kHz control loop that evaluates a table in process: feed-forward torques along a trajectory, with the
// gravity and mass matrix a controller's feedback terms use. Usage: table_loop TABLE [SECONDS].
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <algorithm>
#include <thread>
#include <vector>

#include "csm.hpp"

int main(int argc, char **argv) {
    if (argc < 2) {
        std::fprintf(stderr, "usage: table_loop TABLE [SECONDS]\n");
        return 2;
    }
    try {
        csm::Table table(argv[1]);
        const std::size_t n = table.dof();
        const double seconds = argc > 2 ? std::atof(argv[2]) : 1.0, dt = 1e-3;
        std::vector<double> q(n), qd(n), qdd(n), tau(n), g(n), mid(n), amp(n);
        for (std::size_t i = 0; i < n; i++) {  // swing about the middle of each joint's range, 0.5 rad at most
            auto [lo, hi] = table.range(i);
            bool bounded = std::isfinite(lo) && std::isfinite(hi);
            mid[i] = bounded ? 0.5 * (lo + hi) : 0.0;
            amp[i] = bounded ? std::min(0.5, 0.4 * (hi - lo)) : 0.5;
        }
        auto next = std::chrono::steady_clock::now();
        double worst = 0.0;
        long ticks = 0;
        for (double t = 0.0; t < seconds; t += dt, ticks++) {
            for (std::size_t i = 0; i < n; i++) {  // at 0.5 Hz
                double w = M_PI, phase = 0.3 * static_cast<double>(i), a = amp[i];
                q[i] = mid[i] + a * std::sin(w * t + phase);
                qd[i] = a * w * std::cos(w * t + phase);
                qdd[i] = -a * w * w * std::sin(w * t + phase);
            }
            auto t0 = std::chrono::steady_clock::now();
            table.torque(q, qd, qdd, tau);  // in place: no allocation in the loop
            table.gravity(q, g);
            worst = std::max(worst, std::chrono::duration<double, std::micro>(std::chrono::steady_clock::now() - t0).count());
            next += std::chrono::microseconds(1000);
            std::this_thread::sleep_until(next);
        }
        std::printf("%s: %ld ticks at 1 kHz; last tau[0] = %.6f N m, G[0] = %.6f N m; slowest torque + gravity %.1f us\n",
                    table.robot().c_str(), ticks, tau[0], g[0], worst);
    } catch (const csm::Error &e) {
        std::fprintf(stderr, "%s\n", e.what());
        return 1;
    }
    return 0;
}
