"""Simulation: integrating a table's forward dynamics under a torque profile or a PD controller.

The integrators take a fixed step ``dt`` [s] and the state ``x = (q, qd)``:

- ``euler``, semi-implicit (symplectic) Euler: ``qdd = f(t, q, qd)``, ``qd' = qd + dt qdd``,
  ``q' = q + dt qd'``; one evaluation of the dynamics a step.
- ``rk4``, the classic fourth-order Runge–Kutta method on ``x' = (qd, f(t, q, qd))``; four evaluations a
  step, at ``t``, ``t + dt/2`` (twice) and ``t + dt``.

``f(t, q, qd) = accel(q, qd, u(t, q, qd))``: the controller ``u`` is evaluated at every stage, and the
dynamics are anything with ``accel`` (a :class:`~client.table.Table` in process, a
:class:`~client.client.Client` against a server). Every initial state of a batch is integrated at once:
one ``accel`` call (one query) per stage for the whole batch.

:func:`simulate` returns the whole trajectory, held in memory (``(K + 1) B n`` values of each of q, qd, qdd
and tau, bounded by ``max_history_mb``); :func:`iter_simulation` hands over one node at a time and keeps
none, for runs of any length, and :class:`TrajectoryWriter` writes them to MCAP as they come.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np
import numpy.typing as npt

from .errors import CsmError, InputError

__all__ = [
    "MAX_HISTORY_MB",
    "METHODS",
    "EffortExcess",
    "EffortLimit",
    "EffortLimitWarning",
    "Node",
    "PDController",
    "SimulationError",
    "TorqueProfile",
    "Trajectory",
    "TrajectoryWriter",
    "iter_simulation",
    "plot_trajectory",
    "simulate",
    "trajectory_figure",
    "write_trajectory",
]

#: The integrators :func:`simulate` offers.
METHODS = ("euler", "rk4")
#: The default bound on the trajectory :func:`simulate` holds in memory [MB of float64 values].
MAX_HISTORY_MB = 1024.0

#: ``u(t, q, qd) -> tau``: t [s]; q, qd and tau of shape ``(B, n)``.
Controller = Callable[[float, np.ndarray, np.ndarray], np.ndarray]


class SimulationError(CsmError):
    """The dynamics refused a state during a simulation (outside the table's range, no acceleration).

    Attributes:
        trajectory: the :class:`Trajectory` up to the last state that was accepted; ``None`` from
            :func:`iter_simulation`, which keeps none (the nodes it yielded are the trajectory).
    """

    def __init__(self, message: str, trajectory: Trajectory | None):
        super().__init__(message)
        self.trajectory = trajectory


class Trajectory(NamedTuple):
    """A simulated trajectory: ``K + 1`` nodes, ``t[k] = t0 + k dt``.

    For one initial state the arrays are ``(K + 1, n)``; for a batch of B, ``(K + 1, B, n)``.

    Attributes:
        t: time [s], ``t0 + k dt``, shape ``(K + 1,)``.
        q: joint positions [rad or m].
        qd: joint velocities [rad/s or m/s].
        qdd: joint accelerations at each node [rad/s^2 or m/s^2], from the dynamics at ``(q, qd, tau)``.
        tau: the controller's joint torques at each node [N m or N].
    """

    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    tau: np.ndarray


class Node(NamedTuple):
    """One node of a trajectory, as :func:`iter_simulation` yields it.

    Arrays are ``(n,)`` for one initial state and ``(B, n)`` for a batch.

    Attributes:
        k: the step, 0 to K.
        t: time [s], ``t0 + k dt``.
        q: joint positions [rad or m].
        qd: joint velocities [rad/s or m/s].
        qdd: joint accelerations [rad/s^2 or m/s^2], from the dynamics at ``(q, qd, tau)``.
        tau: the controller's joint torques [N m or N].
    """

    k: int
    t: float
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    tau: np.ndarray


def _columns(t: npt.ArrayLike, values: npt.ArrayLike, what: str, n: int) -> tuple[np.ndarray, np.ndarray]:
    t = np.asarray(t, dtype=np.float64)
    v = np.asarray(values, dtype=np.float64)
    if t.ndim != 1 or t.size == 0 or v.shape != (t.size, n):
        raise InputError(f"{what}: expected times (m,) and values (m, {n}), got {t.shape} and {v.shape}")
    if not (np.isfinite(t).all() and np.isfinite(v).all()):
        raise InputError(f"{what}: a time or value is not finite")
    if np.any(np.diff(t) <= 0):
        k = int(np.flatnonzero(np.diff(t) <= 0)[0])
        raise InputError(f"{what}: times must increase, but t[{k + 1}]={t[k + 1]:g} <= t[{k}]={t[k]:g}")
    return t, v


def _interp(t: float, times: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Values at t, linear between rows, held before the first and after the last."""
    return np.array([np.interp(t, times, values[:, j]) for j in range(values.shape[1])])


@dataclass(frozen=True)
class TorqueProfile:
    """Open-loop torques, linear in time between rows and held outside them.

    Attributes:
        t: times [s], increasing, shape ``(m,)``.
        tau: joint torques [N m or N], shape ``(m, n)``.
    """

    t: np.ndarray
    tau: np.ndarray

    @classmethod
    def of(cls, t: npt.ArrayLike, tau: npt.ArrayLike) -> TorqueProfile:
        """A validated profile.

        Raises:
            InputError: shapes that do not match, values that are not finite, or times that do not increase.
        """
        tau = np.asarray(tau, dtype=np.float64)
        t, tau = _columns(t, tau, "torque profile", tau.shape[-1] if tau.ndim == 2 else 0)
        return cls(t, tau)

    def __call__(self, t: float, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """Joint torques [N m or N] at time t [s] for every state of the batch, shape of ``q``."""
        return np.broadcast_to(_interp(t, self.t, self.tau), q.shape).copy()


@dataclass(frozen=True)
class PDController:
    """``tau = kp (q_ref - q) + kd (qd_ref - qd) [+ G(q)]``, tracking a reference trajectory.

    Attributes:
        t: reference times [s], increasing, shape ``(m,)``.
        q_ref: reference positions [rad or m], ``(m, n)``; linear in time between rows, held outside.
        qd_ref: reference velocities [rad/s or m/s], ``(m, n)``.
        kp: position gains [N m/rad or N/m], ``(n,)``.
        kd: velocity gains [N m s/rad or N s/m], ``(n,)``.
        gravity: ``G(q)`` to add, batched (e.g. ``Table.gravity``), or ``None`` for plain PD.
    """

    t: np.ndarray
    q_ref: np.ndarray
    qd_ref: np.ndarray
    kp: np.ndarray
    kd: np.ndarray
    gravity: Callable[[np.ndarray], np.ndarray] | None = None

    @classmethod
    def of(
        cls,
        t: npt.ArrayLike,
        q_ref: npt.ArrayLike,
        kp: npt.ArrayLike,
        kd: npt.ArrayLike,
        qd_ref: npt.ArrayLike | None = None,
        gravity: Callable[[np.ndarray], np.ndarray] | None = None,
    ) -> PDController:
        """A validated controller; ``qd_ref`` defaults to the reference's finite-difference slope.

        Raises:
            InputError: shapes that do not match, values that are not finite, or times that do not increase.
        """
        q_ref = np.asarray(q_ref, dtype=np.float64)
        n = q_ref.shape[-1] if q_ref.ndim == 2 else 0
        t, q_ref = _columns(t, q_ref, "reference trajectory", n)
        if qd_ref is None:
            qd_ref = np.gradient(q_ref, t, axis=0) if t.size > 1 else np.zeros_like(q_ref)
        _, qd_ref = _columns(t, qd_ref, "reference velocities", n)
        gains = []
        for name, g in (("kp", kp), ("kd", kd)):
            g = np.asarray(g, dtype=np.float64)
            if g.size not in (1, n) or g.ndim > 1:
                raise InputError(f"{name}={g.tolist()}: expected one gain, or one per joint ({n})")
            g = np.broadcast_to(g.reshape(-1), (n,)).copy()
            if not np.isfinite(g).all() or np.any(g < 0):
                raise InputError(f"{name}={g.tolist()}: expected finite gains >= 0, one or one per joint")
            gains.append(g)
        return cls(t, q_ref, qd_ref, gains[0], gains[1], gravity)

    def __call__(self, t: float, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """Joint torques [N m or N] at time t [s] for every state of the batch, shape of ``q``."""
        tau = self.kp * (_interp(t, self.t, self.q_ref) - q) + self.kd * (
            _interp(t, self.t, self.qd_ref) - qd
        )
        if self.gravity is not None:
            tau = tau + self.gravity(q)
        return tau


class EffortLimitWarning(UserWarning):
    """A controller commanded a torque past a joint's effort limit."""


class EffortExcess(NamedTuple):
    """How far a controller's torques went past one joint's effort limit.

    Attributes:
        joint: the joint's name.
        limit: its effort limit [N m or N].
        first_t: when a torque first passed it [s].
        first: that torque [N m or N], as commanded (before any saturation).
        peak: the commanded torque of largest magnitude [N m or N].
        peak_t: when it was commanded [s].
        count: how many of the controller's evaluations passed the limit (RK4 evaluates it four times a
            step), over every state of a batch.
    """

    joint: str
    limit: float
    first_t: float
    first: float
    peak: float
    peak_t: float
    count: int

    def describe(self, saturated: bool = False, first: bool = False) -> str:
        """One line for a person: the joint, the torques and the limit (``first``: as first passed)."""
        text = (
            f"{self.joint}: commanded {self.first:.4g} at t={self.first_t:.6g} s, past its effort limit of "
            f"{self.limit:.4g} [N m or N]"
        )
        if not first:
            text += f"; peak {self.peak:.4g} at t={self.peak_t:.6g} s, {self.count} evaluation(s) past it"
        return text + ("; saturated at the limit" if saturated else "")


class EffortLimit:
    """A controller whose torques are checked against the joints' effort limits, and saturated if asked.

    Wraps any controller ``u(t, q, qd)``: every torque past a limit is counted per joint
    (:attr:`excesses`), ``on_exceed`` is called the first time each joint passes its limit, and with
    ``saturate`` the torque is clipped to ``[-limit, limit]`` before the dynamics see it.

    Args:
        controller: the controller wrapped.
        limits: effort limit per joint [N m or N], ``(n,)``; 0, ``inf`` or NaN for no limit (a URDF's 0
            means none given).
        joint_names: the joints' names, for messages.
        saturate: clip torques at the limits.
        on_exceed: called with an :class:`EffortExcess` the first time a joint passes its limit; by default
            an :class:`EffortLimitWarning` is issued.

    Raises:
        InputError: ``limits`` and ``joint_names`` do not have one entry per joint.
    """

    def __init__(
        self,
        controller: Controller,
        limits: npt.ArrayLike,
        joint_names: Sequence[str],
        *,
        saturate: bool = False,
        on_exceed: Callable[[EffortExcess], None] | None = None,
    ):
        limits = np.array(limits, dtype=np.float64, ndmin=1)
        if limits.ndim != 1 or len(joint_names) != limits.size:
            raise InputError(
                f"{limits.size} effort limit(s) for {len(joint_names)} joint(s): expected one per joint"
            )
        self.controller = controller
        self.limits = np.where(np.isfinite(limits) & (limits > 0), limits, np.inf)
        self.joint_names = [str(n) for n in joint_names]
        self.saturate = bool(saturate)
        self.on_exceed = on_exceed
        self._found: dict[int, EffortExcess] = {}

    @property
    def excesses(self) -> list[EffortExcess]:
        """Each joint whose limit was passed, in joint order."""
        return [self._found[j] for j in sorted(self._found)]

    def __call__(self, t: float, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """The controller's torques [N m or N] at time t [s], saturated at the limits if asked."""
        tau = np.asarray(self.controller(t, q, qd), dtype=np.float64)
        over = np.abs(tau) > self.limits
        if not over.any():
            return tau
        rows = tau.reshape(-1, tau.shape[-1])
        for j in np.flatnonzero(over.reshape(-1, tau.shape[-1]).any(axis=0)):
            column = rows[:, j]
            hits = np.abs(column) > self.limits[j]
            worst = float(column[np.argmax(np.abs(column))])
            old = self._found.get(j)
            if old is None:
                first = float(column[np.argmax(hits)])
                self._found[j] = new = EffortExcess(
                    self.joint_names[j], float(self.limits[j]), t, first, worst, t, int(hits.sum())
                )
                if self.on_exceed is not None:
                    self.on_exceed(new)
                else:
                    import warnings

                    warnings.warn(new.describe(self.saturate, first=True), EffortLimitWarning, stacklevel=2)
            else:
                peak, peak_t = (worst, t) if abs(worst) > abs(old.peak) else (old.peak, old.peak_t)
                self._found[j] = old._replace(peak=peak, peak_t=peak_t, count=old.count + int(hits.sum()))
        return np.clip(tau, -self.limits, self.limits) if self.saturate else tau


def iter_simulation(
    dynamics,
    q0: npt.ArrayLike,
    qd0: npt.ArrayLike | None,
    controller: Controller,
    *,
    dt: float,
    steps: int,
    method: str = "rk4",
    t0: float = 0.0,
    **accel_options,
) -> Iterator[Node]:
    """Integrate forward dynamics node by node, keeping nothing: for runs of any length.

    Takes the arguments of :func:`simulate`, and checks them when called, before any step.

    Yields:
        The K + 1 nodes (:class:`Node`), from the initial state (``k = 0``) on; no later step changes the
        arrays of one yielded.

    Raises:
        InputError: a bad step, step count, method or initial state (when called).
        SimulationError: the dynamics refused a state (while iterating); its ``trajectory`` is ``None``.
    """
    q, qd, single, f = _prepare(dynamics, q0, qd0, controller, dt, steps, method, accel_options)
    return _nodes(q, qd, single, f, float(dt), int(steps), method, float(t0))


def _prepare(dynamics, q0, qd0, controller, dt, steps, method, accel_options):
    if method not in METHODS:
        raise InputError(f"method {method!r}, expected one of {list(METHODS)}")
    if not (isinstance(dt, (int, float)) and not isinstance(dt, bool) and np.isfinite(dt) and dt > 0):
        raise InputError(f"dt={dt!r}, expected a finite step > 0 [s]")
    if isinstance(steps, bool) or not (isinstance(steps, (int, np.integer)) and steps >= 0):
        raise InputError(f"steps={steps!r}, expected an integer >= 0")
    q = np.array(q0, dtype=np.float64, ndmin=1)
    single = q.ndim == 1
    q = np.atleast_2d(q)
    qd = np.zeros_like(q) if qd0 is None else np.atleast_2d(np.array(qd0, dtype=np.float64))
    if q.ndim != 2 or qd.shape != q.shape:
        raise InputError(
            f"q0 {np.shape(q0)} and qd0 {np.shape(qd0)}: expected the same shape, (n,) or (B, n)"
        )
    if not (np.isfinite(q).all() and np.isfinite(qd).all()):
        raise InputError("the initial state is not finite")
    dof = getattr(dynamics, "dof", None)  # a Table's or a Client's
    if isinstance(dof, int) and q.shape[1] != dof:
        raise InputError(f"q0 has {q.shape[1]} values a state, expected {dof}, one per joint")
    options = {k: v for k, v in accel_options.items() if v is not None}

    def f(t: float, q: np.ndarray, qd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        tau = np.asarray(controller(t, q, qd), dtype=np.float64)
        return np.asarray(dynamics.accel(q, qd, tau, **options), dtype=np.float64).reshape(q.shape), tau

    return q, qd, single, f


def _nodes(q, qd, single: bool, f, dt: float, steps: int, method: str, t0: float) -> Iterator[Node]:
    half = 0.5 * dt
    k = 0
    try:
        while True:
            t = t0 + k * dt
            a1, tau = f(t, q, qd)  # the node's own acceleration and torque, and RK4's first stage
            yield Node(k, t, *((a[0] for a in (q, qd, a1, tau)) if single else (q, qd, a1, tau)))
            if k == steps:
                return
            if method == "euler":
                qd = qd + dt * a1
                q = q + dt * qd
            else:
                v2 = qd + half * a1
                a2, _ = f(t + half, q + half * qd, v2)
                v3 = qd + half * a2
                a3, _ = f(t + half, q + half * v2, v3)
                v4 = qd + dt * a3
                a4, _ = f(t + dt, q + dt * v3, v4)
                q = q + (dt / 6.0) * (qd + 2.0 * v2 + 2.0 * v3 + v4)
                qd = qd + (dt / 6.0) * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
            k += 1
    except CsmError as e:
        raise SimulationError(
            f"simulation stopped at t={t0 + k * dt:.6g} s (step {k} of {steps}): {e}", None
        ) from e


def simulate(
    dynamics,
    q0: npt.ArrayLike,
    qd0: npt.ArrayLike | None,
    controller: Controller,
    *,
    dt: float,
    steps: int,
    method: str = "rk4",
    t0: float = 0.0,
    max_history_mb: float = MAX_HISTORY_MB,
    **accel_options,
) -> Trajectory:
    """Integrate forward dynamics from an initial state, or a batch of them.

    Args:
        dynamics: anything with ``accel(q, qd, tau, **accel_options)`` taking batches ``(B, n)``.
        q0: initial joint positions [rad or m], ``(n,)`` or ``(B, n)``.
        qd0: initial joint velocities [rad/s or m/s], the shape of ``q0``; ``None`` for zero.
        controller: ``u(t, q, qd) -> tau`` for a batch, e.g. :class:`TorqueProfile` or :class:`PDController`.
        dt: step [s], > 0.
        steps: number of steps K, >= 0.
        method: ``rk4`` or ``euler`` (semi-implicit); see the module's description.
        t0: time of the initial state [s]: the controller is evaluated at ``t0 + k dt``.
        max_history_mb: the most the trajectory may hold [MB]: ``32 (K + 1) B n`` bytes. A longer run is
            refused before it starts; :func:`iter_simulation` runs it without holding it.
        **accel_options: passed to every ``accel`` call: ``rigid``, ``payload``, ``gravity``.

    Returns:
        The :class:`Trajectory`, K + 1 nodes.

    Raises:
        InputError: a bad step, step count, method or initial state, or a trajectory over
            ``max_history_mb``.
        SimulationError: the dynamics refused a state; it carries the trajectory up to there.
    """
    q, qd, single, f = _prepare(dynamics, q0, qd0, controller, dt, steps, method, accel_options)
    per_node = 4 * q.size * 8
    need = (int(steps) + 1) * per_node / 1e6
    if not need <= max_history_mb:
        raise InputError(
            f"steps={steps} of {q.shape[0]} state(s) of {q.shape[1]} joints: the trajectory would hold "
            f"{need:.6g} MB, over max_history_mb={max_history_mb:g}; raise it, or run iter_simulation, "
            "which keeps no history"
        )
    history = np.empty((4, int(steps) + 1, *q.shape))
    done = 0

    def result() -> Trajectory:
        arrays = history[:, :done, 0] if single else history[:, :done]
        return Trajectory(t0 + np.arange(done) * dt, *arrays.copy())

    try:
        for node in _nodes(q, qd, False, f, float(dt), int(steps), method, float(t0)):
            for i, v in enumerate(node[2:]):
                history[i, node.k] = v
            done = node.k + 1
    except SimulationError as e:
        raise SimulationError(str(e), result()) from e.__cause__
    return result()


# -- output --------------------------------------------------------------------------------------------

STEP_SCHEMA_NAME = "csm.SimulationStep"
STEP_SCHEMA = {
    "title": STEP_SCHEMA_NAME,
    "description": "One node of a simulated trajectory; arrays have one value per joint.",
    "type": "object",
    "properties": {
        "t": {"type": "number", "description": "time since the start [s]"},
        "step": {"type": "integer"},
        "q": {"type": "array", "items": {"type": "number"}, "description": "[rad or m]"},
        "qd": {"type": "array", "items": {"type": "number"}, "description": "[rad/s or m/s]"},
        "qdd": {"type": "array", "items": {"type": "number"}, "description": "[rad/s^2 or m/s^2]"},
        "tau": {"type": "array", "items": {"type": "number"}, "description": "[N m or N]"},
    },
}


def _members(traj: Trajectory) -> list[Trajectory]:
    if traj.q.ndim == 2:
        return [traj]
    return [Trajectory(traj.t, *(a[:, b] for a in traj[1:])) for b in range(traj.q.shape[1])]


class TrajectoryWriter:
    """Writes a trajectory to MCAP node by node, as a simulation makes them: one JSON message a node.

    One initial state goes to ``/csm/<robot>/simulation``; a batch to ``/csm/<robot>/simulation/<b>``, one
    topic per initial state. Message paths such as ``/csm/puma560/simulation.q[1]`` plot one joint in
    Foxglove. What it holds in memory is bounded by the MCAP chunk, however long the run. Use it as a
    context manager, or call :meth:`finish`: the file is complete (summary, footer) once it is finished,
    also when the run stopped on an error.

    Args:
        path: the MCAP file to write.
        robot: robot name, for the topic.
        batch: the number of initial states of a batch, or ``None`` for one initial state (``(n,)`` arrays).
        start_ns: log time of the first node, ns since the Unix epoch; node k is at ``start_ns + t[k]``.

    Attributes:
        topics: the topics written.
        written: how many nodes were written.
    """

    def __init__(self, path: str | Path, robot: str, batch: int | None = None, start_ns: int = 0):
        from mcap.writer import CompressionType, Writer

        self._path = str(path)
        try:
            self._file = open(path, "wb")
        except OSError as e:
            raise CsmError(f"cannot write {self._path!r}: {e.strerror or e}") from None
        self._writer = Writer(self._file, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library="csm")
        schema = self._writer.register_schema(
            STEP_SCHEMA_NAME, "jsonschema", json.dumps(STEP_SCHEMA).encode()
        )
        base = f"/csm/{robot}/simulation"
        self.topics = [base] if batch is None else [f"{base}/{b}" for b in range(batch)]
        self._channels = [self._writer.register_channel(t, "json", schema) for t in self.topics]
        self._batch = batch
        self._start_ns = int(start_ns)
        self.written = 0
        self._done = False

    def add(self, node: Node) -> None:
        """Write one node (arrays ``(n,)`` for one initial state, ``(B, n)`` for a batch)."""
        stamp = self._start_ns + round(float(node.t) * 1e9)
        rows = [node[2:]] if self._batch is None else list(zip(*node[2:], strict=True))
        for channel, (q, qd, qdd, tau) in zip(self._channels, rows, strict=True):
            doc = {
                "t": float(node.t),
                "step": int(node.k),
                "q": q.tolist(),
                "qd": qd.tolist(),
                "qdd": qdd.tolist(),
                "tau": tau.tolist(),
            }
            try:
                self._writer.add_message(
                    channel,
                    log_time=stamp,
                    publish_time=stamp,
                    data=json.dumps(doc, allow_nan=False).encode(),
                    sequence=int(node.k),
                )
            except OSError as e:  # a full disk, say: the file is cut, but what was written is readable
                raise CsmError(f"cannot write {self._path!r} at step {node.k}: {e.strerror or e}") from None
        self.written += 1

    def finish(self, metadata: dict[str, str] | None = None) -> None:
        """Store ``metadata`` in the file's ``csm.simulation`` record, and complete the file (once)."""
        if self._done:
            return
        self._done = True
        try:
            try:
                if metadata:
                    meta = {str(k): str(v) for k, v in metadata.items()}
                    self._writer.add_metadata("csm.simulation", meta)
                self._writer.finish()
            finally:
                self._file.close()
        except OSError as e:
            raise CsmError(f"cannot finish {self._path!r}: {e.strerror or e}") from None

    def __enter__(self) -> TrajectoryWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.finish()


def write_trajectory(
    path: str | Path, traj: Trajectory, robot: str, metadata: dict[str, str] | None = None, start_ns: int = 0
) -> list[str]:
    """Write a whole trajectory to MCAP with a :class:`TrajectoryWriter`: one JSON message a node.

    Args:
        path: the MCAP file to write.
        traj: the trajectory.
        robot: robot name, for the topic.
        metadata: strings stored in the file's ``csm.simulation`` metadata record (method, step, table).
        start_ns: log time of the first node, ns since the Unix epoch; node k is at ``start_ns + t[k]``.

    Returns:
        The topics written.
    """
    batch = None if traj.q.ndim == 2 else traj.q.shape[1]
    w = TrajectoryWriter(path, robot, batch, start_ns)
    try:
        for k, t in enumerate(traj.t):
            w.add(Node(k, float(t), traj.q[k], traj.qd[k], traj.qdd[k], traj.tau[k]))
    finally:
        w.finish(metadata)
    return w.topics


def plot_trajectory(
    path: str | Path,
    traj: Trajectory,
    joint_names: Sequence[str],
    title: str = "",
    *,
    reference: tuple[npt.ArrayLike, npt.ArrayLike, npt.ArrayLike | None] | None = None,
    limits: npt.ArrayLike | None = None,
) -> None:
    """Plot q, qd and tau against time to a PNG (``plot`` extra): a row each, a column a joint.

    The states of a batch get colours of their own (a colour bar past ten states), a reference is drawn
    dashed in black on q and qd, and effort limits dotted in red on tau. The legend sits below the axes,
    where it covers no curve.

    Args:
        path: the PNG to write.
        traj: the trajectory, one state or a batch.
        joint_names: the joints, in the trajectory's order.
        title: the figure's title.
        reference: ``(t [s], q_ref, qd_ref)`` tracked, ``(m,)`` and ``(m, n)`` each; ``qd_ref`` may be
            ``None``.
        limits: effort limit per joint [N m or N]; 0, ``inf`` or NaN for none.

    Raises:
        CsmError: matplotlib is not installed.
    """
    fig = trajectory_figure(traj, joint_names, title, reference=reference, limits=limits)
    try:
        fig.savefig(path, dpi=100)
    finally:
        import matplotlib.pyplot as plt

        plt.close(fig)


def trajectory_figure(
    traj: Trajectory,
    joint_names: Sequence[str],
    title: str = "",
    *,
    reference: tuple[npt.ArrayLike, npt.ArrayLike, npt.ArrayLike | None] | None = None,
    limits: npt.ArrayLike | None = None,
):
    """The matplotlib figure :func:`plot_trajectory` writes (the caller closes it).

    Raises:
        CsmError: matplotlib is not installed.
    """
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise CsmError("a PNG plot needs matplotlib: pip install 'csm[plot]'") from None
    from matplotlib.lines import Line2D

    n = len(joint_names)
    rows = (("q", "q [rad or m]"), ("qd", "qd [rad/s or m/s]"), ("tau", "tau [N m or N]"))
    members = _members(traj)
    many = len(members) > 10
    if len(members) == 1:
        colors = [plt.rcParams["axes.prop_cycle"].by_key()["color"][0]]
    else:
        cmap = plt.get_cmap("viridis" if many else "tab10")
        colors = [cmap(b / max(1, len(members) - 1)) if many else cmap(b) for b in range(len(members))]
    width = min(3.0 * n + 1.0, 40.0)
    fig, axes = plt.subplots(
        len(rows), n, sharex=True, squeeze=False, figsize=(width, 7.5), layout="constrained"
    )
    ref: dict[str, np.ndarray | None] = {}
    if reference is not None:
        rt, rq, rqd = reference
        rt = np.asarray(rt, dtype=np.float64)
        # over the plotted span, where the reference is held before its first row and after its last
        span = np.unique(np.concatenate([rt[(rt >= traj.t[0]) & (rt <= traj.t[-1])], traj.t[[0, -1]]]))

        def along(v):
            v = None if v is None else np.asarray(v, dtype=np.float64)
            return None if v is None else np.stack([np.interp(span, rt, v[:, j]) for j in range(n)], 1)

        ref = {"q": along(rq), "qd": along(rqd)}
    lims = None if limits is None else np.asarray(limits, dtype=np.float64)
    for r, (name, label) in enumerate(rows):
        for j, joint in enumerate(joint_names):
            ax = axes[r, j]
            for b, m in enumerate(members):
                ax.plot(m.t, getattr(m, name)[:, j], color=colors[b], lw=1.2, alpha=0.9)
            if ref.get(name) is not None:
                ax.plot(span, ref[name][:, j], color="black", lw=1.0, ls="--")
            xlabel = "t [s]"
            if name == "tau" and lims is not None and np.isfinite(lims[j]) and lims[j] > 0:
                lo, hi = ax.get_ylim()
                for sign in (-1, 1):
                    ax.axhline(sign * lims[j], color="tab:red", lw=1.0, ls=":")
                # limits far past the torques would flatten the curves: they are then said, not drawn in view
                if lims[j] > 3 * max(abs(lo), abs(hi)):
                    ax.set_ylim(lo, hi)
                    xlabel = f"t [s]; effort limit ±{lims[j]:.3g}, off scale"
            if r == 0:
                ax.set_title(joint, fontsize="medium")
            if j == 0:
                ax.set_ylabel(label)
            if r == len(rows) - 1:
                ax.set_xlabel(xlabel, fontsize="small" if xlabel != "t [s]" else None)
            ax.grid(True, alpha=0.3)
            ax.tick_params(labelsize="small")
    handles: list = []
    if len(members) == 1:
        handles.append(Line2D([], [], color=colors[0], lw=1.2, label="simulated"))
    elif not many:
        handles += [Line2D([], [], color=c, lw=1.2, label=f"state {b}") for b, c in enumerate(colors)]
    else:
        bar = plt.cm.ScalarMappable(plt.Normalize(0, len(members) - 1), plt.get_cmap("viridis"))
        fig.colorbar(bar, ax=axes[:, -1].tolist(), label="state of the batch", shrink=0.8)
    if ref:
        handles.append(Line2D([], [], color="black", lw=1.0, ls="--", label="reference"))
    if lims is not None and (np.isfinite(lims) & (lims > 0)).any():
        handles.append(Line2D([], [], color="tab:red", lw=1.0, ls=":", label="effort limit"))
    if handles:
        fig.legend(handles=handles, loc="outside lower center", ncol=min(len(handles), 8), fontsize="small")
    if title:
        fig.suptitle(title)
    return fig
