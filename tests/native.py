"""libcsm from the tests: building it with CMake, and its evaluation cases (``client/native/tests/cases.h``).

Built once, before the tests, with its progress shown (the Zenoh client's first cargo build takes minutes)::

    python -m tests.native            # into build/native; tests/test_native.py then reuses it

``python -m pytest`` starts this build itself, in the background (:func:`start_background`), when it
runs tests that need libcsm: it runs them last and waits for the build before the first of them.

``CSM_CARGO_DIR`` names cargo's target directory (default ``build/native/cargo``), ``CSM_NATIVE_BUILD`` a
build the tests take as it is (one under the sanitizers, say).

A case is the kind, the batch ``B``, then each input array and, in expected files, each output array, as
hexadecimal floats, so that bits survive the text.
"""

from __future__ import annotations

import fcntl
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SOURCE = ROOT / "client" / "native"
#: Where ``python -m tests.native`` builds, and where the tests build when it has not (incrementally).
BUILD_DIR = ROOT / "build" / "native"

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


def cargo_dir() -> Path:
    """cargo's target directory for libcsm builds: ``CSM_CARGO_DIR``, else the one :data:`BUILD_DIR` was
    configured with, else ``build/native/cargo``."""
    if os.environ.get("CSM_CARGO_DIR"):
        return Path(os.environ["CSM_CARGO_DIR"]).absolute()
    cache = BUILD_DIR / "CMakeCache.txt"
    m = re.search(r"^CSM_CARGO_DIR:PATH=(.+)$", cache.read_text(), re.M) if cache.exists() else None
    return Path(m.group(1)) if m else BUILD_DIR / "cargo"


#: Lines of an up-to-date build, not shown as progress.
_QUIET = re.compile(r"^\[\s*\d+%\] Built target |^g?make(\[\d+\])?: (Entering|Leaving) directory")


def build(build_dir: Path, progress=None) -> Path:
    """Configure and build libcsm, its Zenoh client (with cargo on the PATH) and its tests in ``build_dir``.

    Incremental: a build that is up to date takes seconds. ``progress``: a text stream with a file descriptor
    (sys.stderr, say) that gets CMake's and cargo's lines as they come (None: quiet). Concurrent builds of one
    directory wait for each other. Returns ``build_dir``.
    """
    build_dir = Path(build_dir)
    build_dir.mkdir(parents=True, exist_ok=True)
    args = ["cmake", "-S", str(SOURCE), "-B", str(build_dir), "-DCMAKE_BUILD_TYPE=Release"]
    if os.environ.get("CSM_CARGO_DIR"):  # reuse a cargo target directory (the client's first build is long)
        args.append(f"-DCSM_CARGO_DIR={os.path.abspath(os.environ['CSM_CARGO_DIR'])}")
    with open(build_dir / ".build.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        res = subprocess.run(args, capture_output=True, text=True)
        if res.returncode:
            raise RuntimeError(f"libcsm configure failed:\n{res.stdout[-4000:]}\n{res.stderr[-4000:]}")
        # cargo's "Compiling <crate>" lines are its progress when stderr is not a terminal
        with subprocess.Popen(
            ["cmake", "--build", str(build_dir), "-j2"],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            bufsize=1,
        ) as proc:
            tail: list[str] = []
            for line in proc.stdout:
                tail = [*tail[-200:], line]
                if progress is not None and not _QUIET.search(line):
                    progress.write(f"  {line}")
                    progress.flush()
        if proc.returncode:
            raise RuntimeError(f"libcsm build failed:\n{''.join(tail)[-8000:]}")
        # and the client's Rust tests, which ctest runs (cargo test): compiled here, not silently in a test
        cache = (build_dir / "CMakeCache.txt").read_text()
        if "CSM_WITH_CLIENT:BOOL=ON" in cache:
            manifest = SOURCE / "rust" / "Cargo.toml"
            cargo_dir = re.search(r"^CSM_CARGO_DIR:PATH=(.*)$", cache, re.M).group(1)
            res = subprocess.run(
                ["cargo", "test", "--release", "--locked", "--no-run", "--manifest-path", str(manifest)],
                env={**os.environ, "CARGO_TARGET_DIR": cargo_dir},
                stdout=progress or subprocess.DEVNULL,
                stderr=subprocess.STDOUT if progress else subprocess.PIPE,
                text=True,
            )
            if res.returncode:
                raise RuntimeError(f"cargo test --no-run failed:\n{(res.stderr or '')[-8000:]}")
    return build_dir


#: The background build's niceness: the tests beside it keep the CPU they need for their timing.
BACKGROUND_NICE = 10


def log_path(build_dir: Path) -> Path:
    """Where :func:`start_background` writes a build's progress: ``<build_dir>.log`` beside it."""
    build_dir = Path(build_dir)
    return build_dir.with_name(build_dir.name + ".log")


def start_background(build_dir: Path = BUILD_DIR) -> subprocess.Popen:
    """Start ``python -m tests.native build_dir`` in a process group of its own, its progress into
    :func:`log_path`, so that the tests that do not need libcsm run while cargo builds. A :func:`build` of the
    same directory (the tests' fixture) waits for it on the directory's lock, then finds it up to date."""
    log = log_path(build_dir)
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "w") as out:
        # niced by nice(1), not a preexec_fn: forking with a function to run is unsafe once threads exist
        nice = ["nice", "-n", str(BACKGROUND_NICE)] if shutil.which("nice") else []
        return subprocess.Popen(
            [*nice, sys.executable, "-m", "tests.native", str(build_dir)],
            cwd=ROOT,
            stdin=subprocess.DEVNULL,
            stdout=out,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )


def main(argv: list[str]) -> int:
    """``python -m tests.native [BUILD_DIR]``: build libcsm and its Zenoh client once, showing progress."""
    if len(argv) > 1 or argv[:1] in (["-h"], ["--help"]):
        print("usage: python -m tests.native [BUILD_DIR]  (default build/native; CSM_CARGO_DIR: cargo's)")
        return 2
    if not cmake_available():
        print("tests.native: no cmake, cc and c++ on the PATH; tests/test_native.py will be skipped")
        return 0
    build_dir = Path(argv[0]) if argv else BUILD_DIR
    if not shutil.which("cargo"):
        print("tests.native: no cargo on the PATH: libcsm without its Zenoh client (those tests skip)")
    print(
        f"tests.native: building libcsm in {build_dir} (a first build of the client takes minutes)",
        flush=True,
    )
    start = time.monotonic()
    try:
        build(build_dir, progress=sys.stdout)
    except RuntimeError as e:
        print(f"tests.native: {e}", file=sys.stderr)
        return 1
    print(f"tests.native: built in {time.monotonic() - start:.0f} s", flush=True)
    return 0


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


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
