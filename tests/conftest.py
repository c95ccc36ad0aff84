from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "data"
TEST_DATA = Path(__file__).resolve().parent / "data"
PUMA_URDF = DATA / "puma560.urdf"

# Tables open with the interpreter in tests, servers included: the generated kernel compiles each new table
# (seconds), and the suite opens hundreds. tests/test_codegen.py opts in, with its own cache directory.
os.environ.setdefault("CSM_KERNEL", "interpreted")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def exact_bound(table):
    """The exact-mode accuracy bound: 1e-9 x max(1, effort limit) per joint [N m or N]."""
    import numpy as np

    return 1e-9 * np.array([max(1.0, j.effort) for j in table.joints])


_PACKAGES = ("client", "server", "tablegen")


def run_cli(module: str, *args: str, timeout: float = 120, **kw) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", f"csm.{module}" if module in _PACKAGES else module, *map(str, args)],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=ROOT,
        **kw,
    )


def default_signals(then=None) -> None:
    """In a child before exec: SIGINT and SIGTERM as a terminal gives them.

    A runner started in the background (nohup, a CI agent) passes SIGINT on ignored, and the child would
    then never see the SIGINT a test sends it.
    """
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    if then is not None:
        then()


class ServerProcess:
    """A `csm-server` subprocess on a loopback endpoint, with multicast scouting off."""

    def __init__(
        self,
        tables,
        port: int | None = None,
        record: Path | None = None,
        extra=(),
        preexec_fn=None,
        prefix=(),
        listen: str | None = None,
    ):
        self.port = port or free_port()
        self.endpoint = listen or f"tcp/127.0.0.1:{self.port}"
        cmd = [
            *prefix,
            sys.executable,
            "-m",
            "server",
            *map(str, tables),
            "--listen",
            self.endpoint,
            "--no-multicast-scouting",
            "--log-level",
            "INFO",
            *extra,
        ]
        if record:
            cmd += ["--record", str(record)]
        self.proc = subprocess.Popen(
            cmd,
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            preexec_fn=lambda: default_signals(preexec_fn),
        )
        self.stdout: list[str] = []
        self.stderr: list[str] = []
        self._ready = threading.Event()
        self._pumps = [
            threading.Thread(target=self._pump, args=(self.proc.stdout, self.stdout, True), daemon=True),
            threading.Thread(target=self._pump, args=(self.proc.stderr, self.stderr, False), daemon=True),
        ]
        for t in self._pumps:
            t.start()

    def _pump(self, stream, sink, watch):
        for line in stream:
            sink.append(line)
            if watch and line.startswith("ready:"):
                self._ready.set()

    def wait_ready(self, timeout: float = 30) -> ServerProcess:
        deadline = time.monotonic() + timeout
        while not self._ready.wait(0.05):
            if self.proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"server did not start (rc={self.proc.poll()}):\n{''.join(self.stderr)}")
        return self

    def stop(self, sig=signal.SIGTERM, timeout: float = 15) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
                raise AssertionError(f"server ignored {sig!r} for {timeout} s") from None
        self._close_pipes()
        return self.proc.returncode

    def _close_pipes(self) -> None:
        for t in self._pumps:
            t.join(5)
        self.proc.stdout.close()
        self.proc.stderr.close()

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        self._close_pipes()


@pytest.fixture
def server_factory():
    started: list[ServerProcess] = []

    def start(*args, **kw) -> ServerProcess:
        s = ServerProcess(*args, **kw)
        started.append(s)
        return s.wait_ready()

    yield start
    for s in started:
        s.kill()


@pytest.fixture(scope="session")
def puma_table(tmp_path_factory) -> Path:
    from csm.tablegen import build_table, load_urdf

    out = tmp_path_factory.mktemp("tables") / "puma560.csm"
    build_table(load_urdf(PUMA_URDF, allow_nonphysical=True), out, workers=1)
    return out


@pytest.fixture(scope="session")
def puma_payload_table(tmp_path_factory) -> Path:
    from csm.tablegen import build_table, load_urdf

    out = tmp_path_factory.mktemp("tables") / "puma560_payload.csm"
    build_table(load_urdf(PUMA_URDF, allow_nonphysical=True), out, workers=1, payload_link="auto")
    return out


@pytest.fixture(scope="session")
def puma_robot():
    from csm.tablegen import load_urdf

    return load_urdf(PUMA_URDF, allow_nonphysical=True)


@pytest.fixture(scope="session")
def sample_robot():
    import hashlib

    import pinocchio as pin
    from csm.tablegen import RobotModel

    m = pin.buildSampleModelManipulator()
    return RobotModel.from_pinocchio(
        m,
        "sample_manipulator",
        "buildSampleModelManipulator",
        hashlib.sha256(b"buildSampleModelManipulator").hexdigest(),
    )


def zenoh_peer_config(connect: str):
    from csm.client import zenoh_config

    return zenoh_config(mode="peer", connect=[connect], multicast_scouting=False)


def raw_get(server, key, payload, encoding=None, parameters=None):
    """One query from a bare Zenoh session, as zenoh's z_get example sends it: ``(ok, body, encoding)``.

    ``server`` is a :class:`ServerProcess` or an endpoint.
    """
    import zenoh

    endpoint = server if isinstance(server, str) else server.endpoint
    with zenoh.open(zenoh_peer_config(endpoint)) as s:
        deadline = time.monotonic() + 10
        with s.declare_querier(key, timeout=10) as querier:
            while not querier.matching_status.matching and time.monotonic() < deadline:
                time.sleep(0.01)
            for reply in querier.get(payload=payload, encoding=encoding, parameters=parameters):
                if reply.ok is not None:
                    return True, reply.ok.payload.to_bytes(), str(reply.ok.encoding)
                return False, reply.err.payload.to_bytes(), str(reply.err.encoding)
    raise AssertionError(f"no reply on {key}")


os.environ.setdefault("PYTHONUNBUFFERED", "1")


# One cargo target directory for every libcsm build of a run (tests/native.py's, the docs' blocks): the Zenoh
# client is compiled once, by python -m tests.native, not once per build directory.
def _native_cargo_dir() -> str:
    from tests.native import cargo_dir

    return str(cargo_dir())


os.environ.setdefault("CSM_CARGO_DIR", _native_cargo_dir())


ROUTER = """
import json, signal, sys, time, zenoh
conf = zenoh.Config()
conf.insert_json5("mode", '"router"')
conf.insert_json5("listen/endpoints", json.dumps([sys.argv[1]]))
conf.insert_json5("scouting/multicast/enabled", "false")
for key, value in zip(sys.argv[2::2], sys.argv[3::2]):
    conf.insert_json5(key, value)
stop = []  # a list, not threading.Event: the handler must take no lock
signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
with zenoh.open(conf):
    print("ready", flush=True)
    while not stop:
        time.sleep(0.05)
"""


class RouterProcess:
    """A Zenoh router subprocess listening on one endpoint, multicast scouting off.

    ``settings`` are extra ``(key, json5 value)`` pairs of its configuration.
    """

    def __init__(self, endpoint: str | None = None, settings=(), prefix=()):
        self.endpoint = endpoint or f"tcp/127.0.0.1:{free_port()}"
        args = [x for kv in settings for x in kv]
        self.proc = subprocess.Popen(
            [*prefix, sys.executable, "-c", ROUTER, self.endpoint, *args],
            stdout=subprocess.PIPE,
            text=True,
            cwd=ROOT,
            preexec_fn=default_signals,
        )
        line = self.proc.stdout.readline()
        if not line.startswith("ready"):
            self.stop()
            raise RuntimeError(f"router did not start: {line!r}")

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.proc.stdout.close()


# -- libcsm built beside the tests ------------------------------------------------------------------------
# The Zenoh client's first cargo build takes minutes. The modules with tests that need libcsm run last, and
# its build (python -m tests.native, into tests.native.BUILD_DIR) starts in the background when the session
# starts, so that the other tests run meanwhile. A test that needs libcsm waits for it first, showing its
# progress; a build that failed fails those tests, with its output, through their own build (tests.native's
# build() of the same directory). A test needs libcsm when it or its module's fixtures use tests.native (as
# tests/test_native.py does), it takes a ``native`` fixture, or it is a docs block that builds client/native;
# the timed modules below wait for the build too.
_background: dict = {}
#: Modules whose tests hold the machine to rates and latencies (1 kHz loops, flush intervals, network
#: stalls): they run after the other late modules, once the build is over, never beside cargo.
_TIMED_MODULES = ("test_deadline", "test_network", "test_recorder", "test_reliability")


def _source(obj) -> str:
    import inspect

    try:
        return inspect.getsource(obj)
    except (OSError, TypeError):
        return ""


def _late(item) -> bool:
    """Whether a test's module has tests that need libcsm: it runs after the others."""
    module = getattr(item, "module", None)
    if module is None:
        return False
    if module.__name__.rpartition(".")[2] in _TIMED_MODULES:
        return True
    if not hasattr(module, "_csm_needs_libcsm"):
        docs = module.__name__.rpartition(".")[2] == "test_docs"  # blocks, some of which build libcsm
        module._csm_needs_libcsm = docs or "tests.native" in _source(module)
    return module._csm_needs_libcsm


def _needs_libcsm(item) -> bool:
    """Whether a test builds or uses libcsm (see above)."""
    if not _late(item):
        return False
    name = item.module.__name__.rpartition(".")[2]
    if name == "test_native" or "native" in item.fixturenames:
        return True
    block = getattr(item, "callspec", None) and item.callspec.params.get("block")
    return "client/native" in getattr(block, "text", "") or "tests.native" in _source(item.function)


@pytest.hookimpl(trylast=True)  # after -k and -m deselect
def pytest_collection_modifyitems(session, config, items):
    if not any(_needs_libcsm(i) for i in items):
        return

    # the late modules in their order, then the timed ones, then tests/test_native.py (libcsm's own tests)
    def rank(item) -> int:
        name = item.module.__name__.rpartition(".")[2]
        return 3 if name == "test_native" else 2 if name in _TIMED_MODULES else 1 if _late(item) else 0

    items.sort(key=rank)  # stable: each module's tests stay together, in their order
    from tests.native import BUILD_DIR, SOURCE, cmake_available, log_path, start_background

    if config.option.collectonly or os.environ.get("CSM_NATIVE_BUILD") or not cmake_available():
        return
    if not SOURCE.is_dir():  # a copy of the tests without libcsm's sources (.ci/sanitize's): nothing to build
        return
    _background.update(proc=start_background(BUILD_DIR), log=log_path(BUILD_DIR))


def _wait_for_background(config) -> None:
    """Before the first test that needs libcsm: the background build's output, as it comes, to its end."""
    proc = _background.get("proc")
    if proc is None:
        return
    capture = config.pluginmanager.getplugin("capturemanager")
    with capture.global_and_fixture_disabled(), open(_background["log"]) as log:
        sys.stderr.write(f"\nlibcsm's build, beside the tests so far ({_background['log']}):\n")
        while True:
            done = proc.poll() is not None
            sys.stderr.writelines(log)
            sys.stderr.flush()
            if done:
                del _background["proc"]
                return
            time.sleep(0.5)


@pytest.hookimpl(hookwrapper=True, tryfirst=True)
def pytest_runtest_protocol(item, nextitem):
    # Here, outside the test's own protocol, so that the wait is not part of its time under pytest-timeout
    # (in its setup, a first libcsm test failed at 300 s while cargo was still building).
    if "proc" in _background and (
        _needs_libcsm(item) or item.module.__name__.rpartition(".")[2] in _TIMED_MODULES
    ):
        _wait_for_background(item.config)
    yield


def pytest_sessionfinish(session, exitstatus):
    proc = _background.pop("proc", None)
    if proc is not None and proc.poll() is None:  # a session that stopped before its libcsm tests
        try:
            os.killpg(proc.pid, signal.SIGTERM)
        except ProcessLookupError:  # it ended in between
            pass
        proc.wait()
