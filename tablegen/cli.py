"""Command line: ``csm-tablegen build|verify|report|plan|info``."""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path

from csm.client._cli import add_version
from csm.client.cli import run
from csm.client.errors import CsmError
from csm.client.table import open_table

from .errors import TablegenError

__all__ = ["main"]


def _fmt_bytes(n: int) -> str:
    for unit in ("B", "KB", "MB", "GB"):
        if n < 1000 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000
    raise AssertionError


def _print_verification(v: dict, joints: list[dict]) -> None:
    print(f"verification: {v['samples']} random states (seed {v['seed']}, |qdd| <= {v['qdd_max']:g})")
    print(f"  {'joint':<16} {'max |err|':>12} {'median |err|':>13} {'max/effort':>11} {'tolerance':>11}")
    for j, mx, md, rel, tol in zip(
        joints, v["max_abs"], v["median_abs"], v["relative"], v["tolerance"], strict=True
    ):
        print(f"  {j['name']:<16} {mx:12.3e} {md:13.3e} {rel:11.3e} {tol:11.3e}")
    print(f"  max error {max(v['max_abs']):.3e} N m: {'within' if v['ok'] else 'OVER'} tolerance")


def _axes_text(axes: list[dict]) -> str:
    if not axes:
        return "constant"

    def one(a: dict) -> str:
        kind = " periodic" if a["periodic"] else f", {a.get('extrapolate', 'error')} outside"
        return f"{a['name']}[{a['rule']} {a['points']}{kind}]"

    return ", ".join(one(a) for a in axes)


#: build options recorded in a table's header (dest -> flag), when they differ from their defaults. The others
#: (``-o``, ``--workers``, ``--no-progress``) change where and how fast a table is made, not what it holds,
#: and a recorded path or core count would make identical builds differ in their checksum.
RECORDED_OPTIONS = {
    "name": "--name",
    "mode": "--mode",
    "points": "--points",
    "tolerance": "--tolerance",
    "extrapolate": "--extrapolate",
    "dtype": "--dtype",
    "verify_samples": "--verify-samples",
    "seed": "--seed",
    "payload_link": "--payload-link",
    "verify_payloads": "--verify-payloads",
    "gravity_basis": "--gravity-basis",
    "representation": "--representation",
    "allow_nonphysical": "--allow-nonphysical",
    "lock": "--lock",
    "drives": "--drives",
    "no_drives": "--no-drives",
}
#: build options that are deliberately not recorded.
UNRECORDED_OPTIONS = ("urdf", "output", "workers", "no_progress")


def recorded_command(args: argparse.Namespace) -> str:
    """The build's command line as the header records it: files by name only, and no output or worker count.

    Args:
        args: the parsed ``build`` arguments.

    Returns:
        A command such as ``csm-tablegen build puma560.urdf --payload-link``.
    """
    defaults = parser().parse_args(["build", "robot.urdf", "-o", "table.csm"])
    words = ["csm-tablegen", "build", Path(args.urdf).name]
    for dest, flag in RECORDED_OPTIONS.items():
        value = getattr(args, dest)
        if value == getattr(defaults, dest):
            continue
        if dest == "lock":
            words += [w for v in value for w in (flag, v)]
        elif value is True:
            words.append(flag)
        elif dest == "gravity_basis":
            words.append(flag if value else "--no-gravity-basis")
        elif dest == "payload_link" and value == "auto":
            words.append(flag)
        else:
            words += [flag, Path(value).name if dest == "drives" else str(value)]
    return " ".join(shlex.quote(w) for w in words)


def _representation(name: str) -> str:
    if name == "lagrangian":
        return "lagrangian (velocity terms from J's coefficients: Jdot qd - 1/2 grad(qd^T J qd); no C stored)"
    return "stored (the C_i held as terms)"


def cmd_build(args: argparse.Namespace) -> int:
    from .build import build_table
    from .model import load_urdf

    robot = load_urdf(
        args.urdf,
        args.name,
        drives=_drives_arg(args),
        lock=_locks(args.lock),
        allow_nonphysical=args.allow_nonphysical,
    )
    rep = build_table(
        robot,
        args.output,
        mode=args.mode,
        points=args.points,
        workers=args.workers,
        tolerance=args.tolerance,
        extrapolate=args.extrapolate,
        dtype=args.dtype,
        verify_samples=args.verify_samples,
        seed=args.seed,
        progress=not args.no_progress,
        command=recorded_command(args),
        payload_link=args.payload_link,
        verify_payloads=args.verify_payloads,
        gravity_basis=args.gravity_basis,
        representation=args.representation,
    )
    t = open_table(rep.path)
    print(f"wrote {rep.path} for {robot.name!r} ({robot.dof} joints, {args.mode} mode)")
    if rep.singular:
        q = ", ".join(f"{x:.4g}" for x in rep.singular["q"])
        print(
            f"warning: the mass matrix is singular (smallest eigenvalue {rep.singular['min_eigenvalue']:.3g})"
            f" at q = [{q}]: torques are exact, but no forward dynamics exists there (a massless link at the "
            "tip?)",
            file=sys.stderr,
        )
    for text in robot.nonphysical:
        print(f"warning: built with --allow-nonphysical: {text}", file=sys.stderr)
    print(f"  axes: {', '.join(rep.axes) or 'none'} ({rep.groups} term groups)")
    if robot.drive_source:
        print(f"  drives: {robot.drive_source['file']}")
    if robot.locked:
        print(f"  locked: {', '.join(f'{k}={v:g}' for k, v in robot.locked.items())}")
    print(f"  representation: {_representation(t.representation)}")
    print(f"  points sampled: {rep.points}")
    print(f"  size: {_fmt_bytes(rep.nbytes)} of data")
    print(f"  build time: {rep.seconds:.2f} s")
    print(f"  checksum: {rep.checksum}")
    _print_verification(t.meta["verification"], t.meta["joints"])
    return 0


def cmd_verify(args: argparse.Namespace) -> int:
    from .verify import verify_table

    table = open_table(args.table)
    robot = _robot_of(table, args)
    if robot.source_sha256 != table.meta["source"]["urdf_sha256"]:
        print(f"note: {args.urdf} is not the URDF the table was built from (sha256 differs)", file=sys.stderr)
    if args.payloads:
        from .verify import verify_payloads

        res = verify_payloads(table, robot, samples=args.payloads, seed=args.seed, qdd_max=args.qdd_max)
    else:
        res = verify_table(
            table, robot, samples=args.samples, seed=args.seed, qdd_max=args.qdd_max, rigid=args.rigid
        )
    if args.json:
        print(json.dumps(res.to_json(), indent=2))
    else:
        print(f"{table.path}: {table.robot}, {table.checksum}")
        if args.payloads:
            what = "a random payload and" if table.payload_link else "no payload (no payload link),"
            print(f"each state with {what} a random gravity vector")
        _print_verification(res.to_json(), table.meta["joints"])
    return 0 if res.ok else 1


def cmd_plan(args: argparse.Namespace) -> int:
    import numpy as np
    from csm.client.tablefile import PLAN_TENSOR, write_table

    table = open_table(args.table)
    plan = table.compiled_plan()
    if plan is None:
        raise TablegenError(
            f"{args.table}: a {table.meta.get('mode', 'grid')} table has multilinear terms, which have no "
            "compiled plan; only exact tables do"
        )
    meta = {k: v for k, v in table.meta.items() if k != "checksum"}
    old = meta.get("version")
    meta["version"] = max(old, 3)  # the plan's version; a version 2 table's payload terms stay readable
    tensors = {g.tensor: np.array(g.values) for g in table.all_groups}
    tensors[PLAN_TENSOR] = plan
    out = args.output or args.table
    checksum = write_table(out, meta, tensors)
    print(f"{out}: format version {old} -> {meta['version']}, plan {_fmt_bytes(len(plan))}, {checksum}")
    return 0


def cmd_codegen(args: argparse.Namespace) -> int:
    import os

    from csm.client import codegen

    if args.cache:
        return _codegen_cache(args)
    os.environ["CSM_KERNEL"] = "interpreted"  # the table's plan is all this needs: nothing is compiled here
    table = open_table(args.table)
    if table._plan is None:
        raise TablegenError(f"{args.table}: no plan to generate from ({table.evaluator_reason})")
    if not args.output:
        raise TablegenError("codegen needs -o DIR (or --cache)")
    prefix = args.prefix or "csm_" + codegen.c_identifier(table.robot).lower()
    try:
        source = codegen.generate(table._plan, prefix, include=f"{prefix}.h")
    except (codegen.Unsupported, ValueError) as e:
        raise TablegenError(f"{args.table}: {e}") from None
    out = Path(args.output)
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{prefix}.h").write_text(codegen.header(table._plan, prefix))
    (out / f"{prefix}.c").write_text(source)
    print(
        f"{out / (prefix + '.c')}: {_fmt_bytes(len(source))} of C99 for {table.robot} "
        f"({codegen.estimate(table._plan):,} coefficients), {out / (prefix + '.h')}: its functions"
    )
    return 0


def _codegen_cache(args: argparse.Namespace) -> int:
    """Compile the table's kernel into this user's cache (as a first open does), for libcsm to load."""
    import os

    from csm.client import _generated

    os.environ["CSM_KERNEL"] = "generated"  # compile now, whatever the size bound, and wait for it
    table = open_table(args.table)
    if table.evaluator != "generated":
        raise TablegenError(f"{args.table}: {table.evaluator_reason}")
    record = _generated.publish(table, table._plan.loaded_kernel)
    if record is None:
        raise TablegenError(
            f"{args.table}: the kernel is cached for Python, but the table's stored plan is not the plan it "
            "was generated from, so libcsm uses its interpreter (rebuild the table's plan with tablegen plan)"
        )
    print(f"{args.table}: {table.evaluator_reason}; libcsm finds it through {record}")
    return 0


def cmd_info(args: argparse.Namespace) -> int:
    table = open_table(args.table, verify_checksum=not args.no_checksum)
    m = table.meta
    if args.json:
        print(json.dumps(table.info(), indent=2))
        return 0
    print(f"{table.path}")
    print(
        f"  robot: {m['robot']}  ({m['dof']} joints, {m['mode']} mode, format {m['format']} v{m['version']})"
    )
    print(f"  checksum: {m['checksum']}" + ("" if args.no_checksum else " (verified)"))
    print(f"  data: {_fmt_bytes(table.nbytes)}, {m['dtype']}, {len(table.all_groups)} term groups")
    if table.plan_nbytes:
        print(f"  compiled plan: {_fmt_bytes(table.plan_nbytes)}, evaluated in Python and by libcsm")
    else:
        print("  compiled plan: none (libcsm needs one: tablegen plan adds it to an exact table)")
    why = "format version 1" if m.get("version") == 1 else "built without --gravity-basis"
    print(f"  gravity basis: {'yes, any gravity vector' if table.gravity_basis else f'no ({why})'}")
    print(f"  representation: {_representation(table.representation)}")
    if table.payload_link:
        pl = table.payload_link
        print(
            f"  payload link: {pl['link']} (on joint {pl['joint_name']}); a payload is given in the frame of "
            f"link {pl['link']}: its centre of mass [m] and inertia about it [kg m^2] in that link's axes"
        )
        if table.kinematics:
            kin = sum(g.values.nbytes for g in table.kinematics)
            print(
                f"  payload terms: the {pl['motion']} joint's frame (axis {pl['axis']}), "
                f"{len(table.kinematics)} kinematic groups, {_fmt_bytes(kin)}"
            )
        else:
            print(
                f"  payload terms: format version {m.get('version')} unit terms, which this reader does not "
                "combine; rebuild with --payload-link to give a payload"
            )
    else:
        print("  payload link: none (built without --payload-link)")
    why = f" ({table.evaluator_reason})" if table.evaluator_reason else ""
    print(f"  evaluator: {table.evaluator}{why}")
    print(f"  gravity: {m['gravity']} m/s^2")
    src = m["source"]
    print(f"  source: {src['urdf']} sha256 {src['urdf_sha256']}, pin {src['pin_version']}")
    b = m["build"]
    when = f"{b['time']}, " if b.get("time") else ""  # recorded only under SOURCE_DATE_EPOCH
    print(f"  built: {when}{b['points_sampled']} points sampled")
    print(f"  command: {b['command']}")
    tol = m["tolerance"]
    print(f"  tolerance: {tol['relative']:g} x max(1, effort limit)")
    print("  joints (limits; domain: the positions the table answers for):")
    for j, d in zip(m["joints"], table.domain, strict=True):
        domain = "any position" if d is None else f"[{d[0]:+.4f}, {d[1]:+.4f}]"
        print(
            f"    {j['name']:<16} {j['type']:<10} [{j['lower']:+.4f}, {j['upper']:+.4f}]  "
            f"effort {j['effort']:g}  velocity {j['velocity']:g}  domain {domain}"
        )
    if src.get("nonphysical"):
        print("  non-physical links, built with --allow-nonphysical:")
        for text in src["nonphysical"]:
            print(f"    {text}")
    if m.get("locked"):
        print(f"  locked: {', '.join(f'{k}={v:g}' for k, v in m['locked'].items())}")
    if m.get("drives"):
        src = (m["source"].get("drives") or {}).get("file", "URDF <dynamics>")
        print(f"  drives ({src}):")
        print(f"    {'joint':<16} {'armature':>10} {'viscous':>10} {'coulomb+':>10} {'coulomb-':>10}")
        for d in m["drives"]:
            print(
                f"    {d['joint']:<16} {d['armature']:10.4g} {d['viscous']:10.4g} {d['coulomb_pos']:10.4g} "
                f"{d['coulomb_neg']:10.4g}"
            )
    print("  terms:")
    for g in m["terms"]:
        print(f"    {g['quantity']} {len(g['entries']):>3} entries  {_axes_text(g['axes'])}")
    if "verification" in m:
        _print_verification(m["verification"], m["joints"])
    return 0


def _drives_arg(args: argparse.Namespace):
    return None if args.no_drives else (args.drives or "auto")


def _robot_of(table, args: argparse.Namespace):
    """The model a table was built from: its URDF, with the drives, locks and allowances it records."""
    from .model import load_urdf

    source = table.meta.get("source", {})
    drives = _drives_arg(args)
    if not args.no_drives and not args.drives:  # no choice made: the table's own drive source
        recorded = source.get("drives")
        drives = Path(args.urdf).parent / recorded["file"] if recorded else None
        if drives is not None and not drives.exists():
            raise TablegenError(
                f"{table.path} was built with the drive file {recorded['file']!r}, which is not beside "
                f"{args.urdf}; pass --drives FILE, or --no-drives to compare without drives"
            )
    return load_urdf(
        args.urdf,
        table.robot,
        drives=drives,
        lock=table.meta.get("locked") or None,
        allow_nonphysical=bool(source.get("nonphysical")),
    )


def _locks(values: list[str] | None) -> dict[str, float] | None:
    out = {}
    for v in values or []:
        name, sep, value = v.partition("=")
        try:
            out[name] = float(value)
        except ValueError:
            sep = ""
        if not sep or not name:
            raise argparse.ArgumentTypeError(f"--lock {v!r}: expected JOINT=VALUE, e.g. finger_1=0.02")
    return out or None


def _add_drive_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--drives", help="drive-parameter file (default: <urdf stem>.drives.json beside the URDF)")
    p.add_argument(
        "--no-drives", action="store_true", help="ignore any drive file; use the URDF <dynamics> only"
    )


def cmd_report(args: argparse.Namespace) -> int:
    from .report import write_report

    table = open_table(args.table)
    robot = _robot_of(table, args)
    out = write_report(table, robot, args.output, samples=args.samples, seed=args.seed)
    print(f"wrote {out}")
    return 0


def parser() -> argparse.ArgumentParser:
    """The argument parser."""
    from .build import DEFAULT_POINTS
    from .verify import DEFAULT_QDD_MAX

    p = argparse.ArgumentParser(prog="csm-tablegen", description="Build, verify and inspect csm tables.")
    add_version(p)
    sub = p.add_subparsers(dest="command", required=True)
    b = sub.add_parser("build", help="sample a URDF into a table file")
    b.add_argument("urdf", help="robot description (URDF)")
    b.add_argument("-o", "--output", required=True, help="table file to write")
    b.add_argument("--name", help="robot name to serve under (default: the URDF's)")
    b.add_argument(
        "--mode",
        choices=("exact", "grid"),
        default="exact",
        help="exact: harmonic/polynomial axes, RNEA to round-off (default); grid: classic multilinear",
    )
    b.add_argument(
        "--points", type=int, default=DEFAULT_POINTS, help=f"grid mode nodes per axis ({DEFAULT_POINTS})"
    )
    b.add_argument(
        "--workers",
        type=int,
        default=None,
        help="sampling processes (default: every core for large grids, else none)",
    )
    b.add_argument(
        "--tolerance",
        type=float,
        default=None,
        help="declared tolerance, fraction of max(1, effort limit) (exact 1e-9, grid 0.05)",
    )
    b.add_argument(
        "--extrapolate",
        choices=("error", "clamp", "extend"),
        default="error",
        help="outside a prismatic (or limited grid) axis: refuse (default), clamp, or extend",
    )
    b.add_argument(
        "--dtype",
        choices=("float64", "float32"),
        default="float64",
        help="sample storage; float32 halves a grid table and the memory a lookup reads (grid mode only)",
    )
    b.add_argument("--verify-samples", type=int, default=1000, help="random states checked before writing")
    b.add_argument("--seed", type=int, default=0)
    b.add_argument("--no-progress", action="store_true", help="no progress bar")
    b.add_argument(
        "--payload-link",
        nargs="?",
        const="auto",
        metavar="LINK",
        help="accept a payload fixed to LINK at run time (alone: the deepest link that moves with the last "
        "joint); off by default, which keeps tables small",
    )
    b.add_argument(
        "--verify-payloads", type=int, default=100, help="random payloads and gravity vectors checked (100)"
    )
    b.add_argument(
        "--gravity-basis",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="accept any gravity vector at run time (default: in exact mode; a grid table gains an axis)",
    )
    b.add_argument(
        "--representation",
        choices=("auto", "stored", "lagrangian"),
        default="auto",
        help="velocity terms: stored (C_i sampled), lagrangian (from J's coefficients, exact mode), or auto "
        "(default: whichever evaluates in fewer operations)",
    )
    b.add_argument(
        "--allow-nonphysical",
        action="store_true",
        help="build links whose inertia breaks positive definiteness or the triangle inequality (recorded)",
    )
    b.add_argument(
        "--lock",
        action="append",
        metavar="JOINT=VALUE",
        help="fix a joint at a position [rad or m] before building (repeatable)",
    )
    _add_drive_args(b)
    b.set_defaults(func=cmd_build)
    v = sub.add_parser("verify", help="compare a table with Pinocchio rnea at random states")
    v.add_argument("table")
    v.add_argument("--urdf", required=True)
    v.add_argument("--samples", type=int, default=10000)
    v.add_argument("--seed", type=int, default=1)
    v.add_argument(
        "--qdd-max",
        type=float,
        default=DEFAULT_QDD_MAX,
        help=f"accelerations uniform in [-QDD_MAX, QDD_MAX] rad/s^2 ({DEFAULT_QDD_MAX:g})",
    )
    v.add_argument("--rigid", action="store_true", help="compare rigid-body torque only (no drives)")
    v.add_argument(
        "--payloads",
        type=int,
        metavar="N",
        help="instead, N states each with a random payload (on the payload link) and gravity vector",
    )
    v.add_argument("--json", action="store_true")
    _add_drive_args(v)
    v.set_defaults(func=cmd_verify)
    r = sub.add_parser("report", help="plot the error per joint and the dependency map of the terms")
    r.add_argument("table")
    r.add_argument("--urdf", required=True)
    r.add_argument("-o", "--output", required=True, help="image to write (.png, .pdf, .svg)")
    r.add_argument("--samples", type=int, default=2000)
    r.add_argument("--seed", type=int, default=1)
    _add_drive_args(r)
    r.set_defaults(func=cmd_report)
    pl = sub.add_parser(
        "plan", help="add the compiled plan that native programs (libcsm) read (format version 3)"
    )
    pl.add_argument("table", help="an exact table of any format version")
    pl.add_argument(
        "-o", "--output", help="table file to write (default: rewrite TABLE in place, atomically)"
    )
    pl.set_defaults(func=cmd_plan)
    cg = sub.add_parser(
        "codegen", help="write a table's kernel as standalone C99 (a .c and a .h, no dependency but libm)"
    )
    cg.add_argument("table", help="an exact table (coefficient form)")
    cg.add_argument("-o", "--output", help="directory to write PREFIX.c and PREFIX.h into")
    cg.add_argument(
        "--cache",
        action="store_true",
        help="instead, compile the table's kernel into this user's cache, where libcsm finds it",
    )
    cg.add_argument("--prefix", help="the functions' prefix, a C identifier (default: csm_<robot>)")
    cg.set_defaults(func=cmd_codegen)
    i = sub.add_parser("info", help="print a table's metadata")
    i.add_argument("table")
    i.add_argument("--json", action="store_true")
    i.add_argument("--no-checksum", action="store_true", help="skip recomputing the checksum")
    i.set_defaults(func=cmd_info)
    return p


def main(argv: list[str] | None = None) -> int:
    """Run the command line; returns the exit status."""
    try:
        import pinocchio  # noqa: F401  (every sub-command samples or checks with it)
    except ModuleNotFoundError as e:
        if e.name != "pinocchio":
            raise
        bare = argparse.ArgumentParser(prog="csm-tablegen", add_help=False)
        add_version(bare)
        bare.parse_known_args(argv)  # --version exits here
        print(
            "error: csm-tablegen needs Pinocchio, which csm installs with its tablegen extra: "
            "pip install 'csm[tablegen]'",
            file=sys.stderr,
        )
        return 2
    return run(parser(), argv, (TablegenError, CsmError))
