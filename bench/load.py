"""One large query must not stall the others, or the memory: `python -m bench.load`.

A recording server; a bulk client sends, back to back, the largest binary `terms` batches the reply limit
allows; meanwhile a controller sends one-state torque queries. The controller's latency
is measured with the bulk client running and, side by side in the same run, without it; the server's peak
resident memory is sampled throughout.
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

import numpy as np
import psutil

from .run import PUMA, ROOT, Proc, _client, _port

BULK = """
import sys, time
import numpy as np
from csm.client import Client
endpoint, seconds, states = sys.argv[1], float(sys.argv[2]), int(sys.argv[3])
sent = 0
with Client("puma560", endpoint, multicast_scouting=False, timeout=60) as c:
    q = np.random.default_rng(0).uniform(-2, 2, (states, 6))
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        c.terms(q)
        sent += 1
print(sent, flush=True)
"""


def _controller(endpoint: str, seconds: float, rate_hz: float) -> list[float]:
    lat = []
    with _client(endpoint) as c:
        q = np.full(6, 0.2)
        period = 1.0 / rate_hz
        t_next = time.perf_counter()
        t_end = t_next + seconds
        while time.perf_counter() < t_end:
            t0 = time.perf_counter()
            c.torque(q, q, q)
            lat.append(time.perf_counter() - t0)
            t_next += period
            time.sleep(max(0.0, t_next - time.perf_counter()))
    return lat


def _stats(lat: list[float]) -> dict:
    a = np.array(lat) * 1e3
    return {
        "n": len(a),
        "p50_ms": float(np.percentile(a, 50)),
        "p99_ms": float(np.percentile(a, 99)),
        "max_ms": float(a.max()),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.load", description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=20.0, help="each phase's duration [s]")
    p.add_argument("--rate", type=float, default=500.0, help="the controller's query rate [Hz]")
    p.add_argument(
        "--max-reply-mb", type=float, default=4.0, help="the server's reply limit [MiB] (its default)"
    )
    p.add_argument("--no-record", action="store_true", help="serve without recording, for comparison")
    p.add_argument("--json", type=Path, help="write the results as JSON")
    args = p.parse_args(argv)
    from csm.tablegen import build_table, load_urdf

    max_reply = int(args.max_reply_mb * 1024 * 1024)
    values = 6 + 36 + 216  # a PUMA terms reply per state
    states = max_reply // (values * 8)
    with tempfile.TemporaryDirectory() as d:
        table = Path(d) / "puma560.csm"
        build_table(load_urdf(PUMA, allow_nonphysical=True), table, verify_samples=50)
        ep = f"tcp/127.0.0.1:{_port()}"
        server = Proc(
            [
                "server",
                str(table),
                "--listen",
                ep,
                "--no-multicast-scouting",
                "--log-level",
                "WARNING",
                "--max-reply",
                str(max_reply),
                *([] if args.no_record else ["--record", str(Path(d) / "rec")]),
            ]
        )
        proc = psutil.Process(server.p.pid)
        peak = [proc.memory_info().rss]
        done = threading.Event()

        def sample() -> None:
            while not done.wait(0.01):
                try:
                    peak.append(proc.memory_info().rss)
                except psutil.Error:
                    return

        sampler = threading.Thread(target=sample, daemon=True)
        sampler.start()
        try:
            quiet = _controller(ep, args.seconds, args.rate)
            rss_quiet = max(peak)
            bulk = subprocess.Popen(
                [sys.executable, "-c", BULK, ep, str(args.seconds + 2), str(states)],
                cwd=ROOT,
                stdout=subprocess.PIPE,
                text=True,
            )
            time.sleep(1.0)  # the first large batches are in flight
            loaded = _controller(ep, args.seconds, args.rate)
            out, _ = bulk.communicate(timeout=120)
            bulk_sent = int(out.split()[0])
        finally:
            done.set()
            server.stop()
        inside, recorded_terms = [], 0
        if not args.no_record:
            from csm.client import iter_records
            from csm.client.replay import recording_files

            for f in recording_files([Path(d) / "rec"]):
                for r in iter_records(f):
                    if r["kind"] == "torque":
                        inside.append(r["latency_us"] / 1e6)
                    elif r["kind"] == "terms":
                        recorded_terms += 1
    res = {
        "states_per_bulk_query": states,
        "bulk_reply_mb": states * values * 8 / 1e6,
        "bulk_queries": bulk_sent,
        "quiet": _stats(quiet),
        "loaded": _stats(loaded),
        "server_peak_rss_mb": max(peak) / 1e6,
        "server_side": _stats(inside) if inside else None,
        "recorded_terms": recorded_terms,
        "server_quiet_rss_mb": rss_quiet / 1e6,
    }
    q, lo = res["quiet"], res["loaded"]
    print("| one-state torque, recording on | p50 | p99 | max |")
    print("|---|---|---|---|")
    print(f"| alone | {q['p50_ms']:.2f} ms | {q['p99_ms']:.2f} ms | {q['max_ms']:.1f} ms |")
    print(
        f"| beside {bulk_sent} terms batches of {states} states ({res['bulk_reply_mb']:.1f} MB replies) | "
        f"{lo['p50_ms']:.2f} ms | {lo['p99_ms']:.2f} ms | {lo['max_ms']:.1f} ms |"
    )
    print(f"| ratio loaded / alone | {lo['p50_ms'] / q['p50_ms']:.2f} | {lo['p99_ms'] / q['p99_ms']:.2f} | |")
    if inside:
        s = res["server_side"]
        print(
            f"| inside the server (receipt to reply, both phases, from the records) | {s['p50_ms']:.2f} ms | "
            f"{s['p99_ms']:.2f} ms | {s['max_ms']:.1f} ms |"
        )
        print(f"terms queries recorded {recorded_terms} of {bulk_sent} (the rest dropped and counted)")
    print(f"server peak RSS {res['server_peak_rss_mb']:.0f} MB (alone {res['server_quiet_rss_mb']:.0f} MB)")
    if args.json:
        args.json.write_text(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
