"""The robot model a table is built from: a Pinocchio model plus the joint data tables record."""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt
import pinocchio as pin

from client.table import Joint

from .errors import ModelError

__all__ = ["RobotModel", "load_urdf"]

# Used where a URDF gives no (or a zero) limit, so that verification still has a finite range.
DEFAULT_VELOCITY = 1.0


def _joint_type(shortname: str) -> str | None:
    if "RevoluteUnbounded" in shortname or shortname.startswith("JointModelRUB"):
        return "continuous"
    if shortname.startswith(("JointModelRevolute", "JointModelR")) and not shortname.startswith(
        "JointModelRevoluteUnbounded"
    ):
        return "revolute"
    if shortname.startswith(("JointModelPrismatic", "JointModelP")) and not shortname.startswith(
        "JointModelPlanar"
    ):
        return "prismatic"
    return None


@dataclass(frozen=True)
class RobotModel:
    """A fixed-base model whose joints each have one degree of freedom.

    Attributes:
        name: robot name (from the URDF unless overridden).
        model: the Pinocchio model.
        joints: joint descriptions in Pinocchio's order, which is the table's order.
        source_sha256: sha256 of the URDF text, or of a description of an in-memory model.
        source_name: file name of the URDF, or a label.
    """

    name: str
    model: pin.Model
    joints: tuple[Joint, ...]
    source_sha256: str
    source_name: str

    @classmethod
    def from_pinocchio(cls, model: pin.Model, name: str, source_name: str, source_sha256: str) -> RobotModel:
        """Wrap a Pinocchio model after checking every joint is a supported 1-DOF joint.

        Raises:
            ModelError: floating base, multi-DOF joint or no joints.
        """
        if model.njoints < 2:
            raise ModelError(f"model {name!r} has no movable joints")
        joints = []
        for jid in range(1, model.njoints):
            jm = model.joints[jid]
            kind = _joint_type(jm.shortname())
            jname = model.names[jid]
            if kind is None or jm.nv != 1:
                raise ModelError(
                    f"joint {jname!r} is {jm.shortname()} with {jm.nv} DOF; tables support fixed-base models "
                    "whose joints are revolute, continuous or prismatic (1 DOF each); floating, planar, "
                    "spherical and other multi-DOF joints are not supported"
                )
            iq, iv = jm.idx_q, jm.idx_v
            if kind == "continuous":
                lower, upper = -math.pi, math.pi
            else:
                lower, upper = float(model.lowerPositionLimit[iq]), float(model.upperPositionLimit[iq])
                if not (math.isfinite(lower) and math.isfinite(upper) and upper > lower):
                    raise ModelError(
                        f"joint {jname!r} ({kind}) has position limits [{lower}, {upper}]; a finite range "
                        "with lower < upper is required (use a continuous joint for an unbounded angle)"
                    )
            vel = float(model.velocityLimit[iv])
            joints.append(
                Joint(
                    name=jname,
                    type=kind,
                    lower=lower,
                    upper=upper,
                    effort=float(model.effortLimit[iv]) if math.isfinite(model.effortLimit[iv]) else 0.0,
                    velocity=vel if math.isfinite(vel) and vel > 0 else DEFAULT_VELOCITY,
                )
            )
        return cls(name, model, tuple(joints), source_sha256, source_name)

    @property
    def dof(self) -> int:
        """Number of joints."""
        return len(self.joints)

    def pin_q(self, q: npt.ArrayLike) -> np.ndarray:
        """Pinocchio configuration vector for joint coordinates ``q`` [rad or m], shape ``(n,)``.

        Continuous joints are stored by Pinocchio as ``(cos q, sin q)``.
        """
        q = np.asarray(q, dtype=np.float64)
        if self.model.nq == self.dof:
            return q
        out = np.empty(self.model.nq)
        for i, jid in enumerate(range(1, self.model.njoints)):
            jm = self.model.joints[jid]
            if jm.nq == 2:
                out[jm.idx_q : jm.idx_q + 2] = (math.cos(q[i]), math.sin(q[i]))
            else:
                out[jm.idx_q] = q[i]
        return out

    def rnea(self, q: npt.ArrayLike, qd: npt.ArrayLike, qdd: npt.ArrayLike, data: pin.Data | None = None):
        """Reference inverse dynamics from Pinocchio: joint torques [N m or N], shape ``(n,)``."""
        data = data or self.model.createData()
        return np.array(
            pin.rnea(self.model, data, self.pin_q(q), np.asarray(qd, float), np.asarray(qdd, float))
        )


def load_urdf(path: str | Path, name: str | None = None) -> RobotModel:
    """Load a fixed-base URDF.

    Args:
        path: the URDF file.
        name: robot name to use instead of the URDF's.

    Raises:
        ModelError: unreadable or unsupported URDF.
    """
    path = Path(path)
    try:
        text = path.read_bytes()
    except OSError as e:
        raise ModelError(f"cannot read URDF {str(path)!r}: {e.strerror or e}") from e
    try:
        model = pin.buildModelFromXML(text.decode())
    except (RuntimeError, ValueError, UnicodeDecodeError) as e:
        raise ModelError(f"Pinocchio cannot parse URDF {str(path)!r}: {e}") from e
    robot = name or model.name
    if not robot:
        raise ModelError(f"URDF {str(path)!r} has no robot name; pass one with --name")
    return RobotModel.from_pinocchio(model, robot, path.name, hashlib.sha256(text).hexdigest())
