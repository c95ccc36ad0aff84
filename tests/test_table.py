"""The table file: layout, read-only memory maps, atomic writes, and refusing corrupt files."""

import json
import struct

import numpy as np
import pytest
from csm.client import TableChecksumError, TableFormatError, TableVersionError, open_table, write_table
from csm.client.tablefile import FORMAT_VERSION


def header_of(path):
    raw = path.read_bytes()
    (n,) = struct.unpack("<Q", raw[:8])
    return n, json.loads(raw[8 : 8 + n]), raw


def test_any_safetensors_reader_opens_a_table(puma_table):
    from safetensors.numpy import load_file

    tensors = load_file(str(puma_table))
    table = open_table(puma_table)
    assert set(tensors) == {g.tensor for g in table.all_groups} | {"plan"}
    for g in table.all_groups:
        np.testing.assert_array_equal(tensors[g.tensor], g.values)
    np.testing.assert_array_equal(tensors["plan"], table.compiled_plan())  # uint8, the compiled plan


def test_header_is_self_describing(puma_table):
    n, header, raw = header_of(puma_table)
    assert (8 + n) % 8 == 0
    meta = json.loads(header["__metadata__"]["csm"])
    assert meta["format"] == "csm-table" and meta["version"] == FORMAT_VERSION
    assert meta["robot"] == "puma560" and meta["dtype"] == "float64"
    assert [j["name"] for j in meta["joints"]] == [f"joint_{i}" for i in range(1, 7)]
    for j in meta["joints"]:
        assert {"type", "lower", "upper", "effort", "velocity"} <= set(j)
    assert meta["gravity"] == [0.0, 0.0, -9.81]
    assert meta["source"]["urdf_sha256"] and meta["source"]["pin_version"]
    assert "command" in meta["build"] and meta["build"]["points_sampled"] > 0
    assert meta["checksum"].startswith("sha256:")
    for t in meta["terms"]:
        assert t["quantity"] in "GJC" and t["tensor"] in header
        for a in t["axes"]:
            assert {"joint", "rule", "points", "lower", "upper", "periodic"} <= set(a)
    end = max(v["data_offsets"][1] for k, v in header.items() if k != "__metadata__")
    assert len(raw) == 8 + n + end


def test_tables_are_private_read_only_copies_by_default(tmp_path, puma_table):
    copy = tmp_path / "p.csm"
    copy.write_bytes(puma_table.read_bytes())
    table = open_table(copy)
    q = np.full(6, 0.3)
    before = table.torque(q, q, q)
    for g in table.all_groups:
        assert not g.values.flags.writeable
        with pytest.raises(ValueError):
            g.values[...] = 0
    copy.write_bytes(b"\0" * 100)  # truncated and rewritten in place: the open table is unaffected
    np.testing.assert_array_equal(table.torque(q, q, q), before)


def test_arrays_are_read_only_memory_maps_on_request(puma_table):
    table = open_table(puma_table, mmap=True)
    for g in table.all_groups:
        base = g.values
        while base is not None and not isinstance(base, np.memmap):
            base = base.base
        assert isinstance(base, np.memmap) and str(base.filename) == str(puma_table.resolve())
        assert not g.values.flags.writeable
        with pytest.raises(ValueError):
            g.values[...] = 0


def test_write_is_atomic_and_round_trips(tmp_path, puma_table):
    table = open_table(puma_table)
    tensors = {g.tensor: np.array(g.values) for g in table.all_groups}
    tensors["plan"] = table.compiled_plan()
    meta = {k: v for k, v in table.meta.items() if k != "checksum"}
    out = tmp_path / "copy.csm"
    checksum = write_table(out, meta, tensors)
    assert checksum == table.checksum  # same metadata and data give the same identity
    assert sorted(p.name for p in tmp_path.iterdir()) == ["copy.csm"]
    copy = open_table(out)
    q = np.random.default_rng(0).uniform(-2, 2, (10, 6))
    np.testing.assert_array_equal(copy.torque(q, q, q), table.torque(q, q, q))


def test_flipped_data_bit_is_refused(tmp_path, puma_table):
    raw = bytearray(puma_table.read_bytes())
    raw[-8] ^= 0x01  # the last sample's lowest mantissa bit
    bad = tmp_path / "flip.csm"
    bad.write_bytes(raw)
    with pytest.raises(TableChecksumError, match=r"flip\.csm: checksum sha256:\w+ does not match header"):
        open_table(bad)
    open_table(bad, verify_checksum=False)  # opt-out exists, for instant opens of trusted files
    # Every sample is in the plan's groups, so one that changes more than round-off is refused even then.
    raw[-100] ^= 0x10
    bad.write_bytes(raw)
    with pytest.raises(TableFormatError, match=r"coefficients differ from its samples'"):
        open_table(bad, verify_checksum=False)


def test_edited_header_is_refused(tmp_path, puma_table):
    n, header, raw = header_of(puma_table)
    meta = json.loads(header["__metadata__"]["csm"])
    meta["joints"][1]["upper"] = 9.0
    header["__metadata__"]["csm"] = json.dumps(meta)
    new = json.dumps(header).encode()
    new += b" " * (-(len(new) + 8) % 8)
    bad = tmp_path / "edit.csm"
    bad.write_bytes(struct.pack("<Q", len(new)) + new + raw[8 + n :])
    with pytest.raises(TableChecksumError, match="does not match header"):
        open_table(bad)


def test_truncated_file_is_refused(tmp_path, puma_table):
    bad = tmp_path / "short.csm"
    bad.write_bytes(puma_table.read_bytes()[:-8])
    with pytest.raises(TableFormatError, match=r"data_offsets\[1\] = \d+, expected an integer in \[0, \d+\]"):
        open_table(bad)
    bad.write_bytes(puma_table.read_bytes() + b"\0" * 8)
    with pytest.raises(TableFormatError, match=r"header describes \d+ \(truncated or padded\)"):
        open_table(bad)
    bad.write_bytes(puma_table.read_bytes()[:5])
    with pytest.raises(TableFormatError, match="too short"):
        open_table(bad)


@pytest.mark.parametrize(
    ("payload", "message"),
    [
        (b"\xff" * 8 + b"{}", r"header length 18446744073709551615 exceeds the file \(10 bytes\)"),
        (struct.pack("<Q", 2) + b"{}", r"not a csm table \(no valid csm header: no __metadata__ object\)"),
        (
            struct.pack("<Q", 4) + b"nope" + b"\0" * 8,
            r"not a csm table \(no valid csm header: Expecting value",
        ),
        (
            struct.pack("<Q", 40) + json.dumps({"__metadata__": {"csm": '{"format":"x"}'}}).encode()[:40],
            "not a csm table .*Unterminated string",
        ),
    ],
)
def test_wrong_magic_is_refused(tmp_path, payload, message):
    bad = tmp_path / "bad.csm"
    bad.write_bytes(payload)
    with pytest.raises(TableFormatError, match=message):
        open_table(bad)


def test_unsupported_version_is_refused(tmp_path, puma_table):
    n, header, raw = header_of(puma_table)
    meta = json.loads(header["__metadata__"]["csm"])
    meta["version"] = FORMAT_VERSION + 1
    header["__metadata__"]["csm"] = json.dumps(meta)
    new = json.dumps(header).encode()
    bad = tmp_path / "v.csm"
    bad.write_bytes(struct.pack("<Q", len(new)) + new + raw[8 + n :])
    with pytest.raises(TableVersionError, match=rf"version {FORMAT_VERSION + 1} unsupported"):
        open_table(bad)


def test_offsets_that_do_not_match_the_file_are_refused(tmp_path, puma_table):
    n, header, raw = header_of(puma_table)
    name = next(k for k in header if k != "__metadata__")
    header[name]["data_offsets"][1] += 8
    new = json.dumps(header).encode()
    bad = tmp_path / "o.csm"
    bad.write_bytes(struct.pack("<Q", len(new)) + new + raw[8 + n :])
    with pytest.raises(TableFormatError, match=rf"tensor '{name}'.data_offsets|leave a gap or overlap"):
        open_table(bad)


def test_missing_file_is_a_table_error(tmp_path):
    with pytest.raises(TableFormatError, match="cannot read table"):
        open_table(tmp_path / "nope.csm")


def test_single_and_batch_evaluation_agree(puma_table):
    table = open_table(puma_table)
    rng = np.random.default_rng(1)
    q, qd, qdd = (rng.uniform(-2, 2, (7, 6)) for _ in range(3))
    batch = table.torque(q, qd, qdd)
    assert batch.shape == (7, 6)
    for i in range(7):  # bit for bit: replay compares what one query got with what a batch gets
        np.testing.assert_array_equal(table.torque(q[i], qd[i], qdd[i]), batch[i])
        np.testing.assert_array_equal(table.terms(q[i]).C, table.terms(q).C[i])
    t = table.terms(q[0])
    assert t.G.shape == (6,) and t.J.shape == (6, 6) and t.C.shape == (6, 6, 6)


def test_bad_states_are_refused_with_specifics(puma_table):
    from csm.client import InputError

    table = open_table(puma_table)
    with pytest.raises(InputError, match=r"q has shape \(5,\), expected \(6,\) or \(B, 6\)"):
        table.torque(np.zeros(5), np.zeros(5), np.zeros(5))
    with pytest.raises(InputError, match=r"qd\[0, 2\] \(joint 'joint_3'\) is nan"):
        table.torque(np.zeros(6), [0, 0, np.nan, 0, 0, 0], np.zeros(6))
    with pytest.raises(InputError, match="shapes differ"):
        table.torque(np.zeros((2, 6)), np.zeros((3, 6)), np.zeros((2, 6)))
