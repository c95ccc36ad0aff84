"""The configuration space method (Raibert and Horn 1978), as the review counts it: the coefficients G(q),
J(q) and C_i(q) are given (looked up), and the torque is

    tau_i = G_i + sum_j J_ij qdd_j + sum_{j <= k} C'_ijk qd_j qd_k

where C'_ijk folds the symmetric pair (j, k) into one coefficient (2 C_ijk off the diagonal). The lookup is
precomputed; the counted part is the products of velocities, the sums and the products with the
coefficients. The coefficients are computed here with Pinocchio at the state, as the table would return them.
"""

from __future__ import annotations

import numpy as np

from .scalar import add, value

__all__ = ["coefficients", "torque"]


def coefficients(chain, q) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """G (n), J (n, n) and C (n, n, n) at ``q``, from Pinocchio (crba, gravity, the Coriolis matrix)."""
    import pinocchio as pin

    model = chain.pinocchio()
    data = model.createData()
    qv = np.array([value(x) for x in q])
    n = chain.n
    g = pin.computeGeneralizedGravity(model, data, qv).copy()
    j = pin.crba(model, data, qv).copy()
    j = np.triu(j) + np.triu(j, 1).T
    gamma = np.stack([pin.computeCoriolisMatrix(model, data, qv, e).copy() for e in np.eye(n)], axis=2)
    c = (gamma + np.transpose(gamma, (0, 2, 1))) / 2
    return g, j, c


def torque(chain, q, qd, qdd, terms=None):
    """Joint torques from the given coefficients (computed at ``q`` when ``terms`` is None)."""
    g, j, c = terms if terms is not None else coefficients(chain, q)
    n = chain.n
    pairs = {(a, b): qd[a] * qd[b] for a in range(n) for b in range(a, n)}
    tau = []
    for i in range(n):
        inertial = [float(j[i, k]) * qdd[k] for k in range(n)]
        velocity = [
            (float(c[i, a, b]) if a == b else 2.0 * float(c[i, a, b])) * pairs[(a, b)]
            for a in range(n)
            for b in range(a, n)
        ]
        tau.append(add(float(g[i]), *inertial, *velocity))
    return tau
