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

The compiled evaluator (``algorithm="compiled"``) evaluates harmonic and polynomial groups from their
sparse basis coefficients instead: per axis, the basis ``[1, cos q, sin q, cos 2q, sin 2q]`` (one sine and
one cosine, counted as sines, then 4 multiplications and 2 additions per further harmonic) or
``[1, t, t^2]`` (``N - 1`` multiplications); per group, the products of the axes' basis values (one
multiplication each), then one multiply-add per stored non-zero coefficient.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from csm.client.table import Table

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


def count_operations(
    table: Table, include_assembly: bool = True, algorithm: str = "reference"
) -> OperationCount:
    """Count the arithmetic of one ``table.torque`` evaluation (see the module docstring).

    Args:
        table: the table.
        include_assembly: count the torque assembly too, not only the interpolation.
        algorithm: ``reference`` (the numpy evaluator) or ``compiled`` (sparse coefficients).
    """
    if algorithm == "compiled":
        return _count_compiled(table, include_assembly)
    mults = adds = sines = 0
    for a in _distinct_axes(table):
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
    for g in table.groups:
        e = len(g.entries)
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
    m, a = _assembly(table) if include_assembly else (0, 0)
    return OperationCount(mults + m, adds + a, sines)


def _distinct_axes(table: Table):
    # Weights are computed once per distinct axis and shared by the groups on it.
    seen = set()
    for g in table.groups:
        for a in g.axes:
            if a not in seen:
                seen.add(a)
                yield a


def _assembly(table: Table) -> tuple[int, int]:
    n = table.dof
    tri = n * (n + 1) // 2
    return n * n + tri + (tri - n) + n * tri + n, n * n + n * tri + 2 * n


def _count_compiled(table: Table, include_assembly: bool) -> OperationCount:
    from csm.client._compiled import _sparse_coefficients

    mults = adds = sines = 0
    for a in _distinct_axes(table):
        if a.rule == "harmonic":
            sines += 2
            mults += 4 * ((a.points - 1) // 2 - 1)
            adds += 2 * ((a.points - 1) // 2 - 1)
        elif a.rule == "polynomial":
            mults += a.points - 1
        else:
            mults += 2
            adds += 3
    corners_formed = set()  # multilinear groups on the same axes share their corner weights
    for g in table.groups:
        if g.axes and g.axes[0].rule == "linear":
            d, e = len(g.axes), len(g.entries)
            k = 2**d
            if g.axes not in corners_formed:
                corners_formed.add(g.axes)
                mults += (d - 1) * k
            mults += k * e
            adds += (k - 1) * e
            continue
        vals, rows, _, _ = _sparse_coefficients(g.axes, np.asarray(g.values, dtype=np.float64))
        # the basis products that have coefficients: rows in lexicographic order, each reusing the partial
        # product of the leading factors it shares with the row before (the first factor costs nothing)
        d = len(g.axes)
        if d and len(rows):
            digits = np.stack(np.unravel_index(rows, [a.points for a in g.axes]), axis=1)
            shared = np.zeros(len(rows), dtype=np.int64)
            if len(rows) > 1:
                shared[1:] = np.cumprod(digits[1:] == digits[:-1], axis=1).sum(axis=1)
            mults += int(np.sum(d - np.maximum(shared, 1)))
        mults += len(vals)
        adds += len(vals)
    m, a = _assembly(table) if include_assembly else (0, 0)
    return OperationCount(mults + m, adds + a, sines)
