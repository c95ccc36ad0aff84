"""Does spreading one large batch over two servers pay off? `python -m bench.spread`.

Two servers with the same PUMA table on loopback and one client connected to both. One batch of torque
queries answered by one server, against ``Client.torque(..., spread=True)``: the same batch in two
halves sent at once, one to each server, merged in order; best of 5 each, in one run.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from .run import PUMA, _server


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.spread", description=__doc__.splitlines()[0])
    p.add_argument("--states", type=int, nargs="+", default=[1000, 10000, 50000])
    args = p.parse_args(argv)
    from csm.client import Client, open_table
    from csm.tablegen import build_table, load_urdf
    from csm.tablegen.verify import random_states

    d = tempfile.TemporaryDirectory()
    path = Path(d.name) / "puma560.csm"
    build_table(load_urdf(PUMA, allow_nonphysical=True), path, verify_samples=20, verify_payloads=0)
    table = open_table(path)
    procs = [_server(path) for _ in range(2)]
    try:
        c = Client(
            "puma560", [ep for _, ep in procs], multicast_scouting=False, timeout=30, checksum=table.checksum
        )
        deadline = time.monotonic() + 10
        while sum(len(s) for s in c.tables.values()) < 2 and time.monotonic() < deadline:
            time.sleep(0.05)
        print("| states | one server | two servers, half each | speed-up |")
        print("|---|---|---|---|")
        for n in args.states:
            q, qd, qdd = random_states(table, n, seed=1)

            def one(q=q, qd=qd, qdd=qdd) -> np.ndarray:
                return c.torque(q, qd, qdd)

            def two(q=q, qd=qd, qdd=qdd) -> np.ndarray:
                return c.torque(q, qd, qdd, spread=True)

            np.testing.assert_array_equal(one(), two())  # merged in order, the same bits
            times = {}
            for name, fn in (("one", one), ("two", two)):
                best = np.inf
                for _ in range(5):
                    t0 = time.perf_counter()
                    fn()
                    best = min(best, time.perf_counter() - t0)
                times[name] = best
            print(
                f"| {n:,} | {times['one'] * 1e3:.1f} ms | {times['two'] * 1e3:.1f} ms | "
                f"{times['one'] / times['two']:.2f} |"
            )
        c.close()
    finally:
        for proc, _ in procs:
            proc.stop()
        d.cleanup()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
