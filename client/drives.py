"""Joint drives: rotor inertia and friction, reflected to the joint side.

Friction depends on the joint velocity, not the configuration, so it is evaluated beside the table:

    tau_friction = viscous * qd + (coulomb_pos if qd > 0 else coulomb_neg if qd < 0 else 0)

Rotor inertia (armature) is constant on the diagonal of J, so it is sampled into the table's J.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import numpy.typing as npt

__all__ = ["Drives"]


class Drives(NamedTuple):
    """Joint-side drive parameters, one value per joint, in table order.

    Attributes:
        armature: rotor inertia reflected to the joint [kg m^2] (or [kg]); already included in J.
        viscous: viscous friction coefficient [N m s/rad] (or [N s/m]).
        coulomb_pos: Coulomb friction while qd > 0 [N m] (or [N]).
        coulomb_neg: Coulomb friction while qd < 0 [N m] (or [N]); usually negative.
    """

    armature: np.ndarray
    viscous: np.ndarray
    coulomb_pos: np.ndarray
    coulomb_neg: np.ndarray

    @classmethod
    def zeros(cls, n: int) -> Drives:
        """No drive model: frictionless, no rotor inertia."""
        return cls(*(np.zeros(n) for _ in range(4)))

    @classmethod
    def from_json(cls, doc: list[dict]) -> Drives:
        """From a table header's ``drives`` list (one object per joint)."""
        return cls(*(np.array([float(d[k]) for d in doc]) for k in cls._fields))

    def to_json(self, names: list[str]) -> list[dict]:
        """For a table header: one object per joint."""
        return [
            {"joint": name, **{k: float(getattr(self, k)[i]) for k in self._fields}}
            for i, name in enumerate(names)
        ]

    def friction(self, qd: npt.ArrayLike) -> np.ndarray:
        """Friction torque at joint velocities ``qd`` [rad/s or m/s], shape ``(n,)`` or ``(B, n)``.

        Returns:
            tau_friction [N m or N], the shape of ``qd``.
        """
        qd = np.asarray(qd, dtype=np.float64)
        coulomb = np.where(qd > 0, self.coulomb_pos, np.where(qd < 0, self.coulomb_neg, 0.0))
        return self.viscous * qd + coulomb
