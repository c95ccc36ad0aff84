"""A controller's loop closed on MuJoCo at 1 kHz, fed forward by a csm server: `python -m bench.closed_loop`.

The robot is a URDF from ``example-robot-data`` (UR5, or Panda with its fingers locked) loaded twice: by
``tablegen`` into a csm table, served by ``csm-server`` with ``--record``, and by MuJoCo, which did
not build the table and simulates the robot. Every 1 ms of simulated time the controller reads MuJoCo's
state and applies the computed torque

    tau = ID(q, qd, qdd_ref + Kp (q_ref - q) + Kd (qd_ref - qd))

as ``qfrc_applied``, with ID the csm server's torque over Zenoh, or MuJoCo's own ``mj_inverse`` (the ideal,
the model that is simulated), or no ID at all (PD only). The table's drives are MuJoCo's: rotor inertia
``dof_armature``, viscous friction ``dof_damping``, and the Coulomb friction as a passive force with
csm's law (see :class:`CoulombFriction`).

    python -m bench.closed_loop [--robot ur5|panda] [--seconds 60] [--echo-seconds 15] [--gravity GX GY GZ]
        [--out DIR] [--mcap FILE] [--json FILE]

prints the tracking error of each feed-forward over the same reference, the payload runs, the round trips
of the csm run paced at 1 kHz in wall time beside a bare Zenoh echo paced the same way (in blocks between
the run's own, so that both see the same load), and the replay of every recorded query against the table.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
import xml.etree.ElementTree as ET
from collections.abc import Callable
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "data"

#: Control period and simulation step [s].
DT = 1e-3
#: Natural frequency [rad/s] and damping ratio of the error dynamics the gains place.
OMEGA, ZETA = 2 * np.pi * 5.0, 1.0
#: The payload of the payload runs: 2 kg, 6 cm out along the flange's z axis (the payload link's frame).
#: Ticks of a paced run between two blocks of the paced echo measured beside it.
BLOCK = 1000
PAYLOAD = {"mass": 2.0, "com": [0.0, 0.0, 0.06], "inertia": [4e-3, 0.0, 0.0, 4e-3, 0.0, 2e-3]}


@dataclass(frozen=True)
class RobotSpec:
    """A robot of the example: its URDF in example-robot-data, locks, drives and reference trajectory.

    Attributes:
        urdf: file name in example-robot-data.
        lock: joints fixed for the table and in MuJoCo, name -> position [rad or m].
        drives: drive file in ``data/``.
        center: reference centre per joint [rad].
        amplitude: reference amplitude per joint [rad].
    """

    urdf: str
    lock: dict[str, float]
    drives: str
    center: tuple[float, ...]
    amplitude: tuple[float, ...]


ROBOTS = {
    "ur5": RobotSpec(
        "ur5_robot.urdf",
        {},
        "ur5.drives.json",
        (0.0, -1.2, 1.4, -1.6, -1.57, 0.0),
        (0.6, 0.5, 0.5, 0.6, 0.6, 0.8),
    ),
    "panda": RobotSpec(
        "panda.urdf",
        {"panda_finger_joint1": 0.02, "panda_finger_joint2": 0.02},
        "panda.drives.json",
        (0.0, 0.0, 0.0, -1.6, 0.0, 1.8, 0.8),
        (0.6, 0.5, 0.6, 0.5, 0.8, 0.5, 0.8),
    ),
}


def shipped_urdf(name: str) -> Path:
    """The path of a URDF shipped by the ``example-robot-data`` package."""
    dist = metadata.distribution("example-robot-data")
    for f in dist.files or ():
        if str(f).endswith(f"/{name}"):
            return Path(dist.locate_file(f))
    raise LookupError(f"example-robot-data ships no {name!r}")


# -- the reference ----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Reference:
    """``q_ref(t) = center + amplitude sin(2 pi f t + phase)`` per joint, smooth, with exact derivatives.

    Attributes:
        center, amplitude: [rad], shape ``(n,)``.
        freq: [Hz], shape ``(n,)``; phase: [rad], shape ``(n,)``.
    """

    center: np.ndarray
    amplitude: np.ndarray
    freq: np.ndarray
    phase: np.ndarray

    @classmethod
    def of(cls, spec: RobotSpec) -> Reference:
        """The spec's reference: every joint at its own frequency between 0.2 and 0.35 Hz."""
        n = len(spec.center)
        return cls(
            np.array(spec.center),
            np.array(spec.amplitude),
            np.linspace(0.2, 0.35, n),
            np.arange(n, dtype=np.float64),
        )

    def __call__(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(q_ref, qd_ref, qdd_ref)`` at time t [s]: [rad], [rad/s], [rad/s^2]."""
        w = 2 * np.pi * self.freq
        s, c = np.sin(w * t + self.phase), np.cos(w * t + self.phase)
        return self.center + self.amplitude * s, self.amplitude * w * c, -self.amplitude * w * w * s


# -- the robot in MuJoCo -----------------------------------------------------------------------------------


def _rpy_matrix(rpy) -> np.ndarray:
    r, p, y = rpy
    rx = np.array([[1, 0, 0], [0, np.cos(r), -np.sin(r)], [0, np.sin(r), np.cos(r)]])
    ry = np.array([[np.cos(p), 0, np.sin(p)], [0, 1, 0], [-np.sin(p), 0, np.cos(p)]])
    rz = np.array([[np.cos(y), -np.sin(y), 0], [np.sin(y), np.cos(y), 0], [0, 0, 1]])
    return rz @ ry @ rx


def _matrix_rpy(m: np.ndarray) -> np.ndarray:
    return np.array(
        [np.arctan2(m[2, 1], m[2, 2]), -np.arcsin(np.clip(m[2, 0], -1, 1)), np.arctan2(m[1, 0], m[0, 0])]
    )


def _floats(s: str | None, default: str) -> np.ndarray:
    return np.array([float(x) for x in (s or default).split()])


def mujoco_urdf(urdf: Path, lock: dict[str, float], payload_link: str | None = None, payload=None) -> str:
    """The URDF as MuJoCo can load it: meshes gone, locked joints fixed, and optionally a payload welded on.

    MuJoCo cannot follow ``package://`` mesh paths, and the dynamics need none: every ``<visual>`` and
    ``<collision>`` goes. A locked joint becomes a fixed joint at its lock position (its origin moved along,
    or turned about, its axis). A payload is a link of its own with the payload's inertial, fixed to
    ``payload_link`` at its origin, so its centre of mass and inertia are in that link's frame, as csm's
    :class:`~client.Payload` takes them.

    Args:
        urdf: the URDF file.
        lock: joint name -> position [rad or m].
        payload_link: the link the payload is fixed to.
        payload: a mapping with ``mass`` [kg], ``com`` [m] and ``inertia`` (Ixx, Ixy, Ixz, Iyy, Iyz, Izz
            about the centre of mass [kg m^2]), or ``None``.

    Returns:
        The URDF text.

    Raises:
        LookupError: a lock names a joint the URDF lacks.
        ValueError: a payload without the link to fix it to.
    """
    if payload is not None and not payload_link:
        raise ValueError("a payload needs the link it is fixed to (payload_link)")
    root = ET.fromstring(urdf.read_text())
    for link in root.iter("link"):
        for tag in ("visual", "collision"):
            for e in link.findall(tag):
                link.remove(e)
    for tag in ("transmission", "gazebo"):
        for e in root.findall(tag):
            root.remove(e)
    joints = {j.get("name"): j for j in root.findall("joint")}
    for name, value in lock.items():
        j = joints.get(name)
        if j is None:
            raise LookupError(f"lock names joint {name!r}, not a joint of {urdf.name}")
        origin = j.find("origin")
        if origin is None:
            origin = ET.SubElement(j, "origin")
        xyz, rpy = _floats(origin.get("xyz"), "0 0 0"), _floats(origin.get("rpy"), "0 0 0")
        axis = _floats(j.find("axis").get("xyz") if j.find("axis") is not None else None, "1 0 0")
        axis = axis / np.linalg.norm(axis)
        rot = _rpy_matrix(rpy)
        if j.get("type") == "prismatic":
            xyz = xyz + rot @ axis * value
        else:  # revolute or continuous: Rodrigues' rotation about the axis
            k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
            rot = rot @ (np.eye(3) + np.sin(value) * k + (1 - np.cos(value)) * k @ k)
            rpy = _matrix_rpy(rot)
        origin.set("xyz", " ".join(repr(float(x)) for x in xyz))
        origin.set("rpy", " ".join(repr(float(x)) for x in rpy))
        j.set("type", "fixed")
        for tag in ("axis", "limit", "dynamics", "mimic", "safety_controller", "calibration"):
            for e in j.findall(tag):
                j.remove(e)
    for j in root.findall("joint"):
        for e in j.findall("mimic"):
            j.remove(e)
    if payload is not None:
        link = ET.SubElement(root, "link", name="csm_payload")
        inertial = ET.SubElement(link, "inertial")
        ET.SubElement(inertial, "origin", xyz=" ".join(repr(float(x)) for x in payload["com"]), rpy="0 0 0")
        ET.SubElement(inertial, "mass", value=repr(float(payload["mass"])))
        i = [float(x) for x in payload["inertia"]]
        keys = ("ixx", "ixy", "ixz", "iyy", "iyz", "izz")
        ET.SubElement(inertial, "inertia", **{k: repr(v) for k, v in zip(keys, i, strict=True)})
        weld = ET.SubElement(root, "joint", name="csm_payload_weld", type="fixed")
        ET.SubElement(weld, "parent", link=payload_link)
        ET.SubElement(weld, "child", link="csm_payload")
        ET.SubElement(weld, "origin", xyz="0 0 0", rpy="0 0 0")
    return ET.tostring(root, encoding="unicode")


def mujoco_model(urdf_text: str, joint_names: list[str], drives, dt: float = DT):
    """A MuJoCo model of the URDF with the table's drives, stepping by semi-implicit Euler at ``dt`` [s].

    - ``dof_armature`` = the drives' armature (csm samples it into J; MuJoCo adds it to M's diagonal);
    - ``dof_damping`` = the viscous coefficient (csm adds ``viscous qd`` to tau; MuJoCo's passive force is
      ``-damping qd``), integrated explicitly (``eulerdamp`` off) so that the step is the same for every
      feed-forward;
    - ``dof_frictionloss`` = 0: MuJoCo's dry friction is a soft constraint that sticks near zero velocity and
      is symmetric, which is not csm's law; :class:`CoulombFriction` adds csm's law instead.

    Raises:
        ValueError: MuJoCo's joints are not the table's, in the table's order.
    """
    import mujoco

    # MuJoCo's compiler runs the passive callback on models that Python cannot wrap, and fails: hold it off.
    callback = mujoco.get_mjcb_passive()
    mujoco.set_mjcb_passive(None)
    try:
        m = mujoco.MjModel.from_xml_string(urdf_text)
    finally:
        mujoco.set_mjcb_passive(callback)
    names = [m.joint(i).name for i in range(m.njnt)]
    if names != list(joint_names) or m.nv != len(joint_names):
        raise ValueError(f"MuJoCo's joints {names} are not the table's {list(joint_names)}")
    m.dof_armature[:] = drives.armature
    m.dof_damping[:] = drives.viscous
    m.dof_frictionloss[:] = 0.0
    m.opt.timestep = dt
    m.opt.integrator = mujoco.mjtIntegrator.mjINT_EULER
    m.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_EULERDAMP
    return m


class CoulombFriction:
    """csm's Coulomb law as MuJoCo's passive force, while in a ``with`` block (MuJoCo's callback is global).

    The force on joint i is ``-coulomb_pos[i]`` while ``qd[i] > 0``, ``-coulomb_neg[i]`` while ``qd[i] < 0``
    and 0 at rest [N m]: the Coulomb part of the table's ``friction(qd)``, with the opposite sign, since
    the table's torque is what the drive must supply. ``mj_step`` and ``mj_inverse`` both see it.
    """

    def __init__(self, drives):
        self.pos, self.neg = np.asarray(drives.coulomb_pos), np.asarray(drives.coulomb_neg)

    def __call__(self, m, d) -> None:
        qd = d.qvel
        d.qfrc_passive -= np.where(qd > 0, self.pos, np.where(qd < 0, self.neg, 0.0))

    def __enter__(self) -> CoulombFriction:
        import mujoco

        self._previous = mujoco.get_mjcb_passive()
        mujoco.set_mjcb_passive(self)
        return self

    def __exit__(self, *exc) -> None:
        import mujoco

        mujoco.set_mjcb_passive(self._previous)


# -- the loop ----------------------------------------------------------------------------------------------


@dataclass
class LoopRun:
    """One closed-loop run.

    Attributes:
        name: what fed forward.
        t: time of each tick [s], ``(K,)``.
        q_ref, q, tau: reference and measured positions [rad] and applied torque [N m], ``(K, n)``.
        rtt: wall time of each feed-forward call [s], ``(K,)``.
        busy: wall time of each tick's work, the feed-forward call included [s], ``(K,)``.
        late_ticks: ticks whose work ended after the next tick was due (paced runs).
        wall_ns: wall time of each tick's start, ns since the Unix epoch, ``(K,)``.
    """

    name: str
    t: np.ndarray
    q_ref: np.ndarray
    q: np.ndarray
    tau: np.ndarray
    rtt: np.ndarray
    busy: np.ndarray
    wall_ns: np.ndarray
    late_ticks: int = 0

    @property
    def error(self) -> np.ndarray:
        """Tracking error q_ref - q [rad], ``(K, n)``."""
        return self.q_ref - self.q

    def summary(self) -> dict:
        """RMS and max tracking error over every joint and tick [rad]."""
        e = self.error
        return {"rms_rad": float(np.sqrt(np.mean(e * e))), "max_rad": float(np.max(np.abs(e)))}


def gains(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Acceleration-level gains ``(Kp [1/s^2], Kd [1/s])`` placing every joint's error at OMEGA, ZETA."""
    return np.full(n, OMEGA**2), np.full(n, 2 * ZETA * OMEGA)


def mj_inverse(m) -> Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]:
    """MuJoCo's inverse dynamics of model ``m`` as a feed-forward: ``(q, qd, qdd) -> tau`` [N m]."""
    import mujoco

    d = mujoco.MjData(m)

    def ff(q, qd, qdd):
        d.qpos[:], d.qvel[:], d.qacc[:] = q, qd, qdd
        mujoco.mj_inverse(m, d)
        return d.qfrc_inverse.copy()

    return ff


def run_loop(
    m,
    ref: Reference,
    steps: int,
    feedforward: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray] | None,
    *,
    name: str,
    pd_gains: tuple[np.ndarray, np.ndarray] | None = None,
    paced: bool = False,
    spin: bool = False,
    between: Callable[[], None] | None = None,
    every: int = 1000,
) -> LoopRun:
    """Track ``ref`` for ``steps`` ticks of ``m.opt.timestep`` from the reference's initial state.

    With a feed-forward, ``tau = feedforward(q, qd, qdd_ref + Kp e + Kd edot)`` (computed torque, gains from
    :func:`gains`); without one, ``tau = Kp e + Kd edot`` with the torque-level ``pd_gains``. ``paced`` runs
    one tick per timestep of wall time, as a real controller does (a tick that overran makes the next one
    start when it ends, counted in ``late_ticks``); ``spin``: pace by spinning on the clock, not sleeping.
    ``between``: called after every ``every`` ticks (not after the last), the pacing starting again when it
    returns: a baseline measured in blocks between the run's own, under the same load. The simulation does
    not see the wall time, so the run's figures are the same with it or without.
    """
    import mujoco

    n = m.nv
    kp, kd = gains(n) if feedforward is not None else pd_gains
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:], _ = ref(0.0)
    mujoco.mj_forward(m, d)
    dt = m.opt.timestep
    out_t, out_ref, out_q, out_tau = (
        np.empty(steps),
        np.empty((steps, n)),
        np.empty((steps, n)),
        np.empty((steps, n)),
    )
    rtt, busy, wall_ns = np.zeros(steps), np.zeros(steps), np.zeros(steps, dtype=np.int64)
    late = 0
    next_tick = time.perf_counter()
    for k in range(steps):
        t, t_tick, wall_ns[k] = k * dt, time.perf_counter(), time.time_ns()
        q, qd = d.qpos.copy(), d.qvel.copy()
        q_ref, qd_ref, qdd_ref = ref(t)
        e, ed = q_ref - q, qd_ref - qd
        if feedforward is None:
            tau = kp * e + kd * ed
        else:
            t0 = time.perf_counter()
            tau = feedforward(q, qd, qdd_ref + kp * e + kd * ed)
            rtt[k] = time.perf_counter() - t0
        d.qfrc_applied[:] = tau
        mujoco.mj_step(m, d)
        out_t[k], out_ref[k], out_q[k], out_tau[k] = t, q_ref, q, tau
        busy[k] = time.perf_counter() - t_tick
        if paced:
            next_tick = _pace(next_tick, dt, spin)
            late += next_tick is None
            next_tick = next_tick or time.perf_counter()
        if between is not None and (k + 1) % every == 0 and k + 1 < steps:
            between()
            next_tick = time.perf_counter()
    return LoopRun(name, out_t, out_ref, out_q, out_tau, rtt, busy, wall_ns, late)


def _pace(last: float, dt: float, spin: bool = False) -> float | None:
    """Wait until ``last + dt`` (perf_counter seconds) and return it; ``None`` if that time has passed.

    A tick that overran is not made up with a burst of queries: the next one is due ``dt`` after it ends,
    as a controller that skips a tick does. ``spin``: wait by reading the clock until then, not by sleeping
    (a sleeping thread wakes when the scheduler gets to it, which on a loaded machine is often late).
    """
    due = last + dt
    delay = due - time.perf_counter()
    if delay <= 0:
        return None
    if spin:
        while time.perf_counter() < due:
            pass
    else:
        time.sleep(delay)
    return due


class PacedEcho:
    """A querier of ``bench.echo``, paced at one query per ``dt`` of wall time, in blocks.

    Each :meth:`block` appends its round trips to :attr:`rtt`, so that blocks taken between a controller's own
    (``run_loop(between=...)``) measure the transport under the load the controller saw, side by side.
    """

    def __init__(self, endpoint: str, request: bytes, dt: float = DT, spin: bool = False):
        import zenoh
        from csm.client.config import zenoh_config

        self.request, self.dt, self.spin = request, dt, spin
        self.rtt: list[float] = []
        conf = zenoh_config(mode="peer", connect=[endpoint], multicast_scouting=False)
        self._session = zenoh.open(conf)
        self._querier = self._session.declare_querier("bench/echo", timeout=5)
        self._encoding = zenoh.Encoding.ZENOH_SERIALIZED
        while not self._querier.matching_status.matching:
            time.sleep(0.01)
        for _ in self._querier.get(payload=request, encoding=self._encoding):
            pass  # warm up

    def block(self, steps: int) -> None:
        """``steps`` paced queries; their round trips [s] go to :attr:`rtt`."""
        get, request, encoding, rtt = self._querier.get, self.request, self._encoding, self.rtt
        next_tick = time.perf_counter()
        for _ in range(steps):
            t0 = time.perf_counter()
            for r in get(payload=request, encoding=encoding):
                r.ok.payload.to_bytes()
                break
            rtt.append(time.perf_counter() - t0)
            next_tick = _pace(next_tick, self.dt, self.spin) or time.perf_counter()

    def take(self) -> np.ndarray:
        """The round trips [s] since the last take."""
        out, self.rtt = np.array(self.rtt), []
        return out

    def close(self) -> None:
        self._querier.undeclare()
        self._session.close()

    def __enter__(self) -> PacedEcho:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def paced_echo(endpoint: str, request: bytes, steps: int, dt: float = DT, spin: bool = False) -> np.ndarray:
    """Round trips [s] of ``steps`` queries to ``bench.echo``, one per ``dt`` of wall time."""
    with PacedEcho(endpoint, request, dt, spin) as echo:
        echo.block(steps)
        return echo.take()


def fifo(pid: int, priority: int) -> None:
    """Put every thread of process ``pid`` under ``SCHED_FIFO`` at ``priority`` (0: back to ``SCHED_OTHER``).

    Threads it starts later inherit the policy. A real-time controller runs so: a sleeping thread that is due
    then runs at once, instead of waiting for a core behind whatever else the machine runs.
    """
    import os

    policy = os.SCHED_FIFO if priority else os.SCHED_OTHER
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            os.sched_setscheduler(int(tid), policy, os.sched_param(priority))
        except ProcessLookupError:  # a thread that ended meanwhile
            pass


def cpp_controller(
    binary: Path,
    setup: Setup,
    endpoint: str,
    seconds: float,
    work: Path,
    deadline: float = 0.0,
    spin: bool = False,
    priority: int = 0,
    *,
    gravity=None,
    between: Callable[[], None] | None = None,
    every: int = BLOCK,
) -> dict:
    """Run the C++ twin (``client/native/examples/closed_loop.cpp``) on this setup's plain model; its figures.

    The model goes to it as MuJoCo's own binary file (``mj_saveModel``): the same compiled model, drives and
    options (its gravity included) as the Python runs; the reference as four lines of numbers.

    ``priority``: run it under ``SCHED_FIFO`` at this priority (0: not). ``gravity``: the model's gravity
    vector [m/s^2], when it is not the table's (the twin corrects the server's torque for it in process).
    ``between``: called while the twin waits, after every ``every`` of its ticks (its ``--block``).

    Returns:
        Its JSON line: round trips [us], replies later than 1 ms, who answered, tracking RMS and max [rad].
    """
    import subprocess

    import mujoco

    mjb, ref = work / f"{setup.spec.urdf}.mjb", work / "reference.txt"
    mujoco.mj_saveModel(setup.model, str(mjb), None)
    r = setup.ref
    rows = (r.center, r.amplitude, r.freq, r.phase)
    ref.write_text("".join(" ".join(repr(float(x)) for x in row) + "\n" for row in rows))
    args = [str(binary), str(mjb), str(setup.table_path), endpoint, repr(seconds), str(ref), repr(deadline)]
    args.append("spin" if spin else "sleep")
    if gravity is not None:
        args += ["--gravity", *(repr(float(g)) for g in gravity)]
    if between is not None:
        args += ["--block", str(every)]
    rt = ["chrt", "-f", str(priority)] if priority else []
    with subprocess.Popen(
        [*rt, *args], stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    ) as p:
        lines = []
        for line in p.stdout:
            if line.strip() == "pause" and between is not None:
                between()
                p.stdin.write("go\n")
                p.stdin.flush()
            else:
                lines.append(line)
        p.stdin.close()
        err = p.stderr.read()
        code = p.wait(timeout=seconds * 10 + 60)
    if code or not lines:
        raise RuntimeError(f"{binary.name} failed ({code}): {err.strip()}")
    return json.loads(lines[-1])


def latency(rtt: np.ndarray, deadline: float = DT) -> dict:
    """Round-trip percentiles [us] and replies later than ``deadline`` [s]."""
    us = rtt * 1e6
    p50, p99, p999 = np.percentile(us, [50, 99, 99.9])
    return {
        "p50_us": float(p50),
        "p99_us": float(p99),
        "p99.9_us": float(p999),
        "max_us": float(us.max()),
        "missed": int(np.sum(rtt > deadline)),
        "n": len(rtt),
    }


STEP_SCHEMA = {
    "title": "csm.ClosedLoopStep",
    "description": "One tick of a closed-loop run; arrays have one value per joint.",
    "type": "object",
    "properties": {
        "t": {"type": "number", "description": "simulated time since the start [s]"},
        "q_ref": {"type": "array", "items": {"type": "number"}, "description": "reference [rad]"},
        "q": {"type": "array", "items": {"type": "number"}, "description": "MuJoCo's position [rad]"},
        "e": {"type": "array", "items": {"type": "number"}, "description": "q_ref - q [rad]"},
        "tau": {"type": "array", "items": {"type": "number"}, "description": "applied torque [N m]"},
        "rtt_us": {"type": "number", "description": "the feed-forward call's wall time [us]"},
    },
}


def write_runs(path: Path, robot: str, runs: dict[str, LoopRun]) -> list[str]:
    """Write runs to MCAP for Foxglove, one JSON message a tick on ``/csm/<robot>/closed_loop/<key>``.

    Each tick is logged at its wall time, so that a run lines up with the server's recording of its
    queries. ``data/ur5.closed_loop.foxglove.json`` plots q_ref, q, e and tau.

    Returns:
        The topics written.
    """
    from mcap.writer import CompressionType, Writer

    topics = []
    with open(path, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start(profile="", library="csm")
        schema = w.register_schema(STEP_SCHEMA["title"], "jsonschema", json.dumps(STEP_SCHEMA).encode())
        for key, r in runs.items():
            topic = f"/csm/{robot}/closed_loop/{key}"
            topics.append(topic)
            channel = w.register_channel(topic, "json", schema)
            for k, t in enumerate(r.t):
                doc = {
                    "t": float(t),
                    "q_ref": r.q_ref[k].tolist(),
                    "q": r.q[k].tolist(),
                    "e": (r.q_ref[k] - r.q[k]).tolist(),
                    "tau": r.tau[k].tolist(),
                    "rtt_us": float(r.rtt[k] * 1e6),
                }
                stamp = int(r.wall_ns[k])
                w.add_message(
                    channel, log_time=stamp, publish_time=stamp, data=json.dumps(doc).encode(), sequence=k
                )
        w.finish()
    return topics


# -- the example and the figures ---------------------------------------------------------------------------


@dataclass
class Setup:
    """A robot's table and its MuJoCo models, without and with the payload."""

    spec: RobotSpec
    table_path: Path
    table: object
    model: object
    payload_model: object
    ref: Reference


def build(robot: str, work: Path, verify_samples: int = 100) -> Setup:
    """Build the robot's exact table (drives from ``data/``, payload support) and its MuJoCo models."""
    from csm.client import open_table
    from csm.tablegen import build_table, load_urdf

    spec = ROBOTS[robot]
    urdf = shipped_urdf(spec.urdf)
    model = load_urdf(urdf, drives=DATA / spec.drives, lock=spec.lock or None)
    path = work / f"{robot}.csm"
    build_table(
        model, path, workers=1, verify_samples=verify_samples, payload_link="auto", verify_payloads=10
    )
    table = open_table(path)
    names = [j.name for j in table.joints]
    link = table.payload_link["link"]
    plain = mujoco_model(mujoco_urdf(urdf, spec.lock), names, table.drives)
    loaded = mujoco_model(mujoco_urdf(urdf, spec.lock, link, PAYLOAD), names, table.drives)
    return Setup(spec, path, table, plain, loaded, Reference.of(spec))


def pd_torque_gains(setup: Setup) -> tuple[np.ndarray, np.ndarray]:
    """Torque-level PD gains: the acceleration gains scaled by J's diagonal at the reference's centre."""
    kp, kd = gains(setup.table.dof)
    inertia = np.diag(setup.table.inertia(setup.ref.center))
    return kp * inertia, kd * inertia


#: The runs of the figures: key (the MCAP topic's last part) -> label.
RUNS = {
    "csm": "csm server (computed torque, paced at 1 kHz)",
    "mj_inverse": "mj_inverse (the ideal)",
    "pd": "PD only",
    "payload_csm": "payload welded: csm with its payload option",
    "payload_csm_without": "payload welded: csm without it",
    "payload_mj_inverse": "payload welded: mj_inverse (the ideal)",
}


def figures(
    robot: str,
    seconds: float,
    echo_seconds: float,
    work: Path,
    gravity=None,
    *,
    cpp: Path | None = None,
    spin: bool = False,
    deadline: float | None = None,
    priority: int = 0,
) -> dict:
    """Every run of the bench; see the module's description.

    Every paced run (Python, C++, with and without the deadline) is measured side by side with the bare echo:
    after each :data:`BLOCK` of its ticks, a block of paced echo queries, so that both see the same load.

    Args:
        robot: a key of :data:`ROBOTS`.
        seconds: simulated time of each run [s].
        echo_seconds: the paced echo's time beside each paced run [s], in blocks between its own.
        work: where the table and the recording (``rec/``) go.
        gravity: a gravity vector [m/s^2] in the base frame for MuJoCo and csm's queries, or ``None``.
        cpp: the C++ twin's binary (``closed_loop`` of libcsm's examples), run paced as the Python one is.
        spin: pace every paced run (Python, C++, echo) by spinning on the clock instead of sleeping.
        deadline: also run both controllers with this deadline [s] and the table in process.
        priority: run the paced runs' processes under ``SCHED_FIFO``: the server and the echo at this
            priority, the controllers (and the echo's querier) one above it, so that a server thread never
            holds off a controller's wake-up (0: none of it); the unpaced runs go back to the normal policy.
    """
    import os

    from csm.client import Client, Payload, replay, use_compact_runtime, wire

    from bench.run import Proc, _port, _server

    use_compact_runtime()
    t0 = time.perf_counter()
    setup = build(robot, work)
    build_s = time.perf_counter() - t0
    if gravity is not None:
        gravity = np.array(gravity, dtype=np.float64)  # an array: the client's options are then encoded once
        for m in (setup.model, setup.payload_model):
            m.opt.gravity[:] = gravity
    steps = round(seconds / DT)
    blocks = max(1, -(-steps // BLOCK))  # the paced run's blocks; an echo block after each but the last
    echo_block = max(1, round(echo_seconds / DT / max(1, blocks - 1)))
    rec = work / "rec"
    n = setup.table.dof
    z = np.zeros((1, n))
    request = wire.encode_torque_request(z, z, z)
    reply_len = len(wire.encode_torque_reply("sha256:" + "0" * 64, np.zeros(n)))
    ep_e = f"tcp/127.0.0.1:{_port()}"
    server, ep = _server(setup.table_path, rec)
    echo_server = Proc(["bench.echo", "--listen", ep_e, "--reply-bytes", str(reply_len)])
    for pid in (server.p.pid, echo_server.p.pid):
        fifo(pid, priority)
    runs: dict[str, LoopRun] = {}
    payload = Payload(PAYLOAD["mass"], com=PAYLOAD["com"], inertia=PAYLOAD["inertia"])
    sent = 0
    load = {"start": os.getloadavg()}
    extra: dict[str, dict] = {}
    echoes: dict[str, np.ndarray] = {}
    echo_cpu = [0.0]
    try:
        echo = PacedEcho(ep_e, request, spin=spin)

        def echo_between() -> None:
            c0 = time.thread_time()
            echo.block(echo_block)
            echo_cpu[0] += time.thread_time() - c0

        with (
            CoulombFriction(setup.table.drives),
            # a generous timeout: on a loaded machine a stall of seconds would end the whole run
            Client(setup.table.robot, ep, multicast_scouting=False, timeout=10) as c,
        ):

            def csm(q, qd, qdd):
                return c.torque(q, qd, qdd, gravity=gravity)

            def csm_payload(q, qd, qdd):
                return c.torque(q, qd, qdd, payload=payload, gravity=gravity)

            # the first queries open the paths (a payload's first query prepares it on the server)
            csm(setup.ref.center, np.zeros(n), np.zeros(n))
            csm_payload(setup.ref.center, np.zeros(n), np.zeros(n))
            sent += 2
            plain, loaded = setup.model, setup.payload_model
            fifo(os.getpid(), priority and priority + 1)
            cpu0 = time.thread_time()
            runs["csm"] = run_loop(
                plain,
                setup.ref,
                steps,
                csm,
                name=RUNS["csm"],
                paced=True,
                spin=spin,
                between=echo_between,
                every=BLOCK,
            )
            cpu_tick = (time.thread_time() - cpu0 - echo_cpu[0]) / steps
            echoes["csm"] = echo.take()
            fifo(os.getpid(), 0)
            fifo(server.p.pid, 0)  # the unpaced runs go flat out: not ahead of everything else on the machine
            for key, model, ff, paced in (
                ("mj_inverse", plain, mj_inverse(plain), False),
                ("pd", plain, None, False),
                ("payload_csm", loaded, csm_payload, False),
                ("payload_csm_without", loaded, csm, False),
                ("payload_mj_inverse", loaded, mj_inverse(loaded), False),
            ):
                pd = pd_torque_gains(setup) if ff is None else None
                runs[key] = run_loop(model, setup.ref, steps, ff, name=RUNS[key], pd_gains=pd, paced=paced)
            sent += 3 * steps
        fifo(server.p.pid, priority)
        if deadline is not None:
            with (
                CoulombFriction(setup.table.drives),
                Client(
                    setup.table.robot,
                    ep,
                    multicast_scouting=False,
                    timeout=10,
                    deadline=deadline,
                    local=setup.table,
                ) as c,
            ):
                c.torque(setup.ref.center, np.zeros(n), np.zeros(n), gravity=gravity)
                c.torque(setup.ref.center, np.zeros(n), np.zeros(n), gravity=gravity)

                def in_time(q, qd, qdd):
                    return c.torque(q, qd, qdd, gravity=gravity)

                fifo(os.getpid(), priority and priority + 1)
                run = run_loop(
                    plain,
                    setup.ref,
                    steps,
                    in_time,
                    name="csm, deadline",
                    paced=True,
                    spin=spin,
                    between=echo_between,
                    every=BLOCK,
                )
                fifo(os.getpid(), 0)
                echoes["csm_deadline"] = echo.take()
                extra["csm_deadline"] = {**latency(run.rtt), "answers": c.stats, **run.summary()}
                sent += 2 + steps
        if cpp is not None:
            for key, d in (("cpp", 0.0), ("cpp_deadline", deadline)):
                if d is not None:
                    fifo(
                        os.getpid(), priority and priority + 1
                    )  # the echo's querier, between the twin's blocks
                    got = cpp_controller(
                        cpp,
                        setup,
                        ep,
                        seconds,
                        work,
                        d,
                        spin,
                        priority and priority + 1,
                        gravity=gravity,
                        between=echo_between,
                    )
                    fifo(os.getpid(), 0)
                    echoes[key] = echo.take()
                    extra[key] = got
                    sent += 20 + steps - got["answers"]["missing"]
        echo.close()
    finally:
        fifo(os.getpid(), 0)
        server.stop()
        echo_server.stop()
    report = replay([rec], setup.table)
    load["end"] = os.getloadavg()
    lat = {"csm": latency(runs["csm"].rtt)}
    for k, v in extra.items():
        lat[k] = {key: v[key] for key in ("p50_us", "p99_us", "p99.9_us", "max_us", "missed", "n")}
    for k, v in lat.items():
        e = latency(echoes[k])
        v["echo"] = e
        v["p99_vs_echo"] = v["p99_us"] / e["p99_us"]
    lat["echo"] = latency(np.concatenate(list(echoes.values())))
    py = runs["csm"].summary()
    for k in ("cpp", "cpp_deadline"):
        if k in extra:  # the twin against the Python run: the same torques, so the same tracking
            extra[k]["max_rad_vs_python"] = abs(extra[k]["max_rad"] - py["max_rad"])
    res = {
        "robot": robot,
        "seconds": seconds,
        "gravity": None if gravity is None else gravity.tolist(),
        "build_s": build_s,
        "tracking": {k: {"label": r.name, **r.summary()} for k, r in runs.items()},
        "csm_vs_mj_inverse_rad": float(np.max(np.abs(runs["csm"].error - runs["mj_inverse"].error))),
        "payload_csm_vs_mj_inverse_rad": float(
            np.max(np.abs(runs["payload_csm"].error - runs["payload_mj_inverse"].error))
        ),
        "latency": lat,
        "pacing": "spin" if spin else "sleep",
        "echo_blocks": {"every_ticks": BLOCK, "echo_ticks": echo_block},
        "sched_fifo_priority": priority,
        "load_average": load,
        "controllers": extra,
        "python_cpu_per_tick_us": cpu_tick * 1e6,
        "late_ticks": runs["csm"].late_ticks,
        "tick_work_us": {
            "p50": float(np.median(runs["csm"].busy - runs["csm"].rtt) * 1e6),
            "p99": float(np.percentile(runs["csm"].busy - runs["csm"].rtt, 99) * 1e6),
        },
        "replay": {
            "sent": sent,
            "compared": report.compared,
            "max_deviation": report.max_deviation,
            "ok": report.ok(0.0) and report.compared == sent,
        },
    }
    return res, runs


def report_text(res: dict) -> str:
    """The figures as Markdown tables."""
    g = "" if res["gravity"] is None else f", gravity {res['gravity']} m/s^2"
    lines = [
        f"{res['robot']}, {res['seconds']:g} s simulated at 1 kHz{g} (table built in {res['build_s']:.1f} s)",
        "",
        "| feed-forward | tracking error RMS [rad] | max [rad] |",
        "|---|---|---|",
    ]
    for v in res["tracking"].values():
        lines.append(f"| {v['label']} | {v['rms_rad']:.3g} | {v['max_rad']:.3g} |")
    lines += [
        "",
        "csm against mj_inverse, largest difference in tracking error: "
        f"{res['csm_vs_mj_inverse_rad']:.1e} rad "
        f"(with the payload: {res['payload_csm_vs_mj_inverse_rad']:.1e} rad)",
        "",
        "| paced at 1 kHz, wall time | p50 [us] | p99 [us] | p99.9 [us] | max [us] | replies > 1 ms "
        "| p99 / echo's beside it |",
        "|---|---|---|---|---|---|---|",
    ]
    labels = {
        "csm": "csm server, Python controller",
        "csm_deadline": "csm server, Python controller, deadline",
        "cpp": "csm server, C++ controller",
        "cpp_deadline": "csm server, C++ controller, deadline",
        "echo": "bare Zenoh echo, in blocks beside them",
    }

    def row(label: str, v: dict, ratio: str) -> str:
        return (
            f"| {label} | {v['p50_us']:.0f} | {v['p99_us']:.0f} | {v['p99.9_us']:.0f} | {v['max_us']:.0f} | "
            f"{v['missed']} of {v['n']} ({100 * v['missed'] / v['n']:.2f}%) | {ratio} |"
        )

    for k, v in res["latency"].items():
        if k == "echo":
            lines.append(row(labels[k], v, ""))
            continue
        lines.append(row(labels[k], v, f"{v['p99_vs_echo']:.2f}x"))
        lines.append(row("bare Zenoh echo, beside it", v["echo"], ""))
    r = res["replay"]
    la = res["load_average"]
    eb = res["echo_blocks"]
    lines += [
        "",
        f"pacing: {res['pacing']}, SCHED_FIFO priority {res['sched_fifo_priority'] or 'none'}; the echo "
        f"paced for {eb['echo_ticks']} ticks after every {eb['every_ticks']} of each run's; load average "
        f"{la['start'][0]:.1f} at the start, {la['end'][0]:.1f} at the end; the Python controller's thread "
        f"CPU per tick {res['python_cpu_per_tick_us']:.0f} us",
    ]
    for k, v in res["controllers"].items():
        a = v["answers"]
        # the counters count from the deadline on: a controller without one has none
        who = (
            f"answered by the server {a['server']}, by the local table {a['local']}; "
            if any(a.values())
            else ""
        )
        lines.append(
            f"{labels[k]}: {who}tracking RMS {v['rms_rad']:.3g} rad, max {v['max_rad']:.3g} rad"
            + (
                f" ({v['max_rad_vs_python']:.1e} rad from the Python run's)"
                if "max_rad_vs_python" in v
                else ""
            )
        )
    lines += [
        "",
        f"ticks of the paced csm run that overran their 1 ms: {res['late_ticks']}; the controller's own work "
        f"per tick (MuJoCo's step, the reference, Python), p50 {res['tick_work_us']['p50']:.0f} us, "
        f"p99 {res['tick_work_us']['p99']:.0f} us",
        f"replay: {r['compared']} of {r['sent']} recorded queries compared, largest deviation "
        f"{r['max_deviation']:g}: {'ok' if r['ok'] else 'FAILED'}",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.closed_loop", description=__doc__.splitlines()[0])
    p.add_argument("--robot", choices=sorted(ROBOTS), default="ur5")
    p.add_argument("--seconds", type=float, default=60.0, help="simulated time of each run [s] (60)")
    p.add_argument(
        "--echo-seconds",
        type=float,
        default=None,
        help="the paced echo beside each paced run, in blocks between its own [s] (a quarter of --seconds)",
    )
    p.add_argument(
        "--gravity", type=float, nargs=3, metavar=("GX", "GY", "GZ"), help="tilted gravity [m/s^2]"
    )
    p.add_argument("--out", type=Path, help="keep the table and the recording (rec/) in this directory")
    p.add_argument("--mcap", type=Path, help="write every run, tick by tick, to this MCAP file (Foxglove)")
    p.add_argument("--json", type=Path, help="write the figures as JSON")
    p.add_argument(
        "--cpp", type=Path, help="the C++ twin's binary (closed_loop, libcsm's examples), run paced too"
    )
    p.add_argument("--spin", action="store_true", help="pace by spinning on the clock, not sleeping")
    p.add_argument("--deadline", type=float, help="also run both controllers with this deadline [s]")
    p.add_argument(
        "--fifo",
        type=int,
        default=0,
        metavar="PRIORITY",
        help="run the paced runs under SCHED_FIFO (needs root)",
    )
    args = p.parse_args(argv)

    def ticks(seconds: float) -> int:
        return round(seconds / DT) if np.isfinite(seconds) else 0

    if ticks(args.seconds) < 1:
        p.error(f"--seconds {args.seconds}: expected a finite duration of at least one tick, {DT} s")
    echo_seconds = args.seconds / 4 if args.echo_seconds is None else args.echo_seconds
    if ticks(echo_seconds) < 1:
        p.error(f"--echo-seconds {echo_seconds}: expected a finite duration of at least one tick, {DT} s")
    with tempfile.TemporaryDirectory() as d:
        work = args.out or Path(d)
        work.mkdir(parents=True, exist_ok=True)
        res, runs = figures(
            args.robot,
            args.seconds,
            echo_seconds,
            work,
            args.gravity,
            cpp=args.cpp,
            spin=args.spin,
            deadline=args.deadline,
            priority=args.fifo,
        )
    if args.mcap:
        write_runs(args.mcap, args.robot, runs)
    print(report_text(res))
    if args.json:
        args.json.write_text(json.dumps(res, indent=2))
    return 0 if res["replay"]["ok"] and res["csm_vs_mj_inverse_rad"] <= 1e-9 else 1


if __name__ == "__main__":
    raise SystemExit(main())
