// The C++ wrapper: the ros2_control-shaped calls give the C API's bits, batches write in place, and errors
// throw csm::Error with the C code. Usage: test_hpp TABLE EXPECTED.
#include <cmath>
#include <cstdio>
#include <cstring>
#include <fstream>
#include <iostream>
#include <sstream>
#include <string>
#include <vector>

#include "csm.hpp"

extern "C" {
#include "cases.h"
}

static int failures = 0;
#define CHECK(cond, what)                                                          \
    do {                                                                           \
        if (!(cond)) {                                                             \
            failures++;                                                            \
            std::cerr << "FAIL " << __FILE__ << ":" << __LINE__ << ": " << what << "\n"; \
        }                                                                          \
    } while (0)

static std::vector<double> read(std::istream &in, std::size_t count) {
    std::vector<double> v(count);
    for (auto &x : v) {
        std::string tok;
        in >> tok;
        x = std::strtod(tok.c_str(), nullptr);
    }
    return v;
}

static bool same(const std::vector<double> &a, const std::vector<double> &b) {
    return a.size() == b.size() && std::memcmp(a.data(), b.data(), sizeof(double) * a.size()) == 0;
}

int main(int argc, char **argv) {
    if (argc != 3) {
        std::cerr << "usage: test_hpp TABLE EXPECTED\n";
        return 2;
    }
    csm::Table table(argv[1]);
    const std::size_t n = table.dof();
    CHECK(n >= 1 && table.joint_names().size() == n, "dof and names");
    std::ifstream in(argv[2]);
    std::string kind;
    std::size_t b;
    int checked = 0;
    while (in >> kind >> b) {
        if (kind == "torque") {
            auto q = read(in, b * n), qd = read(in, b * n), qdd = read(in, b * n), want = read(in, b * n);
            std::vector<double> tau(b * n);
            table.torque(q, qd, qdd, tau);
            CHECK(same(tau, want), "batch torque bits");
            std::vector<double> q0(q.begin(), q.begin() + n), qd0(qd.begin(), qd.begin() + n), qdd0(qdd.begin(), qdd.begin() + n);
            auto one = table.getTorques(q0, qd0, qdd0);
            CHECK(same(one, std::vector<double>(want.begin(), want.begin() + n)), "getTorques bits");
            checked++;
        } else if (kind == "inertia") {
            auto q = read(in, b * n), want = read(in, b * n * n);
            auto j = table.getInertiaMatrix(std::vector<double>(q.begin(), q.begin() + n));
            CHECK(same(j, std::vector<double>(want.begin(), want.begin() + n * n)), "getInertiaMatrix bits");
            checked++;
        } else if (kind == "gravity") {
            auto q = read(in, b * n), want = read(in, b * n);
            auto g = table.getGravityVector(std::vector<double>(q.begin(), q.begin() + n));
            CHECK(same(g, std::vector<double>(want.begin(), want.begin() + n)), "getGravityVector bits");
            checked++;
        } else if (kind == "coriolis") {
            auto q = read(in, b * n), qd = read(in, b * n), want = read(in, b * n);
            auto h = table.getCoriolisVector(std::vector<double>(q.begin(), q.begin() + n),
                                             std::vector<double>(qd.begin(), qd.begin() + n));
            CHECK(same(h, std::vector<double>(want.begin(), want.begin() + n)), "getCoriolisVector bits");
            checked++;
        } else if (kind == "friction") {
            auto qd = read(in, b * n), want = read(in, b * n);
            auto f = table.getFrictionVector(std::vector<double>(qd.begin(), qd.begin() + n));
            CHECK(same(f, std::vector<double>(want.begin(), want.begin() + n)), "getFrictionVector bits");
            checked++;
        } else {  // skip the case
            const kind_t *k = find_kind(kind.c_str());
            if (!k) break;
            for (int i = 0; i < k->inputs; i++) read(in, b * per_state(k->in_size[i], (int)n));
            for (int i = 0; i < k->outputs; i++) read(in, b * per_state(k->out_size[i], (int)n));
        }
    }
    CHECK(checked == 10, "checked " << checked << " of 10 cases (5 kinds, 2 each)");
    try {
        table.getTorques(std::vector<double>(n + 1), std::vector<double>(n + 1), std::vector<double>(n + 1));
        CHECK(false, "a state of n + 1 was accepted");
    } catch (const csm::Error &e) {
        CHECK(e.code() == CSM_EINVAL && std::string(e.what()).find("expected B x") != std::string::npos, e.what());
    }
    try {
        std::vector<double> q(n, 0.0);
        q[0] = NAN;
        table.getGravityVector(q);
        CHECK(false, "NaN accepted");
    } catch (const csm::Error &e) {
        CHECK(e.code() == CSM_EINVAL, e.what());
    }
    {   // no payload and the table's gravity: the plain torque; the golden table's plan has no payload terms
        std::vector<double> q(n, 0.1), tau(n), plain(n);
        table.torque(q, q, q, tau, table.prepare(nullptr));
        table.torque(q, q, q, plain);
        CHECK(same(tau, plain), "payload_torque without a payload is torque");
        const double payload[10] = {1.0, 0, 0, 0.05, 0, 0, 0, 0, 0, 0};
        try {
            table.prepare(payload);
            CHECK(false, "a payload accepted by a table without payload terms");
        } catch (const csm::Error &e) {
            CHECK(e.code() == CSM_EINVAL && std::string(e.what()).find("--payload-link") != std::string::npos, e.what());
        }
    }
    try {
        csm::Table missing("/nonexistent.csm");
        CHECK(false, "a missing file opened");
    } catch (const csm::Error &e) {  // a file that cannot be read is CSM_EIO, naming the path and the reason
        CHECK(e.code() == CSM_EIO, e.what());
        CHECK(std::string(e.what()) == "CSM_EIO: /nonexistent.csm: cannot open table file: No such file or directory",
              e.what());
    }
    try {
        csm::Table truncated(argv[2]);  // a text file, not a table
        CHECK(false, "a text file opened as a table");
    } catch (const csm::Error &e) {
        CHECK(e.code() == CSM_EFORMAT, e.what());
    }
    if (failures) return 1;
    std::cout << "csm.hpp: ros2_control-shaped calls, batches and errors: ok\n";
    return 0;
}
