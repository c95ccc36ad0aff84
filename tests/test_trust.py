"""Hostile and unlucky inputs, done for real: each test does the bad thing and checks csm neither crashes,
lies nor loses a record. Each also has a positive control, so that it fails if the server is unreachable."""

from __future__ import annotations

import gc
import json
import re
import signal
import time

import numpy as np
import pytest
import zenoh
from csm.client import Client, RangeError, RemoteError, iter_records, open_table, replay
from csm.client.replay import recording_files
from csm.tablegen import build_table, load_urdf

from .chains import chain_urdf
from .conftest import PUMA_URDF, TEST_DATA, ServerProcess, raw_get, run_cli


def binary(*rows) -> bytes:
    a = np.concatenate([np.asarray(r, dtype="<f8").ravel() for r in rows])
    assert a.size < 128
    return bytes([a.size]) + a.tobytes()


SERIALIZED = zenoh.Encoding.ZENOH_SERIALIZED


# -- names ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["*", "**", "x#y", "what?", "$x", "a/b", "", "-x", "a b"])
def test_a_robot_name_must_be_one_safe_key_chunk(tmp_path, name):
    r = run_cli("tablegen", "build", TEST_DATA / "tiny.urdf", f"--name={name}", "-o", tmp_path / "t.csm")
    assert r.returncode == 2 and "is not one key-expression chunk" in r.stderr, r.stderr
    assert not (tmp_path / "t.csm").exists()
    ok = run_cli(
        "tablegen", "build", TEST_DATA / "tiny.urdf", "--name", "tiny_2.b-c", "-o", tmp_path / "t.csm"
    )
    assert ok.returncode == 0, ok.stderr


# -- results, domains and bits ---------------------------------------------------------------------------


def test_overflowing_states_are_errors_that_name_the_state(server_factory, puma_table, tmp_path):
    rec = tmp_path / "rec"
    server = server_factory([puma_table], record=rec)
    z = np.zeros(6)
    huge_qd = np.array([0, 1e200, 0, 0, 0, 0])
    huge_qdd = np.full(6, 1e308)
    with Client("puma560", server.endpoint, multicast_scouting=False, timeout=10) as c:
        good = c.torque(z, z, z)  # positive control
        assert np.isfinite(good).all()
        for qd, qdd in ((huge_qd, z), (z, huge_qdd)):
            with pytest.raises(RemoteError, match="state 0: tau is not finite"):
                c.torque(z, qd, qdd)
            with pytest.raises(RemoteError, match="state 1: tau is not finite"):
                c.torque(np.zeros((2, 6)), np.stack([z, qd]), np.stack([z, qdd]))
    doc = {"q": z.tolist(), "qd": huge_qd.tolist(), "qdd": z.tolist()}
    ok, body, _ = raw_get(server.endpoint, "csm/puma560/torque", json.dumps(doc), "application/json")
    assert not ok and b"tau is not finite" in body
    ok, body, _ = raw_get(server.endpoint, "csm/puma560/torque", binary(z, huge_qd, z), SERIALIZED)
    assert not ok and b"tau is not finite" in body
    assert server.stop() == 0
    records = list(iter_records(recording_files([rec])[0]))  # strict JSON: no NaN anywhere
    assert sum(1 for r in records if r["error"] and "not finite" in r["error"]) == 6
    report = replay([rec], open_table(puma_table))
    assert report.compared >= 1 and report.errors_reproduced == 6 and report.ok(1e-9)


def test_every_joint_outside_its_domain_is_refused(tmp_path, puma_robot):
    tiny = open_table(TEST_DATA / "tiny.csm")
    assert tiny.domain == (None, (-0.1, 0.3))
    for t in (tiny, open_table(TEST_DATA / "tiny.csm", compiled=False)):
        assert t.torque([0.0, 0.2], [0, 0], [0, 0]).shape == (2,)  # positive control
        with pytest.raises(RangeError, match=r"joint 'slide' q=50 outside table range \[-0.1, 0.3\]"):
            t.torque([0.0, 50.0], [0, 0], [0, 0])
        with pytest.raises(RangeError, match="joint 'slide' q=50"):
            t.terms([0.0, 50.0])
    out = tmp_path / "grid.csm"
    build_table(puma_robot, out, mode="grid", points=3, tolerance=1e3, workers=1, verify_samples=10)
    grid = open_table(out)
    j1 = puma_robot.joints[0]
    assert grid.domain[0] == (j1.lower, j1.upper) and not any(
        a.joint == 0 for g in grid.groups for a in g.axes
    )
    q = np.full(6, 0.3)
    for t in (grid, open_table(out, compiled=False)):
        t.torque(q, q, q)
        with pytest.raises(RangeError, match=r"joint 'joint_1' q=100 outside table range"):
            t.torque([100.0, *q[1:]], q, q)
    info = run_cli("tablegen", "info", out)
    assert "joint_1" in info.stdout and "domain" in info.stdout


def test_huge_angles_are_reduced_the_same_way_in_both_evaluators(puma_table):
    c, n = open_table(puma_table), open_table(puma_table, compiled=False)
    for x in (1e6, 1e10, 1e15, -3e15):
        q = np.array([x, x, -x, 0.5 * x, x, x])
        np.testing.assert_allclose(c.torque(q, q * 0, q * 0), n.torque(q, q * 0, q * 0), atol=1e-9)


def test_a_state_gives_the_same_bits_alone_and_in_any_batch(puma_table):
    t = open_table(puma_table)
    rng = np.random.default_rng(7)
    q, qd, qdd = (rng.uniform(-3, 3, (37, 6)) for _ in range(3))
    full = t.torque(q, qd, qdd)
    for b in (1, 2, 7, 8, 9, 16, 37):
        for s in range(0, 37, b):
            np.testing.assert_array_equal(
                t.torque(q[s : s + b], qd[s : s + b], qdd[s : s + b]), full[s : s + b]
            )
    np.testing.assert_array_equal(t.torque(q[4], qd[4], qdd[4]), full[4])


# -- memory safety -----------------------------------------------------------------------------------------


def test_a_bound_evaluator_keeps_its_table_alive():
    t = open_table(TEST_DATA / "tiny.csm")
    fn = t.wire_evaluator(b"head")
    payload = binary([0.3, 0.1], [0.2, 0.0], [0.0, 1.0])
    want = fn(payload)
    assert want is not None and want.startswith(b"head")
    del t
    for _ in range(3):
        gc.collect()
    _ = [np.ones(1000) for _ in range(1000)]  # reuse freed memory, if it had been freed
    assert fn(payload) == want


# -- the wire for more joints than one byte counts ------------------------------------------------------


def prismatic_chain(n: int) -> str:
    """``n`` prismatic joints along x, gravity along -z: constant J and G, no velocity terms."""
    lines = ['<?xml version="1.0"?>', '<robot name="rail">', '  <link name="l0"/>']
    for i in range(1, n + 1):
        lines += [
            f'  <joint name="s{i}" type="prismatic"><parent link="l{i - 1}"/><child link="l{i}"/>',
            '    <origin xyz="0.1 0 0"/><axis xyz="1 0 0"/>',
            '    <limit lower="-0.5" upper="0.5" effort="100" velocity="1"/></joint>',
            f'  <link name="l{i}"><inertial><origin xyz="0 0 0.01"/><mass value="{0.5 + 0.01 * i}"/>',
            '    <inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.001"/></inertial></link>',
        ]
    return "\n".join([*lines, "</robot>"])


def test_robots_with_more_than_32_joints_work_over_the_binary_wire(server_factory, tmp_path):
    (tmp_path / "rail.urdf").write_text(prismatic_chain(34))
    robot = load_urdf(tmp_path / "rail.urdf")
    build_table(robot, tmp_path / "rail.csm", workers=1, verify_samples=20)
    table = open_table(tmp_path / "rail.csm")
    server = server_factory([tmp_path / "rail.csm"])
    rng = np.random.default_rng(0)
    q, qd, qdd = rng.uniform(-0.4, 0.4, (3, 5, 34))
    with Client("rail", server.endpoint, multicast_scouting=False, timeout=10) as c:
        np.testing.assert_array_equal(c.torque(q[0], qd[0], qdd[0]), table.torque(q[0], qd[0], qdd[0]))
        np.testing.assert_array_equal(c.torque(q, qd, qdd), table.torque(q, qd, qdd))
        np.testing.assert_allclose(c.torque(q[0], qd[0], qdd[0]), robot.reference_torque(q[0], qd[0], qdd[0]))
        assert c.terms(q[0]).J.shape == (34, 34)


# -- queries ---------------------------------------------------------------------------------------------


def test_malformed_queries_get_specific_errors(server_factory, puma_table, tmp_path):
    server = server_factory([puma_table])
    ep = server.endpoint
    z = [0.0] * 6
    ok, body, _ = raw_get(ep, "csm/puma560/torque", json.dumps({"q": z, "qd": z, "qdd": z}))
    assert ok, body  # positive control
    cases = [
        ("torque", '{"q": ' + "[" * 100_000 + "]" * 100_000 + "}", None, "JSON nested too deeply"),
        ("torque", "[" * 100_000 + "]" * 100_000, "application/json", "JSON nested too deeply"),
        ("torque", '{"q": [' + "9" * 400 + ",0,0,0,0,0]}", None, "integer of 400 digits"),
        ("torque", json.dumps({"q": ["1", *z[1:]], "qd": z, "qdd": z}), None, "'q'[0] is str"),
        ("torque", json.dumps({"q": [True, *z[1:]], "qd": z, "qdd": z}), None, "'q'[0] is bool"),
        ("torque", '{"q": [0,0,0,0,0,0], "q": [1,1,1,1,1,1], "qd": [0,0,0,0,0,0], "qdd": [0]}', None,
         "duplicate key 'q'"),
        ("torque", '{"q": [NaN,0,0,0,0,0], "qd": [0,0,0,0,0,0], "qdd": [0,0,0,0,0,0]}', None,
         "NaN is not a JSON number"),
        ("torque", json.dumps({"q": z, "qd": [z], "qdd": z}), None,
         "got q a state of 6, qd a batch of 1 states of 6, qdd a state of 6"),
        ("torque", binary(z, z, z), "application/json", "JSON query is not UTF-8 text|invalid JSON query"),
        ("torque", bytes([0x12]) + b"\xff" * 144, "application/json", "JSON query is not UTF-8 text"),
    ]  # fmt: skip
    for kind, payload, encoding, match in cases:
        ok, body, _ = raw_get(ep, f"csm/puma560/{kind}", payload, encoding)
        text = body.decode()
        assert not ok and any(m in text for m in match.split("|")), (payload[:40], text)
        assert "internal server error" not in text
    for kind, params, match in [
        ("torque", "rigd=true", "unknown selector parameter 'rigd' for torque; expected one of ['rigid']"),
        ("terms", "rigid=true", "unknown selector parameter 'rigid' for terms; expected none"),
        ("info", "x=1", "unknown selector parameter 'x' for info"),
    ]:
        payload = binary(z, z, z) if kind == "torque" else binary(z) if kind == "terms" else None
        ok, body, _ = raw_get(ep, f"csm/puma560/{kind}", payload, SERIALIZED, parameters=params)
        assert not ok and match in body.decode(), body
    ok, body, _ = raw_get(ep, "csm/puma560/torque", binary(z, z, z), SERIALIZED, parameters="rigid=true")
    assert ok
    with Client("puma560", ep, multicast_scouting=False, timeout=10) as c:
        assert c.info()["server"]["failed"] == len(cases) + 3  # and it is still serving


def test_json_without_its_encoding_is_never_read_as_binary(server_factory, tmp_path):
    (tmp_path / "c3.urdf").write_text(chain_urdf(3, 3, ["revolute"] * 3, [False] * 3, name="c3"))
    build_table(load_urdf(tmp_path / "c3.urdf"), tmp_path / "c3.csm", workers=1, verify_samples=20)
    server = server_factory([tmp_path / "c3.csm"])
    # '{' is 123: as a count, 123 float64 values fill exactly 985 bytes, 41 states of 3 joints
    rows = [[0.1, 0.2, 0.3]] * 27
    doc = json.dumps({"q": rows}, separators=(",", ":"))
    doc = doc[:-1] + " " * (985 - len(doc)) + "}"
    assert len(doc) == 985 and doc[0] == "{"
    ok, body, _ = raw_get(server.endpoint, "csm/c3/terms", doc)
    assert ok, body
    reply = json.loads(body)
    assert np.asarray(reply["G"]).shape == (27, 3)


def test_a_reply_too_large_is_refused_before_evaluation(server_factory, puma_table):
    server = server_factory([puma_table], extra=["--max-reply", "1000000"])
    q = np.zeros((500, 6))
    with Client("puma560", server.endpoint, multicast_scouting=False, timeout=10) as c:
        assert c.terms(q[:400]).C.shape == (400, 6, 6, 6)  # 400 x 258 x 8 bytes fit
        with pytest.raises(RemoteError, match=r"terms reply for 500 states would be 1.03 MB, more than the "
                           r"limit of 1 MB; send at most 484 states per query"):  # fmt: skip
            c.terms(q)
        assert c.torque(q, q, q).shape == (500, 6)


def test_info_withholds_the_command_line_and_paths_unless_asked(server_factory, puma_table, tmp_path):
    server = server_factory([puma_table], record=tmp_path / "rec")
    with Client("puma560", server.endpoint, multicast_scouting=False, timeout=10) as c:
        c.torque(np.zeros(6), np.zeros(6), np.zeros(6))
        time.sleep(0.3)  # recorded: the recording file exists
        info = c.info()
    assert "command" not in info["build"] and info["build"]["points_sampled"] > 0
    assert info["recorder"]["directory"] is None and "/" not in info["recorder"]["file"]
    assert str(tmp_path) not in json.dumps(info)
    server = server_factory([puma_table], record=tmp_path / "rec2", extra=["--info-provenance"])
    with Client("puma560", server.endpoint, multicast_scouting=False, timeout=10) as c:
        info = c.info()
    assert "command" in info["build"] and info["recorder"]["directory"] == str(tmp_path / "rec2")


# -- tables changing underneath, and reload ---------------------------------------------------------------


def test_a_table_truncated_or_rewritten_in_place_does_not_kill_the_server(
    server_factory, puma_table, tmp_path
):
    served = tmp_path / "p.csm"
    served.write_bytes(puma_table.read_bytes())
    server = server_factory([served], record=tmp_path / "rec")
    table = open_table(puma_table)
    q = np.full(6, 0.4)
    with Client("puma560", server.endpoint, multicast_scouting=False, timeout=10) as c:
        np.testing.assert_array_equal(c.torque(q, q, q), table.torque(q, q, q))
        with open(served, "r+b") as f:  # what cp and rsync --inplace do
            f.truncate(100)
        np.testing.assert_array_equal(c.torque(q * 0.5, q, q), table.torque(q * 0.5, q, q))
        with open(served, "r+b") as f:
            f.write(b"\0" * 100)
        np.testing.assert_array_equal(c.terms(q).J, table.terms(q).J)
    assert server.proc.poll() is None
    assert server.stop() == 0


def test_sighup_reloads_atomically_and_a_failed_reload_keeps_the_old_table(
    server_factory, puma_table, tmp_path
):
    served = tmp_path / "p.csm"
    served.write_bytes(puma_table.read_bytes())
    old = open_table(served)
    server = server_factory([served])
    q = np.full(6, 0.4)
    with Client("puma560", server.endpoint, multicast_scouting=False, timeout=10) as c:
        np.testing.assert_array_equal(c.torque(q, q, q), old.torque(q, q, q))
        served.write_bytes(b"garbage")  # a failed reload: the old table stays
        server.proc.send_signal(signal.SIGHUP)
        time.sleep(0.5)
        np.testing.assert_array_equal(c.torque(q, q, q), old.torque(q, q, q))
        assert "reload failed" in "".join(server.stderr) and old.checksum in "".join(server.stderr)
        # a new table for the same robot: no drives this time
        build_table(
            load_urdf(PUMA_URDF, drives=None, allow_nonphysical=True), served, workers=1, verify_samples=10
        )
        new = open_table(served)
        assert new.checksum != old.checksum
        server.proc.send_signal(signal.SIGHUP)
        deadline = time.monotonic() + 10
        while c.info()["checksum"] != new.checksum and time.monotonic() < deadline:
            time.sleep(0.05)
        with Client("puma560", server.endpoint, multicast_scouting=False, timeout=10) as fresh:
            np.testing.assert_array_equal(fresh.torque(q, q, q), new.torque(q, q, q))
    log = "".join(server.stderr)
    assert f"reloaded puma560: {old.checksum} -> {new.checksum}" in log
    assert server.stop() == 0


# -- shutdown ---------------------------------------------------------------------------------------------


def test_sigterm_loses_no_acknowledged_record_however_much_is_queued(server_factory, puma_table, tmp_path):
    rec = tmp_path / "rec"
    server = server_factory([puma_table], record=rec)
    rng = np.random.default_rng(0)
    big = rng.uniform(-2, 2, (2000, 6))  # the largest the default reply limit allows
    with Client("puma560", server.endpoint, multicast_scouting=False, timeout=30) as c:
        for _ in range(10):
            c.terms(big)
        for i in range(100):
            c.torque(big[i], big[i], big[i])
    assert server.stop(signal.SIGTERM, timeout=120) == 0
    files = recording_files([rec])
    records = [r for f in files for r in iter_records(f)]
    kinds = [r["kind"] for r in records]
    assert kinds.count("terms") == 10 and kinds.count("torque") == 100
    terms = [r for r in records if r["kind"] == "terms"]
    assert terms and all(
        r["reply"]["C_shape"] == [2000, 6, 6, 6] and len(r["reply"]["C"]) == 2000 * 216 for r in terms
    )
    report = replay([rec], open_table(puma_table))
    assert report.compared == 110 and report.max_deviation == 0.0 and not report.truncated


def test_records_lost_to_a_full_queue_are_counted_and_set_the_exit_status(
    server_factory, puma_table, tmp_path
):
    server = server_factory([puma_table], record=tmp_path / "rec", extra=["--record-queue-mb", "0.5"])
    big = np.zeros((2000, 6))
    with Client("puma560", server.endpoint, multicast_scouting=False, timeout=30) as c:
        for _ in range(20):  # each record is about 13 MB of JSON: most cannot be queued
            c.terms(big)
        assert c.info()["recorder"]["dropped"] > 0
    assert server.stop() == 3
    err = "".join(server.stderr)
    assert "records were lost" in err and "records were not recorded" in err


# -- replay that cannot pass vacuously --------------------------------------------------------------------


def test_replay_never_passes_vacuously(tmp_path):
    table = TEST_DATA / "tiny.csm"
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    r = run_cli("client", "replay", empty, "--table", table)
    assert r.returncode == 1 and "TRUNCATED" in r.stdout and "no recorded query was compared" in r.stdout
    short = tmp_path / "short.mcap"
    short.write_bytes((TEST_DATA / "small.mcap").read_bytes()[:5])
    r = run_cli("client", "replay", short, "--table", table)
    assert r.returncode == 1 and "TRUNCATED" in r.stdout and "not an MCAP" not in r.stdout + r.stderr
    good = run_cli("client", "replay", TEST_DATA / "small.mcap", "--table", table)
    assert good.returncode == 0, good.stdout  # positive control


def test_replay_reads_past_a_damaged_chunk_and_counts_a_nan(tmp_path):
    from csm.client.recording import MESSAGE_ENCODING, SCHEMA_BYTES, SCHEMA_ENCODING, SCHEMA_NAME, topic
    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader
    from mcap.writer import CompressionType, Writer

    golden = [r for r in iter_records(TEST_DATA / "small.mcap") if r["kind"] == "torque" and not r["error"]]
    path = tmp_path / "d.mcap"
    # JSON has no NaN, but a number too large for float64 reads as infinity
    nan = (
        json.dumps({**golden[0], "reply": {"tau": [12345.0, 0.0], "tau_shape": [2]}})
        .encode()
        .replace(b"12345.0", b"1e999")
    )
    docs = [*(json.dumps(g).encode() for g in golden), json.dumps(golden[0]).encode(), b"not json {"]
    docs += [json.dumps(golden[0]).encode(), nan]
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=10, compression=CompressionType.ZSTD)  # one message per chunk
        w.start()
        sid = w.register_schema(SCHEMA_NAME, SCHEMA_ENCODING, SCHEMA_BYTES)
        cid = w.register_channel(topic("tiny", "torque"), MESSAGE_ENCODING, sid)
        for i, data in enumerate(docs):
            w.add_message(cid, log_time=i, data=data, publish_time=i)
        w.finish()
    raw = bytearray(path.read_bytes())
    with open(path, "rb") as f:
        chunks = [r.data for r in StreamReader(f, emit_chunks=True).records if isinstance(r, Chunk)]
    assert len(chunks) == len(docs)
    at = raw.find(chunks[len(golden)])  # the extra copy of the first record
    raw[at + len(chunks[len(golden)]) // 2] ^= 0xFF
    path.write_bytes(raw)
    report = replay([path], open_table(TEST_DATA / "tiny.csm"))
    f = report.files[0]
    assert len(f.damaged) == 1 and f.damaged[0].startswith("chunk at byte "), f.damaged
    assert len(f.bad_records) == 1 and "record at log time" in f.bad_records[0]
    assert report.compared == len(golden) + 2 and report.nonfinite == 1 and not f.truncated
    assert not report.ok(1e-9)
    r = run_cli("client", "replay", path, "--table", TEST_DATA / "tiny.csm")
    assert r.returncode == 1 and "DAMAGED: chunk at byte" in r.stdout and "NaN or infinite" in r.stdout
    ok = replay([TEST_DATA / "small.mcap"], open_table(TEST_DATA / "tiny.csm"))
    assert ok.ok(1e-9)  # positive control


def test_a_server_started_with_sigint_ignored_still_stops_on_sigint(puma_table):
    # A runner started in the background passes SIGINT on ignored; the test helpers reset it in the child.
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        server = ServerProcess([puma_table]).wait_ready()
    finally:
        signal.signal(signal.SIGINT, previous)
    assert server.stop(signal.SIGINT, timeout=15) == 0


# -- URDFs ------------------------------------------------------------------------------------------------


def two_link(inertial2: str, mimic: str = "") -> str:
    return f"""<?xml version="1.0"?>
<robot name="two">
  <link name="base"/>
  <joint name="j1" type="revolute"><parent link="base"/><child link="l1"/><axis xyz="0 0 1"/>
    <limit lower="-3" upper="3" effort="10" velocity="1"/></joint>
  <link name="l1"><inertial><origin xyz="0.1 0 0"/><mass value="1"/>
    <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial></link>
  <joint name="j2" type="revolute"><parent link="l1"/><child link="l2"/><origin xyz="0.3 0 0"/>
    <axis xyz="0 1 0"/><limit lower="-3" upper="3" effort="10" velocity="1"/>{mimic}</joint>
  <link name="l2">{inertial2}</link>
</robot>"""


def inertial(mass="0.5", ixx="0.002", iyy="0.002", izz="0.002") -> str:
    return (
        f'<inertial><origin xyz="0.1 0 0"/><mass value="{mass}"/>'
        f'<inertia ixx="{ixx}" ixy="0" ixz="0" iyy="{iyy}" iyz="0" izz="{izz}"/></inertial>'
    )


@pytest.mark.parametrize(
    ("link2", "mimic", "message"),
    [
        (inertial(mass="nan"), "", r"link 'l2': <inertial><mass value='nan'> is not a finite number"),
        (inertial(mass="heavy"), "", r"link 'l2': <inertial><mass value='heavy'> is not a number"),
        (inertial(mass="-1"), "", r"link 'l2': mass -1.0 < 0"),
        (inertial(ixx="-0.5"), "", r"link 'l2' has an inertia .* eigenvalue -0.5 < 0"),
        (inertial(ixx="0.001", iyy="0.001", izz="0.01"), "", r"link 'l2' has principal moments .* triangle"),
        (inertial(), '<mimic joint="j1"/>', r"joint 'j2' mimics 'j1'; mimic joints are not supported"),
    ],
)
def test_urdfs_that_would_build_a_wrong_table_are_refused(tmp_path, link2, mimic, message):
    (tmp_path / "two.urdf").write_text(two_link(link2, mimic))
    r = run_cli("tablegen", "build", tmp_path / "two.urdf", "-o", tmp_path / "t.csm", "--workers", "1")
    assert r.returncode == 2 and re.search(message, r.stderr), r.stderr
    (tmp_path / "ok.urdf").write_text(two_link(inertial()))  # positive control
    r = run_cli("tablegen", "build", tmp_path / "ok.urdf", "-o", tmp_path / "t.csm", "--workers", "1")
    assert r.returncode == 0 and "singular" not in r.stderr, r.stderr


def test_non_physical_links_build_on_request_and_are_recorded(tmp_path):
    (tmp_path / "two.urdf").write_text(two_link(inertial(ixx="0.001", iyy="0.001", izz="0.01")))
    args = ("-o", tmp_path / "t.csm", "--workers", "1", "--allow-nonphysical")
    r = run_cli("tablegen", "build", tmp_path / "two.urdf", *args)
    assert r.returncode == 0 and "warning: built with --allow-nonphysical: link 'l2'" in r.stderr
    assert "triangle inequality" in open_table(tmp_path / "t.csm").meta["source"]["nonphysical"][0]
    v = run_cli("tablegen", "verify", tmp_path / "t.csm", "--urdf", tmp_path / "two.urdf", "--samples", "50")
    assert v.returncode == 0, v.stderr  # verify rebuilds the model the way the table was built


def test_a_singular_mass_matrix_is_reported_at_build_time(tmp_path):
    (tmp_path / "tip.urdf").write_text(two_link(""))  # a massless tip: j2 moves nothing
    r = run_cli("tablegen", "build", tmp_path / "tip.urdf", "-o", tmp_path / "t.csm", "--workers", "1")
    assert r.returncode == 0 and "warning: the mass matrix is singular" in r.stderr, r.stderr
    assert open_table(tmp_path / "t.csm").meta["singular_mass_matrix"]["relative"] <= 1e-12


# -- a client never believes a malformed reply -------------------------------------------------------------


def test_the_client_refuses_malformed_replies_from_a_rogue_server():
    from csm.client import ServiceError, wire
    from csm.client.config import zenoh_config

    from .conftest import free_port

    ep = f"tcp/127.0.0.1:{free_port()}"
    meta = {"dof": 2, "joints": [{"name": "a"}, {"name": "b"}], "checksum": "sha256:x"}
    replies = {"info": json.dumps(meta).encode()}

    def answer(kind):
        def handle(query):
            with query:
                query.reply(f"csm/rogue/{kind}", replies[kind])

        return handle

    head = wire.encode_string("sha256:x")
    cases = [
        ("torque", head + wire.encode_floats(np.zeros(4)), "4 values, expected 2"),
        ("torque", head + wire.encode_floats(np.array([np.nan, 0.0])), "non-finite values"),
        ("torque", head + b"\x05\x80\x80\x80\x40", "malformed torque reply"),
        ("torque", b"\xff" * 3, "malformed torque reply"),
        ("terms", b"".join([head, *(wire.encode_floats(np.zeros(k)) for k in (2, 4, 8, 7))]), "7 drives"),
        ("terms", b"".join([head, *(wire.encode_floats(np.zeros(k)) for k in (2, 3, 8, 8))]), "3 J"),
    ]
    with zenoh.open(zenoh_config(mode="peer", listen=[ep], multicast_scouting=False)) as rogue:
        qs = [rogue.declare_queryable(f"csm/rogue/{k}", answer(k)) for k in ("torque", "terms", "info")]
        with Client("rogue", ep, multicast_scouting=False, timeout=5) as c:
            replies["torque"] = head + wire.encode_floats(np.array([1.5, -2.0]))  # positive control
            np.testing.assert_array_equal(c.torque([0, 0], [0, 0], [0, 0]), [1.5, -2.0])
            for kind, body, message in cases:
                replies[kind] = body
                with pytest.raises(ServiceError, match=re.escape(message)):
                    if kind == "torque":
                        c.torque([0, 0], [0, 0], [0, 0])
                    else:
                        c.terms([0, 0])
            replies["torque"] = head + wire.encode_floats(np.zeros(2))
            with pytest.raises(ServiceError, match="4 values, expected 6"):  # a batch of 3 gets 2 states
                replies["torque"] = head + wire.encode_floats(np.zeros(4))
                c.torque(np.zeros((3, 2)), np.zeros((3, 2)), np.zeros((3, 2)))
        replies["info"] = b'{"dof": 3, "joints": []}'
        with pytest.raises(ServiceError, match="malformed info reply"):
            Client("rogue", ep, multicast_scouting=False, timeout=5)
        for q in qs:
            q.undeclare()
