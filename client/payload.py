"""A payload: a rigid body fixed to a table's payload link, and its 10 inertial parameters.

A table built with payload support holds the kinematic terms of the frame that the payload's joint turns in;
a payload's torques follow per state from its one body's Newton-Euler equations (``client/_rigid.py``),
exactly, and are linear in these parameters, which is what identification uses.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import numpy.typing as npt

from .errors import InputError

__all__ = [
    "MAX_COM",
    "MAX_INERTIA",
    "MAX_MASS",
    "Payload",
    "PayloadEstimate",
    "as_gravity",
    "identify",
    "inertial_parameters",
]

# Relative slack of the physical-consistency checks: round-off, not a real violation.
_SLACK = 1e-12
#: Bounds of a payload's values, libcsm's too (``CSM_PAYLOAD_MAX_*`` in ``csm.h``): beyond them no payload is
#: physical, and its arithmetic would overflow (an inertia of 1e308 made the eigenvalue solver fail).
MAX_MASS = 1e6  # kg
MAX_COM = 1e3  # m, each coordinate of the centre of mass
MAX_INERTIA = 1e9  # kg m^2, each of Ixx .. Izz
_INERTIA_NAMES = ("Ixx", "Ixy", "Ixz", "Iyy", "Iyz", "Izz")
_VALUE_NAMES = ("mass", "com[0]", "com[1]", "com[2]", *(f"inertia {n}" for n in _INERTIA_NAMES))


@dataclass(frozen=True, eq=False)
class Payload:
    """A rigid body fixed to the table's payload link.

    Attributes:
        mass: mass [kg], from 0 to :data:`MAX_MASS` (1e6).
        com: centre of mass [m], in the payload link's frame, shape ``(3,)``; each coordinate within
            :data:`MAX_COM` (1e3).
        inertia: inertia about the centre of mass [kg m^2], in the payload link's frame, as
            ``(Ixx, Ixy, Ixz, Iyy, Iyz, Izz)``, each within :data:`MAX_INERTIA` (1e9); positive
            semi-definite, with principal moments that satisfy the triangle inequality.

    Raises:
        InputError: a value is not finite or out of bounds, or the body is not physical; the message names
            the value or the condition that failed, as libcsm's ``csm_table_prepare`` does.
    """

    mass: float
    com: np.ndarray
    inertia: np.ndarray

    def __init__(self, mass: float, com: npt.ArrayLike = (0.0, 0.0, 0.0), inertia: npt.ArrayLike = (0,) * 6):
        try:
            part = "mass"
            m = float(mass)
            part = "com"
            c = np.array(com, dtype=np.float64).reshape(3)
            part = "inertia"
            i = np.array(inertia, dtype=np.float64).reshape(6)
        except OverflowError:  # an integer past float64, as a JSON query may hold one
            raise InputError(
                f"payload {part} holds an integer too large for float64; expected finite numbers"
            ) from None
        except (TypeError, ValueError) as e:
            raise InputError(
                f"payload needs a mass, a centre of mass of 3 and an inertia of 6 (Ixx, Ixy, Ixz, Iyy, Iyz, "
                f"Izz): {e}"
            ) from None
        cs, ins = c.tolist(), i.tolist()
        for name, x in zip(_VALUE_NAMES, [m, *cs, *ins], strict=True):
            if not math.isfinite(x):
                raise InputError(f"payload {name} is {x:g}, expected a finite number")
        if m < 0:
            raise InputError(f"payload mass {m:g} kg < 0")
        if m > MAX_MASS:
            raise InputError(f"payload mass {m:g} kg, expected at most {MAX_MASS:g} kg")
        for k, x in enumerate(cs):
            if abs(x) > MAX_COM:
                raise InputError(
                    f"payload com[{k}] is {x:g} m, expected a magnitude of at most {MAX_COM:g} m"
                )
        for name, x in zip(_INERTIA_NAMES, ins, strict=True):
            if abs(x) > MAX_INERTIA:
                raise InputError(
                    f"payload inertia {name} is {x:g} kg m^2, expected a magnitude of at most "
                    f"{MAX_INERTIA:g} kg m^2"
                )
        check_rotational(self.matrix_of(i))
        c.flags.writeable = False
        i.flags.writeable = False
        object.__setattr__(self, "mass", m)
        object.__setattr__(self, "com", c)
        object.__setattr__(self, "inertia", i)

    @staticmethod
    def matrix_of(i: np.ndarray) -> np.ndarray:
        """The symmetric 3x3 matrix of ``(Ixx, Ixy, Ixz, Iyy, Iyz, Izz)``."""
        xx, xy, xz, yy, yz, zz = i
        return np.array([[xx, xy, xz], [xy, yy, yz], [xz, yz, zz]])

    @classmethod
    def from_json(cls, doc) -> Payload:
        """From ``{"mass": m, "com": [x, y, z], "inertia": [Ixx, Ixy, Ixz, Iyy, Iyz, Izz]}``."""
        if not isinstance(doc, dict) or set(doc) - {"mass", "com", "inertia"} or "mass" not in doc:
            raise InputError(
                'payload must be {"mass": m, "com": [x, y, z], "inertia": [Ixx, Ixy, Ixz, Iyy, Iyz, Izz]}, '
                f"got {str(doc)[:120]}"
            )
        for k, v in doc.items():
            values = v if isinstance(v, list) else [v]
            if any(isinstance(x, bool) or not isinstance(x, (int, float)) for x in values):
                raise InputError(f"payload {k} is {str(v)[:60]}, expected numbers")
            for j, x in enumerate(values):
                if isinstance(x, int) and not -sys.float_info.max <= x <= sys.float_info.max:
                    where = f"{k}[{j}]" if isinstance(v, list) else k
                    raise InputError(
                        f"payload {where} is an integer of {len(str(abs(x)))} digits, expected a number in "
                        "float64 range"
                    )
        return cls(doc["mass"], doc.get("com", (0.0, 0.0, 0.0)), doc.get("inertia", (0.0,) * 6))

    @classmethod
    def from_vector(cls, v: npt.ArrayLike) -> Payload:
        """From the wire's 10 values: m, cx, cy, cz, Ixx, Ixy, Ixz, Iyy, Iyz, Izz."""
        v = np.asarray(v, dtype=np.float64).reshape(10)
        return cls(v[0], v[1:4], v[4:])

    def to_vector(self) -> np.ndarray:
        """The wire's 10 values: m, cx, cy, cz, Ixx, Ixy, Ixz, Iyy, Iyz, Izz."""
        return np.concatenate([[self.mass], self.com, self.inertia])

    def to_json(self) -> dict:
        """The JSON form of a query."""
        return {"mass": self.mass, "com": self.com.tolist(), "inertia": self.inertia.tolist()}


def check_rotational(i: np.ndarray) -> None:
    """Raise :class:`InputError` unless ``i`` (3x3, about the centre of mass) is a rigid body's inertia."""
    ev = np.linalg.eigvalsh(i / 2 + i.T / 2)  # halves first: i + i.T overflows near float64's limit
    tol = _SLACK * max(1.0, float(np.abs(ev).max()))
    if ev[0] < -tol:
        raise InputError(f"payload inertia has eigenvalue {ev[0]:.6g} < 0; expected positive semi-definite")
    a, b, c = ev
    if a + b < c - tol:
        raise InputError(
            f"payload principal moments {a:.6g}, {b:.6g}, {c:.6g} break the triangle inequality "
            f"({a:.6g} + {b:.6g} < {c:.6g}); no rigid body has them"
        )


def inertial_parameters(payload: Payload, rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """The payload's 10 inertial parameters in the frame of the joint that carries its link.

    Args:
        payload: the payload, in the link's frame.
        rotation: the link frame's orientation in the joint frame, 3x3.
        translation: the link frame's origin in the joint frame [m], shape ``(3,)``.

    Returns:
        ``[m, m cx, m cy, m cz, Ixx, Ixy, Iyy, Ixz, Iyz, Izz]``, the inertia about the joint frame's origin
        (Pinocchio's ``Inertia.toDynamicParameters`` order).
    """
    m = payload.mass
    c = rotation @ payload.com + translation
    i_c = rotation @ Payload.matrix_of(payload.inertia) @ rotation.T
    i_o = i_c + m * (float(c @ c) * np.eye(3) - np.outer(c, c))
    return np.array(
        [m, *(m * c), i_o[0, 0], i_o[0, 1], i_o[1, 1], i_o[0, 2], i_o[1, 2], i_o[2, 2]], dtype=np.float64
    )


def as_gravity(gravity: npt.ArrayLike) -> np.ndarray:
    """``gravity`` as 3 finite float64 values [m/s^2], or :class:`InputError` saying what it was."""
    try:
        g = np.array(gravity, dtype=np.float64)
    except (TypeError, ValueError):
        g = np.zeros(0)
    if g.shape != (3,) or not np.isfinite(g).all():
        raise InputError(f"gravity {np.asarray(gravity).tolist()} must be 3 finite numbers [m/s^2]")
    return g


class PayloadEstimate(NamedTuple):
    """A payload identified from measured torques.

    Attributes:
        payload: the payload, in the payload link's frame, or ``None`` when the estimate is not a physical
            body (see ``problem``).
        parameters: the 10 inertial parameters in the frame of the joint that carries the link,
            ``[m, m cx, m cy, m cz, Ixx, Ixy, Iyy, Ixz, Iyz, Izz]`` (inertia about the joint frame's origin).
        residual_rms: root mean square of the torques the estimate leaves unexplained [N m or N].
        rank: rank of the regressor; 10 when the states excite every parameter.
        condition: condition number of the regressor (large: poor excitation).
        problem: why the estimate is not a physical body, or ``""``.
    """

    payload: Payload | None
    parameters: np.ndarray
    residual_rms: float
    rank: int
    condition: float
    problem: str


def identify(
    regressor: np.ndarray, residual: np.ndarray, rotation: np.ndarray, translation: np.ndarray
) -> PayloadEstimate:
    """The payload whose torques explain ``residual`` best, by least squares: ``residual = Y pi``.

    Args:
        regressor: ``Y``, the payload's torques per unit inertial parameter, shape ``(B, n, 10)`` [N m or N
            per unit parameter].
        residual: measured torques minus the robot's own, shape ``(B, n)`` [N m or N].
        rotation: the payload link's orientation in the frame of the joint that carries it, ``(3, 3)``.
        translation: the payload link's origin in that joint's frame [m], ``(3,)``.

    Returns:
        :class:`PayloadEstimate`, with the payload in the link's frame.
    """
    y = np.asarray(regressor, dtype=np.float64).reshape(-1, 10)
    r = np.asarray(residual, dtype=np.float64).ravel()
    pi, _, rank, sv = np.linalg.lstsq(y, r, rcond=None)
    rms = float(np.sqrt(np.mean((y @ pi - r) ** 2)))
    cond = float(sv[0] / sv[-1]) if sv[-1] > 0 else float("inf")
    return _estimate(pi, rotation, translation, rms, int(rank), cond)


def _estimate(pi, rotation, translation, rms: float, rank: int, cond: float) -> PayloadEstimate:
    m = float(pi[0])
    problem = ""
    payload = None
    if m <= 0:
        problem = f"mass {m:.6g} kg <= 0"
    else:
        c = pi[1:4] / m
        i_o = np.array([[pi[4], pi[5], pi[7]], [pi[5], pi[6], pi[8]], [pi[7], pi[8], pi[9]]])
        i_c = i_o - m * (float(c @ c) * np.eye(3) - np.outer(c, c))
        com = rotation.T @ (c - translation)
        i_link = rotation.T @ i_c @ rotation
        try:
            payload = Payload(m, com, i_link[[0, 0, 0, 1, 1, 2], [0, 1, 2, 1, 2, 2]])
        except InputError as e:
            problem = str(e)
    return PayloadEstimate(payload, pi, rms, rank, cond, problem)
