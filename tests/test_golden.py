"""Golden files: a table and a recording written earlier must still read the same."""

import json

import numpy as np
import pytest
from csm.client import iter_records, open_table, replay
from csm.tablegen import load_urdf

from .conftest import TEST_DATA

EXPECTED = json.loads((TEST_DATA / "expected.json").read_text())


def test_golden_table_opens_and_reproduces_pinocchio():
    table = open_table(TEST_DATA / "tiny.csm")
    assert table.checksum == EXPECTED["checksum"]
    assert [j.type for j in table.joints] == ["revolute", "prismatic"]
    s = np.array(EXPECTED["states"])
    tau = table.torque(s[:, :2], s[:, 2:4], s[:, 4:])
    np.testing.assert_allclose(tau, EXPECTED["tau"], rtol=0, atol=1e-12)
    robot = load_urdf(TEST_DATA / "tiny.urdf")
    np.testing.assert_allclose(tau[0], robot.rnea(s[0, :2], s[0, 2:4], s[0, 4:]), atol=1e-12)


@pytest.mark.parametrize(("name", "key"), [("small.mcap", "records"), ("small_v1.mcap", "records_v1")])
def test_golden_recording_holds_the_expected_records(name, key):
    records = list(iter_records(TEST_DATA / name))
    got = [{"kind": r["kind"], "error": r["error"], "reply": r["reply"]} for r in records]
    assert got == EXPECTED[key] and got
    assert all(r["checksum"] == EXPECTED["checksum"] for r in records)


@pytest.mark.parametrize(("name", "compared"), [("small.mcap", 5), ("small_v1.mcap", 3)])
def test_golden_recording_replays_with_zero_deviation(name, compared):
    # small_v1.mcap is in the first record layout (nested arrays): old recordings stay replayable
    report = replay([TEST_DATA / name], open_table(TEST_DATA / "tiny.csm"))
    assert report.compared == compared and report.max_deviation <= 1e-12  # round-off: kernels may change
    assert report.errors_reproduced == 1 and report.errors_differ == 0 and report.skipped == 2
    assert not report.truncated and not report.damaged


def test_no_array_of_a_one_state_record_is_nested():
    # A plot tool's message paths index one level: /csm/tiny/torque.reply.tau[1]
    records = [r for r in iter_records(TEST_DATA / "small.mcap") if r["request"] is not None]
    one = [r for r in records if r["batch"] == 1]
    assert {r["kind"] for r in one} >= {"torque", "terms", "inertia"}
    for r in one:
        assert r["version"] == 2
        for part in (r["request"], r["reply"] or {}):
            for name, value in part.items():
                if isinstance(value, list):
                    assert all(not isinstance(v, list) for v in value), (r["kind"], name)
                    if not name.endswith("_shape") and name != "gravity":
                        assert part[f"{name}_shape"] in ([2], [2, 2], [2, 2, 2]), (r["kind"], name)
    batch = [r for r in records if r["batch"] == 2]
    assert batch and all(r["request"]["q_shape"] == [2, 2] and len(r["request"]["q"]) == 4 for r in batch)


def test_every_truncation_of_the_golden_recording_reads_a_complete_prefix(tmp_path):
    raw = (TEST_DATA / "small.mcap").read_bytes()
    expected = EXPECTED["records"]
    table = open_table(TEST_DATA / "tiny.csm")
    seen = []
    for cut in range(16, len(raw) - 1, 97):
        path = tmp_path / f"cut{cut}.mcap"
        path.write_bytes(raw[:cut])
        got = [{"kind": r["kind"], "error": r["error"], "reply": r["reply"]} for r in iter_records(path)]
        assert got == expected[: len(got)]
        report = replay([path], table)
        assert report.truncated and report.truncated[0].detail
        assert report.max_deviation <= 1e-12 and report.errors_differ == 0
        seen.append(len(got))
    assert seen == sorted(seen) and seen[0] == 0 and seen[-1] == len(expected)
