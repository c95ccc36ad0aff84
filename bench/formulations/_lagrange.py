"""What the Lagrangian formulations share: link transforms, their joint derivatives, pseudo-inertias."""

from __future__ import annotations

from .dh import frame
from .scalar import add, matmul

QR = [[0.0, -1.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0] * 4, [0.0] * 4]  # d/dq of a rotation about z
QP = [[0.0] * 4, [0.0] * 4, [0.0, 0.0, 0.0, 1.0], [0.0] * 4]  # d/dq of a translation along z
I4 = [[1.0 if r == c else 0.0 for c in range(4)] for r in range(4)]


def link(ln, q):
    """^{i-1}A_i(q) = Rz(theta) Tz(d) Tx(a) Rx(alpha), 4x4."""
    r, b = frame(ln, q)
    return [[*r[0], b[0]], [*r[1], b[1]], [*r[2], b[2]], [0.0, 0.0, 0.0, 1.0]]


def pseudo_inertia(ln):
    """J = integral of r r^T dm over the link, r homogeneous in the link's frame (a constant)."""
    m, (x, y, z) = ln.mass, ln.com
    ic = ln.inertia
    sxx = (-ic[0][0] + ic[1][1] + ic[2][2]) / 2 + m * x * x
    syy = (ic[0][0] - ic[1][1] + ic[2][2]) / 2 + m * y * y
    szz = (ic[0][0] + ic[1][1] - ic[2][2]) / 2 + m * z * z
    sxy, sxz, syz = -ic[0][1] + m * x * y, -ic[0][2] + m * x * z, -ic[1][2] + m * y * z
    return [[sxx, sxy, sxz, m * x], [sxy, syy, syz, m * y], [sxz, syz, szz, m * z], [m * x, m * y, m * z, m]]


def trace_product(a, j, b):
    """Tr(a j b^T) = sum over (r, c) of (a j)[r][c] b[r][c]."""
    aj = matmul(a, j)
    return add(*(aj[r][c] * b[r][c] for r in range(4) for c in range(4)))


def madd(*ms):
    """The sum of 4x4 (or any equal-shaped) matrices."""
    return [[add(*(m[r][c] for m in ms)) for c in range(len(ms[0][0]))] for r in range(len(ms[0]))]


def mscale(s, m):
    return [[s * x for x in row] for row in m]


def accelerations(chain, q, qd, qdd):
    """Forward recursion of 0T_i, its first and second time derivatives (4x4), for i = 0..n, and the A_i.

    d/dt A_i = Q_i A_i qd_i and d^2/dt^2 A_i = Q_i A_i qdd_i + Q_i Q_i A_i qd_i^2.
    """
    t, td, tdd = [I4], [[[0.0] * 4 for _ in range(4)]], [[[0.0] * 4 for _ in range(4)]]
    links = []
    for i, ln in enumerate(chain.links):
        a = link(ln, q[i])
        links.append(a)
        qa = matmul(QP if ln.prismatic else QR, a)
        ad = mscale(qd[i], qa)
        add_ = mscale(qdd[i], qa)
        if not ln.prismatic:  # Q Q A: Q_P Q_P = 0
            add_ = madd(add_, mscale(qd[i] * qd[i], matmul(QR, qa)))
        t.append(matmul(t[i], a))
        td.append(madd(matmul(td[i], a), matmul(t[i], ad)))
        tdd.append(madd(matmul(tdd[i], a), mscale(2.0, matmul(td[i], ad)), matmul(t[i], add_)))
    return t, td, tdd, links
