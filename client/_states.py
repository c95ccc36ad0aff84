"""Validation of joint-space states given by callers."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from .errors import InputError


def as_states(name: str, x: npt.ArrayLike, dof: int, joint_names=None) -> tuple[np.ndarray, bool]:
    """``x`` as a float64 batch of shape ``(B, dof)``, and whether it was a single state.

    Raises:
        InputError: wrong shape, empty batch, or a non-finite value.
    """
    try:
        a = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise InputError(f"{name} must be numbers, got {type(x).__name__}: {e}") from e
    single = a.ndim == 1
    if single:
        a = a[None, :]
    if a.ndim != 2 or a.shape[1] != dof or a.shape[0] == 0:
        raise InputError(f"{name} has shape {np.shape(x)}, expected ({dof},) or (B, {dof}) with B >= 1")
    if not np.all(np.isfinite(a)):
        b, j = np.argwhere(~np.isfinite(a))[0]
        label = f" (joint {joint_names[j]!r})" if joint_names is not None else ""
        raise InputError(f"{name}[{b}, {j}]{label} is {a[b, j]}, expected a finite number")
    return a, single


def as_batch(q, qd, qdd, dof: int, joint_names=None) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool]:
    """Validate a torque query's three arrays together.

    Raises:
        InputError: any array is malformed, or their shapes differ.
    """
    qa, single = as_states("q", q, dof, joint_names)
    qda, _ = as_states("qd", qd, dof, joint_names)
    qdda, _ = as_states("qdd", qdd, dof, joint_names)
    if not (qa.shape == qda.shape == qdda.shape):
        raise InputError(f"q, qd, qdd shapes differ: {np.shape(q)}, {np.shape(qd)}, {np.shape(qdd)}")
    return qa, qda, qdda, single


def stacked_states(q, qd, qdd, dof: int) -> np.ndarray | None:
    """``(q, qd, qdd)`` as one float64 array, shape ``(3, dof)`` or ``(3, B, dof)``, if well formed.

    One conversion and one finiteness check for the three: the fast path of torque queries. Returns
    ``None`` for anything unusual, which :func:`as_batch` then names.
    """
    try:
        s = np.asarray((q, qd, qdd), dtype=np.float64)
    except (ValueError, TypeError):
        return None
    if s.ndim in (2, 3) and s.shape[-1] == dof and s.size and np.isfinite(s).all():
        return s
    return None
