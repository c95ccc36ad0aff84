"""Hollerbach (1980), the forward-recursive Lagrangian with 4x4 matrices, the review's eqs. 7-9: the forward
recursion of 0T_i and its derivatives, then a backward recursion of

    Phi_i = A_i (J_i (d^2/dt^2 0T_i)^T + Phi_{i+1}),   psi_i = A_i (m_i r_i + psi_{i+1}),
    tau_i = Tr(Q_i Phi_i 0T_{i-1}) - g^T 0T_{i-1} Q_i psi_i,

so that each joint costs a fixed number of 4x4 products: O(n).
"""

from __future__ import annotations

from ._lagrange import QP, QR, accelerations, madd, pseudo_inertia
from .scalar import add, matmul, transpose

__all__ = ["torque"]


def torque(chain, q, qd, qdd):
    """Joint torques [N m or N] of ``chain`` at one state."""
    n, links = chain.n, chain.links
    t, _, tdd, links_a = accelerations(chain, q, qd, qdd)
    grav = [*chain.gravity, 0.0]
    phi, psi = None, None
    tau = [0.0] * n
    for i in range(n, 0, -1):
        ln = links[i - 1]
        a = links_a[i - 1]
        inner = matmul(pseudo_inertia(ln), transpose(tdd[i]))
        phi = matmul(a, inner if phi is None else madd(inner, phi))
        mr = [ln.mass * ln.com[0], ln.mass * ln.com[1], ln.mass * ln.com[2], ln.mass]
        vec = mr if psi is None else [x + y for x, y in zip(mr, psi, strict=True)]
        psi = [add(*(a[r][c] * vec[c] for c in range(4))) for r in range(4)]
        qm = QP if ln.prismatic else QR
        kinetic = matmul(matmul(qm, phi), t[i - 1])
        trace = add(*(kinetic[r][r] for r in range(4)))
        tq = matmul(t[i - 1], qm)
        g_tq = [add(*(grav[r] * tq[r][c] for r in range(4))) for c in range(4)]
        tau[i - 1] = trace - add(*(g_tq[c] * psi[c] for c in range(4)))
    return tau
