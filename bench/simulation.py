"""Simulation steps per second against the same integrator stepping Pinocchio: `python -m bench.simulation`.

PUMA 560 exact table, rigid body (Pinocchio's ``aba`` has no friction), a PD controller with gravity
compensation, RK4 and semi-implicit Euler, one initial state and a batch of 100, side by side in one run.
The Pinocchio loop is its Python bindings, one ``aba`` call per state and stage.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from .run import PUMA


class _Aba:
    def __init__(self, robot):
        import pinocchio as pin

        self.aba = pin.aba
        self.model = robot.model.copy()
        self.model.armature = np.zeros(self.model.nv)
        self.data = self.model.createData()

    def accel(self, q, qd, tau, rigid):
        return np.stack([self.aba(self.model, self.data, q[b], qd[b], tau[b]) for b in range(q.shape[0])])


def _rate(fn, steps: int, reps: int = 3) -> float:
    best = np.inf
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return steps / best


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.simulation", description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=500, help="steps per run (500)")
    p.add_argument("--json", type=Path, help="write the results as JSON")
    args = p.parse_args(argv)
    from csm.client import PDController, open_table, simulate
    from csm.tablegen import build_table, load_urdf

    robot = load_urdf(PUMA, allow_nonphysical=True)
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "puma560.csm"
        build_table(robot, path, verify_samples=50, verify_payloads=0)
        t = open_table(path)
    n = t.dof
    lo, hi = np.array([j.lower for j in t.joints]), np.array([j.upper for j in t.joints])
    mid = (lo + hi) / 2
    times = np.linspace(0, 1, 51)
    ref = mid + 0.3 * np.sin(2 * np.pi * times[:, None] + np.arange(n))
    w = 2 * np.pi * 4.0
    inertia = np.diag(t.inertia(mid)) - t.drives.armature
    pd = PDController.of(times, ref, kp=w**2 * inertia, kd=2 * w * inertia, gravity=t.gravity)
    pin_dyn = _Aba(robot)
    res = {}
    print(
        "| integrator | initial states | table, steps/s | Pinocchio aba loop, steps/s | table / Pinocchio |"
    )
    print("|---|---|---|---|---|")
    for method in ("rk4", "euler"):
        for batch in (1, 100):
            q0 = np.tile(ref[0], (batch, 1)) if batch > 1 else ref[0]
            kw = {"dt": 0.001, "steps": args.steps, "method": method, "rigid": True}
            ours = _rate(lambda q0=q0, kw=kw: simulate(t, q0, None, pd, **kw), args.steps)
            theirs = _rate(lambda q0=q0, kw=kw: simulate(pin_dyn, q0, None, pd, **kw), args.steps, reps=1)
            a = simulate(t, q0, None, pd, **{**kw, "steps": 50})
            b = simulate(pin_dyn, q0, None, pd, **{**kw, "steps": 50})
            dev = float(np.max(np.abs(a.q - b.q)))
            res[f"{method}_{batch}"] = {"table": ours, "pinocchio": theirs, "max_q_deviation": dev}
            print(f"| {method} | {batch} | {ours:.0f} | {theirs:.0f} | {ours / theirs:.2f} |")
    print(f"trajectories agree to {max(r['max_q_deviation'] for r in res.values()):.2e} rad over 50 steps")
    if args.json:
        args.json.write_text(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
