"""Sampling G, J and C_i with Pinocchio, one configuration or a whole grid, in parallel workers."""

from __future__ import annotations

import os
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from multiprocessing import get_context

import numpy as np
import pinocchio as pin
from csm.client.tablefile import packed_size

from .errors import BuildError
from .model import RobotModel

__all__ = ["Sampler", "sample_points"]


class Sampler:
    """Evaluates the packed CSM coefficients ``[G, triu(J), triu(C_1), ..., triu(C_n)]`` at configurations.

    ``C_i`` is the symmetric part of Pinocchio's Coriolis matrix stack: the Coriolis matrix is linear in the
    velocity, so ``Gamma[:, :, k] = computeCoriolisMatrix(q, e_k)`` and ``C_i = (Gamma_i + Gamma_i^T) / 2``.
    With ``velocity=False`` the C_i are left zero (n Coriolis matrices a point fewer): a table of the
    lagrangian representation takes them from J.
    """

    def __init__(self, robot: RobotModel, velocity: bool = True):
        self.robot = robot
        self.velocity = velocity
        self.data = robot.model.createData()
        n = robot.dof
        self.n = n
        self.width = sum(packed_size(k, n) for k in "GJC")
        self._triu = np.triu_indices(n)
        self._eye = np.eye(n)

    def __call__(self, q: np.ndarray) -> np.ndarray:
        """Packed coefficients at joint positions ``q`` [rad or m], shape ``(n,)`` -> ``(width,)``."""
        pq = self.robot.pin_q(q)
        return self._terms(self.robot.model, self.data, pq)

    def _terms(self, m: pin.Model, d: pin.Data, pq: np.ndarray) -> np.ndarray:
        n = self.n
        out = np.empty(self.width)
        out[:n] = pin.computeGeneralizedGravity(m, d, pq)
        jm = pin.crba(m, d, pq)  # upper triangle only
        tri = len(self._triu[0])
        out[n : n + tri] = jm[self._triu]
        if not self.velocity:
            out[n + tri :] = 0.0
            return out
        gamma = np.empty((n, n, n))
        for k in range(n):
            gamma[:, :, k] = pin.computeCoriolisMatrix(m, d, pq, self._eye[k])
        sym = 0.5 * (gamma + gamma.transpose(0, 2, 1))
        out[n + tri :] = sym[:, self._triu[0], self._triu[1]].ravel()
        return out

    def many(self, qs: np.ndarray) -> np.ndarray:
        """Packed coefficients at each row of ``qs``, shape ``(P, n)`` -> ``(P, width)``."""
        return np.stack([self(q) for q in qs]) if len(qs) else np.empty((0, self.width))


_worker: Sampler | None = None


def _init_worker(robot: RobotModel, velocity: bool = True) -> None:
    global _worker
    _worker = Sampler(robot, velocity)


def _run_chunk(qs: np.ndarray) -> np.ndarray:
    assert _worker is not None
    return _worker.many(qs)


def sample_points(
    robot: RobotModel,
    qs: np.ndarray,
    workers: int | None = None,
    progress: Callable[[int], None] | None = None,
    chunk: int = 512,
    velocity: bool = True,
) -> np.ndarray:
    """Sample the packed coefficients at every row of ``qs``.

    Args:
        robot: the model.
        qs: joint positions [rad or m], shape ``(P, n)``.
        workers: processes to use; ``None`` means every core, 1 samples in this process.
        progress: called with the number of points finished after each chunk.
        chunk: points per task.
        velocity: sample the C_i too (else they are zero).

    Returns:
        Packed coefficients, shape ``(P, width)``.
    """
    workers = workers or os.cpu_count() or 1
    total = len(qs)
    if workers <= 1 or total <= chunk:
        s = Sampler(robot, velocity)
        out = np.empty((total, s.width))
        for i in range(0, total, chunk):
            out[i : i + chunk] = s.many(qs[i : i + chunk])
            if progress:
                progress(min(chunk, total - i))
        return out
    pieces = [qs[i : i + chunk] for i in range(0, total, chunk)]
    results = []
    # spawn: no fork of a process that may hold threads (progress bars, zenoh).
    try:
        with ProcessPoolExecutor(
            workers, mp_context=get_context("spawn"), initializer=_init_worker, initargs=(robot, velocity)
        ) as ex:
            for r in ex.map(_run_chunk, pieces):
                results.append(r)
                if progress:
                    progress(len(r))
    except BrokenProcessPool as e:
        raise BuildError(f"a sampling worker died ({e}); retry with --workers 1 to see its error") from e
    return np.concatenate(results)
