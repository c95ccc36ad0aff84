"""The compiled evaluator agrees with the numpy reference, everywhere tables are used."""

import numpy as np
import pytest
from csm.client import RangeError, open_table
from csm.client._compiled import available
from csm.tablegen import build_table, load_urdf
from hypothesis import HealthCheck, given, settings

from .chains import chains
from .conftest import TEST_DATA


def test_the_compiled_kernel_is_built():
    # Not a skip: a kernel that no longer compiles must fail the suite, not silently leave numpy to it.
    assert available(), "client._kernel did not build (pip install compiles it; CSM_KERNEL=numpy disables it)"


def pair(path):
    fast, ref = open_table(path), open_table(path, compiled=False)
    assert fast.evaluator == "compiled" and ref.evaluator == "numpy"
    return fast, ref


def states(table, b, seed, margin=0.0):
    rng = np.random.default_rng(seed)
    lo = np.array([j.lower for j in table.joints]) - margin
    hi = np.array([j.upper for j in table.joints]) + margin
    return (
        rng.uniform(lo, hi, (b, table.dof)),
        rng.normal(size=(b, table.dof)),
        rng.normal(size=(b, table.dof)),
    )


def assert_same(fast, ref, q, qd, qdd):
    for rigid in (False, True):
        np.testing.assert_allclose(
            fast.torque(q, qd, qdd, rigid=rigid), ref.torque(q, qd, qdd, rigid=rigid), rtol=0, atol=1e-11
        )
    for a, b in zip(fast.terms(q)[:3], ref.terms(q)[:3], strict=True):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)


def test_exact_puma(puma_table):
    fast, ref = pair(puma_table)
    q, qd, qdd = states(fast, 300, 0, margin=3.0)  # revolute axes are periodic: any angle
    assert_same(fast, ref, q, qd, qdd)
    assert_same(fast, ref, q[0], qd[0], qdd[0])
    assert fast.torque(q[0], qd[0], qdd[0]).shape == (6,)


def test_grid_table_including_its_nodes(puma_robot, tmp_path):
    build_table(puma_robot, tmp_path / "g.csm", mode="grid", points=4, tolerance=1.0, workers=1)
    fast, ref = pair(tmp_path / "g.csm")
    q, qd, qdd = states(fast, 300, 1)
    assert_same(fast, ref, q, qd, qdd)
    nodes = np.array([[j.lower for j in fast.joints], [j.upper for j in fast.joints]])
    assert_same(fast, ref, nodes, nodes, nodes)
    with pytest.raises(RangeError, match=r"joint 'joint_2' q=-1\.5 outside table range"):
        fast.torque([0, -1.5, 0, 0, 0, 0], np.zeros(6), np.zeros(6))


def test_float32_grid_table(puma_robot, tmp_path):
    wide = build_table(puma_robot, tmp_path / "g64.csm", mode="grid", points=4, tolerance=1.0, workers=1)
    narrow = build_table(
        puma_robot, tmp_path / "g32.csm", mode="grid", points=4, tolerance=1.0, workers=1, dtype="float32"
    )
    assert narrow.nbytes * 2 == wide.nbytes
    fast, ref = pair(tmp_path / "g32.csm")
    assert fast.meta["dtype"] == "float32"
    assert {g.values.dtype for g in fast.groups if g.axes} == {np.dtype("float32")}
    q, qd, qdd = states(fast, 300, 1)
    assert_same(fast, ref, q, qd, qdd)  # the kernel reads float32 as the reference does
    full = open_table(tmp_path / "g64.csm")
    tau64, tau32 = full.torque(q, qd, qdd), fast.torque(q, qd, qdd)
    assert np.abs(tau32 - tau64).max() <= 1e-6 * max(1.0, np.abs(tau64).max())  # float32 rounding only
    assert np.abs(narrow.verification.max_abs - wide.verification.max_abs).max() < 1e-4


def test_float32_is_for_grid_tables_only(puma_robot, tmp_path):
    from csm.tablegen import BuildError

    with pytest.raises(BuildError, match="float32 is for grid tables; exact tables are float64"):
        build_table(puma_robot, tmp_path / "x.csm", workers=1, dtype="float32")
    with pytest.raises(BuildError, match=r"dtype 'float16' not one of \('float64', 'float32'\)"):
        build_table(puma_robot, tmp_path / "x.csm", mode="grid", workers=1, dtype="float16")


@pytest.mark.parametrize("policy", ["error", "clamp", "extend"])
def test_prismatic_policies(policy, tmp_path):
    build_table(
        load_urdf(TEST_DATA / "tiny.urdf"),
        tmp_path / "t.csm",
        workers=1,
        verify_samples=20,
        extrapolate=policy,
    )
    fast, ref = pair(tmp_path / "t.csm")
    q, qd, qdd = states(fast, 200, 2)
    assert_same(fast, ref, q, qd, qdd)
    out = np.array([[0.2, 0.5], [0.1, -0.4]])
    if policy == "error":
        for t in (fast, ref):
            with pytest.raises(RangeError, match=r"joint 'slide' q=0\.5 outside table range \[-0\.1, 0\.3\]"):
                t.torque(out, out, out)
    else:
        assert_same(fast, ref, out, out, out)


@settings(max_examples=10, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(urdf=chains(max_joints=6))
def test_random_chains(urdf, tmp_path_factory):
    d = tmp_path_factory.mktemp("chain")
    (d / "c.urdf").write_text(urdf)
    build_table(load_urdf(d / "c.urdf"), d / "c.csm", workers=1, verify_samples=20)
    fast, ref = pair(d / "c.csm")
    q, qd, qdd = states(fast, 50, 3)
    assert_same(fast, ref, q, qd, qdd)


def test_bad_states_take_the_validating_path(puma_table):
    from csm.client import InputError

    fast = open_table(puma_table)
    with pytest.raises(InputError, match=r"qd\[0, 2\] \(joint 'joint_3'\) is nan"):
        fast.torque(np.zeros(6), [0, 0, np.nan, 0, 0, 0], np.zeros(6))
    with pytest.raises(InputError, match="shapes differ"):
        fast.torque(np.zeros((2, 6)), np.zeros((3, 6)), np.zeros((2, 6)))
    with pytest.raises(InputError, match=r"expected \(6,\) or \(B, 6\) with B >= 1"):
        fast.torque(np.zeros((0, 6)), np.zeros((0, 6)), np.zeros((0, 6)))


def test_wire_rows_match_separate_arrays(puma_table):
    fast, ref = pair(puma_table)
    q, qd, qdd = states(fast, 40, 6)
    rows = np.stack([q, qd, qdd], axis=1)
    for rigid in (False, True):
        np.testing.assert_allclose(
            fast.torque_rows(rows, rigid=rigid), ref.torque(q, qd, qdd, rigid=rigid), rtol=0, atol=1e-11
        )
        np.testing.assert_allclose(ref.torque_rows(rows, rigid=rigid), ref.torque(q, qd, qdd, rigid=rigid))


def test_torque_straight_from_the_wire(puma_table, tmp_path):
    from csm.client import wire

    fast, ref = pair(puma_table)
    q, qd, qdd = states(fast, 5, 7)
    for i in range(5):
        payload = wire.encode_torque_request(q[i : i + 1], qd[i : i + 1], qdd[i : i + 1])
        tau = np.frombuffer(fast.torque_wire(payload), dtype="<f8")
        np.testing.assert_allclose(tau, ref.torque(q[i], qd[i], qdd[i]), rtol=0, atol=1e-11)
    good = wire.encode_torque_request(q[:1], qd[:1], qdd[:1])
    nan = wire.encode_torque_request(np.full((1, 6), np.nan), qd[:1], qdd[:1])
    two = wire.encode_torque_request(q[:2], qd[:2], qdd[:2])
    for bad in (good[:-1], good + b"\0", nan, two, b"", b"\x12", bytes([17]) + good[1:]):
        assert fast.torque_wire(bad) is None
    assert ref.torque_wire(good) is None  # the numpy reference has no wire path
    assert ref.wire_evaluator() is None
    reply_for = fast.wire_evaluator(b"head")
    assert reply_for(good) == b"head" + fast.torque_wire(good)
    assert reply_for(nan) is None
    build_table(load_urdf(TEST_DATA / "tiny.urdf"), tmp_path / "t.csm", workers=1, verify_samples=20)
    tiny = open_table(tmp_path / "t.csm")
    out = wire.encode_torque_request(np.array([[0.1, 0.5]]), np.zeros((1, 2)), np.zeros((1, 2)))
    assert tiny.torque_wire(out) is None  # slide 0.5 is outside [-0.1, 0.3]


def test_one_state_reply_unpacking():
    from csm.client._compiled import reply_tau

    head, tau = b"\x07sha256:\x06", np.arange(6.0)
    got = reply_tau(head + tau.tobytes(), head, 6)
    assert isinstance(got, bytearray) and np.array_equal(np.frombuffer(got), tau)
    body = head + tau.tobytes()
    for bad in (body[:-1], body + b"\0", b"\x08" + body[1:], bytearray(body)):
        assert reply_tau(bad, head, 6) is None


def test_one_state_packing_matches_the_codec():
    from csm.client import wire
    from csm.client._compiled import pack_state

    q, qd, qdd = np.arange(6.0), np.linspace(-1, 1, 6), np.full(6, 0.5)
    assert pack_state(6, q, qd, qdd) == wire.encode_torque_request(q[None], qd[None], qdd[None])
    for bad in ([0.0] * 6, q.astype(np.float32), q[::2], np.full(6, np.inf), q[None], np.zeros(5)):
        assert pack_state(6, bad, qd, qdd) is None  # the client's general path handles these


def test_terms_replies_written_in_c_match_the_reference_bit_for_bit(puma_table):
    from csm.client import wire

    fast, ref = pair(puma_table)
    head = wire.encode_string(fast.checksum)
    rng = np.random.default_rng(5)
    for b in (1, 3, 8, 9, 100):
        q = rng.uniform(-3, 3, (b, 6))
        g, j, c, d = ref.terms(q)
        want = wire.encode_terms_reply(ref.checksum, g, j, c, np.stack(d))
        got = fast.terms_wire(q, head)
        assert len(got) == len(want)
        for a, w in zip(wire.decode_reply("terms", got)[1], wire.decode_reply("terms", want)[1], strict=True):
            np.testing.assert_allclose(a, w, rtol=1e-12, atol=1e-12)
        g2, j2, c2, _ = fast.terms(q)  # the same bits as the in-process terms
        assert got == wire.encode_terms_reply(fast.checksum, g2, j2, c2, np.stack(d))
    assert ref.terms_wire(q, head) is None


def test_terms_replies_refuse_out_of_domain_states():
    t = open_table(TEST_DATA / "tiny.csm")
    with pytest.raises(RangeError, match="joint 'slide' q=5"):
        t.terms_wire(np.array([[0.0, 0.1], [0.0, 5.0]]), b"h")


def test_json_arrays_are_exact_and_refuse_what_json_cannot_hold():
    import json

    from csm.client._compiled import json_array

    rng = np.random.default_rng(0)
    a = rng.normal(size=(4, 3, 5)) * 10.0 ** rng.integers(-300, 300, size=(4, 3, 5))
    assert json.loads(json_array(a)) == a.tolist()
    raw = bytearray(8 * 7 + 3)
    view = np.frombuffer(raw, dtype="<f8", count=7, offset=3)  # misaligned, as in a reply
    raw[3:] = np.arange(7.0).tobytes()
    assert json.loads(json_array(view)) == list(range(7))
    for bad in (np.nan, np.inf, -np.inf):
        with pytest.raises(ValueError, match="not JSON compliant"):
            json_array(np.array([[1.0, bad]]))
