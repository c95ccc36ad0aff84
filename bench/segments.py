"""Segmented tables beside the whole-arm lagrangian table: counts, size, build time, exactness, one state's
work.

`python -m bench.segments`.

For each robot (the xArm7 and the Panda with its fingers locked from ``example-robot-data``, and a random
12-joint chain; on request the PUMA 560 and the UR5) and each segment length (1 to 4 joints) and
velocity-term representation (``derived`` from the mass matrix, ``stored`` quadratic forms), the segmented
tables of ``tablegen/segments.py`` are built and evaluated by ``client/_segments.py``'s numpy pass; the
whole-arm table of the lagrangian representation (``csm-tablegen build --representation lagrangian``) is
built beside them for comparison (not for the chain: its J would be sampled on 5^11 points).

Printed, in two tables per row: coefficients, bytes, build time (wall and CPU), the worst error against
Pinocchio's ``rnea`` over random states as a fraction of the effort limit, the operation count of one state
(coefficient uses, the coefficient evaluation's and the linking pass's multiplications and additions), and
that count against recursive Newton-Euler's own, the seed review's 852 + 738 for 6 joints
(``bench/formulations``) scaled by n / 6. Then times: one state measured (the numpy pass; for the whole-arm
table its compiled interpreter called from Python) in thread CPU time, and per state in one batch of
``--states``; the segmented tables generated as straight-line C (``bench/_segments_c.py``, ``gcc -O2
-march=native``), checked against ``rnea`` and timed in C in thread CPU time, beside Pinocchio's C++ ``rnea``
timed the same way in the same run (built against the pin wheel into ``--work``; without ``g++``,
``--rnea-ns`` scaled by n / 7); the C interpreter of segmented tables (``client/kernel/csm_segments.c``
through ``bench/_segments_interp.py``, ``gcc -O3 -ffp-contract=off`` as the extension is built, derived
velocity terms only), checked against ``rnea``
and the numpy pass, one state and per state in one batch of ``--states`` timed in C in thread CPU time; and
an estimate of generated code at ``--ns-per-flop`` per operation.

    python -m bench.segments [--robots xarm7 panda chain12 puma560 ur5 kinova] [--lengths 1 2 3 4]
        [--states 200] [--no-whole] [--no-c] [--no-interp] [--interp-flags ...] [--work DIR]
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

ROBOTS = ("xarm7", "panda", "chain12", "puma560", "ur5", "kinova")
DEFAULT_ROBOTS = ("xarm7", "panda", "chain12")
RNE_FLOPS_PER_JOINT = (852 + 738) / 6  # the seed review's recursive Newton-Euler, n = 6
LOCK_PANDA = {"panda_finger_joint1": 0.02, "panda_finger_joint2": 0.02}


def load(name: str, work: Path):
    """The robot ``name`` of :data:`ROBOTS`, rigid (no friction), rotor inertia from its URDF: ``(robot, urdf,
    lock)``."""
    from csm.tablegen import load_urdf

    from .closed_loop import shipped_urdf as _shipped

    lock = None
    if name == "xarm7":
        path = _shipped("xarm7.urdf")
    elif name == "puma560":
        path = Path(__file__).resolve().parents[1] / "data" / "puma560.urdf"
    elif name == "ur5":
        path = _shipped("ur5_robot.urdf")
    elif name == "panda":
        path, lock = _shipped("panda.urdf"), LOCK_PANDA
    elif name == "kinova":  # example-robot-data's Kinova is the 6-joint Jaco 2 (j2s6s200), fingers fixed
        path = _shipped("kinova.urdf")
    elif name == "chain12":
        from tests.chains import chain_urdf

        path = work / "chain12.urdf"
        fixed = [i % 3 == 1 for i in range(12)]
        path.write_text(chain_urdf(12, 12, ["revolute"] * 12, fixed, name="chain12"))
    else:
        raise SystemExit(f"robot {name!r} not one of {ROBOTS}")
    return load_urdf(path, lock=lock, allow_nonphysical=True, drives=None), path, lock


def states(robot, count: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    lo = np.array([j.lower for j in robot.joints])
    hi = np.array([j.upper for j in robot.joints])
    n = robot.dof
    return rng.uniform(lo, hi, (count, n)), rng.uniform(-3, 3, (count, n)), rng.uniform(-10, 10, (count, n))


def _timed(fn, rounds: int) -> tuple[float, float]:
    """Median thread CPU time and wall time of ``fn()`` [ns]."""
    cpu, wall = [], []
    fn()
    for _ in range(rounds):
        c0, w0 = time.thread_time_ns(), time.perf_counter_ns()
        fn()
        cpu.append(time.thread_time_ns() - c0)
        wall.append(time.perf_counter_ns() - w0)
    return statistics.median(cpu), statistics.median(wall)


def _effort(robot) -> np.ndarray:
    return np.array([max(1.0, j.effort) for j in robot.joints])


def compiled_columns(table, robot, q, qd, qdd, ref, work: Path) -> dict:
    """The generated C prototype's compile time, size, error over ``q``, median one-state time and time per
    state over the states ``q`` one after another."""
    from . import _segments_c

    t0 = time.perf_counter()
    c = _segments_c.Compiled(table, work)
    compile_s = time.perf_counter() - t0
    g = np.array(robot.model.gravity.linear)
    got = np.stack([c.torque(q[s], qd[s], qdd[s], g) for s in range(len(q))])
    err = np.abs(got - ref).max(axis=0)
    ns = statistics.median(c.time_ns(q[s], qd[s], qdd[s], g) for s in range(7))
    batch = statistics.median(c.batch_ns(q, qd, qdd, g) for _ in range(5))
    return {
        "c_compile_s": None if c.cached else compile_s,
        "c_source_bytes": c.source_bytes,
        "c_err_of_effort": float((err / _effort(robot)).max()),
        "c_ns": ns,
        "c_batch_ns": batch,
    }


def interp_columns(table, robot, q, qd, qdd, ref, lib) -> dict:
    """The C interpreter's (``client/kernel/csm_segments.c``) error over the states ``q`` against ``ref`` and
    the numpy pass, its median one-state time and its time per state in one batch of the states ``q``, both
    timed in C in thread CPU time."""
    from csm.client import _segments

    from . import _segments_interp

    c = _segments_interp.Interpreter(_segments_interp.pack(table), lib)
    got = c.torque(q, qd, qdd)
    scale = np.maximum(np.abs(ref).max(axis=0), 1e-300)
    numpy_tau = _segments.torque(table, q, qd, qdd)
    ns = statistics.median(c.time_ns(q[s], qd[s], qdd[s]) for s in range(7))
    batch = statistics.median(c.batch_ns(q, qd, qdd, reps=max(1, 20_000 // len(q))) for _ in range(5))
    return {
        "interp_err_of_effort": float((np.abs(got - ref).max(axis=0) / _effort(robot)).max()),
        "interp_rel_err": float((np.abs(got - ref).max(axis=0) / scale).max()),
        "interp_rel_err_numpy": float((np.abs(got - numpy_tau).max(axis=0) / scale).max()),
        "interp_ns": ns,
        "interp_batch_ns": batch,
        "interp_batch": len(q),
    }


def segmented_row(robot, length: int, terms: str, q, qd, qdd, ref, rounds: int) -> dict:
    from csm.client import _segments
    from csm.tablegen.segments import build_segmented

    table, stats = build_segmented(robot, length, terms)
    err = np.abs(_segments.torque(table, q, qd, qdd) - ref).max(axis=0)
    c = _segments.count(table)
    one = (q[:1], qd[:1], qdd[:1])
    cpu, wall = _timed(lambda: _segments.torque(table, *one), rounds)
    batch_cpu, _ = _timed(lambda: _segments.torque(table, q, qd, qdd), max(1, rounds // 10))
    return {
        "representation": f"segments of {length}, {terms}",
        "coefficients": c.coefficients,
        "bytes": table.nbytes,
        "build_s": stats.seconds,
        "build_cpu_s": stats.cpu_seconds,
        "err_of_effort": float((err / _effort(robot)).max()),
        "err": float(err.max()),
        "uses": c.uses,
        "coefficient_flops": c.coefficient_flops,
        "link_flops": c.link_flops,
        "measured": "numpy pass",
        "cpu_ns": cpu,
        "wall_ns": wall,
        "batch_cpu_ns_per_state": batch_cpu / len(q),
        "table": table,
    }


def whole_row(robot, work: Path, q, qd, qdd, ref, rounds: int) -> dict:
    from csm.client import _lagrange
    from csm.client.table import open_table
    from csm.tablegen import build_table

    from .lagrangian import _groups

    path = work / f"{robot.name}.lagrangian.csm"
    c0 = time.process_time()
    rep = build_table(
        robot, path, workers=1, verify_samples=50, verify_payloads=0, representation="lagrangian"
    )
    cpu_build = time.process_time() - c0
    table = open_table(path)
    groups = _groups(table)
    cost = _lagrange.cost(groups, table.dof, True)
    nnz = {k: sum(g[4] for g in groups if g[0] == k) for k in ("G", "J")}
    err = np.abs(table.torque(q, qd, qdd, rigid=True) - ref).max(axis=0)
    cpu, wall = _timed(lambda: table.torque(q[0], qd[0], qdd[0], rigid=True), rounds)
    batch_cpu, _ = _timed(lambda: table.torque(q, qd, qdd, rigid=True), max(1, rounds // 10))
    return {
        "representation": "whole arm, lagrangian",
        "coefficients": cost.coefficients,
        "bytes": path.stat().st_size,
        "build_s": rep.seconds,
        "build_cpu_s": cpu_build,
        "err_of_effort": float((err / _effort(robot)).max()),
        "err": float(err.max()),
        "uses": 3 * nnz["J"] + nnz["G"],
        "coefficient_flops": cost.flops,
        "link_flops": 0,
        "measured": "interpreter from Python",
        "cpu_ns": cpu,
        "wall_ns": wall,
        "batch_cpu_ns_per_state": batch_cpu / len(q),
    }


def _compile(r: dict) -> str:
    return "cached" if r["c_compile_s"] is None else f"{r['c_compile_s']:.1f} s"


def _interp(r: dict) -> str:
    if "interp_ns" not in r:
        return ""
    cpp = r["cpp_rnea_ns"]
    return (
        f"{r['interp_ns']:,.0f} ns, {r['interp_ns'] / cpp:.2f}x | {r['interp_batch_ns']:,.0f} ns, "
        f"{r['interp_batch_ns'] / cpp:.2f}x | {r['interp_rel_err']:.0e} ({r['interp_rel_err_numpy']:.0e})"
    )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.segments", description=__doc__.splitlines()[0])
    p.add_argument("--robots", nargs="*", default=list(DEFAULT_ROBOTS), choices=ROBOTS)
    p.add_argument("--lengths", nargs="*", type=int, default=[1, 2, 3, 4])
    p.add_argument("--terms", nargs="*", default=["derived", "stored"], choices=["derived", "stored"])
    p.add_argument("--states", type=int, default=200, help="random states checked against rnea")
    p.add_argument("--rounds", type=int, default=30, help="timing rounds; the median is reported")
    p.add_argument("--no-whole", action="store_true", help="skip the whole-arm lagrangian tables")
    p.add_argument("--no-c", action="store_true", help="skip the generated C prototype and C++ rnea")
    p.add_argument("--no-interp", action="store_true", help="skip the C interpreter")
    p.add_argument(
        "--interp-flags",
        nargs="*",
        default=["-O3", "-ffp-contract=off"],
        help="gcc flags of the C interpreter after -O2 (default: the extension's, pyproject.toml)",
    )
    p.add_argument(
        "--c-max-coefficients",
        type=int,
        default=10_000,
        help="generate C only for tables of at most this many coefficients (gcc takes minutes on more)",
    )
    p.add_argument("--work", type=Path, help="keep the compiled prototypes and the rnea timer here")
    p.add_argument("--rnea-ns", type=float, default=814.0, help="C++ rnea for 7 joints [ns] without g++")
    p.add_argument("--ns-per-flop", type=float, default=0.3, help="compiled straight-line code per operation")
    p.add_argument("--json", type=Path, help="write the rows as JSON")
    args = p.parse_args(argv)
    import pinocchio as pin

    from . import _segments_c

    work = args.work or Path(tempfile.mkdtemp(prefix="csm-segments-bench-"))
    work.mkdir(parents=True, exist_ok=True)
    use_c = not args.no_c and _segments_c.available()
    timer = _segments_c.rnea_timer(work) if use_c else None
    lib = None
    if not args.no_interp and _segments_c.available():
        from . import _segments_interp

        lib = _segments_interp.library(work / "interp", tuple(args.interp_flags))
    rows = []
    for name in args.robots:
        robot, urdf, lock = load(name, work)
        q, qd, qdd = states(robot, args.states)
        data = robot.model.createData()
        ref = np.stack([robot.rnea(q[s], qd[s], qdd[s], data) for s in range(len(q))])
        pq = robot.pin_q(q[0])
        rnea_cpu, rnea_wall = _timed(
            lambda m=robot.model, d=data, x=pq, v=qd[0], a=qdd[0]: pin.rnea(m, d, x, v, a), 1000
        )
        cpp = _segments_c.rnea_ns(timer, urdf, lock) if timer else args.rnea_ns * robot.dof / 7
        found = []
        if not args.no_whole and name != "chain12":
            found.append(whole_row(robot, work, q, qd, qdd, ref, args.rounds))
        for length in args.lengths:
            for terms in args.terms:
                r = segmented_row(robot, length, terms, q, qd, qdd, ref, args.rounds)
                table = r.pop("table")
                if lib is not None and terms == "derived":
                    r.update(interp_columns(table, robot, q, qd, qdd, ref, lib))
                if use_c and r["coefficients"] <= args.c_max_coefficients:
                    r.update(
                        compiled_columns(table, robot, q[:100], qd[:100], qdd[:100], ref[:100], work / "c")
                    )
                found.append(r)
        cpp_before = cpp
        if timer:  # again after the robot's rows, under the same load: their mean is the reference
            cpp_after = _segments_c.rnea_ns(timer, urdf, lock)
            cpp = 0.5 * (cpp_before + cpp_after)
        else:
            cpp_after = cpp
        for r in found:
            r.update(cpp_rnea_before_ns=cpp_before, cpp_rnea_after_ns=cpp_after)
            r.update(robot=name, n=robot.dof, py_rnea_cpu_ns=rnea_cpu, py_rnea_wall_ns=rnea_wall)
            r.update(cpp_rnea_ns=cpp, cpp_rnea_measured=timer is not None)
            r["generated_est_ns"] = args.ns_per_flop * (r["coefficient_flops"] + r["link_flops"])
            rows.append(r)
        how = "measured" if timer else f"{args.rnea_ns:g} ns x n / 7"
        print(
            f"# {name}: {robot.dof} joints; C++ rnea {cpp:.0f} ns ({how}; {cpp_before:.0f} before the rows, "
            f"{cpp_after:.0f} after); Python pin.rnea {rnea_cpu:.0f} ns "
            f"CPU, {rnea_wall:.0f} ns wall",
        )
    print()
    print(
        "| robot | representation | coefficients | bytes | build wall / CPU | worst error / effort | uses | "
        "flops coef + link | vs RNE's count |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        flops = r["coefficient_flops"] + r["link_flops"]
        print(
            f"| {r['robot']} | {r['representation']} | {r['coefficients']:,} | {r['bytes'] / 1e3:,.1f} KB | "
            f"{r['build_s']:.2f} / {r['build_cpu_s']:.2f} s | {r['err_of_effort']:.1e} | {r['uses']:,} | "
            f"{r['coefficient_flops']:,} + {r['link_flops']:,} | "
            f"{flops / (RNE_FLOPS_PER_JOINT * r['n']):.1f}x |"
        )
    print()
    print(
        "| robot | representation | measured one state, CPU (wall) | batch, per state | "
        "generated C: one state, vs C++ rnea; per state over 100 (compile, source, error / effort) | "
        "C interpreter: one state, vs C++ rnea | C interpreter: per state in a batch, vs C++ rnea | "
        "C interpreter: error / largest torque vs rnea (vs numpy) | "
        f"est. generated at {args.ns_per_flop:g} ns/flop |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        cpp = r["cpp_rnea_ns"]
        c = (
            f"{r['c_ns']:.0f} ns, {r['c_ns'] / cpp:.2f}x; 100 states: {r['c_batch_ns']:.0f} ns a state "
            f"({_compile(r)}, "
            f"{r['c_source_bytes'] / 1e3:.0f} KB, {r['c_err_of_effort']:.0e})"
            if "c_ns" in r
            else (
                "not generated: over --c-max-coefficients"
                if use_c and "whole" not in r["representation"]
                else ""
            )
        )
        print(
            f"| {r['robot']} | {r['representation']} | {r['cpu_ns'] / 1e3:.0f} us ({r['wall_ns'] / 1e3:.0f}) "
            f"{r['measured']} | {r['batch_cpu_ns_per_state'] / 1e3:.1f} us | {c} | "
            f"{_interp(r) or ' | | '} | "
            f"{r['generated_est_ns'] / 1e3:.1f} us, {r['generated_est_ns'] / cpp:.1f}x |"
        )
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
