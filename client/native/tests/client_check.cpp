// client_check ROBOT ENDPOINT [CHECKSUM [TIMEOUT_S]]: the native client against a running server (ENDPOINT
// "config:FILE" connects with a Zenoh configuration file instead; an empty CHECKSUM pins none; TIMEOUT_S
// defaults to 5). Reads cases from stdin (see cases.h), queries each over Zenoh, and prints "ok" and the
// outputs as hexadecimal floats, or "error <code name> <message>"; the case "checksum 0" prints
// "checksum <csm_client_checksum>". Exit 2 when the client cannot connect ("<code name>: <message>" on stderr).
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <string>
#include <vector>

#include "csm.hpp"

extern "C" {
#include "cases.h"
}

static int run_client(csm_client *c, const kind_t *k, std::size_t b, double **in, double **out, char *err, std::size_t len) {
    std::string name = k->name;
    if (name == "torque") return csm_client_torque(c, b, in[0], in[1], in[2], out[0], err, len);
    if (name == "rigid_torque") return csm_client_rigid_torque(c, b, in[0], in[1], in[2], out[0], err, len);
    if (name == "terms") return csm_client_terms(c, b, in[0], out[0], out[1], out[2], err, len);
    if (name == "inertia") return csm_client_inertia(c, b, in[0], out[0], err, len);
    if (name == "gravity") return csm_client_gravity(c, b, in[0], out[0], err, len);
    if (name == "coriolis") return csm_client_coriolis(c, b, in[0], in[1], out[0], err, len);
    if (name == "friction") return csm_client_friction(c, b, in[0], out[0], err, len);
    if (name == "accel") return csm_client_accel(c, b, in[0], in[1], in[2], out[0], err, len);
    if (name == "rigid_accel") return csm_client_rigid_accel(c, b, in[0], in[1], in[2], out[0], err, len);
    return CSM_EINVAL;
}

int main(int argc, char **argv) {
    if (argc < 3) {
        std::fprintf(stderr, "usage: client_check ROBOT ENDPOINT [CHECKSUM [TIMEOUT_S]] < cases\n");
        return 2;
    }
    char err[512];
    bool config = std::strncmp(argv[2], "config:", 7) == 0;
    double timeout = argc > 4 ? std::atof(argv[4]) : 5.0;
    csm_client *c = nullptr;
    int rc = csm_client_connect(argv[1], config ? nullptr : argv[2], config ? argv[2] + 7 : nullptr, nullptr,
                                argc > 3 && argv[3][0] ? argv[3] : nullptr, timeout, &c, err, sizeof err);
    if (rc != CSM_OK) {
        std::fprintf(stderr, "%s: %s\n", csm_strerror(rc), err);
        return 2;
    }
    int n = csm_client_dof(c);
    std::printf("connected %d %s\n", n, csm_client_checksum(c));
    std::fflush(stdout);
    char name[64];
    std::size_t b;
    while (std::fscanf(stdin, "%63s %zu", name, &b) == 2) {
        if (std::strcmp(name, "checksum") == 0) {
            std::printf("checksum %s\n", csm_client_checksum(c));
            std::fflush(stdout);
            continue;
        }
        const kind_t *k = find_kind(name);
        if (!k) return 2;
        std::vector<std::vector<double>> in(3), out(3);
        double *pin[3] = {nullptr, nullptr, nullptr}, *pout[3] = {nullptr, nullptr, nullptr};
        for (int i = 0; i < k->inputs; i++) {
            in[i].resize(b * per_state(k->in_size[i], n));
            if (read_doubles(stdin, in[i].data(), in[i].size())) return 2;
            pin[i] = in[i].data();
        }
        for (int i = 0; i < k->outputs; i++) {
            out[i].resize(b * per_state(k->out_size[i], n));
            pout[i] = out[i].data();
        }
        int rc = run_client(c, k, b, pin, pout, err, sizeof err);
        if (rc) {
            std::printf("error %s %s\n", csm_strerror(rc), err);
        } else {
            std::printf("ok\n");
            for (int i = 0; i < k->outputs; i++) {
                for (std::size_t j = 0; j < out[i].size(); j++) std::printf(j ? " %a" : "%a", out[i][j]);
                std::printf("\n");
            }
        }
        std::fflush(stdout);
    }
    csm_client_close(c);
    return 0;
}
