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

from collections import defaultdict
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


def _derivatives(j_groups, n: int) -> dict:
    """``d_k J_e`` as ``{(k, e): {key: coefficient}}``.

    A key is the ``(joint, basis index)`` of each factor that is not 1, in joint order.
    """
    out: dict = defaultdict(lambda: defaultdict(float))
    for entries, axes, coef in j_groups:
        joints = [a.joint for a in axes]
        colptr = np.asarray(coef.colptr)
        for i, e in enumerate(entries):
            for k in range(int(colptr[i]), int(colptr[i + 1])):
                row = [int(x) for x in coef.digits[int(coef.rowidx[k])]]
                c = float(coef.vals[k])
                for a, ax in enumerate(axes):
                    t = row[a]
                    if t == 0:
                        continue
                    if ax.rule == "harmonic":  # cos(mx) at 2m - 1, sin(mx) at 2m
                        m = (t + 1) // 2
                        nt, f = (t + 1, -m) if t % 2 else (t - 1, m)
                    else:
                        nt, f = t - 1, t * (ax.points - 1) / (ax.upper - ax.lower)
                    key = tuple(
                        (joints[b], nt if b == a else row[b])
                        for b in range(len(axes))
                        if (nt if b == a else row[b])
                    )
                    out[(joints[a], int(e))][key] += c * f
    return out


def stored_c_cost(j_groups, c_plans, n: int) -> list[tuple]:
    """Each stored C group's ``(quantity, d, nrows, edges, nnz)``, from J's coefficients (nothing sampled).

    Args:
        j_groups: J's groups as ``(entries, axes, Coefficients)``.
        c_plans: the C groups a stored table would have (``tablegen.grid.GroupPlan``).
        n: joints.
    """
    tri = n * (n + 1) // 2
    pk = _lagrange._pack_index(n)
    iu = np.triu_indices(n)
    dm = _derivatives(j_groups, n)
    empty: dict = {}
    out = []
    for plan in c_plans:
        joints = [a.joint for a in plan.axes]
        coefficients = []
        for e in plan.entries:
            i, q = divmod(int(e), tri)
            j, k = int(iu[0][q]), int(iu[1][q])
            total: dict = defaultdict(float)
            for src, sign in (((k, pk[i, j]), 0.5), ((j, pk[i, k]), 0.5), ((i, pk[j, k]), -0.5)):
                for key, v in dm.get((src[0], int(src[1])), empty).items():
                    total[key] += sign * v
            coefficients.append(total)
        biggest = max((abs(v) for c in coefficients for v in c.values()), default=0.0)
        keep = [
            {key: v for key, v in c.items() if abs(v) > _ZERO * max(biggest, 1e-300)} for c in coefficients
        ]
        rows = sorted({key for c in keep for key in c}, key=lambda key: [dict(key).get(j, 0) for j in joints])
        digits = np.array([[dict(key).get(j, 0) for j in joints] for key in rows], dtype=np.int64).reshape(
            len(rows), len(joints)
        )
        out.append(("C", len(joints), len(rows), edges(digits), sum(len(c) for c in keep)))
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
