"""Lagrange's equations with 4x4 homogeneous matrices (Uicker 1965, Kahn 1969), the review's eq. 3:

    tau_i = sum_{j=i..n} sum_{k=1..j} Tr(U_jk J_j U_ji^T) qdd_k
          + sum_{j=i..n} sum_{k=1..j} sum_{m=1..j} Tr(U_jkm J_j U_ji^T) qd_k qd_m
          - sum_{j=i..n} m_j g^T U_ji r_j

with U_ij = d(0T_j)/dq_i = 0T_{i-1} Q_i (i-1)T_j and U_ijk = dU_ij/dq_k, J_j the pseudo-inertia of link j
in its own frame, r_j its centre of mass (homogeneous) and Q_i the derivative of a joint's transform.
Precomputed: the pseudo-inertias, m_j r_j, m_j g, sin and cos of alpha_i. Counted: the link transforms,
their products, the U's, the traces and the sums.
"""

from __future__ import annotations

from ._lagrange import I4, QP, QR, link, pseudo_inertia, trace_product
from .scalar import add, matmul

__all__ = ["torque"]


def torque(chain, q, qd, qdd):
    """Joint torques [N m or N] of ``chain`` at one state."""
    n, links = chain.n, chain.links
    a = [link(ln, q[i]) for i, ln in enumerate(links)]
    q_of = [QP if ln.prismatic else QR for ln in links]
    cache: dict = {}

    def t(lo, hi):
        """(lo)T_(hi) = A_{lo+1} ... A_hi (identity when lo == hi), each product formed once."""
        if lo == hi:
            return I4
        if (lo, hi) not in cache:
            cache[(lo, hi)] = a[lo] if hi == lo + 1 else matmul(t(lo, hi - 1), a[hi - 1])
        return cache[(lo, hi)]

    def u(j, i):  # dT_0j / dq_i, joints 1-based
        return matmul(matmul(t(0, i - 1), q_of[i - 1]), t(i - 1, j)) if i <= j else None

    def u2(j, i, k):  # d^2 T_0j / dq_i dq_k
        if i > j or k > j:
            return None
        lo, hi = min(i, k), max(i, k)
        return matmul(
            matmul(matmul(matmul(t(0, lo - 1), q_of[lo - 1]), t(lo - 1, hi - 1)), q_of[hi - 1]), t(hi - 1, j)
        )

    pseudo = [pseudo_inertia(ln) for ln in links]
    grav = [*chain.gravity, 0.0]
    tau = []
    for i in range(1, n + 1):
        terms = []
        for j in range(i, n + 1):
            uji = u(j, i)
            for k in range(1, j + 1):
                terms.append(trace_product(u(j, k), pseudo[j - 1], uji) * qdd[k - 1])
                for m in range(1, j + 1):
                    terms.append(trace_product(u2(j, k, m), pseudo[j - 1], uji) * qd[k - 1] * qd[m - 1])
            ln = links[j - 1]
            mr = [ln.mass * ln.com[0], ln.mass * ln.com[1], ln.mass * ln.com[2], ln.mass]  # m_j r_j
            g_u = [add(*(grav[r] * uji[r][c] for r in range(4))) for c in range(4)]  # g^T U_ji
            terms.append(-add(*(g_u[c] * mr[c] for c in range(4))))
        tau.append(add(*terms))
    return tau
