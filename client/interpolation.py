"""Per-axis interpolation rules and the tensor-product evaluation of one sampled term.

A term is sampled on a tensor grid over its own axes. Each axis has a rule that turns a coordinate into a
few node indices and weights; the term's value is the weighted sum over the corner products. The rules:

- ``linear``: multilinear interpolation, nodes ``lower + k h`` for ``k = 0..N-1`` with
  ``h = (upper - lower) / (N - 1)``; periodic axes use ``N`` nodes ``lower + k (2 pi / N)`` and wrap.
- ``harmonic``: trigonometric interpolation on a periodic grid of odd ``N`` nodes over one turn; exact
  for trigonometric polynomials of degree ``<= (N - 1) / 2``.
- ``polynomial``: Lagrange interpolation through ``N`` uniform nodes over ``[lower, upper]``; exact for
  polynomials of degree ``<= N - 1``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .errors import RangeError

__all__ = ["EXTRAPOLATION", "RULES", "Axis", "evaluate_group"]

RULES = ("linear", "harmonic", "polynomial")
# What an open axis does with a coordinate outside [lower, upper]: refuse it, hold the end value, or
# continue the interpolant (a polynomial axis then stays exact for polynomials of its degree).
EXTRAPOLATION = ("error", "clamp", "extend")
TWO_PI = 2.0 * math.pi
# Positions this close to a range end are clamped rather than refused: round-off, not a real excursion.
_RANGE_SLACK = 1e-9


@dataclass(frozen=True)
class Axis:
    """One axis of a term's grid.

    Attributes:
        joint: index of the joint (0-based, in table joint order) this axis samples.
        rule: one of :data:`RULES`.
        points: number of nodes.
        lower: first node [rad or m].
        upper: last node for open axes; ``lower + 2 pi`` (one period) for periodic ones [rad or m].
        periodic: whether the axis wraps around.
        name: joint name, for error messages.
        extrapolate: policy of an open axis outside its range, one of :data:`EXTRAPOLATION`.
    """

    joint: int
    rule: str
    points: int
    lower: float
    upper: float
    periodic: bool
    name: str = ""
    extrapolate: str = "error"

    def __post_init__(self) -> None:
        if self.rule not in RULES:
            raise ValueError(f"axis rule {self.rule!r} not one of {RULES}")
        if self.points < (1 if self.periodic else 2):
            raise ValueError(
                f"axis for joint {self.name!r} has {self.points} points, too few for {self.rule}"
            )
        if not self.upper > self.lower:
            raise ValueError(f"axis for joint {self.name!r} has empty range [{self.lower}, {self.upper}]")
        if self.rule == "harmonic" and (not self.periodic or self.points % 2 == 0):
            raise ValueError(
                f"harmonic axis for joint {self.name!r} must be periodic with an odd point count"
            )
        if self.extrapolate not in EXTRAPOLATION:
            raise ValueError(
                f"axis for joint {self.name!r}: extrapolate {self.extrapolate!r} not one of {EXTRAPOLATION}"
            )
        if self.rule == "polynomial" and self.periodic:
            raise ValueError(f"polynomial axis for joint {self.name!r} cannot be periodic")

    @property
    def nodes(self) -> np.ndarray:
        """Node coordinates [rad or m], shape ``(points,)``."""
        k = np.arange(self.points, dtype=np.float64)
        if self.periodic:
            return self.lower + k * (TWO_PI / self.points)
        return self.lower + k * ((self.upper - self.lower) / (self.points - 1))

    def to_json(self) -> dict:
        """The axis as stored in a table header."""
        return {
            "joint": self.joint,
            "name": self.name,
            "rule": self.rule,
            "points": self.points,
            "lower": self.lower,
            "upper": self.upper,
            "periodic": self.periodic,
            "extrapolate": self.extrapolate,
        }

    @classmethod
    def from_json(cls, d: dict) -> Axis:
        """Build an axis from its header form."""
        return cls(
            joint=int(d["joint"]),
            rule=str(d["rule"]),
            points=int(d["points"]),
            lower=float(d["lower"]),
            upper=float(d["upper"]),
            periodic=bool(d["periodic"]),
            name=str(d.get("name", "")),
            extrapolate=str(d.get("extrapolate", "error")),
        )

    def weights(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Node indices and weights for coordinates ``x``.

        Args:
            x: coordinates along this axis [rad or m], shape ``(B,)``.

        Returns:
            ``(idx, w)``, both of shape ``(B, K)``: the value at ``x`` is ``sum_k w[:, k] * v[idx[:, k]]``.

        Raises:
            RangeError: ``x`` lies outside an open axis whose policy is ``error``.
        """
        if self.periodic:
            t = np.mod(x - self.lower, TWO_PI) * (self.points / TWO_PI)
        else:
            span = self.upper - self.lower
            if self.extrapolate != "extend":
                slack = _RANGE_SLACK * max(1.0, span)
                bad = (x < self.lower - slack) | (x > self.upper + slack)
                if self.extrapolate == "error" and np.any(bad):
                    v = float(np.asarray(x)[bad][0])
                    rng = f"[{self.lower:.6g}, {self.upper:.6g}]"
                    raise RangeError(f"joint {self.name!r} q={v:.6g} outside table range {rng}")
                x = np.clip(x, self.lower, self.upper)
            t = (x - self.lower) * ((self.points - 1) / span)
        if self.rule == "linear":
            return self._linear(t)
        if self.rule == "harmonic":
            return self._harmonic(t)
        return self._polynomial(t)

    def _linear(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n = self.points
        i = np.floor(t).astype(np.int64)
        if self.periodic:
            f = t - i
            i %= n
            j = (i + 1) % n
        else:
            i = np.clip(i, 0, n - 2)
            f = t - i  # outside [0, 1] only when extending past the ends
            j = i + 1
        return np.stack([i, j], axis=1), np.stack([1.0 - f, f], axis=1)

    def _harmonic(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        # Periodic Dirichlet kernel for odd N: sin(pi d) / (N sin(pi d / N)), d = t - k. For odd N it has
        # period N in d, so d is first wrapped into [-N/2, N/2): near a node the ratio is then of two small,
        # accurately computed numbers instead of two cancelling ones.
        n = self.points
        k = np.arange(n)
        d = t[:, None] - k[None, :]
        d = np.mod(d + 0.5 * n, n) - 0.5 * n
        at_node = np.abs(d) < 1e-12
        safe = np.where(at_node, 1.0, d)
        w = np.sin(math.pi * safe) / (n * np.sin((math.pi / n) * safe))
        # Snap exactly onto a node so that nodes are reproduced bit for bit.
        hit = at_node.any(axis=1)
        if hit.any():
            w[hit] = at_node[hit].astype(np.float64)
        return np.broadcast_to(k, w.shape), w

    def _polynomial(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n = self.points
        k = np.arange(n, dtype=np.float64)
        w = np.ones((t.shape[0], n))
        for m in range(n):
            for j in range(n):
                if j != m:
                    w[:, m] *= (t - k[j]) / (k[m] - k[j])
        idx = np.broadcast_to(np.arange(n), w.shape)
        return idx, w


# Upper bound on gathered elements per chunk, to keep batch evaluation's memory flat.
_CHUNK_ELEMENTS = 1 << 22


def evaluate_group(
    axes: tuple[Axis, ...], values: np.ndarray, q: np.ndarray, cache: dict | None = None
) -> np.ndarray:
    """Evaluate one sampled term group at a batch of configurations.

    Args:
        axes: the group's axes, in the order of ``values``' leading dimensions.
        values: samples, shape ``(*[a.points for a in axes], E)`` for ``E`` entries.
        q: joint positions, shape ``(B, n)`` [rad or m].
        cache: axis -> weights at ``q``, shared by the groups of one evaluation (groups share axes).

    Returns:
        Interpolated entries, shape ``(B, E)``.
    """
    b = q.shape[0]
    e = values.shape[-1]
    if not axes:
        return np.broadcast_to(np.asarray(values, dtype=np.float64), (b, e)).copy()
    if cache is None:
        cache = {}
    per_axis = []
    for a in axes:
        if a not in cache:
            cache[a] = a.weights(q[:, a.joint])
        per_axis.append(cache[a])
    if all(a.rule != "linear" for a in axes):
        return _contract(values, [w for _, w in per_axis])
    return _gather(axes, values, per_axis)


def _contract(values: np.ndarray, weights: list[np.ndarray]) -> np.ndarray:
    # Every node carries weight: contract one axis at a time, first axis first, as matrix products.
    b = weights[0].shape[0]
    rest = values.size // values.shape[0]
    step = max(1, _CHUNK_ELEMENTS // max(1, rest))
    out = np.empty((b, values.shape[-1]), dtype=np.float64)
    flat = values.reshape(values.shape[0], -1)
    for s in range(0, b, step):
        sl = slice(s, s + step)
        acc = weights[0][sl] @ flat  # (b, rest)
        for w in weights[1:]:
            acc = np.einsum("bk,bkr->br", w[sl], acc.reshape(acc.shape[0], w.shape[1], -1))
        out[sl] = acc
    return out


def _gather(axes: tuple[Axis, ...], values: np.ndarray, per_axis) -> np.ndarray:
    # Few nodes carry weight (multilinear): gather the 2^d corner values of each state.
    b = per_axis[0][0].shape[0]
    e = values.shape[-1]
    flat_values = values.reshape(-1, e)
    corners = math.prod(w.shape[1] for _, w in per_axis)
    step = max(1, _CHUNK_ELEMENTS // max(1, corners * e))
    out = np.empty((b, e), dtype=np.float64)
    for s in range(0, b, step):
        sl = slice(s, s + step)
        m = min(step, b - s)
        flat = np.zeros((m, 1), dtype=np.int64)
        weight = np.ones((m, 1), dtype=np.float64)
        for axis, (idx, w) in zip(axes, per_axis, strict=True):
            flat = (flat[:, :, None] * axis.points + idx[sl, None, :]).reshape(m, -1)
            weight = (weight[:, :, None] * w[sl, None, :]).reshape(m, -1)
        out[sl] = np.einsum("bp,bpe->be", weight, flat_values[flat])
    return out
