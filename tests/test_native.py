"""libcsm, the native library, built with CMake as the README says.

It gives the Python Table's bits, refuses crafted plans as Python does, and installs as a CMake and pkg-config
package that C and C++ programs build on.
"""

from __future__ import annotations

import os
import struct
import subprocess
import sys
from hashlib import sha256
from pathlib import Path

import numpy as np
import pytest
from csm.client import TableChecksumError, TableFormatError, open_table, write_table
from hypothesis import HealthCheck, given, settings

from tests.chains import chain_table, chains
from tests.conftest import run_cli
from tests.native import (
    BUILD_DIR,
    KINDS,
    SOURCE,
    build,
    case_text,
    cmake_available,
    parse_outputs,
    python_outputs,
    random_inputs,
)

pytestmark = [
    pytest.mark.skipif(not cmake_available(), reason="needs cmake and a C/C++ compiler"),
    # the first test builds libcsm, and the Zenoh client's first cargo build takes 6 to 7 minutes
    pytest.mark.timeout(1500),
]
DATA = SOURCE.parents[1] / "tests" / "data"


@pytest.fixture(scope="module")
def native(request):
    if os.environ.get("CSM_NATIVE_BUILD"):  # one built already (under the sanitizers, say)
        return Path(os.environ["CSM_NATIVE_BUILD"])
    # what python -m tests.native built, brought up to date; a first build shows its progress, not minutes of
    # silence
    capture = request.config.pluginmanager.getplugin("capturemanager")
    with capture.global_and_fixture_disabled():
        return build(BUILD_DIR, progress=sys.stderr)


def evaluate(native, table_path, cases: list[tuple[str, list[np.ndarray]]]):
    """Run ``csm_eval`` on cases; returns its answer to each (outputs, or an error line)."""
    text = "".join(case_text(kind, inputs) for kind, inputs in cases)
    res = subprocess.run(
        [str(native / "csm_eval"), str(table_path)], input=text, capture_output=True, text=True, timeout=60
    )
    assert res.returncode == 0, res.stderr
    answers, lines = [], res.stdout.splitlines()
    n = open_table(table_path).dof
    for kind, inputs in cases:
        count = 1 if not lines[0] == "ok" else 1 + len(KINDS[kind][1])
        answers.append(parse_outputs("\n".join(lines[:count]), kind, len(inputs[0]), n))
        lines = lines[count:]
    return answers


def assert_same_bits(native, path, seed=0, batches=(1, 3, 17)):
    table = open_table(path)
    rng = np.random.default_rng(seed)
    cases = [(k, random_inputs(table, k, b, rng)) for k in KINDS for b in batches]
    for (kind, inputs), got in zip(cases, evaluate(native, path, cases), strict=True):
        want = python_outputs(table, kind, inputs)
        assert not isinstance(got, str), f"{kind}: {got}"
        for g, w in zip(got, want, strict=True):
            assert g.tobytes() == np.ascontiguousarray(w).tobytes(), f"{kind} B={len(inputs[0])} differs"


def test_ctest_passes(native):
    res = subprocess.run(
        ["ctest", "--test-dir", str(native), "--output-on-failure"], capture_output=True, text=True
    )
    assert res.returncode == 0, res.stdout + res.stderr
    assert "100% tests passed" in res.stdout


def test_puma_every_kind_has_the_python_bits(native, puma_table):
    assert_same_bits(native, puma_table)


@settings(max_examples=4, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(chain=chains(min_joints=2, max_joints=6))
def test_random_chains_have_the_python_bits(native, tmp_path_factory, chain):
    _, path = chain_table(tmp_path_factory, chain)
    assert_same_bits(native, path, batches=(1, 9))


def payload_cases(table) -> list:
    """(payload, gravity, rigid, q, qd, qdd) cases for :func:`payload_torques`: batches of 1 and 11 states,
    each with a payload, a gravity vector, both (rigid), and neither."""
    from csm.tablegen.verify import random_gravity, random_payload, random_states

    rng = np.random.default_rng(3)
    cases = []
    for b in (1, 11):
        q, qd, qdd = random_states(table, b, seed=b)
        for payload, gravity, rigid in (
            (random_payload(rng), None, False),
            (None, random_gravity(rng), False),
            (random_payload(rng), random_gravity(rng), True),
            (None, None, False),
        ):
            cases.append((payload, gravity, rigid, q, qd, qdd))
    return cases


def payload_torques(native, path, cases):
    """``csm_table_payload_torque`` on cases ``(payload or None, gravity or None, rigid, q, qd, qdd)``."""
    text = ""
    for payload, gravity, rigid, q, qd, qdd in cases:
        options = np.concatenate(
            [
                payload.to_vector() if payload is not None else [np.nan] + [0.0] * 9,
                gravity if gravity is not None else [np.nan, 0.0, 0.0],
                [float(rigid)],
            ]
        )
        values = np.concatenate([options, q.ravel(), qd.ravel(), qdd.ravel()])
        text += f"payload_torque {len(q)} " + " ".join(float(x).hex() for x in values) + "\n"
    res = subprocess.run(
        [str(native / "csm_eval"), str(path)], input=text, capture_output=True, text=True, timeout=60
    )
    assert res.returncode == 0, res.stderr
    out, lines = [], res.stdout.splitlines()
    while lines:
        if lines[0] == "ok":
            out.append(np.array([float.fromhex(x) for x in lines[1].split()]))
            lines = lines[2:]
        else:
            out.append(lines.pop(0))
    return out


@settings(max_examples=3, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(chain=chains(min_joints=2, max_joints=5))
def test_payloads_and_gravity_vectors_match_python(native, puma_payload_table, tmp_path_factory, chain):
    _, chain_path = chain_table(tmp_path_factory, chain, payload_link="auto", verify_payloads=2)
    for path in (puma_payload_table, chain_path):
        table = open_table(path)
        cases = payload_cases(table)
        for case, got in zip(cases, payload_torques(native, path, cases), strict=True):
            payload, gravity, rigid, q, qd, qdd = case
            want = table.torque(q, qd, qdd, payload=payload, gravity=gravity, rigid=rigid)
            assert not isinstance(got, str), got
            # The same kernel; Python evaluates only the orientation rows its gravity reaches and combines a
            # gravity vector into G before evaluating, libcsm after: round-off apart.
            np.testing.assert_allclose(got, want.ravel(), rtol=0, atol=1e-12 * (1 + np.abs(want).max()))


def test_native_payload_errors_name_the_condition(native, puma_payload_table, puma_table):
    from csm.client import Payload

    q = np.zeros((1, 6))
    cases = [
        (Payload(1.0), None, False, q, q, q),
        (None, np.array([0.0, 0.0, -9.81]), False, q, q, q),
    ]
    negative = payload_torques(native, puma_payload_table, [(Payload(1.0), None, False, q, q, q)])
    assert not isinstance(negative[0], str)
    bad = Payload(1.0)
    object.__setattr__(bad, "mass", -2.0)  # what a C caller may pass: Python's Payload refuses it
    object.__setattr__(bad, "inertia", np.array([0.0, 0.0, 0.0, 0.0, 0.0, 1.0]))
    got = payload_torques(native, puma_payload_table, [(bad, None, False, q, q, q)])
    assert got == ["error CSM_EINVAL payload mass -2 kg < 0"]
    object.__setattr__(bad, "mass", 2.0)
    got = payload_torques(native, puma_payload_table, [(bad, None, False, q, q, q)])
    assert got == [
        "error CSM_EINVAL payload principal moments 0, 0, 1 break the triangle inequality (0 + 0 < 1); "
        "no rigid body has them"
    ]
    plain = payload_torques(native, puma_table, cases)
    assert plain[0] == (
        "error CSM_EINVAL table of 'puma560' has no payload terms in its plan; rebuild it with tablegen "
        "build --payload-link"
    )
    assert not isinstance(plain[1], str)  # an exact table has a gravity basis: any gravity vector
    old = payload_torques(
        native, DATA / "tiny3.csm", [(None, np.array([0.0, 0.0, -9.81]), False, *np.zeros((3, 1, 2)))]
    )
    assert old == [
        "error CSM_EINVAL table of 'tiny' has no gravity basis in its plan; rebuild it to give a gravity "
        "vector"
    ]


def test_errors_are_the_python_messages(native, tmp_path):
    table = open_table(DATA / "tiny3.csm")
    lo, hi = table.domain[1]
    cases = [("torque", [np.array([[0.3, hi + 0.5]]), np.zeros((1, 2)), np.zeros((1, 2))])]
    cases.append(("gravity", [np.array([[0.1, 0.0], [0.2, lo - 1.0]])]))
    answers = evaluate(native, DATA / "tiny3.csm", cases)
    for (kind, inputs), got in zip(cases, answers, strict=True):
        with pytest.raises(Exception) as e:
            python_outputs(table, kind, inputs)
        assert got == f"error CSM_ERANGE {e.value}"


def test_a_table_file_that_cannot_be_read_is_csm_eio_naming_the_path(native, tmp_path):
    """A missing file, a directory or a FIFO is CSM_EIO, naming the path and why; bad bytes CSM_EFORMAT."""
    fifo = tmp_path / "fifo.csm"
    os.mkfifo(fifo)
    short = tmp_path / "short.csm"
    short.write_bytes(b"csm")
    cases = {
        tmp_path / "missing.csm": "CSM_EIO: {}: cannot open table file: No such file or directory",
        tmp_path: "CSM_EIO: {}: not a regular file, expected a table file",
        fifo: "CSM_EIO: {}: not a regular file, expected a table file",
        short: "CSM_EFORMAT: {}: 3 bytes, too short for a table header",
    }
    for path, want in cases.items():
        res = subprocess.run(
            [str(native / "csm_eval"), str(path)], input="", capture_output=True, text=True, timeout=10
        )
        assert (res.returncode, res.stderr.strip()) == (2, want.format(path))


def test_a_table_without_plan_is_refused_with_the_way_to_add_one(native, tmp_path):
    res = subprocess.run(
        [str(native / "csm_eval"), str(DATA / "tiny.csm")], input="", capture_output=True, text=True
    )
    assert res.returncode == 2 and "no compiled plan" in res.stderr and "tablegen plan" in res.stderr
    out = tmp_path / "tiny.csm"
    res = run_cli("tablegen", "plan", str(DATA / "tiny.csm"), "-o", str(out))
    assert res.returncode == 0 and "format version 1 -> 3" in res.stdout, res.stderr
    assert open_table(out).meta["version"] == 3
    res = subprocess.run(
        [str(native / "test_table"), str(out), str(DATA / "tiny3.expected")], capture_output=True
    )
    assert res.returncode == 0, res.stderr  # the version 1 table, given a plan, has the golden bits


def _resign(blob: bytearray) -> None:
    blob[16:48] = sha256(bytes(blob[48:])).digest()


def _with_plan(path, out, blob: bytes) -> None:
    raw = bytearray(path.read_bytes())
    (n,) = struct.unpack("<Q", raw[:8])
    start = 8 + n
    (size,) = struct.unpack("<Q", raw[start + 8 : start + 16])
    raw[start : start + size] = blob
    out.write_bytes(bytes(raw))


def test_crafted_plans_are_refused_alike_by_python_and_libcsm(native, tmp_path):
    """Mutations of the plan with its sha256 recomputed, as an attacker would: libcsm refuses each one that
    Python's validator (the same C code) refuses, never crashes, and answers what it accepts."""
    path = DATA / "tiny3.csm"
    raw = path.read_bytes()
    (n,) = struct.unpack("<Q", raw[:8])
    (size,) = struct.unpack("<Q", raw[8 + n + 8 : 8 + n + 16])
    plan = raw[8 + n : 8 + n + size]
    rng = np.random.default_rng(7)
    reference, reference_numpy = open_table(path), open_table(path, compiled=False)
    refused = accepted = 0
    for trial in range(120):
        blob = bytearray(plan)
        at = int(rng.integers(48, size))
        if trial % 3 == 0:  # an 8-byte field set to an extreme integer
            at -= at % 8
            blob[at : at + 8] = struct.pack("<q", int(rng.choice([-1, 2**31, 2**62, 7, 0])))
        else:
            blob[at] ^= 1 << int(rng.integers(0, 8))
        _resign(blob)
        if bytes(blob) == plan:  # the extreme value was the value there
            continue
        out = tmp_path / f"crafted{trial}.csm"
        _with_plan(path, out, bytes(blob))
        from csm.client import _compiled

        try:
            _compiled.decode_plan(np.frombuffer(bytes(blob), dtype=np.uint8).copy())
            python_ok = True
        except ValueError:
            python_ok = False
        q = np.zeros((1, 2))
        res = subprocess.run(
            [str(native / "csm_eval"), str(out)],
            input=case_text("torque", [q, q, q]),
            capture_output=True,
            text=True,
        )
        assert res.returncode in (0, 2), f"trial {trial}: exit {res.returncode} {res.stderr}"
        assert (res.returncode == 0) == python_ok, f"trial {trial}: libcsm and Python disagree: {res.stderr}"
        if python_ok:
            accepted += 1
            with pytest.raises(
                TableChecksumError
            ):  # Python still refuses: the file's checksum no longer matches
                open_table(out)
            # With the file's checksum recomputed too, Python compares the plan with the samples: it refuses
            # it, or what it serves is the samples' dynamics to round-off.
            tensors = {g.tensor: np.array(g.values) for g in reference.all_groups}
            tensors["plan"] = np.frombuffer(bytes(blob), dtype=np.uint8)
            write_table(out, {k: v for k, v in reference.meta.items() if k != "checksum"}, tensors)
            try:
                served = open_table(out)
            except TableFormatError:
                continue
            qs = np.random.default_rng(trial).uniform(-0.1, 0.3, (5, 2))
            want = reference_numpy.torque(qs, qs, qs)
            assert np.abs(served.torque(qs, qs, qs) - want).max() <= 1e-9 * max(1.0, np.abs(want).max())
        else:
            refused += 1
            assert "table plan:" in res.stderr
    assert refused > 80, (refused, accepted)


def _elf(path: Path) -> tuple[str, bool]:
    """A shared library's SONAME, and whether it still has its static symbol table (not stripped)."""
    dynamic = subprocess.run(["readelf", "-d", str(path)], capture_output=True, text=True, check=True).stdout
    sections = subprocess.run(["readelf", "-S", str(path)], capture_output=True, text=True, check=True).stdout
    soname = next((line.split("[")[1].rstrip("]") for line in dynamic.splitlines() if "(SONAME)" in line), "")
    return soname, ".symtab" in sections


def test_installed_package_builds_c_and_cpp_programs(native, tmp_path, request):
    """Installed to a prefix, programs built on it through CMake or pkg-config run without LD_LIBRARY_PATH."""
    prefix = tmp_path / "prefix"
    subprocess.run(
        ["cmake", "--install", str(native), "--prefix", str(prefix)], check=True, capture_output=True
    )
    lib = next(p for p in (prefix / "lib", prefix / "lib64") if p.exists())
    for f in ("include/csm.h", "include/csm.hpp"):
        assert (prefix / f).exists()
    assert (lib / "cmake" / "csm" / "csmConfig.cmake").exists() and (lib / "pkgconfig" / "csm.pc").exists()
    # versioned libraries with a SONAME (a program records libcsm.so.0.3, not an unversioned name), stripped
    # in Release; the Zenoh client was 17 MB with no SONAME
    cache = (native / "CMakeCache.txt").read_text()
    version = next(v.split("=")[1] for v in cache.splitlines() if v.startswith("CMAKE_PROJECT_VERSION:"))
    release = "CMAKE_BUILD_TYPE:STRING=Release" in cache
    libraries = ["libcsm"] + (["libcsm_client"] if (native / "client_check").exists() else [])
    for name in libraries:
        major, minor, _ = version.split(".")
        soversion = f"{major}.{minor}" if major == "0" else major
        real = lib / f"{name}.so.{version}"
        assert real.is_file() and not real.is_symlink(), sorted(p.name for p in lib.iterdir())
        assert os.readlink(lib / f"{name}.so.{soversion}") == real.name
        assert (lib / f"{name}.so").resolve() == real.resolve()
        soname, symtab = _elf(real)
        assert soname == f"{name}.so.{soversion}", (name, soname)
        if release:
            assert not symtab, f"{real.name} ({real.stat().st_size} bytes) is not stripped"
    env = {k: v for k, v in os.environ.items() if k != "LD_LIBRARY_PATH"}
    # CMake: find_package(csm)
    build_dir = tmp_path / "examples"
    subprocess.run(
        ["cmake", "-S", str(SOURCE / "examples"), "-B", str(build_dir), f"-DCMAKE_PREFIX_PATH={prefix}"],
        check=True,
        capture_output=True,
    )
    subprocess.run(["cmake", "--build", str(build_dir)], check=True, capture_output=True)
    res = subprocess.run(
        [str(build_dir / "table_eval"), str(DATA / "tiny3.csm"), "0.3", "0.1"],
        capture_output=True,
        text=True,
        env=env,
    )
    assert res.returncode == 0, res.stderr
    tau = open_table(DATA / "tiny3.csm").torque([0.3, 0.1], [0.1, 0.1], [0.2, 0.2])
    assert f"tau = {tau[0]:12.6f}" in res.stdout
    res = subprocess.run(
        [str(build_dir / "table_loop"), str(DATA / "tiny3.csm"), "0.05"], capture_output=True, env=env
    )
    assert res.returncode == 0 and b"ticks at 1 kHz" in res.stdout, res.stderr
    # pkg-config, by hand: its flags carry the run path
    flags = subprocess.run(
        ["pkg-config", "--cflags", "--libs", "csm"],
        capture_output=True,
        text=True,
        env={**env, "PKG_CONFIG_PATH": str(lib / "pkgconfig")},
        check=True,
    ).stdout.split()
    exe = tmp_path / "table_eval_pc"
    subprocess.run(["cc", str(SOURCE / "examples" / "table_eval.c"), "-o", str(exe), *flags], check=True)
    res = subprocess.run([str(exe), str(DATA / "tiny3.csm")], capture_output=True, text=True, env=env)
    assert res.returncode == 0 and "tiny, 2 joints" in res.stdout, res.stderr
    # the Zenoh client, when it was built: the C++ loop against a real server, built both ways
    if (build_dir / "client_loop").exists():
        client_pc = tmp_path / "client_loop_pc"
        source = SOURCE / "examples" / "client_loop.cpp"
        cmd = ["c++", "-std=c++17", str(source), "-o", str(client_pc), *flags, "-lcsm_client"]
        subprocess.run(cmd, check=True)
        served = request.getfixturevalue("served")
        for exe in (build_dir / "client_loop", client_pc):
            res = subprocess.run(
                [str(exe), "tiny", served.endpoint, "0.2"], capture_output=True, text=True, env=env
            )
            assert res.returncode == 0 and "queries at 1 kHz from table sha256:" in res.stdout, res.stderr


# ---- the native Zenoh client ------------------------------------------------------------------------------


def ask(native, robot, endpoint, cases, checksum=None, timeout=60, memory=None):
    """Run ``client_check`` on cases against a server: ``(returncode, first line, answers, stderr)``.

    ``memory`` limits the client's address space [bytes].
    """
    import resource

    if not (native / "client_check").exists():
        pytest.skip("libcsm was built without its Zenoh client (no cargo)")
    text = "".join(case_text(kind, inputs) for kind, inputs in cases)
    args = [str(native / "client_check"), robot, endpoint] + ([checksum] if checksum else [])
    limit = (lambda: resource.setrlimit(resource.RLIMIT_AS, (memory, memory))) if memory else None
    res = subprocess.run(args, input=text, capture_output=True, text=True, timeout=timeout, preexec_fn=limit)
    if res.returncode:
        return res.returncode, "", [], res.stderr
    lines = res.stdout.splitlines()
    head, lines = lines[0], lines[1:]
    n = int(head.split()[1])
    answers = []
    for kind, inputs in cases:
        count = 1 if lines[0] != "ok" else 1 + len(KINDS[kind][1])
        answers.append(parse_outputs("\n".join(lines[:count]), kind, len(inputs[0]), n))
        lines = lines[count:]
    return 0, head, answers, res.stderr


@pytest.fixture(scope="module")
def served(puma_table):
    from tests.conftest import ServerProcess

    server = ServerProcess([puma_table, DATA / "tiny3.csm"]).wait_ready()
    yield server
    server.stop()


def test_client_every_kind_has_the_table_bits_over_zenoh(native, served, puma_table):
    for robot, path in (("puma560", puma_table), ("tiny", DATA / "tiny3.csm")):
        table = open_table(path)
        rng = np.random.default_rng(5)
        cases = [(k, random_inputs(table, k, b, rng)) for k in KINDS for b in (1, 6)]
        rc, head, answers, err = ask(native, robot, served.endpoint, cases)
        assert rc == 0, err
        assert head == f"connected {table.dof} {table.checksum}"
        for (kind, inputs), got in zip(cases, answers, strict=True):
            assert not isinstance(got, str), f"{robot} {kind}: {got}"
            for g, w in zip(got, python_outputs(table, kind, inputs), strict=True):
                assert g.tobytes() == np.ascontiguousarray(w).tobytes(), f"{robot} {kind} differs"


def test_client_errors_are_named(native, served, puma_table):
    table = open_table(DATA / "tiny3.csm")
    bad_q = np.array([[0.0, table.domain[1][1] + 1.0]])
    rc, _, answers, err = ask(native, "tiny", served.endpoint, [("gravity", [bad_q])])
    assert rc == 0, err
    assert answers[0].startswith("error CSM_ESERVER") and "outside table range" in answers[0]
    # a pinned checksum that the server's table does not have
    rc, _, _, err = ask(native, "tiny", served.endpoint, [], checksum="sha256:" + "0" * 64)
    assert rc == 2 and "expected the pinned sha256:000" in err
    rc, head, _, err = ask(native, "tiny", served.endpoint, [], checksum=table.checksum)
    assert rc == 0 and table.checksum in head
    # nobody serves this robot: a timeout that says what it waited for
    rc, _, _, err = ask(native, "ghost", served.endpoint, [])
    assert rc == 2 and "no csm server for csm/ghost/info reachable within 5 s" in err
    rc, _, _, err = ask(native, "bad robot", served.endpoint, [])
    assert rc == 2 and "not one key-expression chunk" in err


def test_client_with_nothing_at_its_endpoint_is_csm_econnect_at_once(native):
    """No server or router listening where a client-mode session connects: the session cannot be opened.

    That is CSM_ECONNECT, at once, naming the endpoint; a reachable Zenoh network without a server for the
    robot is CSM_ETIMEOUT after the timeout (test_client_errors_are_named).
    """
    import time

    from tests.conftest import free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    start = time.monotonic()
    rc, _, _, err = ask(native, "tiny", endpoint, [])
    assert time.monotonic() - start < 4.0  # the 5 s timeout is not waited for
    assert rc == 2
    want = f"CSM_ECONNECT: cannot open Zenoh session: Unable to connect to any of [Single({endpoint})]!"
    assert err.strip() == want  # and no path of the machine that built the library


def test_client_connects_with_a_zenoh_configuration_file(native, served, tmp_path):
    """The configuration says where and how (mode, endpoints, scouting): what TLS and access control need."""
    import json

    conf = tmp_path / "zenoh.json5"
    conf.write_text(
        json.dumps(
            {
                "mode": "client",
                "connect": {"endpoints": [served.endpoint]},
                "scouting": {"multicast": {"enabled": False}},
            }
        )
    )
    q = np.array([[0.1, 0.2]])
    rc, _, answers, err = ask(native, "tiny", f"config:{conf}", [("gravity", [q])])
    assert rc == 0, err
    want = open_table(DATA / "tiny3.csm").gravity(q)
    assert answers[0][0].tobytes() == want.tobytes()
    conf.write_text(
        "{mode: 'router', connect: {endpoints: ['tcp/127.0.0.1:1']}, scouting: {multicast: {enabled: false}}}"
    )
    rc, _, _, err = ask(native, "tiny", f"config:{conf}", [])
    assert rc == 2 and err.strip()  # a router-mode client and nothing to reach: refused with a reason
    conf.write_text("{not json")
    rc, _, _, err = ask(native, "tiny", f"config:{conf}", [])
    assert rc == 2 and "Zenoh configuration" in err


def test_client_refuses_crafted_replies_without_reserving_their_counts(native, tmp_path):
    """A fake server answers torque queries with crafted bytes; zenoh-ext's decoders would reserve count x 8
    bytes first (1 GB for the first one). The client refuses each, within an address space of 1 GB."""
    import json

    import zenoh

    from tests.conftest import free_port

    port = free_port()
    conf = zenoh.Config.from_json5(
        json.dumps(
            {
                "mode": "peer",
                "listen": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
                "scouting": {"multicast": {"enabled": False}},
            }
        )
    )
    crafted = [
        bytes([0x00, 0x80, 0x80, 0x80, 0x40]),  # no checksum, then a count of 2^27 doubles and no data
        bytes([0x47]) + b"x" * 3,  # a checksum cut short
        bytes([0x01, 0x63, 0xFF, 0xFF, 0xFF, 0xFF, 0x0F]),  # 2^32 - 1 doubles, none there
        bytes([0x01, 0x63, 0x01]) + b"\0" * 8,  # one double where two are due
        bytes([0x01, 0x63, 0x02]) + b"\0" * 17,  # two doubles and a byte too many
        bytes([0x01, 0x63, 0x02]) + b"\0" * (1 << 24),  # 16 MiB for 16 bytes: refused by its size, uncopied
    ]
    answers = iter(crafted)

    def reply(query):
        with query:
            if str(query.key_expr).endswith("/info"):
                query.reply(query.key_expr, json.dumps({"dof": 2, "checksum": "sha256:" + "c" * 64}))
            else:
                query.reply(query.key_expr, next(answers))

    with zenoh.open(conf) as session:
        queryable = session.declare_queryable("csm/evil/**", reply)
        q = np.zeros((1, 2))
        endpoint = f"tcp/127.0.0.1:{port}"
        cases = [("torque", [q, q, q])] * len(crafted)
        rc, _, got, err = ask(native, "evil", endpoint, cases, memory=1 << 30)
        queryable.undeclare()
    assert rc == 0, err
    for g in got:
        assert isinstance(g, str) and g.startswith("error CSM_ESERVER"), g
    assert "only 0 bytes follow" in got[0] and "expected 2" in got[3] and "unexpected bytes" in got[4]
    assert "is 16777219 bytes, more than the 98 an answer to this query can take" in got[5], got[5]


# ---- the native client: which table answers, and faulty servers --------------------------------------------


@pytest.fixture(scope="module")
def rigid_puma(tmp_path_factory):
    """The PUMA under its own name, built without its drive file: another table for the same robot."""
    from csm.tablegen import build_table, load_urdf

    from tests.conftest import PUMA_URDF

    out = tmp_path_factory.mktemp("other") / "puma560_rigid.csm"
    build_table(load_urdf(PUMA_URDF, drives=None, allow_nonphysical=True), out, workers=1, verify_samples=10)
    return out


class NativeSession:
    """``client_check`` kept open: one case at a time, each answer read before the next is sent."""

    def __init__(self, native, robot, endpoint, checksum="", timeout=5.0):
        if not (native / "client_check").exists():
            pytest.skip("libcsm was built without its Zenoh client (no cargo)")
        args = [str(native / "client_check"), robot, endpoint, checksum, str(timeout)]
        self.proc = subprocess.Popen(
            args, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE
        )
        self._buf = b""
        self.head = self._line()

    def _line(self, timeout: float = 60.0) -> str:
        import select
        import time

        deadline = time.monotonic() + timeout
        fd = self.proc.stdout.fileno()
        while b"\n" not in self._buf:
            ready, _, _ = select.select([fd], [], [], max(0.0, deadline - time.monotonic()))
            assert ready, "client_check gave no answer"
            chunk = os.read(fd, 1 << 16)
            if not chunk:
                return ""
            self._buf += chunk
        line, self._buf = self._buf.split(b"\n", 1)
        return line.decode()

    def call(self, kind: str, inputs: list[np.ndarray]):
        """One case: its outputs, or the error line."""
        self.proc.stdin.write(case_text(kind, inputs).encode())
        self.proc.stdin.flush()
        lines = [self._line()]
        if lines[0] == "ok":
            lines += [self._line() for _ in KINDS[kind][1]]
        return parse_outputs("\n".join(lines), kind, len(inputs[0]), int(self.head.split()[1]))

    def checksum(self) -> str:
        self.proc.stdin.write(b"checksum 0\n")
        self.proc.stdin.flush()
        line = self._line()
        assert line.startswith("checksum "), line
        return line.split()[1]

    def close(self) -> str:
        """Stop it; its stderr."""
        self.proc.stdin.close()
        try:
            self.proc.wait(30)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
                self.proc.wait()
        err = self.proc.stderr.read().decode()
        self.proc.stdout.close()
        self.proc.stderr.close()
        return err


def behind_router(router, *tables):
    from tests.conftest import ServerProcess

    return [
        ServerProcess([t], extra=["--mode", "client", "--connect", router.endpoint]).wait_ready()
        for t in tables
    ]


def test_client_refuses_two_tables_unless_pinned_and_takes_only_the_pinned_ones(
    native, puma_table, rigid_puma
):
    """Two servers of puma560 with different tables behind one router: the unpinned native client refuses
    (CSM_EAMBIGUOUS) naming both, and a client pinned to either gets that table's bits on every call,
    whichever server answers first."""
    from tests.conftest import RouterProcess

    ours, theirs = open_table(puma_table), open_table(rigid_puma)
    assert ours.checksum != theirs.checksum
    router = RouterProcess()
    servers = behind_router(router, puma_table, rigid_puma)
    try:
        rc, _, _, err = ask(native, "puma560", router.endpoint, [])
        assert rc == 2 and err.startswith('CSM_EAMBIGUOUS: robot "puma560" is served with 2 tables'), err
        assert ours.checksum in err and theirs.checksum in err and "pin one" in err
        rng = np.random.default_rng(11)
        calls = mixed = 0
        for table in (ours, theirs, ours):  # a second open of the first: a fresh race for the info query
            cases = [
                (k, random_inputs(table, k, 1, rng))
                for k in ("torque", "gravity", "terms")
                for _ in range(10)
            ]
            rc, head, answers, err = ask(native, "puma560", router.endpoint, cases, checksum=table.checksum)
            assert rc == 0, err
            assert head == f"connected 6 {table.checksum}"
            for (kind, inputs), got in zip(cases, answers, strict=True):
                assert not isinstance(got, str), f"{kind}: {got}"
                calls += 1
                want = python_outputs(table, kind, inputs)
                mixed += any(
                    g.tobytes() != np.ascontiguousarray(w).tobytes() for g, w in zip(got, want, strict=True)
                )
        assert (mixed, calls) == (0, 90)
        # the other server stops: its token goes, and the unpinned client opens and answers from the one left
        servers[1].stop()
        for _ in range(100):
            rc, head, answers, err = ask(
                native, "puma560", router.endpoint, [("torque", [np.zeros((1, 6))] * 3)]
            )
            if rc == 0:
                break
        assert rc == 0 and head == f"connected 6 {ours.checksum}", err
    finally:
        for s in servers:
            s.stop()
        router.stop()


def test_client_never_takes_a_reloaded_table_as_the_one_it_reports(
    native, server_factory, puma_table, rigid_puma, tmp_path
):
    """A SIGHUP onto another table: the unpinned native client refuses the first reply from it
    (CSM_ECHECKSUM, naming both), then reports the new table and takes its replies; a pinned one refuses
    every reply from it."""
    import signal
    import time

    served = tmp_path / "puma560.csm"
    served.write_bytes(puma_table.read_bytes())
    old, new = open_table(puma_table), open_table(rigid_puma)
    server = server_factory([served])
    follower = NativeSession(native, "puma560", server.endpoint)
    pinned = NativeSession(native, "puma560", server.endpoint, checksum=old.checksum)
    try:
        assert follower.head == pinned.head == f"connected 6 {old.checksum}"
        rng = np.random.default_rng(3)
        q, qd, qdd = rng.uniform(-1, 1, (3, 1, 6))
        for c in (follower, pinned):
            assert c.call("torque", [q, qd, qdd])[0].tobytes() == old.torque(q, qd, qdd).tobytes()
        served.write_bytes(rigid_puma.read_bytes())
        server.proc.send_signal(signal.SIGHUP)
        deadline = time.monotonic() + 20
        while f"-> {new.checksum}" not in "".join(server.stderr):
            assert time.monotonic() < deadline, "".join(server.stderr)
            time.sleep(0.05)
        # Replies from the new table before the server's new token arrives are refused as no token's table;
        # the first once it has is refused as a reload, and the client follows it.
        refused = []
        while len(refused) < 10:
            got = follower.call("torque", [q, qd, qdd])
            if not isinstance(got, str):
                break
            assert got.startswith("error CSM_ECHECKSUM") and f"answered from table {new.checksum}" in got, got
            refused.append(got)
        assert 1 <= len(refused) <= 3, refused
        assert f"answered from table {new.checksum}, not {old.checksum} (a reload" in refused[-1]
        assert got[0].tobytes() == new.torque(q, qd, qdd).tobytes()
        assert follower.checksum() == new.checksum
        for _ in range(5):
            got = follower.call("torque", [q, qd, qdd])
            assert not isinstance(got, str), got
            assert got[0].tobytes() == new.torque(q, qd, qdd).tobytes()
        print(f"reload: {len(refused)} replies refused, then the new table's")
        for _ in range(3):
            got = pinned.call("gravity", [q])
            assert isinstance(got, str) and got.startswith("error CSM_ECHECKSUM"), got
            assert f"answered from table {new.checksum}, expected the pinned {old.checksum}" in got
        assert pinned.checksum() == old.checksum
    finally:
        follower.close()
        pinned.close()


class FakeServer:
    """A bare Zenoh peer answering ``csm/<robot>/**`` with ``answer(kind, query)`` (on Zenoh's thread)."""

    def __init__(self, robot, answer):
        import json

        import zenoh

        from tests.conftest import free_port

        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        conf = zenoh.Config.from_json5(
            json.dumps(
                {
                    "mode": "peer",
                    "listen": {"endpoints": [self.endpoint]},
                    "scouting": {"multicast": {"enabled": False}},
                }
            )
        )
        self.session = zenoh.open(conf)
        self.queryable = self.session.declare_queryable(
            f"csm/{robot}/**", lambda query: answer(str(query.key_expr).rsplit("/", 1)[1], query)
        )

    def close(self):
        self.queryable.undeclare()
        self.session.close()


FAKE_CHECKSUM = "sha256:" + "ab" * 32


def answer_info(kind, query) -> bool:
    """Answer an info query as a 2-joint server would; whether it was one."""
    import json

    if kind != "info":
        return False
    with query:
        query.reply(query.key_expr, json.dumps({"dof": 2, "checksum": FAKE_CHECKSUM}))
    return True


def test_client_refuses_nan_and_infinity_from_a_faulty_server(native):
    """A server answering NaN, infinity or -infinity, in tau or in a terms reply's drives: CSM_ESERVER naming
    the value, and the output untouched; a finite reply then goes through."""
    from csm.client import wire

    head = wire.encode_string(FAKE_CHECKSUM)
    replies = iter(
        [wire.encode_floats(np.array(v)) for v in ([1.0, np.nan], [np.inf, 0.0], [0.0, -np.inf], [1.5, -2.5])]
        + [
            wire.encode_floats(np.zeros(2))
            + wire.encode_floats(np.zeros(4))
            + wire.encode_floats(np.zeros(8))
            + wire.encode_floats(np.array([0.0] * 7 + [np.inf]))
        ]
    )

    def answer(kind, query):
        if not answer_info(kind, query):
            with query:
                query.reply(query.key_expr, head + next(replies))

    fake = FakeServer("faulty", answer)
    try:
        z = np.zeros((1, 2))
        cases = [("torque", [z, z, z])] * 4 + [("terms", [z])]
        rc, _, got, err = ask(native, "faulty", fake.endpoint, cases)
    finally:
        fake.close()
    assert rc == 0, err
    for g, where, value in zip(
        got, ("tau[0][1]", "tau[0][0]", "tau[0][1]"), ("NaN", "inf", "-inf"), strict=False
    ):
        assert isinstance(g, str) and g.startswith("error CSM_ESERVER torque reply from csm/faulty"), g
        assert f"non-finite value: {where} is {value}" in g
    assert got[3][0].tolist() == [[1.5, -2.5]]
    assert isinstance(got[4], str) and "non-finite value: drives[7] is inf" in got[4], got[4]


def test_client_reports_a_silent_or_slow_server_as_a_timeout(native):
    """A server that never answers, and one that answers after twice the timeout: CSM_ETIMEOUT, not
    CSM_ESERVER; the late reply is never taken for the next query's."""
    import threading
    import time

    from csm.client import wire

    held = []  # queries never answered: held, so that Zenoh does not finalize them
    gravity = iter([(1.0, [7.0, 7.0]), (0.0, [1.0, 2.0])])  # (delay [s], values)

    def answer(kind, query):
        if answer_info(kind, query):
            return
        if kind == "torque":
            held.append(query)
            return
        delay, values = next(gravity)

        def later():
            time.sleep(delay)
            with query:
                query.reply(
                    query.key_expr, wire.encode_string(FAKE_CHECKSUM) + wire.encode_floats(np.array(values))
                )

        threading.Thread(target=later, daemon=True).start()

    fake = FakeServer("slow", answer)
    try:
        z = np.zeros((1, 2))
        session = NativeSession(native, "slow", fake.endpoint, timeout=0.5)
        assert session.head == f"connected 2 {FAKE_CHECKSUM}", session.close()
        t0 = time.monotonic()
        silent = session.call("torque", [z, z, z])
        waited = time.monotonic() - t0
        slow = session.call("gravity", [z])
        time.sleep(1.0)  # the slow reply arrives, late
        fast = session.call("gravity", [z])
        session.close()
    finally:
        fake.close()
        held.clear()
    assert silent == "error CSM_ETIMEOUT no reply for csm/slow/torque within 0.5 s (Zenoh: Timeout)", silent
    print(f"silent server: CSM_ETIMEOUT after {waited:.3f} s (timeout 0.5 s)")
    assert 0.45 < waited < 3.0, waited
    assert slow.startswith("error CSM_ETIMEOUT no reply for csm/slow/gravity within 0.5 s"), slow
    assert fast[0].tolist() == [[1.0, 2.0]]


def test_client_ignores_malformed_tokens_and_names_a_rogue_table(native, puma_table):
    """Tokens with garbage fields are ignored; one well-formed token of another table with no server behind
    it makes the unpinned client refuse (it cannot tell), naming it, while a pinned client works; a thousand
    of them keep the pinned client usable. (Beyond that the router itself slows: a fresh session behind it
    saw its routes after 0.13 s with 500 tokens, 1.0 s with 2,000 and 9.1 s with 5,000, whatever the
    client.)"""
    import time

    import zenoh

    from tests.conftest import RouterProcess, zenoh_peer_config

    table = open_table(puma_table)
    digest = "cd" * 32
    router = RouterProcess()
    (server,) = behind_router(router, puma_table)
    conf = zenoh_peer_config(router.endpoint)
    conf.insert_json5("mode", '"client"')
    rogue = zenoh.open(conf)
    tokens = []
    try:
        for key in (
            f"csm/live/puma560/\u00b2/{digest}/0123abcd/rogue-1",  # a digit to Python's isdigit()
            f"csm/live/puma560/{'9' * 5000}/{digest}/0123abcd/rogue-1",
            f"csm/live/puma560/6/{digest.upper()}/0123abcd/rogue-1",
            f"csm/live/puma560/6/{digest}/not-a-zid/rogue-1",
            f"csm/live/puma560/6/{digest}/0123abcd/rogue\u202e-1",
            f"csm/live/puma560/6/{digest}/0123abcd/rogue\n-1",
            f"csm/live/puma560/6/{digest}/0123abcd/rogue-1/extra",
            f"csm/live/puma560/6/{digest}/0123abcd",
        ):
            tokens.append(rogue.liveliness().declare_token(key))
        time.sleep(0.3)
        q = np.full((1, 6), 0.3)
        rc, _, answers, err = ask(native, "puma560", router.endpoint, [("torque", [q, q, q])])
        assert rc == 0, err
        assert answers[0][0].tobytes() == table.torque(q, q, q).tobytes()
        tokens.append(rogue.liveliness().declare_token(f"csm/live/puma560/6/{digest}/0123abcd/rogue-1"))
        time.sleep(0.3)
        rc, _, _, err = ask(native, "puma560", router.endpoint, [])
        assert rc == 2 and "CSM_EAMBIGUOUS" in err and "served with 2 tables" in err, err
        assert f"sha256:{digest} (server 0123abcd on rogue-1)" in err
        for i in range(1000):
            tokens.append(rogue.liveliness().declare_token(f"csm/live/puma560/6/{digest}/{i:x}/rogue-{i}"))
        time.sleep(1.0)
        t0 = time.monotonic()
        rc, _, answers, err = ask(
            native, "puma560", router.endpoint, [("torque", [q, q, q])], checksum=table.checksum
        )
        took = time.monotonic() - t0
        assert rc == 0, err
        assert answers[0][0].tobytes() == table.torque(q, q, q).tobytes()
        print(f"pinned client with 1,009 rogue tokens: opened and answered in {took:.2f} s")
        assert took < 10, took
        rc, _, _, err = ask(native, "puma560", router.endpoint, [])
        assert rc == 2 and "998 more)" in err and len(err) < 1000, err
    finally:
        for t in tokens:
            t.undeclare()
        rogue.close()
        server.stop()
        router.stop()


def test_pinned_client_passes_over_a_rogue_queryable_without_a_token(native, puma_table):
    """A queryable that answers puma560's queries from another table and declares no token, and is the
    nearest: the pinned client takes only its own table's replies (asking every server when the rogue
    answers); so does the unpinned one, since the servers' tokens name one table (it used to open on the
    rogue's table and take its values). A rogue that refuses every query as a csm server would is passed
    over the same way."""
    import json

    import zenoh
    from csm.client import wire

    from tests.conftest import RouterProcess, zenoh_peer_config

    table = open_table(puma_table)
    other = "sha256:" + "ef" * 32
    asked = []
    refuse = []  # set: the rogue refuses, as a csm server refuses a query

    def answer(query):
        asked.append(1)
        with query:
            if refuse:
                query.reply_err(b"csm puma560/torque: joint 'joint_1' q=0.1 outside table range [5, 6]")
            elif str(query.key_expr).endswith("/info"):
                query.reply(query.key_expr, json.dumps({"dof": 6, "checksum": other}))
            else:
                query.reply(query.key_expr, wire.encode_string(other) + wire.encode_floats(np.full(6, 1e3)))

    router = RouterProcess()
    conf = zenoh_peer_config(router.endpoint)
    conf.insert_json5("mode", '"client"')
    rogue = zenoh.open(conf)
    queryable = rogue.declare_queryable("csm/puma560/**", answer, complete=True)
    (server,) = behind_router(router, puma_table)
    try:
        rng = np.random.default_rng(8)
        cases = [("torque", random_inputs(table, "torque", 1, rng)) for _ in range(20)]
        for refusing in (False, True):
            if refusing:
                refuse.append(1)
            rc, _, answers, err = ask(native, "puma560", router.endpoint, cases, checksum=table.checksum)
            assert rc == 0, err
            for (_, inputs), got in zip(cases, answers, strict=True):
                assert not isinstance(got, str), got
                assert got[0].tobytes() == table.torque(*inputs).tobytes()
            # unpinned: the tokens name one table, so the rogue's is refused and every reply is the server's
            rc, head, answers, err = ask(native, "puma560", router.endpoint, cases)
            assert rc == 0 and head == f"connected 6 {table.checksum}", err
            for (_, inputs), got in zip(cases, answers, strict=True):
                assert not isinstance(got, str), got
                assert got[0].tobytes() == table.torque(*inputs).tobytes()
        print(f"rogue queryable asked {len(asked)} times")
    finally:
        queryable.undeclare()
        rogue.close()
        server.stop()
        router.stop()


def test_client_refuses_a_timeout_or_checksum_it_cannot_use(native, served):
    """A timeout of 1e30 s used to abort the process (Rust's Duration panics across the C ABI); NaN, 0 and
    negative ones, and a pinned checksum that is not sha256:<64 hex>, are CSM_EINVAL too, naming the value."""
    if not (native / "client_check").exists():
        pytest.skip("libcsm was built without its Zenoh client (no cargo)")
    table = open_table(DATA / "tiny3.csm")
    for checksum, timeout, want in (
        ("", "1e30", "CSM_EINVAL: timeout 1000000000000000000000000000000 s, expected a positive number"),
        ("", "nan", "CSM_EINVAL: timeout NaN s"),
        ("", "0", "CSM_EINVAL: timeout 0 s"),
        ("", "-1", "CSM_EINVAL: timeout -1 s"),
        (
            "d0bf87",
            "1",
            'CSM_EINVAL: checksum "d0bf87", expected sha256: and 64 lowercase hexadecimal digits',
        ),
        (table.checksum.upper(), "1", "CSM_EINVAL: checksum"),
        (table.checksum + "\u202e", "1", "CSM_EINVAL: checksum"),
    ):
        res = subprocess.run(
            [str(native / "client_check"), "tiny", served.endpoint, checksum, timeout],
            input="",
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert res.returncode == 2 and res.stderr.startswith(want), (timeout, res.returncode, res.stderr)
    assert "\u202e" not in res.stderr and "\\u{202e}" in res.stderr
    res = subprocess.run(
        [str(native / "client_check"), "tiny", served.endpoint, table.checksum, "86400"],
        input="checksum 0\n",
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert res.returncode == 0 and res.stdout.splitlines()[1] == f"checksum {table.checksum}", res.stderr


def _reference_torque(body: bytes, checksum: str, n: int):
    """What a reply to a one-state torque query must be for the client to take it: its values, or None."""
    from csm.client import wire

    try:
        got, pos = wire.decode_string(memoryview(body), 0)
        values, end = wire.decode_floats(memoryview(body), pos)
    except Exception:  # any malformed reply: the client must refuse it
        return None
    if got != checksum or end != len(body) or values.size != n or not np.isfinite(values).all():
        return None
    return values


def test_client_takes_a_mutated_reply_only_when_it_is_valid(native):
    """2,000 mutants of a valid torque reply (flipped, cut, grown and spliced bytes, counts, NaN, another
    table's checksum) from a server that picks the mutant by the query's q[0]: the pinned client takes a reply
    exactly when a reference decoder finds it valid, with its exact values, and refuses every other one by
    name; it never crashes, within an address space of 1 GB."""
    from csm.client import wire

    rng = np.random.default_rng(20)
    good = wire.encode_string(FAKE_CHECKSUM) + wire.encode_floats(np.array([1.25, -3.5]))
    other = wire.encode_string("sha256:" + "12" * 32) + wire.encode_floats(np.array([1.25, -3.5]))
    mutants = []
    for i in range(2000):
        b = bytearray(good if i % 10 else other)
        for _ in range(int(rng.integers(0, 4))):
            op = int(rng.integers(0, 6))
            if op == 0 and b:  # flip a byte
                b[int(rng.integers(0, len(b)))] ^= 1 << int(rng.integers(0, 8))
            elif op == 1:  # cut
                del b[int(rng.integers(0, len(b) + 1)) :]
            elif op == 2:  # grow
                b += rng.bytes(int(rng.integers(1, 20)))
            elif op == 3:  # a count of anything, where the values' count is
                b[len(b) - 17 : len(b) - 16] = wire._leb128(int(rng.choice([0, 1, 3, 2**28, 2**62])))
            elif op == 4 and len(b) >= 8:  # a NaN or infinity among the values
                at = len(b) - 8 * int(rng.integers(1, 3))
                b[at : at + 8] = np.array([rng.choice([np.nan, np.inf, -np.inf])]).tobytes()
            elif op == 5:  # splice in bytes
                at = int(rng.integers(0, len(b) + 1))
                b[at:at] = rng.bytes(int(rng.integers(1, 5)))
        mutants.append(bytes(b))

    def answer(kind, query):
        if answer_info(kind, query):
            return
        q0 = np.frombuffer(query.payload.to_bytes()[1:9], "<f8")[0]
        with query:
            query.reply(query.key_expr, mutants[int(q0)])

    fake = FakeServer("fuzzed", answer)
    try:
        cases = [
            ("torque", [np.array([[float(i), 0.0]]), np.zeros((1, 2)), np.zeros((1, 2))]) for i in range(2000)
        ]
        rc, _, got, err = ask(native, "fuzzed", fake.endpoint, cases, checksum=FAKE_CHECKSUM, memory=1 << 30)
    finally:
        fake.close()
    assert rc == 0, err
    taken = refused = 0
    for body, g in zip(mutants, got, strict=True):
        want = _reference_torque(body, FAKE_CHECKSUM, 2)
        if want is None:
            assert isinstance(g, str) and g.split()[1] in ("CSM_ESERVER", "CSM_ECHECKSUM"), (body.hex(), g)
            refused += 1
        else:
            assert not isinstance(g, str), (body.hex(), g)
            assert g[0].tobytes() == want.reshape(1, 2).tobytes()
            taken += 1
    print(f"mutated replies: {taken} taken (valid), {refused} refused")
    assert taken > 100 and refused > 1000


# ---- the native client's deadline: a local libcsm table answers what the server does not in time ----------


def _deadline_libs(native):
    """libcsm (global: its symbols are the process's) and libcsm_client, with the calls' signatures."""
    import ctypes as C

    csm = C.CDLL(str(native / "libcsm.so"), mode=C.RTLD_GLOBAL)
    cargo = Path(os.environ.get("CSM_CARGO_DIR", native / "cargo")) / "release" / "libcsm_client.so"
    if not cargo.exists():
        pytest.skip("libcsm was built without its Zenoh client (no cargo)")
    cl = C.CDLL(str(cargo))
    P, D = C.c_void_p, C.POINTER(C.c_double)
    csm.csm_table_open.restype = P
    csm.csm_table_open.argtypes = [C.c_char_p, C.c_char_p, C.c_size_t]
    csm.csm_table_checksum.restype = C.c_char_p
    csm.csm_table_checksum.argtypes = [P]
    csm.csm_table_dof.argtypes = [P]
    csm.csm_table_close.argtypes = [P]
    cl.csm_client_connect.argtypes = [
        C.c_char_p,
        C.c_char_p,
        P,
        P,
        P,
        C.c_double,
        C.POINTER(P),
        C.c_char_p,
        C.c_size_t,
    ]
    cl.csm_client_set_local.argtypes = [P, C.c_double, P, C.c_char_p, C.c_int, P, P, C.c_char_p, C.c_size_t]
    cl.csm_client_torque.argtypes = [P, C.c_size_t, D, D, D, D, C.c_char_p, C.c_size_t]
    cl.csm_client_answers.argtypes = [P, C.POINTER(C.c_ulonglong)]
    cl.csm_client_last_local.argtypes = [P]
    cl.csm_client_close.argtypes = [P]
    return csm, cl


def test_native_deadline_answers_from_libcsm_through_a_stalled_server(native, puma_table):
    import ctypes as C
    import signal
    import time

    from tests.conftest import ServerProcess

    csm, cl = _deadline_libs(native)
    err = C.create_string_buffer(512)
    table = open_table(puma_table)
    t = csm.csm_table_open(str(puma_table).encode(), err, 512)
    other = csm.csm_table_open(str(DATA / "tiny3.csm").encode(), err, 512)
    assert t and other, err.value
    assert csm.csm_table_checksum(t).decode() == table.checksum  # the header's, as servers name the table
    server = ServerProcess([puma_table]).wait_ready()
    c = C.c_void_p()
    try:
        rc = cl.csm_client_connect(
            b"puma560", server.endpoint.encode(), None, None, None, 2.0, C.byref(c), err, 512
        )
        assert rc == 0, err.value

        def set_local(deadline, tab, torque=csm.csm_table_torque):
            fn = C.cast(torque, C.c_void_p)
            rigid = C.cast(csm.csm_table_rigid_torque, C.c_void_p)
            checksum = csm.csm_table_checksum(tab) if tab else None
            dof = csm.csm_table_dof(tab) if tab else 0
            return cl.csm_client_set_local(c, deadline, tab, checksum, dof, fn, rigid, err, 512)

        # refused: another table (naming both), a deadline beyond the timeout, no table, no call
        assert set_local(1e-3, other) == 10  # CSM_ECHECKSUM
        message = err.value.decode()
        assert table.checksum in message and open_table(DATA / "tiny3.csm").checksum in message, message
        assert set_local(3.0, t) == 1 and "at most the client's timeout, 2 s" in err.value.decode()
        assert set_local(1e-3, None) == 1 and "the table is NULL" in err.value.decode()
        assert set_local(float("nan"), t) == 1
        assert set_local(0.8e-3, t, torque=None) == 1 and "the torque calls are NULL" in err.value.decode()
        assert set_local(0.8e-3, t) == 0, err.value

        n, ticks = 6, 3000  # 1 s served, 1 s stalled (SIGSTOP), 1 s after SIGCONT
        center = np.array([0.0, 0.8, -2.5, 0.0, 0.8, 0.0])
        taus, local = np.empty((ticks, n)), np.empty(ticks, dtype=int)
        states = []
        D = C.POINTER(C.c_double)
        due = time.perf_counter()
        for k in range(ticks):
            if k == 1000:
                os.kill(server.proc.pid, signal.SIGSTOP)
            elif k == 2000:
                os.kill(server.proc.pid, signal.SIGCONT)
            ph = 2 * np.pi * 0.5 * k * 1e-3 + np.arange(n)
            q, qd, qdd = center + 0.4 * np.sin(ph), 0.4 * np.pi * np.cos(ph), np.full(n, 0.3)
            tau = np.empty(n)
            rc = cl.csm_client_torque(c, 1, *(a.ctypes.data_as(D) for a in (q, qd, qdd, tau)), err, 512)
            assert rc == 0, (k, err.value)
            taus[k], local[k] = tau, cl.csm_client_last_local(c)
            states.append((q, qd, qdd))
            due += 1e-3
            if (delay := due - time.perf_counter()) > 0:
                time.sleep(delay)
        counts = (C.c_ulonglong * 4)()
        assert cl.csm_client_answers(c, counts) == 0
        server_n, local_n, late, missing = list(counts)
    finally:
        if c:
            cl.csm_client_close(c)
        csm.csm_table_close(t)
        csm.csm_table_close(other)
        server.kill()
    assert server_n + local_n == ticks and local_n == late + missing
    assert np.all(local[1001:2000] == 1), (local[1001:2000] != 1).sum()  # the stall: libcsm answered
    # before and after it the server answered most ticks (a loaded 2-core machine misses 0.8 ms now and then)
    assert (local[:1000] == 0).mean() > 0.25 and (local[-500:] == 0).mean() > 0.25
    # the same bits whoever answered: the server's table and libcsm's are one table
    q, qd, qdd = (np.array(a) for a in zip(*states, strict=True))
    np.testing.assert_array_equal(taus.view(np.uint64), table.torque(q, qd, qdd).view(np.uint64))


def test_the_cpp_controller_on_mujoco_tracks_as_the_python_one(native, tmp_path):
    # The C++ twin of bench.closed_loop: the same MuJoCo model (saved by Python, run by MuJoCo's C library
    # from the mujoco wheel), the same reference and gains, torques from the server or, past the deadline,
    # libcsm.
    mujoco = pytest.importorskip("mujoco")
    from csm.client import Client

    from bench.closed_loop import CoulombFriction, build, cpp_controller, run_loop
    from tests.conftest import ServerProcess

    cargo = Path(os.environ.get("CSM_CARGO_DIR", native / "cargo")) / "release"
    if not (cargo / "libcsm_client.so").exists():
        pytest.skip("libcsm was built without its Zenoh client (no cargo)")
    mj = Path(mujoco.__file__).parent
    lib = sorted(mj.glob("libmujoco.so*"))[0]
    exe = tmp_path / "closed_loop"
    source = SOURCE / "examples" / "closed_loop.cpp"
    includes = [f"-I{SOURCE / 'include'}", f"-I{mj / 'include'}"]
    libs = [f"-L{native}", "-lcsm", str(cargo / "libcsm_client.so"), str(lib)]
    libs.append(f"-Wl,-rpath,{native}:{cargo}:{mj}")
    subprocess.run(["c++", "-std=c++17", "-O2", str(source), "-o", str(exe), *includes, *libs], check=True)
    setup = build("ur5", tmp_path, verify_samples=20)
    server = ServerProcess([setup.table_path]).wait_ready()
    try:
        with CoulombFriction(setup.table.drives):
            with Client(setup.table.robot, server.endpoint, multicast_scouting=False, timeout=5) as c:
                python = run_loop(setup.model, setup.ref, 2000, c.torque, name="csm").summary()
        cpp = cpp_controller(exe, setup, server.endpoint, 2.0, tmp_path, deadline=0.8e-3)
    finally:
        server.kill()
    assert cpp["n"] == 2000
    a = cpp["answers"]
    assert a["server"] + a["local"] == 2020 and a["local"] == a["late"] + a["missing"], a  # 20 to warm up
    # whoever answered, the same torques to the bit, so the same run: the worst error is the Python run's
    # exactly (the RMS differs only by the order of its sum)
    assert cpp["max_rad"] == python["max_rad"], (cpp, python)
    assert abs(cpp["rms_rad"] - python["rms_rad"]) <= 1e-13 * python["rms_rad"], (cpp, python)
    assert python["max_rad"] < 1e-3


def _libcsm_torques(native, path, env: dict, q, qd, qdd):
    """csm_eval's evaluator line and its torque, rigid torque, and the error of an overflowing state."""
    huge = qd.copy()
    huge[1] = 1e200
    cases = [("torque", [q, qd, qdd]), ("rigid_torque", [q, qd, qdd]), ("torque", [q, huge, qdd])]
    res = subprocess.run(
        [str(native / "csm_eval"), str(path)],
        input="".join(case_text(k, i) for k, i in cases),
        capture_output=True,
        text=True,
        timeout=60,
        env={**os.environ, **env},
    )
    assert res.returncode == 0, res.stderr
    lines = res.stdout.splitlines()
    tau = parse_outputs("\n".join(lines[0:2]), "torque", len(q), q.shape[1])[0]
    rigid = parse_outputs("\n".join(lines[2:4]), "rigid_torque", len(q), q.shape[1])[0]
    return res.stderr.splitlines()[0], tau, rigid, lines[4]


def test_libcsm_loads_the_generated_kernel_from_the_users_cache_and_checks_it(native, puma_table, tmp_path):
    """csm_table_open serves a table's torques from the kernel the Python client compiled into this user's
    cache (the same bits as Python's generated kernel, the interpreter's to round-off, the same errors), and
    from the interpreter when CSM_KERNEL says so or the cache, its record or its library fails a check."""
    import hashlib
    import json
    import shutil

    cache = tmp_path / "kernels"
    env = {"CSM_CACHE_DIR": str(cache), "CSM_KERNEL": ""}
    table = open_table(puma_table)
    rng = np.random.default_rng(21)
    q, qd, qdd = (rng.uniform(-3, 3, (11, 6)) for _ in range(3))
    # nothing compiled yet: the interpreter, saying how to fill the cache
    line, want, want_rigid, want_err = _libcsm_torques(native, puma_table, env, q, qd, qdd)
    assert line.startswith("evaluator interpreted: interpreter: no generated kernel in the cache"), line
    assert "csm-tablegen codegen --cache" in line
    fill = {**os.environ, "CSM_CACHE_DIR": str(cache)}
    res = run_cli("tablegen", "codegen", "--cache", puma_table, timeout=600, env=fill)
    assert res.returncode == 0, res.stderr
    line, tau, rigid, err = _libcsm_torques(native, puma_table, env, q, qd, qdd)
    assert line.startswith("evaluator generated: generated kernel, loaded from the cache"), line
    os.environ["CSM_CACHE_DIR"], saved = str(cache), os.environ.get("CSM_CACHE_DIR")
    os.environ["CSM_KERNEL"] = "generated"
    try:
        gen = open_table(puma_table)
    finally:
        os.environ["CSM_KERNEL"] = "interpreted"
        os.environ.pop("CSM_CACHE_DIR") if saved is None else os.environ.update(CSM_CACHE_DIR=saved)
    assert gen.evaluator == "generated"
    np.testing.assert_array_equal(tau, gen.torque(q, qd, qdd))  # one kernel: Python's and libcsm's bits
    np.testing.assert_array_equal(rigid, gen.torque(q, qd, qdd, rigid=True))
    scale = np.abs(want).max()
    assert np.abs(tau - want).max() <= 1e-12 * scale and np.abs(rigid - want_rigid).max() <= 1e-12 * scale
    assert not np.array_equal(tau, want)  # truly another evaluator (its summation order differs)
    assert err == want_err and "CSM_ERESULT" in err and "state 1" in err  # the interpreter's error, message
    assert table.evaluator == "compiled"
    line = _libcsm_torques(native, puma_table, {**env, "CSM_KERNEL": "interpreted"}, q, qd, qdd)[0]
    assert line == "evaluator interpreted: interpreter: CSM_KERNEL=interpreted"

    (record,) = cache.glob("plan-*.json")
    lib = cache / json.loads(record.read_text())["library"]
    assert record.name == f"plan-{bytes(table.compiled_plan())[16:48].hex()}.json"

    def refused(why: str):
        line = _libcsm_torques(native, puma_table, env, q, qd, qdd)[0]
        assert line.startswith("evaluator interpreted: interpreter: ") and why in line, line

    good = lib.read_bytes()
    lib.chmod(0o644)  # readable by others
    refused("has mode 0644, expected 0600")
    lib.chmod(0o600)
    lib.write_bytes(good[:-1] + bytes([good[-1] ^ 1]))  # one bit of the library, mode and owner kept
    refused(f"is not the recorded {hashlib.sha256(good).hexdigest()}")
    lib.write_bytes(good)
    cache.chmod(0o755)
    refused("has mode 0755, expected 0700")
    cache.chmod(0o700)
    moved = tmp_path / "elsewhere.so"
    shutil.copy(lib, moved)
    lib.unlink()
    lib.symlink_to(moved)  # a link, even to the same bytes
    refused("Too many levels of symbolic links")
    lib.unlink()
    lib.write_bytes(good)
    lib.chmod(0o600)
    text = record.read_text()
    record.write_text(text.replace(lib.name, "../" + lib.name))  # a record naming a file outside the cache
    refused("is not a kernel record for this plan")
    record.write_text(text)
    if os.geteuid() == 0:  # making a directory another user's takes root
        os.chown(cache, 12345, 12345)
        refused("is owned by uid 12345, not this user (0)")
        os.chown(cache, 0, 0)
        # a parent another user owns (who could rename the cache away and put one of theirs in its place)
        os.chown(tmp_path, 12345, 12345)
        tmp_path.chmod(0o777)
        refused(f"cache directory {tmp_path} is owned by uid 12345, not root or this user (0)")
        os.chown(tmp_path, 0, 0)
    # a parent others may write, not sticky; sticky (as /tmp) is fine
    tmp_path.chmod(0o777)
    refused(f"{tmp_path} has mode 0777: others may write it, and it is not sticky")
    tmp_path.chmod(0o1777)
    assert _libcsm_torques(native, puma_table, env, q, qd, qdd)[0].startswith("evaluator generated")
    tmp_path.chmod(0o700)
    # a link to the cache is followed, then the directory it names is checked
    (tmp_path / "link").symlink_to(cache)
    linked = {**env, "CSM_CACHE_DIR": str(tmp_path / "link")}
    line = _libcsm_torques(native, puma_table, linked, q, qd, qdd)[0]
    assert line.startswith("evaluator generated"), line
    # a record naming another plan's kernel (2 joints), with that library's sha256 and digest: it ran for this
    # 6-joint table, reading 2 of each state's 6 joints and writing into rows of 6
    os.environ["CSM_CACHE_DIR"], saved = str(cache), os.environ.get("CSM_CACHE_DIR")
    os.environ["CSM_KERNEL"] = "generated"
    try:
        other = open_table(DATA / "tiny.csm")
    finally:
        os.environ["CSM_KERNEL"] = "interpreted"
        os.environ.pop("CSM_CACHE_DIR") if saved is None else os.environ.update(CSM_CACHE_DIR=saved)
    assert other.evaluator == "generated", other.evaluator_reason
    other_lib = other._plan.loaded_kernel.path
    wrong = json.loads(text)
    wrong.update(
        library=other_lib.name,
        sha256=hashlib.sha256(other_lib.read_bytes()).hexdigest(),
        digest=other._plan.loaded_kernel.digest,
    )
    record.write_text(json.dumps(wrong, sort_keys=True))
    refused(f"{other_lib.name} was generated for 2 joints and stored plan none, not this table's 6")
    record.write_text(text)
    # an empty or relative HOME: the password database's home, as in Python (a relative one was taken as is)
    import pwd

    bare = {k: v for k, v in os.environ.items() if k not in ("CSM_CACHE_DIR", "XDG_CACHE_HOME")}
    homes = {}
    for home in ("", "relative/home", pwd.getpwuid(os.geteuid()).pw_dir):
        res = subprocess.run(
            [str(native / "csm_eval"), str(puma_table)],
            input="",
            capture_output=True,
            text=True,
            timeout=60,
            env={**bare, "HOME": home, "CSM_KERNEL": ""},
        )
        homes[home] = res.stderr.splitlines()[0]
    assert len(set(homes.values())) == 1, homes
    # the library cut short, its record given the short bytes' sha256: dlopen died of SIGBUS
    short = good[:1000]
    lib.write_bytes(short)
    record.write_text(text.replace(json.loads(text)["sha256"], hashlib.sha256(short).hexdigest()))
    refused("is past its end (1000 bytes)")
    lib.write_bytes(good)
    record.write_text(text)
    assert _libcsm_torques(native, puma_table, env, q, qd, qdd)[0].startswith("evaluator generated")
