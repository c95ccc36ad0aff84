"""Offline table builder: samples G, J and C_i of a URDF with Pinocchio into one csm table file.

The names below are imported when first used: without Pinocchio (csm installed without its ``tablegen``
extra) ``csm-tablegen --version`` and its message saying what to install still work.
"""

from __future__ import annotations

import importlib

from .errors import BuildError, ModelError, TablegenError, VerificationError

# name -> the module that defines it, imported on first use
_LAZY = {
    **dict.fromkeys(
        ("DEFAULT_POINTS", "DEFAULT_TOLERANCE", "DTYPES", "BuildReport", "build_table"), ".build"
    ),
    **dict.fromkeys(("MODES", "detect_dependencies", "plan_groups"), ".grid"),
    **dict.fromkeys(("RobotModel", "load_urdf"), ".model"),
    **dict.fromkeys(("Sampler", "sample_points"), ".sampler"),
    **dict.fromkeys(("DEFAULT_QDD_MAX", "VerifyResult", "random_states", "verify_table"), ".verify"),
}


def __getattr__(name: str):
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(module, __name__), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_LAZY})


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
