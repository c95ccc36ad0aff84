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
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np
import numpy.typing as npt

from .errors import CsmError, InputError

__all__ = [
    "METHODS",
    "PDController",
    "SimulationError",
    "TorqueProfile",
    "Trajectory",
    "plot_trajectory",
    "simulate",
    "write_trajectory",
]

#: The integrators :func:`simulate` offers.
METHODS = ("euler", "rk4")

#: ``u(t, q, qd) -> tau``: t [s]; q, qd and tau of shape ``(B, n)``.
Controller = Callable[[float, np.ndarray, np.ndarray], np.ndarray]


class SimulationError(CsmError):
    """The dynamics refused a state during a simulation (outside the table's range, no acceleration).

    Attributes:
        trajectory: the :class:`Trajectory` up to the last state that was accepted.
    """

    def __init__(self, message: str, trajectory: Trajectory):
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
            g = np.broadcast_to(np.asarray(g, dtype=np.float64), (n,)).copy()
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
        **accel_options: passed to every ``accel`` call: ``rigid``, ``payload``, ``gravity``.

    Returns:
        The :class:`Trajectory`, K + 1 nodes.

    Raises:
        InputError: a bad step, step count, method or initial state.
        SimulationError: the dynamics refused a state; it carries the trajectory up to there.
    """
    if method not in METHODS:
        raise InputError(f"method {method!r}, expected one of {list(METHODS)}")
    if not (isinstance(dt, (int, float)) and np.isfinite(dt) and dt > 0):
        raise InputError(f"dt={dt!r}, expected a finite step > 0 [s]")
    if not (isinstance(steps, (int, np.integer)) and steps >= 0):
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
    options = {k: v for k, v in accel_options.items() if v is not None}

    def f(t: float, q: np.ndarray, qd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        tau = np.asarray(controller(t, q, qd), dtype=np.float64)
        return np.asarray(dynamics.accel(q, qd, tau, **options), dtype=np.float64).reshape(q.shape), tau

    nodes: dict[str, list[np.ndarray]] = {"q": [], "qd": [], "qdd": [], "tau": []}

    def result() -> Trajectory:
        k = len(nodes["qdd"])
        arrays = {name: np.stack(v[:k]) if k else np.empty((0, *q.shape)) for name, v in nodes.items()}
        if single:
            arrays = {name: a[:, 0] for name, a in arrays.items()}
        return Trajectory(t0 + np.arange(k) * dt, **arrays)

    half = 0.5 * dt
    k = 0
    try:
        while True:
            t = t0 + k * dt
            a1, tau = f(t, q, qd)  # the node's own acceleration and torque, and RK4's first stage
            for name, v in (("q", q), ("qd", qd), ("qdd", a1), ("tau", tau)):
                nodes[name].append(v)
            if k == steps:
                break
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
            f"simulation stopped at t={t0 + k * dt:.6g} s (step {k} of {steps}): {e}", result()
        ) from e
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


def write_trajectory(
    path: str | Path, traj: Trajectory, robot: str, metadata: dict[str, str] | None = None, start_ns: int = 0
) -> list[str]:
    """Write a trajectory to MCAP, one JSON message a node, for Foxglove's Plot panel.

    One initial state goes to ``/csm/<robot>/simulation``; a batch to ``/csm/<robot>/simulation/<b>``, one
    topic per initial state. Message paths such as ``/csm/puma560/simulation.q[1]`` plot one joint.

    Args:
        path: the MCAP file to write.
        traj: the trajectory.
        robot: robot name, for the topic.
        metadata: strings stored in the file's ``csm.simulation`` metadata record (method, step, table).
        start_ns: log time of the first node, ns since the Unix epoch; node k is at ``start_ns + t[k]``.

    Returns:
        The topics written.
    """
    from mcap.writer import CompressionType, Writer

    topics = []
    with open(path, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start(profile="", library="csm")
        schema = w.register_schema(STEP_SCHEMA_NAME, "jsonschema", json.dumps(STEP_SCHEMA).encode())
        members = _members(traj)
        for b, m in enumerate(members):
            topic = f"/csm/{robot}/simulation" + (f"/{b}" if len(members) > 1 or traj.q.ndim == 3 else "")
            topics.append(topic)
            channel = w.register_channel(topic, "json", schema)
            for k, t in enumerate(m.t):
                doc = {
                    "t": float(t),
                    "step": k,
                    **{name: getattr(m, name)[k].tolist() for name in Trajectory._fields[1:]},
                }
                stamp = start_ns + round(float(t) * 1e9)
                w.add_message(
                    channel,
                    log_time=stamp,
                    publish_time=stamp,
                    data=json.dumps(doc, allow_nan=False).encode(),
                    sequence=k,
                )
        if metadata:
            w.add_metadata("csm.simulation", {str(k): str(v) for k, v in metadata.items()})
        w.finish()
    return topics


def plot_trajectory(path: str | Path, traj: Trajectory, joint_names: Sequence[str], title: str = "") -> None:
    """Plot q, qd and tau per joint against time to a PNG (matplotlib, the ``plot`` extra).

    Raises:
        CsmError: matplotlib is not installed.
    """
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise CsmError("a PNG plot needs matplotlib: pip install 'csm[plot]'") from None
    rows = (("q", "q [rad or m]"), ("qd", "qd [rad/s or m/s]"), ("tau", "tau [N m or N]"))
    fig, axes = plt.subplots(len(rows), 1, sharex=True, figsize=(9, 8), constrained_layout=True)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    members = _members(traj)
    for ax, (name, label) in zip(axes, rows, strict=True):
        for b, m in enumerate(members):
            values = getattr(m, name)
            for j, joint in enumerate(joint_names):
                ax.plot(
                    m.t,
                    values[:, j],
                    color=colors[j % len(colors)],
                    lw=1.0,
                    alpha=1.0 if len(members) == 1 else 0.6,
                    label=joint if b == 0 else None,
                )
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
    axes[0].legend(loc="upper right", fontsize="small", ncol=min(len(joint_names), 6))
    axes[-1].set_xlabel("t [s]")
    if title:
        fig.suptitle(title)
    fig.savefig(path, dpi=100)
    plt.close(fig)
