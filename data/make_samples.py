"""Write the sample CSV files that the docs' commands read (``python data/make_samples.py``).

- ``puma560.track.csv``: a reference trajectory for ``csm simulate --track-csv`` (columns ``t``,
  ``q_<joint>``): the PUMA 560 swinging joints 2, 3 and 5 about the nominal pose, 2 s.
- ``puma560.initial.csv``: three initial states for ``csm simulate --initial`` (``q_<joint>``,
  ``qd_<joint>``).
- ``puma560.torque.csv``: a torque profile for ``csm simulate --torque-csv`` (``t``, ``tau_<joint>``): the
  gravity torque of the nominal pose, then 5 N m more on joint 2 from t = 0.5 s.
- ``puma560.measured.csv``: torques of the PUMA 560 carrying a 2.5 kg payload at 200 random states, for
  ``csm identify`` (``q_``, ``qd_``, ``qdd_``, ``tau_<joint>``), computed by Pinocchio with the payload's
  inertia added to the last link (its frame is the table's payload link ``tool0``), drive friction and
  rotor inertia included.

Units: t [s], q [rad], qd [rad/s], qdd [rad/s^2], tau [N m]. Everything is seeded, so a rerun gives the
same files.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

DATA = Path(__file__).resolve().parent
JOINTS = [f"joint_{i}" for i in range(1, 7)]
NOMINAL = np.array([0.0, np.pi / 4, -np.pi, 0.0, np.pi / 4, 0.0])  # rad
#: the payload of puma560.measured.csv: mass [kg], centre of mass [m], inertia about it [kg m^2]
PAYLOAD = (2.5, (0.01, -0.02, 0.08), (0.012, 0.001, 0.0, 0.015, 0.0, 0.008))


def _write(name: str, header: list[str], rows) -> None:
    with open(DATA / name, "w", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(header)
        for r in rows:
            w.writerow([f"{x:.17g}" for x in r])


def track() -> None:
    """The reference trajectory: 201 rows, every 10 ms [s, rad]."""
    t = np.linspace(0.0, 2.0, 201)
    q = np.tile(NOMINAL, (len(t), 1))
    for j, amp in ((1, 0.3), (2, 0.4), (4, 0.5)):
        q[:, j] += amp * np.sin(2 * np.pi * 0.5 * t)
    _write("puma560.track.csv", ["t"] + [f"q_{j}" for j in JOINTS], np.column_stack([t, q]))


def initial() -> None:
    """Three initial states [rad, rad/s]: the nominal pose, two others, one of them moving."""
    q = NOMINAL + np.array([[0.0] * 6, [0, 0.2, -0.2, 0, 0, 0], [0.5, -0.2, 0.3, 0.1, -0.3, 0]])
    qd = np.zeros_like(q)
    qd[2, 0] = 0.5
    header = [f"q_{j}" for j in JOINTS] + [f"qd_{j}" for j in JOINTS]
    _write("puma560.initial.csv", header, np.hstack([q, qd]))


def _model():
    import pinocchio as pin
    from csm.tablegen import load_urdf

    robot = load_urdf(DATA / "puma560.urdf", allow_nonphysical=True)
    return pin, robot


def torque() -> None:
    """The torque profile [s, N m]: linear between rows, so a step is two rows 0.1 ms apart."""
    pin, robot = _model()
    m = robot.model
    g = pin.computeGeneralizedGravity(m, m.createData(), NOMINAL)
    rows = []
    for t, extra in ((0.0, 0.0), (0.5, 0.0), (0.5001, 5.0), (1.0, 5.0)):
        tau = g.copy()
        tau[1] += extra
        rows.append([t, *tau])
    _write("puma560.torque.csv", ["t"] + [f"tau_{j}" for j in JOINTS], rows)


def measured() -> None:
    """Pinocchio's torques with the payload [rad, rad/s, rad/s^2, N m]."""
    pin, robot = _model()
    m = robot.model.copy()
    mass, com, (ixx, ixy, ixz, iyy, iyz, izz) = PAYLOAD
    inertia = np.array([[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]])
    last = m.njoints - 1  # the payload link, link_6, moves with the last joint at its origin
    m.inertias[last] = m.inertias[last] + pin.Inertia(mass, np.array(com), inertia)
    data = m.createData()
    rng = np.random.default_rng(7)
    lo, hi = m.lowerPositionLimit, m.upperPositionLimit
    rows = []
    d = robot.drives
    for _ in range(200):
        q = rng.uniform(lo, hi)
        qd, qdd = rng.uniform(-2, 2, 6), rng.uniform(-5, 5, 6)
        tau = pin.rnea(m, data, q, qd, qdd) + d.friction(qd)
        rows.append([*q, *qd, *qdd, *tau])
    header = [f"{k}_{j}" for k in ("q", "qd", "qdd", "tau") for j in JOINTS]
    _write("puma560.measured.csv", header, rows)


if __name__ == "__main__":
    track()
    initial()
    torque()
    measured()
