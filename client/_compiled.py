"""The compiled evaluator (``_kernel.c``) and its plan for one table.

The numpy code in ``interpolation.py`` and ``table.py`` is the reference; this does the same arithmetic in
one call per batch. It is used when the extension was built and ``CSM_KERNEL`` is not ``numpy``.
"""

from __future__ import annotations

import copy
import functools
import hashlib
import os
import struct
from typing import NamedTuple

import numpy as np

from .errors import RangeError, ResultError

try:  # built by pip install when a C compiler is present
    from . import _kernel
except ImportError:  # pragma: no cover - depends on the build
    _kernel = None

__all__ = [
    "Plan",
    "Unsupported",
    "available",
    "json_array",
    "pack_state",
    "reply_tau",
    "spd_solve",
    "torque_record",
]

_RULES = {"linear": 0, "harmonic": 1, "polynomial": 2}
_EXTRAP = {"error": 0, "clamp": 1, "extend": 2}


def _f64(a) -> np.ndarray:
    """``a`` as float64, C-contiguous and aligned: the kernel loads doubles (misaligned is undefined)."""
    return np.require(a, dtype=np.float64, requirements=["C_CONTIGUOUS", "ALIGNED"])


def available() -> bool:
    """Whether the compiled evaluator is built and not disabled with ``CSM_KERNEL=numpy``."""
    return _kernel is not None and os.environ.get("CSM_KERNEL", "").strip().lower() != "numpy"


def _none(*args) -> None:
    return None


# The C functions themselves, with no Python frame around them: a controller calls them once per query.
# pack_state(n, q[, qd[, qdd]]): a one-state binary query of 1 to 3 vectors (bytes) when each is a finite
# float64 vector of n; else None.
pack_state = _kernel.pack_state if _kernel is not None else _none
# reply_tau(body, head, n): the n doubles of tau (a bytearray) when body is exactly head and then them;
# else None.
reply_tau = _kernel.reply_tau if _kernel is not None else _none
# torque_record(prefix, payload, reply, head, n, received_ns, replied_ns): a one-state torque record as JSON
# bytes (None without the extension).
torque_record = _kernel.torque_record if _kernel is not None else None
# json_array(buffer): a float64 buffer of any shape as nested JSON lists (bytes), formatted with the GIL
# released; ValueError for NaN or infinity (None without the extension).
json_array = _kernel.json_array if _kernel is not None else None
# spd_solve(a, x): solve a[s] x[s] = b[s] in place by Cholesky for (B, n, n) and (B, n) float64; None, or
# the first state whose matrix is not positive definite (None without the extension).
spd_solve = _kernel.spd_solve if _kernel is not None else None


class Unsupported(ValueError):
    """A table the compiled evaluator does not handle; the numpy reference evaluates it instead."""


class _Header(np.ndarray):
    """The plan header the kernel reads.

    It holds the plan, so the arrays its pointers point into live as long as anything that holds the header
    (a bound evaluator, say) does.
    """

    plan: Plan


def _addr(a: np.ndarray) -> int:
    return a.__array_interface__["data"][0]


# What the kernel's fixed-size buffers hold.
_MAX_AXES = 32
_MAX_POINTS = 64
#: The most workspace one kernel call may take [bytes] (``CSM_MAX_WORK_BYTES``): ``csm_plan_parse`` refuses a
#: plan that needs more, so none is compiled or stored (the packed terms grow as n^3: 127 joints at most).
MAX_WORK_BYTES = 64 << 20
_BLOCK = 8  # states evaluated together (CSM_BLOCK)
# Coefficients this far below a group's largest are round-off of exact zeros, and are dropped.
_ZERO = 1e-14


def workspace_bytes(n: int, n_axes: int, maxp: int, max_corners: int, max_entries: int) -> int:
    """The kernel's workspace for one call of a plan with payload and unit gravity terms [bytes].

    As ``csm_work_bytes_loaded`` counts it, which is what ``csm_plan_parse`` bounds by :data:`MAX_WORK_BYTES`.
    """
    tri = n * (n + 1) // 2
    width = n + tri + n * tri + 9 * n + 9
    na, b = max(n_axes, 1), _BLOCK
    words = 2 * b * max_corners + b * max_entries + 3 * b * na * maxp + b * na  # corners, sums, weights
    words += b * width + tri + b * n + 2 * n * n  # packed terms, pairs, positions, J and its factor
    words += 3 * b * max_corners + 2 * b * na * maxp  # lagrangian groups: rows, weight derivatives
    return 8 * words


def _basis_inverse(axis) -> np.ndarray:
    """Maps an axis's samples to the coefficients of its basis (what the kernel's axis weights evaluate)."""
    n = axis.points
    if axis.rule == "harmonic":
        x = axis.nodes
        cols = [np.ones(n)]
        for k in range(1, (n - 1) // 2 + 1):
            cols += [np.cos(k * x), np.sin(k * x)]
        return np.linalg.inv(np.array(cols).T)
    t = np.arange(n, dtype=np.float64)  # polynomial: basis [1, t, t^2, ...] in node coordinates
    return np.linalg.inv(np.vander(t, n, increasing=True))


def _sparse_coefficients(axes, values: np.ndarray):
    """A group's samples as sparse coefficient rows (CSR over the flattened basis products)."""
    c = values
    for i, a in enumerate(axes):
        c = np.moveaxis(np.tensordot(_basis_inverse(a), c, axes=([1], [i])), 0, i)
    flat = c.reshape(-1, values.shape[-1])
    keep = np.abs(flat) > _ZERO * max(float(np.abs(flat).max(initial=0.0)), 1e-300)
    rows = np.flatnonzero(keep.any(axis=1)).astype(np.int64)
    used = keep[rows]
    rowptr = np.concatenate([[0], np.cumsum(used.sum(axis=1))]).astype(np.int64)
    cols = np.nonzero(used)[1].astype(np.int64)  # row by row, as the rows' own nonzeros in order
    vals = np.ascontiguousarray(flat[keep])  # row-major: the same order (a row with none kept adds none)
    return vals, rows, rowptr, cols


class Coefficients(NamedTuple):
    """A coefficient group in the kernel's layout: sparse coefficients by entry (CSC) over basis products.

    Attributes:
        vals: coefficients, float64 ``(nnz,)``, entry by entry.
        digits: each basis product's node index on each of the group's axes, int32 ``(nrows, d)``, rows in
            lexicographic order.
        colptr: entry ``i`` has coefficients ``colptr[i]:colptr[i + 1]``, int32 ``(E + 1,)``.
        rowidx: the basis product (row) of each coefficient, int32 ``(nnz,)``.
    """

    vals: np.ndarray
    digits: np.ndarray
    colptr: np.ndarray
    rowidx: np.ndarray


def coefficients(group) -> Coefficients:
    """A harmonic or polynomial group's samples as :class:`Coefficients` (basis inversion, then sparsity)."""
    values = np.asarray(group.values, dtype=np.float64)
    if not np.isfinite(
        values
    ).all():  # else the sparsity threshold would be infinite, and drop every coefficient
        raise Unsupported("a group's samples are not finite")
    vals, rows, rowptr, cols = _sparse_coefficients(group.axes, values)
    if not np.isfinite(vals).all():
        raise Unsupported("a group's coefficients overflow float64")
    if len(vals) >= 2**31:
        raise Unsupported("more than 2^31 coefficients in one group")
    d = len(group.axes)
    digits = (
        np.stack(np.unravel_index(rows, [a.points for a in group.axes]), axis=1)
        if d
        else np.zeros((len(rows), 0))
    )
    row_of = np.repeat(np.arange(len(rows)), np.diff(rowptr))
    by_entry = np.argsort(cols, kind="stable")
    colptr = np.zeros(len(group.entries) + 1, dtype=np.int32)
    colptr[1:] = np.cumsum(np.bincount(cols, minlength=len(group.entries)))
    return Coefficients(
        np.ascontiguousarray(vals[by_entry]),
        np.ascontiguousarray(digits, dtype=np.int32).reshape(len(rows), d),
        colptr,
        np.ascontiguousarray(row_of[by_entry], dtype=np.int32),
    )


class Plan:
    """A table's groups and axes as flat arrays for the kernel. Keeps the arrays it points into alive."""

    def __init__(self, table, groups=None, width: int | None = None, kin_offset: int = 0):
        """Compile a table's own groups, or ``groups`` indexing a packed vector of ``width``.

        Kinematic groups' entries start at ``kin_offset`` of it. A table of the lagrangian representation
        (``table.representation``) has no C groups: its J groups are marked for the kernel, which forms the
        velocity terms from them (``client/_lagrange.py``).
        """
        groups = table.groups if groups is None else tuple(groups)
        #: Whether the plan is of the lagrangian representation (C from J's coefficients).
        self.lagrangian = getattr(table, "representation", "stored") == "lagrangian"
        if self.lagrangian:
            if table.dof < 2:
                raise Unsupported(
                    "a one-joint table of the lagrangian representation; the kernel needs 2 joints"
                )
            if any(g.quantity == "C" for g in groups):
                raise Unsupported("a table of the lagrangian representation holds C groups")
        axes = []
        for g in groups:
            for a in g.axes:
                if a not in axes:
                    axes.append(a)
        if len(axes) > _MAX_AXES or any(a.points > _MAX_POINTS for a in axes):
            raise Unsupported(
                f"{len(axes)} axes of up to {max(a.points for a in axes)} points; the compiled evaluator "
                f"takes {_MAX_AXES} axes of {_MAX_POINTS} points at most"
            )
        self.axes = axes
        maxp = max([a.points for a in axes] or [1])  # as the kernel sizes its axis-weight scratch
        self.axd = np.array([[a.lower, a.upper] for a in axes] or np.zeros((0, 2)), dtype=np.float64)
        self.axi = np.array(
            [[a.joint, _RULES[a.rule], a.points, int(a.periodic), _EXTRAP[a.extrapolate]] for a in axes]
            or np.zeros((0, 5)),
            dtype=np.int64,
        )
        n = table.dof
        # Kinematic entries follow the robot's in a plan of both (kin_offset), and start at 0 alone.
        offsets = {"G": 0, "J": n, "C": n + n * (n + 1) // 2, "K": kin_offset}
        gi, gstart, gptr = [], [], []
        self._keep = []
        #: The coefficient groups in evaluation order: (group, axis ids, factors, Coefficients).
        self.records = []
        max_corners = 1
        # Multilinear groups on the same axes (G, J and C often are) go one after another and share corners.
        order = sorted(range(len(groups)), key=lambda i: [axes.index(a) for a in groups[i].axes])
        # each given group's place in evaluation order, and its record's (for with_values)
        self._slots = {i: k for k, i in enumerate(order)}
        self._record_at: dict[int, int] = {}
        previous = None
        for g in (groups[i] for i in order):
            rules = {a.rule for a in g.axes}
            if "linear" in rules and len(rules) > 1:
                raise Unsupported("a group mixes multilinear and other axes")
            ids = [axes.index(a) for a in g.axes]
            entries = np.ascontiguousarray(g.entries, dtype=np.int64)
            linear = "linear" in rules
            if linear:
                single = g.values.dtype == np.float32  # read as stored: half the memory per lookup
                values = np.ascontiguousarray(g.values, dtype=np.float32 if single else np.float64)
                arrays = [values, entries]
                nrows = 0
            else:
                coef = g.coefficients if g.coefficients is not None else coefficients(g)
                # Each row's basis product as the flat indices of its factors in the kernel's axis-weight
                # scratch (axis * maxp + basis index), so that only the products that are used get formed.
                # Rows are in lexicographic order; each also says how many leading factors it shares with the
                # row before, whose partial products the kernel reuses.
                nrows = len(coef.digits)
                factors = np.zeros((nrows, len(ids) + 1), dtype=np.int32)
                factors[:, 1:] = coef.digits + np.array(ids, dtype=np.int32) * maxp
                equal = factors[1:, 1:] == factors[:-1, 1:]
                factors[1:, 0] = np.cumprod(equal, axis=1).sum(axis=1)
                arrays = [
                    coef.vals,
                    entries,
                    # never empty: a null pointer is what marks a multilinear group to the kernel
                    np.concatenate([factors.ravel(), np.zeros(1, dtype=np.int32)]),
                    coef.colptr,
                    coef.rowidx,
                ]
                single = False
                self._record_at[len(self._keep)] = len(self.records)
                self.records.append((g, ids, factors, coef))
            self._keep.append(arrays)
            gstart.append(len(gi))
            gi += [offsets[g.quantity], len(g.entries), len(ids), *ids, nrows]
            same = linear and previous == g.axes
            if self.lagrangian and g.quantity == "J":
                if linear:
                    raise Unsupported(
                        "a multilinear J group: the lagrangian representation needs coefficient groups"
                    )
                same = True  # on a coefficient group: lagrangian, its derivatives too
            gptr.append([_addr(a) for a in arrays] + [0] * (5 - len(arrays)) + [int(single), int(same)])
            previous = g.axes if linear else None
            # The same scratch holds a multilinear group's corners or a coefficient group's basis products.
            max_corners = max(max_corners, 2 ** len(g.axes) if linear else nrows)
        self.gi = np.array(gi or [0], dtype=np.int64)
        self.gstart = np.array(gstart or [0], dtype=np.int64)
        self.gptr = np.array(gptr or [[0] * 7], dtype=np.uint64)
        self.drives = np.ascontiguousarray(np.stack(table.drives), dtype=np.float64)
        self.n = n
        self.width = n + n * (n + 1) // 2 * (n + 1) if width is None else int(width)
        self.nnz = sum(len(k[0]) for k in self._keep if len(k) == 5)  # stored coefficients
        max_entries = max([len(g.entries) for g in groups] or [1])
        need = workspace_bytes(n, len(axes), maxp, max_corners, max_entries)
        if need > MAX_WORK_BYTES:
            raise Unsupported(
                f"{n} joints and groups of up to {max_entries} entries and {max_corners} rows need a "
                f"workspace of {need / 2**20:.1f} MiB per call; the compiled evaluator takes "
                f"{MAX_WORK_BYTES >> 20} MiB at most"
            )
        self.domain = np.ascontiguousarray(table._domain_bounds, dtype=np.float64)  # (n, 2), slack included
        header = np.array(
            [
                n,
                len(axes),
                _addr(self.axd),
                _addr(self.axi),
                len(groups),
                _addr(self.gi),
                _addr(self.gstart),
                _addr(self.gptr),
                _addr(self.domain),
                max_corners,
                max_entries,
                _addr(self.drives),
                0 if width is None else self.width,
                0,  # the payload's stage, when one is loaded
            ],
            dtype=np.int64,
        ).view(_Header)
        header.plan = self
        header.flags.writeable = False
        self.header = header
        #: With a payload loaded (:meth:`loaded`): the payload's 18 values.
        self.stage: np.ndarray | None = None
        self.names = [j.name for j in table.joints]
        self.robot = table.robot
        self.bounds = table.domain

    def loaded(self, stage: np.ndarray) -> Plan:
        """This plan of a table's own and kinematic terms with a payload: its torques include the payload's.

        Args:
            stage: the 18 float64 values of the payload and gravity vector (``Stage.vector``).
        """
        out = copy.copy(self)
        stage = _f64(stage)
        header = np.array(self.header).view(_Header)
        header[13] = _addr(stage)
        header.plan = out
        header.flags.writeable = False
        out.header, out.stage = header, stage
        return out

    def with_values(self, values: dict[int, np.ndarray]) -> Plan:
        """This plan with some groups' values replaced, in the same layout; nothing is compiled again.

        Args:
            values: for the group at index ``i`` of the groups the plan was made of, its new coefficients
                (float64, as many as its :class:`Coefficients` hold, in their order), or for a multilinear
                group its new samples (float64, its samples' shape).

        Returns:
            A plan that shares everything else with this one (a loaded payload's stage too).
        """
        out = copy.copy(self)
        out._keep, out.records = list(self._keep), list(self.records)
        gptr = self.gptr.copy()
        for i, v in values.items():
            k = self._slots[i]
            old = self._keep[k][0]
            v = _f64(v)
            if v.shape != old.shape or (old.dtype != np.float64 and len(self._keep[k]) == 5):
                raise ValueError(f"group {i}: values of shape {v.shape}, expected {old.shape}")
            out._keep[k] = [v, *self._keep[k][1:]]
            gptr[k, 0] = _addr(v)
            gptr[k, 5] = 0  # float64 now, whatever the samples were stored as
            if k in self._record_at:
                r = self._record_at[k]
                g, ids, factors, coef = self.records[r]
                out.records[r] = (g, ids, factors, coef._replace(vals=v))
        out.gptr = gptr
        header = np.array(self.header).view(_Header)
        header[7] = _addr(gptr)
        header.plan = out
        header.flags.writeable = False
        out.header = header
        return out

    def _raise(self, err, q: np.ndarray, what: str = "tau") -> None:
        code, state, axis = err
        q = np.atleast_2d(q)
        where = f" (state {state})" if q.shape[0] > 1 else ""
        if code == 1:
            a = self.axes[axis]
            v = float(q[state, a.joint])
            raise RangeError(
                f"joint {a.name!r} q={v:.6g} outside table range [{a.lower:.6g}, {a.upper:.6g}]{where}"
            )
        if code == 4:
            v = float(q[state, axis])
            lo, hi = self.bounds[axis]
            raise RangeError(
                f"joint {self.names[axis]!r} q={v:.6g} outside table range [{lo:.6g}, {hi:.6g}]{where}"
            )
        if code == 5:
            raise ResultError(
                f"state {state}: {what} is not finite (float64 overflow); its velocities or accelerations "
                "are too large for this robot"
            )
        raise RuntimeError(f"compiled evaluator failed with code {code}")

    def packed(self, q: np.ndarray) -> np.ndarray:
        """Packed coefficients ``[G, triu(J), triu(C_i)...]`` at ``q`` ``(B, n)``, shape ``(B, width)``."""
        q = _f64(q)
        out = np.empty((q.shape[0], self.width))
        err = _kernel.packed(self.header, q, out)
        if err is not None:
            self._raise(err, q, "a model term")
        return out

    def terms(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """G ``(B, n)``, J ``(B, n, n)`` and C ``(B, n, n, n)`` at validated positions ``(B, n)``."""
        packed = self.packed(q)
        b, n = packed.shape[0], self.n
        g, j, c = np.empty((b, n)), np.empty((b, n, n)), np.empty((b, n, n, n))
        _kernel.expand(packed, g, j, c)
        return g, j, c

    def terms_reply(self, head: bytes, q: np.ndarray) -> bytes:
        """The binary terms reply at validated positions ``(B, n)``: ``head``, then G, J, C and drives."""
        q = _f64(q)
        out = _kernel.terms_reply(self.header, bytes(head), q)
        if isinstance(out, tuple):
            self._raise(out, q, "a model term")
        return out

    def torque(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray, rigid: bool) -> np.ndarray:
        """Joint torques for validated float64 states, shape ``(n,)`` or ``(B, n)``; tau has that shape."""
        q = _f64(q)
        tau = np.empty(q.shape)
        err = _kernel.torque(
            self.header,
            q,
            _f64(qd),
            _f64(qdd),
            tau,
            rigid,
        )
        if err is not None:
            self._raise(err, q)
        return tau

    def accel(self, q: np.ndarray, qd: np.ndarray, tau: np.ndarray, rigid: bool) -> tuple | None:
        """Forward dynamics of validated float64 batches ``(B, n)``, in one kernel call.

        Returns:
            ``(qdd, None)``, or ``(None, (code, state, stage))`` when the kernel refuses: code 5 with the
            stage that overflowed (0 G + h + friction, 1 tau - G - h - friction, 2 qdd), or 6 for a mass
            matrix that is not positive definite. A range error is raised here.
        """
        q = _f64(q)
        qdd = np.empty(q.shape)
        err = _kernel.accel(
            self.header,
            q,
            _f64(qd),
            _f64(tau),
            qdd,
            rigid,
        )
        if err is not None and err[0] in (1, 4):
            self._raise(err, q)
        return (qdd, None) if err is None else (None, err)

    def torque_rows(self, states: np.ndarray, rigid: bool) -> np.ndarray:
        """Joint torques for validated float64 states of shape ``(B, 3, n)``, rows ``[q, qd, qdd]``."""
        states = _f64(states)
        tau = np.empty((states.shape[0], self.n))
        err = _kernel.torque_rows(self.header, states, tau, rigid)
        if err is not None:
            self._raise(err, states[:, 0])
        return tau

    def torque_wire(self, payload: bytes) -> bytes | None:
        """Joint torques of a one-state binary torque query, from its payload, as ``n`` little-endian doubles.

        Returns ``None`` for anything but a well-formed, finite, in-range one-state query.
        """
        return _kernel.torque_wire(self.header, b"", payload)

    def torque_wire_fn(self, head: bytes = b""):
        """:meth:`torque_wire` bound to this plan as a C-level partial (no Python frame per call).

        The callable returns ``head`` and then tau, or ``None``.
        """
        return functools.partial(_kernel.torque_wire, self.header, bytes(head))

    def torque_one(self, q, qd, qdd, rigid: bool) -> np.ndarray | None:
        """Joint torques of one state given as finite float64 vectors of ``n``; ``None`` for anything else."""
        out = _kernel.torque_one(self.header, q, qd, qdd, rigid)
        return None if out is None else np.frombuffer(out, dtype=np.float64)


_PLAN_MAGIC = b"CSMPLAN1"
#: A stored group's quantity code: the robot's G, J and C; the kinematic terms; G per unit gravity x, y, z.
QUANTITY_CODES = ("G", "J", "C", "K", "G/x", "G/y", "G/z")
#: Values of a plan's payload section (``client/kernel/csm_plan.h``).
PAYLOAD_VALUES = 20
#: A plan's flags (``client/kernel/csm_plan.h``): a payload section; the lagrangian representation.
PLAN_PAYLOAD, PLAN_LAGRANGIAN = 1, 2


def quantity_code(group) -> int:
    """The stored plan's code of a group: by its quantity, and for a unit gravity term its axis."""
    k = group.factor[1]
    return 4 + k if group.quantity == "G" and k is not None else QUANTITY_CODES.index(group.quantity)


def _padded(a: np.ndarray) -> bytes:
    raw = np.ascontiguousarray(a).astype(a.dtype.newbyteorder("<"), copy=False).tobytes()
    return raw + b"\0" * (-len(raw) % 8)


def encode_plan(plan: Plan, payload: np.ndarray | None = None) -> bytes:
    """A table's compiled plan as the bytes of its ``plan`` tensor (layout: ``client/kernel/csm_plan.h``).

    Args:
        plan: the plan of a table's own terms, and of its kinematic and unit gravity terms when it has them,
            every group in coefficient form.
        payload: the payload section's 20 values, or ``None`` for a table without a payload link.

    Raises:
        Unsupported: a group is multilinear (a grid table has no compiled plan).
    """
    if len(plan.records) != len(plan._keep):
        raise Unsupported("a multilinear group has no coefficient form")
    names = b"".join(name.encode() + b"\0" for name in [plan.robot, *plan.names])
    names += b"\0" * (-len(names) % 8)
    maxp = max([a.points for a in plan.axes] or [1])
    flags = (PLAN_PAYLOAD if payload is not None else 0) | (PLAN_LAGRANGIAN if plan.lagrangian else 0)
    body = [
        struct.pack("<8q", plan.n, len(plan.axes), len(plan.records), len(names), maxp, flags, 0, 0),
        names,
        _padded(plan.domain),
        _padded(np.array([[d[0], d[1]] if d else [-np.inf, np.inf] for d in plan.bounds], dtype=np.float64)),
        _padded(plan.drives),
        _padded(plan.axd),
        _padded(plan.axi),
    ]
    if payload is not None:
        body.append(_padded(np.asarray(payload, dtype=np.float64).reshape(PAYLOAD_VALUES)))
    for g, ids, factors, coef in plan.records:
        e = len(g.entries)
        body += [
            struct.pack("<8q", quantity_code(g), e, len(ids), len(factors), len(coef.vals), 0, 0, 0),
            _padded(np.array(ids, dtype=np.int64)),
            _padded(np.asarray(g.entries, dtype=np.int64)),
            _padded(factors),
            _padded(coef.colptr),
            _padded(coef.rowidx),
            _padded(coef.vals),
        ]
    rest = b"".join(body)
    size = 48 + len(rest)
    return _PLAN_MAGIC + struct.pack("<Q", size) + hashlib.sha256(rest).digest() + rest


def decode_plan(blob: np.ndarray) -> dict:
    """Validate a table's ``plan`` tensor in C and view its sections.

    Args:
        blob: the tensor's bytes, uint8, 8-byte aligned.

    Returns:
        ``{"robot", "joints", "domain", "bounds", "drives", "axd", "axi", "payload", "lagrangian",
        "groups"}``, the arrays viewing ``blob`` (``payload`` ``None`` without a payload section;
        ``lagrangian`` whether the plan is of the lagrangian representation); each group ``(quantity code
        name, entries, axis ids, Coefficients)``, the name one of :data:`QUANTITY_CODES`.

    Raises:
        ValueError: the plan is malformed; the message names the field.
    """
    if _kernel is None:
        raise Unsupported("the compiled evaluator is not built")
    layout = _kernel.plan_layout(blob)  # validates every invariant, or raises ValueError

    def view(off, count, dtype, shape=None):
        a = np.frombuffer(blob, dtype=dtype, count=count, offset=off)
        return a if shape is None else a.reshape(shape)

    n, n_axes, robot, joints, (od, ob, odr, oaxd, oaxi, opl), groups = layout
    out = {
        "robot": robot,
        "joints": list(joints),
        "domain": view(od, 2 * n, "<f8", (n, 2)),
        "bounds": view(ob, 2 * n, "<f8", (n, 2)),
        "drives": view(odr, 4 * n, "<f8", (4, n)),
        "axd": view(oaxd, 2 * n_axes, "<f8", (n_axes, 2)),
        "axi": view(oaxi, 5 * n_axes, "<i8", (n_axes, 5)),
        "payload": view(opl, PAYLOAD_VALUES, "<f8") if opl >= 0 else None,
        "lagrangian": bool(struct.unpack_from("<q", blob, 88)[0] & PLAN_LAGRANGIAN),
        "groups": [],
    }
    quantities = QUANTITY_CODES
    maxp = max([int(p) for p in out["axi"][:, 2]] or [1])
    for q, e, d, nrows, nnz, o_axes, o_entries, o_factors, o_colptr, o_rowidx, o_vals in groups:
        factors = view(o_factors, nrows * (d + 1), "<i4", (nrows, d + 1))
        coef = Coefficients(
            view(o_vals, nnz, "<f8"),
            np.ascontiguousarray(factors[:, 1:] % maxp, dtype=np.int32),
            view(o_colptr, e + 1, "<i4"),
            view(o_rowidx, nnz, "<i4"),
        )
        out["groups"].append((quantities[q], view(o_entries, e, "<i8"), view(o_axes, d, "<i8"), coef))
    return out
