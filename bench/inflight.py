"""Many clients sending large queries at once: the server's peak memory, `python -m bench.inflight`.

Each client has its own Zenoh session and sends one binary torque query of `--mb` MB after another, each
as soon as the last was answered, for `--seconds`. The server's resident memory is sampled every 10 ms.
Two servers are measured, one after the other, for each number of clients:

- `limits`: the default limits, which refuse these queries (more states than `--max-batch`);
- `answered`: `--max-batch` and `--max-reply` raised so that every query is evaluated and answered, and only
  `--max-inflight-mb` bounds what the queries in hand hold.

`--server-root` runs the servers from another checkout (e.g. an earlier commit), for before and after.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import psutil

from .run import PUMA, ROOT, _port

CLIENT = """
import collections, json, sys, threading, time
import numpy as np
import zenoh
from csm.client import wire, zenoh_config
endpoint, threads, seconds, mb = sys.argv[1], int(sys.argv[2]), float(sys.argv[3]), float(sys.argv[4])
per_state = 18
states = int(mb * 1e6 / 8 / per_state)
blob = wire.encode_floats(np.zeros(states * per_state))
outcomes = collections.Counter()
lock = threading.Lock()
go = threading.Barrier(threads)

def run():
    conf = zenoh_config(mode="client", connect=[endpoint], multicast_scouting=False)
    # Zenoh closes a session whose query waited 5 s to be sent (the server reads 40 such clients in turn);
    # here a client waits, so that every query it sends reaches the server
    conf.insert_json5("transport/link/tx/queue/congestion_control/block/wait_before_close", "120000000")
    with zenoh.open(conf) as s, s.declare_querier("csm/puma560/torque", timeout=120) as querier:
        deadline = time.monotonic() + 60
        while not querier.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.01)  # until the server's queryable is known here: else a query goes nowhere
        go.wait()
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            got = "no reply"
            for r in querier.get(payload=blob, encoding=zenoh.Encoding.ZENOH_SERIALIZED):
                got = "ok" if r.ok is not None else r.err.payload.to_string()[:70]
            with lock:
                outcomes[got] += 1

ts = [threading.Thread(target=run) for _ in range(threads)]
for t in ts:
    t.start()
for t in ts:
    t.join()
print(json.dumps(dict(outcomes)), flush=True)
"""


SERVER = (sys.executable, "-m", "csm.server")


def _serve(root: Path, table: Path, extra: list[str]) -> tuple[subprocess.Popen, str]:
    ep = f"tcp/127.0.0.1:{_port()}"
    p = subprocess.Popen(
        [*SERVER, str(table), "--listen", ep, "--no-multicast-scouting", "--log-level", "WARNING", *extra],
        cwd=root,
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    for line in p.stdout:
        if line.startswith("ready"):
            return p, ep
    raise RuntimeError("server did not start")


def _phase(root: Path, table: Path, extra: list[str], clients: int, seconds: float, mb: float) -> dict:
    server, ep = _serve(root, table, extra)
    proc = psutil.Process(server.pid)
    base = proc.memory_info().rss
    peak = [base]
    done = threading.Event()

    def sample() -> None:
        while not done.wait(0.01):
            try:
                peak.append(proc.memory_info().rss)
            except psutil.Error:
                return

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    # at most 8 threads per client process, so that the clients' own copies stay in several processes
    procs = []
    left = clients
    while left:
        k = min(8, left)
        left -= k
        procs.append(
            subprocess.Popen(
                [sys.executable, "-c", CLIENT, ep, str(k), str(seconds), str(mb)],
                cwd=ROOT,
                stdout=subprocess.PIPE,
                text=True,
            )
        )
    outcomes: dict[str, int] = {}
    try:
        for p in procs:
            out, _ = p.communicate(timeout=seconds + 600)
            for k, v in json.loads(out.strip().splitlines()[-1]).items():
                outcomes[k] = outcomes.get(k, 0) + v
    finally:
        done.set()
        sampler.join()
        server.terminate()
        try:
            server.wait(60)
        except subprocess.TimeoutExpired:
            server.kill()
            server.wait()
        server.stdout.close()
    peak_mb = max(peak) / 1e6
    return {"clients": clients, "idle_rss_mb": base / 1e6, "peak_rss_mb": peak_mb, "replies": outcomes}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.inflight", description=__doc__.splitlines()[0])
    p.add_argument("--clients", default="16,40", help="numbers of clients, comma-separated (16,40)")
    p.add_argument("--mb", type=float, default=60.0, help="each query's payload [MB] (60)")
    p.add_argument("--seconds", type=float, default=10.0, help="each phase's duration [s] (10)")
    p.add_argument("--server-root", type=Path, default=ROOT, help="the checkout the servers run from")
    p.add_argument("--server-args", default="", help="more server options, space-separated")
    p.add_argument("--only", choices=("limits", "answered"), help="measure one server setup only")
    p.add_argument("--json", type=Path, help="write the results as JSON")
    args = p.parse_args(argv)
    from csm.tablegen import build_table, load_urdf

    cases = {
        "limits": [],
        "answered": ["--max-batch", "10000000", "--max-reply", str(1 << 30)],
    }
    res: dict = {"mb": args.mb, "server_root": str(args.server_root), "cases": {}}
    with tempfile.TemporaryDirectory() as d:
        table = Path(d) / "puma560.csm"
        build_table(load_urdf(PUMA, allow_nonphysical=True), table, verify_samples=20)
        for name, extra in cases.items():
            if args.only and name != args.only:
                continue
            extra = extra + args.server_args.split()
            res["cases"][name] = [
                _phase(args.server_root, table, extra, int(n), args.seconds, args.mb)
                for n in args.clients.split(",")
            ]
            time.sleep(1.0)
    what = f"{args.mb:g} MB binary torque queries"
    print(f"| server | clients | peak RSS [MB] | idle [MB] | replies ({what}) |")
    print("|---|---|---|---|---|")
    for name, rows in res["cases"].items():
        for r in rows:
            replies = "; ".join(f"{v} {k}" for k, v in sorted(r["replies"].items(), key=lambda kv: -kv[1]))
            rss = f"{r['peak_rss_mb']:.0f} | {r['idle_rss_mb']:.0f}"
            print(f"| {name} | {r['clients']} | {rss} | {replies} |")
    if args.json:
        args.json.write_text(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
