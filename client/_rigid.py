"""The payload's dynamics from the table's kinematic terms: the numpy reference of ``csm_payload_torque``.

A payload is a rigid body fixed to the body that joint ``k`` moves. The table holds, as configuration terms,
the Jacobian ``K_J`` (6, n) of the frame ``F`` that joint ``k`` turns in (its frame at ``q_k = 0``, fixed to
the parent body) and the orientation ``K_R`` of ``F`` in the base. Neither depends on ``q_k``, so the
payload's own turn is applied here, per state, and the table needs no payload-specific sampling.

In ``F``, with Pinocchio's spatial vectors (linear part first):

- velocity ``v = K_J qd``;
- acceleration ``a = K_J qdd + sum_j (K_J[:, :j] qd[:j]) x K_J[:, j] qd_j + [-K_R^T g, 0]`` (the base's
  acceleration ``-g`` is how gravity enters);
- the body's velocity and acceleration in its own frame are those through joint ``k``'s motion ``X(q_k)``;
- its wrench there is ``f = I a + v x* I v`` (Newton-Euler), and ``tau = K_J^T X f``.

Everything is linear in the 10 inertial parameters, which is what identification uses.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

__all__ = [
    "MOTIONS",
    "Stage",
    "kinematic_width",
    "kinematics",
    "payload_inertia",
    "payload_terms",
    "payload_torque",
    "regressor",
]

MOTIONS = ("revolute", "prismatic")


def kinematic_width(n: int) -> int:
    """Entries of the kinematic terms of an ``n``-joint table: the 6 x n Jacobian, then 3 x 3 orientation."""
    return 6 * n + 9


class Stage(NamedTuple):
    """One payload and gravity vector, ready to add to a table's torques.

    Attributes:
        joint: table index ``k`` of the joint that moves the payload's body.
        motion: ``0`` revolute (turns about ``axis``), ``1`` prismatic (slides along ``axis``).
        axis: the joint's unit axis in ``F``, shape ``(3,)``.
        params: ``[m, m cx, m cy, m cz, Ixx, Ixy, Iyy, Ixz, Iyz, Izz]`` in the body's joint frame, inertia
            about its origin [kg, kg m, kg m^2].
        gravity: gravity vector in the base frame [m/s^2], shape ``(3,)``.
    """

    joint: int
    motion: int
    axis: np.ndarray
    params: np.ndarray
    gravity: np.ndarray

    def vector(self) -> np.ndarray:
        """The 18 float64 values the kernel reads: joint, motion, axis, params, gravity."""
        return np.ascontiguousarray(
            np.concatenate([[self.joint, self.motion], self.axis, self.params, self.gravity]),
            dtype=np.float64,
        )


def kinematics(kin: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Split the kinematic entries ``(B, 6n + 9)`` into ``K_J`` ``(B, 6, n)`` and ``K_R`` ``(B, 3, 3)``."""
    b = kin.shape[0]
    return kin[:, : 6 * n].reshape(b, 6, n), kin[:, 6 * n :].reshape(b, 3, 3)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.cross(a, b, axis=-1)


def _motion(stage: Stage, qk: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Joint ``k``'s motion per state: rotation ``(B, 3, 3)`` and translation ``(B, 3)`` of the body in F."""
    u = stage.axis
    b = qk.shape[0]
    if stage.motion == 1:
        return np.broadcast_to(np.eye(3), (b, 3, 3)), qk[:, None] * u
    ux = np.array([[0.0, -u[2], u[1]], [u[2], 0.0, -u[0]], [-u[1], u[0], 0.0]])
    s, c = np.sin(qk)[:, None, None], np.cos(qk)[:, None, None]
    return np.eye(3) + s * ux + (1.0 - c) * (ux @ ux), np.zeros((b, 3))


def _wrench(params: np.ndarray, v: np.ndarray, a: np.ndarray) -> np.ndarray:
    """``I a + v x* I v`` for spatial vectors ``(..., 6)`` in the body frame; params ``(..., 10)``."""
    m, h = params[..., :1], params[..., 1:4]
    xx, xy, yy, xz, yz, zz = (params[..., i] for i in range(4, 10))
    inertia = np.stack(
        [np.stack([xx, xy, xz], -1), np.stack([xy, yy, yz], -1), np.stack([xz, yz, zz], -1)], -2
    )

    def act(x):
        lin, ang = x[..., :3], x[..., 3:]
        return np.concatenate(
            [m * lin - _cross(h, ang), np.einsum("...ij,...j->...i", inertia, ang) + _cross(h, lin)], -1
        )

    p = act(v)
    f = act(a)
    lin, ang = v[..., :3], v[..., 3:]
    return f + np.concatenate(
        [_cross(ang, p[..., :3]), _cross(ang, p[..., 3:]) + _cross(lin, p[..., :3])], -1
    )


def _in_body(rot, trans, x):
    """A motion vector ``(B, ..., 6)`` in F, in the body frame."""
    lin, ang = x[..., :3], x[..., 3:]
    rt = np.swapaxes(rot, -1, -2)
    extra = (1,) * (x.ndim - 2)
    rt = rt.reshape(rt.shape[0], *extra, 3, 3)
    trans = trans.reshape(trans.shape[0], *extra, 3)
    return np.concatenate(
        [np.einsum("...ij,...j->...i", rt, lin - _cross(trans, ang)), np.einsum("...ij,...j->...i", rt, ang)],
        -1,
    )


def _in_f(rot, trans, f):
    """A force vector ``(B, ..., 6)`` in the body frame, in F."""
    extra = (1,) * (f.ndim - 2)
    rot = rot.reshape(rot.shape[0], *extra, 3, 3)
    trans = trans.reshape(trans.shape[0], *extra, 3)
    lin = np.einsum("...ij,...j->...i", rot, f[..., :3])
    return np.concatenate([lin, np.einsum("...ij,...j->...i", rot, f[..., 3:]) + _cross(trans, lin)], -1)


def _motion_cross(v: np.ndarray, m: np.ndarray) -> np.ndarray:
    lin, ang = v[..., :3], v[..., 3:]
    return np.concatenate([_cross(ang, m[..., :3]) + _cross(lin, m[..., 3:]), _cross(ang, m[..., 3:])], -1)


def _accelerations(kj, kr, qd, qdd, gravity):
    """Velocity and acceleration of frame F ``(B, 6)`` each, gravity included as the base's acceleration."""
    cols = np.swapaxes(kj, 1, 2) * qd[:, :, None]  # (B, n, 6): each joint's share of the velocity
    before = np.cumsum(cols, axis=1) - cols  # the velocity of what each joint's axis is fixed to
    v = cols.sum(axis=1)
    a = np.einsum("bij,bj->bi", kj, qdd) + _motion_cross(before, cols).sum(axis=1)
    a[:, :3] -= np.einsum("bji,j->bi", kr, gravity)
    return v, a


def payload_torque(
    stage: Stage, kin: np.ndarray, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray, gravity: bool = True
) -> np.ndarray:
    """The payload's joint torques ``(B, n)`` [N m or N] at states ``(B, n)``; ``gravity=False``: no G."""
    n = q.shape[1]
    kj, kr = kinematics(kin, n)
    v, a = _accelerations(kj, kr, qd, qdd, stage.gravity if gravity else np.zeros(3))
    rot, trans = _motion(stage, q[:, stage.joint])
    f = _in_f(rot, trans, _wrench(stage.params, _in_body(rot, trans, v), _in_body(rot, trans, a)))
    return np.einsum("bij,bi->bj", kj, f)


def regressor(stage: Stage, kin: np.ndarray, q, qd, qdd) -> np.ndarray:
    """``Y`` ``(B, n, 10)``: the payload's torques are ``Y @ params``, gravity included."""
    return np.stack(
        [payload_torque(stage._replace(params=unit), kin, q, qd, qdd) for unit in np.eye(10)], axis=-1
    )


def payload_inertia(stage: Stage, kin: np.ndarray, q: np.ndarray) -> np.ndarray:
    """The payload's share of the mass matrix ``(B, n, n)``: ``Jb^T M Jb``, Jb its body Jacobian."""
    n = q.shape[1]
    kj, _ = kinematics(kin, n)
    rot, trans = _motion(stage, q[:, stage.joint])
    jb = np.swapaxes(_in_body(rot, trans, np.swapaxes(kj, 1, 2)), 1, 2)  # (B, 6, n)
    m, h = stage.params[0], stage.params[1:4]
    xx, xy, yy, xz, yz, zz = stage.params[4:]
    hx = np.array([[0.0, -h[2], h[1]], [h[2], 0.0, -h[0]], [-h[1], h[0], 0.0]])
    spatial = np.block([[m * np.eye(3), -hx], [hx, np.array([[xx, xy, xz], [xy, yy, yz], [xz, yz, zz]])]])
    j = np.einsum("bri,rs,bsj->bij", jb, spatial, jb)
    return 0.5 * (j + np.swapaxes(j, 1, 2))


def payload_terms(
    stage: Stage, kin: np.ndarray, q: np.ndarray, velocity: bool = True
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """The payload's G ``(B, n)``, J ``(B, n, n)`` and symmetric C ``(B, n, n, n)`` at positions ``(B, n)``.

    C is ``None`` without ``velocity``.
    """
    b, n = q.shape
    zero = np.zeros((b, n))
    g = payload_torque(stage, kin, q, zero, zero)
    eye = np.eye(n)
    j = payload_inertia(stage, kin, q)
    if not velocity:
        return g, j, None
    # h(qd) = qd^T C_i qd is quadratic in qd: its symmetric form by polarization.
    diag = [payload_torque(stage, kin, q, np.tile(eye[k], (b, 1)), zero, False) for k in range(n)]
    c = np.empty((b, n, n, n))
    for k in range(n):
        c[:, :, k, k] = diag[k]
        for m in range(k + 1, n):
            both = payload_torque(stage, kin, q, np.tile(eye[k] + eye[m], (b, 1)), zero, False)
            c[:, :, k, m] = c[:, :, m, k] = 0.5 * (both - diag[k] - diag[m])
    return g, j, c
