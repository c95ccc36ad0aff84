"""Recursive Newton-Euler, as Luh, Walker and Paul (1980) write it: every vector in its own link's frame.

Forward, for i = 1..n (revolute; z0 = (0, 0, 1), R = ^{i-1}R_i, p* = the origin of frame i from frame i-1,
in frame i, s = the centre of mass in frame i):

    w_i   = R^T (w_{i-1} + z0 qd_i)
    dw_i  = R^T (dw_{i-1} + z0 qdd_i + w_{i-1} x z0 qd_i)
    dv_i  = dw_i x p* + w_i x (w_i x p*) + R^T dv_{i-1}
    dvc_i = dw_i x s + w_i x (w_i x s) + dv_i
    F_i = m_i dvc_i,  N_i = I_i dw_i + w_i x (I_i w_i)

(prismatic: w_i = R^T w_{i-1}, dw_i = R^T dw_{i-1}, dv_i = R^T (z0 qdd_i + dv_{i-1}) + dw_i x p* +
2 w_i x (R^T z0 qd_i) + w_i x (w_i x p*)), with dv_0 = -g. Backward, for i = n..1:

    f_i = ^iR_{i+1} f_{i+1} + F_i
    n_i = ^iR_{i+1} (n_{i+1} + (^{i+1}R_i p*_i) x f_{i+1}) + (p*_i + s_i) x F_i + N_i
    tau_i = n_i . (R^T z0)   (f_i . (R^T z0) for a prismatic joint)

Precomputed: sin and cos of alpha_i, p*_i, and the constant theta of prismatic joints. Counted: the rest.
"""

from __future__ import annotations

from .dh import frame
from .scalar import add, cross, matvec, scale, tmatvec, vadd

__all__ = ["torque"]


def torque(chain, q, qd, qdd):
    """Joint torques [N m or N] of ``chain`` at one state (lists of n numbers, counted or not)."""
    n = chain.n
    rot, pstar = [], []
    for i, ln in enumerate(chain.links):
        r, d = frame(ln, q[i], origin=False)
        rot.append(r)
        pstar.append([ln.a, d * r[2][1], d * r[2][2]])  # (a, d sin alpha, d cos alpha)
    w, dw = [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]
    dv = [-g for g in chain.gravity]
    forces, moments = [], []
    for i, ln in enumerate(chain.links):
        r, p = rot[i], pstar[i]
        if ln.prismatic:
            w_new = tmatvec(r, w)
            dw_new = tmatvec(r, dw)
            zq = [r[2][0] * qd[i], r[2][1] * qd[i], r[2][2] * qd[i]]  # R^T z0 qd: the third row of R
            dv = vadd(
                vadd(tmatvec(r, [dv[0], dv[1], dv[2] + qdd[i]]), cross(dw_new, p)),
                vadd(scale(2.0, cross(w_new, zq)), cross(w_new, cross(w_new, p))),
            )
        else:
            wz = [w[0], w[1], w[2] + qd[i]]
            w_new = tmatvec(r, wz)
            dw_new = tmatvec(r, [dw[0] + w[1] * qd[i], dw[1] - w[0] * qd[i], dw[2] + qdd[i]])
            dv = vadd(vadd(cross(dw_new, p), cross(w_new, cross(w_new, p))), tmatvec(r, dv))
        w, dw = w_new, dw_new
        s = list(ln.com)
        dvc = vadd(vadd(cross(dw, s), cross(w, cross(w, s))), dv)
        forces.append(scale(ln.mass, dvc))
        inertia = [list(row) for row in ln.inertia]
        moments.append(vadd(matvec(inertia, dw), cross(w, matvec(inertia, w))))
    tau = [0.0] * n
    f, m = [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]
    for i in range(n - 1, -1, -1):
        ln, p = chain.links[i], pstar[i]
        s = list(ln.com)
        if i + 1 < n:
            r1 = rot[i + 1]
            p_next = tmatvec(r1, pstar[i])  # ^{i+1}R_i p*_i
            m_next = vadd(m, cross(p_next, f))
            f = vadd(matvec(r1, f), forces[i])
            m = vadd(matvec(r1, m_next), vadd(cross(vadd(p, s), forces[i]), moments[i]))
        else:
            f = forces[i]
            m = vadd(cross(vadd(p, s), forces[i]), moments[i])
        axis = rot[i][2]  # R^T z0
        tau[i] = add(*(x * y for x, y in zip(f if ln.prismatic else m, axis, strict=True)))
    return tau
