// A 1 kHz control loop that asks the csm service for feed-forward torques over Zenoh, with the checksum of
// the table pinned. Usage: client_loop ROBOT ENDPOINT [SECONDS] [CHECKSUM]. Prints the round trips' p50 and p99.
#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <thread>
#include <vector>

#include "csm.hpp"

int main(int argc, char **argv) {
    if (argc < 3) {
        std::fprintf(stderr, "usage: client_loop ROBOT ENDPOINT [SECONDS] [CHECKSUM]\n");
        return 2;
    }
    try {
        csm::Client client(argv[1], argv[2], "", 0.5, "client", argc > 4 ? argv[4] : "");
        const std::size_t n = client.dof();
        const double seconds = argc > 3 ? std::atof(argv[3]) : 1.0;
        std::vector<double> q(n), qd(n), qdd(n), tau(n), rtt;
        auto next = std::chrono::steady_clock::now();
        for (double t = 0.0; t < seconds; t += 1e-3) {
            for (std::size_t i = 0; i < n; i++) {  // small swings about zero
                q[i] = 0.05 * std::sin(M_PI * t + 0.3 * static_cast<double>(i));
                qd[i] = 0.05 * M_PI * std::cos(M_PI * t + 0.3 * static_cast<double>(i));
                qdd[i] = -0.05 * M_PI * M_PI * std::sin(M_PI * t + 0.3 * static_cast<double>(i));
            }
            auto t0 = std::chrono::steady_clock::now();
            client.torque(q, qd, qdd, tau);
            rtt.push_back(std::chrono::duration<double, std::micro>(std::chrono::steady_clock::now() - t0).count());
            next += std::chrono::microseconds(1000);
            std::this_thread::sleep_until(next);
        }
        std::sort(rtt.begin(), rtt.end());
        std::printf("%s: %zu queries at 1 kHz from table %s; round trip p50 %.0f us, p99 %.0f us; tau[0] = %.6f N m\n",
                    argv[1], rtt.size(), client.checksum().substr(0, 19).c_str(), rtt[rtt.size() / 2],
                    rtt[rtt.size() * 99 / 100], tau[0]);
    } catch (const csm::Error &e) {
        std::fprintf(stderr, "%s\n", e.what());
        return 1;
    }
    return 0;
}
