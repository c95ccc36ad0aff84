"""The PUMA 560 in the spirit of the seed review's Table 1: table size, build time, error and arithmetic.

    python -m bench.table1 [--points 5 9 17] [--samples 10000] [--workers N] [--quick] [--json FILE]
    python -m bench.table1 --formulations [--json FILE] [--plot FILE.png]

Prints a Markdown table. Errors are against Pinocchio's RNEA plus the drive friction, at seeded random
states within the joint and velocity limits and |qdd| <= 10 rad/s^2. Operation counts are counted from
the evaluation algorithm (see ``tablegen.cost``), for one state.

With ``--formulations``, every formulation of the review's Table 1 runs instead (``bench.formulations``): on
the PUMA 560 from its DH table beside the review's figures, then on random DH chains of n = 2..12, each
checked against Pinocchio's ``rnea`` and counted by an instrumented scalar, with the fitted growth exponents.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from csm.client import open_table
from csm.tablegen import build_table, load_urdf, verify_table
from csm.tablegen.cost import count_operations

ROOT = Path(__file__).resolve().parents[1]
SEED_ROWS = [
    ("CSM, seed review (n = 6)", "468", "264"),
    ("recursive Newton-Euler, seed review (n = 6)", "852", "738"),
]


def measure(robot, out: Path, samples: int, workers: int | None, **build) -> dict:
    t0 = time.perf_counter()
    rep = build_table(
        robot,
        out,
        workers=workers,
        verify_samples=200,
        tolerance=1.0 if build.get("mode") == "grid" else None,
        **build,
    )
    seconds = time.perf_counter() - t0
    table = open_table(out)
    res = verify_table(table, robot, samples=samples, seed=42)
    err = res.max_abs.max()
    ops = count_operations(table)
    fast = count_operations(table, algorithm="compiled")
    return {
        "table": "exact"
        if build.get("mode", "exact") == "exact"
        else f"grid, {build['points']} points per axis",
        "bytes": rep.nbytes,
        "build_s": seconds,
        "max_error": float(err),
        "max_error_rel": float(res.relative.max()),
        "median_error": float(res.median_abs.max()),
        "mults": ops.multiplications,
        "adds": ops.additions,
        "sines": ops.sines,
        "compiled_mults": fast.multiplications,
        "compiled_adds": fast.additions,
        "compiled_sines": fast.sines,
    }


def _size(n: float) -> str:
    for unit in ("B", "KB", "MB", "GB"):
        if n < 1000:
            return f"{n:.3g} {unit}"
        n /= 1000
    return f"{n:.3g} TB"


def markdown(rows: list[dict]) -> str:
    head = [
        "table",
        "size",
        "build time",
        "worst error",
        "worst / effort limit",
        "median error (worst joint)",
        "multiplications",
        "additions",
        "compiled: multiplications",
        "compiled: additions",
    ]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [
            r["table"],
            _size(r["bytes"]),
            f"{r['build_s']:.2f} s",
            f"{r['max_error']:.2g} N m",
            f"{r['max_error_rel']:.2g}",
            f"{r['median_error']:.2g} N m",
            f"{r['mults']:,}",
            f"{r['adds']:,}",
            f"{r['compiled_mults']:,}",
            f"{r['compiled_adds']:,}",
        ]
        lines.append("| " + " | ".join(cells) + " |")
    for name, *_, m, a in SEED_ROWS:
        lines.append(f"| {name} | | | | | | {m} | {a} | | |")
    return "\n".join(lines)


def designed_tables() -> str:
    """CSM as this product runs it: the PUMA's exact table and the Yang/Tzeng arm's, evaluated over counted
    numbers the way the kernel does (basis, products, coefficients, then the torque)."""
    import numpy as np

    from .formulations.csm import table_torque
    from .formulations.scalar import Counted, count, value

    lines = [
        "| csm table, evaluated as the kernel does | coefficients | multiplications | additions | trig | "
        "error vs the table |",
        "|---|---|---|---|---|---|",
    ]
    with tempfile.TemporaryDirectory() as d:
        for name, urdf in (("PUMA 560", "puma560.urdf"), ("Yang/Tzeng design", "yang_tzeng.urdf")):
            path = Path(d) / "t.csm"
            robot = load_urdf(ROOT / "data" / urdf, allow_nonphysical=True, drives=None)
            # the seed's CSM: G, J and C_i stored, whichever representation auto would choose
            build_table(robot, path, verify_samples=100, verify_payloads=0, representation="stored")
            table = open_table(path)
            q, qd, qdd = np.random.default_rng(0).uniform(-1.5, 1.5, (3, table.dof))
            with count() as ops:
                tau = table_torque(table, *([Counted(x) for x in v] for v in (q, qd, qdd)))
            err = float(np.abs(np.array([value(x) for x in tau]) - table.torque(q, qd, qdd)).max())
            lines.append(
                f"| {name} ({urdf}) | {table._plan.nnz:,} | {ops.multiplications:,} | {ops.additions:,} | "
                f"{ops.trig} | {err:.1e} |"
            )
    return "\n".join(lines)


def formulations(json_path: Path | None, plot_path: Path | None, ns=range(2, 13)) -> list[dict]:
    """Table 1 reproduced by running implementations: the PUMA rows, the sweep, the exponents, a plot."""
    from .formulations import FORMULATIONS, dh
    from .formulations.run import fit_exponent, measure, sweep

    puma = dh.puma560()
    general = dh.random_chain(6, 6)
    print(
        "| formulation | review: mult. | review: add. | PUMA 560: mult. | add. | trig | general 6-DOF: mult. "
        "| add. | error vs rnea |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for name, (m, a, _, _) in FORMULATIONS.items():
        r, g = measure(name, puma), measure(name, general)
        err = max(r["max_rel_error_vs_rnea"], g["max_rel_error_vs_rnea"])
        print(
            f"| {name} | {m:,} | {a:,} | {r['multiplications']:,} | {r['additions']:,} | {r['trig']} | "
            f"{g['multiplications']:,} | {g['additions']:,} | {err:.1e} |"
        )
    print()
    print(designed_tables())
    rows = sweep(ns)
    print()
    print(
        "| formulation | fitted growth, multiplications | additions | review's claim | worst error vs rnea |"
    )
    print("|---|---|---|---|---|")
    for name, (_, _, claim, _) in FORMULATIONS.items():
        em, ea = fit_exponent(rows, name), fit_exponent(rows, name, "additions")
        worst = max(r["max_rel_error_vs_rnea"] for r in rows if r["formulation"] == name)
        print(f"| {name} | n^{em:.2f} | n^{ea:.2f} | n^{claim} | {worst:.1e} |")
    if json_path:
        json_path.write_text(json.dumps(rows, indent=1) + "\n")
    if plot_path:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(8, 6))
        for k, (name, (m, _, claim, _)) in enumerate(FORMULATIONS.items()):
            pts = [(r["n"], r["multiplications"]) for r in rows if r["formulation"] == name]
            color = f"C{k}"
            label = f"{name}: n^{fit_exponent(rows, name):.2f} (review: n^{claim})"
            ax.loglog(*zip(*pts, strict=True), "o-", color=color, label=label, ms=3)
            ax.loglog([6], [m], "*", color=color, ms=12, mec="k")
        ax.set_xlabel("joints n")
        ax.set_ylabel("multiplications per state")
        ax.set_title("Counted on random DH chains; stars: the review's Table 1 at n = 6")
        ax.legend(fontsize=7)
        ax.grid(True, which="both", alpha=0.3)
        fig.tight_layout()
        fig.savefig(plot_path, dpi=120)
    return rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.table1", description=__doc__.splitlines()[0])
    p.add_argument("--formulations", action="store_true", help="run the review's formulations instead")
    p.add_argument("--plot", type=Path, help="with --formulations: a log-log plot of the counts (PNG)")
    p.add_argument("--points", type=int, nargs="+", default=[5, 9, 17])
    p.add_argument("--samples", type=int, default=10_000)
    p.add_argument("--workers", type=int, default=None)
    p.add_argument("--quick", action="store_true", help="small grids and few samples, to check it runs")
    p.add_argument("--json", type=Path, help="also write the rows as JSON")
    args = p.parse_args(argv)
    if args.formulations:
        formulations(args.json, args.plot)
        return 0
    if args.quick:
        args.points, args.samples = [3], 200
    robot = load_urdf(ROOT / "data" / "puma560.urdf", allow_nonphysical=True)
    rows = []
    with tempfile.TemporaryDirectory() as d:
        rows.append(measure(robot, Path(d) / "exact.csm", args.samples, args.workers))
        for pts in args.points:
            rows.append(
                measure(
                    robot, Path(d) / f"grid{pts}.csm", args.samples, args.workers, mode="grid", points=pts
                )
            )
    print(markdown(rows))
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
