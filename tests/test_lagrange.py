"""The lagrangian representation: velocity terms from the mass matrix's coefficients, against Pinocchio."""

from __future__ import annotations

import numpy as np
import pytest
from csm.client import _lagrange
from csm.client.table import open_table

from tests.chains import chain_table, chain_urdf


def _j_groups(table):
    return [(g.entries, g.axes, coef) for g, _, _, coef in table._plan.records if g.quantity == "J"]


def _states(robot, count, seed=0):
    rng = np.random.default_rng(seed)
    lo = np.array([j.lower for j in robot.joints])
    hi = np.array([j.upper for j in robot.joints])
    n = robot.dof
    return rng.uniform(lo, hi, (count, n)), rng.uniform(-3, 3, (count, n)), rng.uniform(-10, 10, (count, n))


def _check(table, robot, count=50):
    n = table.dof
    q, qd, qdd = _states(robot, count)
    m, c = _lagrange.velocity_torque(_j_groups(table), n, q, qd)
    iu = np.triu_indices(n)
    full = np.zeros((count, n, n))
    full[:, iu[0], iu[1]] = m
    full[:, iu[1], iu[0]] = m
    tau = table.gravity(q) + np.einsum("bij,bj->bi", full, qdd) + c
    ref = np.stack([robot.rnea(q[s], qd[s], qdd[s]) for s in range(count)])
    scale = max(1.0, float(np.abs(ref).max()))
    assert np.max(np.abs(tau - ref)) < 1e-12 * scale
    # the Christoffel symbols are the stored C_i
    _, dm = _lagrange.mass_and_derivatives(_j_groups(table), n, q[:10])
    stored = table.terms(q[:10]).C[:, :, iu[0], iu[1]]
    assert np.max(np.abs(_lagrange.christoffel(dm, n) - stored)) < 1e-12 * max(
        1.0, float(np.abs(stored).max())
    )


def test_velocity_torque_from_the_puma_mass_matrix_is_rnea(puma_table, puma_robot):
    _check(open_table(puma_table), puma_robot)


def test_velocity_torque_of_a_chain_with_prismatic_joints_is_rnea(tmp_path_factory):
    # polynomial axes: the derivative of t^m in node coordinates carries the axis's scale
    urdf = chain_urdf(
        11, 4, ["prismatic", "revolute", "prismatic", "continuous"], [False, True, False, False]
    )
    robot, path = chain_table(tmp_path_factory, urdf)
    table = open_table(path)
    assert any(a.rule == "polynomial" for g in _j_groups(table) for a in g[1])
    _check(table, robot)


def test_a_wrong_derivative_is_seen(puma_table, puma_robot, monkeypatch):
    # the control: the check above sees a basis derivative off by a sign
    real = _lagrange.basis

    def flipped(axis, x):
        b, db = real(axis, x)
        return b, -db

    monkeypatch.setattr(_lagrange, "basis", flipped)
    with pytest.raises(AssertionError):
        _check(open_table(puma_table), puma_robot)


def test_cost_counts_the_torque_of_each_representation():
    # one J group of 2 rows (3 edges) and 4 coefficients on 2 joints; one C group, left out when lagrangian
    groups = [("J", 2, 2, 3, 4), ("C", 2, 3, 4, 9), ("G", 1, 2, 2, 2)]
    stored = _lagrange.cost(groups, 2, False)
    lag = _lagrange.cost(groups, 2, True)
    assert stored.coefficients == 15 and lag.coefficients == 6
    assert stored.flops == (3 + 8) + (4 + 18) + (2 + 4) + 4 * 3 + 2 * 2 * 3
    assert lag.flops == (30 + 24) + (2 + 4) + 8 * 3


# -- the kernel's lagrangian groups (client/kernel/csm_kernel.c), against the stored representation ----------


def _plans(table, extra=(), width=None, kin_offset=0):
    """The compiled plans of a table's terms as stored (G, J, C) and lagrangian (G, J: C from J)."""
    from dataclasses import replace

    from csm.client import _compiled

    known = {id(g): coef for g, _, _, coef in table._plan.records}
    own = [replace(g, coefficients=known[id(g)]) if id(g) in known else g for g in table.groups]
    stored = _compiled.Plan(table, own + list(extra), width, kin_offset)
    table.representation = "lagrangian"
    try:
        lag = _compiled.Plan(table, [g for g in own if g.quantity != "C"] + list(extra), width, kin_offset)
    finally:
        del table.representation
    return stored, lag


def _kernel_states(table, count, seed=3):
    rng = np.random.default_rng(seed)
    n = table.dof
    lo = np.array([d[0] if d else -np.pi for d in table.domain])
    hi = np.array([d[1] if d else np.pi for d in table.domain])
    return rng.uniform(lo, hi, (count, n)), rng.uniform(-3, 3, (count, n)), rng.uniform(-10, 10, (count, n))


def _close(a, b, scale):
    assert np.max(np.abs(a - b)) <= 1e-12 * max(1.0, scale), np.max(np.abs(a - b))


@pytest.fixture(scope="module")
def chain4(tmp_path_factory):
    urdf = chain_urdf(
        11, 4, ["prismatic", "revolute", "prismatic", "continuous"], [False, True, False, False]
    )
    return chain_table(tmp_path_factory, urdf)[1]


@pytest.mark.parametrize("which", ["puma", "chain"])
def test_the_kernel_evaluates_every_quantity_of_the_lagrangian_representation(which, puma_table, chain4):
    from csm.client import _compiled

    if not _compiled.available():
        pytest.skip("the compiled evaluator is not built")
    table = open_table(puma_table if which == "puma" else chain4)
    stored, lag = _plans(table)
    assert lag.lagrangian and not stored.lagrangian
    assert lag.nnz < stored.nnz
    q, qd, qdd = _kernel_states(table, 19)  # two full blocks of 8 and a partial one
    for rigid in (False, True):
        want = stored.torque(q, qd, qdd, rigid)
        got = lag.torque(q, qd, qdd, rigid)
        _close(got, want, float(np.abs(want).max()))
        # one state alone gives the bits it has in a batch
        one = np.stack([lag.torque(q[s], qd[s], qdd[s], rigid) for s in range(len(q))])
        assert np.array_equal(one, got)
        rows = np.ascontiguousarray(np.stack([q, qd, qdd], axis=1))
        assert np.array_equal(lag.torque_rows(rows, rigid), got)
    g0, j0, c0 = stored.terms(q)
    g1, j1, c1 = lag.terms(q)
    assert np.array_equal(g0, g1) and np.array_equal(j0, j1)  # the same rows and sums as stored
    _close(c1, c0, float(np.abs(c0).max()))
    tau = stored.torque(q, qd, qdd, False)
    for rigid in (False, True):
        want, err = stored.accel(q, qd, stored.torque(q, qd, qdd, rigid), rigid)
        got, err2 = lag.accel(q, qd, stored.torque(q, qd, qdd, rigid), rigid)
        assert err is None and err2 is None
        assert np.max(np.abs(got - want)) < 1e-8 * max(1.0, float(np.abs(want).max()))
    del tau


def test_the_kernel_adds_a_payload_to_the_lagrangian_torque(puma_payload_table):
    from csm.client import _compiled
    from csm.client._rigid import kinematic_width
    from csm.client.payload import Payload

    if not _compiled.available():
        pytest.skip("the compiled evaluator is not built")
    table = open_table(puma_payload_table)
    n = table.dof
    own = n + n * (n + 1) // 2 * (n + 1)
    loaded = table.variant(payload=Payload(1.7, [0.01, -0.02, 0.05], [0.02, 0.001, 0.0, 0.02, 0.0, 0.015]))
    stage = loaded._plan.stage
    stored, lag = _plans(table, table.kinematics, own + kinematic_width(n), own)
    stored, lag = stored.loaded(stage), lag.loaded(stage)
    q, qd, qdd = _kernel_states(table, 11)
    for rigid in (False, True):
        want = loaded.torque(q, qd, qdd, rigid=rigid)
        _close(stored.torque(q, qd, qdd, rigid), want, float(np.abs(want).max()))
        _close(lag.torque(q, qd, qdd, rigid), want, float(np.abs(want).max()))


def _decode(plan: bytes):
    from csm.client import _compiled

    blob = np.empty(len(plan) // 8 + 1, dtype=np.uint64).view(np.uint8)[: len(plan)]
    blob[:] = np.frombuffer(plan, np.uint8)
    return _compiled.decode_plan(blob)


def _flagged(plan: bytes, flags: int) -> bytes:
    import struct

    from tests.test_fuzz import resign

    out = bytearray(plan)
    struct.pack_into("<q", out, 88, flags)
    return resign(out)


def test_the_plan_validator_checks_the_lagrangian_flag(puma_table):
    from csm.client import _compiled

    if not _compiled.available():
        pytest.skip("the compiled evaluator is not built")
    table = open_table(puma_table)
    stored, lag = _plans(table)
    plan = _compiled.encode_plan(lag)
    assert _decode(plan)["lagrangian"] and not _decode(_compiled.encode_plan(stored))["lagrangian"]
    # the flag on a plan that stores C: C would be summed twice over
    with pytest.raises(
        ValueError, match=r"group \d+ holds C, expected none in the lagrangian representation"
    ):
        _decode(_flagged(_compiled.encode_plan(stored), 2))
    with pytest.raises(ValueError, match=r"flags 4, expected 0 to 3"):
        _decode(_flagged(plan, 4))
    # without it, the plan's velocity terms would be missing: it decodes, as a stored plan without C
    assert not _decode(_flagged(plan, 0))["lagrangian"]


def test_a_one_joint_lagrangian_plan_is_refused():
    from tests.test_fuzz import wide_plan

    with pytest.raises(
        ValueError, match=r"n = 1 joint with the lagrangian representation, expected at least 2"
    ):
        _decode(_flagged(wide_plan(1), 2))


# -- tables of the lagrangian representation, built and read ------------------------------------------------


@pytest.fixture(scope="module")
def lagrangian_chain(tmp_path_factory):
    from csm.tablegen import build_table, load_urdf

    urdf = chain_urdf(5, 4, ["revolute", "prismatic", "continuous", "revolute"], [False, True, False, True])
    d = tmp_path_factory.mktemp("lagrangian")
    (d / "c.urdf").write_text(urdf)
    robot = load_urdf(d / "c.urdf", allow_nonphysical=True)
    report = build_table(robot, d / "c.csm", workers=1, representation="lagrangian", payload_link="auto")
    return robot, d / "c.csm", report


def test_a_lagrangian_table_stores_no_c_and_every_quantity_is_rnea(lagrangian_chain):
    from csm.client import Payload
    from csm.tablegen.verify import verify_payloads

    robot, path, report = lagrangian_chain
    assert report.verification.ok
    for compiled in (None, False):
        table = open_table(path, compiled=compiled)
        assert table.representation == "lagrangian" and table.info()["representation"] == "lagrangian"
        assert table.meta["version"] == 5 and not any(g.quantity == "C" for g in table.all_groups)
        assert (table.evaluator == "numpy") == (compiled is False)
        q, qd, qdd = _states(robot, 12)
        ref = np.stack([robot.reference_torque(q[s], qd[s], qdd[s]) for s in range(len(q))])
        scale = max(1.0, float(np.abs(ref).max()))
        tau = table.torque(q, qd, qdd)
        assert np.max(np.abs(tau - ref)) < 1e-11 * scale
        parts = table.gravity(q) + np.einsum("bij,bj->bi", table.inertia(q), qdd) + table.coriolis(q, qd)
        assert np.max(np.abs(parts + table.friction(qd) - ref)) < 1e-11 * scale
        c = table.terms(q).C  # formed on request: the Christoffel symbols, whose products are h
        assert np.max(np.abs(np.einsum("bj,bijk,bk->bi", qd, c, qd) - table.coriolis(q, qd))) < 1e-11 * scale
        assert np.max(np.abs(table.accel(q, qd, tau) - qdd)) < 1e-7 * max(1.0, float(np.abs(qdd).max()))
        rigid = np.stack([robot.reference_torque(q[s], qd[s], qdd[s], rigid=True) for s in range(len(q))])
        assert np.max(np.abs(table.torque(q, qd, qdd, rigid=True) - rigid)) < 1e-11 * scale
        # payloads and gravity vectors: the kinematic terms and G per unit gravity, beside J's velocity terms
        assert verify_payloads(table, robot, samples=10, seed=2).ok
        loaded = table.torque(q, qd, qdd, payload=Payload(0.8, [0.0, 0.01, 0.02]), gravity=[1.0, -2.0, -9.0])
        assert np.isfinite(loaded).all()


def test_a_lagrangian_table_s_inertia_is_j_alone_in_the_same_bits(lagrangian_chain):
    """The mass matrix of a lagrangian table takes no derivatives of J: a plain plan, J's bits as before."""
    import pinocchio as pin

    robot, path, _ = lagrangian_chain
    table = open_table(path)
    if table._plan is None:
        pytest.skip("the compiled evaluator is not built")
    q, _, _ = _states(robot, 9, seed=4)
    j = table.inertia(q)
    assert not table._only("M")._plan.lagrangian and table._only("J")._plan.lagrangian
    assert np.array_equal(j, table._only("J")._inertia(q))  # the lagrangian plan's J, derivatives and all
    assert np.array_equal(np.stack([table.inertia(x) for x in q]), j)  # one state, or a batch
    data = robot.model.createData()
    for s in range(len(q)):
        m = pin.crba(robot.model, data, robot.pin_q(q[s]))
        m = np.triu(m) + np.triu(m, 1).T
        assert np.max(np.abs(j[s] - m)) < 1e-11 * max(1.0, float(np.abs(m).max()))


def test_auto_keeps_the_puma_on_stored_c_and_takes_the_lagrangian_where_cheaper(puma_table, lagrangian_chain):
    from csm.tablegen.representation import choose

    table = open_table(puma_table)
    assert table.representation == "stored"
    rec = table._plan.records
    j = [(g.entries, g.axes, c) for g, _, _, c in rec if g.quantity == "J"]
    g = [(g.entries, g.axes, c) for g, _, _, c in rec if g.quantity == "G"]
    from csm.tablegen.grid import GroupPlan

    c_plans = [
        GroupPlan("C", tuple(int(e) for e in x.entries), x.axes) for x in table.groups if x.quantity == "C"
    ]
    choice = choose("auto", table.dof, g, j, c_plans)
    assert choice.representation == "stored" and choice.stored.flops < choice.lagrangian.flops
    # the stored C's count, known from J before any C is sampled, is the table's own
    real = sum(len(c.vals) for x, _, _, c in rec if x.quantity == "C")
    assert abs(choice.stored.coefficients - sum(len(c.vals) for x, _, _, c in rec)) <= 0.1 * real


# -- libcsm on a lagrangian table: the same kernel, the Python bits ----------------------------------------


@pytest.fixture(scope="module")
def native(tmp_path_factory):
    import os
    from pathlib import Path

    from tests.native import build, cmake_available

    if not cmake_available():
        pytest.skip("needs cmake and a C/C++ compiler")
    if os.environ.get("CSM_NATIVE_BUILD"):  # one built already
        return Path(os.environ["CSM_NATIVE_BUILD"])
    return build(tmp_path_factory.mktemp("native-build"))


@pytest.mark.timeout(1500)
def test_libcsm_gives_the_python_bits_on_a_lagrangian_table(native, lagrangian_chain):
    from tests.test_native import assert_same_bits

    assert_same_bits(native, lagrangian_chain[1], batches=(1, 3, 17))


@pytest.mark.timeout(1500)
def test_libcsm_payloads_and_gravity_vectors_on_a_lagrangian_table(native, lagrangian_chain):
    from tests.test_native import payload_cases, payload_torques

    path = lagrangian_chain[1]
    table = open_table(path)
    cases = payload_cases(table)
    for case, got in zip(cases, payload_torques(native, path, cases), strict=True):
        payload, gravity, rigid, q, qd, qdd = case
        want = table.torque(q, qd, qdd, payload=payload, gravity=gravity, rigid=rigid)
        assert not isinstance(got, str), got
        scale = max(1.0, float(np.abs(want).max()))
        assert np.max(np.abs(got.reshape(want.shape) - want)) <= 1e-12 * scale


def test_the_header_validator_refuses_a_representation_that_does_not_hold(
    lagrangian_chain, puma_table, tmp_path
):
    from csm.client import TableError

    from tests.test_fuzz import assemble, split

    def refused(raw: bytes, match: str) -> None:
        path = tmp_path / "t.csm"
        path.write_bytes(raw)
        with pytest.raises(TableError, match=match):
            open_table(path)

    index, meta, data = split(lagrangian_chain[1].read_bytes())
    refused(
        assemble(index, {**meta, "representation": "christoffel"}, data), r"representation = 'christoffel'"
    )
    refused(
        assemble(index, {**meta, "version": 4}, data),
        r"representation = 'lagrangian', expected stored before",
    )
    # a stored header over a plan without C: the plan says lagrangian, the header does not
    refused(
        assemble(index, {**meta, "representation": "stored"}, data), r"table plan representation 'lagrangian'"
    )
    # C terms in a lagrangian table would be summed on top of J's velocity terms
    index, meta, data = split(puma_table.read_bytes())
    refused(
        assemble(index, {**meta, "representation": "lagrangian"}, data),
        r"\.quantity = 'C', expected G, J or K",
    )
