"""The wire format is zenoh's own serialization, and malformed queries get specific errors."""

import json

import numpy as np
import pytest
from csm.client import InputError, wire
from hypothesis import given, settings
from hypothesis import strategies as st
from zenoh import ZBytes
from zenoh.ext import z_deserialize, z_serialize


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(allow_nan=False), max_size=300))
def test_float_sequences_are_zenoh_serialized(values):
    assert wire.encode_floats(np.array(values, dtype=np.float64)) == z_serialize(values).to_bytes()
    got, end = wire.decode_floats(memoryview(z_serialize(values).to_bytes()))
    assert end == len(z_serialize(values).to_bytes())
    assert got.tolist() == values


def test_replies_decode_with_zenoh():
    tau = np.array([1.5, -2.25, 3.0])
    body = wire.encode_torque_reply("sha256:ab", tau)
    assert z_deserialize(tuple[str, list[float]], ZBytes(body)) == ("sha256:ab", tau.tolist())
    g, j, c, d = np.ones(2), np.arange(4.0), np.arange(8.0), np.arange(8.0).reshape(4, 2)
    body = wire.encode_terms_reply("x", g, j, c, d)
    four = tuple[str, list[float], list[float], list[float], list[float]]
    assert z_deserialize(four, ZBytes(body)) == ("x", g.tolist(), j.tolist(), c.tolist(), d.ravel().tolist())
    assert wire.decode_reply("terms", body)[0] == "x"


def test_binary_torque_request_layout():
    q, qd, qdd = np.array([[1.0, 2.0]]), np.array([[3.0, 4.0]]), np.array([[5.0, 6.0]])
    body = wire.encode_torque_request(q, qd, qdd)
    assert body == z_serialize([1.0, 2.0, 3.0, 4.0, 5.0, 6.0]).to_bytes()
    req = wire.decode_request("torque", body, "zenoh/serialized", 2)
    assert req.q.tolist() == [[1, 2]] and req.qd.tolist() == [[3, 4]] and req.qdd.tolist() == [[5, 6]]
    assert not req.json


def test_json_requests_single_and_batch():
    req = wire.decode_request("torque", b'{"q": [1, 2], "qd": [0, 0], "qdd": [0, 1]}', "application/json", 2)
    assert req.single and req.json and req.q.shape == (1, 2)
    doc = {"q": [[1, 2], [3, 4]], "qd": [[0, 0], [0, 0]], "qdd": [[0, 1], [1, 0]]}
    req = wire.decode_request("torque", json.dumps(doc).encode(), "application/json", 2)
    assert not req.single and req.q.shape == (2, 2)
    # z_get sends no encoding: a payload that starts with "{" is JSON.
    req = wire.decode_request("terms", b'  {"q": [0.5, 1]}', "zenoh/bytes", 2)
    assert req.json and req.q.tolist() == [[0.5, 1]]


@pytest.mark.parametrize(
    ("kind", "payload", "encoding", "match"),
    [
        ("torque", b"", "", "empty payload"),
        ("torque", b"\x05" + b"\0" * 8, "", r"says 5 float64 values \(40 bytes\) but only 8 bytes follow"),
        (
            "torque",
            wire.encode_floats(np.zeros(5)),
            "",
            r"5 float64 values, expected a positive multiple of 6",
        ),
        ("torque", wire.encode_floats(np.zeros(6)) + b"x", "", "sequence says 120 float64 values"),
        (
            "torque",
            wire.encode_floats(np.zeros(6)) + wire.encode_floats(np.zeros(1)),
            "",
            "expected 10 for a payload",
        ),
        (
            "torque",
            wire.encode_floats(np.zeros(6))
            + wire.encode_floats(np.zeros(10))
            + wire.encode_floats(np.zeros(2)),
            "",
            r"gravity is \[0.0, 0.0\], expected 3 finite values",
        ),
        ("terms", wire.encode_floats(np.array([1.0, np.nan])), "", r"q\[0\]\[1\] is nan"),
        ("torque", wire.encode_floats(np.array([0, 0, np.inf, 0, 0, 0])), "", r"qd\[0\]\[0\] is inf"),
        ("torque", b"\xff\xff\xff\xff\xff\xff\xff\xff\xff\xff", "", "length prefix"),
        ("torque", b"{nope", "application/json", "invalid JSON query"),
        ("torque", b"[1, 2]", "application/json", "must be an object"),
        ("torque", b'{"q": [1, 2], "qd": [0, 0]}', "application/json", r"no 'qdd'"),
        (
            "torque",
            b'{"q": [1, 2], "qd": [0, 0], "qdd": [0, 0], "x": 1}',
            "application/json",
            "unknown fields",
        ),
        ("terms", b'{"q": [1, 2, 3]}', "application/json", r"'q' has 3 values, expected 2 \(one per joint\)"),
        ("terms", b'{"q": ["a", 2]}', "application/json", r"'q'\[0\] is str \"a\", expected a number"),
        (
            "terms",
            b'{"q": [[[1, 2]]]}',
            "application/json",
            r"'q'\[0\]\[0\] is list \[1, 2\], expected a number",
        ),
        ("terms", b'{"q": []}', "application/json", "'q' has 0 values, expected 2"),
        ("terms", b'{"q": [[]]}', "application/json", r"'q'\[0\] has 0 values, expected 2"),
        ("torque", b'{"q": [1, 2], "qd": [[0, 0]], "qdd": [0, 0]}', "application/json", "same shape"),
    ],
)
def test_malformed_requests_are_refused_specifically(kind, payload, encoding, match):
    with pytest.raises(InputError, match=match):
        wire.decode_request(kind, payload, encoding, 2)


def test_limits_are_enforced():
    body = wire.encode_floats(np.zeros(2 * 5))
    with pytest.raises(InputError, match="5 states, more than the limit of 4"):
        wire.decode_request("terms", body, "", 2, max_batch=4)
    with pytest.raises(InputError, match="more than the limit of 16"):
        wire.decode_request("terms", body, "", 2, max_payload=16)
