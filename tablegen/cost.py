"""Counting the arithmetic of one table evaluation, for comparison with the seed's CSM and RNEA counts.

Counted from the evaluation algorithm in ``client.interpolation`` and ``client.table`` for one state:

- dense groups (harmonic, polynomial axes) contract one axis at a time: contracting an axis of ``N``
  points over ``R`` remaining values costs ``N R`` multiplications and ``(N - 1) R`` additions;
- multilinear groups sum ``K = 2^d`` corners: ``(d - 1) K`` multiplications for the corner weights, then
  ``K E`` multiplications and ``(K - 1) E`` additions for ``E`` entries;
- per-axis weights: a harmonic axis of ``N`` points takes ``2 N`` sines, ``N`` divisions (counted as
  multiplications) and ``3 N`` additions; a polynomial axis ``N (N - 1)`` multiplications and as many
  additions; a linear axis 2 multiplications and 3 additions; each distinct axis is counted once;
- assembly: ``J qdd`` (``n^2`` multiplications, ``n^2`` additions with G), the velocity products
  (``n(n+1)/2`` products ``qd_j qd_k``, the ``n(n-1)/2`` off-diagonal ones doubled), ``C_i`` times them
  (``n * n(n+1)/2`` multiplications and as many additions), and friction (``n`` multiplications, ``2 n``
  additions).

Sines are reported apart from multiplications and additions.
"""

from __future__ import annotations

import math
from typing import NamedTuple

from client.table import Table

__all__ = ["OperationCount", "count_operations"]


class OperationCount(NamedTuple):
    """Arithmetic of one evaluation.

    Attributes:
        multiplications: multiplications and divisions.
        additions: additions and subtractions.
        sines: sine evaluations (harmonic axis weights).
    """

    multiplications: int
    additions: int
    sines: int


def count_operations(table: Table, include_assembly: bool = True) -> OperationCount:
    """Count the arithmetic of one ``table.torque`` evaluation (see the module docstring)."""
    mults = adds = sines = 0
    seen = set()
    for g in table.groups:
        e = len(g.entries)
        for a in g.axes:
            key = (a.joint, a.rule, a.points, a.lower, a.upper)
            if key in seen:
                continue
            seen.add(key)
            if a.rule == "harmonic":
                sines += 2 * a.points
                mults += a.points
                adds += 3 * a.points
            elif a.rule == "polynomial":
                mults += a.points * (a.points - 1)
                adds += a.points * (a.points - 1)
            else:
                mults += 2
                adds += 3
        if not g.axes:
            continue
        if all(a.rule != "linear" for a in g.axes):
            rest = math.prod(a.points for a in g.axes) * e
            for a in g.axes:
                rest //= a.points
                mults += a.points * rest
                adds += (a.points - 1) * rest
        else:
            d = len(g.axes)
            k = 2**d
            mults += (d - 1) * k + k * e
            adds += (k - 1) * e
    if include_assembly:
        n = table.dof
        tri = n * (n + 1) // 2
        mults += n * n + tri + (tri - n) + n * tri + n
        adds += n * n + n * tri + 2 * n
    return OperationCount(mults, adds, sines)
