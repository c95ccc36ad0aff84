"""Server and client as real processes on loopback Zenoh, with recording and replay."""

import json
import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from csm.client import (
    ChecksumMismatchError,
    Client,
    InputError,
    QueryTimeoutError,
    RemoteError,
    iter_records,
    open_table,
    replay,
)
from csm.client.replay import recording_files
from mcap.reader import make_reader

from .conftest import PUMA_URDF, raw_get, run_cli


def connect(server, robot="puma560", **kw):
    return Client(robot, server.endpoint, multicast_scouting=False, timeout=10, **kw)


def test_end_to_end_query_record_stop_replay(server_factory, puma_table, tmp_path):
    rec = tmp_path / "rec"
    server = server_factory([puma_table], record=rec)
    table = open_table(puma_table)
    rng = np.random.default_rng(0)
    q, qd, qdd = (rng.uniform(-2, 2, (50, 6)) for _ in range(3))
    with connect(server) as c:
        assert c.dof == 6 and c.checksum == table.checksum
        # single, binary
        np.testing.assert_array_equal(c.torque(q[0], qd[0], qdd[0]), table.torque(q[0], qd[0], qdd[0]))
        # batch, binary
        np.testing.assert_array_equal(c.torque(q, qd, qdd), table.torque(q, qd, qdd))
        t = c.terms(q[:3])
        ref = table.terms(q[:3])
        for a, b in zip(t, ref, strict=True):
            np.testing.assert_array_equal(a, b)
        assert c.terms(q[0]).J.shape == (6, 6)
        # client-side validation never reaches the server
        with pytest.raises(InputError, match=r"q has shape \(5,\)"):
            c.torque(np.zeros(5), np.zeros(5), np.zeros(5))
        info = c.info()
        assert info["robot"] == "puma560" and info["recorder"]["recording"]

    # JSON, as a person sends it with zenoh's z_get: no encoding, then application/json.
    doc = {"q": q[0].tolist(), "qd": qd[0].tolist(), "qdd": qdd[0].tolist()}
    ok, body, enc = raw_get(server, "csm/puma560/torque", json.dumps(doc))
    assert ok and enc.startswith("application/json")
    reply = json.loads(body)
    assert reply["checksum"] == table.checksum
    np.testing.assert_array_equal(reply["tau"], table.torque(q[0], qd[0], qdd[0]))
    batch = {"q": q[:4].tolist(), "qd": qd[:4].tolist(), "qdd": qdd[:4].tolist()}
    ok, body, _ = raw_get(server, "csm/puma560/torque", json.dumps(batch), zenoh.Encoding.APPLICATION_JSON)
    assert ok and np.asarray(json.loads(body)["tau"]).shape == (4, 6)
    ok, body, _ = raw_get(server, "csm/puma560/terms", json.dumps({"q": q[0].tolist()}), "application/json")
    assert ok and np.asarray(json.loads(body)["C"]).shape == (6, 6, 6)

    # Bad queries get specific errors, and the server keeps serving.
    bad = [
        (b"\x01\x02", "payload ends|but only"),
        (b'{"q": [1, 2, 3]}', "has 3 values, expected 6"),
        (
            b'{"q": [0,0,0,0,0,0], "qd": [0,0,0,0,0,0], "qdd": [0,0,0,0,0,"x"]}',
            "'qdd'[5] is str \"x\", expected a number",
        ),
        (b"{bad json", "invalid JSON query"),
    ]
    for payload, match in bad:
        ok, body, _ = raw_get(server, "csm/puma560/torque", payload)
        assert not ok
        assert match.split("|")[0] in body.decode() or match.split("|")[-1] in body.decode(), body
        assert body.decode().startswith("csm puma560/torque: ")
    with connect(server) as c:
        np.testing.assert_array_equal(c.torque(q[1], qd[1], qdd[1]), table.torque(q[1], qd[1], qdd[1]))
        assert c.info()["server"]["failed"] == len(bad)

    assert server.stop(signal.SIGTERM) == 0
    files = recording_files([rec])
    assert len(files) == 1
    with open(files[0], "rb") as f:  # complete: summary and footer written
        reader = make_reader(f)
        summary = reader.get_summary()
        topics = {ch.topic for ch in summary.channels.values()}
        assert {"/csm/puma560/torque", "/csm/puma560/terms", "/csm/puma560/info"} <= topics
        assert {s.encoding for s in summary.schemas.values()} == {"jsonschema"}
    records = list(iter_records(files[0]))
    errors = [r for r in records if r["error"]]
    assert len(errors) == len(bad) and all(r["request"] is None for r in errors)
    torque = [r for r in records if r["kind"] == "torque" and not r["error"]]
    assert len(torque) == 5 and all(r["checksum"] == table.checksum for r in torque)
    assert all(r["latency_us"] >= 0 and r["replied_ns"] >= r["received_ns"] for r in records)

    report = replay([rec], table)
    assert report.compared == 8 and report.max_deviation == 0.0 and report.errors_differ == 0
    assert not report.truncated
    r = run_cli("client", "replay", rec, "--table", puma_table)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "compared 8 queries" in r.stdout and "max deviation 0.000e+00" in r.stdout


def test_replay_against_a_live_server(server_factory, puma_table, tmp_path):
    rec = tmp_path / "rec"
    server = server_factory([puma_table], record=rec)
    with connect(server) as c:
        for i in range(5):
            c.torque(np.full(6, 0.1 * i), np.ones(6), np.zeros(6))
    server.stop()
    live = server_factory([puma_table])
    r = run_cli(
        "client",
        "replay",
        rec,
        "--connect",
        live.endpoint,
        "--no-multicast-scouting",
        "--robot",
        "puma560",
        "--json",
    )
    assert r.returncode == 0, r.stdout + r.stderr
    out = json.loads(r.stdout)
    assert out["compared"] == 5 and out["max_deviation"] == 0.0 and out["ok"]


def test_replay_fails_past_its_tolerance(server_factory, puma_table, tmp_path):
    from csm.tablegen import build_table, load_urdf

    rec = tmp_path / "rec"
    server = server_factory([puma_table], record=rec)
    with connect(server) as c:
        c.torque(np.full(6, 0.4), np.ones(6), np.ones(6))
    server.stop()
    build_table(
        load_urdf(PUMA_URDF, allow_nonphysical=True),
        tmp_path / "grid.csm",
        mode="grid",
        points=5,
        tolerance=1.0,
        workers=1,
    )
    r = run_cli("client", "replay", rec, "--table", tmp_path / "grid.csm")
    assert r.returncode == 1
    assert "FAIL" in r.stdout and "compared 1 queries" in r.stdout


def test_cli_client_prints_torques(server_factory, puma_table):
    server = server_factory([puma_table])
    q = [0, 0.785398, 3.141593, 0, 0.785398, 0]
    args = [
        "--connect",
        server.endpoint,
        "--no-multicast-scouting",
        "--robot",
        "puma560",
        "--q",
        *map(str, q),
    ]
    r = run_cli("client", "torque", *args, "--qd", "0.1", "0.2", "0", "0", "0", "0", "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    np.testing.assert_allclose(
        out["tau"], open_table(puma_table).torque(q, [0.1, 0.2, 0, 0, 0, 0], np.zeros(6))
    )
    r = run_cli("client", "torque", *args)
    assert r.returncode == 0 and "joint_2" in r.stdout and "31.6" in r.stdout
    r = run_cli("client", "terms", *args)
    assert r.returncode == 0 and "J [kg m^2]" in r.stdout
    r = run_cli("client", "info", *args[:5])
    assert r.returncode == 0 and json.loads(r.stdout)["robot"] == "puma560"
    r = run_cli("client", "torque", *args[:-1])
    assert r.returncode == 2 and "q has shape (5,)" in r.stderr


def test_unknown_robot_and_pinned_checksum(server_factory, puma_table):
    server = server_factory([puma_table])
    with pytest.raises(QueryTimeoutError, match="no csm server for robot 'ur5'"):
        Client("ur5", server.endpoint, multicast_scouting=False, timeout=0.5)
    other = "sha256:" + "0" * 64
    with pytest.raises(ChecksumMismatchError, match=f"pinned {other}"):
        connect(server, checksum=other)
    with connect(server, checksum=open_table(puma_table).checksum) as c:
        c.torque(np.zeros(6), np.zeros(6), np.zeros(6))


def test_server_refuses_a_misspelt_kernel_choice_with_a_message_not_a_traceback(puma_table):
    env = {**os.environ, "CSM_KERNEL": "generatd"}
    r = run_cli("server", puma_table, "--listen", "tcp/127.0.0.1:0", "--no-multicast-scouting", env=env)
    assert r.returncode == 2 and "CSM_KERNEL='generatd' is not one of" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr, r.stderr


def test_server_refuses_a_corrupt_table(tmp_path, puma_table):
    raw = bytearray(puma_table.read_bytes())
    raw[-1] ^= 1
    (tmp_path / "bad.csm").write_bytes(raw)
    r = run_cli("server", tmp_path / "bad.csm", "--listen", "tcp/127.0.0.1:0", "--no-multicast-scouting")
    assert r.returncode == 2 and "refusing to serve" in r.stderr and "checksum" in r.stderr


def test_several_tables_in_one_server(server_factory, puma_table, sample_robot, tmp_path):
    from csm.tablegen import build_table

    build_table(sample_robot, tmp_path / "s.csm", workers=1, verify_samples=20)
    server = server_factory([puma_table, tmp_path / "s.csm"])
    with connect(server) as a, connect(server, robot="sample_manipulator") as b:
        assert a.dof == 6 and b.dof == 6 and a.checksum != b.checksum
        np.testing.assert_allclose(
            b.torque(np.zeros(6), np.zeros(6), np.zeros(6)),
            sample_robot.rnea(np.zeros(6), np.zeros(6), np.zeros(6)),
            atol=1e-9,
        )


def test_server_error_replies_reach_the_client(server_factory, puma_table, tmp_path):
    server = server_factory([puma_table], extra=["--max-batch", "3"])
    with connect(server) as c, pytest.raises(RemoteError, match="4 states, more than the limit of 3"):
        c.torque(np.zeros((4, 6)), np.zeros((4, 6)), np.zeros((4, 6)))


def test_kill_9_leaves_a_readable_truncated_recording(server_factory, puma_table, tmp_path):
    rec = tmp_path / "rec"
    server = server_factory([puma_table], record=rec)
    sent = 0
    with connect(server) as c:
        t_end = time.monotonic() + 1.0
        while time.monotonic() < t_end:
            c.torque(np.full(6, 0.001 * sent), np.zeros(6), np.zeros(6))
            sent += 1
        last = time.monotonic()
    time.sleep(0.3)  # past the 50 ms flush interval
    server.stop(signal.SIGKILL)
    assert time.monotonic() - last > 0.1
    report = replay([rec], open_table(puma_table))
    torque = report.compared
    assert report.truncated, "a killed writer leaves no footer"
    assert torque == sent, (torque, sent)
    assert report.max_deviation == 0.0
    r = run_cli("client", "replay", rec, "--table", puma_table)
    assert r.returncode == 0 and "TRUNCATED" in r.stdout


def test_recordings_rotate_by_size(server_factory, puma_table, tmp_path):
    rec = tmp_path / "rec"
    server = server_factory([puma_table], record=rec, extra=["--rotate-mb", "0.002"])
    with connect(server) as c:
        for i in range(60):
            c.torque(np.full(6, 0.01 * i), np.ones(6), np.ones(6))
    server.stop()
    files = recording_files([rec])
    assert len(files) >= 2
    report = replay([rec], open_table(puma_table))
    assert report.compared == 60 and not report.truncated


def test_rigid_torque_and_drive_parameters_over_the_wire(server_factory, puma_table):
    server = server_factory([puma_table])
    table = open_table(puma_table)
    q, qd, qdd = np.full(6, 0.3), np.full(6, -0.5), np.full(6, 1.0)
    with connect(server) as c:
        np.testing.assert_array_equal(c.torque(q, qd, qdd, rigid=True), table.torque(q, qd, qdd, rigid=True))
        assert not np.allclose(c.torque(q, qd, qdd), c.torque(q, qd, qdd, rigid=True))
        t = c.terms(q)
        for a, b in zip(t.drives, table.drives, strict=True):
            np.testing.assert_array_equal(a, b)
        assert t.drives.armature[0] > 0.5
    doc = {"q": q.tolist(), "qd": qd.tolist(), "qdd": qdd.tolist(), "rigid": True}
    ok, body, _ = raw_get(server, "csm/puma560/torque", json.dumps(doc), "application/json")
    assert ok and np.allclose(json.loads(body)["tau"], table.torque(q, qd, qdd, rigid=True), rtol=0, atol=0)
    ok, body, _ = raw_get(server, "csm/puma560/terms", json.dumps({"q": q.tolist()}), "application/json")
    assert ok and json.loads(body)["drives"]["coulomb_neg"] == table.drives.coulomb_neg.tolist()
    ok, body, _ = raw_get(server, "csm/puma560/torque", wire_single(q, qd, qdd), parameters="rigid=maybe")
    assert not ok and "selector parameter rigid='maybe'" in body.decode()


def wire_single(q, qd, qdd):
    from csm.client import wire

    return wire.encode_torque_request(q[None], qd[None], qdd[None])


def test_payload_limit_applies_to_one_state_queries(server_factory, puma_table):
    server = server_factory([puma_table], extra=["--max-payload", "100"])
    with (
        connect(server) as c,
        pytest.raises(RemoteError, match="payload is 145 bytes, more than the limit of 100"),
    ):
        c.torque(np.zeros(6), np.zeros(6), np.zeros(6))


def _thread_names(pid: int) -> list[str]:
    tasks = Path(f"/proc/{pid}/task")
    return sorted((t / "comm").read_text().strip() for t in tasks.iterdir())


@pytest.mark.skipif(not Path("/proc/self/task").exists(), reason="needs /proc")
@pytest.mark.parametrize(
    ("runtime", "compact"),
    [([], True), (["--zenoh-runtime", "compact"], True), (["--zenoh-runtime", "zenoh"], False)],
)
def test_server_runs_zenoh_on_one_worker_unless_asked(
    server_factory, puma_table, monkeypatch, runtime, compact
):
    monkeypatch.delenv("ZENOH_RUNTIME", raising=False)
    server = server_factory([puma_table], extra=runtime)
    with connect(server) as c:
        tau = c.torque(np.zeros(6), np.zeros(6), np.zeros(6))
    np.testing.assert_allclose(tau, open_table(puma_table).torque(np.zeros(6), np.zeros(6), np.zeros(6)))
    pools = ("app", "acc", "rx", "tx", "net")
    zenoh_threads = [n for n in _thread_names(server.proc.pid) if n.split("-")[0] in pools]
    if compact:  # every runtime hands over to "app" (whose blocking pool may add threads of that name)
        assert zenoh_threads and all(n.startswith("app-") for n in zenoh_threads), zenoh_threads
    else:
        assert {"rx-0", "tx-0"} <= set(zenoh_threads)


def test_an_explicit_zenoh_runtime_wins(monkeypatch):
    from csm.client import COMPACT_RUNTIME, use_compact_runtime

    monkeypatch.setenv("ZENOH_RUNTIME", "(app: (worker_threads: 2))")
    assert use_compact_runtime() is False
    assert os.environ["ZENOH_RUNTIME"] == "(app: (worker_threads: 2))"
    monkeypatch.delenv("ZENOH_RUNTIME")
    assert use_compact_runtime() is True
    assert os.environ["ZENOH_RUNTIME"] == COMPACT_RUNTIME
