"""Sampling G, J and C_i with Pinocchio, one configuration or a whole grid, in this process or in workers."""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from multiprocessing import get_context

import numpy as np
import pinocchio as pin
from csm.client.tablefile import packed_size

from .errors import BuildError
from .model import RobotModel

__all__ = ["POOL_SECONDS", "Sampler", "SamplingPool", "point_seconds", "sample_points"]

#: A sampling pass uses worker processes only when its points would take longer than this in one process
#: [s] (unless told how many workers to use): starting a worker imports Pinocchio and the package, about
#: half a second of CPU each, so workers pay only for grids of some hundred thousand points.
POOL_SECONDS = 4.0


def point_seconds(n: int, velocity: bool, mass: bool = True) -> float:
    """Roughly what one configuration costs :class:`Sampler` in one process [s] (measured on one core).

    About 5 us for G, 3 us more for the mass matrix, and 4 us per Coriolis matrix (``n`` of them for C_i).
    """
    return 5e-6 + (3e-6 if mass else 0.0) + (4e-6 * n if velocity else 0.0)


class Sampler:
    """Evaluates the packed CSM coefficients ``[G, triu(J), triu(C_1), ..., triu(C_n)]`` at configurations.

    ``C_i`` is the symmetric part of Pinocchio's Coriolis matrix stack: the Coriolis matrix is linear in the
    velocity, so ``Gamma[:, :, k] = computeCoriolisMatrix(q, e_k)`` and ``C_i = (Gamma_i + Gamma_i^T) / 2``.
    With ``velocity=False`` the C_i are left zero (n Coriolis matrices a point fewer): a table of the
    lagrangian representation takes them from J. With ``mass=False`` J is left zero too (no ``crba``): what
    the unit gravity terms need is G alone.
    """

    def __init__(self, robot: RobotModel, velocity: bool = True, mass: bool = True):
        self.robot = robot
        self.velocity = velocity
        self.mass = mass
        self.data = robot.model.createData()
        n = robot.dof
        self.n = n
        self.width = sum(packed_size(k, n) for k in "GJC")
        self._triu = np.triu_indices(n)
        self._eye = np.eye(n)

    def __call__(self, q: np.ndarray) -> np.ndarray:
        """Packed coefficients at joint positions ``q`` [rad or m], shape ``(n,)`` -> ``(width,)``."""
        out = np.zeros(self.width)
        self._terms(self.robot.pin_q(q), out)
        return out

    def _terms(self, pq: np.ndarray, out: np.ndarray) -> None:
        """Write the packed coefficients at Pinocchio configuration ``pq`` into ``out``.

        What is not sampled (C without ``velocity``, J and C without ``mass``) is left as it was: zeros.
        """
        m, d, n = self.robot.model, self.data, self.n
        out[:n] = pin.computeGeneralizedGravity(m, d, pq)
        if not self.mass:
            return
        jm = pin.crba(m, d, pq)  # upper triangle only
        tri = len(self._triu[0])
        out[n : n + tri] = jm[self._triu]
        if not self.velocity:
            return
        gamma = np.empty((n, n, n))
        for k in range(n):
            gamma[:, :, k] = pin.computeCoriolisMatrix(m, d, pq, self._eye[k])
        sym = 0.5 * (gamma + gamma.transpose(0, 2, 1))
        out[n + tri :] = sym[:, self._triu[0], self._triu[1]].ravel()

    def many(self, qs: np.ndarray) -> np.ndarray:
        """Packed coefficients at each row of ``qs``, shape ``(P, n)`` -> ``(P, width)``."""
        qs = np.asarray(qs, dtype=np.float64)
        out = np.zeros((len(qs), self.width))
        robot = self.robot
        same = robot.model.nq == robot.dof  # no continuous joint: Pinocchio's q is the table's
        for i, q in enumerate(qs):
            self._terms(q if same else robot.pin_q(q), out[i])
        return out


_workers: dict = {}


def _init_worker(models: Sequence[RobotModel]) -> None:
    _workers.clear()
    _workers["models"] = list(models)


def _run_chunk(task: tuple[int, bool, bool, np.ndarray]) -> np.ndarray:
    index, velocity, mass, qs = task
    key = (index, velocity, mass)
    if key not in _workers:
        _workers[key] = Sampler(_workers["models"][index], velocity, mass)
    return _workers[key].many(qs)


class SamplingPool:
    """Where one build samples: in this process, or in worker processes shared by all its sampling passes.

    The workers are started by the first pass that uses them and end with :meth:`close` (or the ``with``
    block), so that a build pays for starting them once at most. Told no number of workers, a pass uses
    them only when its points would take longer than :data:`POOL_SECONDS` in this process
    (:func:`point_seconds` each), or when they are already running. Every model a pass names must be in
    ``models``, which the workers receive once.

    Args:
        models: the models the build samples.
        workers: processes to use; ``None`` (or 0): every core for the passes that pay for it (above); 1
            samples in this process.
    """

    def __init__(self, models: Sequence[RobotModel], workers: int | None = None):
        if workers is not None and workers < 0:
            raise BuildError(f"workers {workers} must be at least 1 (or none: every core when it pays)")
        self.models = list(models)
        self._auto = not workers
        #: The most processes a pass samples in (1: this process).
        self.workers = (os.cpu_count() or 1) if self._auto else int(workers)
        self._executor: ProcessPoolExecutor | None = None
        self._local: dict = {}

    def __enter__(self) -> SamplingPool:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """End the worker processes, if any were started."""
        if self._executor is not None:
            self._executor.shutdown(cancel_futures=True)
            self._executor = None

    def sample(
        self,
        robot: RobotModel,
        qs: np.ndarray,
        progress: Callable[[int], None] | None = None,
        chunk: int = 512,
        velocity: bool = True,
        mass: bool = True,
    ) -> np.ndarray:
        """Sample the packed coefficients at every row of ``qs`` (joint positions [rad or m], ``(P, n)``).

        Args:
            robot: one of the pool's models (the same object).
            qs: positions, shape ``(P, n)``.
            progress: called with the number of points finished after each chunk.
            chunk: points per task.
            velocity: sample the C_i too (else they are zero).
            mass: sample J too (else J and C are zero).

        Returns:
            Packed coefficients, shape ``(P, width)``; the same whichever process sampled them.
        """
        index = next((i for i, m in enumerate(self.models) if m is robot), None)
        if index is None:
            raise BuildError(f"model {robot.name!r} is not one of the sampling pool's")
        total = len(qs)
        pays = self._executor is not None or total * point_seconds(robot.dof, velocity, mass) > POOL_SECONDS
        if self.workers <= 1 or total <= chunk or (self._auto and not pays):
            key = (index, velocity, mass)
            if key not in self._local:
                self._local[key] = Sampler(robot, velocity, mass)
            s = self._local[key]
            out = np.empty((total, s.width))
            for i in range(0, total, chunk):
                out[i : i + chunk] = s.many(qs[i : i + chunk])
                if progress:
                    progress(min(chunk, total - i))
            return out
        tasks = [(index, velocity, mass, qs[i : i + chunk]) for i in range(0, total, chunk)]
        results = []
        try:
            if self._executor is None:
                # spawn: no fork of a process that may hold threads (progress bars, zenoh).
                self._executor = ProcessPoolExecutor(
                    self.workers,
                    mp_context=get_context("spawn"),
                    initializer=_init_worker,
                    initargs=(self.models,),
                )
            for r in self._executor.map(_run_chunk, tasks):
                results.append(r)
                if progress:
                    progress(len(r))
        except BrokenProcessPool as e:
            raise BuildError(f"a sampling worker died ({e}); retry with --workers 1 to see its error") from e
        return np.concatenate(results)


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
        workers: processes to use; ``None`` (or 0): every core when the points would take longer than
            :data:`POOL_SECONDS` in one process, else this process; 1 samples in this process.
        progress: called with the number of points finished after each chunk.
        chunk: points per task.
        velocity: sample the C_i too (else they are zero).

    Returns:
        Packed coefficients, shape ``(P, width)``.
    """
    with SamplingPool([robot], workers) as pool:
        return pool.sample(robot, qs, progress, chunk, velocity)
