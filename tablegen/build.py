"""Building a table: detect dependencies, sample each group on its grid, verify, write atomically."""

from __future__ import annotations

import dataclasses
import itertools
import os
import time
from datetime import datetime, timezone
from pathlib import Path
from types import SimpleNamespace
from typing import NamedTuple

import numpy as np
import pinocchio as pin
from csm.client import _compiled
from csm.client.table import FORMAT, FORMAT_VERSION, PLAN_TENSOR, Table, write_table
from csm.client.tablefile import term_groups

from .errors import BuildError, VerificationError
from .grid import MODES, GroupPlan, detect_dependencies, plan_groups
from .kinematics import KinematicSampler, joint_motion, kinematic_groups
from .model import RobotModel
from .representation import REPRESENTATIONS, c_samples, choose
from .sampler import Sampler, SamplingPool
from .verify import VerifyResult, verify_table
from .verify import verify_payloads as verify_payloads_of

__all__ = [
    "DEFAULT_POINTS",
    "DEFAULT_TOLERANCE",
    "DTYPES",
    "BuildReport",
    "build_table",
    "payload_frame",
    "singular_mass_matrix",
]

DEFAULT_POINTS = 17
# Declared tolerance, as a fraction of max(1, effort limit) per joint.
DEFAULT_TOLERANCE = {"exact": 1e-9, "grid": 0.05}
#: Sample storage types; float32 is for grid tables only.
DTYPES = ("float64", "float32")


class BuildReport(NamedTuple):
    """What a build produced.

    Attributes:
        path: the table file.
        checksum: ``sha256:<hex>``.
        groups: number of term groups.
        axes: joints that appear as an axis of some group.
        points: configurations sampled with Pinocchio.
        nbytes: size of the sampled data [bytes].
        seconds: wall-clock build time [s].
        verification: error against Pinocchio.
        singular: where the mass matrix was found singular (``q`` and the smallest eigenvalue), or ``None``.
    """

    path: Path
    checksum: str
    groups: int
    axes: tuple[str, ...]
    points: int
    nbytes: int
    seconds: float
    verification: VerifyResult
    singular: dict | None = None


def singular_mass_matrix(robot: RobotModel, samples: int = 64, seed: int = 0) -> dict | None:
    """Look for a configuration where the mass matrix (rotor inertia included) is singular.

    Inverse dynamics is defined there, but forward dynamics is not: a massless link at the tip, say.

    Returns:
        ``{"q": [...], "min_eigenvalue": ..., "relative": ...}`` at the worst of ``samples`` random
        configurations within the joint limits if the smallest eigenvalue is below 1e-12 of the largest,
        else ``None``.
    """
    rng = np.random.default_rng(seed)
    lo = np.array([j.lower for j in robot.joints])
    hi = np.array([j.upper for j in robot.joints])
    data = robot.model.createData()
    worst = None
    for _ in range(samples):
        q = rng.uniform(lo, hi)
        m = pin.crba(robot.model, data, robot.pin_q(q))
        m = np.triu(m) + np.triu(m, 1).T
        ev = np.linalg.eigvalsh(m)
        rel = ev[0] / max(ev[-1], 1e-300)
        if worst is None or rel < worst[0]:
            worst = (rel, q, ev[0])
    rel, q, e0 = worst
    if rel > 1e-12:
        return None
    return {"q": q.tolist(), "min_eigenvalue": float(e0), "relative": float(rel)}


def payload_frame(robot: RobotModel, link: str) -> dict:
    """Where a payload fixed to ``link`` sits: the joint that carries it and the link's frame in that joint's.

    Args:
        robot: the model.
        link: a link name, or ``"auto"`` for the deepest link that moves with the last joint.

    Returns:
        ``{"link", "joint" (table index), "joint_name", "body" (Pinocchio joint id), "placement":
        {"rotation", "translation" [m]}}``.

    Raises:
        BuildError: no such link.
    """
    m = robot.model
    links = [f for f in m.frames if f.type == pin.FrameType.BODY]
    if link == "auto":
        last = max(range(1, m.njoints), key=lambda j: (m.joints[j].idx_v, j))
        moving = [f for f in links if f.parentJoint == last]
        if not moving:
            raise BuildError(
                f"no link moves with the last joint {m.names[last]!r}; name one with --payload-link"
            )
        frame = moving[-1]
    else:
        named = [f for f in links if f.name == link]
        if not named:
            movable = [f.name for f in links if f.parentJoint > 0]
            raise BuildError(
                f"payload link {link!r} is not a link of {robot.name!r}; links that move: {movable}"
            )
        frame = named[0]
    if frame.parentJoint == 0:
        raise BuildError(f"payload link {frame.name!r} is fixed to the base: a payload there moves no joint")
    placement = frame.placement
    return {
        "link": frame.name,
        "joint": frame.parentJoint - 1,
        "joint_name": m.names[frame.parentJoint],
        "body": frame.parentJoint,
        "placement": {"rotation": placement.rotation.tolist(), "translation": placement.translation.tolist()},
    }


def _unit_gravity(robot: RobotModel, axis: int) -> RobotModel:
    """The robot under a unit gravity vector along base axis ``axis``."""
    m = robot.model.copy()
    m.gravity = pin.Motion(np.eye(3)[axis], np.zeros(3))
    return dataclasses.replace(robot, model=m)


def _prefix(factor: dict) -> str:
    p, k = factor.get("payload"), factor.get("gravity")
    return ("" if p is None else f"p{p}") + ("" if k is None else f"g{k}") + ("." if factor else "")


def _grid(axes, ref: np.ndarray) -> np.ndarray:
    qs = np.tile(ref, (int(np.prod([a.points for a in axes], dtype=np.int64)), 1))
    if axes:
        mesh = np.array(list(itertools.product(*(a.nodes for a in axes))))
        for c, a in enumerate(axes):
            qs[:, a.joint] = mesh[:, c]
    return qs


def _coefficient_form(axes, entries, values: np.ndarray):
    """A harmonic or polynomial group's coefficient form (``client._compiled.Coefficients``), or ``None``.

    ``None`` for a multilinear group, which has none, or one the compiled plan cannot hold (its own compile
    says why, when the table is made).
    """
    if any(a.rule == "linear" for a in axes):
        return None
    try:
        return _compiled.coefficients(SimpleNamespace(values=values, axes=axes, entries=entries))
    except (_compiled.Unsupported, np.linalg.LinAlgError):
        return None


def _memory_table(meta: dict, tensors: dict[str, np.ndarray], forms: dict) -> Table:
    """The table a build has made, in memory, its groups in the coefficient forms ``forms`` (by tensor name).

    As ``Table.from_arrays``, but each group's basis inversion is the one the build made already: the table
    that is verified is the one whose plan is written, compiled once.
    """
    meta = {**meta, "checksum": meta.get("checksum", "sha256:unwritten")}
    groups = term_groups(Path("<memory>"), meta, tensors)
    return Table(
        Path("<memory>"),
        meta,
        tuple(dataclasses.replace(g, coefficients=forms.get(g.tensor)) for g in groups),
    )


def _provenance(command: str, points: int) -> dict:
    """The header's ``build`` entry: what made the table, and nothing that differs between identical builds.

    The checksum covers the whole header, and it names the table: two builds of one URDF with the same flags
    and Pinocchio must give the same bytes, or two colleagues' tables of one robot would be a conflict. So the
    build time is recorded only when ``SOURCE_DATE_EPOCH`` fixes it (the reproducible-builds convention), and
    the wall-clock duration, the host and the worker count are not recorded at all.
    """
    out: dict = {"command": command, "points_sampled": points}
    epoch = os.environ.get("SOURCE_DATE_EPOCH")
    if epoch is not None:
        try:
            stamp = datetime.fromtimestamp(int(epoch), timezone.utc)
        except (ValueError, OverflowError, OSError) as e:
            raise BuildError(f"SOURCE_DATE_EPOCH={epoch!r} is not a Unix time in whole seconds") from e
        out["time"] = stamp.isoformat(timespec="seconds")
    return out


def build_table(
    robot: RobotModel,
    out: str | os.PathLike,
    *,
    mode: str = "exact",
    points: int = DEFAULT_POINTS,
    workers: int | None = None,
    tolerance: float | None = None,
    extrapolate: str = "error",
    dtype: str = "float64",
    verify_samples: int = 1000,
    seed: int = 0,
    progress: bool = False,
    command: str = "",
    payload_link: str | None = None,
    verify_payloads: int = 100,
    gravity_basis: bool | None = None,
    representation: str = "auto",
) -> BuildReport:
    """Build a table for ``robot`` and write it to ``out``.

    Args:
        robot: the model.
        out: destination file; written to a temporary file and renamed into place.
        mode: ``exact`` (harmonic and polynomial axes, reproduces RNEA to round-off) or ``grid``
            (classic CSM: multilinear on ``points`` nodes per axis).
        points: nodes per axis in grid mode.
        workers: sampling processes; ``None`` means every core for a sampling pass whose points would take
            longer than ``tablegen.sampler.POOL_SECONDS`` in one process, else this process (starting
            workers costs more than a few seconds of sampling saves). The table is the same either way.
        tolerance: declared tolerance as a fraction of ``max(1, effort limit)`` per joint; defaults to
            :data:`DEFAULT_TOLERANCE` for the mode.
        extrapolate: what open (prismatic, or limited grid) axes do outside their range: ``error``
            (refuse), ``clamp`` (hold the end value) or ``extend`` (continue the interpolant; exact for
            exact-mode prismatic axes, whose coefficients are polynomials in the position).
        dtype: storage of the samples, ``float64`` or (grid mode only) ``float32``, which halves the file and
            the memory a lookup reads, and adds a rounding error of about 6e-8 of each entry's magnitude to an
            interpolation error that is far larger. Exact tables are float64: that is what keeps them exact.
        verify_samples: random states checked against Pinocchio before writing.
        seed: seed of the dependency probe and the verification states.
        progress: show a progress bar on stderr.
        command: the command line, recorded in the header; it should name no path, host or
            machine-dependent setting (the CLI records the URDF by its file name and leaves out ``-o`` and
            ``--workers``), since the header is covered by the checksum.
        payload_link: the link a payload can be fixed to at run time, or ``"auto"`` for the deepest link
            that moves with the last joint; ``None`` builds no payload support (the table stays as small as
            without it). Every table accepts a gravity vector.
        verify_payloads: with a payload link, random payloads and gravity vectors checked before writing.
        gravity_basis: hold G per unit gravity vector, so that any gravity vector can be given at run time
            (``None``: in exact mode, where it adds about a tenth; a grid table would gain an axis).
        representation: ``stored`` (C_i sampled), ``lagrangian`` (exact mode: no C; the velocity terms from
            J's coefficients) or ``auto``: in exact mode the one whose evaluation costs fewer operations,
            C's cost counted from J's coefficients (``tablegen/representation.py``), so that C is sampled
            only for a stored table; in grid mode stored.

    Raises:
        BuildError: invalid option.
        VerificationError: the table misses its tolerance; nothing is written.
    """
    if mode not in MODES:
        raise BuildError(f"mode {mode!r} not one of {MODES}")
    if dtype not in DTYPES:
        raise BuildError(f"dtype {dtype!r} not one of {DTYPES}")
    if dtype == "float32" and mode != "grid":
        raise BuildError(
            f"dtype float32 is for grid tables; {mode} tables are float64, which keeps them exact"
        )
    if verify_samples < 1:
        raise BuildError(f"verify_samples {verify_samples} must be at least 1")
    if representation not in REPRESENTATIONS:
        raise BuildError(f"representation {representation!r} not one of {REPRESENTATIONS}")
    if representation == "lagrangian" and (mode != "exact" or robot.dof < 2):
        raise BuildError(
            f"the lagrangian representation needs exact mode and 2 joints or more ({mode} mode, {robot.dof})"
        )
    tol = DEFAULT_TOLERANCE[mode] if tolerance is None else float(tolerance)
    if not tol > 0:
        raise BuildError(f"tolerance {tolerance} must be positive")
    t0 = time.perf_counter()
    payload_info = payload_frame(robot, payload_link) if payload_link is not None else None
    ref = np.array([min(max(0.0, j.lower), j.upper) for j in robot.joints])
    # The robot's own terms, then the unit terms that combine at run time: G per unit gravity vector (any
    # mounting). With a payload link, the kinematic terms of the payload joint's frame, from which any
    # payload's dynamics follow per state, exactly.
    if gravity_basis is None:
        gravity_basis = mode == "exact"
    variants = [({}, robot, ("G", "J", "C"))]
    if gravity_basis:
        variants += [({"gravity": k}, _unit_gravity(robot, k), ("G",)) for k in range(3)]
    plans: list[tuple[dict, RobotModel, GroupPlan]] = []
    for factor, model, quantities in variants:
        deps = detect_dependencies(Sampler(model), robot.joints, seed=seed)
        plans += [(factor, model, g) for g in plan_groups(deps, robot.joints, mode, points, extrapolate)]
        plans = [(f, m, g) for f, m, g in plans if f is not factor or g.quantity in quantities]

    kin_plans: list[GroupPlan] = []
    if payload_info is not None:
        kin = KinematicSampler(robot, payload_info.pop("body"))
        payload_info["motion"], payload_info["axis"] = joint_motion(kin, payload_info["joint"], ref)
        kin_plans = kinematic_groups(kin, robot.joints, mode, points, extrapolate, seed=seed)

    # One sampling pass per model and distinct set of axes: groups that share axes share samples. C's groups
    # come last, and only for a stored table: J's coefficients say first which representation is cheaper.
    c_plans = [g for f, m, g in plans if not f and g.quantity == "C"]
    if representation == "auto" and mode != "exact":
        representation = "stored"
    by_axes: dict[tuple, list] = {}
    for f, m, g in plans:
        if f or g.quantity != "C":
            by_axes.setdefault((id(m), g.axes), [m]).append((f, g))
    c_by_axes: dict[tuple, list] = {}
    for g in c_plans:
        c_by_axes.setdefault((id(robot), g.axes), [robot]).append(({}, g))

    def points_of(groups: dict) -> int:
        return sum(int(np.prod([a.points for a in axes], dtype=np.int64)) for _, axes in groups)

    total = points_of(by_axes) + (0 if representation == "lagrangian" else points_of(c_by_axes))
    total += sum(int(np.prod([a.points for a in p.axes], dtype=np.int64)) for p in kin_plans)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=total, unit="pt", desc=f"sampling {robot.name}", leave=False)
    offsets = np.cumsum([0, robot.dof, robot.dof * (robot.dof + 1) // 2])
    tensors: dict[str, np.ndarray] = {}
    forms: dict = {}  # each coefficient group's form, by tensor name: inverted once, for the choice and plan
    terms = []
    own: dict[str, list] = {"G": [], "J": []}  # the robot's G and J in coefficient form, for the choice

    def sample(groups: dict, velocity: bool) -> None:
        for (_, axes), (model, *group_plans) in groups.items():
            mass = any(p.quantity != "G" for _, p in group_plans)  # unit gravity terms: G alone, no crba
            samples = pool.sample(
                model, _grid(axes, ref), bar.update if bar else None, velocity=velocity, mass=mass
            )
            shape = tuple(a.points for a in axes)
            for factor, p in group_plans:
                cols = offsets["GJC".index(p.quantity)] + np.asarray(p.entries)
                values = samples[:, cols]
                entries = list(p.entries)
                if factor:  # unit terms: entries the unit parameter does not reach are exactly zero
                    keep = np.abs(values).max(axis=0) > 0
                    values, entries = values[:, keep], [e for e, k in zip(entries, keep, strict=True) if k]
                    if not entries:
                        continue
                name = _prefix(factor) + p.tensor
                tensors[name] = np.ascontiguousarray(values.reshape(*shape, len(entries)), dtype=dtype)
                term = {"quantity": p.quantity, "entries": entries, "axes": [a.to_json() for a in p.axes]}
                if factor:
                    term["factor"] = factor
                if mode == "exact":
                    forms[name] = _coefficient_form(p.axes, entries, tensors[name])
                    if not factor and p.quantity in own:
                        own[p.quantity].append((np.asarray(p.entries), p.axes, forms[name]))
                terms.append({**term, "tensor": name})

    choice = None
    pool = SamplingPool([m for _, m, _ in variants], workers)
    try:
        sample(by_axes, velocity=False)
        missing = any(c is None for q in own.values() for _, _, c in q)
        if representation == "auto":
            try:
                if missing:
                    raise _compiled.Unsupported("a group has no coefficient form")
                choice = choose("auto", robot.dof, own["G"], own["J"], c_plans)
            except (_compiled.Unsupported, np.linalg.LinAlgError):
                choice = None  # no coefficient form: the stored representation, as a grid table has
            representation = choice.representation if choice is not None else "stored"
        j_rows = 0 if missing else sum(len(c.digits) for _, _, c in own["J"])
        if (
            representation == "stored"
            and mode == "exact"
            and own["J"]
            and not missing
            and points_of(c_by_axes) * j_rows < 5e7
        ):
            # C from J's coefficients, the Christoffel symbols: no Coriolis matrix sampled (where that is the
            # cheaper: every J row's derivatives at each C sample; a 7-joint arm's are Pinocchio's)
            for (_, axes), (_, *group_plans) in c_by_axes.items():
                qs = _grid(axes, ref)
                for _, p in group_plans:
                    values = c_samples(own["J"], robot.dof, qs, p.entries)
                    shape = tuple(a.points for a in axes)
                    tensors[p.tensor] = np.ascontiguousarray(
                        values.reshape(*shape, len(p.entries)), dtype=dtype
                    )
                    forms[p.tensor] = _coefficient_form(p.axes, list(p.entries), tensors[p.tensor])
                    term = {
                        "quantity": "C",
                        "entries": list(p.entries),
                        "axes": [a.to_json() for a in p.axes],
                    }
                    terms.append({**term, "tensor": p.tensor})
            total -= points_of(c_by_axes)
        elif representation == "stored":
            sample(c_by_axes, velocity=True)
        else:  # what was sampled: no C
            total -= points_of(c_by_axes)
            plans = [(f, m, g) for f, m, g in plans if f or g.quantity != "C"]
        for p in kin_plans:
            values = kin.many(_grid(p.axes, ref))[:, list(p.entries)]
            shape = tuple(a.points for a in p.axes)
            tensors[p.tensor] = np.ascontiguousarray(values.reshape(*shape, len(p.entries)), dtype=dtype)
            if mode == "exact":
                forms[p.tensor] = _coefficient_form(p.axes, list(p.entries), tensors[p.tensor])
            terms.append(
                {"quantity": p.quantity, "entries": list(p.entries), "axes": [a.to_json() for a in p.axes]}
                | {"tensor": p.tensor}
            )
            if bar:
                bar.update(len(values))
    finally:
        pool.close()
        if bar:
            bar.close()

    effort = np.array([max(1.0, j.effort) for j in robot.joints])
    meta = {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "robot": robot.name,
        "dof": robot.dof,
        "joints": [dataclasses.asdict(j) for j in robot.joints],
        "gravity": [float(g) for g in robot.model.gravity.linear],
        "dtype": dtype,
        "mode": mode,
        "terms": terms,
        "gravity_basis": bool(gravity_basis),
        "representation": representation,
        "payload": payload_info,
        "tolerance": {"relative": tol, "absolute": (tol * effort).tolist()},
        "drives": robot.drives.to_json([j.name for j in robot.joints]),
        "locked": robot.locked or {},
        "source": {
            "urdf": robot.source_name,
            "urdf_sha256": robot.source_sha256,
            "drives": robot.drive_source,
            "pin_version": pin.__version__,
            "nonphysical": list(robot.nonphysical),
        },
        "build": _provenance(command, total),
    }
    # One table, compiled once, is verified and gives the plan written: the plan is made of the groups
    # verified, and neither depends on the verification's entries in the header.
    table = _memory_table(meta, tensors, forms)
    check = verify_table(table, robot, samples=verify_samples, seed=seed)
    meta["verification"] = check.to_json()
    if verify_payloads > 0 and (payload_info or gravity_basis):  # payloads and gravity, against Pinocchio
        combined = verify_payloads_of(table, robot, samples=verify_payloads, seed=seed)
        meta["verification_payloads"] = combined.to_json()
        if not combined.ok and mode == "exact":  # a grid table's error grows with the payload: recorded only
            check = combined
    singular = singular_mass_matrix(robot, seed=seed)
    if singular is not None:
        meta["singular_mass_matrix"] = singular
    seconds = time.perf_counter() - t0
    if not check.ok:
        worst = int(np.argmax(check.max_abs / check.tolerance))
        raise VerificationError(
            f"table for {robot.name!r} misses its tolerance at joint {robot.joints[worst].name!r}: "
            f"max error {check.max_abs[worst]:.3g} > {check.tolerance[worst]:.3g} "
            f"({tol:g} x max(1, effort limit)); not written. Use more --points or a larger --tolerance."
        )
    plan = table.compiled_plan()  # what native programs evaluate
    if plan is not None:
        tensors[PLAN_TENSOR] = plan
    checksum = write_table(out, meta, tensors)
    axes_used = tuple(robot.joints[j].name for j in sorted({a.joint for _, _, p in plans for a in p.axes}))
    return BuildReport(
        Path(out),
        checksum,
        len(terms),
        axes_used,
        total,
        sum(t.nbytes for t in tensors.values()),
        seconds,
        check,
        singular,
    )
