"""The recorder on its own: what it writes, rotation, and a disk that fills up."""

import json
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader

from client import iter_records
from client._compiled import torque_record
from client.recording import SCHEMA
from server import Recorder, RecorderConfig

from .conftest import ROOT


def record(i):
    return {
        "robot": "r",
        "kind": "torque",
        "key": "csm/r/torque",
        "request": {"q": [[float(i)]]},
        "reply": {"tau": [[i * 0.5]]},
        "error": None,
        "checksum": "sha256:x",
        "received_ns": 1000 + i,
        "replied_ns": 1001 + i,
        "latency_us": 1.0,
        "encoding": "binary",
    }


def test_records_round_trip_with_an_embedded_schema(tmp_path):
    rec = Recorder(RecorderConfig(tmp_path))
    for i in range(500):
        rec.submit(record(i))
    rec.close()
    assert rec.status["recorded"] == 500 and rec.status["dropped"] == 0 and rec.status["error"] is None
    (path,) = rec.files
    with open(path, "rb") as f:
        reader = make_reader(f)
        (schema,) = reader.get_summary().schemas.values()
        assert schema.encoding == "jsonschema" and json.loads(schema.data) == SCHEMA
        msgs = list(reader.iter_messages())
    assert [m.log_time for _, _, m in msgs] == [1000 + i for i in range(500)]
    assert list(iter_records(path)) == [record(i) for i in range(500)]


def test_rotation_by_duration(tmp_path):
    import time

    rec = Recorder(RecorderConfig(tmp_path, rotate_seconds=0.05))
    for i in range(6):
        rec.submit(record(i))
        time.sleep(0.08)
    rec.close()
    assert len(rec.files) >= 3
    assert sum(len(list(iter_records(p))) for p in rec.files) == 6


def test_full_disk_stops_recording_but_keeps_what_was_written(tmp_path):
    """A file-size limit makes writes fail with EFBIG, as a full disk does with ENOSPC."""
    script = textwrap.dedent(f"""
        import json, resource, signal, sys, time
        sys.path.insert(0, {str(ROOT)!r})
        from tests.test_recorder import record
        from server import Recorder, RecorderConfig
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (20000, 20000))
        rec = Recorder(RecorderConfig(__import__("pathlib").Path({str(tmp_path)!r}), flush_seconds=0.01))
        for i in range(3000):
            rec.submit(record(i))
            if i % 100 == 0:
                time.sleep(0.02)
        rec.close()
        print(json.dumps(rec.status))
    """)
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    status = json.loads(r.stdout)
    assert not status["recording"] and "recording stopped" in status["error"]
    assert status["dropped"] > 0
    (path,) = tmp_path.glob("*.mcap")
    got = list(iter_records(path))
    assert 0 < len(got) <= status["recorded"]
    assert got == [record(i) for i in range(len(got))]


@given(
    st.lists(st.floats(width=64), min_size=24, max_size=24),
    st.integers(0, 2**62),
    st.integers(0, 10**9),
)
@settings(max_examples=200, deadline=None)
def test_one_state_records_are_formatted_exactly(values, received, latency_ns):
    n = 6
    states = np.array(values[:18]).reshape(3, n)
    tau = np.array(values[18:])
    head = b"\x07checksum\x06"
    payload = bytes([3 * n]) + states.tobytes()
    args = (b'{"robot":"r","request":', payload, head + tau.tobytes(), len(head), n, received)
    if not np.isfinite(values).all():  # JSON has no NaN: refused, never written
        with pytest.raises(ValueError, match="not finite"):
            torque_record(*args, received + latency_ns)
        return
    data = torque_record(*args, received + latency_ns)
    doc = json.loads(data, parse_constant=pytest.fail)
    assert doc["robot"] == "r"
    assert doc["request"] == {
        "q": states[0].tolist(),
        "q_shape": [n],
        "qd": states[1].tolist(),
        "qd_shape": [n],
        "qdd": states[2].tolist(),
        "qdd_shape": [n],
        "rigid": False,
    }
    assert doc["reply"] == {"tau": tau.tolist(), "tau_shape": [n]}
    assert (doc["received_ns"], doc["replied_ns"]) == (received, received + latency_ns)
    assert doc["latency_us"] == latency_ns / 1e3
    assert all(type(v) is float for k in ("q", "qd", "qdd") for v in doc["request"][k])
    assert all(np.signbit(a) == np.signbit(b) for a, b in zip(doc["request"]["q"], states[0], strict=True))


def test_one_state_record_formatter_refuses_a_wrong_size():
    with pytest.raises(ValueError, match="not one state of n joints"):
        torque_record(b"{", b"\x12" + bytes(8 * 17), b"h" + bytes(48), 1, 6, 0, 0)


@given(st.lists(st.floats(width=64), min_size=1, max_size=8))
@settings(max_examples=100, deadline=None)
def test_every_record_is_valid_json_whatever_its_values(tmp_path_factory, values):
    d = tmp_path_factory.mktemp("rec")
    rec = Recorder(RecorderConfig(d))
    a = np.array(values)
    r = record(0)
    r["request"] = {"q": a[None, :]}
    r["reply"] = {"tau": -a[None, :]}
    rec.submit(r)
    rec.submit(record(1))  # the record after a bad one is kept
    assert rec.close() == 0
    got = list(iter_records(rec.files[0]))  # strict: the reader refuses NaN and Infinity
    assert len(got) == 2 and got[1] == record(1)
    if np.isfinite(values).all():
        assert got[0]["request"]["q"] == [values] and got[0]["error"] is None
    else:
        assert got[0]["request"] is None and "not representable as JSON" in got[0]["error"]


@pytest.mark.parametrize("compiled", [True, False])
def test_large_records_are_formatted_exactly(monkeypatch, compiled):
    from server import recorder

    if not compiled:
        monkeypatch.setattr(recorder, "json_array", None)  # the pure-Python pieces
    rng = np.random.default_rng(0)
    for shape in [(3,), (5000,), (20000,), (3, 6, 6, 6), (900, 6, 6, 6)]:
        a = rng.normal(size=shape) * 10.0 ** rng.integers(-300, 300, size=shape)
        doc = {"request": {"q": a}, "n": 1, "s": "x", "e": None}
        got = json.loads(recorder._dumps(doc), parse_constant=pytest.fail)
        assert got == {"request": {"q": a.tolist()}, "n": 1, "s": "x", "e": None}  # exact, value for value


def test_an_overloaded_recorder_still_hands_data_to_the_os_every_flush_interval(tmp_path):
    import threading
    import time

    # Chunks far larger than two seconds of records: only flushes can hand anything to the OS.
    rec = Recorder(RecorderConfig(tmp_path, flush_seconds=0.05, queue_size=20_000, chunk_size=1 << 30))
    stop = threading.Event()

    def flood():  # faster than the recorder can write: its queue never empties
        i = 0
        while not stop.is_set():
            rec.submit(record(i))
            i += 1

    producer = threading.Thread(target=flood)
    producer.start()
    sizes, t_end = [], time.monotonic() + 2.0
    while time.monotonic() < t_end:
        sizes.append((time.monotonic(), rec.files[0].stat().st_size if rec.files else 0))
        time.sleep(0.01)
    stop.set()
    producer.join()
    assert rec.status["queued"] > 10 and rec.dropped > 0  # overloaded: the case under test
    growth = [t for (t, s), (_, s0) in zip(sizes[1:], sizes[:-1], strict=True) if s > s0]
    gaps = np.diff([sizes[0][0], *growth, sizes[-1][0]])
    assert len(growth) >= 10 and gaps.max() < 0.3, gaps.max()  # what kill -9 can lose stays bounded
    rec.close()
