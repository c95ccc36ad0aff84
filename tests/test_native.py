"""libcsm, the native library, built with CMake as the README says.

It gives the Python Table's bits, refuses crafted plans as Python does, and installs as a CMake and pkg-config
package that C and C++ programs build on.
"""

from __future__ import annotations

import os
import struct
import subprocess
from hashlib import sha256
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings

from client import TableChecksumError, TableFormatError, open_table, write_table
from tests.chains import chain_table, chains
from tests.conftest import run_cli
from tests.native import (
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
def native(tmp_path_factory):
    if os.environ.get("CSM_NATIVE_BUILD"):  # one built already (under the sanitizers, say)
        return Path(os.environ["CSM_NATIVE_BUILD"])
    return build(tmp_path_factory.mktemp("native-build"))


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
    from tablegen.verify import random_gravity, random_payload, random_states

    _, chain_path = chain_table(tmp_path_factory, chain, payload_link="auto", verify_payloads=2)
    for path in (puma_payload_table, chain_path):
        table = open_table(path)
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
        for case, got in zip(cases, payload_torques(native, path, cases), strict=True):
            payload, gravity, rigid, q, qd, qdd = case
            want = table.torque(q, qd, qdd, payload=payload, gravity=gravity, rigid=rigid)
            assert not isinstance(got, str), got
            # The same kernel; Python evaluates only the orientation rows its gravity reaches and combines a
            # gravity vector into G before evaluating, libcsm after: round-off apart.
            np.testing.assert_allclose(got, want.ravel(), rtol=0, atol=1e-12 * (1 + np.abs(want).max()))


def test_native_payload_errors_name_the_condition(native, puma_payload_table, puma_table):
    from client import Payload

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
        from client import _compiled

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


def test_installed_package_builds_c_and_cpp_programs(native, tmp_path, request):
    prefix = tmp_path / "prefix"
    subprocess.run(
        ["cmake", "--install", str(native), "--prefix", str(prefix)], check=True, capture_output=True
    )
    lib = next(p for p in (prefix / "lib", prefix / "lib64") if p.exists())
    for f in ("include/csm.h", "include/csm.hpp"):
        assert (prefix / f).exists()
    assert (lib / "cmake" / "csm" / "csmConfig.cmake").exists() and (lib / "pkgconfig" / "csm.pc").exists()
    # CMake: find_package(csm)
    build_dir = tmp_path / "examples"
    subprocess.run(
        ["cmake", "-S", str(SOURCE / "examples"), "-B", str(build_dir), f"-DCMAKE_PREFIX_PATH={prefix}"],
        check=True,
        capture_output=True,
    )
    subprocess.run(["cmake", "--build", str(build_dir)], check=True, capture_output=True)
    env = {**os.environ, "LD_LIBRARY_PATH": str(lib)}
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
    assert res.returncode == 0 and b"ticks at 1 kHz" in res.stdout
    # pkg-config, by hand
    flags = subprocess.run(
        ["pkg-config", "--cflags", "--libs", "csm"],
        capture_output=True,
        text=True,
        env={**os.environ, "PKG_CONFIG_PATH": str(lib / "pkgconfig")},
        check=True,
    ).stdout.split()
    exe = tmp_path / "table_eval_pc"
    subprocess.run(["cc", str(SOURCE / "examples" / "table_eval.c"), "-o", str(exe), *flags], check=True)
    res = subprocess.run([str(exe), str(DATA / "tiny3.csm")], capture_output=True, text=True, env=env)
    assert res.returncode == 0 and "tiny, 2 joints" in res.stdout
    # the Zenoh client, when it was built: the C++ loop against a real server
    if (build_dir / "client_loop").exists():
        served = request.getfixturevalue("served")
        res = subprocess.run(
            [str(build_dir / "client_loop"), "tiny", served.endpoint, "0.2"],
            capture_output=True,
            text=True,
            env=env,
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
    ]
    answers = iter(crafted)

    def reply(query):
        with query:
            if str(query.key_expr).endswith("/info"):
                query.reply(query.key_expr, json.dumps({"dof": 2, "checksum": "c"}))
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
