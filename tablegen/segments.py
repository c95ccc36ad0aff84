"""Segmented tables: each segment's floating-base dynamics sampled with Pinocchio and fitted exactly.

A serial chain is cut into segments of consecutive joints (``client/_segments.py`` describes the quantities
and the pass over segments that evaluates them). Each segment becomes a Pinocchio model of its own: a
free-flyer root with no mass at the segment's base frame ``B_s`` (the first joint's frame at zero position),
then the segment's joints and bodies as in the robot, rotor inertia included, gravity off. At the identity
base placement and the segment's joint positions ``q_s``:

- ``crba`` gives the floating-base mass matrix (base twist in ``B_s``, then the joints);
- the next segment's base, a frame on the last joint at that joint's placement in the robot, gives the
  tip's placement and ``computeFrameJacobian(..., LOCAL)`` its Jacobian;
- with stored velocity terms, ``rnea(q_s, nu, 0)`` at ``nu = e_j`` and ``e_j + e_k`` gives the quadratic
  forms ``C_i`` by polarisation.

Each is a polynomial of degree <= 2 in every joint of the segment (trigonometric for revolute joints), so the
exact axes of ``tablegen.grid.axis_for`` (5 nodes per revolute joint, 3 per prismatic) reproduce it; the
samples are turned into coefficients by ``client._compiled.coefficients``, then split by the joints each
entry depends on, equal and opposite entries stored once.
"""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np
import pinocchio as pin
from csm.client import _compiled
from csm.client._segments import VELOCITY_TERMS, Block, Segment, Segmented

from .errors import BuildError, ModelError
from .grid import axis_for
from .model import RobotModel

__all__ = ["BuildStats", "build_segmented", "cuts", "segment_model"]

_ZERO = 1e-14  # relative to a block's largest coefficient: round-off of exact zeros, as the compiled plan
_SAME = 12  # decimals, relative to the block's largest coefficient, two entries must share to be one


@dataclass(frozen=True)
class BuildStats:
    """What a segmented build took.

    Attributes:
        seconds: wall-clock time [s].
        cpu_seconds: process CPU time [s].
        points: configurations sampled, over all segments.
    """

    seconds: float
    cpu_seconds: float
    points: int


def cuts(n: int, length: int | Sequence[int]) -> tuple[tuple[int, ...], ...]:
    """Joint indices of each segment: ``length`` joints each (the last one shorter), or the given lengths.

    Raises:
        BuildError: a length below 1, or lengths that do not sum to ``n``.
    """
    if isinstance(length, int):
        if length < 1:
            raise BuildError(f"segment length {length} must be at least 1")
        lengths = [min(length, n - s) for s in range(0, n, length)]
    else:
        lengths = [int(x) for x in length]
        if any(x < 1 for x in lengths) or sum(lengths) != n:
            raise BuildError(f"segment lengths {lengths} must be positive and sum to the {n} joints")
    out, start = [], 0
    for x in lengths:
        out.append(tuple(range(start, start + x)))
        start += x
    return tuple(out)


def _check_chain(model: pin.Model) -> None:
    for j in range(1, model.njoints):
        if model.parents[j] != j - 1:
            raise ModelError(
                f"joint {model.names[j]!r} hangs from {model.names[model.parents[j]]!r}, not from the joint "
                "before it; segmented tables need a serial chain"
            )
        if model.joints[j].nv != 1:
            raise ModelError(f"joint {model.names[j]!r} has {model.joints[j].nv} DOF; expected 1")


def segment_model(model: pin.Model, joints: Sequence[int], tip: bool) -> tuple[pin.Model, int | None]:
    """The segment of ``model``'s joints ``joints`` (0-based, consecutive) on a free-flyer base.

    Returns:
        ``(segment, tip_frame)``: the model, gravity off, and with ``tip`` the frame id of the next joint's
        frame at zero position (fixed to the last joint), else ``None``.
    """
    seg = pin.Model()
    seg.name = "segment"
    seg.gravity = pin.Motion.Zero()
    parent = seg.addJoint(0, pin.JointModelFreeFlyer(), pin.SE3.Identity(), "segment_base")
    for i, j in enumerate(joints):
        jid = j + 1
        placement = pin.SE3.Identity() if i == 0 else model.jointPlacements[jid]
        parent = seg.addJoint(parent, model.joints[jid], placement, model.names[jid])
        seg.appendBodyToJoint(parent, model.inertias[jid], pin.SE3.Identity())
        seg.armature[seg.joints[parent].idx_v] = model.armature[model.joints[jid].idx_v]
    frame = None
    if tip:
        nxt = joints[-1] + 2
        frame = seg.addFrame(
            pin.Frame("segment_tip", parent, model.jointPlacements[nxt], pin.FrameType.OP_FRAME)
        )
    return seg, frame


def _pin_q(seg: pin.Model, qs: np.ndarray) -> np.ndarray:
    out = np.zeros(seg.nq)
    out[6] = 1.0  # identity quaternion (x, y, z, w)
    for i, jid in enumerate(range(2, seg.njoints)):
        jm = seg.joints[jid]
        if jm.nq == 2:
            out[jm.idx_q : jm.idx_q + 2] = (math.cos(qs[i]), math.sin(qs[i]))
        else:
            out[jm.idx_q] = qs[i]
    return out


def _sample(seg: pin.Model, frame: int | None, qs: np.ndarray, bias: bool) -> dict[str, np.ndarray]:
    """Each quantity at the segment positions ``qs`` ``(P, m)``: ``{name: (P, width)}``."""
    data = seg.createData()
    w = seg.nv
    iu = np.triu_indices(w)
    m = w - 6
    out = {"mass": np.empty((len(qs), len(iu[0])))}
    if frame is not None:
        out["tip"] = np.empty((len(qs), 12 + 6 * m))
    if bias:
        out["bias"] = np.empty((len(qs), w * len(iu[0])))
    zero = np.zeros(w)
    eye = np.eye(w)
    for s, x in enumerate(qs):
        q = _pin_q(seg, x)
        mm = pin.crba(seg, data, q)
        mm = np.triu(mm) + np.triu(mm, 1).T
        out["mass"][s] = mm[iu]
        if frame is not None:
            pin.framesForwardKinematics(seg, data, q)
            pl = data.oMf[frame]
            jac = pin.computeFrameJacobian(seg, data, q, frame, pin.ReferenceFrame.LOCAL)
            out["tip"][s] = np.concatenate([pl.rotation.reshape(-1), pl.translation, jac[:, 6:].reshape(-1)])
        if bias:
            single = np.stack([pin.rnea(seg, data, q, eye[j], zero) for j in range(w)], axis=1)  # (w, w)
            c = np.zeros((w, w, w))
            for j in range(w):
                c[:, j, j] = single[:, j]
                for k in range(j + 1, w):
                    both = pin.rnea(seg, data, q, eye[j] + eye[k], zero)
                    c[:, j, k] = c[:, k, j] = 0.5 * (both - single[:, j] - single[:, k])
            out["bias"][s] = c[:, iu[0], iu[1]].reshape(-1)
    return out


def _dense(coef, e: int) -> np.ndarray:
    out = np.zeros((len(coef.digits), e))
    col = np.repeat(np.arange(e), np.diff(np.asarray(coef.colptr, dtype=np.int64)))
    np.add.at(out, (np.asarray(coef.rowidx, dtype=np.int64), col), coef.vals)
    return out


def _fit(axes, values: np.ndarray) -> Block:
    """Samples ``(*[a.points for a in axes], E)`` as a :class:`Block`.

    Exact coefficients, equal and opposite entries once, each group on the axes its entries depend on.
    """
    e_count = values.shape[-1]
    full = _compiled.coefficients(
        SimpleNamespace(values=values, axes=tuple(axes), entries=tuple(range(e_count)))
    )
    dense = _dense(full, e_count)
    digits = np.asarray(full.digits, dtype=np.int64)
    scale = max(float(np.abs(dense).max(initial=0.0)), 1e-300)
    source = np.zeros(e_count, dtype=np.int64)
    sign = np.zeros(e_count)
    seen: dict = {}
    unique: list[tuple[int, np.ndarray]] = []  # (representative entry, its non-zero rows)
    for e in range(e_count):
        col = dense[:, e]
        nz = np.flatnonzero(np.abs(col) > _ZERO * scale)
        if nz.size == 0:
            continue
        s = 1.0 if col[nz[0]] > 0 else -1.0
        key = (tuple(nz), tuple(np.round(s * col[nz] / scale, _SAME)))
        if key not in seen:
            seen[key] = len(unique)
            unique.append((e, nz))
        source[e], sign[e] = seen[key], s
    by_set: dict[tuple[int, ...], list[int]] = {}
    for u, (_e, nz) in enumerate(unique):
        dep = tuple(int(c) for c in np.flatnonzero((digits[nz] != 0).any(axis=0)))
        by_set.setdefault(dep, []).append(u)
    groups = []
    for dep, members in sorted(by_set.items(), key=lambda kv: (len(kv[0]), kv[0])):
        rows = np.unique(np.concatenate([unique[u][1] for u in members]))
        where = {int(r): i for i, r in enumerate(rows)}
        vals, rowidx, colptr = [], [], [0]
        for u in members:
            e, nz = unique[u]
            s = 1.0 if dense[nz[0], e] > 0 else -1.0  # stored positive on its first, as the signs assume
            vals.append(s * dense[nz, e])
            rowidx.extend(where[int(r)] for r in nz)
            colptr.append(colptr[-1] + len(nz))
        coef = _compiled.Coefficients(
            np.ascontiguousarray(np.concatenate(vals)),
            np.ascontiguousarray(digits[rows][:, list(dep)], dtype=np.int32).reshape(len(rows), len(dep)),
            np.asarray(colptr, dtype=np.int32),
            np.asarray(rowidx, dtype=np.int32),
        )
        groups.append((np.asarray(members, dtype=np.int64), tuple(axes[c] for c in dep), coef))
    return Block(e_count, tuple(groups), source, sign, len(unique))


def _fixed_base(mass: np.ndarray, m: int) -> tuple[np.ndarray, np.ndarray]:
    """The first segment's packed mass samples with its base entries zero, and its coupling ``M[6:, :3]``."""
    w = 6 + m
    iu = np.triu_indices(w)
    coupling = np.empty((len(mass), m, 3))
    for e, (i, k) in enumerate(zip(*iu, strict=True)):
        if i < 3 and k >= 6:
            coupling[:, k - 6, i] = mass[:, e]
    kept = mass.copy()
    kept[:, iu[0] < 6] = 0.0
    return kept, coupling.reshape(len(mass), 3 * m)


def build_segmented(
    robot: RobotModel,
    length: int | Sequence[int],
    velocity_terms: str = "derived",
    fixed_base: bool = True,
) -> tuple[Segmented, BuildStats]:
    """Sample and fit the segmented tables of a serial chain.

    Args:
        robot: the model (``tablegen.load_urdf``); rotor inertia included, friction not.
        length: joints per segment, or each segment's length.
        velocity_terms: one of ``client._segments.VELOCITY_TERMS``: ``derived`` stores the mass matrix and
            the tip only, ``stored`` also the velocity terms' quadratic forms.
        fixed_base: store of the first segment only what a fixed base needs (its joint rows and its gravity
            coupling), not its whole floating-base mass matrix.

    Raises:
        BuildError: a bad length or representation.
        ModelError: a model that is not a serial chain of 1-DOF joints.
    """
    if velocity_terms not in VELOCITY_TERMS:
        raise BuildError(f"velocity terms {velocity_terms!r} not one of {VELOCITY_TERMS}")
    t0, c0 = time.perf_counter(), time.process_time()
    model = robot.model
    _check_chain(model)
    n = robot.dof
    parts = cuts(n, length)
    segments, points = [], 0
    for s, joints in enumerate(parts):
        tip = s + 1 < len(parts)
        seg, frame = segment_model(model, joints, tip)
        axes = [axis_for(robot.joints[j], j, "J", "exact", 0) for j in joints]
        grid = np.array(list(itertools.product(*[a.nodes for a in axes])))
        points += len(grid)
        sampled = _sample(seg, frame, grid, velocity_terms == "stored")
        if s == 0 and fixed_base:
            sampled["mass"], sampled["coupling"] = _fixed_base(sampled["mass"], len(joints))
            if "bias" in sampled:  # the joints' rows, in the joints' velocities
                w = 6 + len(joints)
                iu = np.triu_indices(w)
                bias = sampled["bias"].reshape(len(grid), w, len(iu[0]))
                bias[:, :6] = 0.0
                bias[:, :, iu[0] < 6] = 0.0
        shape = [a.points for a in axes]
        blocks = {k: _fit(axes, v.reshape(*shape, v.shape[1])) for k, v in sampled.items()}
        segments.append(
            Segment(joints, blocks["mass"], blocks.get("tip"), blocks.get("bias"), blocks.get("coupling"))
        )
    base = model.jointPlacements[1].rotation.copy()
    table = Segmented(n, tuple(segments), velocity_terms, base, np.array(model.gravity.linear))
    return table, BuildStats(time.perf_counter() - t0, time.process_time() - c0, points)
