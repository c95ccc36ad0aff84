"""Reference implementations of the formulations in the seed review's Table 1, run over a counting scalar.

Each module follows its paper's structure; speed is not the point. Every one computes the inverse dynamics
of a Denavit-Hartenberg chain (:mod:`.dh`) from one joint state, over :class:`.scalar.Counted` numbers, so
that each multiplication, addition and trigonometric evaluation is counted as it happens
(:func:`.scalar.count`); :mod:`.run` checks each against Pinocchio's ``rnea`` and counts it.
"""

from . import csm, hollerbach3, hollerbach4, kane, newton_euler, uicker_kahn, waters

#: name -> (the review's multiplications and additions for n = 6, the growth exponent it claims, torque)
FORMULATIONS = {
    "Uicker/Kahn, Lagrangian with 4x4 matrices": (66271, 51548, 4, uicker_kahn.torque),
    "Waters, backward-recursive Lagrangian": (7051, 5652, 2, waters.torque),
    "Hollerbach, forward-recursive Lagrangian, 4x4": (4388, 3586, 1, hollerbach4.torque),
    "Hollerbach, forward-recursive Lagrangian, 3x3": (2195, 1719, 1, hollerbach3.torque),
    "recursive Newton-Euler (Luh, Walker, Paul)": (852, 738, 1, newton_euler.torque),
    "Kane/Levinson": (646, 394, 1, kane.torque),
    "Raibert/Horn configuration space method": (468, 264, 3, csm.torque),
}

__all__ = [
    "FORMULATIONS",
    "csm",
    "hollerbach3",
    "hollerbach4",
    "kane",
    "newton_euler",
    "uicker_kahn",
    "waters",
]
