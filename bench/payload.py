"""What a payload and a gravity vector cost: `python -m bench.payload`.

In process and over Zenoh, side by side in one run, on a PUMA 560 table built with `--payload-link`:
the query without a payload and with a payload held for many queries, each under the table's gravity and
under a wall mount's, the first query of a new payload, and, as the classic alternative, a table rebuilt
with that payload in the model. Also the table sizes without and with payload support, for the PUMA and
the xArm7.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from .run import PUMA, Proc, _client, _port, _seven_dof, best_of


def _round_trips(c, n: int, cases: dict) -> dict[str, float]:
    """Median round trip [s] of each case, the cases taking turns query by query (the machine's drift hits
    all alike)."""
    q = np.full(6, 0.3)
    lat: dict[str, list[float]] = {k: [] for k in cases}
    for _ in range(n):
        for k, options in cases.items():
            t0 = time.perf_counter()
            c.torque(q, q, q, **options)
            lat[k].append(time.perf_counter() - t0)
    return {k: float(np.median(v)) for k, v in lat.items()}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.payload", description=__doc__.splitlines()[0])
    p.add_argument("--count", type=int, default=2000, help="round trips of each case")
    p.add_argument("--json", type=Path, help="write the results as JSON")
    args = p.parse_args(argv)
    from csm.client import Payload, open_table
    from csm.tablegen import build_table, load_urdf
    from csm.tablegen.verify import with_payload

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
        res["sizes_mb"] = {"PUMA 560": {"plain": base.nbytes / 1e6, "payload": t.nbytes / 1e6}}
        res["build_s"] = {"plain": t1 - t0, "payload": t2 - t1}
        seven = _seven_dof()
        if seven is not None:
            arm = load_urdf(seven, allow_nonphysical=True)
            build_table(arm, Path(d) / "x.csm", verify_samples=20, verify_payloads=0)
            build_table(arm, Path(d) / "xp.csm", verify_samples=20, payload_link="auto", verify_payloads=5)
            res["sizes_mb"]["xArm7"] = {
                "plain": open_table(Path(d) / "x.csm").nbytes / 1e6,
                "payload": open_table(Path(d) / "xp.csm").nbytes / 1e6,
            }
        q1 = np.full(6, 0.3)
        qb = np.random.default_rng(0).uniform(-2, 2, (1000, 6))
        first = []
        for k in range(6):
            fresh = Payload(1.0 + k, [0.0, 0.01 * k, 0.05], [0.01, 0.0, 0.0, 0.01, 0.0, 0.005])
            s = time.perf_counter()
            t.torque(q1, q1, q1, payload=fresh, gravity=wall)
            first.append(time.perf_counter() - s)
        # the first compiles the plan of the own and kinematic terms under this gravity; later ones reuse it
        res["first_query_ms"] = {
            "first payload": first[0] * 1e3,
            "new payload": float(np.median(first[1:])) * 1e3,
        }
        cases = {
            "no payload": {},
            "payload, held": {"payload": payload},
            "gravity vector": {"gravity": wall},
            "payload and gravity vector, held": {"payload": payload, "gravity": wall},
        }
        one: dict = {k: [] for k in [*cases, "table rebuilt with the payload"]}
        batch: dict = {k: [] for k in one}
        for _ in range(9):  # alternating rounds, so that the machine's drift hits all alike
            for k, o in cases.items():
                one[k].append(best_of(lambda o=o: t.torque(q1, q1, q1, **o), 1000, 3))
                batch[k].append(best_of(lambda o=o: t.torque(qb, qb, qb, **o), 5, 3) / 1000)
            one["table rebuilt with the payload"].append(best_of(lambda: rb.torque(q1, q1, q1), 1000, 3))
            batch["table rebuilt with the payload"].append(
                best_of(lambda: rb.torque(qb, qb, qb), 5, 3) / 1000
            )
        res["in_process_one_us"] = {k: min(v) * 1e6 for k, v in one.items()}
        res["in_process_batch_us"] = {k: min(v) * 1e6 for k, v in batch.items()}
        res["coefficients"] = {
            "no payload": t._plan.nnz,
            "payload": t.variant(payload)._plan.nnz,
            "rebuilt table": rb._plan.nnz,
        }
        ep = f"tcp/127.0.0.1:{_port()}"
        server = Proc(
            ["server", str(withp), "--listen", ep, "--no-multicast-scouting", "--log-level", "WARNING"]
        )
        try:
            with _client(ep) as c:
                _round_trips(c, 100, cases)
                res["round_trip_p50_us"] = {k: v * 1e6 for k, v in _round_trips(c, args.count, cases).items()}
        finally:
            server.stop()
    names = [*cases, "table rebuilt with the payload"]
    print("| measure | " + " | ".join(names) + " |")
    print("|---" * (len(names) + 1) + "|")
    for name, key in (
        ("in process, one state [us]", "in_process_one_us"),
        ("in process, batch of 1000 [us per state]", "in_process_batch_us"),
        ("round trip p50 [us]", "round_trip_p50_us"),
    ):
        v = res[key]
        print(f"| {name} | " + " | ".join(f"{v[k]:.2f}" if k in v else "" for k in names) + " |")
    for key, where in (
        ("in_process_one_us", "in process, one state"),
        ("in_process_batch_us", "in process, batch"),
        ("round_trip_p50_us", "over Zenoh"),
    ):
        v = res[key]
        print(
            f"payload held / no payload, {where}: {v['payload, held'] / v['no payload']:.2f} under the "
            f"table's gravity, {v['payload and gravity vector, held'] / v['gravity vector']:.2f} on a wall"
        )
    one = res["in_process_one_us"]
    print(f"payload / rebuilt table: {one['payload, held'] / one['table rebuilt with the payload']:.2f}")
    fq = res["first_query_ms"]
    print(f"first query of a new payload: {fq['new payload']:.3f} ms ({fq['first payload']:.1f} ms first)")
    co = res["coefficients"]
    print(
        f"coefficients: {co['no payload']} without, {co['payload']} with payload support, "
        f"{co['rebuilt table']} in the rebuilt table"
    )
    for robot, sz in res["sizes_mb"].items():
        print(
            f"table size, {robot}: {sz['plain']:.3f} MB without payload support, {sz['payload']:.3f} MB with "
            f"({sz['payload'] / sz['plain']:.2f}x)"
        )
    print(f"builds: {res['build_s']['plain']:.1f} s and {res['build_s']['payload']:.1f} s")
    if args.json:
        args.json.write_text(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
