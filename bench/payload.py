"""What a payload and a gravity vector cost: `python -m bench.payload`.

In process and over Zenoh, side by side in one run, on a PUMA 560 table built with `--payload-link`:
the query without a payload, with a gravity vector, with a payload held for many queries, the first query
of a new payload, and, as the classic alternative, a table rebuilt with that payload in the model. Also the
table sizes without and with payload support.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from .run import PUMA, Proc, _client, _port, best_of


def _round_trips(c, n: int, **options) -> float:
    q = np.full(6, 0.3)
    lat = []
    for _ in range(n):
        t0 = time.perf_counter()
        c.torque(q, q, q, **options)
        lat.append(time.perf_counter() - t0)
    return float(np.median(lat))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.payload", description=__doc__.splitlines()[0])
    p.add_argument("--count", type=int, default=3000, help="queries per round-trip measurement")
    p.add_argument("--json", type=Path, help="write the results as JSON")
    args = p.parse_args(argv)
    from client import Payload, open_table
    from tablegen import build_table, load_urdf
    from tablegen.verify import with_payload

    robot = load_urdf(PUMA, allow_nonphysical=True)
    payload = Payload(3.0, [0.01, 0.02, 0.05], [0.01, 0.0, 0.0, 0.01, 0.0, 0.005])
    wall = np.array([0.0, 9.81, 0.0])
    res: dict = {}
    with tempfile.TemporaryDirectory() as d:
        plain, withp, rebuilt = Path(d) / "plain.csm", Path(d) / "payload.csm", Path(d) / "rebuilt.csm"
        t0 = time.perf_counter()
        build_table(robot, plain, verify_samples=100, verify_payloads=10)
        t1 = time.perf_counter()
        build_table(robot, withp, verify_samples=100, payload_link="auto", verify_payloads=10)
        t2 = time.perf_counter()
        t = open_table(withp)
        heavy = dataclasses.replace(
            robot, model=with_payload(robot, t.payload_link["link"], payload, t.gravity_vector)
        )
        build_table(heavy, rebuilt, verify_samples=100, verify_payloads=0)
        base, rb = open_table(plain), open_table(rebuilt)
        res["sizes_mb"] = {"plain": base.nbytes / 1e6, "payload": t.nbytes / 1e6}
        res["build_s"] = {"plain": t1 - t0, "payload": t2 - t1}
        q1 = np.full(6, 0.3)
        qb = np.random.default_rng(0).uniform(-2, 2, (1000, 6))
        first = []
        for k in range(5):
            fresh = Payload(1.0 + k, [0.0, 0.01 * k, 0.05], [0.01, 0.0, 0.0, 0.01, 0.0, 0.005])
            s = time.perf_counter()
            t.torque(q1, q1, q1, payload=fresh, gravity=wall)
            first.append(time.perf_counter() - s)
        res["first_query_ms"] = float(np.median(first) * 1e3)
        one = {
            "no payload": best_of(lambda: t.torque(q1, q1, q1), 2000),
            "gravity vector": best_of(lambda: t.torque(q1, q1, q1, gravity=wall), 2000),
            "payload and gravity, held": best_of(
                lambda: t.torque(q1, q1, q1, payload=payload, gravity=wall), 2000
            ),
            "table rebuilt with the payload": best_of(lambda: rb.torque(q1, q1, q1), 2000),
        }
        batch = {
            "no payload": best_of(lambda: t.torque(qb, qb, qb), 20) / 1000,
            "gravity vector": best_of(lambda: t.torque(qb, qb, qb, gravity=wall), 20) / 1000,
            "payload and gravity, held": best_of(
                lambda: t.torque(qb, qb, qb, payload=payload, gravity=wall), 20
            )
            / 1000,
            "table rebuilt with the payload": best_of(lambda: rb.torque(qb, qb, qb), 20) / 1000,
        }
        res["in_process_one_us"] = {k: v * 1e6 for k, v in one.items()}
        res["in_process_batch_us"] = {k: v * 1e6 for k, v in batch.items()}
        res["coefficients"] = {"no payload": t._plan.nnz, "payload": t.variant(payload, wall)._plan.nnz}
        ep = f"tcp/127.0.0.1:{_port()}"
        server = Proc(
            ["server", str(withp), "--listen", ep, "--no-multicast-scouting", "--log-level", "WARNING"]
        )
        try:
            with _client(ep) as c:
                _round_trips(c, 200)
                rt = {"no payload": [], "gravity vector": [], "payload and gravity, held": []}
                for _ in range(6):  # alternating blocks, so that the machine's drift hits all alike
                    rt["no payload"].append(_round_trips(c, args.count // 6))
                    rt["gravity vector"].append(_round_trips(c, args.count // 6, gravity=wall))
                    rt["payload and gravity, held"].append(
                        _round_trips(c, args.count // 6, payload=payload, gravity=wall)
                    )
                res["round_trip_p50_us"] = {k: float(np.median(v)) * 1e6 for k, v in rt.items()}
        finally:
            server.stop()
    print("| measure | no payload | gravity vector | payload and gravity, held | rebuilt with the payload |")
    print("|---|---|---|---|---|")
    for name, key in (
        ("in process, one state", "in_process_one_us"),
        ("in process, batch of 1000", "in_process_batch_us"),
    ):
        v = res[key]
        print(
            f"| {name} [us per state] | {v['no payload']:.2f} | {v['gravity vector']:.2f} | "
            f"{v['payload and gravity, held']:.2f} | {v['table rebuilt with the payload']:.2f} |"
        )
    rt = res["round_trip_p50_us"]
    print(
        f"| round trip p50 [us] | {rt['no payload']:.0f} | {rt['gravity vector']:.0f} | "
        f"{rt['payload and gravity, held']:.0f} | |"
    )
    one = res["in_process_one_us"]
    print(
        f"payload / no payload: {one['payload and gravity, held'] / one['no payload']:.2f} in process, "
        f"{rt['payload and gravity, held'] / rt['no payload']:.2f} over Zenoh; payload / rebuilt table: "
        f"{one['payload and gravity, held'] / one['table rebuilt with the payload']:.2f}"
    )
    print(f"first query of a new payload: {res['first_query_ms']:.1f} ms")
    co = res["coefficients"]
    print(f"coefficients: {co['no payload']} without, {co['payload']} with the payload")
    sz = res["sizes_mb"]
    print(
        f"table size: {sz['plain']:.2f} MB without payload support, {sz['payload']:.2f} MB with "
        f"({sz['payload'] / sz['plain']:.1f}x); builds {res['build_s']['plain']:.1f} s and "
        f"{res['build_s']['payload']:.1f} s"
    )
    if args.json:
        args.json.write_text(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
