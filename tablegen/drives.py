"""Drive-parameter files: motor-side rotor inertia and friction, reflected to the joints.

A drive file is JSON, ``{"joints": {"<joint name>": {...}, ...}}``, with for each listed joint either
motor-side values, reflected through the gear ratio ``G`` (motor turns per joint turn):

- ``Jm`` rotor inertia [kg m^2] -> armature ``Jm G^2``;
- ``B`` viscous friction [N m s/rad] -> ``B G^2``;
- ``Tc_pos``, ``Tc_neg`` Coulomb friction [N m] for qd > 0 and qd < 0 -> ``Tc |G|``;

or joint-side values ``armature``, ``viscous``, ``coulomb_pos``, ``coulomb_neg`` directly. Missing values
are 0. A listed joint's values replace what its URDF ``<dynamics damping friction>`` gives. Joints the
file does not list keep their URDF values.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

from .errors import ModelError

__all__ = ["JOINT_KEYS", "MOTOR_KEYS", "drive_file_for", "read_drive_file"]

MOTOR_KEYS = ("Jm", "G", "B", "Tc_pos", "Tc_neg")
JOINT_KEYS = ("armature", "viscous", "coulomb_pos", "coulomb_neg")


def drive_file_for(urdf: Path) -> Path:
    """The drive file looked for beside a URDF: ``<stem>.drives.json``."""
    return urdf.with_name(f"{urdf.stem}.drives.json")


def read_drive_file(path: Path, joint_names: list[str]) -> tuple[dict[str, dict[str, float]], str]:
    """Joint-side drive values per joint name, and the file's sha256.

    Raises:
        ModelError: unreadable file, unknown joint or key, or a non-numeric value.
    """
    try:
        raw = path.read_bytes()
        doc = json.loads(raw)
    except OSError as e:
        raise ModelError(f"cannot read drive file {str(path)!r}: {e.strerror or e}") from e
    except ValueError as e:
        raise ModelError(f"drive file {str(path)!r} is not valid JSON: {e}") from e
    joints = doc.get("joints") if isinstance(doc, dict) else None
    if not isinstance(joints, dict):
        raise ModelError(f"drive file {str(path)!r} needs an object 'joints' mapping joint names to values")
    out = {}
    for name, values in joints.items():
        if name not in joint_names:
            raise ModelError(f"drive file {str(path)!r} names joint {name!r}, not one of {joint_names}")
        if not isinstance(values, dict):
            raise ModelError(f"drive file {str(path)!r}: joint {name!r} must map keys to numbers")
        keys = set(values)
        motor, joint = keys & set(MOTOR_KEYS), keys & set(JOINT_KEYS)
        unknown = keys - set(MOTOR_KEYS) - set(JOINT_KEYS)
        if unknown or (motor and joint):
            raise ModelError(
                f"drive file {str(path)!r}: joint {name!r} has keys {sorted(keys)}; use either motor-side "
                f"{list(MOTOR_KEYS)} or joint-side {list(JOINT_KEYS)}"
            )
        try:
            v = {k: float(x) for k, x in values.items()}
        except (TypeError, ValueError) as e:
            raise ModelError(f"drive file {str(path)!r}: joint {name!r} has a non-numeric value: {e}") from e
        if motor:
            if "G" not in v:
                raise ModelError(
                    f"drive file {str(path)!r}: joint {name!r} gives motor-side values without 'G'"
                )
            g = v["G"]
            v = {
                "armature": v.get("Jm", 0.0) * g * g,
                "viscous": v.get("B", 0.0) * g * g,
                "coulomb_pos": v.get("Tc_pos", 0.0) * abs(g),
                "coulomb_neg": v.get("Tc_neg", 0.0) * abs(g),
            }
        out[name] = {k: v.get(k, 0.0) for k in JOINT_KEYS}
        if out[name]["armature"] < 0 or out[name]["viscous"] < 0:
            raise ModelError(
                f"drive file {str(path)!r}: joint {name!r} has negative rotor inertia or damping"
            )
    return out, hashlib.sha256(raw).hexdigest()
