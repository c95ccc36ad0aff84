"""The recorder on its own: what it writes, rotation, and a disk that fills up."""

import json
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from csm.client import iter_records
from csm.client._compiled import torque_record
from csm.client.recording import SCHEMA
from csm.server import Recorder, RecorderConfig
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader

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
        from csm.server import Recorder, RecorderConfig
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
    from csm.server import recorder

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
    rec = Recorder(RecorderConfig(tmp_path, flush_seconds=0.05, queue_size=2_000, chunk_size=1 << 30))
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


# -- files and directories that go while they are written ---------------------------------------------------


def _settle(rec, recorded: int, until=None, seconds: float = 10.0) -> None:
    """Wait until the recorder has handled ``recorded`` records, and ``until()`` holds if given."""
    import time

    deadline = time.monotonic() + seconds
    while rec.recorded + rec.dropped < recorded or rec.status["queued"] or (until and not until()):
        assert time.monotonic() < deadline, rec.status
        time.sleep(0.01)
    time.sleep(5 * rec.config.flush_seconds)


def _records_in(directory) -> int:
    from csm.client.replay import recording_files

    return sum(len(list(iter_records(f))) for f in recording_files([directory]))


def test_a_file_deleted_while_written_counts_its_records_as_lost_and_recording_goes_on(tmp_path, caplog):
    rec = Recorder(RecorderConfig(tmp_path, flush_seconds=0.01))
    for i in range(300):
        rec.submit(record(i))
    _settle(rec, 300)
    (gone,) = rec.files
    gone.unlink()
    _settle(rec, 300, lambda: rec.dropped)
    assert rec.recorded == 0 and rec.dropped == 300 and rec.lost["file_deleted"] == 300
    for i in range(300, 350):
        rec.submit(record(i))
    assert rec.close() == 300
    assert rec.recorded == 50 and rec.lost_files == [gone] and gone not in rec.files
    assert _records_in(tmp_path) == 50  # recording went on in a new file
    text = caplog.text
    assert f"{str(gone)!r} was deleted while it was written" in text
    assert "300 records were lost (50 written): 300 were in recording files deleted while" in text


def test_a_file_replaced_at_its_name_or_truncated_counts_its_records_as_lost(tmp_path):
    import os

    for how in ("replaced", "truncated", "overwritten"):
        d = tmp_path / how
        rec = Recorder(RecorderConfig(d, flush_seconds=0.01))
        for i in range(100):
            rec.submit(record(i))
        _settle(rec, 100)
        (path,) = rec.files
        if how == "replaced":  # mv other onto it: the recorder's file has no name left
            (d / "other").write_bytes(b"not a recording")
            os.replace(d / "other", path)
        elif how == "truncated":
            os.truncate(path, 0)
        else:  # cp onto it: truncated, then longer than what was written
            path.write_bytes(b"x" * (path.stat().st_size + 4096))
        _settle(rec, 100, lambda rec=rec: rec.dropped)
        cause = "file_deleted" if how == "replaced" else "file_truncated"
        assert rec.lost[cause] == 100 and rec.recorded == 0, (how, rec.status)
        rec.submit(record(100))
        assert rec.close() == 100 and rec.recorded == 1 and rec.status["lost"] == {cause: 100}


def test_a_file_moved_while_written_loses_nothing_and_is_followed(tmp_path, caplog):
    rec = Recorder(RecorderConfig(tmp_path / "rec", flush_seconds=0.01))
    for i in range(100):
        rec.submit(record(i))
    _settle(rec, 100)
    (path,) = rec.files
    moved = tmp_path / "moved.mcap"
    path.rename(moved)
    _settle(rec, 100, lambda: rec.files == [moved])
    for i in range(100, 120):
        rec.submit(record(i))
    assert rec.close() == 0 and rec.recorded == 120 and rec.files == [moved]
    assert list(iter_records(moved)) == [record(i) for i in range(120)]  # finished where it is now
    assert "was moved to" in caplog.text


def test_a_removed_directory_loses_every_file_in_it_and_is_made_again(tmp_path, caplog):
    import shutil
    import time

    d = tmp_path / "rec"
    rec = Recorder(RecorderConfig(d, flush_seconds=0.01, rotate_seconds=0.05))
    for i in range(200):  # into several files, rotated every 50 ms
        rec.submit(record(i))
        if i % 50 == 0:
            time.sleep(0.08)
    _settle(rec, 200)
    files = list(rec.files)
    assert len(files) >= 3
    shutil.rmtree(d)
    _settle(rec, 200, lambda: rec.dropped)
    assert d.is_dir() and rec.recorded == 0 and rec.lost["directory_removed"] == 200
    for i in range(200, 230):
        rec.submit(record(i))
    assert rec.close() == 200
    assert rec.recorded == 30 and _records_in(d) == 30 and not set(files) & set(rec.files)
    assert f"{str(d)!r} was removed with the {len(files)} file(s) recorded into it" in caplog.text


def test_a_directory_that_cannot_be_made_again_stops_recording_by_name(tmp_path):
    import shutil

    d = tmp_path / "rec"
    rec = Recorder(RecorderConfig(d, flush_seconds=0.01))
    rec.submit(record(0))
    _settle(rec, 1)
    shutil.rmtree(d)
    d.write_text("a file where the directory was")
    _settle(rec, 1, lambda: rec.error)
    assert rec.status["recording"] is False and "cannot be made again" in rec.status["error"]
    rec.submit(record(1))
    assert rec.close() == 2 and rec.status["lost"] == {"directory_removed": 1, "write_failed": 1}


# -- every loss names its cause ----------------------------------------------------------------------------


def test_each_loss_names_its_cause_and_the_setting_that_would_have_kept_it(tmp_path, caplog):
    big = {**record(0), "reply": {"tau": np.zeros(400_000)}}  # about 10 MB of JSON
    rec = Recorder(RecorderConfig(tmp_path / "a", queue_bytes=15_000_000))
    for _ in range(3):
        rec.submit(dict(big))
    assert rec.close() >= 1
    assert rec.lost["queue_bytes"] == rec.dropped
    assert "would have passed the queue's byte bound (15 MB of JSON, --record-queue-mb)" in caplog.text
    assert "while 10.4 MB were queued" in caplog.text  # the first loss says what was queued then

    caplog.clear()
    rec = Recorder(RecorderConfig(tmp_path / "b", queue_size=5, flush_seconds=1.0))
    for i in range(50):
        rec.submit(record(i))
    rec.close()
    rec.submit(record(50))
    assert rec.lost["queue_records"] > 0 and rec.lost["after_close"] == 1
    assert "arrived while the queue held its 5 records" in caplog.text
    assert "arrived after the recorder closed" in caplog.text
    assert rec.status["lost"] == {"queue_records": rec.lost["queue_records"], "after_close": 1}
