"""Segmented tables: the numpy reference of evaluating a chain cut into short segments.

A serial chain of ``n`` joints is cut into segments of a few consecutive joints each. Segment ``s`` has the
base frame ``B_s``: the frame of its first joint at zero position, fixed to the body before it (for the first
segment, to the robot's base). In ``B_s`` its dynamics depend only on its own joints, so each of its
quantities is a trigonometric (revolute) or polynomial (prismatic) polynomial of degree <= 2 in those joints
alone, stored as exact coefficients (``tablegen/segments.py`` samples and fits them):

- ``mass``: the floating-base mass matrix ``M_s`` of the segment on its base's 6 velocities (body twist in
  ``B_s``, linear part first, Pinocchio's order) and its ``m`` joints, packed ``triu`` of ``(6 + m)^2``;
  rotor inertia on the joints' diagonal;
- ``tip``: the placement of the next segment's base ``B_{s+1}`` in ``B_s`` (rotation ``R`` row-major, then
  position ``p`` [m]) and the Jacobian ``K`` ``(6, m)`` of that frame relative to ``B_s``, in its own
  coordinates (absent on the last segment);
- ``coupling`` (the first segment only): its base is the robot's, which does not move but for gravity's
  ``a_0 = [-g, 0]``, so of ``M_0``'s base rows and columns only the linear coupling ``M_0[6:, :3]``
  (row-major, ``m x 3``) is needed; it is stored on its own (value only, no derivatives) and ``M_0``'s base
  entries not;
- ``bias`` (only in the ``stored`` velocity representation): the segment's velocity terms as quadratic forms
  ``h_i = nu^T C_i nu`` in ``nu = [v_base, qd_s]``, packed ``(6 + m) x triu``.

Entries that are equal or opposite (the mass block ``m 1_3``, the ``m [c]x`` block of ``M_s``) are stored
once.

One evaluation is a Newton-Euler pass over segments. Forward, with ``v_0 = 0`` and ``a_0 = [-g, 0]`` in
``B_0`` (gravity enters as the base's acceleration):

    w = K qd_s,  v_{s+1} = X v_s + w,
    a_{s+1} = X a_s + K qdd_s + sum_{k<l} (K_k qd_k) x (K_l qd_l) + v_{s+1} x w,

with ``X`` the motion transform of ``(R, p)`` into ``B_{s+1}``. Backward, with ``f_S = 0``:

    [f_s; tau_s] = M_s [a_s; qdd_s] + h_s(q_s, nu) + [X^T f_{s+1}; K^T f_{s+1}].

The velocity terms ``h_s`` either come from the stored ``C_i`` (``stored``) or from the mass matrix's own
coefficients (``derived``). The base twist is a quasi-velocity (the body twist, not the derivative of any
coordinate), so the Euler-Lagrange form ``Mdot nu - 1/2 grad_q(nu^T M nu)`` is not the whole of it: the base
rows obey the Euler-Poincare equations ``d/dt p + v x* p = f`` of the momentum ``p = (M nu)_base``. So

    h = Mdot(q, qd) nu - [0; 1/2 grad_q(nu^T M nu)] + [v x* (M nu)_base; 0],

``Mdot = sum_k qd_k d_k M``; ``d_k M`` comes from the coefficients as in ``client/_lagrange.py``.

Units: positions rad or m, velocities rad/s or m/s, torques N m or N, forces N, gravity m/s^2.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from . import _lagrange
from .errors import InputError

__all__ = [
    "VELOCITY_TERMS",
    "Block",
    "Count",
    "Segment",
    "Segmented",
    "count",
    "force_cross",
    "motion_cross",
    "torque",
]

#: How a segment's velocity terms are represented: from its mass matrix, or as stored quadratic forms.
VELOCITY_TERMS = ("derived", "stored")


@dataclass(frozen=True)
class Block:
    """One quantity of one segment: a vector of ``width`` entries as exact coefficient groups.

    Attributes:
        width: entries of the quantity.
        groups: ``(entries, axes, coefficients)`` per dependency set; ``entries`` index the stored (unique)
            entries, ``axes`` carry the global joint index, ``coefficients`` is ``client._compiled``'s form.
        source: ``(width,)`` the stored entry each entry is.
        sign: ``(width,)`` +1 or -1, or 0 for an entry that is identically zero.
        stored: number of stored (unique, non-zero) entries.
    """

    width: int
    groups: tuple
    source: np.ndarray
    sign: np.ndarray
    stored: int

    @property
    def coefficients(self) -> int:
        """Stored coefficients."""
        return sum(len(c.vals) for _, _, c in self.groups)

    @property
    def nbytes(self) -> int:
        """Bytes of the coefficients in the kernel's layout (float64 values, int32 digits, rows, pointers)."""
        total = 0
        for entries, _axes, c in self.groups:
            total += 8 * len(c.vals) + 4 * len(c.vals) + 4 * c.digits.size + 4 * (len(entries) + 1)
        return total + 8 * self.width  # source and sign

    def evaluate(self, q: np.ndarray, n: int, derivatives: bool = False):
        """The entries ``(B, width)`` at positions ``q`` ``(B, n)``.

        With ``derivatives``, also their derivatives along each joint ``(B, n, width)`` [per rad or m].
        """
        b = q.shape[0]
        u = np.zeros((b, max(self.stored, 1)))  # an all-zero block's entries point at a zero column
        du = np.zeros((b, n, max(self.stored, 1))) if derivatives else None
        for entries, axes, coef in self.groups:
            dense = _dense(coef, len(entries))
            p, dp = _lagrange.group_rows(axes, np.asarray(coef.digits), q)
            u[:, entries] += p @ dense
            if derivatives:
                for c, a in enumerate(axes):
                    du[:, a.joint, entries] += dp[:, :, c] @ dense
        out = u[:, self.source] * self.sign
        if not derivatives:
            return out
        return out, du[:, :, self.source] * self.sign


def _dense(coef, e: int) -> np.ndarray:
    out = np.zeros((len(coef.digits), e))
    col = np.repeat(np.arange(e), np.diff(np.asarray(coef.colptr, dtype=np.int64)))
    np.add.at(out, (np.asarray(coef.rowidx, dtype=np.int64), col), coef.vals)
    return out


@dataclass(frozen=True)
class Segment:
    """One segment: its joints (global indices, consecutive), its blocks (see the module docstring)."""

    joints: tuple[int, ...]
    mass: Block
    tip: Block | None
    bias: Block | None = None
    coupling: Block | None = None

    @property
    def blocks(self) -> tuple[Block, ...]:
        return tuple(b for b in (self.mass, self.tip, self.bias, self.coupling) if b is not None)


@dataclass(frozen=True)
class Segmented:
    """A chain's segmented tables.

    Attributes:
        n: joints.
        segments: in chain order, covering joints ``0..n-1``.
        velocity_terms: one of :data:`VELOCITY_TERMS`.
        base_rotation: ``B_0``'s orientation in the robot's base frame, ``(3, 3)``.
        gravity: the model's gravity vector in the base frame [m/s^2], ``(3,)``.
    """

    n: int
    segments: tuple[Segment, ...]
    velocity_terms: str
    base_rotation: np.ndarray
    gravity: np.ndarray

    @property
    def coefficients(self) -> int:
        """Stored coefficients of every segment."""
        return sum(b.coefficients for s in self.segments for b in s.blocks)

    @property
    def nbytes(self) -> int:
        """Bytes of every segment's coefficients (see :attr:`Block.nbytes`)."""
        return sum(b.nbytes for s in self.segments for b in s.blocks)


def motion_cross(v: np.ndarray, m: np.ndarray) -> np.ndarray:
    """``v x m`` of spatial motions ``(..., 6)``, linear part first."""
    vl, w = v[..., :3], v[..., 3:]
    ml, mw = m[..., :3], m[..., 3:]
    return np.concatenate([np.cross(w, ml) + np.cross(vl, mw), np.cross(w, mw)], axis=-1)


def force_cross(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """``v x* f`` of a spatial motion and a spatial force ``(..., 6)``, linear part first."""
    vl, w = v[..., :3], v[..., 3:]
    fl, fn = f[..., :3], f[..., 3:]
    return np.concatenate([np.cross(w, fl), np.cross(w, fn) + np.cross(vl, fl)], axis=-1)


def _unpack(packed: np.ndarray, w: int) -> np.ndarray:
    iu = np.triu_indices(w)
    full = np.zeros((*packed.shape[:-1], w, w))
    full[..., iu[0], iu[1]] = packed
    full[..., iu[1], iu[0]] = packed
    return full


def _to_child(r: np.ndarray, p: np.ndarray, m: np.ndarray) -> np.ndarray:
    """A motion ``(B, 6)`` in a parent frame expressed in the child frame at ``(R, p)`` of it."""
    lin, ang = m[:, :3], m[:, 3:]
    rt = np.swapaxes(r, 1, 2)
    return np.concatenate(
        [
            np.einsum("bij,bj->bi", rt, lin - np.cross(p, ang)),
            np.einsum("bij,bj->bi", rt, ang),
        ],
        axis=1,
    )


def _to_parent(r: np.ndarray, p: np.ndarray, f: np.ndarray) -> np.ndarray:
    """A force ``(B, 6)`` in the child frame at ``(R, p)`` expressed in the parent frame (``X^T f``)."""
    fl = np.einsum("bij,bj->bi", r, f[:, :3])
    fn = np.einsum("bij,bj->bi", r, f[:, 3:]) + np.cross(p, fl)
    return np.concatenate([fl, fn], axis=1)


def _velocity_terms(seg: Segment, q, nu, mass, dmass, n: int) -> np.ndarray:
    w = 6 + len(seg.joints)
    if seg.bias is not None:
        iu = np.triu_indices(w)
        pairs = nu[:, iu[0]] * nu[:, iu[1]] * np.where(iu[0] == iu[1], 1.0, 2.0)
        c = seg.bias.evaluate(q, n).reshape(q.shape[0], w, -1)
        return np.einsum("bie,be->bi", c, pairs)
    joints = list(seg.joints)
    qd = nu[:, 6:]
    full = _unpack(mass, w)
    dfull = _unpack(dmass[:, joints], w)  # (B, m, w, w)
    mdot = np.einsum("bkij,bk->bij", dfull, qd)
    grad = 0.5 * np.einsum("bi,bkij,bj->bk", nu, dfull, nu)
    h = np.einsum("bij,bj->bi", mdot, nu)
    h[:, 6:] -= grad
    p = np.einsum("bij,bj->bi", full[:, :6], nu)
    h[:, :6] += force_cross(nu[:, :6], p)
    return h


def torque(table: Segmented, q, qd, qdd, gravity=None) -> np.ndarray:
    """Joint torques ``(B, n)`` [N m or N] by the pass over segments.

    Args:
        table: the segmented tables.
        q: positions, ``(B, n)`` or ``(n,)``.
        qd: velocities, likewise.
        qdd: accelerations, likewise.
        gravity: gravity vector in the base frame [m/s^2]; the model's when ``None``.

    Raises:
        InputError: a state of the wrong shape, or not finite.
    """
    n = table.n
    arrays = []
    for name, a in (("q", q), ("qd", qd), ("qdd", qdd)):
        a = np.atleast_2d(np.asarray(a, dtype=np.float64))
        if a.ndim != 2 or a.shape[1] != n:
            raise InputError(f"{name} has shape {np.shape(a)}; expected ({n},) or (B, {n})")
        if not np.isfinite(a).all():
            raise InputError(f"{name} is not finite")
        arrays.append(a)
    q, qd, qdd = np.broadcast_arrays(*arrays)
    b = q.shape[0]
    g = table.gravity if gravity is None else np.asarray(gravity, dtype=np.float64)
    if g.shape != (3,) or not np.isfinite(g).all():
        raise InputError(f"gravity {gravity!r} is not a finite 3-vector")
    v = np.zeros((b, 6))
    a = np.zeros((b, 6))
    a[:, :3] = -(table.base_rotation.T @ g)
    motions, tips = [], []
    derived = table.velocity_terms == "derived"
    for seg in table.segments:
        j = list(seg.joints)
        motions.append((v, a))
        if seg.tip is None:
            tips.append(None)
            continue
        m = len(j)
        tip = seg.tip.evaluate(q, n)
        r, p, k = tip[:, :9].reshape(b, 3, 3), tip[:, 9:12], tip[:, 12:].reshape(b, 6, m)
        cols = k * qd[:, None, j]  # K_k qd_k, (B, 6, m)
        w = cols.sum(axis=2)
        jdot = np.zeros((b, 6))
        prefix = np.zeros((b, 6))
        for c in range(m):
            jdot += motion_cross(prefix, cols[:, :, c])
            prefix = prefix + cols[:, :, c]
        v_next = _to_child(r, p, v) + w
        a = _to_child(r, p, a) + np.einsum("bik,bk->bi", k, qdd[:, j]) + jdot + motion_cross(v_next, w)
        v = v_next
        tips.append((r, p, k))
    tau = np.zeros((b, n))
    f = np.zeros((b, 6))
    for seg, (v, a), tip in zip(reversed(table.segments), reversed(motions), reversed(tips), strict=True):
        j = list(seg.joints)
        wdt = 6 + len(j)
        if derived:
            mass, dmass = seg.mass.evaluate(q, n, derivatives=True)
        else:
            mass, dmass = seg.mass.evaluate(q, n), None
        nu = np.concatenate([v, qd[:, j]], axis=1)
        nudot = np.concatenate([a, qdd[:, j]], axis=1)
        full = _unpack(mass, wdt)
        if seg.coupling is not None:  # a fixed base: only the joint rows are wanted
            full[:, 6:, :3] = seg.coupling.evaluate(q, n).reshape(b, len(j), 3)
        out = np.einsum("bij,bj->bi", full, nudot)
        out += _velocity_terms(seg, q, nu, mass, dmass, n)
        if tip is not None:
            r, p, k = tip
            out[:, :6] += _to_parent(r, p, f)
            out[:, 6:] += np.einsum("bij,bi->bj", k, f)
        tau[:, j] = out[:, 6:]
        f = out[:, :6]
    return tau


class Count(NamedTuple):
    """The work of one state's evaluation.

    Attributes:
        coefficients: stored coefficients.
        uses: coefficient uses (a derived mass matrix's coefficients are used three times: value,
            directional derivative, gradient weight; the others once).
        rows: basis products formed.
        coefficient_flops: multiplications and additions of the coefficient evaluation, counted as
            ``client._lagrange.cost`` counts them.
        link_flops: multiplications and additions of the pass over segments.
        trig: sine-cosine pairs (one per revolute joint; the second harmonic by the double angle).
    """

    coefficients: int
    uses: int
    rows: int
    coefficient_flops: int
    link_flops: int
    trig: int

    @property
    def flops(self) -> int:
        return self.coefficient_flops + self.link_flops


def _edges(digits: np.ndarray) -> int:
    # factors multiplied to form the rows in order, the prefix shared with the row before reused
    if len(digits) == 0 or digits.shape[1] == 0:
        return 0
    equal = digits[1:] == digits[:-1]
    shared = np.concatenate([[0], np.cumprod(equal, axis=1).sum(axis=1)])
    return int((digits.shape[1] - shared).sum())


def count(table: Segmented) -> Count:
    """Count one state's work as the module docstring's pass does it (see :class:`Count`).

    Per segment of ``m`` joints, ``w = 6 + m``: the tip block costs ``edges + 2 nnz``; the mass matrix
    ``edges + 2 nnz`` (stored velocity terms) or ``10 edges + 6 nnz`` (derived, as ``client._lagrange.cost``);
    stored ``C_i``: ``edges + 2 nnz`` and ``3 w tri`` to contract. The pass: ``M nudot`` ``2 w^2``; derived,
    ``Mdot nu`` ``2 w^2``, the gradient's weights ``2 tri``, ``(M nu)_base`` ``12 w`` and ``v x* p`` 48;
    tip, two motion transforms (42 each), ``K qd`` and ``K qdd`` (``12 m`` each), the ``m`` cross products of
    ``Jdot qd`` (48 each, with the prefix), ``v x w`` (48) and three 6-vector sums; the back wrench's
    transform (42) and ``K^T f`` (``12 m``).
    """
    coefficients = uses = rows = cflops = link = 0
    derived = table.velocity_terms == "derived"
    for seg in table.segments:
        m = len(seg.joints)
        w = 6 + m
        tri = w * (w + 1) // 2
        for blk, times, per_edge, per_coef in (
            (seg.mass, 3 if derived else 1, 10 if derived else 1, 6 if derived else 2),
            (seg.tip, 1, 1, 2),
            (seg.bias, 1, 1, 2),
            (seg.coupling, 1, 1, 2),
        ):
            if blk is None:
                continue
            for _entries, _axes, c in blk.groups:
                nnz = len(c.vals)
                e = _edges(np.asarray(c.digits))
                coefficients += nnz
                uses += times * nnz
                rows += len(c.digits)
                cflops += per_edge * e + per_coef * nnz
        link += 2 * w * w
        if derived:
            link += 2 * w * w + 2 * tri + 12 * w + 48
        else:
            link += 3 * w * tri
        if seg.tip is not None:
            link += 2 * 42 + 24 * m + 48 * m + 48 + 18 + 42 + 12 * m
    trig = table.n
    return Count(coefficients, uses, rows, cflops, link, trig)
