"""Kane and Levinson (1983): generalized speeds u_r = qd_r, the partial angular velocities and partial
velocities of each body, and the generalized active and inertia forces,

    omega_j^(r) = z_{r-1} (revolute r <= j; 0 for prismatic),  v_j^(r) = z_{r-1} x (c_j - o_{r-1}) (revolute)
    or z_{r-1} (prismatic), for the centre of mass c_j of body j;
    tau_r = -(F_r + F*_r)
          = sum_{j >= r} [ m_j (a_j - g) . v_j^(r) + (I_j alpha_j + omega_j x I_j omega_j) . omega_j^(r) ]

with omega_j, alpha_j and a_j from a forward pass, all in the base frame (the inertia terms formed in the
body's frame and rotated back).
"""

from __future__ import annotations

from .dh import frame
from .scalar import cross, dot, matmul, matvec, tmatvec, vadd, vsub

__all__ = ["torque"]


def torque(chain, q, qd, qdd):
    """Joint torques [N m or N] of ``chain`` at one state."""
    n, links = chain.n, chain.links
    rot = [[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]]
    org = [[0.0, 0.0, 0.0]]
    for i, ln in enumerate(links):
        r, b = frame(ln, q[i])
        rot.append(matmul(rot[i], r))
        org.append(vadd(org[i], matvec(rot[i], list(b))))
    z = [[rot[i][0][2], rot[i][1][2], rot[i][2][2]] for i in range(n)]  # z_{i-1}, the axis of joint i
    w, al = [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]
    acc = [0.0, 0.0, 0.0]  # of the origin of the frame before
    omega, alpha, a_com, com, inertia_torque = [], [], [], [], []
    for i, ln in enumerate(links):
        delta = vsub(org[i + 1], org[i])
        if ln.prismatic:
            acc = vadd(
                vadd(acc, vadd(cross(al, delta), cross(w, cross(w, delta)))),
                vadd([2.0 * x for x in cross(w, [zi * qd[i] for zi in z[i]])], [zi * qdd[i] for zi in z[i]]),
            )
        else:
            zq = [zi * qd[i] for zi in z[i]]
            al = vadd(vadd(al, [zi * qdd[i] for zi in z[i]]), cross(w, zq))
            w = vadd(w, zq)
            acc = vadd(acc, vadd(cross(al, delta), cross(w, cross(w, delta))))
        rho = matvec(rot[i + 1], list(ln.com))
        com.append(vadd(org[i + 1], rho))
        a_com.append(vadd(acc, vadd(cross(al, rho), cross(w, cross(w, rho)))))
        omega.append(w)
        alpha.append(al)
        wb, ab = tmatvec(rot[i + 1], w), tmatvec(rot[i + 1], al)  # in the body's frame
        inertia = [list(row) for row in ln.inertia]
        inertia_torque.append(matvec(rot[i + 1], vadd(matvec(inertia, ab), cross(wb, matvec(inertia, wb)))))
    g = list(chain.gravity)
    tau = []
    for r in range(n):
        total = 0.0
        for j in range(r, n):
            force = [links[j].mass * x for x in vsub(a_com[j], g)]
            if links[r].prismatic:
                total = total + dot(force, z[r])
            else:
                v_partial = cross(z[r], vsub(com[j], org[r]))
                total = total + dot(force, v_partial) + dot(inertia_torque[j], z[r])
        tau.append(total)
    return tau
