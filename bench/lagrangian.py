"""Coriolis from the mass matrix, gravity from the potential: counts and checks.

`python -m bench.lagrangian`.

For each table given (exact, built by ``csm-tablegen build``), from its compiled plan: the coefficients and
multiply-adds of one torque evaluation as stored (G, J, C_i) and in the lagrangian representation (G and J;
C from J's derivatives, ``client/_lagrange.py``), and the worst difference of the lagrangian torque from
Pinocchio's ``rnea`` over random states. With ``--potential``, the count of the potential energy's
coefficients (G = grad V) beside G's own.

    python -m bench.lagrangian TABLE URDF [--lock JOINT=VALUE ...] [TABLE URDF ...]
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys

import numpy as np


def _groups(table):
    return [
        (g.quantity, len(ids), len(factors), int((len(ids) - factors[:, 0]).sum()), len(coef.vals))
        for g, ids, factors, coef in table._plan.records
    ]


def _j_groups(table):
    return [(g.entries, g.axes, coef) for g, _, _, coef in table._plan.records if g.quantity == "J"]


def check(table, robot, states: int = 200, seed: int = 0) -> dict:
    """The lagrangian torque against ``rnea`` (rotor inertia included) at random states [N m]."""
    from csm.client import _lagrange

    n = table.dof
    rng = np.random.default_rng(seed)
    lo = np.array([j.lower for j in robot.joints])
    hi = np.array([j.upper for j in robot.joints])
    q = rng.uniform(lo, hi, (states, n))
    qd = rng.uniform(-3, 3, (states, n))
    qdd = rng.uniform(-10, 10, (states, n))
    m, c = _lagrange.velocity_torque(_j_groups(table), n, q, qd)
    g = table.gravity(q)
    iu = np.triu_indices(n)
    full = np.zeros((states, n, n))
    full[:, iu[0], iu[1]] = m
    full[:, iu[1], iu[0]] = m
    tau = g + np.einsum("bij,bj->bi", full, qdd) + c
    ref = np.stack([robot.rnea(q[s], qd[s], qdd[s]) for s in range(states)])
    # the Christoffel symbols against the stored C_i
    _, dm = _lagrange.mass_and_derivatives(_j_groups(table), n, q[:20])
    cs = _lagrange.christoffel(dm, n)
    stored = table.terms(q[:20]).C[:, :, iu[0], iu[1]]
    return {
        "torque_err": float(np.max(np.abs(tau - ref))),
        "torque_scale": float(np.max(np.abs(ref))),
        "christoffel_err": float(np.max(np.abs(cs - stored))),
        "mass_err": float(np.max(np.abs(m[:20] - table.terms(q[:20]).J[:, iu[0], iu[1]]))),
    }


def potential_count(robot) -> dict:
    """V(q) on a 3^n grid of revolute joints as trigonometric coefficients: rows, nonzeros, and G = grad V's
    operations."""
    import pinocchio as pin

    n = robot.dof
    data = robot.model.createData()
    nodes = np.array([0.0, 2 * np.pi / 3, 4 * np.pi / 3])
    inv = np.linalg.inv(np.stack([np.ones(3), np.cos(nodes), np.sin(nodes)], axis=1))
    v = np.empty([3] * n)
    for idx in itertools.product(range(3), repeat=n):
        v[idx] = pin.computePotentialEnergy(robot.model, data, robot.pin_q(nodes[list(idx)]))
    c = v
    for a in range(n):
        c = np.moveaxis(np.tensordot(inv, c, axes=([1], [a])), 0, a)
    keep = np.abs(c) > 1e-14 * np.abs(c).max()
    # a row depends on the joints whose digit is not 0
    digits = np.argwhere(keep)
    d = (digits != 0).sum(axis=1)
    # each row's gradient: a multiply of its coefficient, then per factor a prefix, a suffix, the derivative
    # factor and a multiply-add (5 d), with no prefix shared
    return {"nnz": int(keep.sum()), "flops": int(keep.sum() + 5 * d.sum())}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("pairs", nargs="+", help="TABLE URDF pairs")
    ap.add_argument("--lock", action="append", default=[], help="JOINT=VALUE, for every URDF")
    ap.add_argument("--potential", action="store_true")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    from csm.client import _lagrange
    from csm.client.table import open_table
    from csm.tablegen.model import load_urdf

    lock = {k: float(v) for k, v in (s.split("=", 1) for s in args.lock)}
    out = []
    for path, urdf in zip(args.pairs[::2], args.pairs[1::2], strict=True):
        table = open_table(path)
        text = open(urdf).read()
        robot = load_urdf(
            urdf, lock={k: v for k, v in lock.items() if f'"{k}"' in text}, allow_nonphysical=True
        )
        groups = _groups(table)
        row = {
            "robot": table.robot,
            "n": table.dof,
            "by_quantity": {k: sum(nnz for q, _, _, _, nnz in groups if q == k) for k in ("G", "J", "C")},
            "stored": _lagrange.cost(groups, table.dof, False)._asdict(),
            "lagrangian": _lagrange.cost(groups, table.dof, True)._asdict(),
            **check(table, robot),
        }
        if args.potential:
            g_groups = [g for g in groups if g[0] == "G"]
            row["G_flops"] = sum(edges + 2 * nnz for _, _, _, edges, nnz in g_groups)
            row["potential"] = potential_count(robot)
        out.append(row)
    if args.json:
        json.dump(out, sys.stdout, indent=2)
        return 0
    print("| robot | G | J | C | stored: coef / flops | lagrangian: coef / flops | ratio | max err vs rnea |")
    print("|---|---|---|---|---|---|---|---|")
    for r in out:
        s, lg = r["stored"], r["lagrangian"]
        bq = r["by_quantity"]
        print(
            f"| {r['robot']} | {bq['G']} | {bq['J']} | {bq['C']} | {s['coefficients']} / {s['flops']} | "
            f"{lg['coefficients']} / {lg['flops']} | {s['flops'] / lg['flops']:.2f} | "
            f"{r['torque_err']:.1e} of {r['torque_scale']:.0f} N m (C_ijk {r['christoffel_err']:.1e}) |"
        )
    if args.potential:
        print()
        print("| robot | G stored: coef / flops | V: coef / flops of grad V |")
        print("|---|---|---|")
        for r in out:
            p = r["potential"]
            print(f"| {r['robot']} | {r['by_quantity']['G']} / {r['G_flops']} | {p['nnz']} / {p['flops']} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
