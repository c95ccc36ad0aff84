"""A real number that counts the arithmetic done with it.

Operations between two plain floats are not counted: they are constants of the chain (link parameters,
masses), which any of the formulations would fold before run time. Operations that involve a
:class:`Counted` value are counted as they happen: ``+`` and ``-`` as additions, ``*`` and ``/`` as
multiplications, :func:`sin` and :func:`cos` as trigonometric evaluations. As in a hand derivation, an
operation with an exact constant 0 or 1 (x * 0, x * 1, x + 0) costs nothing, and a sign change is free.
"""

from __future__ import annotations

import math
from contextlib import contextmanager
from dataclasses import dataclass

__all__ = ["Counted", "OperationCount", "constant_trig", "cos", "count", "sin", "value"]


@dataclass
class OperationCount:
    """Operations counted while :func:`count` was active."""

    multiplications: int = 0
    additions: int = 0
    trig: int = 0


_active: list[OperationCount] = []


def _tick(kind: str) -> None:
    for c in _active:
        setattr(c, kind, getattr(c, kind) + 1)


@contextmanager
def count():
    """Count the operations on :class:`Counted` values inside the block; yields an :class:`OperationCount`."""
    c = OperationCount()
    _active.append(c)
    try:
        yield c
    finally:
        _active.remove(c)


def _v(x):
    return x.v if isinstance(x, Counted) else x


class Counted:
    """A float whose arithmetic is counted (see the module)."""

    __slots__ = ("v",)

    def __init__(self, v: float):
        self.v = float(v)

    def __repr__(self) -> str:
        return f"Counted({self.v!r})"

    def __add__(self, o):
        if not isinstance(o, Counted) and o == 0:
            return self
        _tick("additions")
        return Counted(self.v + _v(o))

    __radd__ = __add__

    def __sub__(self, o):
        if not isinstance(o, Counted) and o == 0:
            return self
        _tick("additions")
        return Counted(self.v - _v(o))

    def __rsub__(self, o):
        if o == 0:
            return -self
        _tick("additions")
        return Counted(o - self.v)

    def __mul__(self, o):
        if not isinstance(o, Counted):
            if o == 0:
                return 0.0
            if o == 1:
                return self
            if o == -1:
                return -self
        _tick("multiplications")
        return Counted(self.v * _v(o))

    __rmul__ = __mul__

    def __truediv__(self, o):
        if not isinstance(o, Counted) and o == 1:
            return self
        _tick("multiplications")
        return Counted(self.v / _v(o))

    def __rtruediv__(self, o):
        _tick("multiplications")
        return Counted(o / self.v)

    def __neg__(self):
        return Counted(-self.v)

    def __float__(self) -> float:
        return self.v


def sin(x):
    """sin, counted as one trigonometric evaluation when ``x`` is counted."""
    if isinstance(x, Counted):
        _tick("trig")
        return Counted(math.sin(x.v))
    return math.sin(x)


def cos(x):
    """cos, counted as one trigonometric evaluation when ``x`` is counted."""
    if isinstance(x, Counted):
        _tick("trig")
        return Counted(math.cos(x.v))
    return math.cos(x)


def constant_trig(angle: float) -> tuple[float, float]:
    """cos and sin of a constant angle, exact where they are 0 or +-1 (a hand derivation's 90 degrees)."""
    c, s = math.cos(angle), math.sin(angle)
    snap = lambda x: float(round(x)) if abs(x - round(x)) < 1e-15 else x  # noqa: E731
    return snap(c), snap(s)


def value(x) -> float:
    """The plain float of a counted or constant number."""
    return _v(x)


# ---- small vector and matrix helpers over counted numbers (lists), which skip nothing but exact zeros ----


def add(*terms):
    """The sum of ``terms``, left to right; 0.0 for none."""
    out = 0.0
    for t in terms:
        out = t if (not isinstance(out, Counted) and out == 0) else out + t
    return out


def dot(a, b):
    """The dot product of two sequences."""
    return add(*(x * y for x, y in zip(a, b, strict=True)))


def vadd(a, b):
    return [x + y for x, y in zip(a, b, strict=True)]


def vsub(a, b):
    return [x - y for x, y in zip(a, b, strict=True)]


def scale(s, a):
    return [s * x for x in a]


def cross(a, b):
    return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]


def matvec(m, v):
    return [dot(row, v) for row in m]


def tmatvec(m, v):
    """m^T v."""
    return [dot([m[r][c] for r in range(len(m))], v) for c in range(len(m[0]))]


def matmul(a, b):
    cols = list(zip(*b, strict=True))
    return [[dot(row, col) for col in cols] for row in a]


def transpose(m):
    return [list(r) for r in zip(*m, strict=True)]
