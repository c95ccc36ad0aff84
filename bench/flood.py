"""New gravity vectors or payloads on every query, and another client's latency: `python -m bench.flood`.

A server on a PUMA 560 table built with `--payload-link`; a victim controller sends one-state torque
queries (no payload, the table's gravity) at `--rate`; an attacker, in its own process, sends one-state
torque queries at `--attack-rate`, each with a gravity vector (or a payload) never sent before. The
attacker takes turns between idle, gravity flood and payload flood in blocks of `--block` seconds, so that
the machine's drift hits every case alike. Per case: the victim's round trip (wall clock), and the server
process's CPU time per second of wall clock (user and system, from `/proc`), which does not depend on how
busy the rest of the machine is.

`--server-root` runs the server from another checkout (an earlier commit, say), for before and after.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import psutil

from .run import PUMA, ROOT, _client, _port

ATTACKER = """
import sys, time
import numpy as np
from csm.client import Client, Payload, use_compact_runtime
use_compact_runtime()
endpoint, rate = sys.argv[1], float(sys.argv[2])
rng = np.random.default_rng(0)
q = np.full(6, 0.3)
mode, sent = "idle", 0
import threading
def read():
    global mode
    for line in sys.stdin:
        mode = line.strip()
threading.Thread(target=read, daemon=True).start()
with Client("puma560", endpoint, multicast_scouting=False, timeout=30) as c:
    print("ready", flush=True)
    t_next = time.perf_counter()
    while mode != "stop":
        if mode == "gravity":
            c.torque(q, q, q, gravity=rng.normal(size=3) * 9.81)
            sent += 1
        elif mode == "payload":
            c.torque(q, q, q, payload=Payload(rng.uniform(0.1, 5.0), rng.uniform(-0.05, 0.05, 3)))
            sent += 1
        t_next = max(t_next + 1.0 / rate, time.perf_counter() - 0.1)
        time.sleep(max(0.0, t_next - time.perf_counter()))
        if mode == "count":
            print(sent, flush=True)
            sent, mode = 0, "idle"
"""

CASES = ("idle", "gravity", "payload")
SERVER = (sys.executable, "-m", "csm.server")


def _pct(a: list[float]) -> dict:
    x = np.array(a) * 1e3
    return {
        "n": len(x),
        "p50_ms": float(np.percentile(x, 50)),
        "p99_ms": float(np.percentile(x, 99)),
        "max_ms": float(x.max()),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.flood", description=__doc__.splitlines()[0])
    p.add_argument("--rounds", type=int, default=6, help="turns of the three cases (6)")
    p.add_argument("--block", type=float, default=3.0, help="each case's turn [s] (3)")
    p.add_argument("--rate", type=float, default=500.0, help="the victim's query rate [Hz] (500)")
    p.add_argument("--attack-rate", type=float, default=110.0, help="the attacker's query rate [Hz] (110)")
    p.add_argument("--server-root", type=Path, default=ROOT, help="the checkout the server runs from")
    p.add_argument("--json", type=Path, help="write the results as JSON")
    args = p.parse_args(argv)
    from csm.tablegen import build_table, load_urdf

    lat: dict[str, list[float]] = {k: [] for k in CASES}
    cpu: dict[str, list[float]] = {k: [] for k in CASES}
    sent: dict[str, int] = dict.fromkeys(CASES, 0)
    with tempfile.TemporaryDirectory() as d:
        table = Path(d) / "puma560.csm"
        build_table(load_urdf(PUMA, allow_nonphysical=True), table, verify_samples=20, payload_link="auto")
        ep = f"tcp/127.0.0.1:{_port()}"
        server = subprocess.Popen(
            [*SERVER, str(table), "--listen", ep, "--no-multicast-scouting", "--log-level", "WARNING"],
            cwd=args.server_root,
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            text=True,
        )
        for line in server.stdout:
            if line.startswith("ready"):
                break
        attacker = subprocess.Popen(
            [sys.executable, "-c", ATTACKER, ep, str(args.attack_rate)],
            cwd=ROOT,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        assert attacker.stdout.readline().startswith("ready")
        proc = psutil.Process(server.pid)
        try:
            with _client(ep) as c:
                q = np.full(6, 0.2)
                for _ in range(200):
                    c.torque(q, q, q)
                period = 1.0 / args.rate
                for _ in range(args.rounds):
                    for case in CASES:
                        attacker.stdin.write(case + "\n")
                        attacker.stdin.flush()
                        time.sleep(0.3)  # the attacker is at it
                        c0, w0 = sum(proc.cpu_times()[:2]), time.perf_counter()
                        t_next = w0
                        t_end = w0 + args.block
                        while time.perf_counter() < t_end:
                            t0 = time.perf_counter()
                            c.torque(q, q, q)
                            lat[case].append(time.perf_counter() - t0)
                            t_next += period
                            time.sleep(max(0.0, t_next - time.perf_counter()))
                        cpu[case].append((sum(proc.cpu_times()[:2]) - c0) / (time.perf_counter() - w0))
                        attacker.stdin.write("count\n")
                        attacker.stdin.flush()
                        sent[case] += int(attacker.stdout.readline())
        finally:
            attacker.stdin.write("stop\n")
            attacker.stdin.flush()
            attacker.wait(30)
            server.terminate()
            server.wait(30)
            server.stdout.close()
    seconds = args.rounds * (args.block + 0.3)
    res = {
        "server_root": str(args.server_root),
        "victim": {k: _pct(v) for k, v in lat.items()},
        "server_cpu_s_per_s": {k: float(np.median(v)) for k, v in cpu.items()},
        "attacker_queries_per_s": {k: sent[k] / seconds for k in CASES},
    }
    print("| attacker | victim p50 | p99 | max | server CPU [s/s] | attacker queries/s |")
    print("|---|---|---|---|---|---|")
    for k in CASES:
        v = res["victim"][k]
        print(
            f"| {k} | {v['p50_ms']:.2f} ms | {v['p99_ms']:.2f} ms | {v['max_ms']:.1f} ms | "
            f"{res['server_cpu_s_per_s'][k]:.3f} | {res['attacker_queries_per_s'][k]:.0f} |"
        )
    if args.json:
        args.json.write_text(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
