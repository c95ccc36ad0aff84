"""Faults injected for real: malformed floods, a disk that fills, crashes and restarts, load."""

import json
import os
import random
import re
import resource
import signal
import struct
import subprocess
import sys
import threading
import time

import numpy as np
import psutil
import pytest
import zenoh
from csm.client import Client, open_table, replay
from csm.client.replay import recording_files

from .conftest import ROOT, TEST_DATA, ServerProcess, default_signals, zenoh_peer_config


def malformed(rng: random.Random, n: int) -> tuple[bytes, str | None]:
    """One malformed torque query of a random kind, and its encoding."""
    kind = rng.randrange(12)
    f8 = lambda vals: bytes([len(vals)]) + struct.pack(f"<{len(vals)}d", *vals)  # noqa: E731
    if kind == 0:
        return bytes(rng.getrandbits(8) for _ in range(rng.randrange(1, 200))), None
    if kind == 1:  # wrong length
        k = rng.choice([v for v in range(1, 100) if v % (3 * n)])
        return f8([0.0] * k), None
    if kind == 2:  # NaN or Inf somewhere
        vals = [0.0] * (3 * n)
        vals[rng.randrange(3 * n)] = rng.choice([float("nan"), float("inf"), -float("inf")])
        return f8(vals), None
    if kind == 3:  # count says more than follows
        return bytes([100]) + b"\0" * rng.randrange(0, 700), None
    if kind == 4:  # float32 instead of float64
        return bytes([3 * n]) + struct.pack(f"<{3 * n}f", *([0.0] * (3 * n))), None
    if kind == 5:  # empty
        return b"", None
    if kind == 6:  # huge batch
        return b"\xff\xff\xff\xff\x0f" + b"\0" * 64, None
    if kind == 7:  # invalid JSON
        return b"{" + bytes(rng.getrandbits(7) for _ in range(rng.randrange(30))), "application/json"
    if kind == 8:  # JSON of the wrong shape or type
        doc = rng.choice(
            [
                {"q": [1] * (n - 1), "qd": [0] * n, "qdd": [0] * n},
                {"q": "x"},
                [1, 2],
                {"q": [[0] * n], "qd": [0] * n, "qdd": [[0] * n]},
                {"q": [0] * n},
                {"q": []},
            ]
        )
        return json.dumps(doc).encode(), "application/json"
    if kind == 9:  # JSON with NaN
        return b'{"q": [NaN' + b", 0" * (n - 1) + b'], "qd": [0' + b", 0" * (
            n - 1
        ) + b'], "qdd": [0' + b", 0" * (n - 1) + b"]}", "application/json"
    if kind == 10:  # binary with a JSON encoding
        return f8([0.0] * (3 * n)), "application/json"
    return b"\x80", None  # truncated length prefix


def test_flood_of_malformed_queries(server_factory, puma_table):
    server = server_factory([puma_table, TEST_DATA / "tiny.csm"], extra=["--max-batch", "1000"])
    proc = psutil.Process(server.proc.pid)
    rng = random.Random(7)
    table = open_table(puma_table)
    rss = []
    messages = set()
    with (
        zenoh.open(zenoh_peer_config(server.endpoint)) as s,
        s.declare_querier("csm/puma560/torque", timeout=5) as q,
    ):
        while not q.matching_status.matching:
            time.sleep(0.01)
        for i in range(10_000):
            payload, encoding = malformed(rng, 6)
            replies = list(q.get(payload=payload, encoding=encoding))
            assert len(replies) == 1, (i, payload)
            assert replies[0].err is not None, (i, payload)
            text = replies[0].err.payload.to_string()
            assert text.startswith("csm puma560/torque: ") and "internal" not in text, text
            messages.add(text.split(":", 2)[1].split()[0])
            if i in (2_000, 9_999):
                rss.append(proc.memory_info().rss)
        # Out-of-range prismatic positions, binary and JSON, on the two-joint robot (slide in [-0.1, 0.3]).
        with s.declare_querier("csm/tiny/torque", timeout=5) as tq:
            while not tq.matching_status.matching:
                time.sleep(0.01)
            for i in range(200):
                x = rng.choice([-1.0, -0.2, 0.31, 0.5, 1e6])
                vals = [0.1, x, 0, 0, 0, 0]
                payload = (
                    json.dumps({"q": vals[:2], "qd": [0, 0], "qdd": [0, 0]}).encode()
                    if i % 2
                    else bytes([6]) + struct.pack("<6d", *vals)
                )
                (reply,) = list(tq.get(payload=payload))
                assert reply.err is not None
                assert (
                    "joint 'slide' q=" in reply.err.payload.to_string()
                    and "outside table range" in reply.err.payload.to_string()
                )
        for name in ("ur5", "nobody", "puma5600"):  # unknown robots: no server answers, and none crashes
            assert list(s.get(f"csm/{name}/torque", payload=b"\x00", timeout=0.2)) == []
        good = np.full(6, 0.25)
        body = next(
            iter(
                q.get(
                    payload=bytes([18]) + good.repeat(1).tobytes() * 3,
                    encoding=zenoh.Encoding.ZENOH_SERIALIZED,
                )
            )
        ).ok.payload.to_bytes()
    from csm.client import wire

    _, (tau,) = wire.decode_reply("torque", body)
    np.testing.assert_array_equal(tau, table.torque(good, good, good))
    assert rss[1] - rss[0] < 8 * 1024 * 1024, rss  # no growth past allocator noise
    assert len(messages) >= 5


def test_full_disk_stops_recording_and_serving_goes_on(tmp_path, puma_table):
    rec = tmp_path / "rec"

    def limit():  # every file this process writes stops at 64 KB, as on a full disk
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (64 * 1024, 64 * 1024))

    server = ServerProcess([puma_table], record=rec, preexec_fn=limit).wait_ready()
    try:
        with Client("puma560", server.endpoint, multicast_scouting=False, timeout=5) as c:
            table = open_table(puma_table)
            for i in range(800):
                q = np.full(6, 0.001 * i)
                np.testing.assert_array_equal(c.torque(q, q, q), table.torque(q, q, q))
            time.sleep(0.3)
            health = c.info()["recorder"]
            assert health["recording"] is False and "recording stopped" in health["error"], health
            assert health["dropped"] > 0
            q = np.zeros(6)
            np.testing.assert_array_equal(c.torque(q, q, q), table.torque(q, q, q))  # still serving
    finally:
        assert server.stop() == 3  # records were lost, and the exit status says so
    assert "recording stopped" in "".join(server.stderr)
    assert "records were not recorded" in "".join(server.stderr)
    report = replay([rec], open_table(puma_table))
    assert report.compared > 50 and report.max_deviation == 0.0


@pytest.mark.parametrize("rotate", [None, "0.3"])
def test_a_recording_directory_removed_while_serving_is_counted_and_made_again(
    server_factory, puma_table, tmp_path, rotate
):
    """rm -rf of the recording directory: every record in it is counted as lost, logged, and the exit
    status says so; recording goes on in the directory made again."""
    import shutil

    rec = tmp_path / "rec"
    extra = ["--flush-ms", "20", *(["--rotate-s", rotate] if rotate else [])]
    server = server_factory([puma_table], record=rec, extra=extra)
    table = open_table(puma_table)
    with Client("puma560", server.endpoint, multicast_scouting=False, timeout=10) as c:
        for i in range(150):
            q = np.full(6, 0.01 * i)
            c.torque(q, q, q)
            if rotate and i % 50 == 0:
                time.sleep(0.35)  # a few files
        time.sleep(0.5)
        before = c.info()["recorder"]
        assert before["recorded"] == 151 and before["dropped"] == 0, before  # the client's info query too
        shutil.rmtree(rec)
        time.sleep(0.5)
        after = c.info()["recorder"]  # the query for `before` was recorded too
        assert after["recorded"] == 0 and after["dropped"] == 152, after
        assert after["lost"] == {"directory_removed": 152}, after
        for i in range(40):
            q = np.full(6, -0.01 * i)
            np.testing.assert_array_equal(c.torque(q, q, q), table.torque(q, q, q))
    assert server.stop() == 3
    err = "".join(server.stderr)
    assert "was removed with the" in err and "recording goes on in it, made again" in err
    assert (
        "152 records were lost (41 written)" in err and "were in the files of the recording directory" in err
    )
    files = recording_files([rec])  # only those of the directory made again are logged as recorded
    assert files and re.findall(r"csm\.server: recorded (\S+)", err) == [str(f) for f in files], err
    report = replay([rec], table)
    assert report.compared == 40 and report.max_deviation == 0.0


def test_a_lost_record_names_its_cause_and_the_setting_that_raises_the_bound(
    server_factory, puma_table, tmp_path
):
    server = server_factory([puma_table], record=tmp_path / "rec", extra=["--record-queue-mb", "20"])
    with Client("puma560", server.endpoint, multicast_scouting=False, timeout=30) as c:
        for _ in range(6):  # each record is about 13 MB of JSON: two cannot be queued at once
            c.terms(np.zeros((2000, 6)))
        health = c.info()["recorder"]
    assert server.stop() == 3
    err = "".join(server.stderr)
    assert "would have passed the queue's byte bound (20 MB of JSON, --record-queue-mb); raise it" in err
    assert set(health["lost"]) == {"queue_bytes"}, health


def test_kill_9_at_1khz_loses_at_most_the_last_100_ms(server_factory, puma_table, tmp_path):
    rec = tmp_path / "rec"
    server = server_factory([puma_table], record=rec)
    sent = []
    stop = threading.Event()

    def paced():
        with Client("puma560", server.endpoint, multicast_scouting=False, timeout=0.5) as c:
            t_next = time.perf_counter()
            i = 0
            while not stop.is_set():
                try:
                    c.torque(np.full(6, 1e-4 * i), np.zeros(6), np.zeros(6))
                    sent.append(i)
                except Exception:  # the server is killed under it
                    return
                i += 1
                t_next += 0.001
                time.sleep(max(0.0, t_next - time.perf_counter()))

    t = threading.Thread(target=paced)
    t.start()
    time.sleep(2.0)
    server.stop(signal.SIGKILL)
    stop.set()
    t.join(10)
    report = replay([rec], open_table(puma_table))
    assert report.truncated
    missing = len(sent) - report.compared
    assert len(sent) > 1000 and 0 <= missing <= 100, (len(sent), report.compared)


def test_a_restarted_server_records_into_a_new_file(server_factory, puma_table, tmp_path):
    rec = tmp_path / "rec"
    for run in range(2):
        server = server_factory([puma_table], record=rec)
        with Client("puma560", server.endpoint, multicast_scouting=False, timeout=5) as c:
            for i in range(20):
                c.torque(np.full(6, 0.01 * i), np.zeros(6), np.zeros(6))
        time.sleep(0.2)
        server.stop(signal.SIGKILL if run == 0 else signal.SIGTERM)
    files = recording_files([rec])
    assert len(files) == 2
    report = replay([rec], open_table(puma_table))
    assert [f.truncated for f in report.files] == [True, False]
    assert report.compared == 40


def test_every_way_of_stopping_ends_the_process(puma_table, tmp_path):
    for sig in (signal.SIGINT, signal.SIGTERM):
        server = ServerProcess([puma_table], record=tmp_path / f"r{sig}").wait_ready()
        assert server.stop(sig, timeout=10) == 0
    client = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "client",
            "torque",
            "--connect",
            "tcp/127.0.0.1:9",
            "--no-multicast-scouting",
            "--robot",
            "x",
            "--timeout",
            "30",
            "--q",
            "0",
        ],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        preexec_fn=default_signals,
    )
    time.sleep(1.0)
    client.send_signal(signal.SIGINT)
    client.communicate(timeout=10)  # it ends: no session keeps the interpreter alive
    assert client.returncode in (130, 2), client.returncode


LOAD_CLIENT = """
import json, os, sys, time
import numpy as np
from csm.client import Client, use_compact_runtime
if os.environ.get("CSM_LOAD_CLIENT_RUNTIME", "compact") == "compact":
    use_compact_runtime()  # as the README advises for controllers
endpoint, seconds = sys.argv[1], float(sys.argv[2])
lat, errors = [], 0
with Client("puma560", endpoint, multicast_scouting=False, timeout=1.0) as c:
    q = np.full(6, 0.2)
    t_next = time.perf_counter()
    t_end = t_next + seconds
    while time.perf_counter() < t_end:
        t0 = time.perf_counter()
        try:
            c.torque(q, q, q)
            lat.append(time.perf_counter() - t0)
        except Exception:
            errors += 1
        t_next += 0.001
        time.sleep(max(0.0, t_next - time.perf_counter()))
print(json.dumps({"n": len(lat), "errors": errors, "p50": float(np.percentile(lat, 50)),
                  "p99": float(np.percentile(lat, 99))}))
"""


@pytest.mark.slow
def test_eight_clients_at_1khz(server_factory, puma_table):
    seconds = float(os.environ.get("CSM_LOAD_SECONDS", "30"))
    server = server_factory([puma_table])
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", LOAD_CLIENT, server.endpoint, str(seconds)],
            cwd=ROOT,
            stdout=subprocess.PIPE,
            text=True,
        )
        for _ in range(8)
    ]
    results = [json.loads(p.communicate(timeout=seconds + 120)[0]) for p in procs]
    errors = sum(r["errors"] for r in results)
    p50 = np.median([r["p50"] for r in results]) * 1e6
    p99 = max(r["p99"] for r in results) * 1e6
    slowest = min(r["n"] for r in results) / seconds
    print(
        f"load: 8 clients x {seconds:g} s: {sum(r['n'] for r in results)} queries, {errors} errors, "
        f"p50 {p50:.0f} us, worst client p99 {p99:.0f} us, slowest client {slowest:.0f} Hz"
    )
    assert errors == 0
    # The rate the machine allows is a benchmark's figure (printed above; the README's row): 8 Python clients
    # and the server share 2 cores. What must hold on any machine is that every client is served throughout
    # and none is starved for the others.
    counts = [r["n"] for r in results]
    assert min(counts) > 0.2 * 1000 * seconds, counts
    assert min(counts) > 0.5 * max(counts), counts
