"""Command line: ``python -m client torque|terms|info|replay``."""

from __future__ import annotations

import argparse
import json

import numpy as np

from ._cli import run
from .errors import CsmError

__all__ = ["main"]


def _floats(values: list[str]) -> list[float]:
    out = []
    for v in values:
        for part in v.replace(",", " ").split():
            try:
                out.append(float(part))
            except ValueError:
                raise argparse.ArgumentTypeError(f"{part!r} is not a number") from None
    return out


def _add_session_args(p: argparse.ArgumentParser, robot_required: bool = True) -> None:
    p.add_argument("-e", "--connect", action="append", help="endpoint to connect to, e.g. tcp/127.0.0.1:7447")
    p.add_argument("-l", "--listen", action="append", help="endpoint to listen on")
    p.add_argument(
        "-m", "--mode", choices=("peer", "client"), default="peer", help="Zenoh session mode (peer)"
    )
    p.add_argument("-c", "--config", help="Zenoh json5 configuration file")
    p.add_argument("--no-multicast-scouting", action="store_true", help="disable multicast discovery")
    p.add_argument("--robot", required=robot_required, help="robot name, e.g. puma560")
    p.add_argument("--timeout", type=float, default=2.0, help="seconds to wait for a server and a reply (2)")
    p.add_argument("--checksum", help="pin the table checksum; replies from another table are errors")
    p.add_argument(
        "--retries", type=int, default=0, help="resend a query that got no reply this many times (0)"
    )


def _add_payload_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--payload-mass", type=float, help="payload mass [kg], fixed to the table's payload link")
    p.add_argument("--payload-com", nargs=3, help="payload centre of mass [m], in the payload link's frame")
    p.add_argument(
        "--payload-inertia",
        nargs=6,
        help="payload inertia about its centre of mass [kg m^2]: Ixx Ixy Ixz Iyy Iyz Izz",
    )
    p.add_argument(
        "--gravity", nargs=3, help="gravity vector in the base frame [m/s^2] (default: the table's)"
    )


def _options(args: argparse.Namespace) -> dict:
    from .payload import Payload

    out = {}
    if args.payload_mass is not None:
        com = _floats(args.payload_com) if args.payload_com else [0.0] * 3
        inertia = _floats(args.payload_inertia) if args.payload_inertia else [0.0] * 6
        out["payload"] = Payload(args.payload_mass, com, inertia)
    elif args.payload_com or args.payload_inertia:
        raise CsmError("--payload-com and --payload-inertia need --payload-mass")
    if args.gravity:
        out["gravity"] = _floats(args.gravity)
    return out


def _client(args: argparse.Namespace):
    from .client import Client
    from .config import use_compact_runtime

    use_compact_runtime()
    return Client(
        args.robot,
        args.connect,
        mode=args.mode,
        config=args.config,
        listen=args.listen,
        multicast_scouting=False if args.no_multicast_scouting else None,
        timeout=args.timeout,
        checksum=args.checksum,
        retries=args.retries,
    )


def _print_vec(label: str, v: np.ndarray, names: list[str], unit: str) -> None:
    print(f"{label} [{unit}]:")
    for n, x in zip(names, v, strict=True):
        print(f"  {n:<16} {x: .9g}")


def cmd_torque(args: argparse.Namespace) -> int:
    with _client(args) as c:
        q = np.array(_floats(args.q))
        qd = np.array(_floats(args.qd)) if args.qd else np.zeros_like(q)
        qdd = np.array(_floats(args.qdd)) if args.qdd else np.zeros_like(q)
        tau = c.torque(q, qd, qdd, rigid=args.rigid, **_options(args))
        if args.json:
            print(json.dumps({"robot": c.robot, "tau": tau.tolist(), "checksum": c.checksum}))
        else:
            _print_vec("tau", tau, c.joint_names, "N m")
            print(f"table {c.checksum}")
    return 0


def cmd_terms(args: argparse.Namespace) -> int:
    with _client(args) as c:
        t = c.terms(np.array(_floats(args.q)), **_options(args))
        if args.json:
            print(
                json.dumps(
                    {
                        "robot": c.robot,
                        "G": t.G.tolist(),
                        "J": t.J.tolist(),
                        "C": t.C.tolist(),
                        "checksum": c.checksum,
                    }
                )
            )
        else:
            np.set_printoptions(precision=6, suppress=True, linewidth=120)
            _print_vec("G", t.G, c.joint_names, "N m")
            print(f"J [kg m^2]:\n{t.J}")
            for i, name in enumerate(c.joint_names):
                print(f"C_{i + 1} ({name}) [kg m^2]:\n{t.C[i]}")
            print(f"table {c.checksum}")
    return 0


# command -> (the arrays it takes, the reply's name, its unit)
_QUANTITIES = {
    "inertia": (("q",), "J", "kg m^2"),
    "gravity": (("q",), "G", "N m"),
    "coriolis": (("q", "qd"), "h", "N m"),
    "friction": (("qd",), "friction", "N m"),
    "accel": (("q", "qd", "tau"), "qdd", "rad/s^2"),
}


def cmd_quantity(args: argparse.Namespace) -> int:
    fields, name, unit = _QUANTITIES[args.command]
    with _client(args) as c:
        arrays = {f: np.array(_floats(getattr(args, f))) for f in fields}
        options = _options(args) if args.command != "friction" else {}
        if args.command in ("inertia", "coriolis"):  # neither depends on gravity
            options.pop("gravity", None)
        extra = {"rigid": args.rigid} if args.command == "accel" else {}
        value = getattr(c, args.command)(*arrays.values(), **options, **extra)
        if args.json:
            print(json.dumps({"robot": c.robot, name: value.tolist(), "checksum": c.checksum}))
        elif value.ndim == 2:
            np.set_printoptions(precision=6, suppress=True, linewidth=120)
            print(f"{name} [{unit}]:\n{value}")
            print(f"table {c.checksum}")
        else:
            _print_vec(name, value, c.joint_names, unit)
            print(f"table {c.checksum}")
    return 0


def cmd_info(args: argparse.Namespace) -> int:
    with _client(args) as c:
        print(json.dumps(c.info(), indent=2))
    return 0


def read_measurements(path: str, names: list[str]) -> dict[str, np.ndarray]:
    """Read a CSV of measured states and torques.

    It has a header with ``q_<joint>``, ``qd_<joint>``, ``qdd_<joint>`` and ``tau_<joint>`` for every joint
    [rad, rad/s, rad/s^2, N m, or the prismatic units], then one row a sample.

    Raises:
        CsmError: the file cannot be read, or a column is missing or not a number.
    """
    import csv

    try:
        with open(path, newline="") as f:
            rows = list(csv.reader(f))
    except OSError as e:
        raise CsmError(f"cannot read {path!r}: {e.strerror or e}") from None
    if len(rows) < 2:
        raise CsmError(f"{path!r} has no samples: expected a header row, then one row a sample")
    header = [h.strip() for h in rows[0]]
    out = {}
    for kind in ("q", "qd", "qdd", "tau"):
        cols = []
        for name in names:
            col = f"{kind}_{name}"
            if col not in header:
                raise CsmError(f"{path!r} has no column {col!r}; expected q_, qd_, qdd_ and tau_ of {names}")
            cols.append(header.index(col))
        try:
            out[kind] = np.array([[float(r[c]) for c in cols] for r in rows[1:]])
        except (ValueError, IndexError) as e:
            raise CsmError(f"{path!r}: a {kind} value is missing or not a number ({e})") from None
    return out


def cmd_identify(args: argparse.Namespace) -> int:
    from .table import open_table

    table = open_table(args.table)
    data = read_measurements(args.data, [j.name for j in table.joints])
    gravity = _floats(args.gravity) if args.gravity else None
    est = table.identify_payload(data["q"], data["qd"], data["qdd"], data["tau"], gravity=gravity)
    doc = {
        "payload": est.payload.to_json() if est.payload else None,
        "parameters": est.parameters.tolist(),
        "residual_rms": est.residual_rms,
        "rank": est.rank,
        "condition": est.condition,
        "problem": est.problem,
        "samples": len(data["q"]),
        "link": table.payload_link["link"],
    }
    if args.json:
        print(json.dumps(doc, indent=2))
    else:
        print(f"{len(data['q'])} samples, payload link {doc['link']}")
        if est.payload:
            p = est.payload
            print(f"  mass {p.mass:.6g} kg")
            print(f"  centre of mass {p.com.round(6).tolist()} m, in the frame of {doc['link']}")
            print(f"  inertia about it (Ixx Ixy Ixz Iyy Iyz Izz) {p.inertia.round(6).tolist()} kg m^2")
        else:
            print(f"  not a physical body: {est.problem}")
        print(
            f"  residual rms {est.residual_rms:.3g} N m, regressor rank {est.rank} of 10, "
            f"condition {est.condition:.3g}"
        )
    return 0 if est.payload is not None and est.rank == 10 else 1


def cmd_replay(args: argparse.Namespace) -> int:
    from .replay import replay
    from .table import open_table

    if bool(args.table) == bool(args.connect):
        raise CsmError("replay needs exactly one of --table FILE or --connect ENDPOINT")
    if args.table:
        evaluator = open_table(args.table)
        report = replay(args.logs, evaluator, robot=args.robot)
    else:
        if not args.robot:
            raise CsmError("replay against a live server needs --robot")
        with _client(args) as evaluator:
            report = replay(args.logs, evaluator, robot=args.robot)
    ok = report.ok(args.tolerance)
    if args.json:
        print(json.dumps({**report.to_json(), "tolerance": args.tolerance, "ok": ok}, indent=2))
        return 0 if ok else 1
    for f in report.files:
        state = f"TRUNCATED ({f.detail}); read what was complete" if f.truncated else "complete"
        print(f"{f.path}: {f.records} records, {state}")
        for d in (*f.damaged, *f.bad_records):
            print(f"  DAMAGED: {d}; read on past it")
    print(f"compared {report.compared} queries against {evaluator.checksum}")
    print(f"  max deviation {report.max_deviation:.3e}" + (f" at {report.worst}" if report.worst else ""))
    print(
        f"  recorded errors reproduced {report.errors_reproduced}, differing {report.errors_differ}, "
        f"skipped {report.skipped}, from another table {report.other_table}"
    )
    if report.truncated:
        print(f"  {len(report.truncated)} truncated file(s)")
    if report.nonfinite:
        print(f"  {report.nonfinite} comparison(s) with NaN or infinite values")
    if ok:
        print("OK")
    elif report.compared + report.errors_reproduced == 0:
        print("FAIL: no recorded query was compared")
    else:
        print(f"FAIL: deviation over {args.tolerance:g}, non-finite values, damaged records or errors differ")
    return 0 if ok else 1


def parser() -> argparse.ArgumentParser:
    """The argument parser."""
    p = argparse.ArgumentParser(
        prog="python -m client", description="Query csm servers and replay recordings."
    )
    sub = p.add_subparsers(dest="command", required=True)
    t = sub.add_parser("torque", help="inverse dynamics tau(q, qd, qdd)")
    _add_session_args(t)
    t.add_argument("--q", nargs="+", required=True, help="joint positions [rad or m]")
    t.add_argument("--qd", nargs="+", help="joint velocities [rad/s or m/s] (default 0)")
    t.add_argument("--qdd", nargs="+", help="joint accelerations [rad/s^2 or m/s^2] (default 0)")
    t.add_argument(
        "--rigid", action="store_true", help="rigid-body torque only (no rotor inertia, no friction)"
    )
    t.add_argument("--json", action="store_true", help="machine-readable output")
    _add_payload_args(t)
    t.set_defaults(func=cmd_torque)
    m = sub.add_parser("terms", help="G, J and C at q")
    _add_session_args(m)
    m.add_argument("--q", nargs="+", required=True, help="joint positions [rad or m]")
    m.add_argument("--json", action="store_true")
    _add_payload_args(m)
    m.set_defaults(func=cmd_terms)
    helps = {
        "inertia": "the mass matrix J(q)",
        "gravity": "the gravity torque G(q)",
        "coriolis": "the velocity torque h(q, qd)",
        "friction": "the drives' friction torque at qd",
        "accel": "forward dynamics qdd(q, qd, tau)",
    }
    for command, (fields, _, _) in _QUANTITIES.items():
        x = sub.add_parser(command, help=helps[command])
        _add_session_args(x)
        for f in fields:
            x.add_argument(f"--{f}", nargs="+", required=True, help=f"{f} per joint")
        if command == "accel":
            x.add_argument(
                "--rigid", action="store_true", help="the rigid body alone: no rotor inertia, no friction"
            )
        x.add_argument("--json", action="store_true")
        if command != "friction":
            _add_payload_args(x)
        x.set_defaults(func=cmd_quantity)
    i = sub.add_parser("info", help="the server's metadata for a robot")
    _add_session_args(i)
    i.set_defaults(func=cmd_info)
    d = sub.add_parser("identify", help="the payload that explains measured torques (CSV), by least squares")
    d.add_argument("data", help="CSV with q_<joint>, qd_<joint>, qdd_<joint>, tau_<joint> columns")
    d.add_argument("--table", required=True, help="a table built with tablegen build --payload-link")
    d.add_argument("--gravity", nargs=3, help="gravity vector during the measurement [m/s^2] (the table's)")
    d.add_argument("--json", action="store_true")
    d.set_defaults(func=cmd_identify)
    r = sub.add_parser("replay", help="re-evaluate recorded queries against a table or a live server")
    r.add_argument("logs", nargs="+", help="MCAP files or directories")
    r.add_argument("--table", help="table file to evaluate against (offline)")
    _add_session_args(r, robot_required=False)
    r.add_argument("--tolerance", type=float, default=1e-9, help="largest accepted deviation (1e-9)")
    r.add_argument("--json", action="store_true")
    r.set_defaults(func=cmd_replay)
    return p


def main(argv: list[str] | None = None) -> int:
    """Run the command line; returns the exit status."""
    return run(parser(), argv, (CsmError,))
