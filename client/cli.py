"""Command line: ``csm torque|terms|inertia|...|simulate|identify|replay``."""

from __future__ import annotations

import argparse
import json
import math
import sys

import numpy as np

from ._cli import add_version, run
from .errors import CsmError

__all__ = ["main", "run"]


def _floats(values: list[str]) -> list[float]:
    out = []
    for v in values:
        for part in v.replace(",", " ").split():
            try:
                out.append(float(part))
            except ValueError:
                raise argparse.ArgumentTypeError(f"{part!r} is not a number") from None
    return out


def _seconds(text: str) -> float:
    """An argparse type: a finite number of seconds > 0, at most a day."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of seconds") from None
    if not (math.isfinite(value) and 0 < value <= 86_400):
        raise argparse.ArgumentTypeError(f"{text!r}: expected a finite number of seconds > 0, at most 86400")
    return value


def _count(text: str) -> int:
    """An argparse type: a whole number >= 0."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"{text!r}: expected 0 or more")
    return value


def _add_session_args(p: argparse.ArgumentParser, robot_required: bool = True) -> None:
    p.add_argument("-e", "--connect", action="append", help="endpoint to connect to, e.g. tcp/127.0.0.1:7447")
    p.add_argument("-l", "--listen", action="append", help="endpoint to listen on")
    p.add_argument(
        "-m",
        "--mode",
        choices=("peer", "client"),
        help="Zenoh session mode (the --config file's, else peer)",
    )
    p.add_argument("-c", "--config", help="Zenoh json5 configuration file")
    p.add_argument("--no-multicast-scouting", action="store_true", help="disable multicast discovery")
    p.add_argument("--robot", required=robot_required, help="robot name, e.g. puma560")
    p.add_argument(
        "--timeout", type=_seconds, default=2.0, help="seconds to wait for a server and a reply (2)"
    )
    p.add_argument(
        "--checksum",
        help="pin the table: its full sha256:<64 hex> (a prefix is refused); replies from another table "
        "are errors (list: only that table)",
    )
    p.add_argument(
        "--retries", type=_count, default=0, help="resend a query that got no reply this many times (0)"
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
            # What a first reader takes for the rigid body is the full torque: say what it includes.
            print(
                "the rigid body alone"
                if args.rigid
                else "the rigid body, plus the table's rotor inertia and drive friction"
                " (--rigid: without them)"
            )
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


#: ``csm list``'s exit status when it found no server within --timeout.
LIST_NOTHING_FOUND = 3


def cmd_list(args: argparse.Namespace) -> int:
    """List the servers' tokens: 0, 1 for a robot served with several tables, 3 when none was found."""
    from .config import use_compact_runtime
    from .discovery import RobotListing, check_checksum, list_robots, printable

    pinned = None if args.checksum is None else check_checksum(args.checksum)
    use_compact_runtime()
    robots = list_robots(
        args.connect,
        robot=args.robot,
        mode=args.mode,
        config=args.config,
        listen=args.listen,
        multicast_scouting=False if args.no_multicast_scouting else None,
        timeout=args.timeout,
    )
    if robots.ignored:
        # on stderr, so that --json stays the list; every key escaped, the first few only
        shown = ", ".join(printable(k, 100) for k in robots.ignored_keys[:3])
        more = f" and {robots.ignored - 3} more" if robots.ignored > 3 else ""
        print(
            f"warning: ignored {robots.ignored} key(s) under csm/live that are not well-formed csm "
            f"tokens: {shown}{more}",
            file=sys.stderr,
        )
    if pinned is not None:  # that table's servers alone: a client pinned to it takes no other's answers
        robots = [
            RobotListing(r.robot, max(s.dof for s in r.tables[pinned]), {pinned: r.tables[pinned]})
            for r in robots
            if pinned in r.tables
        ]
    if args.json:
        print(json.dumps([r.to_json() for r in robots], indent=2))
    if not robots:
        what = (f" for robot {args.robot!r}" if args.robot else "") + (
            f" with table {pinned}" if pinned else ""
        )
        print(f"no csm server found{what} within {args.timeout:g} s (--timeout)", file=sys.stderr)
        return LIST_NOTHING_FOUND
    for r in robots if not args.json else ():
        for checksum, servers in r.tables.items():
            hosts = ", ".join(f"{s.host} ({s.server[:8]})" for s in servers)
            print(f"{r.robot:<16} {r.dof} joints  {checksum}  {len(servers)} server(s): {hosts}")
        if r.conflict:
            print(
                f"  CONFLICT: {r.robot} is served with {len(r.tables)} tables; a client must pin one "
                "(--checksum) or it refuses to query"
            )
    return 1 if any(r.conflict for r in robots) else 0


def cmd_info(args: argparse.Namespace) -> int:
    with _client(args) as c:
        print(json.dumps(c.info(), indent=2))
    return 0


def _read_csv(path: str) -> tuple[list[str], list[list[str]]]:
    import csv

    try:
        with open(path, newline="") as f:
            rows = list(csv.reader(f))
    except OSError as e:
        raise CsmError(f"cannot read {path!r}: {e.strerror or e}") from None
    if len(rows) < 2:
        raise CsmError(f"{path!r} has no samples: expected a header row, then one row a sample")
    return [h.strip() for h in rows[0]], rows[1:]


def _column_block(path: str, header: list[str], rows: list[list[str]], columns: list[str], expected: str):
    cols = []
    for col in columns:
        if col not in header:
            raise CsmError(f"{path!r} has no column {col!r}; expected {expected}")
        cols.append(header.index(col))
    try:
        return np.array([[float(r[c]) for c in cols] for r in rows])
    except (ValueError, IndexError) as e:
        raise CsmError(f"{path!r}: a value of {columns[0]}... is missing or not a number ({e})") from None


def read_measurements(path: str, names: list[str]) -> dict[str, np.ndarray]:
    """Read a CSV of measured states and torques.

    It has a header with ``q_<joint>``, ``qd_<joint>``, ``qdd_<joint>`` and ``tau_<joint>`` for every joint
    [rad, rad/s, rad/s^2, N m, or the prismatic units], then one row a sample.

    Raises:
        CsmError: the file cannot be read, or a column is missing or not a number.
    """
    header, rows = _read_csv(path)
    expected = f"q_, qd_, qdd_ and tau_ of {names}"
    return {
        kind: _column_block(path, header, rows, [f"{kind}_{n}" for n in names], expected)
        for kind in ("q", "qd", "qdd", "tau")
    }


def read_series(path: str, kinds: tuple[str, ...], names: list[str], optional: tuple[str, ...] = ()) -> dict:
    """Read a time series CSV: a ``t`` column [s], then ``<kind>_<joint>`` columns for every joint.

    Args:
        path: the file.
        kinds: column prefixes that must be there, e.g. ``("tau",)``.
        names: the joints, in table order.
        optional: prefixes read when every joint has one, e.g. ``("qd",)``.

    Returns:
        ``{"t": (m,), kind: (m, n), ...}``.

    Raises:
        CsmError: the file cannot be read, or a column is missing or not a number.
    """
    header, rows = _read_csv(path)
    expected = "t [s], then " + " and ".join(f"{k}_<joint>" for k in kinds) + f" for the joints {names}"
    out = {"t": _column_block(path, header, rows, ["t"], expected)[:, 0]}
    for kind in kinds + tuple(k for k in optional if all(f"{k}_{n}" in header for n in names)):
        out[kind] = _column_block(path, header, rows, [f"{kind}_{n}" for n in names], expected)
    return out


#: The most values a --png plot holds (float64): a longer run is plotted every k-th node.
PLOT_VALUES = 1 << 24


def _simulation_steps(args: argparse.Namespace) -> int:
    """The step count of --duration and --dt, checked against --max-steps before anything is opened."""
    dt, duration = args.dt, args.duration
    if not (math.isfinite(dt) and dt > 0):
        raise CsmError(f"--dt {dt!r}: expected a finite step > 0 [s]")
    if not (math.isfinite(duration) and duration >= 0):
        raise CsmError(f"--duration {duration!r}: expected a finite time >= 0 [s]")
    ratio = duration / dt
    steps = round(ratio) if math.isfinite(ratio) else None
    if steps is None or steps > args.max_steps:
        count = f"{steps:,}" if steps is not None else f"{ratio:g}"
        raise CsmError(
            f"--duration {duration:g} s at --dt {dt:g} s is {count} steps, over --max-steps "
            f"{args.max_steps:,}: shorten the run, take a longer step, or raise --max-steps"
        )
    return steps


def _effort_limits(dyn) -> np.ndarray:
    """The joints' effort limits [N m or N] of a Table or a Client; 0 where none is given."""
    joints = getattr(dyn, "joints", None)
    if joints is None:  # a Client: the server's metadata
        joints = dyn.meta["joints"]
    values = [j.get("effort") if isinstance(j, dict) else getattr(j, "effort", None) for j in joints]
    return np.array([float(v) if isinstance(v, (int, float)) else 0.0 for v in values])


def cmd_simulate(args: argparse.Namespace) -> int:
    import signal
    import threading
    import time

    from .simulation import (
        EffortLimit,
        PDController,
        SimulationError,
        TorqueProfile,
        Trajectory,
        TrajectoryWriter,
        iter_simulation,
        plot_trajectory,
    )

    if bool(args.table) == bool(args.robot):
        raise CsmError("simulate needs exactly one of --table FILE (in process) or --robot NAME (a server)")
    steps = _simulation_steps(args)
    if args.table:
        from .table import open_table

        dyn = open_table(args.table)
        context = None
    else:
        dyn = context = _client(args)
    writer = meta = last = None
    try:
        names = dyn.joint_names
        n = len(names)
        options = _options(args)
        options["rigid"] = args.rigid
        gravity_options = {k: v for k, v in options.items() if k != "rigid"}
        if args.torque_csv and args.track_csv:
            raise CsmError("give one of --torque-csv and --track-csv, not both")
        if args.track_csv:
            ref = read_series(args.track_csv, ("q",), names, optional=("qd",))
            comp = (lambda q: dyn.gravity(q, **gravity_options)) if args.gravity_compensation else None
            controller = PDController.of(
                ref["t"], ref["q"], _floats(args.kp), _floats(args.kd), ref.get("qd"), comp
            )
            how = f"PD tracking {args.track_csv}" + (" with gravity compensation" if comp else "")
        elif args.torque_csv:
            prof = read_series(args.torque_csv, ("tau",), names)
            controller = TorqueProfile.of(prof["t"], prof["tau"])
            how = f"torque profile {args.torque_csv}"
        else:
            controller = TorqueProfile.of([0.0], np.zeros((1, n)))
            how = "zero torque"
        reference = (controller.t, controller.q_ref, controller.qd_ref) if args.track_csv else None
        if args.initial:
            init = read_series_rows(args.initial, names)
            q0, qd0 = init["q"], init.get("qd")
        else:
            # tracking, the run starts where the reference does: from zeros, the PD's first torques are
            # its gains times the distance to the reference (-590 N m on the PUMA's joint_3)
            start = reference is not None and not args.q0
            q0 = np.array(_floats(args.q0)) if args.q0 else reference[1][0] if start else np.zeros(n)
            qd0 = np.array(_floats(args.qd0)) if args.qd0 else reference[2][0] if start else None
        limits = _effort_limits(dyn)
        excesses: list = []

        def exceeded(e) -> None:  # at once, so that a long run says so while it runs
            excesses.append(e)
            print(f"warning: {e.describe(args.saturate, first=True)}", file=sys.stderr)

        controller = EffortLimit(controller, limits, names, saturate=args.saturate, on_exceed=exceeded)
        nodes = iter_simulation(
            dyn, q0, qd0, controller, dt=args.dt, steps=steps, method=args.method, **options
        )
        single = np.ndim(q0) == 1
        batch = 1 if single else len(q0)
        checksum, robot = dyn.checksum, dyn.robot
        meta = {
            "robot": robot,
            "table": checksum,
            "method": args.method,
            "dt_s": repr(args.dt),
            "steps": str(steps),
            "controller": how,
            "rigid": str(args.rigid).lower(),
            "evaluated": "in process" if args.table else "server",
            "saturate": str(args.saturate).lower(),
        }
        start_ns, started = time.time_ns(), time.perf_counter()
        # Nothing grows with the run: nodes go to the MCAP file as they are made, and a plot keeps every
        # k-th node, at most PLOT_VALUES values.
        writer = (
            TrajectoryWriter(args.mcap, robot, None if single else batch, start_ns) if args.mcap else None
        )
        every = max(1, math.ceil((steps + 1) * 4 * batch * n / PLOT_VALUES)) if args.png else 0
        plotted: list = []
        error = None
        # Ctrl-C stops the run at the end of a step, so that every topic of the file ends on the same node
        interrupted: list[int] = []
        previous = None
        if threading.current_thread() is threading.main_thread():
            if signal.getsignal(signal.SIGINT) is signal.default_int_handler:
                previous = signal.signal(signal.SIGINT, lambda sig, frame: interrupted.append(sig))
        try:
            for node in nodes:
                if writer is not None:
                    writer.add(node)
                last = node
                if every and (node.k % every == 0 or node.k == steps):
                    plotted.append(node)
                if interrupted:
                    raise KeyboardInterrupt
        except SimulationError as e:
            error = str(e)
        finally:
            if previous is not None:
                signal.signal(signal.SIGINT, previous)
        elapsed = time.perf_counter() - started
        done = last.k if last is not None else 0
    finally:
        if writer is not None:  # also on Ctrl-C: what ran is a complete file, with its settings
            writer.finish({**meta, "steps_done": str(last.k if last is not None else 0)})
        if context is not None:
            context.close()
    topics = writer.topics if writer is not None else []
    if args.png and plotted:
        fields = ("q", "qd", "qdd", "tau")
        traj = Trajectory(
            np.array([x.t for x in plotted]), *(np.stack([getattr(x, f) for x in plotted]) for f in fields)
        )
        title = f"{robot}: {how}, {args.method}, dt={args.dt:g} s" + (", saturated" if args.saturate else "")
        plot_trajectory(args.png, traj, names, title, reference=reference, limits=limits)
    summary = {
        **meta,
        "steps_done": done,
        "batch": batch,
        "final_q": last.q.tolist() if last is not None else None,
        "wall_s": elapsed,
        "steps_per_s": done / elapsed if elapsed > 0 else None,
        "mcap": args.mcap,
        "topics": topics,
        "png": args.png,
        "error": error,
        "effort_exceeded": [e._asdict() for e in controller.excesses],
    }
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(f"{robot}: {done} of {steps} steps of {args.dt:g} s ({args.method}), {how}")
        rate = f"{done / elapsed:.0f}" if elapsed > 0 else "-"
        print(f"  {rate} steps/s, evaluated {meta['evaluated']}, table {checksum}")
        if last is not None:
            _print_vec("final q", np.atleast_2d(last.q)[0], names, "rad or m")
        for path in filter(None, (args.mcap, args.png)):
            print(f"  wrote {path}")
        for e in controller.excesses:
            print(f"  past an effort limit: {e.describe(args.saturate)}")
        if error:
            print(f"FAIL: {error}")
    return 1 if error else 0


def read_series_rows(path: str, names: list[str]) -> dict[str, np.ndarray]:
    """Initial states from a CSV: ``q_<joint>`` and optionally ``qd_<joint>`` columns, a row each."""
    header, rows = _read_csv(path)
    expected = f"q_<joint> (and qd_<joint>) for the joints {names}"
    out = {"q": _column_block(path, header, rows, [f"q_{n}" for n in names], expected)}
    if all(f"qd_{n}" in header for n in names):
        out["qd"] = _column_block(path, header, rows, [f"qd_{n}" for n in names], expected)
    return out


def read_measurement_log(path: str, n: int, topics: list[str] | None = None) -> dict[str, np.ndarray]:
    """Read measured states and torques from an MCAP file of JSON messages.

    Every message (on ``topics``, default all) with ``q``, ``qd``, ``qdd`` and ``tau`` as flat arrays of n
    numbers is one sample, e.g. what ``csm simulate --mcap`` writes, or a robot's own log in
    that shape.

    Raises:
        CsmError: the file cannot be read, or holds no such message.
    """
    import json as _json

    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    rows: dict[str, list] = {k: [] for k in ("q", "qd", "qdd", "tau")}
    try:
        with open(path, "rb") as f:
            for _, _, message in make_reader(f).iter_messages(topics=topics):
                try:
                    doc = _json.loads(message.data)
                    values = [np.asarray(doc[k], dtype=np.float64) for k in rows]
                except (ValueError, KeyError, TypeError, UnicodeDecodeError):
                    continue  # not a measurement message
                if all(v.shape == (n,) for v in values):
                    for k, v in zip(rows, values, strict=True):
                        rows[k].append(v)
    except (OSError, McapError, EOFError) as e:
        raise CsmError(f"cannot read {path!r}: {e}") from None
    if not rows["q"]:
        raise CsmError(
            f"{path!r} has no message with q, qd, qdd and tau of {n} values each"
            + (f" on {topics}" if topics else "")
        )
    return {k: np.stack(v) for k, v in rows.items()}


def cmd_identify(args: argparse.Namespace) -> int:
    from .table import open_table

    table = open_table(args.table)
    if args.data.endswith(".mcap"):
        data = read_measurement_log(args.data, table.dof, args.topic)
    else:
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
    p = argparse.ArgumentParser(prog="csm", description="Query csm servers and replay recordings.")
    add_version(p)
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
    ls = sub.add_parser(
        "list",
        help="every robot served on the network, its tables and servers",
        description="Every robot served on the network, its tables and servers, from the servers' tokens. "
        "It waits up to --timeout for a first server, as a query does. Exit status: 0; 1 when a robot is "
        f"served with more than one table; 2 on an error; {LIST_NOTHING_FOUND} when no server was found.",
    )
    _add_session_args(ls, robot_required=False)
    ls.add_argument("--json", action="store_true")
    ls.set_defaults(func=cmd_list)
    i = sub.add_parser("info", help="the server's metadata for a robot")
    _add_session_args(i)
    i.set_defaults(func=cmd_info)
    d = sub.add_parser(
        "identify", help="the payload that explains measured torques (CSV or MCAP), by least squares"
    )
    d.add_argument(
        "data",
        help="CSV with q_<joint>, qd_<joint>, qdd_<joint>, tau_<joint> columns, or an MCAP file of JSON "
        "messages with q, qd, qdd and tau arrays (e.g. from simulate --mcap)",
    )
    d.add_argument("--topic", action="append", help="MCAP: read only this topic (repeatable)")
    d.add_argument("--table", required=True, help="a table built with tablegen build --payload-link")
    d.add_argument("--gravity", nargs=3, help="gravity vector during the measurement [m/s^2] (the table's)")
    d.add_argument("--json", action="store_true")
    d.set_defaults(func=cmd_identify)
    s = sub.add_parser(
        "simulate", help="integrate forward dynamics under a torque profile or a PD controller"
    )
    s.add_argument("--table", help="table file: simulate in process (or --robot NAME: against a server)")
    _add_session_args(s, robot_required=False)
    s.add_argument("--duration", type=float, default=1.0, help="simulated time [s] (1)")
    s.add_argument("--dt", type=float, default=0.001, help="fixed step [s] (0.001)")
    s.add_argument(
        "--max-steps",
        type=_count,
        default=1_000_000,
        help="refuse a run of more steps than this, --duration / --dt (1000000)",
    )
    s.add_argument("--method", choices=("rk4", "euler"), default="rk4", help="integrator (rk4)")
    s.add_argument(
        "--q0",
        nargs="+",
        help="initial joint positions [rad or m] (default: the reference's first row with --track-csv, "
        "else 0)",
    )
    s.add_argument(
        "--qd0",
        nargs="+",
        help="initial joint velocities [rad/s or m/s] (default: the reference's first with --track-csv, "
        "else 0)",
    )
    s.add_argument(
        "--initial", help="CSV of initial states, q_<joint> (and qd_<joint>) columns, one row each: a batch"
    )
    s.add_argument("--torque-csv", help="CSV: t [s], tau_<joint> [N m]; linear between rows")
    s.add_argument("--track-csv", help="CSV: t [s], q_<joint> (and qd_<joint>): a PD controller tracks it")
    s.add_argument("--kp", nargs="+", default=["100"], help="PD position gain(s) [N m/rad] (100)")
    s.add_argument("--kd", nargs="+", default=["20"], help="PD velocity gain(s) [N m s/rad] (20)")
    s.add_argument("--gravity-compensation", action="store_true", help="PD: add the table's G(q)")
    s.add_argument(
        "--saturate",
        action="store_true",
        help="clip the commanded torques at the joints' effort limits (a torque past one is warned of, "
        "saturated or not)",
    )
    s.add_argument("--rigid", action="store_true", help="the rigid body alone: no rotor inertia, no friction")
    _add_payload_args(s)
    s.add_argument("--mcap", help="write the trajectory here (Foxglove plots /csm/<robot>/simulation)")
    s.add_argument("--png", help="write a plot of q, qd and tau per joint here (needs matplotlib)")
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=cmd_simulate)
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
