"""Each named quantity in process, against the Pinocchio call it replaces: `python -m bench.quantities`.

PUMA 560 exact table, one state and a batch of 1000, side by side in one run. The Pinocchio figures are its
Python bindings, one call per state. Then each quantity over Zenoh on loopback, one state and a batch of
100, against a torque query in the same run.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

from .run import PUMA, _server, best_of


def _over_zenoh(path: Path, q, qd, qdd, tau) -> dict:
    from csm.client import Client

    proc, ep = _server(path)
    res = {}
    try:
        with Client("puma560", ep, multicast_scouting=False, timeout=5) as c:
            calls = {
                "torque": lambda s: c.torque(q[s], qd[s], qdd[s]),
                "inertia": lambda s: c.inertia(q[s]),
                "gravity": lambda s: c.gravity(q[s]),
                "coriolis": lambda s: c.coriolis(q[s], qd[s]),
                "friction": lambda s: c.friction(qd[s]),
                "accel": lambda s: c.accel(q[s], qd[s], tau[s]),
            }
            for fn in calls.values():  # warm up every path
                fn(0), fn(slice(0, 100))
            print()
            print("| over Zenoh | one state | / torque | batch of 100 | / torque |")
            print("|---|---|---|---|---|")
            for name, fn in calls.items():
                one = best_of(lambda fn=fn: fn(0), 300) * 1e6
                batch = best_of(lambda fn=fn: fn(slice(0, 100)), 30) * 1e6
                res[name] = {"one_us": one, "batch100_us": batch}
                base = res["torque"]
                print(
                    f"| {name} | {one:.0f} us | {one / base['one_us']:.2f} | {batch:.0f} us | "
                    f"{batch / base['batch100_us']:.2f} |"
                )
    finally:
        proc.stop()
    return res


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.quantities", description=__doc__.splitlines()[0])
    p.add_argument("--json", type=Path, help="write the results as JSON")
    args = p.parse_args(argv)
    import pinocchio as pin
    from csm.client import open_table
    from csm.tablegen import build_table, load_urdf
    from csm.tablegen.verify import random_states

    robot = load_urdf(PUMA, allow_nonphysical=True)
    d = tempfile.TemporaryDirectory()
    path = Path(d.name) / "puma560.csm"
    build_table(robot, path, verify_samples=100, verify_payloads=0)
    t = open_table(path)
    m, data = robot.model, robot.model.createData()
    q, qd, qdd = random_states(t, 1000, seed=0)
    tau = t.torque(q, qd, qdd)
    q0, qd0, qdd0, tau0 = q[0], qd[0], qdd[0], tau[0]
    rows = {
        "torque": (
            lambda: t.torque(q0, qd0, qdd0),
            lambda: t.torque(q, qd, qdd),
            lambda: pin.rnea(m, data, q0, qd0, qdd0),
            "rnea",
        ),
        "inertia": (lambda: t.inertia(q0), lambda: t.inertia(q), lambda: pin.crba(m, data, q0), "crba"),
        "gravity": (
            lambda: t.gravity(q0),
            lambda: t.gravity(q),
            lambda: pin.computeGeneralizedGravity(m, data, q0),
            "computeGeneralizedGravity",
        ),
        "coriolis": (
            lambda: t.coriolis(q0, qd0),
            lambda: t.coriolis(q, qd),
            lambda: pin.nonLinearEffects(m, data, q0, qd0),
            "nonLinearEffects",
        ),
        "friction": (lambda: t.friction(qd0), lambda: t.friction(qd), None, ""),
        "accel": (
            lambda: t.accel(q0, qd0, tau0),
            lambda: t.accel(q, qd, tau),
            lambda: pin.aba(m, data, q0, qd0, tau0),
            "aba",
        ),
    }
    res = {}
    print("| quantity | one state | batch of 1000, per state | Pinocchio, one call | ratio (batch) |")
    print("|---|---|---|---|---|")
    for name, (one, batch, ref, ref_name) in rows.items():
        a = best_of(one, 2000) * 1e6
        b = best_of(batch, 10) / 1000 * 1e6
        r = best_of(ref, 5000) * 1e6 if ref else None
        res[name] = {"one_us": a, "batch_us": b, "pinocchio_us": r, "pinocchio": ref_name}
        ref_text = f"{ref_name} {r:.2f} us" if ref else ""
        ratio = f"{b / r:.2f}" if ref else ""
        print(f"| {name} | {a:.2f} us | {b:.2f} us | {ref_text} | {ratio} |")
    print(f"gravity costs {res['gravity']['batch_us'] / res['torque']['batch_us']:.2f} of torque in batches")
    res["zenoh"] = _over_zenoh(path, q, qd, qdd, tau)
    d.cleanup()
    if args.json:
        args.json.write_text(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
