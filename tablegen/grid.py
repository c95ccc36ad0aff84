"""Which joints each coefficient depends on, and the grid each group of coefficients is sampled on."""

from __future__ import annotations

import math
from collections import defaultdict
from dataclasses import dataclass

import numpy as np
from csm.client.interpolation import EXTRAPOLATION, Axis
from csm.client.tablefile import QUANTITIES, Joint, packed_size

from .errors import BuildError
from .sampler import Sampler

__all__ = ["MODES", "GroupPlan", "axis_for", "detect_dependencies", "plan_groups", "probe"]

MODES = ("exact", "grid")
# Points per axis in exact mode: trigonometric degree 2 (J, C) or 1 (G) per revolute angle,
# polynomial degree 2 (J, C) or 1 (G) per prismatic position.
_EXACT_POINTS = {"revolute": {"G": 3, "J": 5, "C": 5}, "prismatic": {"G": 2, "J": 3, "C": 3}}


@dataclass(frozen=True)
class GroupPlan:
    """Entries of one quantity that share a dependency set, and the axes to sample them on."""

    quantity: str
    entries: tuple[int, ...]
    axes: tuple[Axis, ...]

    @property
    def tensor(self) -> str:
        """Tensor name in the file, e.g. ``J.1-2-3`` (joint indices) or ``G.const``."""
        return f"{self.quantity}." + ("-".join(str(a.joint) for a in self.axes) or "const")


def _offsets(n: int) -> dict[str, slice]:
    out, start = {}, 0
    for k in QUANTITIES:
        out[k] = slice(start, start + packed_size(k, n))
        start += packed_size(k, n)
    return out


def detect_dependencies(
    sampler: Sampler, joints: tuple[Joint, ...], samples: int = 12, seed: int = 0, rtol: float = 1e-10
) -> np.ndarray:
    """Find, numerically, which joints each packed coefficient depends on.

    At random configurations, each joint in turn is moved to a random other position; an entry depends on
    that joint when it changes by more than ``rtol`` times the largest magnitude of its quantity. No chain
    structure is assumed.

    Returns:
        Boolean array, shape ``(width, n)``: ``deps[e, j]`` is true when entry ``e`` depends on joint ``j``.
    """
    return probe(sampler, joints, list(_offsets(len(joints)).values()), samples, seed, rtol)[0]


def probe(
    sampler,
    joints: tuple[Joint, ...],
    blocks: list[slice],
    samples: int = 12,
    seed: int = 0,
    rtol: float = 1e-10,
) -> tuple[np.ndarray, np.ndarray]:
    """Dependencies ``(width, n)`` and non-zero entries ``(width,)`` of ``sampler``'s entries.

    As :func:`detect_dependencies`, relative to the largest magnitude of each entry's block of ``blocks``;
    ``sampler`` has ``many(qs)`` and ``width``.
    """
    rng = np.random.default_rng(seed)
    n = len(joints)
    lo = np.array([j.lower for j in joints])
    hi = np.array([j.upper for j in joints])
    base = rng.uniform(lo, hi, size=(samples, n))
    f0 = sampler.many(base)
    diffs = np.zeros((sampler.width, n))
    for j in range(n):
        moved = base.copy()
        moved[:, j] = rng.uniform(lo[j], hi[j], size=samples)
        diffs[:, j] = np.abs(sampler.many(moved) - f0).max(axis=0)
    scale = np.empty(sampler.width)
    for sl in blocks:
        scale[sl] = max(float(np.abs(f0[:, sl]).max()), 1e-300)
    return diffs > rtol * scale[:, None], np.abs(f0).max(axis=0) > rtol * scale


def axis_for(
    joint: Joint, index: int, quantity: str, mode: str, points: int, extrapolate: str = "error"
) -> Axis:
    """The grid axis of one joint for one quantity.

    Exact mode: a periodic harmonic axis for revolute and continuous joints, a polynomial axis over the
    joint range for prismatic ones. Grid mode: a multilinear axis of ``points`` nodes over the joint range,
    periodic when the joint is continuous or its range spans a full turn. ``extrapolate`` is the policy of
    open (non-periodic) axes outside their range.
    """
    revolute = joint.type in ("revolute", "continuous")
    full_turn = joint.type == "continuous" or (revolute and joint.upper - joint.lower >= 2 * math.pi - 1e-9)
    if mode == "exact":
        if revolute:
            return Axis(
                index,
                "harmonic",
                _EXACT_POINTS["revolute"][quantity],
                joint.lower,
                joint.lower + 2 * math.pi,
                True,
                joint.name,
            )
        return Axis(
            index,
            "polynomial",
            _EXACT_POINTS["prismatic"][quantity],
            joint.lower,
            joint.upper,
            False,
            joint.name,
            extrapolate,
        )
    if mode == "grid":
        if full_turn:
            return Axis(index, "linear", points, joint.lower, joint.lower + 2 * math.pi, True, joint.name)
        return Axis(index, "linear", points, joint.lower, joint.upper, False, joint.name, extrapolate)
    raise BuildError(f"mode {mode!r} not one of {MODES}")


def plan_groups(
    deps: np.ndarray, joints: tuple[Joint, ...], mode: str, points: int, extrapolate: str = "error"
) -> list[GroupPlan]:
    """Group the entries of each quantity by dependency set, and give each group its axes."""
    if extrapolate not in EXTRAPOLATION:
        raise BuildError(f"extrapolate {extrapolate!r} not one of {EXTRAPOLATION}")
    if mode == "grid" and points < 2:
        raise BuildError(f"--points {points} too few for grid mode; need at least 2")
    n = len(joints)
    plans = []
    for quantity, sl in _offsets(n).items():
        by_set: dict[tuple[int, ...], list[int]] = defaultdict(list)
        for e in range(sl.stop - sl.start):
            by_set[tuple(int(j) for j in np.flatnonzero(deps[sl.start + e]))].append(e)
        for dep, entries in sorted(by_set.items(), key=lambda kv: (len(kv[0]), kv[0])):
            axes = tuple(axis_for(joints[j], j, quantity, mode, points, extrapolate) for j in dep)
            plans.append(GroupPlan(quantity, tuple(entries), axes))
    return plans
