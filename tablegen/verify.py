"""Comparing a table's torques with Pinocchio's RNEA at random states."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import pinocchio as pin
from csm.client.payload import Payload
from csm.client.table import Table

from .errors import VerificationError
from .model import RobotModel

__all__ = [
    "DEFAULT_QDD_MAX",
    "VerifyResult",
    "random_gravity",
    "random_payload",
    "random_states",
    "torque_errors",
    "verify_payloads",
    "verify_table",
    "with_payload",
]

# Accelerations are drawn uniformly from [-DEFAULT_QDD_MAX, DEFAULT_QDD_MAX] [rad/s^2 or m/s^2].
DEFAULT_QDD_MAX = 10.0


class VerifyResult(NamedTuple):
    """Error of a table against Pinocchio, per joint.

    Attributes:
        samples: number of random states.
        seed: random seed.
        qdd_max: acceleration bound [rad/s^2 or m/s^2].
        max_abs: largest absolute error [N m or N], shape ``(n,)``.
        median_abs: median absolute error [N m or N], shape ``(n,)``.
        relative: ``max_abs / max(1, effort limit)``, shape ``(n,)``.
        tolerance: the table's declared tolerance [N m or N], shape ``(n,)``.
    """

    samples: int
    seed: int
    qdd_max: float
    max_abs: np.ndarray
    median_abs: np.ndarray
    relative: np.ndarray
    tolerance: np.ndarray

    @property
    def ok(self) -> bool:
        """Whether every joint is within the declared tolerance."""
        return bool(np.all(self.max_abs <= self.tolerance))

    def to_json(self) -> dict:
        """JSON-ready summary."""
        return {
            "samples": self.samples,
            "seed": self.seed,
            "qdd_max": self.qdd_max,
            "max_abs": self.max_abs.tolist(),
            "median_abs": self.median_abs.tolist(),
            "relative": self.relative.tolist(),
            "tolerance": self.tolerance.tolist(),
            "ok": self.ok,
        }


def _result(table: Table, err: np.ndarray, seed: int, qdd_max: float) -> VerifyResult:
    """The summary of absolute errors ``err`` [N m or N], shape ``(samples, n)``."""
    effort = np.array([max(1.0, j.effort) for j in table.joints])
    mx = err.max(axis=0)
    return VerifyResult(
        len(err), seed, qdd_max, mx, np.median(err, axis=0), mx / effort, declared_tolerance(table)
    )


def _check_joints(table: Table, robot: RobotModel) -> None:
    names = [j.name for j in robot.joints]
    if names != [j.name for j in table.joints]:
        raise VerificationError(
            f"model joints {names} differ from table joints {[j.name for j in table.joints]}"
        )


def random_states(table: Table, samples: int, seed: int = 0, qdd_max: float = DEFAULT_QDD_MAX):
    """Seeded random states within the table's range.

    q is uniform over each joint's range, qd uniform within its velocity limit, qdd uniform in
    ``[-qdd_max, qdd_max]``.

    Returns:
        ``(q, qd, qdd)``, each of shape ``(samples, n)``.
    """
    rng = np.random.default_rng(seed)
    lo = np.array([j.lower for j in table.joints])
    hi = np.array([j.upper for j in table.joints])
    vel = np.array([j.velocity for j in table.joints])
    n = table.dof
    return (
        rng.uniform(lo, hi, size=(samples, n)),
        rng.uniform(-vel, vel, size=(samples, n)),
        rng.uniform(-qdd_max, qdd_max, size=(samples, n)),
    )


def declared_tolerance(table: Table) -> np.ndarray:
    """The table's tolerance per joint [N m or N]."""
    return np.asarray(table.meta["tolerance"]["absolute"], dtype=np.float64)


def verify_table(
    table: Table,
    robot: RobotModel,
    samples: int = 1000,
    seed: int = 0,
    qdd_max: float = DEFAULT_QDD_MAX,
    rigid: bool = False,
) -> VerifyResult:
    """Compare ``table.torque`` with Pinocchio at ``samples`` random states.

    The reference is ``pin.rnea`` (with the model's rotor inertia) plus the drive friction, or, with
    ``rigid``, the rigid-body RNEA alone.

    Raises:
        VerificationError: the model's joints are not the table's.
    """
    err = torque_errors(table, robot, samples, seed, qdd_max, rigid)
    return _result(table, err, seed, qdd_max)


def torque_errors(
    table: Table,
    robot: RobotModel,
    samples: int = 1000,
    seed: int = 0,
    qdd_max: float = DEFAULT_QDD_MAX,
    rigid: bool = False,
) -> np.ndarray:
    """``|tau_table - tau_pinocchio|`` [N m or N] at seeded random states, shape ``(samples, n)``.

    Raises:
        VerificationError: the model's joints are not the table's.
    """
    _check_joints(table, robot)
    q, qd, qdd = random_states(table, samples, seed, qdd_max)
    tau = table.torque(q, qd, qdd, rigid=rigid)
    data = robot.model.createData()
    ref = np.stack([robot.reference_torque(q[i], qd[i], qdd[i], data, rigid) for i in range(samples)])
    return np.abs(tau - ref)


def random_payload(rng: np.random.Generator, max_mass: float = 10.0) -> Payload:
    """A random physical payload: mass up to ``max_mass`` [kg], centre of mass within 0.2 m, any inertia."""
    a, b = rng.uniform(0.001, 0.1, 2)
    c = rng.uniform(abs(a - b), a + b)  # principal moments that satisfy the triangle inequality
    r, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    i = r @ np.diag([a, b, c]) @ r.T
    return Payload(
        rng.uniform(0, max_mass), rng.uniform(-0.2, 0.2, 3), i[[0, 0, 0, 1, 1, 2], [0, 1, 2, 1, 2, 2]]
    )


def random_gravity(rng: np.random.Generator) -> np.ndarray:
    """A random gravity vector [m/s^2]: any direction, magnitude up to 20 m/s^2."""
    d = rng.normal(size=3)
    return d / np.linalg.norm(d) * rng.uniform(0.0, 20.0)


def with_payload(robot: RobotModel, link: str, payload: Payload | None, gravity: np.ndarray) -> pin.Model:
    """The robot's Pinocchio model with ``payload`` on the body that carries ``link``, and ``gravity``."""
    m = robot.model.copy()
    if payload is not None:
        frame = m.frames[m.getFrameId(link)]
        body = pin.Inertia(payload.mass, payload.com, Payload.matrix_of(payload.inertia))
        m.inertias[frame.parentJoint] += frame.placement.act(body)
    m.gravity = pin.Motion(np.asarray(gravity, dtype=np.float64), np.zeros(3))
    return m


def verify_payloads(
    table: Table,
    robot: RobotModel,
    samples: int = 100,
    seed: int = 0,
    qdd_max: float = DEFAULT_QDD_MAX,
    per_payload: int = 10,
) -> VerifyResult:
    """Compare ``table.torque`` with a payload and a gravity vector against Pinocchio, drives included.

    Every ``per_payload`` random states share a random payload (when the table has a payload link) and
    gravity vector (when it has a gravity basis); the reference adds the payload's inertia to the body that
    carries the link and sets the model's gravity.

    Raises:
        VerificationError: the model's joints are not the table's.
    """
    _check_joints(table, robot)
    rng = np.random.default_rng(seed + 1)
    q, qd, qdd = random_states(table, samples, seed, qdd_max)
    link = table.payload_link["link"] if table.payload_link else None
    err = np.empty((samples, table.dof))
    for s0 in range(0, samples, per_payload):
        payload = random_payload(rng) if link else None
        gravity = random_gravity(rng) if table.gravity_basis else None
        sl = slice(s0, min(samples, s0 + per_payload))
        tau = table.torque(q[sl], qd[sl], qdd[sl], payload=payload, gravity=gravity)
        m = with_payload(robot, link, payload, table.gravity_vector if gravity is None else gravity)
        d = m.createData()
        for k, s in enumerate(range(sl.start, sl.stop)):
            ref = pin.rnea(m, d, robot.pin_q(q[s]), qd[s], qdd[s]) + robot.drives.friction(qd[s])
            err[s] = np.abs(tau[k] - ref)
    return _result(table, err, seed, qdd_max)
