"""Offline table builder: samples G, J and C_i of a URDF with Pinocchio into one csm table file."""

from .build import DEFAULT_POINTS, DEFAULT_TOLERANCE, DTYPES, BuildReport, build_table
from .errors import BuildError, ModelError, TablegenError, VerificationError
from .grid import MODES, detect_dependencies, plan_groups
from .model import RobotModel, load_urdf
from .sampler import Sampler, sample_points
from .verify import DEFAULT_QDD_MAX, VerifyResult, random_states, verify_table

__all__ = [
    "DEFAULT_POINTS",
    "DEFAULT_QDD_MAX",
    "DEFAULT_TOLERANCE",
    "DTYPES",
    "MODES",
    "BuildError",
    "BuildReport",
    "ModelError",
    "RobotModel",
    "Sampler",
    "TablegenError",
    "VerificationError",
    "VerifyResult",
    "build_table",
    "detect_dependencies",
    "load_urdf",
    "plan_groups",
    "random_states",
    "sample_points",
    "verify_table",
]
