"""Side-by-side benchmark of the csm service and evaluator against their baselines, in one run.

    python -m bench [--quick] [--json results.json] [--seconds S]

Every figure is a ratio against a baseline measured in the same run on the same machine:

1. round trip of a one-state torque query to the server (a separate process, loopback TCP) against a
   bare Zenoh echo queryable with the same request and reply sizes (p50, p99);
2. throughput of back-to-back one-state queries against the echo, and states per second in batches;
3. in-process evaluation per state against Pinocchio's ``rnea`` from Python, one at a time and in batches
   of 1000, for exact and grid tables (compiled evaluator, and the numpy reference);
4. recording: round trip with recording on against off, and records lost at a fixed rate;
5. table builds: time and peak memory, for the PUMA 560 and a 7-DOF arm;
6. four concurrent clients: per-client p50 and p99.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
PUMA = ROOT / "data" / "puma560.urdf"


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Proc:
    """A subprocess that prints a line starting with ``ready`` once it serves."""

    def __init__(self, args: list[str]):
        self.p = subprocess.Popen(
            [sys.executable, "-m", *args],
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            text=True,
        )
        for line in self.p.stdout:
            if line.startswith("ready"):
                break
        else:
            raise RuntimeError(f"{args[0]} did not start")

    def stop(self) -> None:
        self.p.send_signal(signal.SIGTERM)
        try:
            self.p.wait(20)
        except subprocess.TimeoutExpired:
            self.p.kill()
            self.p.wait()
        self.p.stdout.close()


# Set by main: "compact" runs every process (this one, the servers, the echo) on Zenoh's compact runtime,
# "zenoh" runs them all on Zenoh's default threads. Both sides of every ratio always run the same one.
ZENOH_RUNTIME = "compact"


def _server(table: Path, record_dir: Path | None = None) -> tuple[Proc, str]:
    """A csm server process on a free loopback port, and its endpoint."""
    ep = f"tcp/127.0.0.1:{_port()}"
    extra = ["--record", str(record_dir)] if record_dir else []
    extra += ["--zenoh-runtime", ZENOH_RUNTIME]
    args = ["server", str(table), "--listen", ep, "--no-multicast-scouting", "--log-level", "WARNING", *extra]
    return Proc(args), ep


def best_of(fn, n: int, reps: int = 7) -> float:
    """The fastest of ``reps`` timings of ``n`` calls of ``fn``, per call [s]."""
    out = []
    for _ in range(reps):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        out.append((time.perf_counter() - t0) / n)
    return min(out)


def _pct(lat: list[float]) -> dict:
    a = np.array(lat) * 1e6
    return {"p50_us": float(np.percentile(a, 50)), "p99_us": float(np.percentile(a, 99)), "n": len(a)}


def _session(endpoint: str):
    import zenoh
    from csm.client.config import zenoh_config

    return zenoh.open(zenoh_config(mode="peer", connect=[endpoint], multicast_scouting=False))


def _client(endpoint: str):
    from csm.client import Client

    return Client("puma560", endpoint, multicast_scouting=False, timeout=5)


def _echo_queries(querier, payload: bytes, count: int) -> list[float]:
    """Latencies [s] of ``count`` back-to-back echo queries."""
    import zenoh

    out = []
    for _ in range(count):
        t0 = time.perf_counter()
        for r in querier.get(payload=payload, encoding=zenoh.Encoding.ZENOH_SERIALIZED):
            r.ok.payload.to_bytes()
            break
        out.append(time.perf_counter() - t0)
    return out


def _csm_queries(client, count: int, batch: int = 1, seed: int = 0) -> list[float]:
    """Latencies [s] of ``count`` back-to-back torque queries of ``batch`` states (1: a vector)."""
    rng = np.random.default_rng(seed)
    shape = (batch, 6) if batch > 1 else (6,)
    q, qd, qdd = (rng.uniform(-1, 1, shape) for _ in range(3))
    out = []
    for _ in range(count):
        t0 = time.perf_counter()
        client.torque(q, qd, qdd)
        out.append(time.perf_counter() - t0)
    return out


def _interleaved(sides: dict, count: int, blocks: int = 20) -> tuple[dict, dict]:
    """Run each side's queries in alternating blocks on open sessions, so that drifts in the machine's
    speed hit every side alike.

    Args:
        sides: name -> ``fn(k, seed)`` that runs ``k`` back-to-back queries and returns their latencies.

    Returns:
        Latencies [s] per side, and back-to-back queries per second per side (wall time of the blocks).
    """
    for fn in sides.values():
        fn(50, 0)  # warm up
    lat: dict = {k: [] for k in sides}
    wall = dict.fromkeys(sides, 0.0)
    block = max(20, count // blocks)
    for i in range(0, count, block):
        for name, fn in sides.items():
            t0 = time.perf_counter()
            lat[name] += fn(block, i)
            wall[name] += time.perf_counter() - t0
    return lat, {k: len(lat[k]) / wall[k] for k in sides}


def round_trip(table: Path, count: int) -> dict:
    """One-state round trips and throughput against the echo, batches, and four concurrent clients."""
    from csm.client import wire

    ep_e = f"tcp/127.0.0.1:{_port()}"
    server, ep_s = _server(table)
    z = np.zeros((1, 6))
    request = wire.encode_torque_request(z, z, z)
    reply_len = len(wire.encode_torque_reply("sha256:" + "0" * 64, np.zeros(6)))
    echo = Proc(["bench.echo", "--listen", ep_e, "--reply-bytes", str(reply_len)])
    try:
        with (
            _client(ep_s) as c,
            _session(ep_e) as s,
            s.declare_querier("bench/echo", timeout=5) as eq,
            c.session.declare_querier("csm/puma560/torque", timeout=5) as bare,
        ):
            while not eq.matching_status.matching:
                time.sleep(0.01)
            rng = np.random.default_rng(0)
            state = wire.encode_torque_request(*(rng.uniform(-1, 1, (1, 6)) for _ in range(3)))
            lat, rate = _interleaved(
                {
                    "csm": lambda k, seed: _csm_queries(c, k, seed=seed),
                    "echo": lambda k, seed: _echo_queries(eq, request, k),
                    # the echo's client loop against the csm server: what the server adds, without the client
                    "server": lambda k, seed: _echo_queries(bare, state, k),
                },
                count,
            )
            result = {
                "csm": _pct(lat["csm"]),
                "echo": _pct(lat["echo"]),
                "server_only": _pct(lat["server"]),
                "request_bytes": len(request),
                "reply_bytes": reply_len,
            }
            result["p50_ratio"] = result["csm"]["p50_us"] / result["echo"]["p50_us"]
            result["p99_ratio"] = result["csm"]["p99_us"] / result["echo"]["p99_us"]
            result["throughput"] = {
                "csm_qps": rate["csm"],
                "echo_qps": rate["echo"],
                "ratio": rate["csm"] / rate["echo"],
            }
            batches = {}
            for b in (1, 10, 100, 1000):
                bl = _csm_queries(c, max(20, count // (10 * b) + 20), batch=b)
                batches[str(b)] = {"states_per_s": b / float(np.mean(bl)), "p50_us": _pct(bl)["p50_us"]}
            result["batches"] = batches
        result["concurrent"] = _concurrent(ep_s, 4, max(200, count // 2))
        return result
    finally:
        server.stop()
        echo.stop()


def _concurrent(endpoint: str, clients: int, count: int) -> list[dict]:
    results: list[dict] = [{} for _ in range(clients)]

    def run(i: int) -> None:
        with _client(endpoint) as c:
            results[i] = _pct(_csm_queries(c, count, seed=i))

    threads = [threading.Thread(target=run, args=(i,)) for i in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return results


def recording(table: Path, count: int, rate_hz: float, seconds: float, pairs: int = 3) -> dict:
    """Round trip with recording on and off, then records lost at a fixed rate.

    Each of ``pairs`` pairs of fresh servers, one recording and one not, takes alternating blocks of queries;
    two server processes differ by a few percent on their own, so the overhead is the median over pairs.
    """
    from csm.client import open_table as ot
    from csm.client import replay

    ratios, lat = [], {"off": [], "on": []}
    with tempfile.TemporaryDirectory() as d:
        for k in range(pairs):
            off, ep_off = _server(table)
            on, ep_on = _server(table, Path(d) / f"on{k}")
            try:
                with _client(ep_off) as c_off, _client(ep_on) as c_on:
                    pair, _ = _interleaved(
                        {
                            "off": lambda n, seed, c=c_off: _csm_queries(c, n, seed=seed),
                            "on": lambda n, seed, c=c_on: _csm_queries(c, n, seed=seed),
                        },
                        max(100, count // pairs),
                    )
            finally:
                off.stop()
                on.stop()
            ratios.append(_pct(pair["on"])["p50_us"] / _pct(pair["off"])["p50_us"])
            lat["off"] += pair["off"]
            lat["on"] += pair["on"]
        rec = Path(d) / "paced"
        server, ep = _server(table, rec)
        sent = 0
        try:
            with _client(ep) as c:
                period = 1.0 / rate_hz
                t_next = time.perf_counter()
                t_end = t_next + seconds
                while time.perf_counter() < t_end:
                    c.torque(np.full(6, 1e-4 * sent), np.zeros(6), np.zeros(6))
                    sent += 1
                    t_next += period
                    delay = t_next - time.perf_counter()
                    if delay > 0:
                        time.sleep(delay)
        finally:
            server.stop()
        report = replay([rec], ot(table))
        recorded = report.compared
    p_off, p_on = _pct(lat["off"])["p50_us"], _pct(lat["on"])["p50_us"]
    return {
        "p50_off_us": p_off,
        "p50_on_us": p_on,
        "pair_ratios": ratios,
        "overhead": float(np.median(ratios)) - 1.0,
        "rate_hz": rate_hz,
        "seconds": seconds,
        "sent": sent,
        "recorded": recorded,
        "lost": sent - recorded,
    }


def in_process(tables: dict[str, tuple[Path, Path, bool]], reps: int) -> dict:
    """Evaluation per state against pin.rnea, one state at a time and in batches of 1000.

    Args:
        tables: name -> (table, its URDF, whether to time the numpy reference too).
    """
    out = {}
    for name, (path, urdf, reference) in tables.items():
        out.update(_in_process_one(name, path, urdf, reference, reps))
    return out


@contextlib.contextmanager
def _kernel(kind: str | None):
    """``CSM_KERNEL`` set to ``kind`` (None: left as it is) while a table opens."""
    saved = os.environ.get("CSM_KERNEL")
    if kind is not None:
        os.environ["CSM_KERNEL"] = kind
    try:
        yield
    finally:
        if saved is None:
            os.environ.pop("CSM_KERNEL", None)
        else:
            os.environ["CSM_KERNEL"] = saved


def _compiled_available() -> bool:
    from csm.client import _compiled

    return _compiled.available()


def _cc() -> bool:
    return bool(shutil.which(os.environ.get("CC", "cc")))


def _in_process_one(name: str, path: Path, urdf: Path, reference: bool, reps: int) -> dict:
    import pinocchio as pin
    from csm.client import open_table

    model = pin.buildModelFromUrdf(str(urdf))
    data = model.createData()
    rng = np.random.default_rng(0)
    lo, hi = model.lowerPositionLimit, model.upperPositionLimit
    q = rng.uniform(lo, hi, (1000, model.nv))  # within the joint limits, which grid tables cover
    qd, qdd = (rng.uniform(-1, 1, (1000, model.nv)) for _ in range(2))

    def one_at_a_time(fn, count: int) -> float:
        t0 = time.perf_counter()
        for i in range(count):
            fn(q[i % 1000], qd[i % 1000], qdd[i % 1000])
        return (time.perf_counter() - t0) / count

    def rnea(a, b, c):
        return pin.rnea(model, data, a, b, c)

    def rnea_batch() -> float:
        return one_at_a_time(rnea, 1000)

    def batch_of(t) -> float:
        t0 = time.perf_counter()
        t.torque(q, qd, qdd)
        return (time.perf_counter() - t0) / 1000

    out = {}
    # The interpreter, then the kernel generated for the table (an exact table's, compiled before it serves:
    # else it switches in the middle of the rounds), then the numpy reference. Each serves as it is asked or
    # the run stops: a row that quietly went missing let the in-process figures go unchecked.
    kinds = [("compiled", "interpreted", None), ("generated", "generated", None), ("numpy", None, False)]
    for evaluator, kernel, compiled in kinds[: 3 if reference else 2]:
        if evaluator != "numpy" and not _compiled_available():
            continue  # the extension was not built: the numpy reference alone
        if evaluator == "generated" and (not _cc() or name.startswith(("grid", "7-DOF"))):
            continue  # no compiler; grid tables have no generated kernel; the 7-DOF's is over its size bound
        with _kernel(kernel):
            t = open_table(path, compiled=compiled)
        if t.evaluator != evaluator:
            raise RuntimeError(f"{name}: the {evaluator} evaluator was asked for, {t.evaluator} serves")
        n_one = max(50, reps // 20) if evaluator == "numpy" else reps
        base_one = one_at_a_time(rnea, reps)
        one = one_at_a_time(t.torque, n_one)
        # Batches alternate with rnea's, and the medians are compared, so that drifts hit both alike.
        pairs = [(rnea_batch(), batch_of(t)) for _ in range(3 if evaluator == "numpy" else 15)]
        base_batch, batch = (float(np.median(x)) for x in zip(*pairs, strict=True))
        out[f"{name}/{evaluator}"] = {
            "max_error_Nm": float(max(t.meta["verification"]["max_abs"])),
            "one_us": one * 1e6,
            "rnea_one_us": base_one * 1e6,
            "one_ratio": one / base_one,
            "batch_us": batch * 1e6,
            "rnea_batch_us": base_batch * 1e6,
            "batch_ratio": batch / base_batch,
        }
    return out


def builds(work: Path, seven_dof: Path | None) -> dict:
    """Build time and peak memory, each in a fresh process."""
    out = {}
    cases = {"puma560 exact": [str(PUMA)]}
    if seven_dof is not None:
        cases["7-DOF exact"] = [str(seven_dof)]
    for name, args in cases.items():
        dst = work / (name.replace(" ", "_") + ".csm")
        code = (
            "import json, resource, sys, time\n"
            "from tablegen import build_table, load_urdf\n"
            "t0 = time.perf_counter()\n"
            f"robot = load_urdf({args[0]!r}, allow_nonphysical=True)\n"
            f"r = build_table(robot, {str(dst)!r}, verify_samples=200)\n"
            "s = time.perf_counter() - t0\n"
            "print(json.dumps({'seconds': s, 'points': r.points, 'bytes': r.nbytes,"
            " 'peak_rss_mb': resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,"
            " 'peak_children_rss_mb': resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024}))\n"
        )
        r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
        row = json.loads(r.stdout.strip().splitlines()[-1])
        row["us_per_point"] = row["seconds"] / row["points"] * 1e6
        out[name] = row
    return out


def _seven_dof() -> Path | None:
    try:
        from importlib import metadata

        dist = metadata.distribution("example-robot-data")
        for f in dist.files:
            if str(f).endswith("/xarm7.urdf"):
                return Path(dist.locate_file(f))
    except Exception:
        return None
    return None


def report(res: dict) -> str:
    rt = res["round_trip"]
    lines = [
        "## csm benchmark",
        "",
        f"Zenoh runtime of every process: {res.get('zenoh_runtime', 'unknown')}",
        "",
        "| measure | csm | baseline | ratio |",
        "|---|---|---|---|",
    ]
    lines.append(
        f"| round trip p50, one state | {rt['csm']['p50_us']:.0f} us | echo {rt['echo']['p50_us']:.0f} us | "
        f"{rt['p50_ratio']:.2f} |"
    )
    lines.append(
        f"| round trip p99, one state | {rt['csm']['p99_us']:.0f} us | echo {rt['echo']['p99_us']:.0f} us | "
        f"{rt['p99_ratio']:.2f} |"
    )
    if "server_only" in rt:
        so, echo = rt["server_only"]["p50_us"], rt["echo"]["p50_us"]
        lines.append(
            f"| round trip p50, the echo client loop to the csm server | {so:.0f} us | echo {echo:.0f} us | "
            f"{so / echo:.2f} |"
        )
    th = rt["throughput"]
    lines.append(
        f"| one-state queries per second | {th['csm_qps']:.0f} | echo {th['echo_qps']:.0f} | "
        f"{th['ratio']:.2f} |"
    )
    for b, v in rt["batches"].items():
        lines.append(f"| states per second, batches of {b} | {v['states_per_s']:.0f} | | |")
    for name, v in res["in_process"].items():
        lines.append(
            f"| in-process {name}, one state (max error {v['max_error_Nm']:.2g} N m) | "
            f"{v['one_us']:.1f} us | rnea {v['rnea_one_us']:.2f} us | {v['one_ratio']:.1f} |"
        )
        lines.append(
            f"| in-process {name}, batch of 1000, per state | {v['batch_us']:.2f} us | "
            f"rnea {v['rnea_batch_us']:.2f} us | {v['batch_ratio']:.2f} |"
        )
    rec = res["recording"]
    lines.append(
        f"| round trip p50, recording on (median of {len(rec.get('pair_ratios', [0]))} server pairs) | "
        f"{rec['p50_on_us']:.0f} us | off {rec['p50_off_us']:.0f} us | {1 + rec['overhead']:.3f} |"
    )
    lines.append(
        f"| records lost at {rec['rate_hz']:.0f} Hz for {rec['seconds']:.0f} s | {rec['lost']} of "
        f"{rec['sent']} | | |"
    )
    for name, b in res["builds"].items():
        lines.append(
            f"| build {name} | {b['seconds']:.2f} s, {b['us_per_point']:.0f} us/point, "
            f"peak {max(b['peak_rss_mb'], b['peak_children_rss_mb']):.0f} MB | | |"
        )
    for i, c in enumerate(rt["concurrent"]):
        lines.append(
            f"| 4 concurrent clients: client {i + 1} p50 / p99 | {c['p50_us']:.0f} / {c['p99_us']:.0f} us"
            " | | |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench", description="csm side-by-side benchmark")
    p.add_argument("--quick", action="store_true", help="a few hundred queries, to check that it runs")
    p.add_argument("--count", type=int, default=5000, help="queries per round-trip measurement")
    p.add_argument("--seconds", type=float, default=60.0, help="duration of the paced recording run")
    p.add_argument("--rate", type=float, default=1000.0, help="rate of the paced recording run [Hz]")
    p.add_argument("--json", type=Path, help="write the results as JSON")
    p.add_argument(
        "--zenoh-runtime",
        choices=("compact", "zenoh"),
        default="compact",
        help="Zenoh threads of every process in the run: one worker (compact, as the server runs by "
        "default) or Zenoh's default",
    )
    args = p.parse_args(argv)
    global ZENOH_RUNTIME
    ZENOH_RUNTIME = args.zenoh_runtime
    if args.zenoh_runtime == "compact":
        from csm.client import use_compact_runtime

        use_compact_runtime()  # this process and, inherited, the echo
    elif os.environ.get("ZENOH_RUNTIME"):
        p.error("--zenoh-runtime zenoh needs ZENOH_RUNTIME unset")
    if args.quick:
        args.count, args.seconds = min(args.count, 300), min(args.seconds, 1.0)
    from csm.tablegen import build_table, load_urdf

    res: dict = {
        "machine": {"cpus": os.cpu_count(), "python": sys.version.split()[0]},
        "zenoh_runtime": os.environ.get("ZENOH_RUNTIME", "zenoh's default"),
    }
    with tempfile.TemporaryDirectory() as d:
        work = Path(d)
        robot = load_urdf(PUMA, allow_nonphysical=True)
        exact, grid, grid32 = work / "exact.csm", work / "grid.csm", work / "grid32.csm"
        build_table(robot, exact, verify_samples=100)
        build_table(robot, grid, mode="grid", verify_samples=100)
        build_table(robot, grid32, mode="grid", dtype="float32", verify_samples=100)
        res["round_trip"] = round_trip(exact, args.count)
        res["recording"] = recording(exact, args.count, args.rate, args.seconds)
        seven = None if args.quick else _seven_dof()
        res["builds"] = builds(work, seven)
        tables = {
            "exact": (exact, PUMA, True),
            "grid": (grid, PUMA, True),
            "grid float32": (grid32, PUMA, True),
        }
        if seven is not None:
            tables["7-DOF exact"] = (work / "7-DOF_exact.csm", seven, False)
        res["in_process"] = in_process(tables, 200 if args.quick else 20000)
    print(report(res))
    if args.json:
        args.json.write_text(json.dumps(res, indent=2))
    return 0
