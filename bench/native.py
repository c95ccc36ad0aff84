"""libcsm against Pinocchio's C++ in one program: `python -m bench.native`.

The PUMA 560 and the xArm7 (7-DOF, from example-robot-data), exact tables. One C++ program (bench/native)
times libcsm's torque, inertia and accel against Pinocchio's rnea, crba and aba, header-only at -O3 with the
pin wheel's flags, on the same 1000 random states: one state at a time, and a batch of 1000. It needs
CMake, a C++ compiler, and Eigen and the URDF headers from PyPI: `pip install cmeel-eigen==3.4.1
cmeel-urdfdom-headers==3.0.0` (the `native-bench` extra).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

from .run import PUMA, ROOT, _seven_dof

TARGETS = {  # the bar, csm / Pinocchio: (one state, batch)
    6: (1.0, 0.5),
    7: (25.0, 10.0),
}


def _prefix() -> Path:
    import cmeel

    prefix = Path(cmeel.__file__).resolve().parents[1] / "cmeel.prefix"
    if not (prefix / "include" / "eigen3").exists():
        raise SystemExit("Eigen is missing: pip install cmeel-eigen==3.4.1 cmeel-urdfdom-headers==3.0.0")
    return prefix


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.native", description=__doc__.splitlines()[0])
    p.add_argument("--rounds", type=int, default=7, help="timing rounds; the median is reported")
    p.add_argument("--json", type=Path, help="write the results as JSON")
    p.add_argument("--work", type=Path, help="keep the build and tables here")
    args = p.parse_args(argv)
    from tablegen import build_table, load_urdf

    work = args.work or Path(tempfile.mkdtemp(prefix="csm-native-bench-"))
    work.mkdir(parents=True, exist_ok=True)
    build = work / "build"
    prefix = _prefix()
    subprocess.run(
        ["cmake", "-S", str(ROOT / "bench" / "native"), "-B", str(build), f"-DPIN_PREFIX={prefix}"],
        check=True,
        capture_output=True,
    )
    res = subprocess.run(["cmake", "--build", str(build), "-j2"], capture_output=True, text=True)
    if res.returncode:
        sys.exit(res.stdout[-3000:] + res.stderr[-3000:])
    robots = {"puma560": PUMA}
    seven = _seven_dof()
    if seven is not None:
        robots["xarm7"] = seven
    results = {}
    for name, urdf in robots.items():
        table = work / f"{name}.csm"
        if not table.exists():
            robot = load_urdf(urdf, allow_nonphysical=True, drives=None)  # the rigid body, as rnea has it
            build_table(robot, table, verify_samples=50, verify_payloads=0)
        out = subprocess.run(
            [str(build / "bench_native"), str(table), str(urdf), str(args.rounds)],
            check=True,
            capture_output=True,
            text=True,
        ).stdout
        rows = [json.loads(line) for line in out.splitlines()]
        results[name] = rows
    head = "| robot | csm call | vs Pinocchio C++ | one state | ratio | batch of 1000, per state | ratio |"
    print(head + " target |")
    print("|---|---|---|---|---|---|---|---|")
    for name, rows in results.items():
        for r in rows:
            if "measure" not in r:
                continue
            mine, theirs = r["measure"].split(" vs ")
            one, batch = r["csm_one_ns"] / r["pin_one_ns"], r["csm_batch_ns"] / r["pin_batch_ns"]
            target = TARGETS.get(r["dof"]) if mine == "torque" else None
            bar = f"<= {target[0]:g} / <= {target[1]:g}" if target else ""
            print(
                f"| {name} | {mine} | {theirs} | {r['csm_one_ns']:.0f} ns vs {r['pin_one_ns']:.0f} ns | "
                f"{one:.2f} | {r['csm_batch_ns']:.0f} ns vs {r['pin_batch_ns']:.0f} ns | {batch:.2f} | "
                f"{bar} |"
            )
        worst = max(r["max_abs_diff"] for r in rows if "measure" in r)
        coefficients = next(r["coefficients"] for r in rows if "coefficients" in r)
        note = f"{coefficients:,} coefficients; largest difference from Pinocchio {worst:.1e}"
        print(f"|   | {note} | | | | | | |")
    if args.json:
        args.json.write_text(json.dumps(results, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
