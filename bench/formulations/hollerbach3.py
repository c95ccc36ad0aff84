"""Hollerbach (1980), the recursive Lagrangian with 3x3 rotation matrices and position vectors, the review's
eqs. 10-13: the 4x4 recursion of :mod:`.hollerbach4` written for the blocks that are not constant. With
0T_i = (R_i, p_i), A_i = (r_i, b_i), the pseudo-inertia J_i = [[K_i, m_i s_i], [m_i s_i^T, m_i]]:

    forward:  R_i = R_{i-1} r_i,  p_i = R_{i-1} b_i + p_{i-1}, and their first and second time derivatives,
              with dr = Omega r qd, db = Omega b qd (revolute; Omega the cross product with z), db = z qd
              (prismatic);
    backward: y_i = m_i (R''_i s_i + p''_i) + y_{i+1}
              X_i = r_i (K_i R''_i^T + m_i s_i p''_i^T + X_{i+1}) + b_i y_i^T
              u_i = r_i (m_i s_i + u_{i+1}) + W_i b_i,  W_i = sum_{j >= i} m_j (a constant)
    revolute:  tau_i = Tr(Omega X_i R_{i-1}) - g . R_{i-1} Omega u_i
    prismatic: tau_i = y_i . R_{i-1} z - W_i g . R_{i-1} z
"""

from __future__ import annotations

from .dh import frame
from .scalar import add, dot, matmul, matvec, transpose, vadd

__all__ = ["torque"]

_Z3 = [[0.0] * 3 for _ in range(3)]


def _omega(m):
    """Omega m for Omega = [[0, -1, 0], [1, 0, 0], [0, 0, 0]]: rows swapped, one negated (free)."""
    return [[-x for x in m[1]], list(m[0]), [0.0, 0.0, 0.0]]


def _omega_v(v):
    return [-v[1], v[0], 0.0]


def _madd(*ms):
    return [[add(*(m[r][c] for m in ms)) for c in range(3)] for r in range(3)]


def _mscale(s, m):
    return [[s * x for x in row] for row in m]


def _outer(a, b):
    return [[x * y for y in b] for x in a]


def torque(chain, q, qd, qdd):
    """Joint torques [N m or N] of ``chain`` at one state."""
    n, links = chain.n, chain.links
    eye = [[1.0 if r == c else 0.0 for c in range(3)] for r in range(3)]
    rr, pp = [eye], [[0.0, 0.0, 0.0]]
    rd, pd = [_Z3], [[0.0, 0.0, 0.0]]
    rdd, pdd = [_Z3], [[0.0, 0.0, 0.0]]
    loc = []
    for i, ln in enumerate(links):
        r, b = frame(ln, q[i])
        b = list(b)
        loc.append((r, b))
        if ln.prismatic:
            dr, ddr = _Z3, _Z3
            db, ddb = [0.0, 0.0, qd[i]], [0.0, 0.0, qdd[i]]
        else:
            om_r, om_b = _omega(r), _omega_v(b)
            dr, db = _mscale(qd[i], om_r), [qd[i] * x for x in om_b]
            w2 = qd[i] * qd[i]
            ddr = _madd(_mscale(qdd[i], om_r), _mscale(w2, _omega(om_r)))
            ddb = vadd([qdd[i] * x for x in om_b], [w2 * x for x in _omega_v(om_b)])
        R, P, Rd, Pd, Rdd, Pdd = rr[i], pp[i], rd[i], pd[i], rdd[i], pdd[i]
        rr.append(matmul(R, r))
        pp.append(vadd(matvec(R, b), P))
        rd.append(_madd(matmul(Rd, r), matmul(R, dr)))
        pd.append(vadd(vadd(matvec(Rd, b), matvec(R, db)), Pd))
        rdd.append(_madd(matmul(Rdd, r), _mscale(2.0, matmul(Rd, dr)), matmul(R, ddr)))
        pdd.append(vadd(vadd(vadd(matvec(Rdd, b), [2.0 * x for x in matvec(Rd, db)]), matvec(R, ddb)), Pdd))
    grav = list(chain.gravity)
    x_next, y_next, u_next, w_total = None, None, None, 0.0
    tau = [0.0] * n
    for i in range(n, 0, -1):
        ln = links[i - 1]
        r, b = loc[i - 1]
        m, s = ln.mass, list(ln.com)
        ms = [m * x for x in s]
        ic = ln.inertia
        k = [  # second moments about the frame's origin (constant)
            [
                (-ic[0][0] + ic[1][1] + ic[2][2]) / 2 + m * s[0] * s[0],
                -ic[0][1] + m * s[0] * s[1],
                -ic[0][2] + m * s[0] * s[2],
            ],
            [
                -ic[0][1] + m * s[0] * s[1],
                (ic[0][0] - ic[1][1] + ic[2][2]) / 2 + m * s[1] * s[1],
                -ic[1][2] + m * s[1] * s[2],
            ],
            [
                -ic[0][2] + m * s[0] * s[2],
                -ic[1][2] + m * s[1] * s[2],
                (ic[0][0] + ic[1][1] - ic[2][2]) / 2 + m * s[2] * s[2],
            ],
        ]
        y = vadd(matvec(rdd[i], ms), [m * x for x in pdd[i]])
        if y_next is not None:
            y = vadd(y, y_next)
        inner = _madd(matmul(k, transpose(rdd[i])), _outer(ms, pdd[i]))
        if x_next is not None:
            inner = _madd(inner, x_next)
        x = _madd(matmul(r, inner), _outer(b, y))
        w_total += m
        vec = ms if u_next is None else vadd(ms, u_next)
        u = vadd(matvec(r, vec), [w_total * v for v in b])
        R = rr[i - 1]
        if ln.prismatic:
            z = [R[0][2], R[1][2], R[2][2]]
            tau[i - 1] = dot(y, z) - w_total * dot(grav, z)
        else:
            xr = matmul(_omega(x), R)
            tau[i - 1] = add(xr[0][0], xr[1][1], xr[2][2]) - dot(grav, matvec(R, _omega_v(u)))
        x_next, y_next, u_next = x, y, u
    return tau
