"""The recorder on its own: what it writes, rotation, and a disk that fills up."""

import json
import subprocess
import sys
import textwrap

from mcap.reader import make_reader

from client import iter_records
from client._recording import SCHEMA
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
