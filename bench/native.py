"""libcsm against Pinocchio's C++ in one program: `python -m bench.native`.

The PUMA 560 and the xArm7 (7-DOF, from example-robot-data), exact tables. One C++ program (bench/native)
times libcsm's torque, inertia and accel against Pinocchio's rnea, crba and aba, header-only at -O3 with the
pin wheel's flags, on the same 1000 random states: one state at a time, and a batch of 1000. With
``--zenoh S``, also round trips at 1 kHz: the native client to a csm server and to a native echo, and the
Python client to the server, in the same run. Then libcsm's torque with a payload and a gravity vector beside
the same call without, on a PUMA table built with `--payload-link` (bench/native/payload.c). It needs
CMake, a C++ compiler, and Eigen and the URDF headers from PyPI: `pip install cmeel-eigen==3.4.1
cmeel-urdfdom-headers==3.0.0` (the `native-bench` extra).
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from .run import PUMA, ROOT, _port, _server, _seven_dof

TARGETS = {  # what csm / Pinocchio should be at most, by dof: (one state, batch of 1000)
    6: (1.0, 0.5),
    7: (25.0, 10.0),
}
# what the generated kernel / Pinocchio's rnea should be at most, by robot, in thread CPU time (issue 21)
GENERATED_TARGETS = {"puma560": (0.5, 0.1), "ur5": (0.8, 0.2)}


def _ur5() -> Path | None:
    try:
        from importlib import metadata

        dist = metadata.distribution("example-robot-data")
        for f in dist.files:
            if str(f).endswith("/ur5_robot.urdf"):
                return Path(dist.locate_file(f))
    except Exception:
        return None
    return None


def generated_kernel(table: Path, cache: Path) -> dict:
    """The table's generated kernel: compiled on a first open into ``cache`` (emptied first), then reopened.

    Returns the library's path, the first open's and the reopen's seconds, and the interpreter's open for
    comparison; or ``{"fallback": reason}`` for a table beyond the size bound.
    """
    from csm.client import _generated, codegen
    from csm.client.table import open_table

    os.environ["CSM_CACHE_DIR"] = str(cache)
    os.environ["CSM_KERNEL"] = "interpreted"
    t0 = time.perf_counter()
    interp = open_table(table)
    interp_s = time.perf_counter() - t0
    os.environ.pop("CSM_KERNEL")
    count = codegen.estimate(interp._plan)
    if count > _generated.MAX_COEFFICIENTS:
        return {"fallback": open_table(table).evaluator_reason, "coefficients": count}
    if cache.exists():
        for f in cache.iterdir():
            f.unlink()
    _generated._LOADED.clear()
    os.environ["CSM_KERNEL"] = "generated"  # compile before the open returns (unset: in the background)
    t0 = time.perf_counter()
    first = open_table(table)
    first_s = time.perf_counter() - t0
    os.environ.pop("CSM_KERNEL")
    if first.evaluator != "generated":
        return {"fallback": first.evaluator_reason, "coefficients": count}
    _generated._LOADED.clear()  # as a new process would
    t0 = time.perf_counter()
    again = open_table(table)
    reopen_s = time.perf_counter() - t0
    record = json.loads((cache / (again._plan.loaded_kernel.path.stem + ".json")).read_text())
    isa = again._plan.loaded_kernel.lib.csm_gen_isa
    isa.restype = ctypes.c_char_p
    return {
        "isa": isa().decode(),
        "path": str(again._plan.loaded_kernel.path),
        "coefficients": count,
        "source_bytes": record["source_bytes"],
        "library_bytes": again._plan.loaded_kernel.path.stat().st_size,
        "first_open_s": first_s,
        "compile_s": first._plan.loaded_kernel.seconds,
        "reopen_s": reopen_s,
        "load_s": again._plan.loaded_kernel.seconds,
        "interpreter_open_s": interp_s,
    }


def _prefix() -> Path:
    import cmeel

    prefix = Path(cmeel.__file__).resolve().parents[1] / "cmeel.prefix"
    if not (prefix / "include" / "eigen3").exists():
        raise SystemExit("Eigen is missing: pip install cmeel-eigen==3.4.1 cmeel-urdfdom-headers==3.0.0")
    return prefix


_RTT = re.compile(r"round trip p50 (\d+) us, p99 (\d+) us")


def _loop(client_loop: Path, robot: str, endpoint: str, seconds: float) -> dict:
    out = subprocess.run(
        [str(client_loop), robot, endpoint, str(seconds)], check=True, capture_output=True, text=True
    ).stdout
    m = _RTT.search(out)
    return {"p50_us": float(m.group(1)), "p99_us": float(m.group(2))}


def over_zenoh(work: Path, table: Path, seconds: float) -> dict:
    """Round trips at 1 kHz, one PUMA state: the native client to the csm server and to a native echo with
    the same reply size, and the Python client to the csm server, in one run."""
    import numpy as np
    from csm.client import Client

    from tests.native import build

    native = work / "client-build"
    if not (native / "client_loop").exists():
        build(native)
    cargo_dir = os.environ.get("CSM_CARGO_DIR") or str(native / "cargo")
    subprocess.run(
        [
            "cargo",
            "build",
            "--release",
            "--locked",
            "--example",
            "echo",
            "--manifest-path",
            str(ROOT / "client" / "native" / "rust" / "Cargo.toml"),
        ],
        check=True,
        capture_output=True,
        env={**os.environ, "CARGO_TARGET_DIR": cargo_dir},
    )
    res = {}
    proc, ep = _server(table)
    try:
        res["native client, csm server"] = _loop(native / "client_loop", "puma560", ep, seconds)
        with Client("puma560", ep, multicast_scouting=False, timeout=5) as c:
            q = np.zeros(6)
            lat, next_t = [], time.perf_counter()
            while len(lat) < seconds * 1000:
                t0 = time.perf_counter()
                c.torque(q, q, q)
                lat.append(time.perf_counter() - t0)
                next_t += 1e-3
                time.sleep(max(0.0, next_t - time.perf_counter()))
        a = np.array(lat) * 1e6
        res["Python client, csm server"] = {
            "p50_us": float(np.median(a)),
            "p99_us": float(np.percentile(a, 99)),
        }
    finally:
        proc.stop()
    echo_ep = f"tcp/127.0.0.1:{_port()}"
    echo = subprocess.Popen(
        [str(Path(cargo_dir) / "release" / "examples" / "echo"), echo_ep, "echo", "6"],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        echo.stdout.readline()  # ready
        res["native client, native echo"] = _loop(native / "client_loop", "echo", echo_ep, seconds)
    finally:
        echo.stdin.close()
        echo.wait(10)
    share = res["native client, csm server"]["p50_us"] - res["native client, native echo"]["p50_us"]
    print()
    print("| over Zenoh, loopback, 1 kHz, one PUMA state | p50 | p99 |")
    print("|---|---|---|")
    for k, v in res.items():
        print(f"| {k} | {v['p50_us']:.0f} us | {v['p99_us']:.0f} us |")
    print(f"|   | the server's own share (p50, csm server minus echo): {share:.0f} us | |")
    res["server_share_p50_us"] = share
    return res


def _print_generated(results: dict, kernels: dict) -> None:
    """The generated kernel's torque beside libcsm's and rnea's, timed in the same rounds."""
    print()
    print(
        "| rigid torque, thread CPU time (wall) | libcsm | generated | rnea | generated / rnea "
        "| libcsm / rnea | target |"
    )
    print("|---|---|---|---|---|---|---|")
    for name, rows in results.items():
        g = next((r for r in rows if "generated" in r), None) if isinstance(rows, list) else None
        if g is None:
            continue
        target = GENERATED_TARGETS.get(name)
        for what, key, k in (("one state", "one", 0), ("batch of 1000, per state", "batch", 1)):

            def ns(c, g=g, key=key):
                return f"{g[f'{c}_{key}_cpu_ns']:.0f} ns ({g[f'{c}_{key}_wall_ns']:.0f})"

            ratio = g[f"gen_{key}_cpu_ns"] / g[f"pin_{key}_cpu_ns"]
            wall = g[f"gen_{key}_wall_ns"] / g[f"pin_{key}_wall_ns"]
            lib = g[f"csm_{key}_cpu_ns"] / g[f"pin_{key}_cpu_ns"]
            bar = f"<= {target[k]:g}" if target else ""
            print(
                f"| {name}, {what} | {ns('csm')} | {ns('gen')} | {ns('pin')} | {ratio:.2f} ({wall:.2f}) | "
                f"{lib:.2f} | {bar} |"
            )
        diff = f"largest difference from rnea {g['max_abs_diff']:.1e}, from libcsm {g['vs_libcsm']:.1e}"
        print(f"|   | {diff} | | | | | |")
    print()
    print(
        "| generated kernel | coefficients | C source | library | first open (compile) | reopen "
        "| interpreter open | ISA |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for name, k in kernels.items():
        if "fallback" in k:
            print(f"| {name} | {k['coefficients']:,} | falls back: {k['fallback']} | | | | | |")
            continue
        print(
            f"| {name} | {k['coefficients']:,} | {k['source_bytes'] / 1e3:.0f} KB "
            f"| {k['library_bytes'] / 1e3:.0f} KB | {k['first_open_s']:.1f} s | {k['reopen_s'] * 1e3:.0f} ms "
            f"| {k['interpreter_open_s'] * 1e3:.0f} ms | {k['isa']} |"
        )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.native", description=__doc__.splitlines()[0])
    p.add_argument("--rounds", type=int, default=7, help="timing rounds; the median is reported")
    p.add_argument("--json", type=Path, help="write the results as JSON")
    p.add_argument("--robots", nargs="*", help="only these robots (puma560, ur5, xarm7)")
    p.add_argument("--no-payload", action="store_true", help="skip the payload bench")
    p.add_argument("--work", type=Path, help="keep the build and tables here")
    p.add_argument(
        "--zenoh",
        type=float,
        default=0.0,
        metavar="SECONDS",
        help="also round trips over Zenoh for this long each (builds the native client)",
    )
    args = p.parse_args(argv)
    from csm.tablegen import build_table, load_urdf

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
    ur5 = _ur5()
    if ur5 is not None:
        robots["ur5"] = ur5
    seven = _seven_dof()
    if seven is not None:
        robots["xarm7"] = seven
    results = {}
    kernels = {}
    for name, urdf in robots.items():
        if args.robots and name not in args.robots:
            continue
        table = work / f"{name}.csm"
        if not table.exists():
            robot = load_urdf(urdf, allow_nonphysical=True, drives=None)  # timed rigid: no friction either
            build_table(robot, table, verify_samples=50, verify_payloads=0)
        kernels[name] = kernel = generated_kernel(table, work / "kernels" / name)
        command = [str(build / "bench_native"), str(table), str(urdf), str(args.rounds)]
        if "path" in kernel:
            command.append(kernel["path"])
        # libcsm's column is its interpreter: csm_table_open would otherwise load the generated kernel that
        # generated_kernel() just cached, which the generated column times on its own
        env = {**os.environ, "CSM_KERNEL": "interpreted"}
        out = subprocess.run(command, check=True, capture_output=True, text=True, env=env).stdout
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
    results["generated"] = kernels
    _print_generated(results, kernels)
    loaded = work / "puma560_payload.csm"
    if args.no_payload:
        if args.json:
            args.json.write_text(json.dumps(results, indent=1) + "\n")
        return 0
    if not loaded.exists():
        robot = load_urdf(PUMA, allow_nonphysical=True)
        build_table(robot, loaded, verify_samples=50, payload_link="auto", verify_payloads=10)
    out = subprocess.run(
        [str(build / "bench_payload"), str(loaded), str(max(args.rounds, 9))],
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    cases = {r["case"]: r for r in (json.loads(line) for line in out.splitlines())}
    results["payload"] = cases
    print()
    print("| libcsm, PUMA | one state | ratio | batch of 1000, per state | ratio |")
    print("|---|---|---|---|---|")
    for name, r in cases.items():
        base = cases["gravity vector" if "gravity" in name else "no payload"]
        print(
            f"| {name} | {r['one_ns']:.0f} ns | {r['one_ns'] / base['one_ns']:.2f} | "
            f"{r['batch_ns']:.0f} ns | {r['batch_ns'] / base['batch_ns']:.2f} |"
        )
    print("(ratios against the same gravity: the table's, or the wall's [0, 9.81, 0])")
    if args.zenoh > 0:
        results["zenoh"] = over_zenoh(work, work / "puma560.csm", args.zenoh)
    if args.json:
        args.json.write_text(json.dumps(results, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
