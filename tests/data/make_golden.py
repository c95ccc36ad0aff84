"""Regenerate the golden files in this folder: ``python tests/data/make_golden.py``.

- ``tiny.csm``: exact table of ``tiny.urdf`` (kept when it exists: delete it to rebuild);
- ``small.mcap``: a recording made by a real server answering a few queries, one of them malformed;
- ``expected.json``: torques from Pinocchio at fixed states, and what ``small.mcap`` holds;
- ``tiny3.csm``: the same robot's exact table in format version 3, with its compiled plan (kept when it
  exists);
- ``tiny3.expected``: evaluation cases of every kind and what the Python ``Table`` gives for them, bit for
  bit, which libcsm's own tests (``client/native/tests``) compare with;
- ``payloads.expected``: payloads at and beyond their bounds, and what Python's ``Payload`` says of each
  (``ok``, or its message), which libcsm's ``csm_table_prepare`` must say word for word
  (``python tests/data/make_golden.py payloads`` writes it alone).

``tiny.csm`` stays a format version 2 table, the recordings' table, and so proves that version 2 still opens.

``small_v1.mcap`` is a recording in the first record layout (nested arrays), made by an earlier server; it is
kept as it is, with its records under ``records_v1``, so that replay is proven to read old recordings.
"""

import json
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parents[1]))

from csm.client import Client, iter_records, open_table  # noqa: E402
from csm.tablegen import build_table, load_urdf  # noqa: E402

from tests.conftest import ServerProcess  # noqa: E402


def native_cases() -> None:
    """``tiny3.csm`` and ``tiny3.expected``."""
    from tests.native import KINDS, case_text, python_outputs, random_inputs

    if not (HERE / "tiny3.csm").exists():
        build_table(
            load_urdf(HERE / "tiny.urdf"),
            HERE / "tiny3.csm",
            workers=1,
            command="python tests/data/make_golden.py",
        )
    table = open_table(HERE / "tiny3.csm")
    rng = np.random.default_rng(3)
    text = []
    for kind in KINDS:
        for b in (1, 11):
            inputs = random_inputs(table, kind, b, rng)
            text.append(case_text(kind, inputs + python_outputs(table, kind, inputs)))
    (HERE / "tiny3.expected").write_text("".join(text))


#: (m, cx, cy, cz, Ixx, Ixy, Ixz, Iyy, Iyz, Izz): inside, at and past each bound, and bodies that are not
#: physical. Inertias that fail a physical check are diagonal, so that their eigenvalues are exact in both
#: solvers.
PAYLOADS = [
    (2.5, 0.0, 0.01, 0.08, 0.004, 0.0, 0.0, 0.004, 0.0, 0.002),
    (1.0, 0.0, 0.0, 0.0, 1e308, 0.0, 0.0, 1e308, 0.0, 1e308),  # once a LinAlgError on the server
    (1.0, 0.0, 0.0, 0.0, 1e300, 0.0, 0.0, 1e300, 0.0, 1e300),
    (1e6, 1e3, -1e3, 1e3, 1e9, 0.0, 0.0, 1e9, 0.0, 1e9),  # every bound, met
    (2e6, 0.0, 0.0, 0.0, 0.1, 0.0, 0.0, 0.1, 0.0, 0.1),
    (1.0, 0.0, -1500.0, 0.0, 0.1, 0.0, 0.0, 0.1, 0.0, 0.1),
    (1.0, 0.0, 0.0, 0.0, 1e9, 0.0, 0.0, 1e9, -2e9, 1e9),
    (float("nan"), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
    (1.0, 0.0, 0.0, float("inf"), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
    (1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, float("-inf")),
    (-2.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0),
    (1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 1.0, 0.0, 1.0),
    (1.0, 0.0, 0.0, 0.0, 0.1, 0.0, 0.0, 0.1, 0.0, 0.5),
    (1e-300, 1e-300, 0.0, 0.0, 1e-300, 0.0, 0.0, 1e-300, 0.0, 1e-300),
    (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
    (5e-324, -0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
]


def payload_cases() -> str:
    """``payloads.expected``: each payload's 10 values as hexadecimal floats, then ``ok`` or Python's
    message."""
    from csm.client import InputError, Payload

    text = []
    for v in PAYLOADS:
        try:
            Payload.from_vector(v)
            said = "ok"
        except InputError as e:
            said = str(e)
        text.append("payload " + " ".join(float(x).hex() for x in v) + "\n" + said + "\n")
    return "".join(text)


def main() -> None:
    (HERE / "payloads.expected").write_text(payload_cases())
    if sys.argv[1:] == ["payloads"]:
        return
    native_cases()
    robot = load_urdf(HERE / "tiny.urdf")
    if not (HERE / "tiny.csm").exists():
        build_table(robot, HERE / "tiny.csm", workers=1, command="python tests/data/make_golden.py")
    states = np.array([[0.3, 0.1, 0.5, -0.2, 1.0, 2.0], [-1.5, 0.25, -0.4, 0.3, 0.0, -3.0]])
    q, qd, qdd = states[:, :2], states[:, 2:4], states[:, 4:]
    tau = np.stack([robot.rnea(q[i], qd[i], qdd[i]) for i in range(2)])
    rec = HERE / "rec"
    for f in rec.glob("*.mcap"):
        f.unlink()
    server = ServerProcess([HERE / "tiny.csm"], record=rec).wait_ready()
    try:
        with Client("tiny", server.endpoint, multicast_scouting=False, timeout=10) as c:
            c.torque(q[0], qd[0], qdd[0])
            c.torque(q, qd, qdd)
            c.terms(q[1])
            c.inertia(q[0])
            c.gravity(q)
            try:
                c.torque([0.0, 0.5], [0, 0], [0, 0])  # slide q=0.5 is outside [-0.1, 0.3] only in grid
            except Exception:
                pass
            c.info()
    finally:
        server.stop()
    (path,) = rec.glob("*.mcap")
    path.rename(HERE / "small.mcap")
    rec.rmdir()
    records = list(iter_records(HERE / "small.mcap"))
    old = json.loads((HERE / "expected.json").read_text()) if (HERE / "expected.json").exists() else {}
    expected = {
        "checksum": open_table(HERE / "tiny.csm").checksum,
        "states": states.tolist(),
        "tau": tau.tolist(),
        "records": [{"kind": r["kind"], "error": r["error"], "reply": r["reply"]} for r in records],
        "records_v1": old.get("records_v1", []),
    }
    (HERE / "expected.json").write_text(json.dumps(expected, indent=1) + "\n")


if __name__ == "__main__":
    main()
