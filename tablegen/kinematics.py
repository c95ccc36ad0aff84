"""The kinematic terms of a payload joint's frame, sampled with Pinocchio.

A payload fixed to the body that joint ``k`` moves is served from two configuration functions of the frame
``F`` that joint ``k`` turns in (its frame at ``q_k = 0``, fixed to the parent body): the Jacobian of ``F``
in ``F`` (6, n) and the orientation of ``F`` in the base (3, 3). Neither depends on ``q_k``; the payload's
own turn and its Newton-Euler wrench are applied per state (``client/_rigid.py``). Each entry is of degree
one in each joint it depends on, so it is sampled on the axes of G.
"""

from __future__ import annotations

from collections import defaultdict

import numpy as np
import pinocchio as pin
from csm.client.tablefile import KINEMATICS, Joint, packed_size

from .errors import BuildError
from .grid import GroupPlan, axis_for, probe
from .model import RobotModel

__all__ = ["KinematicSampler", "joint_motion", "kinematic_groups"]


class KinematicSampler:
    """Evaluates the kinematic terms ``[J_F (6, n) row-major, R_F (3, 3) row-major]`` at configurations.

    Args:
        robot: the model.
        body: Pinocchio joint id of the payload's joint.
    """

    def __init__(self, robot: RobotModel, body: int):
        self.robot = robot
        self.body = body
        self.data = robot.model.createData()
        self.width = packed_size(KINEMATICS, robot.dof)
        self._placement_inverse = robot.model.jointPlacements[body].inverse()

    def __call__(self, q: np.ndarray) -> np.ndarray:
        """Kinematic terms at joint positions ``q`` [rad or m], shape ``(n,)`` -> ``(6 n + 9,)``."""
        m, d = self.robot.model, self.data
        pin.computeJointJacobians(m, d, self.robot.pin_q(q))
        local = pin.getJointJacobian(m, d, self.body, pin.LOCAL)
        joint = self._placement_inverse * d.liMi[self.body]  # the body's frame in F
        frame = d.oMi[self.body] * joint.inverse()  # F in the base
        return np.concatenate([(joint.toActionMatrix() @ local).ravel(), frame.rotation.ravel()])

    def many(self, qs: np.ndarray) -> np.ndarray:
        """Kinematic terms at each row of ``qs`` ``(P, n)`` -> ``(P, 6 n + 9)``."""
        return np.stack([self(q) for q in qs]) if len(qs) else np.empty((0, self.width))


def joint_motion(sampler: KinematicSampler, k: int, q: np.ndarray) -> tuple[str, list[float]]:
    """The payload joint's motion, ``revolute`` or ``prismatic``, and its unit axis in F.

    Raises:
        BuildError: the joint neither turns about nor slides along one axis.
    """
    n = sampler.robot.dof
    s = sampler(q)[: 6 * n].reshape(6, n)[:, k]
    lin, ang = s[:3], s[3:]
    if np.allclose(lin, 0.0, atol=1e-12) and abs(np.linalg.norm(ang) - 1.0) < 1e-9:
        return "revolute", (ang / np.linalg.norm(ang)).tolist()
    if np.allclose(ang, 0.0, atol=1e-12) and abs(np.linalg.norm(lin) - 1.0) < 1e-9:
        return "prismatic", (lin / np.linalg.norm(lin)).tolist()
    raise BuildError(
        f"payload joint {sampler.robot.joints[k].name!r} has motion {s.round(6).tolist()}: expected a turn "
        "about one axis through its origin or a slide along one"
    )


def kinematic_groups(
    sampler: KinematicSampler,
    joints: tuple[Joint, ...],
    mode: str,
    points: int,
    extrapolate: str = "error",
    samples: int = 12,
    seed: int = 0,
    rtol: float = 1e-10,
) -> list[GroupPlan]:
    """Group the kinematic entries that are not identically zero by the joints they depend on.

    Dependencies are found as :func:`tablegen.grid.detect_dependencies` finds them, relative to the largest
    magnitude of the entry's block (Jacobian linear rows, angular rows, orientation).
    """
    n = len(joints)
    blocks = [slice(0, 3 * n), slice(3 * n, 6 * n), slice(6 * n, 6 * n + 9)]
    deps, nonzero = probe(sampler, joints, blocks, samples, seed, rtol)
    by_set: dict[tuple[int, ...], list[int]] = defaultdict(list)
    for e in np.flatnonzero(nonzero | deps.any(axis=1)):
        by_set[tuple(int(j) for j in np.flatnonzero(deps[e]))].append(int(e))
    return [
        GroupPlan(
            KINEMATICS,
            tuple(entries),
            tuple(axis_for(joints[j], j, "G", mode, points, extrapolate) for j in dep),
        )
        for dep, entries in sorted(by_set.items(), key=lambda kv: (len(kv[0]), kv[0]))
    ]
