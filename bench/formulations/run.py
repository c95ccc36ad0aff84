"""Run every formulation on the PUMA 560 and on random chains: its error against ``rnea`` and its counts.

Counts are per state, for the chain's own structure: constants of the chain are folded (see
:mod:`.scalar`), so a chain with exact zeros (the PUMA's a_1 = 0, its products of inertia) costs less than a
random one. Growth exponents are fitted to the counts of random chains of n = 2..12.
"""

from __future__ import annotations

import numpy as np

from . import FORMULATIONS, dh
from .scalar import Counted, count, value

__all__ = ["fit_exponent", "measure", "sweep"]


def measure(name: str, chain, seed: int = 0) -> dict:
    """One formulation on one chain at a seeded random state: counts and the error against ``rnea``."""
    fn = FORMULATIONS[name][3]
    rng = np.random.default_rng(seed)
    q, qd, qdd = rng.uniform(-1.5, 1.5, (3, chain.n))
    with count() as ops:
        tau = fn(chain, [Counted(x) for x in q], [Counted(x) for x in qd], [Counted(x) for x in qdd])
    tau = np.array([value(x) for x in tau])
    ref = chain.rnea(q, qd, qdd)
    return {
        "formulation": name,
        "n": chain.n,
        "multiplications": ops.multiplications,
        "additions": ops.additions,
        "trig": ops.trig,
        "max_rel_error_vs_rnea": float(np.abs(tau - ref).max() / max(1.0, float(np.abs(ref).max()))),
    }


def sweep(ns=range(2, 13), seed: int = 1) -> list[dict]:
    """Every formulation on a random chain for each n, revolute and prismatic joints mixed (one in three)."""
    rows = []
    for n in ns:
        prismatic = [(seed + n + i) % 3 == 0 for i in range(n)]
        chain = dh.random_chain(n, seed * 1000 + n, prismatic)
        for name in FORMULATIONS:
            rows.append(measure(name, chain, seed=n))
    return rows


def fit_exponent(rows: list[dict], name: str, key: str = "multiplications") -> float:
    """The slope of log(count) against log(n), fitted over the rows of one formulation."""
    pts = [(r["n"], r[key]) for r in rows if r["formulation"] == name and r[key] > 0]
    x, y = np.log([p[0] for p in pts]), np.log([p[1] for p in pts])
    return float(np.polyfit(x, y, 1)[0])
