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


def table_torque(table, q, qd, qdd):
    """The torque of a csm table, evaluated the way the kernel does it, over counted numbers.

    Per axis the basis of the coefficient form (``[1, cos x, sin x, cos 2x, ...]`` by the kernel's
    recurrence, or powers of the node coordinate), per row the product of its axes' basis values (reusing the
    shared leading factors), per entry the dot product of its coefficients with its rows, then
    ``G + J qdd + [qd^T C_i qd]_i``. The table's own plan gives the rows and coefficients.
    """
    from .scalar import cos, sin

    if table.meta.get("representation", "stored") != "stored":
        raise ValueError(
            f"table_torque counts the stored representation (G, J and C_i), not "
            f"{table.meta.get('representation')!r}: build with representation='stored'"
        )
    plan = table._plan
    n = table.dof
    basis = []
    for ax in plan.axes:
        x = q[ax.joint]
        if ax.rule == "harmonic":
            c1, s1 = cos(x), sin(x)  # the table reduces x by whole turns: no arithmetic on the angle itself
            vals, c, s = [1.0], 1.0, 0.0
            for _ in range(1, (ax.points - 1) // 2 + 1):
                c, s = c * c1 - s * s1, s * c1 + c * s1
                vals += [c, s]
        else:
            t = (x - ax.lower) * ((ax.points - 1) / (ax.upper - ax.lower))
            vals, p = [], 1.0
            for _ in range(ax.points):
                vals.append(p)
                p = p * t
        basis.append(vals)
    tri = n * (n + 1) // 2
    packed = {"G": [0.0] * n, "J": [0.0] * tri, "C": [0.0] * (n * tri)}
    for g, ids, factors, coef in plan.records:
        d = len(ids)
        prefix = [1.0] * (d + 1)
        rows = []
        for r in range(len(factors)):
            shared, digits = int(factors[r][0]), coef.digits[r]
            for c in range(shared, d):
                prefix[c + 1] = prefix[c] * basis[ids[c]][int(digits[c])]
            rows.append(prefix[d])
        for i, e in enumerate(g.entries):
            lo, hi = int(coef.colptr[i]), int(coef.colptr[i + 1])
            packed[g.quantity][int(e)] = add(
                *(float(coef.vals[k]) * rows[int(coef.rowidx[k])] for k in range(lo, hi))
            )
    pairs = [qd[a] * qd[b] * (1.0 if a == b else 2.0) for a in range(n) for b in range(a, n)]
    jm = {}
    p = 0
    for a in range(n):
        for b in range(a, n):
            jm[(a, b)] = jm[(b, a)] = packed["J"][p]
            p += 1
    tau = []
    for i in range(n):
        inertial = [jm[(i, k)] * qdd[k] for k in range(n)]
        velocity = [packed["C"][i * tri + k] * pairs[k] for k in range(tri)]
        tau.append(add(packed["G"][i], *inertial, *velocity))
    return tau
