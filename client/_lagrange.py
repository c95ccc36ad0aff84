"""The velocity terms from the mass matrix: the numpy reference of the ``lagrangian`` representation.

A table of this representation stores G and the mass matrix J, and no velocity-product matrices C_i. The
velocity torque follows from J's own coefficients by the identity

    c(q, qd) = Mdot(q, qd) qd - 1/2 grad_q(qd^T M(q) qd),

and the velocity-product matrices, when asked for, are the Christoffel symbols of the first kind

    C_ijk = 1/2 (d_k M_ij + d_j M_ik - d_i M_jk).

Each coefficient group holds, for each of its entries e, coefficients c_{e,r} of basis products
P_r(q) = prod_l b_l(q_l) over its axes. The derivative of an axis's basis is in the same basis: for the
trigonometric basis [1, cos x, sin x, cos 2x, sin 2x, ...], d cos(mx) = -m sin(mx) and d sin(mx) = m cos(mx);
for the polynomial basis [1, t, t^2, ...] in the node coordinate t = (x - lower) (N - 1) / span,
d t^m / dx = m t^(m-1) (N - 1) / span. So d_k P_r is a product of the same factors but one, and a pass
over J's coefficients gives M, Mdot qd (with D_r = sum_k qd_k d_k P_r) and the gradient (with
S_r = sum_e c_{e,r} w_e, w_e = qd_i qd_j, doubled off the diagonal; then g_k = sum_r S_r d_k P_r) at once.
The C kernel (``client/kernel/csm_kernel.c``) does the same arithmetic.

Positions are in rad (revolute) or m (prismatic); velocities in rad/s or m/s; torques in N m or N.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

__all__ = [
    "Cost",
    "basis",
    "christoffel",
    "cost",
    "group_rows",
    "mass_and_derivatives",
    "velocity_torque",
]

TWO_PI = 2.0 * np.pi


def basis(axis, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """An axis's basis values of the coefficient form and their derivatives along the joint.

    Args:
        axis: a harmonic or polynomial axis (``client.interpolation.Axis``).
        x: coordinates along it [rad or m], shape ``(B,)``.

    Returns:
        ``(b, db)``, both ``(B, points)``: ``b`` as the kernel's axis weights, ``db = db/dx`` [1/rad, 1/m].
    """
    x = np.asarray(x, dtype=np.float64)
    p = axis.points
    if axis.rule == "harmonic":
        b = np.empty((len(x), p))
        db = np.empty((len(x), p))
        b[:, 0], db[:, 0] = 1.0, 0.0
        for m in range(1, (p - 1) // 2 + 1):
            c, s = np.cos(m * x), np.sin(m * x)
            b[:, 2 * m - 1], b[:, 2 * m] = c, s
            db[:, 2 * m - 1], db[:, 2 * m] = -m * s, m * c
        return b, db
    if axis.rule != "polynomial":
        raise ValueError(
            f"axis rule {axis.rule!r}: the lagrangian representation needs harmonic or polynomial axes"
        )
    span = axis.upper - axis.lower
    if axis.extrapolate != "extend":
        x = np.clip(x, axis.lower, axis.upper)
    scale = (p - 1) / span
    t = (x - axis.lower) * scale
    b = t[:, None] ** np.arange(p)
    db = np.zeros_like(b)
    for m in range(1, p):
        db[:, m] = m * b[:, m - 1] * scale
    return b, db


def group_rows(axes, digits: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A coefficient group's basis products and their derivatives along each of its axes.

    Args:
        axes: the group's axes, ``d`` of them.
        digits: each row's basis index on each axis, ``(nrows, d)``.
        q: joint positions, ``(B, n)``.

    Returns:
        ``(P, dP)``: ``P`` ``(B, nrows)``, ``dP`` ``(B, nrows, d)``, ``dP[..., c] = dP/dq_{axes[c].joint}``.
    """
    b_count = q.shape[0]
    nrows, d = digits.shape
    vals = [basis(a, q[:, a.joint]) for a in axes]
    factors = np.ones((b_count, nrows, d))
    dfactors = np.ones((b_count, nrows, d))
    for c, (b, db) in enumerate(vals):
        factors[:, :, c] = b[:, digits[:, c]]
        dfactors[:, :, c] = db[:, digits[:, c]]
    p = factors.prod(axis=2) if d else np.ones((b_count, nrows))
    dp = np.empty((b_count, nrows, d))
    for c in range(d):
        others = np.delete(factors, c, axis=2).prod(axis=2)
        dp[:, :, c] = others * dfactors[:, :, c]
    return p, dp


def _dense(coef, e: int) -> np.ndarray:
    """A group's coefficients as a dense ``(nrows, E)`` matrix."""
    out = np.zeros((len(coef.digits), e))
    col = np.repeat(np.arange(e), np.diff(np.asarray(coef.colptr, dtype=np.int64)))
    np.add.at(out, (np.asarray(coef.rowidx, dtype=np.int64), col), coef.vals)
    return out


def mass_and_derivatives(groups, n: int, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The packed mass matrix and its derivatives along each joint from J's coefficient groups.

    Args:
        groups: ``(entries, axes, Coefficients)`` of each J group, entries into ``triu(J)``.
        n: joints.
        q: positions ``(B, n)``.

    Returns:
        ``(M, dM)``: ``M`` ``(B, tri)`` and ``dM`` ``(B, n, tri)``, ``dM[:, k] = d M / d q_k`` [kg m^2 / rad].
    """
    q = np.atleast_2d(np.asarray(q, dtype=np.float64))
    tri = n * (n + 1) // 2
    m = np.zeros((q.shape[0], tri))
    dm = np.zeros((q.shape[0], n, tri))
    for entries, axes, coef in groups:
        entries = np.asarray(entries, dtype=np.int64)
        dense = _dense(coef, len(entries))
        p, dp = group_rows(axes, np.asarray(coef.digits), q)
        m[:, entries] += p @ dense
        for c, a in enumerate(axes):
            dm[:, a.joint, entries] += dp[:, :, c] @ dense
    return m, dm


def _pack_index(n: int) -> np.ndarray:
    """``idx[i, j]``: the position of ``(min(i, j), max(i, j))`` in ``triu`` order."""
    idx = np.zeros((n, n), dtype=np.int64)
    p = 0
    for i in range(n):
        for j in range(i, n):
            idx[i, j] = idx[j, i] = p
            p += 1
    return idx


def christoffel(dm: np.ndarray, n: int) -> np.ndarray:
    """The velocity-product matrices ``C_i`` (packed ``triu``, ``(B, n, tri)``) from ``dM`` ``(B, n, tri)``.

    ``C_i[j, k] = 1/2 (d_k M_ij + d_j M_ik - d_i M_jk)``, symmetric in ``j, k``: the velocity torque of joint
    ``i`` is ``qd^T C_i qd``.
    """
    idx = _pack_index(n)
    iu = np.triu_indices(n)
    out = np.empty(dm.shape)
    for i in range(n):
        j, k = iu
        out[:, i, :] = 0.5 * (dm[:, k, idx[i, j]] + dm[:, j, idx[i, k]] - dm[:, i, idx[j, k]])
    return out


def velocity_torque(groups, n: int, q: np.ndarray, qd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``M`` (packed) and the velocity torque ``c = Mdot qd - 1/2 grad(qd^T M qd)`` as the kernel forms them.

    One pass over each J group's coefficients: ``m_e += c P_r``, ``mdot_e += c D_r``, ``S_r += c w_e``; then
    ``g_k = sum_r S_r d_k P_r``.

    Returns:
        ``(M, c)``: ``(B, tri)`` and ``(B, n)`` [N m].
    """
    q = np.atleast_2d(np.asarray(q, dtype=np.float64))
    qd = np.atleast_2d(np.asarray(qd, dtype=np.float64))
    b = q.shape[0]
    tri = n * (n + 1) // 2
    iu = np.triu_indices(n)
    w = qd[:, iu[0]] * qd[:, iu[1]] * np.where(iu[0] == iu[1], 1.0, 2.0)
    m = np.zeros((b, tri))
    mdot = np.zeros((b, tri))
    g = np.zeros((b, n))
    for entries, axes, coef in groups:
        entries = np.asarray(entries, dtype=np.int64)
        dense = _dense(coef, len(entries))
        p, dp = group_rows(axes, np.asarray(coef.digits), q)
        joints = [a.joint for a in axes]
        drow = np.einsum("brc,bc->br", dp, qd[:, joints]) if joints else np.zeros_like(p)
        m[:, entries] += p @ dense
        mdot[:, entries] += drow @ dense
        s = w[:, entries] @ dense.T  # (B, nrows)
        for c, j in enumerate(joints):
            g[:, j] += np.einsum("br,br->b", s, dp[:, :, c])
    full = np.zeros((b, n, n))
    full[:, iu[0], iu[1]] = mdot
    full[:, iu[1], iu[0]] = mdot
    return m, np.einsum("bij,bj->bi", full, qd) - 0.5 * g


class Cost(NamedTuple):
    """What one torque evaluation of a table's terms costs, per state.

    Attributes:
        coefficients: stored coefficients (G, J and C_i; or G and J).
        rows: basis products formed.
        flops: multiplications and additions, counted as the kernel does them.
    """

    coefficients: int
    rows: int
    flops: int


def cost(groups, n: int, lagrangian: bool) -> Cost:
    """The torque's cost of the robot's groups ``(quantity, d, nrows, edges, nnz)`` in one representation.

    ``edges`` counts the factors multiplied in to form a group's rows: a row reuses the partial products of
    the leading factors it shares with the row before (``sum(d - shared)``).

    Stored: one multiplication per edge, two operations (a multiply-add) per coefficient, then ``2 n tri`` for
    the C_i contraction and ``4 tri`` for J qdd. Lagrangian (C groups left out): each J edge carries the
    directional derivative forward (3 multiplications and an addition) and the gradient backward (the prefix
    again, its derivative factor, and two multiply-adds: 6), each J coefficient three multiply-adds; then
    ``4 tri`` for J qdd and ``4 tri`` for Mdot qd.
    """
    tri = n * (n + 1) // 2
    coefficients = rows = flops = 0
    for quantity, _d, nrows, edges, nnz in groups:
        if quantity == "C" and lagrangian:
            continue
        coefficients += nnz
        rows += nrows
        if quantity == "J" and lagrangian:
            flops += 10 * edges + 6 * nnz
        else:
            flops += edges + 2 * nnz
    flops += 4 * tri + (4 * tri if lagrangian else 2 * n * tri)
    return Cost(coefficients, rows, flops)
