"""Denavit-Hartenberg chains (standard convention), the PUMA 560 and random chains, and the Pinocchio model of
each, whose ``rnea`` every formulation is checked against.

Frame i is attached to link i; ``T_{i-1,i} = Rz(theta_i) Tz(d_i) Tx(a_i) Rx(alpha_i)``, with ``theta_i = q_i +
offset_i`` for a revolute joint and ``d_i = q_i + offset_i`` for a prismatic one. Link i's centre of mass
``com`` and its inertia about the centre of mass ``inertia`` (3x3) are in frame i. Gravity is ``gravity`` in
the base frame [m/s^2].
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["Chain", "Link", "frame", "puma560", "random_chain"]


@dataclass(frozen=True)
class Link:
    """One link and the joint that moves it (joint i moves link i about or along z_{i-1})."""

    a: float
    alpha: float
    d: float
    theta: float = 0.0
    prismatic: bool = False
    mass: float = 0.0
    com: tuple[float, float, float] = (0.0, 0.0, 0.0)
    inertia: tuple[tuple[float, ...], ...] = ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))


@dataclass(frozen=True)
class Chain:
    links: tuple[Link, ...]
    gravity: tuple[float, float, float] = (0.0, 0.0, -9.81)
    name: str = "chain"

    @property
    def n(self) -> int:
        return len(self.links)

    def pinocchio(self):
        """The same chain as a Pinocchio model (joint i on z of frame i-1, link i's frame after it)."""
        import pinocchio as pin

        model = pin.Model()
        model.gravity.linear = np.array(self.gravity)
        parent, before = 0, pin.SE3.Identity()
        for i, ln in enumerate(self.links):
            if ln.prismatic:  # theta is a constant rotation before the joint; d moves
                place, joint = before * _rz(ln.theta), pin.JointModelPZ()
                after = _tz(ln.d) * _tx(ln.a) * _rx(ln.alpha)
            else:
                place, joint = before * _rz(ln.theta), pin.JointModelRZ()
                after = _tz(ln.d) * _tx(ln.a) * _rx(ln.alpha)
            jid = model.addJoint(parent, joint, place, f"j{i + 1}")
            inertia = pin.Inertia(ln.mass, np.array(ln.com), np.array(ln.inertia))
            model.appendBodyToJoint(jid, inertia, after)
            parent, before = jid, after
        return model

    def rnea(self, q, qd, qdd) -> np.ndarray:
        import pinocchio as pin

        model = self.pinocchio()
        return pin.rnea(model, model.createData(), np.asarray(q), np.asarray(qd), np.asarray(qdd))


def frame(ln: Link, q, origin: bool = True):
    """Joint i's frame change at position ``q``, over counted numbers.

    Returns:
        ``(R, b)``: ``R = ^{i-1}R_i = Rz(theta) Rx(alpha)`` and ``b = (a cos theta, a sin theta, d)``, the
        origin of frame i in frame i-1; ``(R, d)`` without ``origin``, whose two products are then not formed.
        sin and cos of alpha are constants.
    """
    from .scalar import constant_trig, cos, sin

    theta = ln.theta if ln.prismatic else q + ln.theta
    d = q + ln.d if ln.prismatic else ln.d
    c, s = cos(theta), sin(theta)
    ca, sa = constant_trig(ln.alpha)
    r = [[c, -s * ca, s * sa], [s, c * ca, -c * sa], [0.0, sa, ca]]
    return (r, (ln.a * c, ln.a * s, d)) if origin else (r, d)


def _rz(t):
    import pinocchio as pin

    c, s = math.cos(t), math.sin(t)
    return pin.SE3(np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]), np.zeros(3))


def _rx(t):
    import pinocchio as pin

    c, s = math.cos(t), math.sin(t)
    return pin.SE3(np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]]), np.zeros(3))


def _tz(d):
    import pinocchio as pin

    return pin.SE3(np.eye(3), np.array([0, 0, d]))


def _tx(a):
    import pinocchio as pin

    return pin.SE3(np.eye(3), np.array([a, 0, 0]))


def puma560() -> Chain:
    """The PUMA 560 of Armstrong, Khatib and Burdick (1986), standard DH, products of inertia zero."""
    rows = [  # a, alpha, d, mass, com, (Ixx, Iyy, Izz)
        (0.0, math.pi / 2, 0.0, 0.0, (0, 0, 0), (0, 0.35, 0)),
        (0.4318, 0.0, 0.0, 17.4, (-0.3638, 0.006, 0.2275), (0.13, 0.524, 0.539)),
        (0.0203, -math.pi / 2, 0.15005, 4.8, (-0.0203, -0.0141, 0.070), (0.066, 0.086, 0.0125)),
        (0.0, math.pi / 2, 0.4318, 0.82, (0, 0.019, 0), (1.8e-3, 1.3e-3, 1.8e-3)),
        (0.0, -math.pi / 2, 0.0, 0.34, (0, 0, 0), (0.3e-3, 0.4e-3, 0.3e-3)),
        (0.0, 0.0, 0.0, 0.09, (0, 0, 0.032), (0.15e-3, 0.15e-3, 0.04e-3)),
    ]
    links = tuple(
        Link(a, alpha, d, mass=m, com=tuple(map(float, c)), inertia=tuple(tuple(r) for r in np.diag(i)))
        for a, alpha, d, m, c, i in rows
    )
    return Chain(links, name="puma560")


def random_chain(n: int, seed: int, prismatic: list[bool] | None = None) -> Chain:
    """A chain of ``n`` links with random DH parameters and physical inertias (``prismatic[i]`` per joint)."""
    rng = np.random.default_rng(seed)
    prismatic = prismatic or [False] * n
    links = []
    for i in range(n):
        a, b = rng.uniform(0.01, 0.3, 2)
        c = rng.uniform(abs(a - b) + 1e-3, a + b)
        r = _random_rotation(rng)
        links.append(
            Link(
                a=float(rng.uniform(-0.5, 0.5)),
                alpha=float(rng.uniform(-math.pi, math.pi)),
                d=float(rng.uniform(-0.3, 0.3)),
                theta=float(rng.uniform(-math.pi, math.pi)),
                prismatic=bool(prismatic[i]),
                mass=float(rng.uniform(0.2, 5.0)),
                com=tuple(map(float, rng.uniform(-0.2, 0.2, 3))),
                inertia=tuple(tuple(map(float, row)) for row in r @ np.diag([a, b, c]) @ r.T),
            )
        )
    return Chain(tuple(links), name=f"random{n}")


def _random_rotation(rng) -> np.ndarray:
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))
