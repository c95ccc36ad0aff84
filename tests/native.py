"""libcsm from the tests: building it with CMake, and its evaluation cases (``client/native/tests/cases.h``).

A case is the kind, the batch ``B``, then each input array and, in expected files, each output array, as
hexadecimal floats, so that bits survive the text.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SOURCE = ROOT / "client" / "native"

#: kind -> (inputs, outputs), each a list of powers of n per state.
KINDS = {
    "torque": ([1, 1, 1], [1]),
    "rigid_torque": ([1, 1, 1], [1]),
    "terms": ([1], [1, 2, 3]),
    "inertia": ([1], [2]),
    "gravity": ([1], [1]),
    "coriolis": ([1, 1], [1]),
    "friction": ([1], [1]),
    "accel": ([1, 1, 1], [1]),
    "rigid_accel": ([1, 1, 1], [1]),
}


def cmake_available() -> bool:
    """Whether CMake and a C and C++ compiler are on the PATH."""
    return all(shutil.which(t) for t in ("cmake", "cc", "c++"))


def build(build_dir: Path) -> Path:
    """Configure and build libcsm and its tests into ``build_dir``; returns it."""
    args = ["cmake", "-S", str(SOURCE), "-B", str(build_dir), "-DCMAKE_BUILD_TYPE=Release"]
    if os.environ.get("CSM_CARGO_DIR"):  # reuse a cargo target directory (the client's first build is long)
        args.append(f"-DCSM_CARGO_DIR={os.environ['CSM_CARGO_DIR']}")
    subprocess.run(args, check=True, capture_output=True)
    res = subprocess.run(["cmake", "--build", str(build_dir), "-j2"], capture_output=True, text=True)
    if res.returncode:
        raise RuntimeError(f"libcsm build failed:\n{res.stdout[-4000:]}\n{res.stderr[-4000:]}")
    return build_dir


def python_outputs(table, kind: str, inputs: list[np.ndarray]) -> list[np.ndarray]:
    """What the Python :class:`client.Table` gives for a case (batch inputs ``(B, n)``)."""
    if kind in ("torque", "rigid_torque"):
        return [table.torque(*inputs, rigid=kind == "rigid_torque")]
    if kind == "terms":
        g, j, c, _ = table.terms(inputs[0])
        return [g, j, c]
    if kind in ("accel", "rigid_accel"):
        return [table.accel(*inputs, rigid=kind == "rigid_accel")]
    return [getattr(table, kind)(*inputs)]


def case_text(kind: str, arrays: list[np.ndarray]) -> str:
    """One case as text: ``kind B`` and each array's values as hexadecimal floats."""
    b = len(arrays[0])
    lines = [f"{kind} {b}"] + [" ".join(float(x).hex() for x in np.ravel(a)) for a in arrays]
    return "\n".join(lines) + "\n"


def random_inputs(table, kind: str, b: int, rng: np.random.Generator) -> list[np.ndarray]:
    """Inputs of a case within the table's range: positions inside each joint's domain."""
    n = table.dof
    lo = np.array([d[0] if d else -3.0 for d in table.domain])
    hi = np.array([d[1] if d else 3.0 for d in table.domain])
    q = rng.uniform(lo, hi, (b, n))
    qd, qdd = rng.normal(0, 1.5, (2, b, n))
    if kind == "friction":
        return [qd]
    if kind in ("terms", "inertia", "gravity"):
        return [q]
    if kind == "coriolis":
        return [q, qd]
    if kind in ("accel", "rigid_accel"):  # torques near what the robot needs
        return [q, qd, table.torque(q, qd, qdd, rigid=kind == "rigid_accel")]
    return [q, qd, qdd]


def parse_outputs(text: str, kind: str, b: int, n: int) -> list[np.ndarray] | str:
    """``csm_eval``'s answer to one case: its output arrays, or the error line."""
    lines = text.splitlines()
    if lines[0] != "ok":
        return lines[0]
    outs = []
    for power, line in zip(KINDS[kind][1], lines[1:], strict=True):
        values = np.array([float.fromhex(x) for x in line.split()])
        outs.append(values.reshape((b,) + (n,) * power))
    return outs
