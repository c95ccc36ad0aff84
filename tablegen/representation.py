"""Choosing a table's representation: the velocity terms stored (C_i sampled) or from J (lagrangian).

Both are exact. What differs is the work of one evaluation, counted as ``client._lagrange.cost`` counts it:
the stored representation forms each group's basis products (one multiplication per factor not shared with
the row before) and one multiply-add per coefficient, then contracts the C_i with the velocity products; the
lagrangian one carries each J row's derivative forward and its gradient backward, three multiply-adds per J
coefficient, and no C at all.

The stored C's coefficients are known before any C is sampled: C_ijk = 1/2 (d_k J_ij + d_j J_ik - d_i J_jk),
and the derivative of a basis product is a product of the same basis (d cos(mx) = -m sin(mx),
d sin(mx) = m cos(mx), d t^m / dx = m t^(m-1) (N - 1) / span). So J's coefficients give C's, on the axes the
stored table would group them on, with no sampling: C is sampled only when the stored representation is the
cheaper.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
from csm.client import _compiled, _lagrange

__all__ = ["REPRESENTATIONS", "Choice", "c_samples", "choose", "edges", "j_coefficients"]

#: What ``build_table(representation=...)`` takes: ``auto`` picks the cheaper of the other two.
REPRESENTATIONS = ("auto", "stored", "lagrangian")
_ZERO = 1e-14  # as the compiled plan drops round-off of exact zeros (client/_compiled.py)


class Choice(SimpleNamespace):
    """The representation chosen and the costs it was chosen by (``client._lagrange.Cost`` each)."""


def edges(digits: np.ndarray) -> int:
    """Factors multiplied to form the rows ``digits`` ``(nrows, d)``, in order, shared prefixes reused."""
    if len(digits) == 0:
        return 0
    d = digits.shape[1]
    equal = digits[1:] == digits[:-1]
    shared = np.concatenate([[0], np.cumprod(equal, axis=1).sum(axis=1)]) if d else np.zeros(len(digits))
    return int((d - shared).sum())


def j_coefficients(plan, values: np.ndarray):
    """A sampled group's coefficient form (``client._compiled.Coefficients``)."""
    return _compiled.coefficients(SimpleNamespace(values=values, axes=plan.axes, entries=plan.entries))


def _derivatives(j_groups, n: int):
    """Every J coefficient's derivative along each joint of its group: ``d_k J_e``'s terms, as arrays.

    Returns:
        ``(joint, entry, key, value, keys)``: for each term, the joint ``k`` it is the derivative along, the
        packed J entry ``e``, the index of its basis product in ``keys`` ``(K, n)`` (each joint's basis index,
        0 where the factor is 1) and its coefficient. A term is ``c f`` of one coefficient ``c`` (``f`` from
        ``d cos(mx) = -m sin(mx)``, ``d sin(mx) = m cos(mx)``, ``d t^m = m t^(m-1) (N - 1) / span``): the
        derivative along one axis maps distinct basis indices to distinct ones, so no two coefficients of an
        entry meet in one term.
    """
    joint, entry, digits, value = [], [], [], []
    for entries, axes, coef in j_groups:
        vals = np.asarray(coef.vals, dtype=np.float64)
        if not axes or not len(vals):
            continue
        col = np.repeat(np.arange(len(entries)), np.diff(np.asarray(coef.colptr, dtype=np.int64)))
        e = np.asarray(entries, dtype=np.int64)[col]
        rows = np.asarray(coef.digits, dtype=np.int64)[np.asarray(coef.rowidx, dtype=np.int64)]
        full = np.zeros((len(vals), n), dtype=np.int64)
        full[:, [a.joint for a in axes]] = rows
        for a, ax in enumerate(axes):
            sel = rows[:, a] != 0
            t = rows[sel, a]
            if ax.rule == "harmonic":  # cos(mx) at 2m - 1, sin(mx) at 2m
                odd = t % 2 == 1
                m = (t + 1) // 2
                nt, f = np.where(odd, t + 1, t - 1), np.where(odd, -m, m)
            else:
                nt, f = t - 1, t * (ax.points - 1) / (ax.upper - ax.lower)
            moved = full[sel]
            moved[:, ax.joint] = nt
            joint.append(np.full(len(t), ax.joint, dtype=np.int64))
            entry.append(e[sel])
            digits.append(moved)
            value.append(vals[sel] * f)
    if not joint:
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty, empty, np.zeros(0), np.zeros((0, n), dtype=np.int64)
    digits = np.concatenate(digits)
    base = int(digits.max()) + 1
    if base**n < 2**62:  # each basis product as one integer: a sort of integers, not of rows
        codes = digits @ (base ** np.arange(n, dtype=np.int64))
        _, first, key = np.unique(codes, return_index=True, return_inverse=True)
        keys = digits[first]
    else:
        keys, key = np.unique(digits, axis=0, return_inverse=True)
    return np.concatenate(joint), np.concatenate(entry), key.ravel(), np.concatenate(value), keys


def _ranges(starts: np.ndarray, stops: np.ndarray) -> np.ndarray:
    """The indices ``starts[i]:stops[i]`` of every ``i``, concatenated."""
    lengths = stops - starts
    out = np.arange(int(lengths.sum()), dtype=np.int64)
    return out - np.repeat(np.cumsum(lengths) - lengths - starts, lengths)


def stored_c_cost(j_groups, c_plans, n: int) -> list[tuple]:
    """Each stored C group's ``(quantity, d, nrows, edges, nnz)``, from J's coefficients (nothing sampled).

    ``C_ijk = 1/2 (d_k J_ij + d_j J_ik - d_i J_jk)``, each coefficient summed over the three in that order,
    and kept above ``1e-14`` of the group's largest, as the compiled plan keeps a sampled group's.

    Args:
        j_groups: J's groups as ``(entries, axes, Coefficients)``.
        c_plans: the C groups a stored table would have (``tablegen.grid.GroupPlan``).
        n: joints.
    """
    tri = n * (n + 1) // 2
    pk = _lagrange._pack_index(n)
    iu = np.triu_indices(n)
    joint, entry, key, value, keys = _derivatives(j_groups, n)
    order = np.argsort(joint * tri + entry, kind="stable")
    sid = (joint * tri + entry)[order]
    key, value = key[order], value[order]
    out = []
    for plan in c_plans:
        joints = [a.joint for a in plan.axes]
        e = np.asarray(plan.entries, dtype=np.int64)
        i, q = np.divmod(e, tri)
        j, k = iu[0][q], iu[1][q]
        # the three sources of each entry, in order: d_k J_ij, d_j J_ik, d_i J_jk
        src = np.stack([k * tri + pk[i, j], j * tri + pk[i, k], i * tri + pk[j, k]], axis=1).ravel()
        starts, stops = np.searchsorted(sid, src, "left"), np.searchsorted(sid, src, "right")
        at = _ranges(starts, stops)
        count = stops - starts
        pos = np.repeat(np.repeat(np.arange(len(e)), 3), count)
        source = np.repeat(np.tile(np.arange(3), len(e)), count)
        sign = np.array([0.5, 0.5, -0.5])[source]
        terms = sign * value[at]
        by = np.lexsort((source, key[at], pos))  # entry, then basis product, then source
        pos, code, terms = pos[by], key[at][by], terms[by]
        first = np.flatnonzero(np.concatenate([[True], (pos[1:] != pos[:-1]) | (code[1:] != code[:-1])]))
        if len(terms):
            sums = np.add.reduceat(terms, first)
            codes = code[first]
        else:
            sums, codes = np.zeros(0), np.zeros(0, dtype=np.int64)
        biggest = float(np.abs(sums).max(initial=0.0))
        kept = np.abs(sums) > _ZERO * max(biggest, 1e-300)
        used = np.unique(codes[kept])
        digits = keys[used][:, joints].reshape(len(used), len(joints))
        digits = digits[np.lexsort(digits.T[::-1])] if len(joints) else digits
        out.append(("C", len(joints), len(used), edges(digits), int(kept.sum())))
    return out


def c_samples(j_groups, n: int, qs: np.ndarray, entries) -> np.ndarray:
    """A stored C group's samples from J's coefficients: the Christoffel symbols of J at ``qs`` ``(P, n)``.

    Exact to round-off, as Pinocchio's would be (the build verifies the table against ``rnea`` either way),
    and with no Coriolis matrix computed.

    Returns:
        ``(P, len(entries))``, entries of the packed C.
    """
    out = np.empty((len(qs), len(entries)))
    for s in range(0, len(qs), 256):  # bounded memory: each J row's derivatives, (P, rows, d)
        _, dm = _lagrange.mass_and_derivatives(j_groups, n, qs[s : s + 256])
        out[s : s + 256] = _lagrange.christoffel(dm, n).reshape(len(dm), -1)[:, list(entries)]
    return out


def choose(requested: str, n: int, g_groups, j_groups, c_plans) -> Choice:
    """The representation of a table: ``requested``, or for ``auto`` the cheaper evaluation.

    Args:
        requested: one of :data:`REPRESENTATIONS`.
        n: joints.
        g_groups: the robot's G groups as ``(entries, axes, Coefficients)``.
        j_groups: its J groups, the same way.
        c_plans: the C groups a stored table would have.

    Returns:
        :class:`Choice` with ``representation``, and for ``auto`` the ``stored`` and ``lagrangian`` costs.
    """
    if requested not in REPRESENTATIONS:
        raise ValueError(f"representation {requested!r} not one of {REPRESENTATIONS}")
    if n < 2 and requested == "lagrangian":
        raise ValueError("the lagrangian representation needs 2 joints or more")
    if requested != "auto":
        return Choice(representation=requested, stored=None, lagrangian=None)
    if n < 2:
        return Choice(representation="stored", stored=None, lagrangian=None)

    def rows(quantity, groups):
        return [
            (quantity, len(axes), len(c.digits), edges(np.asarray(c.digits)), len(c.vals))
            for _, axes, c in groups
        ]

    own = rows("G", g_groups) + rows("J", j_groups)
    stored = _lagrange.cost(own + stored_c_cost(j_groups, c_plans, n), n, False)
    lagrangian = _lagrange.cost(own, n, True)
    best = "lagrangian" if lagrangian.flops < stored.flops else "stored"
    return Choice(representation=best, stored=stored, lagrangian=lagrangian)
