"""Waters (1979), the backward-recursive Lagrangian, the review's eqs. 4-6: Uicker/Kahn's sums over k and m
folded into the acceleration of each link's transform, which a forward recursion gives,

    d^2/dt^2 0T_j = sum_k U_jk qdd_k + sum_k sum_m U_jkm qd_k qd_m,
    tau_i = sum_{j=i..n} [ Tr(U_ji J_j (d^2/dt^2 0T_j)^T) - m_j g^T U_ji r_j ],

with each U_ji = 0T_{i-1} Q_i (i-1)T_j formed for every pair j >= i: O(n^2).
"""

from __future__ import annotations

from ._lagrange import I4, QP, QR, accelerations, pseudo_inertia, trace_product
from .scalar import add, matmul

__all__ = ["torque"]


def torque(chain, q, qd, qdd):
    """Joint torques [N m or N] of ``chain`` at one state."""
    n, links = chain.n, chain.links
    t, _, tdd, a = accelerations(chain, q, qd, qdd)
    grav = [*chain.gravity, 0.0]
    tau = []
    for i in range(1, n + 1):
        left = matmul(t[i - 1], QP if links[i - 1].prismatic else QR)  # 0T_{i-1} Q_i
        rest = I4  # (i-1)T_j, grown one link at a time
        terms = []
        for j in range(i, n + 1):
            rest = a[j - 1] if j == i else matmul(rest, a[j - 1])
            u = matmul(left, rest)  # U_ji
            ln = links[j - 1]
            terms.append(trace_product(u, pseudo_inertia(ln), tdd[j]))
            mr = [ln.mass * ln.com[0], ln.mass * ln.com[1], ln.mass * ln.com[2], ln.mass]
            gu = [add(*(grav[r] * u[r][c] for r in range(4))) for c in range(4)]
            terms.append(-add(*(gu[c] * mr[c] for c in range(4))))
        tau.append(add(*terms))
    return tau
