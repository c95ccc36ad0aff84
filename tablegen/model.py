"""The robot model a table is built from: a Pinocchio model plus the joint data tables record."""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass
from pathlib import Path
from xml.etree import ElementTree

import numpy as np
import numpy.typing as npt
import pinocchio as pin
from csm.client.drives import Drives
from csm.client.tablefile import Joint, check_robot_name

from .drives import JOINT_KEYS, drive_file_for, read_drive_file
from .errors import ModelError

__all__ = ["RobotModel", "load_urdf"]

# Used where a URDF gives no (or a zero) limit, so that verification still has a finite range.
DEFAULT_VELOCITY = 1.0


def _joint_type(shortname: str) -> str | None:
    """``revolute``, ``continuous`` or ``prismatic`` for Pinocchio's 1-DOF joint models, else ``None``."""
    name = shortname.removeprefix("JointModel")
    if name.startswith(("RUB", "RevoluteUnbounded")):
        return "continuous"
    if name.startswith(("RX", "RY", "RZ", "RevoluteUnaligned")):
        return "revolute"
    if name.startswith(("PX", "PY", "PZ", "PrismaticUnaligned")):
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
        drives: rotor inertia and friction per joint; the armature is also set in ``model.armature``.
        drive_source: where the drive values came from (``{"file", "sha256"}``), or ``None`` (URDF only).
        locked: joints fixed at a position [rad or m] before building, by name.
    """

    name: str
    model: pin.Model
    joints: tuple[Joint, ...]
    source_sha256: str
    source_name: str
    drives: Drives
    drive_source: dict | None = None
    locked: dict | None = None
    nonphysical: tuple[str, ...] = ()

    @classmethod
    def from_pinocchio(
        cls,
        model: pin.Model,
        name: str,
        source_name: str,
        source_sha256: str,
        drive_values: dict[str, dict[str, float]] | None = None,
        drive_source: dict | None = None,
        locked: dict | None = None,
        allow_nonphysical: bool = False,
        nonphysical: tuple[str, ...] = (),
    ) -> RobotModel:
        """Wrap a Pinocchio model after checking its joints are supported 1-DOF joints, its bodies physical.

        Drives come from the model (``armature``, and URDF ``damping`` and ``friction`` as viscous and
        symmetric Coulomb friction), with ``drive_values`` (joint-side, by joint name) replacing them
        for the joints they list.

        A body whose inertia is not positive semi-definite or breaks the triangle inequality is refused,
        unless ``allow_nonphysical``: it is then listed in ``nonphysical`` (and in the table built from it).

        Raises:
            ModelError: floating base, multi-DOF joint, no joints, an invalid name or a non-physical body.
        """
        try:
            check_robot_name(name)
        except ValueError as e:
            raise ModelError(f"{e}; pass a valid one with --name") from None
        if model.njoints < 2:
            raise ModelError(f"model {name!r} has no movable joints")
        # Bodies are the URDF's links summed, and a sum of physical inertias is physical: their own check
        # finds something new only where the links were not checked (a model built in code).
        found = list(nonphysical)
        for jid in range(1, model.njoints):
            problem = _check_inertia(f"body of joint {model.names[jid]!r}", model.inertias[jid])
            if problem and not nonphysical:
                found.append(problem)
        if found and not allow_nonphysical:
            raise ModelError(
                f"{found[0]}; pass --allow-nonphysical to build it anyway (the table records it)"
            )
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
        n = len(joints)
        iv = [model.joints[j].idx_v for j in range(1, model.njoints)]
        d = {
            "armature": np.array([model.armature[i] for i in iv], dtype=float),
            "viscous": np.array([model.damping[i] for i in iv], dtype=float),
            "coulomb_pos": np.array([model.friction[i] for i in iv], dtype=float),
            "coulomb_neg": -np.array([model.friction[i] for i in iv], dtype=float),
        }
        for jname, values in (drive_values or {}).items():
            k = [j.name for j in joints].index(jname)
            for key in JOINT_KEYS:
                d[key][k] = values[key]
        model = model.copy()
        for k in range(n):
            model.armature[iv[k]] = d["armature"][k]
        drives = Drives(**d)
        return cls(
            name, model, tuple(joints), source_sha256, source_name, drives, drive_source, locked, tuple(found)
        )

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
        """Pinocchio's RNEA, rotor inertia included, no friction: joint torques [N m or N], shape ``(n,)``."""
        data = data or self.model.createData()
        return np.array(
            pin.rnea(self.model, data, self.pin_q(q), np.asarray(qd, float), np.asarray(qdd, float))
        )

    def reference_torque(self, q, qd, qdd, data: pin.Data | None = None, rigid: bool = False) -> np.ndarray:
        """The torque a table must reproduce: RNEA plus friction, or rigid-body RNEA only [N m or N]."""
        tau = self.rnea(q, qd, qdd, data)
        if rigid:
            return tau - self.drives.armature * np.asarray(qdd, float)
        return tau + self.drives.friction(qd)


def load_urdf(
    path: str | Path,
    name: str | None = None,
    *,
    drives: str | Path | None = "auto",
    lock: dict[str, float] | None = None,
    allow_nonphysical: bool = False,
) -> RobotModel:
    """Load a fixed-base URDF.

    Args:
        path: the URDF file.
        name: robot name to use instead of the URDF's.
        drives: drive-parameter file; ``"auto"`` uses ``<stem>.drives.json`` beside the URDF if it exists,
            ``None`` uses the URDF's ``<dynamics>`` only.
        lock: joints to fix, name -> position [rad or m]; the table is built for the reduced model.
        allow_nonphysical: build links whose inertia is not positive semi-definite or breaks the triangle
            inequality (published models sometimes have them), listing them in ``nonphysical``.

    Raises:
        ModelError: unreadable or unsupported URDF, an unreadable or non-physical inertial, a mimic joint,
            a bad drive file, or a bad lock.
    """
    path = Path(path)
    try:
        text = path.read_bytes()
    except OSError as e:
        raise ModelError(f"cannot read URDF {str(path)!r}: {e.strerror or e}") from e
    try:
        xml = text.decode()
        nonphysical, mimics = _check_urdf(path, xml)
        model = pin.buildModelFromXML(xml)
    except (RuntimeError, ValueError, UnicodeDecodeError) as e:
        raise ModelError(f"Pinocchio cannot parse URDF {str(path)!r}: {e}") from e
    robot = model.name if name is None else name
    if not robot and name is None:
        raise ModelError(f"URDF {str(path)!r} has no robot name; pass one with --name")
    if lock:
        model = _lock(model, lock)
    for jname, master in mimics.items():
        if jname in model.names:
            raise ModelError(
                f"joint {jname!r} mimics {master!r}; mimic joints are not supported (a table would treat "
                "them as independent): lock it with --lock, or remove the <mimic>"
            )
    names = [model.names[j] for j in range(1, model.njoints)]
    drive_values, drive_source = None, None
    drive_path = drive_file_for(path) if drives == "auto" else Path(drives) if drives else None
    if drive_path is not None and (drives != "auto" or drive_path.exists()):
        drive_values, sha = read_drive_file(drive_path, names)
        drive_source = {"file": drive_path.name, "sha256": sha}
    return RobotModel.from_pinocchio(
        model,
        robot,
        path.name,
        hashlib.sha256(text).hexdigest(),
        drive_values,
        drive_source,
        dict(lock) if lock else None,
        allow_nonphysical,
        tuple(nonphysical),
    )


def _lock(model: pin.Model, lock: dict[str, float]) -> pin.Model:
    names = [model.names[j] for j in range(1, model.njoints)]
    q = pin.neutral(model)
    ids = []
    for jname, value in lock.items():
        if jname not in names:
            raise ModelError(f"cannot lock joint {jname!r}: not one of {names}")
        jid = model.getJointId(jname)
        jm = model.joints[jid]
        if jm.nq != 1:
            raise ModelError(f"cannot lock joint {jname!r}: only 1-DOF joints can be locked")
        lo, hi = model.lowerPositionLimit[jm.idx_q], model.upperPositionLimit[jm.idx_q]
        if not lo <= value <= hi:
            raise ModelError(
                f"cannot lock joint {jname!r} at {value}: outside its limits [{lo:.6g}, {hi:.6g}]"
            )
        q[jm.idx_q] = value
        ids.append(jid)
    if len(ids) == len(names):
        raise ModelError("cannot lock every joint: nothing would be left to tabulate")
    return pin.buildReducedModel(model, ids, q)


def _check_inertia(what: str, inertia: pin.Inertia) -> str | None:
    """Refuse a non-physical rigid body.

    That is a negative or non-finite mass, or a rotational inertia about the centre of mass that is not
    positive semi-definite or breaks the triangle inequality. A non-finite or negative mass is an error; a
    non-physical rotational inertia is returned as a message, for the caller to refuse or record.
    """
    m = float(inertia.mass)
    i = np.asarray(inertia.inertia, dtype=float)
    if not (math.isfinite(m) and m >= 0 and np.isfinite(i).all() and np.isfinite(inertia.lever).all()):
        raise ModelError(
            f"{what} has mass {m} and inertia {i.tolist()}; expected finite values and mass >= 0"
        )
    return _rotational_problem(what, i)


def _rotational_problem(what: str, i: np.ndarray) -> str | None:
    scale = max(1.0, float(np.abs(i).max()))
    tol = 1e-12 * scale
    ev = np.linalg.eigvalsh((i + i.T) / 2)
    if ev[0] < -tol:
        return (
            f"{what} has an inertia about its centre of mass with eigenvalue {ev[0]:.6g} < 0, "
            "expected positive semi-definite"
        )
    a, b, c = ev
    if a + b < c - tol:
        return (
            f"{what} has principal moments {a:.6g}, {b:.6g}, {c:.6g} that break the triangle inequality "
            f"({a:.6g} + {b:.6g} < {c:.6g}); no rigid body has them"
        )
    return None


def _check_urdf(path: Path, xml: str) -> tuple[list[str], dict[str, str]]:
    """Refuse what the URDF parser passes silently.

    That is inertial values it cannot read (the link would become massless), non-physical inertias, and
    mimic joints (which a table would treat as independent). Returns the non-physical links found, and
    the mimic joints with their masters.
    """
    try:
        root = ElementTree.fromstring(xml)
    except ElementTree.ParseError as e:
        raise ModelError(f"cannot parse URDF {str(path)!r}: not XML: {e}") from e
    found = []
    for link in root.iter("link"):
        inertial = link.find("inertial")
        if inertial is None:
            continue
        what = f"link {link.get('name')!r}"
        mass = inertial.find("mass")
        values = {}
        for tag, keys in (("mass", ("value",)), ("inertia", ("ixx", "ixy", "ixz", "iyy", "iyz", "izz"))):
            el = inertial.find(tag)
            for k in keys:
                raw = el.get(k) if el is not None else None
                try:
                    values[k] = float(raw)
                except (TypeError, ValueError):
                    raise ModelError(f"{what}: <inertial><{tag} {k}={raw!r}> is not a number") from None
                if not math.isfinite(values[k]):
                    raise ModelError(f"{what}: <inertial><{tag} {k}={raw!r}> is not a finite number")
        if mass is not None and values["value"] < 0:
            raise ModelError(f"{what}: mass {values['value']} < 0")
        i = np.array(
            [
                [values["ixx"], values["ixy"], values["ixz"]],
                [values["ixy"], values["iyy"], values["iyz"]],
                [values["ixz"], values["iyz"], values["izz"]],
            ]
        )
        problem = _rotational_problem(what, i)
        if problem:
            found.append(problem)
    mimics = {}
    for joint in root.iter("joint"):
        mimic = joint.find("mimic")
        if mimic is not None:
            mimics[str(joint.get("name"))] = str(mimic.get("joint"))
    return found, mimics
