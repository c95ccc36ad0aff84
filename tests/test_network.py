"""A real network in Linux namespaces: a router, two servers and a controller; latency, stalls, a partition.

The test makes four network namespaces joined by veth links with link-local addresses, and removes them at
the end; no traffic leaves them and loopback. The controller's link to the router goes through a userspace
TCP proxy (``tests/netproxy.py``) that adds latency, jitter and stalls; a partition is a server's link set
down. Skipped, with the reason, where namespaces cannot be made (not root, no veth support).

Run ``python -m pytest tests/test_network.py -s`` to see the figures the README's reliability table quotes.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from csm.client import open_table

from .conftest import ROOT, RouterProcess, ServerProcess

HERE = Path(__file__).resolve().parent
ZENOH_PORT = 7447
PROXY_PORT = 7448

# Short leases, so that a partitioned server is given up in about a second (Zenoh's default is 10 s).
LEASE = {"transport": {"link": {"tx": {"lease": 1000, "keep_alive": 4}}}}

CONTROLLER = """
import json, sys, threading, time
from concurrent.futures import ThreadPoolExecutor
import numpy as np
from csm.client import Client, ChecksumMismatchError, CsmError
endpoint, config, checksum, seconds, out = sys.argv[1:6]
rows = []
lock = threading.Lock()
# A 200 Hz loop whose round trip (about 12 ms here) is longer than its period: queries overlap, as a
# controller's asynchronous feed-forward requests would, each on a worker of a small pool.
with Client("puma560", endpoint, mode="client", config=config, multicast_scouting=False, timeout=0.25,
            retries=3, checksum=checksum) as c:
    print("ready", flush=True)

    def one(i, sent):
        q = np.full(6, 0.001 * (i % 1000))
        t0 = time.perf_counter()
        try:
            c.torque(q, q, q)
            status = "ok"
        except ChecksumMismatchError:
            status = "other_table"
        except CsmError as e:
            status = type(e).__name__
        with lock:
            rows.append([sent, status, time.perf_counter() - t0, sum(len(s) for s in c.tables.values())])

    start = time.time()
    period = 1 / 200
    next_t = time.monotonic()
    i = 0
    retries = []  # (time, retries so far): the client counts them for all its queries together
    with ThreadPoolExecutor(16) as pool:
        while time.time() - start < float(seconds):
            retries.append((time.time(), c.retried, sum(len(s) for s in c.tables.values())))
            pool.submit(one, i, time.time())
            i += 1
            next_t += period
            time.sleep(max(0.0, next_t - time.monotonic()))
    retries.append((time.time(), c.retried, sum(len(s) for s in c.tables.values())))
json.dump({"rows": rows, "retries": retries, "sent": i}, open(out, "w"))
"""


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check)


class Topology:
    """Namespaces ``r`` (router), ``s1``, ``s2`` (servers) and ``c`` (controller), each linked to ``r``."""

    def __init__(self) -> None:
        tag = f"{os.getpid() % 100000}"
        self.ns = {name: f"csm{name}{tag}" for name in ("r", "s1", "s2", "c")}
        self.addr = {}  # name -> (router side, far side)
        self.links = {}
        made = []
        try:
            for name in self.ns.values():
                _ip("netns", "add", name)
                made.append(name)
                _ip("-n", name, "link", "set", "lo", "up")
            for k, name in enumerate(("s1", "s2", "c"), start=1):
                near, far = f"v{name}r{tag}"[:15], f"v{name}{tag}"[:15]
                _ip(
                    "link",
                    "add",
                    near,
                    "netns",
                    self.ns["r"],
                    "type",
                    "veth",
                    "peer",
                    "name",
                    far,
                    "netns",
                    self.ns[name],
                )
                a, b = f"169.254.{k}.1", f"169.254.{k}.2"
                _ip("-n", self.ns["r"], "addr", "add", f"{a}/30", "dev", near)
                _ip("-n", self.ns[name], "addr", "add", f"{b}/30", "dev", far)
                _ip("-n", self.ns["r"], "link", "set", near, "up")
                _ip("-n", self.ns[name], "link", "set", far, "up")
                self.addr[name] = (a, b)
                self.links[name] = far
        except (subprocess.CalledProcessError, FileNotFoundError) as e:
            for name in made:
                _ip("netns", "del", name, check=False)
            err = e.stderr.strip() if isinstance(e, subprocess.CalledProcessError) else str(e)
            pytest.skip(
                f"cannot create network namespaces here ({err}); the network test needs root and veth"
            )

    def prefix(self, name: str) -> list[str]:
        return ["ip", "netns", "exec", self.ns[name]]

    def link(self, name: str, up: bool) -> None:
        _ip("-n", self.ns[name], "link", "set", self.links[name], "up" if up else "down")

    def close(self) -> None:
        for name in self.ns.values():
            _ip("netns", "del", name, check=False)


def _summary(rows, retries, start: float, end: float) -> dict:
    sel = [r for r in rows if start <= r[0] < end]
    counts = [n for when, n, _ in retries if start <= when < end] or [0]
    lat = np.array([r[2] for r in sel if r[1] == "ok"]) * 1e3
    return {
        "queries": len(sel),
        "answered": sum(r[1] == "ok" for r in sel),
        "failed": sum(r[1] != "ok" for r in sel),
        "retried": counts[-1] - counts[0],
        "other_table": sum(r[1] == "other_table" for r in sel),
        "p50_ms": float(np.percentile(lat, 50)) if lat.size else None,
        "p99_ms": float(np.percentile(lat, 99)) if lat.size else None,
    }


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_latency_stalls_and_a_partition_between_namespaces(puma_table, tmp_path):
    topo = Topology()
    procs = []
    proxy = None
    try:
        conf = tmp_path / "lease.json5"
        conf.write_text(json.dumps(LEASE))
        router = RouterProcess(
            f"tcp/0.0.0.0:{ZENOH_PORT}",
            settings=[("transport/link/tx/lease", "1000"), ("transport/link/tx/keep_alive", "4")],
            prefix=topo.prefix("r"),
        )
        procs.append(router)
        proxy = subprocess.Popen(
            [
                *topo.prefix("r"),
                sys.executable,
                str(HERE / "netproxy.py"),
                f"{topo.addr['c'][0]}:{PROXY_PORT}",
                f"127.0.0.1:{ZENOH_PORT}",
            ],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        assert proxy.stdout.readline().strip() == "ready"

        def command(line: str) -> None:
            proxy.stdin.write(line + "\n")
            proxy.stdin.flush()
            assert proxy.stdout.readline().strip() == "ok"

        servers = {}
        for name in ("s1", "s2"):
            router_ep = f"tcp/{topo.addr[name][0]}:{ZENOH_PORT}"
            servers[name] = ServerProcess(
                [puma_table],
                prefix=topo.prefix(name),
                listen=f"tcp/{topo.addr[name][1]}:{ZENOH_PORT}",
                extra=["--mode", "client", "--connect", router_ep, "--config", str(conf)],
            ).wait_ready()
            procs.append(servers[name])
        command("delay 5 1")  # 5 ms ± 1 ms each way between the controller and the router
        checksum = open_table(puma_table).checksum
        out = tmp_path / "rows.json"
        seconds = 24.0
        controller = subprocess.Popen(
            [
                *topo.prefix("c"),
                sys.executable,
                "-c",
                CONTROLLER,
                f"tcp/{topo.addr['c'][0]}:{PROXY_PORT}",
                str(conf),
                checksum,
                str(seconds),
                str(out),
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            cwd=ROOT,
        )
        if controller.stdout.readline().strip() != "ready":
            controller.kill()
            pytest.fail(f"controller did not start: {controller.communicate()[1]}")
        t = {"start": time.time()}
        time.sleep(4)
        t["stalls"] = time.time()
        for _ in range(3):
            command("stall 400")
            time.sleep(1.2)
        t["stalls_end"] = time.time()
        time.sleep(1)
        t["partition"] = time.time()
        topo.link("s1", up=False)
        time.sleep(5)
        topo.link("s1", up=True)
        t["healed"] = time.time()
        _, err = controller.communicate(timeout=seconds + 30)
        assert controller.returncode == 0, err
        t["end"] = time.time()
        result = json.loads(out.read_text())
        rows, retries = sorted(result["rows"]), result["retries"]
    finally:
        if proxy is not None:
            proxy.kill()
            proxy.wait()
            proxy.stdin.close()
            proxy.stdout.close()
        for p in reversed(procs):
            try:
                p.stop()
            except Exception:  # a server inside a namespace being torn down: kill it
                p.proc.kill()
        topo.close()

    phases = {
        "latency 5 ms ± 1 ms": _summary(rows, retries, t["start"], t["stalls"]),
        "three 400 ms stalls": _summary(rows, retries, t["stalls"], t["stalls_end"] + 0.5),
        "partition of s1 (5 s)": _summary(rows, retries, t["partition"], t["healed"]),
        "after healing": _summary(rows, retries, t["healed"], t["end"]),
    }
    everything = _summary(rows, retries, 0, float("inf"))
    # noticed: from the partition until the controller's token watch drops s1; recovery: from the heal
    # until it sees s1's token again
    gone = [when for when, _, servers in retries if when >= t["partition"] and servers == 1]
    noticed = gone[0] - t["partition"] if gone else None
    back = [when for when, _, servers in retries if when >= t["healed"] and servers == 2]
    recovery = back[0] - t["healed"] if back else None
    ok_times = np.array([r[0] for r in rows if r[1] == "ok"])
    in_partition = ok_times[(ok_times >= t["partition"] - 0.1) & (ok_times < t["healed"] + 1)]
    longest_gap = float(np.diff(in_partition).max()) if in_partition.size > 1 else None
    report = {
        "phases": phases,
        "all": everything,
        "partition_noticed_s": noticed,
        "recovery_s": recovery,
        "longest_gap_in_partition_s": longest_gap,
    }
    print("\nnetwork:", json.dumps(report, indent=1))
    assert everything["other_table"] == 0  # pinned: never an answer from another table
    assert result["sent"] > 0.9 * 200 * seconds  # it kept its 200 Hz
    assert everything["queries"] == result["sent"]  # and every query came back, answered or failed
    assert phases["latency 5 ms ± 1 ms"]["failed"] == 0 and phases["latency 5 ms ± 1 ms"]["p50_ms"] >= 10
    assert phases["three 400 ms stalls"]["retried"] > 0  # stalls longer than the timeout are retried
    cut = phases["partition of s1 (5 s)"]
    assert cut["failed"] <= 0.01 * cut["queries"], cut  # retries ask every server: s2 answers
    assert phases["after healing"]["answered"] > 0.95 * phases["after healing"]["queries"]
    assert noticed is not None and recovery is not None, report
